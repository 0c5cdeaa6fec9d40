//! The result record of `POST /v1/locate`, timed piece by piece on the scan
//! of a locate request (default: the paper capture): the stored form of
//! the scan encoded and decoded, the answer and the request as JSON values,
//! and `Storage::put_result` (the checks, the compressed answer and the
//! INSERT) into an SQLite data dir in a fresh temporary directory, with and
//! without waiting for the disk. Prints the stored size and the median of
//! each, for `bench/store-size`'s and `bench/run`'s figures and by hand:
//!
//! `cargo run --release --example store_codec -- [IN.json] [ROUNDS]`
//!
//! The encoding runs on the request path of `POST /v1/locate` (under the
//! locate slot, on a blocking thread beside the engine); the rest is the
//! server's `record` stage.

use portloc::api;
use portloc::storage::{
    EncodedScan, NewResult, SqliteStorage, Storage, StorageOptions, StoredScan,
};
use std::time::Instant;

fn median_us(mut t: Vec<f64>) -> f64 {
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let input = args
        .first()
        .map_or("tests/fixtures/paper-front-s0.json", String::as_str);
    let rounds: usize = args.get(1).and_then(|r| r.parse().ok()).unwrap_or(200);
    let json = std::fs::read(input).expect("read the JSON body");
    let mut req: portloc::api::dto::LocateRequest =
        portloc::api::decode_json(&json).expect("a locate request");
    let scan = req
        .scan
        .take()
        .expect("an inline scan")
        .into_scan(None, "/scan")
        .expect("a scan");
    let mut encode = Vec::with_capacity(rounds);
    let mut decode = Vec::with_capacity(rounds);
    let mut stored = 0;
    for _ in 0..rounds {
        let t = Instant::now();
        let e = EncodedScan::encode(&scan);
        encode.push(t.elapsed().as_secs_f64() * 1e6);
        stored = e.as_bytes().len();
        let s = StoredScan::from(e);
        let t = Instant::now();
        let back = s.decode().expect("decodes");
        decode.push(t.elapsed().as_secs_f64() * 1e6);
        assert_eq!(back.sample_count(), scan.sample_count());
    }
    let (values, put, put_fsync) = record(&req, &scan, rounds);
    println!(
        "{{\"input\": {input:?}, \"json_bytes\": {}, \"samples\": {}, \"stored_bytes\": {stored}, \
         \"encode_us_median\": {:.0}, \"decode_us_median\": {:.0}, \"values_us_median\": {values:.0}, \
         \"put_result_us_median\": {put:.0}, \"put_result_fsync_us_median\": {put_fsync:.0}, \"rounds\": {rounds}}}",
        json.len(),
        scan.sample_count(),
        median_us(encode),
        median_us(decode)
    );
}

/// The record after the engine: the answer and the request as JSON values,
/// then `put_result`, relaxed and with `results_fsync`; medians, µs.
fn record(
    req: &portloc::api::dto::LocateRequest,
    scan: &portloc::engine::Scan,
    rounds: usize,
) -> (f64, f64, f64) {
    let answer = api::locate(scan, &req.options(), Default::default()).expect("a port");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let dir = tempfile::tempdir().expect("a temporary directory");
    let mut values = Vec::with_capacity(rounds);
    let mut put = [Vec::with_capacity(rounds), Vec::with_capacity(rounds)];
    for (k, fsync) in [false, true].into_iter().enumerate() {
        let opts = StorageOptions {
            results_fsync: fsync,
            ..Default::default()
        };
        let storage = rt
            .block_on(SqliteStorage::open_with(
                dir.path().join(format!("fsync-{fsync}")),
                opts,
            ))
            .expect("open the storage");
        for _ in 0..rounds {
            let t = Instant::now();
            let response = serde_json::to_value(&answer).unwrap();
            let request = serde_json::to_value(req).unwrap();
            values.push(t.elapsed().as_secs_f64() * 1e6);
            let new = NewResult {
                source: "locate".into(),
                job_id: None,
                position_label: None,
                position_index: None,
                capture_id: None,
                request,
                scan: Some(EncodedScan::encode(scan)),
                outcome: "found".into(),
                response,
                confidence: Some(answer.confidence),
                engine_us: Some(answer.diagnostics.engine_us),
                total_us: Some(1),
            };
            let t = Instant::now();
            rt.block_on(storage.put_result(new)).expect("stored");
            put[k].push(t.elapsed().as_secs_f64() * 1e6);
        }
    }
    let [relaxed, fsync] = put;
    (median_us(values), median_us(relaxed), median_us(fsync))
}
