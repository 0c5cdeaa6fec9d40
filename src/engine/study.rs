//! The random-scene study of the operating envelope: simulated scenes
//! ([`Scene::envelope`]) located as a client would, against their truth.
//! Pure and deterministic per seed; `tests/engine_calibration.rs` asserts
//! on it and `examples/reliability.rs` draws its diagram.

use super::fit::FitParams;
use super::metrics as figures;
use super::sim::Scene;
use super::{locate, LocateConfig, LocateError, Reference};
use figures::{reliability, ReliabilityBin};
use std::ops::Range;

/// The tolerances the study asks about (mm).
pub const TOLERANCES_MM: [f64; 3] = [0.5, 1.0, 2.0];

/// The range bands of the tables (mm).
pub const BANDS_MM: [(f64, f64); 4] = [
    (250.0, 400.0),
    (400.0, 500.0),
    (500.0, 700.0),
    (700.0, 900.0),
];

/// One scene's outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    pub seed: u64,
    pub range_mm: f64,
    pub radius_mm: f64,
    pub rotations: usize,
    /// A surface behind the port (else the hole is read from missing returns).
    pub behind: bool,
    /// The 3D error (mm) and the confidence at each of [`TOLERANCES_MM`],
    /// or why no port was found.
    pub outcome: Result<(f64, [f64; 3]), String>,
    /// Each world axis's squared error over its variance (1 when honest).
    pub normalised_sq_error: Option<[f64; 3]>,
    /// The answer's own probability of an error above 5 mm.
    pub p_beyond_5mm: Option<f64>,
}

/// The request a client sends for an envelope scene: the paper rig's
/// window and reference, the declared radius, the given tolerance.
pub fn envelope_config(nominal_radius_mm: f64, tolerance_mm: f64) -> LocateConfig {
    LocateConfig {
        window_deg: Some((152.0, 208.0)),
        radius_mm: Some(nominal_radius_mm),
        reference: Some(Reference {
            window_deg: (170.0, 190.0),
            ideal_deg: 180.0,
        }),
        tolerance_mm,
        ..Default::default()
    }
}

/// Locates the envelope scenes of `seeds` (one locate per scene; the
/// confidence at the other tolerances is the same covariance's).
pub fn run(seeds: Range<u64>) -> Vec<Record> {
    run_with(seeds, &FitParams::default())
}

/// [`run`] with other fit parameters (for tuning them on other seeds).
pub fn run_with(seeds: Range<u64>, params: &FitParams) -> Vec<Record> {
    seeds
        .map(|seed| {
            let e = Scene::envelope(seed);
            let scan = e.scene.render(seed);
            let truth = e.scene.truth().expect("envelope scenes have a port");
            let cfg = LocateConfig {
                fit: params.clone(),
                ..envelope_config(e.nominal_radius_mm, TOLERANCES_MM[0])
            };
            let mut nse = None;
            let mut beyond = None;
            let outcome = match locate(&scan, &cfg) {
                Ok(l) => {
                    nse = Some([0, 1, 2].map(|i| {
                        (l.center_mm[i] - truth.center_mm[i]).powi(2) / l.covariance[(i, i)]
                    }));
                    let err = (0..3)
                        .map(|i| (l.center_mm[i] - truth.center_mm[i]).powi(2))
                        .sum::<f64>()
                        .sqrt();
                    let conf =
                        TOLERANCES_MM.map(|t| super::prob::prob_within_ball(&l.covariance, t));
                    beyond = Some(1.0 - super::prob::prob_within_ball(&l.covariance, 5.0));
                    Ok((err, conf))
                }
                Err(LocateError::PortNotFound(why)) => Err(why.to_string()),
                Err(other) => Err(other.to_string()),
            };
            Record {
                seed,
                range_mm: e.range_mm,
                radius_mm: truth.radius_mm,
                rotations: e.scene.rotations_per_layer,
                behind: e.scene.behind_mm.is_some(),
                outcome,
                normalised_sq_error: nse,
                p_beyond_5mm: beyond,
            }
        })
        .collect()
}

/// The (confidence, hit) pairs of the located records at tolerance index `t`.
pub fn pairs(records: &[&Record], t: usize) -> Vec<(f64, bool)> {
    records
        .iter()
        .filter_map(|r| r.outcome.as_ref().ok())
        .map(|(e, c)| (c[t], *e <= TOLERANCES_MM[t]))
        .collect()
}

/// The figures of a set of records.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    pub n: usize,
    pub refused: usize,
    pub median_error_mm: f64,
    pub max_error_mm: f64,
    /// Per tolerance: the reliability table over 5 bins and its ECE.
    pub reliability: Vec<(Vec<ReliabilityBin>, f64)>,
    /// Per tolerance: answers with confidence >= 0.9, and how many missed.
    pub confident: Vec<(usize, usize)>,
    /// Per tolerance: how many of those misses the answers' own
    /// confidences expect (the sum of 1 - confidence).
    pub confident_expected: Vec<f64>,
    /// Answers with confidence >= 0.5 at 2 mm whose error exceeds 5 mm.
    pub confident_far_misses: usize,
    /// How many of those the answers' own covariances expect, and the
    /// binomial sigma of that count.
    pub confident_far_expected: (f64, f64),
}

pub fn summary(records: &[&Record]) -> Summary {
    let mut errs: Vec<f64> = records
        .iter()
        .filter_map(|r| r.outcome.as_ref().ok().map(|o| o.0))
        .collect();
    errs.sort_by(|a, b| a.total_cmp(b));
    let reliability_t: Vec<_> = (0..TOLERANCES_MM.len())
        .map(|t| reliability(&pairs(records, t), 5))
        .collect();
    let confident = (0..TOLERANCES_MM.len())
        .map(|t| {
            let p = pairs(records, t);
            let c: Vec<_> = p.iter().filter(|x| x.0 >= 0.9).collect();
            (c.len(), c.iter().filter(|x| !x.1).count())
        })
        .collect();
    let confident_expected = (0..TOLERANCES_MM.len())
        .map(|t| {
            pairs(records, t)
                .iter()
                .filter(|x| x.0 >= 0.9)
                .map(|x| 1.0 - x.0)
                .sum()
        })
        .collect();
    Summary {
        n: records.len(),
        confident_expected,
        refused: records.iter().filter(|r| r.outcome.is_err()).count(),
        median_error_mm: errs.get(errs.len() / 2).copied().unwrap_or(f64::NAN),
        max_error_mm: errs.last().copied().unwrap_or(f64::NAN),
        reliability: reliability_t,
        confident,
        confident_far_misses: records
            .iter()
            .filter_map(|r| r.outcome.as_ref().ok())
            .filter(|(e, c)| c[2] >= 0.5 && *e > 5.0)
            .count(),
        confident_far_expected: {
            let p: Vec<f64> = records
                .iter()
                .filter(|r| r.outcome.as_ref().is_ok_and(|(_, c)| c[2] >= 0.5))
                .filter_map(|r| r.p_beyond_5mm)
                .collect();
            (
                p.iter().sum(),
                p.iter().map(|q| q * (1.0 - q)).sum::<f64>().sqrt(),
            )
        },
    }
}

/// The study as text: per range band and overall, the refusals, errors,
/// ECE and confident misses per tolerance, then the reliability tables.
pub fn report(records: &[Record]) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let mut groups: Vec<(String, Vec<&Record>)> = BANDS_MM
        .iter()
        .map(|&(lo, hi)| {
            (
                format!("{lo:.0}-{hi:.0} mm"),
                records
                    .iter()
                    .filter(|r| r.range_mm >= lo && r.range_mm < hi)
                    .collect(),
            )
        })
        .collect();
    groups.push(("all".into(), records.iter().collect()));
    let _ = writeln!(
        out,
        "band          n  refused  median/max error mm   ECE 0.5/1/2 mm        conf>=0.9 misses 0.5/1/2"
    );
    for (name, rs) in &groups {
        let s = summary(rs);
        let _ = writeln!(
            out,
            "{name:<12} {:3}  {:3}      {:6.3} / {:6.3}      {:.3} {:.3} {:.3}     {}/{} {}/{} {}/{}",
            s.n,
            s.refused,
            s.median_error_mm,
            s.max_error_mm,
            s.reliability[0].1,
            s.reliability[1].1,
            s.reliability[2].1,
            s.confident[0].1,
            s.confident[0].0,
            s.confident[1].1,
            s.confident[1].0,
            s.confident[2].1,
            s.confident[2].0,
        );
    }
    let all = summary(&records.iter().collect::<Vec<_>>());
    let far: Vec<&Record> = records.iter().filter(|r| r.range_mm >= 500.0).collect();
    let _ = writeln!(
        out,
        "errors above 5 mm with confidence >= 0.5 at 2 mm: {} ({:.1} expected, sigma {:.1}); median 3D error at ranges >= 500 mm: {:.3} mm over {}",
        all.confident_far_misses,
        all.confident_far_expected.0,
        all.confident_far_expected.1,
        summary(&far).median_error_mm,
        far.len()
    );
    let _ = writeln!(
        out,
        "misses among confidence >= 0.9 at 0.5 / 1 / 2 mm: {} / {} / {}, their confidences expect {:.1} / {:.1} / {:.1}",
        all.confident[0].1,
        all.confident[1].1,
        all.confident[2].1,
        all.confident_expected[0],
        all.confident_expected[1],
        all.confident_expected[2]
    );
    let behind: Vec<&Record> = records.iter().filter(|r| r.behind).collect();
    let open: Vec<&Record> = records.iter().filter(|r| !r.behind).collect();
    let by_surface = [
        ("a surface behind".to_string(), behind),
        ("nothing behind".to_string(), open),
    ];
    for (name, rs) in groups.iter().chain(&by_surface) {
        let v: Vec<[f64; 3]> = rs.iter().filter_map(|r| r.normalised_sq_error).collect();
        let m = |i: usize| v.iter().map(|x| x[i]).sum::<f64>() / v.len().max(1) as f64;
        let _ = writeln!(
            out,
            "{name}: mean normalised squared error x {:.2}, y {:.2}, z {:.2} (1 when honest)",
            m(0),
            m(1),
            m(2)
        );
    }
    for (name, rs) in &groups {
        let s = summary(rs);
        for (t, (table, ece)) in s.reliability.iter().enumerate() {
            let _ = write!(out, "{name} tol {} mm (ECE {ece:.3}):", TOLERANCES_MM[t]);
            for b in table {
                let _ = write!(
                    out,
                    "  [{:.1},{:.1}) n={} conf={:.2} hit={:.2}",
                    b.lo, b.hi, b.n, b.mean_confidence, b.hit_rate
                );
            }
            out.push('\n');
        }
    }
    for r in records {
        if let Ok((e, c)) = &r.outcome {
            if *e > 5.0 {
                let _ = writeln!(
                    out,
                    "error above 5 mm: seed {} (range {:.0} mm, radius {:.1} mm, {} rotations): {e:.2} mm, confidence {:.3} at 2 mm",
                    r.seed, r.range_mm, r.radius_mm, r.rotations, c[2]
                );
            }
        }
        if let Err(why) = &r.outcome {
            let _ = writeln!(
                out,
                "refused seed {} (range {:.0} mm, radius {:.1} mm, {} rotations): {why}",
                r.seed, r.range_mm, r.radius_mm, r.rotations
            );
        }
    }
    out
}
