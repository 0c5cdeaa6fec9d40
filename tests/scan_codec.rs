//! The stored form of a scan on real fixtures: it decodes to the scan bit
//! for bit, and the locate answer from the decoded scan is the original's,
//! exactly, also for values off the sensor's 1/64° and 0.25 mm grids.

mod common;
use common::*;
use portloc::api::dto::{LocateRequest, MethodDto};
use portloc::api::{self, dto::LocateOptions};
use portloc::engine::{Scan, ScanLimits};
use portloc::storage::{EncodedScan, StoredScan};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};

fn request(name: &str) -> (Scan, LocateOptions) {
    let mut req: LocateRequest = api::decode_json(&fixture(name)).unwrap();
    let scan: Scan = req
        .scan
        .take()
        .expect("an inline scan")
        .into_scan(None, "/scan")
        .unwrap();
    (scan, req.options())
}

fn round_trip(scan: &Scan) -> Scan {
    StoredScan::from(EncodedScan::encode(scan))
        .decode()
        .expect("decodes")
}

/// The answer (or the problem) as JSON, without the engine's run time.
fn answer(scan: &Scan, opts: &LocateOptions) -> serde_json::Value {
    match api::locate(scan, opts, ScanLimits::default()) {
        Ok(r) => {
            let mut v = serde_json::to_value(r).unwrap();
            v["diagnostics"]
                .as_object_mut()
                .unwrap()
                .remove("engine_us");
            v
        }
        Err(p) => serde_json::to_value(p).unwrap(),
    }
}

fn same_bits(a: &Scan, b: &Scan) -> bool {
    let f = |x: &[f64], y: &[f64]| {
        x.len() == y.len() && x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits())
    };
    a.sensor == b.sensor
        && a.rotations.len() == b.rotations.len()
        && a.rotations.iter().zip(&b.rotations).all(|(r, s)| {
            r.z_mm.to_bits() == s.z_mm.to_bits()
                && f(&r.angle_deg, &s.angle_deg)
                && f(&r.distance_mm, &s.distance_mm)
                && r.quality == s.quality
        })
}

#[test]
fn fixtures_decode_bit_for_bit_with_the_same_answer_by_both_methods() {
    for name in [
        "paper-front-s0",
        "ccw",
        "coarse-layers",
        "one-rotation",
        "tilt",
        "no-port",
        "paper-y+50-s3",
    ] {
        let (scan, opts) = request(name);
        let back = round_trip(&scan);
        assert!(same_bits(&scan, &back), "{name}");
        for method in [MethodDto::Fit, MethodDto::Paper] {
            let opts = LocateOptions {
                method: Some(method),
                ..opts.clone()
            };
            assert_eq!(
                answer(&scan, &opts),
                answer(&back, &opts),
                "{name} {method:?}"
            );
        }
    }
}

/// The paper capture's stored form is what the data-directory goal needs.
#[test]
fn the_paper_capture_is_stored_in_under_128_kib() {
    let json = fixture("paper-front-s0");
    let (scan, _) = request("paper-front-s0");
    let stored = EncodedScan::encode(&scan).into_bytes().len();
    println!(
        "paper-front-s0: {} bytes of JSON, {stored} bytes stored ({:.1} %)",
        json.len(),
        100.0 * stored as f64 / json.len() as f64
    );
    assert!(stored <= 128 * 1024, "{stored} bytes");
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(12))]

    /// Off-grid angles and distances (the sensor's values moved by a random
    /// fraction of an ulp-scale to sub-millimetre amount) still decode bit
    /// for bit, and locate to the same answer.
    #[test]
    fn off_grid_scans_locate_the_same_after_a_round_trip(seed in any::<u64>(), scale_exp in -40i32..0) {
        let (mut scan, opts) = request("paper-front-s1");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let scale = 2f64.powi(scale_exp);
        for r in &mut scan.rotations {
            r.z_mm += rng.gen_range(-scale..scale);
            for a in &mut r.angle_deg {
                *a = (*a + rng.gen_range(-scale..scale) / 64.0).clamp(0.0, 360.0);
            }
            for d in &mut r.distance_mm {
                if *d > 0.0 {
                    *d += rng.gen_range(-scale..scale);
                }
            }
        }
        let back = round_trip(&scan);
        prop_assert!(same_bits(&scan, &back));
        prop_assert_eq!(answer(&scan, &opts), answer(&back, &opts));
    }
}
