//! Re-encodes a JSON locate request as CBOR, for `bench/run` and by hand
//! (`POST /v1/locate` takes `application/cbor`):
//!
//! `cargo run --release --example to_cbor -- IN.json OUT.cbor`
//!
//! The body is decoded into `portloc::api::dto::LocateRequest` and written
//! with ciborium: the same fields, numbers as CBOR floats.

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (Some(input), Some(output)) = (args.first(), args.get(1)) else {
        eprintln!("usage: to_cbor IN.json OUT.cbor");
        std::process::exit(2);
    };
    let json = std::fs::read(input).expect("read the JSON body");
    let req: portloc::api::dto::LocateRequest =
        portloc::api::decode_json(&json).expect("a locate request");
    let mut out = Vec::with_capacity(json.len());
    ciborium::into_writer(&req, &mut out).expect("encode CBOR");
    std::fs::write(output, &out).expect("write the CBOR body");
    eprintln!(
        "{} bytes of JSON -> {} bytes of CBOR",
        json.len(),
        out.len()
    );
}
