//! The fast path of a locate body's JSON (`api::fastjson`, through
//! `api::decode_locate`) against the plain serde decode (`api::decode_json`),
//! which stays the contract: for every input both accept or both refuse,
//! with the same value (numbers to the last bit, or within one unit in the
//! last place where serde_json's default parser is best-effort) and the
//! same problem.
//!
//! Inputs: the fixtures and the fuzz seed corpora, generated documents with
//! every field, number form and spacing the schema allows, and mutations of
//! them (bytes deleted, replaced and inserted).

use portloc::api::{self, BodyFormat};
use proptest::prelude::*;
use serde_json::Value;
use std::path::Path;

/// The same number: bit for bit, or of the same sign and within 8 units in
/// the last place (zeros of either sign are equal, as `==` has them;
/// serde_json's default parser is best-effort far from the
/// decimal point, e.g. 7.629313231327468e-199 for the correctly rounded
/// 7.6293132313274665e-199; `fastjson`'s unit tests check that the fast
/// path is correctly rounded). Counted in units in the last place, not
/// relative to the value: a subnormal has fewer bits, and one unit of
/// -7.0173979216819e-310 (the correctly rounded value, serde_json's
/// -7.01739792168188e-310) is 3e-14 of it.
fn close(a: f64, b: f64) -> bool {
    let units = (a.to_bits() as i64)
        .wrapping_sub(b.to_bits() as i64)
        .unsigned_abs();
    // `==` as before for the zeros: 0.0 and -0.0 are one number to it
    a == b || (a.is_sign_negative() == b.is_sign_negative() && units <= 8)
}

#[test]
fn close_counts_units_in_the_last_place() {
    let next = |x: f64, k: u64| f64::from_bits(x.to_bits() + k);
    for x in [
        1.0,
        7.6293132313274665e-199,
        3.5e300,
        -2.5,
        5e-324,
        -7.0173979216819e-310,
    ] {
        assert!(
            close(x, x) && close(x, next(x, 8)) && close(next(x, 8), x),
            "{x}"
        );
        assert!(!close(x, next(x, 9)), "{x}");
    }
    // the case proptest found: one unit apart, in a subnormal
    assert!(close(-7.0173979216819e-310, -7.01739792168188e-310));
    // a sign is never a rounding
    assert!(!close(5e-324, -5e-324) && close(0.0, -0.0));
    assert!(!close(1.0, 1.0 + 1e-9));
}

fn same_value(a: &Value, b: &Value) -> bool {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => close(x.as_f64().unwrap(), y.as_f64().unwrap()),
        (Value::Array(x), Value::Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(p, q)| same_value(p, q))
        }
        (Value::Object(x), Value::Object(y)) => {
            x.len() == y.len()
                && x.iter()
                    .all(|(k, v)| y.get(k).is_some_and(|w| same_value(v, w)))
        }
        _ => a == b,
    }
}

/// Both decoders on `doc`: the same outcome, or a description of the difference.
fn compare(doc: &[u8]) -> Result<bool, String> {
    let fast = api::decode_locate(BodyFormat::Json, doc);
    let slow = api::decode_json::<api::dto::LocateRequest>(doc);
    match (fast, slow) {
        (Ok(f), Ok(s)) => {
            let (f, s) = (
                serde_json::to_value(&f).unwrap(),
                serde_json::to_value(&s).unwrap(),
            );
            if same_value(&f, &s) {
                Ok(true)
            } else {
                Err(format!("values differ:\n fast {f}\n slow {s}"))
            }
        }
        (Err(f), Err(s)) => {
            let (f, s) = (
                serde_json::to_value(&f).unwrap(),
                serde_json::to_value(&s).unwrap(),
            );
            if f == s {
                Ok(false)
            } else {
                Err(format!("problems differ:\n fast {f}\n slow {s}"))
            }
        }
        (f, s) => Err(format!(
            "one accepts, one refuses: fast {:?}, slow {:?}",
            f.is_ok(),
            s.is_ok()
        )),
    }
}

/// Whether the fast path itself took `doc` (it did not fall back).
fn taken(doc: &[u8]) -> bool {
    api::fastjson::find_layers(doc, &[b"scan", b"layers"]).is_some()
}

#[test]
fn fixtures_and_fuzz_corpora_decode_alike() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut n = 0;
    let mut fast = 0;
    for dir in ["tests/fixtures", "fuzz/corpus/decode_locate"] {
        for e in std::fs::read_dir(root.join(dir)).unwrap() {
            let path = e.unwrap().path();
            if path.is_dir()
                || path
                    .extension()
                    .is_some_and(|x| x == "gz" || x == "csv" || x == "txt" || x == "sh")
            {
                continue;
            }
            let doc = std::fs::read(&path).unwrap();
            if let Err(e) = compare(&doc) {
                panic!("{}: {e}", path.display());
            }
            n += 1;
            fast += taken(&doc) as usize;
        }
    }
    println!("{n} documents decode alike; the fast path took {fast}");
    assert!(n >= 40 && fast >= 10, "{n} documents, {fast} fast");
}

/// A number as a client might write it, with the value it means.
fn number() -> impl Strategy<Value = String> {
    prop_oneof![
        (0u32..23040).prop_map(|k| format!("{}", k as f64 / 64.0)),
        (0u32..40000).prop_map(|k| format!("{}", k as f64 / 4.0)),
        (-5000i64..5000).prop_map(|k| k.to_string()),
        any::<f64>()
            .prop_filter("finite", |v| v.is_finite())
            .prop_map(|v| format!("{v}")),
        any::<f64>()
            .prop_filter("finite", |v| v.is_finite())
            .prop_map(|v| format!("{v:e}")),
        (-99999i64..99999, -30i32..30).prop_map(|(m, e)| format!("{m}E{e:+}")),
        (0u64..u64::MAX).prop_map(|v| v.to_string()),
        Just("-0".to_string()),
        Just("-0.0".to_string()),
        Just("0.000000000000000000000123456789".to_string()),
        Just("123456789012345678901234567890".to_string()),
    ]
}

fn ws() -> impl Strategy<Value = &'static str> {
    prop_oneof![4 => Just(""), 1 => Just(" "), 1 => Just("\n  "), 1 => Just("\t\r\n")]
}

fn array(items: Vec<String>, sep: &str) -> String {
    format!("[{sep}{}{sep}]", items.join(&format!("{sep},{sep}")))
}

fn layer() -> impl Strategy<Value = String> {
    (1usize..12)
        .prop_flat_map(|n| {
            (
                number(),
                prop::collection::vec(number(), n),
                prop::collection::vec(prop_oneof![5 => number(), 1 => Just("null".to_string())], n),
                prop_oneof![
                    Just(None),
                    Just(Some("null".to_string())),
                    prop::collection::vec(0u32..=65535, n)
                        .prop_map(|q| Some(array(q.iter().map(u32::to_string).collect(), ""))),
                ],
                ws(),
                any::<bool>(),
            )
        })
        .prop_map(|(z, a, d, q, sp, reorder)| {
            let mut fields = vec![
                format!("\"z_mm\"{sp}:{sp}{z}"),
                format!("\"angle_deg\":{}", array(a, sp)),
                format!("\"distance_mm\":{sp}{}", array(d, sp)),
            ];
            if let Some(q) = q {
                fields.push(format!("\"quality\":{q}"));
            }
            if reorder {
                fields.reverse();
            }
            format!("{{{sp}{}{sp}}}", fields.join(","))
        })
}

fn request() -> impl Strategy<Value = String> {
    (
        prop::collection::vec(layer(), 0..6),
        any::<bool>(),
        prop_oneof![Just(""), Just(",\"tolerance_mm\":2"), Just(",\"method\":\"paper\""), Just(",\"port\":{\"window_deg\":[60,120]},\"reference\":{\"window_deg\":[150, 210], \"normal_deg\": 0}")],
        ws(),
        any::<bool>(),
    )
        .prop_map(|(layers, sensor_first, extra, sp, scan_last)| {
            let sensor = "\"sensor\":{\"x_mm\":302,\"y_mm\":305.5,\"yaw_deg\":90,\"angle_direction\":\"cw\",\"tilt_sigma_deg\":0.2}";
            let layers = format!("\"layers\":{sp}{}", array(layers, sp));
            let scan = if sensor_first {
                format!("{{{sensor},{sp}{layers}}}")
            } else {
                format!("{{{layers},{sensor}}}")
            };
            if scan_last {
                format!("{{{}\"scan\":{scan}{sp}}}{sp}", extra.trim_start_matches(',').to_string() + if extra.is_empty() { "" } else { "," })
            } else {
                format!("{sp}{{\"scan\":{sp}{scan}{extra}}}")
            }
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(400))]

    #[test]
    fn generated_requests_decode_alike_and_fast(doc in request()) {
        let got = compare(doc.as_bytes());
        prop_assert!(got.is_ok(), "{}\n{doc}", got.unwrap_err());
        // every well-formed document of the schema takes the fast path,
        // unless one of its numbers is out of f64's range (serde refuses it)
        prop_assert!(taken(doc.as_bytes()) || got == Ok(false), "{doc}");
    }

    #[test]
    fn mutated_requests_decode_alike(
        doc in request(),
        edits in prop::collection::vec((any::<prop::sample::Index>(), 0u8..3, prop::sample::select(b"{}[],:\"0123456789.-eEnul \\xz".to_vec())), 1..4),
    ) {
        let mut bytes = doc.into_bytes();
        for (at, op, c) in edits {
            let i = at.index(bytes.len().max(1)).min(bytes.len());
            match op {
                0 if i < bytes.len() => { bytes.remove(i); }
                1 if i < bytes.len() => bytes[i] = c,
                _ => bytes.insert(i, c),
            }
        }
        let got = compare(&bytes);
        prop_assert!(got.is_ok(), "{}\n{}", got.unwrap_err(), String::from_utf8_lossy(&bytes));
    }
}

/// A body long enough to be read by two threads (the paper capture,
/// 0.94 MiB), with one byte changed near where the second thread starts
/// or anywhere: both decoders agree every time.
#[test]
fn a_long_body_split_between_two_threads_decodes_alike() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let doc = std::fs::read(root.join("tests/fixtures/paper-front-s0.json")).unwrap();
    assert!(taken(&doc));
    assert_eq!(compare(&doc), Ok(true));
    let mid = doc.len() / 2;
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(11);
    let mut accepted = 0;
    for k in 0..60 {
        let mut bytes = doc.clone();
        let at = if k % 2 == 0 {
            mid - 4000 + rand::Rng::gen_range(&mut rng, 0..16000)
        } else {
            rand::Rng::gen_range(&mut rng, 0..doc.len())
        };
        let c = b"{}[],:\"0.-en \\x"[rand::Rng::gen_range(&mut rng, 0..15)];
        match k % 3 {
            0 => bytes[at] = c,
            1 => {
                bytes.remove(at);
            }
            _ => bytes.insert(at, c),
        }
        match compare(&bytes) {
            Ok(ok) => accepted += ok as usize,
            Err(e) => panic!("edit {k} at byte {at} ({:?}): {e}", c as char),
        }
    }
    println!("{accepted} of 60 edited bodies still decode");
}
