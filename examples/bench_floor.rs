//! The serde floor for `bench/run`: how long deserialising a locate request
//! body into `portloc::api::dto::LocateRequest` takes, and nothing else.
//!
//! `cargo run --release --example bench_floor -- FILE [N]` prints one JSON
//! line: medians per body (µs) of
//! - `floor_us`: `serde_json::from_slice::<LocateRequest>` (the floor),
//! - `tracked_us`: the same through `serde_path_to_error` (what the service
//!   did before it decoded plainly first),
//! - `decode_us`: `portloc::api::decode_json` (the plain serde decode, what
//!   the service falls back to),
//! - `fast_us`: `portloc::api::decode_locate` (what the service does: the
//!   scan's layers by `api::fastjson`, the rest by serde),
//! - `locate_inline_us`: decode plus the engine, as the service's blocking task,
//! - `cbor_floor_us`: the same request re-encoded as CBOR (`cbor_bytes`)
//!   into `LocateRequest` with `ciborium::from_reader`,
//! - `cbor_decode_us`: `portloc::api::decode_cbor` (minicbor-serde: what the
//!   service does for an `application/cbor` body) of the same body,
//!
//! and the floor's throughput in bodies per second with 1 and 2 threads.

use portloc::api::{self, dto::LocateRequest};
use std::hint::black_box;
use std::time::Instant;

/// Medians (µs) of several measurements taken in turns, one call of each
/// per round, so that a machine whose load changes shifts them alike.
fn medians_us(n: usize, fs: &mut [&mut dyn FnMut()]) -> Vec<f64> {
    let mut t = vec![Vec::with_capacity(n); fs.len()];
    for _ in 0..n {
        for (k, f) in fs.iter_mut().enumerate() {
            let s = Instant::now();
            f();
            t[k].push(s.elapsed().as_secs_f64() * 1e6);
        }
    }
    t.into_iter()
        .map(|mut v| {
            v.sort_by(|a, b| a.total_cmp(b));
            v[v.len() / 2]
        })
        .collect()
}

fn throughput(body: &[u8], threads: usize, per_thread: usize) -> f64 {
    let start = Instant::now();
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                for _ in 0..per_thread {
                    black_box(serde_json::from_slice::<LocateRequest>(black_box(body)).unwrap());
                }
            });
        }
    });
    (threads * per_thread) as f64 / start.elapsed().as_secs_f64()
}

fn main() {
    // the server's allocator settings, so that both sides run under the same
    portloc::malloc::keep_freed_memory();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let path = args
        .first()
        .map(String::as_str)
        .unwrap_or("tests/fixtures/paper-front-s0.json");
    let n: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(200);
    let body = std::fs::read(path).unwrap();
    // warm up (page faults, allocator, the engine's tables)
    for _ in 0..5 {
        black_box(api::locate_inline(&body, Default::default()).unwrap());
    }
    let body = &body[..];
    let mut cbor = Vec::new();
    ciborium::into_writer(&api::decode_json::<LocateRequest>(body).unwrap(), &mut cbor).unwrap();
    let cbor = &cbor[..];
    let m = medians_us(
        n,
        &mut [
            &mut || {
                black_box(serde_json::from_slice::<LocateRequest>(black_box(body)).unwrap());
            },
            &mut || {
                let de = &mut serde_json::Deserializer::from_slice(black_box(body));
                let r: LocateRequest = serde_path_to_error::deserialize(de).unwrap();
                black_box(r);
            },
            &mut || {
                black_box(api::decode_json::<LocateRequest>(black_box(body)).unwrap());
            },
            &mut || {
                black_box(api::locate_inline(black_box(body), Default::default()).unwrap());
            },
            &mut || {
                black_box(api::decode_locate(api::BodyFormat::Json, black_box(body)).unwrap());
            },
            &mut || {
                black_box(ciborium::from_reader::<LocateRequest, _>(black_box(cbor)).unwrap());
            },
            &mut || {
                black_box(api::decode_cbor::<LocateRequest>(black_box(cbor)).unwrap());
            },
        ],
    );
    let (floor, tracked, decode, inline) = (m[0], m[1], m[2], m[3]);
    let (fast, cbor_floor, cbor_decode) = (m[4], m[5], m[6]);
    let per = (n / 2).max(20);
    let tp1 = throughput(body, 1, per);
    let tp2 = throughput(body, 2, per);
    println!(
        "{{\"file\": {path:?}, \"bytes\": {}, \"floor_us\": {floor:.1}, \"tracked_us\": {tracked:.1}, \"decode_us\": {decode:.1}, \"fast_us\": {fast:.1}, \"locate_inline_us\": {inline:.1}, \"floor_per_s_1t\": {tp1:.1}, \"floor_per_s_2t\": {tp2:.1}, \"cbor_bytes\": {}, \"cbor_floor_us\": {cbor_floor:.1}, \"cbor_decode_us\": {cbor_decode:.1}}}",
        body.len(),
        cbor.len()
    );
}
