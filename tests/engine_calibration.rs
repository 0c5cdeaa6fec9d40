//! Is the confidence calibrated? Across many simulated scenes, the fraction
//! of centres within the tolerance must match the mean confidence, bin by
//! bin. Tolerances near the uncertainty make the bins informative.
//!
//! Two studies: the paper's rig with its variations (below), and the whole
//! operating envelope of issue 11 (`envelope_study`, seeds 10_000..15_000;
//! the edge model was tuned on seeds 1000..4000, never on these).

use portloc::engine::sim::{MountError, PaperPosition, Scene};
use portloc::engine::study::{self, BANDS_MM};
use portloc::engine::{self, LocateConfig, Reference};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

#[test]
fn confidence_matches_the_hit_rate() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2026);
    let tolerances = [0.1, 0.15, 0.2, 0.3, 0.45];
    let mut pairs: Vec<(f64, bool)> = Vec::new();
    let mut located = 0;
    let mut nse = [0.0f64; 3];
    let n_scenes = 120;
    for k in 0..n_scenes {
        let pos = [
            PaperPosition::Front,
            PaperPosition::YMinus50,
            PaperPosition::YPlus50,
        ][k % 3];
        let mut s = Scene::paper(pos);
        s.yaw_error_deg = rng.gen_range(-3.0..3.0);
        let r = rng.gen_range(15.0..25.0);
        s.port.as_mut().unwrap().radius_mm = r;
        s.rotations_per_layer = [1, 3, 5][rng.gen_range(0..3)];
        if rng.gen_bool(0.3) {
            s.behind_mm = None;
        }
        s.sensor.y_mm = s.wall_y_mm + rng.gen_range(250.0..450.0);
        // a calibrated rig: it declares small pose sigmas (the defaults are
        // an uncalibrated one's); the reference measures the yaw
        s.sensor.tilt_sigma_deg = 0.02;
        s.sensor.position_sigma_mm = 0.05;
        // the unknown tilt is drawn from the prior the request declares
        s.tilt_x_deg = Normal::new(0.0, s.sensor.tilt_sigma_deg)
            .unwrap()
            .sample(&mut rng);
        // and so is the optical centre's offset: a declared 0.05 mm that is
        // never drawn made the depth (world y, where it is most of the
        // variance) look 6 times overestimated
        let p = Normal::new(0.0, s.sensor.position_sigma_mm).unwrap();
        s.mount = MountError {
            offset_mm: [p.sample(&mut rng), p.sample(&mut rng), p.sample(&mut rng)],
            ..Default::default()
        };
        let scan = s.render(10_000 + k as u64);
        let truth = s.truth().unwrap();
        for &tol in &tolerances {
            let cfg = LocateConfig {
                window_deg: Some((152.0, 208.0)),
                radius_mm: Some(20.0),
                reference: Some(Reference {
                    window_deg: (170.0, 190.0),
                    ideal_deg: 180.0,
                }),
                tolerance_mm: tol,
                ..Default::default()
            };
            let cfg = LocateConfig {
                radius_mm: Some(r.round()),
                ..cfg
            };
            match engine::locate(&scan, &cfg) {
                Ok(l) => {
                    let e = (0..3)
                        .map(|i| (l.center_mm[i] - truth.center_mm[i]).powi(2))
                        .sum::<f64>()
                        .sqrt();
                    pairs.push((l.confidence, e <= tol));
                    if tol == tolerances[0] {
                        located += 1;
                        // normalised squared errors along world x (lateral here), y (depth) and z
                        for (i, acc) in nse.iter_mut().enumerate() {
                            *acc += (l.center_mm[i] - truth.center_mm[i]).powi(2)
                                / l.covariance[(i, i)];
                        }
                    }
                }
                Err(e) => panic!("scene {k}: {e}"),
            }
        }
    }
    let bins = [0.0, 0.2, 0.4, 0.6, 0.8, 0.95, 1.0001];
    println!("confidence bin   n   mean conf   hit rate");
    let mut worst: f64 = 0.0;
    for w in bins.windows(2) {
        let inb: Vec<&(f64, bool)> = pairs.iter().filter(|p| p.0 >= w[0] && p.0 < w[1]).collect();
        if inb.is_empty() {
            continue;
        }
        let mc = inb.iter().map(|p| p.0).sum::<f64>() / inb.len() as f64;
        let hr = inb.iter().filter(|p| p.1).count() as f64 / inb.len() as f64;
        println!(
            "[{:.2}, {:.2})  {:4}   {mc:.3}       {hr:.3}",
            w[0],
            w[1].min(1.0),
            inb.len(),
        );
        if inb.len() >= 40 {
            worst = worst.max((mc - hr).abs());
        }
    }
    let mc = pairs.iter().map(|p| p.0).sum::<f64>() / pairs.len() as f64;
    let hr = pairs.iter().filter(|p| p.1).count() as f64 / pairs.len() as f64;
    println!("all: n={} located={located}/{n_scenes} mean confidence {mc:.3}, hit rate {hr:.3}, worst bin gap {worst:.3}", pairs.len());
    let nse: Vec<f64> = nse.iter().map(|v| v / located as f64).collect();
    println!(
        "mean normalised squared error (1 when honest): x {:.2}, y {:.2}, z {:.2}",
        nse[0], nse[1], nse[2]
    );
    assert_eq!(located, n_scenes);
    assert!(
        (mc - hr).abs() <= 0.05,
        "mean confidence {mc} vs hit rate {hr}"
    );
    assert!(worst <= 0.12, "a bin is off by {worst}");
}

/// The operating envelope (issue 11): range 250-900 mm, radius 10-35 mm,
/// 1-5 rotations, 2-4 mm layers, 0.5-2.5 x the A1's noise, 30-90 % of the
/// mixed pixels dropped, with or without a surface behind, yaw error up to
/// ±5°, the port ±30 mm off the window's centre, tilt and offset drawn from
/// the declared sigmas; tolerances 0.5, 1 and 2 mm.
///
/// Seeds 10_000..15_000, never used for tuning (the edge model was tuned on
/// seeds 1000..4000). 5000 scenes, so that every range band holds 700 or
/// more: with 200 a band's ECE over 5 bins is itself ±0.02 from the draw
/// (seeds 0..1200 and 10_000..12_000 gave up to 0.057 and 0.068 for the
/// same model).
#[test]
fn envelope_study() {
    const FIRST: u64 = 10_000;
    const SCENES: u64 = 5000;
    // the scenes are independent: split them over the machine's cores
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()) as u64;
    let chunk = SCENES.div_ceil(threads);
    let records: Vec<study::Record> = std::thread::scope(|sc| {
        let parts: Vec<_> = (0..threads)
            .map(|k| {
                let lo = FIRST + k * chunk;
                let hi = (lo + chunk).min(FIRST + SCENES);
                sc.spawn(move || study::run(lo..hi))
            })
            .collect();
        parts.into_iter().flat_map(|p| p.join().unwrap()).collect()
    });
    println!("{}", study::report(&records));
    let all: Vec<&study::Record> = records.iter().collect();
    let s = study::summary(&all);
    assert_eq!(s.n, SCENES as usize);
    // a port wholly inside the scanned heights, 6 mm of wall above and
    // below, is found: at most 2 % refused
    assert!(
        s.refused as f64 <= 0.02 * s.n as f64,
        "{} of {} refused",
        s.refused,
        s.n
    );
    // calibrated overall, in every range band and at every tolerance:
    // ECE over 5 bins <= 0.05
    let mut groups: Vec<(String, Vec<&study::Record>)> = BANDS_MM
        .iter()
        .map(|&(lo, hi)| {
            let band: Vec<&study::Record> = records
                .iter()
                .filter(|r| r.range_mm >= lo && r.range_mm < hi)
                .collect();
            (format!("{lo}-{hi} mm"), band)
        })
        .collect();
    groups.push(("all".into(), all.clone()));
    for (name, band) in &groups {
        assert!(band.len() >= 500, "{name}: {} scenes", band.len());
        let b = study::summary(band);
        for (t, (_, ece)) in b.reliability.iter().enumerate() {
            assert!(
                *ece <= 0.05,
                "{name}, tolerance {} mm: ECE {ece:.3}",
                study::TOLERANCES_MM[t]
            );
        }
    }
    // confident answers are right: at most 5 % of confidence >= 0.9 miss
    for (t, &(n, missed)) in s.confident.iter().enumerate() {
        assert!(
            missed as f64 <= 0.05 * n as f64,
            "tolerance {} mm: {missed} of {n} confident answers missed",
            study::TOLERANCES_MM[t]
        );
    }
    // errors above 5 mm among answers with confidence >= 0.5 at 2 mm: none.
    // Of the four of before, three had a surface 4.8-7 sigma of range noise
    // behind the port, whose returns the fixed wall band took for wall
    // (edges.rs: close_behind_split); the last (seed 10377: nothing behind,
    // 776 mm, 2 rotations, 5.10 mm at confidence 0.545) took the edge sigmas
    // by background and the wall returns of every layer without edges
    // (FitParams): 2.14 mm at 0.85. 0 here, 0.2 expected by the answers' own
    // covariances; 0 on seeds 20000..45000 too (README, accuracy). The count
    // is a draw of rare events: a model whose covariances expect 0.2 may
    // show one.
    let (expected, sd) = s.confident_far_expected;
    let located = s.n - s.refused;
    println!(
        "errors above 5 mm with confidence >= 0.5 at 2 mm: {} of {located} ({expected:.1} expected, sigma {sd:.1})",
        s.confident_far_misses
    );
    assert!(
        s.confident_far_misses == 0,
        "{} errors above 5 mm at confidence >= 0.5 ({expected:.1} expected)",
        s.confident_far_misses
    );
    // far range: median 3D error <= 1 mm at >= 500 mm
    let far: Vec<&study::Record> = records.iter().filter(|r| r.range_mm >= 500.0).collect();
    let far_median = study::summary(&far).median_error_mm;
    println!(
        "median 3D error at ranges >= 500 mm: {far_median:.3} mm over {}",
        far.len()
    );
    assert!(far_median <= 1.0, "{far_median}");
}
