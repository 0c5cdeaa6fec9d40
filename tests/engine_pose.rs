//! The pose's own uncertainty: an uncalibrated rig is uncertain, a
//! reference measures its yaw, and a mounting correction (a calibration)
//! makes it exact again. Numbers against the simulator's ground truth.

use portloc::engine::sim::{MountError, PaperPosition, Scene};
use portloc::engine::{
    self, LocateConfig, Location, MountCorrection, Reference, UncertaintySource,
};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

fn paper_cfg(reference: bool, tolerance_mm: f64) -> LocateConfig {
    LocateConfig {
        window_deg: Some((152.0, 208.0)),
        radius_mm: Some(20.0),
        reference: reference.then_some(Reference {
            window_deg: (170.0, 190.0),
            ideal_deg: 180.0,
        }),
        tolerance_mm,
        ..Default::default()
    }
}

fn error_mm(l: &Location, s: &Scene) -> f64 {
    let t = s.truth().unwrap();
    (0..3)
        .map(|i| (l.center_mm[i] - t.center_mm[i]).powi(2))
        .sum::<f64>()
        .sqrt()
}

fn share(l: &Location, src: UncertaintySource) -> Option<f64> {
    l.uncertainty
        .as_ref()
        .unwrap()
        .sigmas_mm()
        .into_iter()
        .find(|x| x.0 == src)
        .map(|x| x.1)
}

/// The README's simulated scene (`portloc simulate`: a 2.5° yaw error)
/// located without its reference: the yaw prior dominates and says so.
#[test]
fn newcomer_without_reference_is_uncertain_and_says_why() {
    let s = Scene::paper(PaperPosition::Front);
    let scan = s.render(0);
    let l = engine::locate(&scan, &paper_cfg(false, 5.0)).unwrap();
    let e = error_mm(&l, &s);
    println!(
        "no reference: error {e:.2} mm, confidence {:.3}, uncertainty {:.2} mm, budget {:?}",
        l.confidence,
        l.uncertainty_mm,
        l.uncertainty.as_ref().unwrap().sigmas_mm()
    );
    assert!((12.0..16.0).contains(&e), "{e}");
    let b = l.uncertainty.as_ref().unwrap();
    assert_eq!(b.dominant(), UncertaintySource::YawPrior);
    // 1° of yaw at the wall's 305 mm: 5.3 mm sideways
    let yaw = share(&l, UncertaintySource::YawPrior).unwrap();
    assert!((5.0..5.7).contains(&yaw), "{yaw}");
    assert!(share(&l, UncertaintySource::Reference).is_none());
    // the answer is far from sure: the 13 mm error is a 2.5-sigma yaw of 1°
    assert!(l.uncertainty_mm > 5.0, "{}", l.uncertainty_mm);
    assert!(l.confidence < 0.7, "{}", l.confidence);
    // a tighter tolerance is accordingly less likely
    let l1 = engine::locate(&scan, &paper_cfg(false, 1.0)).unwrap();
    assert!(l1.confidence < 0.15, "{}", l1.confidence);

    // With the reference the yaw is measured: confident, and right.
    let l = engine::locate(&scan, &paper_cfg(true, 5.0)).unwrap();
    let e = error_mm(&l, &s);
    println!(
        "reference: error {e:.2} mm, confidence {:.3}, budget {:?}",
        l.confidence,
        l.uncertainty.as_ref().unwrap().sigmas_mm()
    );
    assert!(e < 1.0, "{e}");
    assert!(l.confidence > 0.99, "{}", l.confidence);
    assert!(share(&l, UncertaintySource::YawPrior).is_none());
    assert!(share(&l, UncertaintySource::Reference).unwrap() < 0.5);
}

/// Uncalibrated rigs drawn from the default priors (yaw 1°, tilt 0.2°,
/// position 1 mm) and located without a reference: the confidence at 5 mm
/// is the hit rate. Seeds apart from every other study.
#[test]
fn default_priors_are_honest_without_reference() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(31_337);
    let n = 48;
    let (mut conf, mut hits) = (0.0, 0usize);
    for k in 0..n {
        let mut s = Scene::paper(PaperPosition::Front);
        let p = s.sensor.clone();
        s.yaw_error_deg = Normal::new(0.0, p.yaw_sigma_deg).unwrap().sample(&mut rng);
        let n_pos = Normal::new(0.0, p.position_sigma_mm).unwrap();
        s.mount = MountError {
            offset_mm: [0, 1, 2].map(|_| n_pos.sample(&mut rng)),
            // a 2D tilt of sigma t per axis: Rayleigh magnitude, any direction
            tilt_deg: p.tilt_sigma_deg * (-2.0 * (1.0 - rng.gen::<f64>()).ln()).sqrt(),
            tilt_dir_deg: rng.gen_range(0.0..360.0),
        };
        s.sensor.y_mm = rng.gen_range(280.0..420.0);
        let scan = s.render(70_000 + k);
        let l = engine::locate(&scan, &paper_cfg(false, 5.0)).unwrap();
        conf += l.confidence;
        hits += usize::from(error_mm(&l, &s) <= 5.0);
    }
    let (mc, hr) = (conf / n as f64, hits as f64 / n as f64);
    println!("mean confidence {mc:.3}, hit rate {hr:.3} over {n} rigs");
    // binomial sd of the hit rate at n = 48 is about 0.07
    assert!((mc - hr).abs() <= 0.15, "confidence {mc} vs hit rate {hr}");
}

const OFFSET: [f64; 3] = [1.2, -0.9, 1.4];
const TILT_DEG: f64 = 0.25;
const TILT_DIR_DEG: f64 = 30.0;

/// The installer's rig of issue 10: offsets 1.2 / -0.9 / 1.4 mm, tilt
/// 0.25°, yaw error 1.5°, a reference window; twelve slide positions.
fn installer_rig(k: usize) -> Scene {
    let mut s = Scene::paper(PaperPosition::Front);
    s.yaw_error_deg = 1.5;
    s.mount = MountError {
        offset_mm: OFFSET,
        tilt_deg: TILT_DEG,
        tilt_dir_deg: TILT_DIR_DEG,
    };
    s.sensor.x_mm = 305.0 + [-60.0, -20.0, 20.0, 60.0][k % 4];
    s.sensor.y_mm = [300.0, 380.0, 460.0][k / 4];
    s.back_wall_y_mm = Some(s.sensor.y_mm + 1100.0);
    s
}

#[test]
fn mounting_errors_are_uncertain_under_the_nominal_pose() {
    let mut worst_confident_miss = 0;
    for k in 0..12 {
        let s = installer_rig(k);
        let scan = s.render(80_000 + k as u64);
        let l = engine::locate(&scan, &paper_cfg(true, 1.0)).unwrap();
        let e = error_mm(&l, &s);
        println!(
            "position {k}: error {e:.2} mm, confidence {:.3} at 1 mm, dominant {:?}",
            l.confidence,
            l.uncertainty.as_ref().unwrap().dominant()
        );
        assert!((1.0..2.5).contains(&e), "position {k}: {e}");
        // honest: no longer 1.00 at 1 mm; at most a fair chance
        assert!(l.confidence < 0.5, "position {k}: {}", l.confidence);
        if e > 1.0 && l.confidence >= 0.9 {
            worst_confident_miss += 1;
        }
    }
    assert_eq!(worst_confident_miss, 0);
}

/// The same rig located with its true correction: the simulator's mounting
/// error and the engine's pose model are one convention.
#[test]
fn the_true_correction_makes_the_rig_exact() {
    let truth = MountError {
        offset_mm: OFFSET,
        tilt_deg: TILT_DEG,
        tilt_dir_deg: TILT_DIR_DEG,
    }
    .correction(1.5);
    // the same positions with a perfect mount: the fit's own error
    let (mut sq_corrected, mut sq_clean, mut worst) = (0.0, 0.0, 0.0f64);
    for k in 0..12 {
        let s = installer_rig(k);
        let scan = s.render(80_000 + k as u64);
        // with a reference the correction's yaw is superseded by the measurement
        let with_ref = LocateConfig {
            mount: Some(truth),
            ..paper_cfg(true, 1.0)
        };
        let e_ref = error_mm(&engine::locate(&scan, &with_ref).unwrap(), &s);
        // without one, the correction's yaw is the rig's yaw error
        let no_ref = LocateConfig {
            mount: Some(truth),
            ..paper_cfg(false, 1.0)
        };
        let e_nominal = error_mm(&engine::locate(&scan, &no_ref).unwrap(), &s);
        let mut clean = s.clone();
        clean.mount = MountError::default();
        let e_clean = error_mm(
            &engine::locate(&clean.render(80_000 + k as u64), &paper_cfg(true, 1.0)).unwrap(),
            &clean,
        );
        println!("position {k}: error with the correction {e_ref:.3} mm (reference), {e_nominal:.3} mm (nominal yaw + dyaw); a perfect mount {e_clean:.3} mm");
        sq_corrected += e_ref * e_ref + e_nominal * e_nominal;
        sq_clean += 2.0 * e_clean * e_clean;
        worst = worst.max(e_ref).max(e_nominal);
    }
    let (rms, rms_clean) = ((sq_corrected / 24.0).sqrt(), (sq_clean / 24.0).sqrt());
    println!("RMS with the true correction {rms:.3} mm, with a perfect mount {rms_clean:.3} mm, max {worst:.3} mm");
    // what remains is the fit's own error, not the mount's 1.3-1.8 mm
    assert!(rms <= 1.25 * rms_clean + 0.05, "{rms} vs {rms_clean}");
    assert!(worst < 0.8, "{worst}");
    // and the correction's fields are what the scene says
    assert!((truth.pitch_deg + TILT_DEG * TILT_DIR_DEG.to_radians().cos()).abs() < 1e-3);
    assert!((truth.roll_deg - TILT_DEG * TILT_DIR_DEG.to_radians().sin()).abs() < 1e-3);
    assert_eq!(truth.yaw_deg, 1.5);
    let MountCorrection {
        dx_mm,
        dy_mm,
        dz_mm,
        ..
    } = truth;
    assert_eq!([dx_mm, dy_mm, dz_mm], OFFSET);
}
