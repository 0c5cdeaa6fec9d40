//! Engine benchmarks on the paper capture (145 rotations × ~360 samples,
//! ~1.1 MB of JSON): both methods alone, the serde floor, the service's
//! decode (plain serde_json first) against the path-tracking one, the same
//! request as CBOR (ciborium into LocateRequest: the CBOR floor), and
//! parse + locate. `bench/run` measures the same through the HTTP server.
//!
//! `floor_cbor_parse` is ciborium 0.2.2 into LocateRequest, on the body
//! ciborium writes (floats shrunk to half or single where exact, ~0.53 MB);
//! `decode_cbor` the service's decode (minicbor-serde) of that body and
//! `decode_cbor_all_f64` of the body minicbor-serde writes (every float a
//! double, ~1.04 MB). Measured on the quiet machine (`cargo bench --bench
//! engine -- "floor_|decode_cbor|decode_json$"`): floor_serde_parse 2.54 ms,
//! floor_cbor_parse 7.87 ms (ciborium: slower than JSON), decode_cbor
//! 1.55 ms, decode_cbor_all_f64 1.16 ms, decode_json 2.59 ms; so the
//! service decodes CBOR with minicbor-serde.

use criterion::{criterion_group, criterion_main, Criterion};
use portloc::api::{self, dto::LocateRequest};
use portloc::engine::{self, Method};
use std::hint::black_box;

fn paper_capture() -> Vec<u8> {
    std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/paper-front-s0.json"
    ))
    .unwrap()
}

fn bench(c: &mut Criterion) {
    let body = paper_capture();
    let req: LocateRequest = api::decode_json(&body).unwrap();
    let scan: engine::Scan = req.scan.clone().unwrap().into_scan(None, "/scan").unwrap();
    let mut cfg = api::engine_config(&req.options(), Default::default());
    let mut g = c.benchmark_group("paper_capture");
    g.sample_size(60);
    g.bench_function("engine_fit", |b| {
        b.iter(|| engine::locate(black_box(&scan), &cfg).unwrap())
    });
    // the baseline in the same run: both wall planes fitted wide, as before
    // the port wall took the reference plane's fit (issue 11's <= 1 ms is
    // measured as engine_fit against this: 1.48 ms before)
    let mut unshared = cfg.clone();
    unshared.fit.share_reference_plane = false;
    let (a, b) = (
        engine::locate(&scan, &cfg).unwrap(),
        engine::locate(&scan, &unshared).unwrap(),
    );
    let moved = (0..3)
        .map(|i| (a.center_mm[i] - b.center_mm[i]).abs())
        .fold(0.0, f64::max);
    println!("engine_fit vs engine_fit_unshared: the centre moves by {moved:.2e} mm");
    assert!(moved <= 1e-3, "{moved}");
    g.bench_function("engine_fit_unshared", |b| {
        b.iter(|| engine::locate(black_box(&scan), &unshared).unwrap())
    });
    cfg.method = Method::Paper;
    g.bench_function("engine_paper", |b| {
        b.iter(|| engine::locate(black_box(&scan), &cfg).unwrap())
    });
    g.bench_function("floor_serde_parse", |b| {
        b.iter(|| serde_json::from_slice::<LocateRequest>(black_box(&body)).unwrap())
    });
    let mut cbor = Vec::new();
    ciborium::into_writer(&req, &mut cbor).unwrap();
    g.bench_function("floor_cbor_parse", |b| {
        b.iter(|| ciborium::from_reader::<LocateRequest, _>(black_box(&cbor[..])).unwrap())
    });
    g.bench_function("decode_cbor", |b| {
        b.iter(|| api::decode_cbor::<LocateRequest>(black_box(&cbor)).unwrap())
    });
    let cbor_f64 = minicbor_serde::to_vec(&req).unwrap();
    g.bench_function("decode_cbor_all_f64", |b| {
        b.iter(|| api::decode_cbor::<LocateRequest>(black_box(&cbor_f64)).unwrap())
    });
    g.bench_function("decode_json", |b| {
        b.iter(|| api::decode_json::<LocateRequest>(black_box(&body)).unwrap())
    });
    g.bench_function("decode_tracked_serde_path_to_error", |b| {
        b.iter(|| {
            let de = &mut serde_json::Deserializer::from_slice(black_box(&body));
            serde_path_to_error::deserialize::<_, LocateRequest>(de).unwrap()
        })
    });
    g.bench_function("parse_and_locate_fit", |b| {
        b.iter(|| api::locate_inline(black_box(&body), Default::default()).unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
