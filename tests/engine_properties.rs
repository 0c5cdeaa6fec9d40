//! Property tests: random valid scans never panic the engine, and give
//! either a centre with finite numbers or a typed answer.

use portloc::engine::{
    self, AngleDirection, LocateConfig, LocateError, Method, Reference, Rotation, Scan, SensorPose,
};
use proptest::prelude::*;

fn rotation() -> impl Strategy<Value = Rotation> {
    (
        0.0f64..400.0,
        prop::collection::vec(
            (0.0f64..=360.0, prop_oneof![Just(0.0), 0.0f64..7000.0]),
            1..120,
        ),
    )
        .prop_map(|(z, s)| Rotation {
            z_mm: (z * 2.0).round() / 2.0,
            angle_deg: s.iter().map(|p| p.0).collect(),
            distance_mm: s.iter().map(|p| p.1).collect(),
            quality: None,
        })
}

fn scan() -> impl Strategy<Value = Scan> {
    (
        -1e4f64..1e4,
        -1e4f64..1e4,
        0.0f64..360.0,
        any::<bool>(),
        prop::collection::vec(rotation(), 1..40),
    )
        .prop_map(|(x, y, yaw, ccw, rotations)| Scan {
            sensor: SensorPose::new(
                x,
                y,
                yaw,
                if ccw {
                    AngleDirection::Ccw
                } else {
                    AngleDirection::Cw
                },
            ),
            rotations,
        })
}

fn check(scan: &Scan, cfg: &LocateConfig) {
    match engine::locate(scan, cfg) {
        Ok(l) => {
            assert!(l.center_mm.iter().all(|v| v.is_finite()));
            assert!(l.radius_mm.is_finite() && l.uncertainty_mm.is_finite());
            assert!((0.0..=1.0).contains(&l.confidence));
            assert!(l
                .edge_points
                .iter()
                .all(|e| e.x_mm.is_finite() && e.y_mm.is_finite() && e.z_mm.is_finite()));
        }
        Err(
            LocateError::PortNotFound(_)
            | LocateError::ReferenceNotFound(_)
            | LocateError::InvalidScan(_),
        ) => {}
        Err(e) => panic!("unexpected {e}"),
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]
    #[test]
    fn random_scans_never_panic(s in scan(), paper in any::<bool>(), window in any::<bool>(), reference in any::<bool>()) {
        let cfg = LocateConfig {
            method: if paper { Method::Paper } else { Method::Fit },
            window_deg: window.then_some((150.0, 210.0)),
            radius_mm: Some(20.0),
            reference: reference.then_some(Reference { window_deg: (170.0, 190.0), ideal_deg: 180.0 }),
            ..Default::default()
        };
        check(&s, &cfg);
    }

    /// Perturbed real scans: a simulated rig with samples dropped, shuffled and corrupted.
    #[test]
    fn perturbed_rig_scans_never_panic(seed in 0u64..1000, drop in 0.0f64..0.9, shuffle in any::<bool>(), paper in any::<bool>()) {
        use rand::{seq::SliceRandom, Rng, SeedableRng};
        let mut s = engine::sim::Scene::paper(engine::sim::PaperPosition::Front);
        s.rotations_per_layer = 1;
        let mut scan = s.render(seed);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        for r in &mut scan.rotations {
            for d in &mut r.distance_mm {
                if rng.gen_bool(drop) { *d = 0.0; }
            }
            if shuffle {
                let mut idx: Vec<usize> = (0..r.angle_deg.len()).collect();
                idx.shuffle(&mut rng);
                r.angle_deg = idx.iter().map(|&i| r.angle_deg[i]).collect();
                r.distance_mm = idx.iter().map(|&i| r.distance_mm[i]).collect();
                r.quality = r.quality.as_ref().map(|q| idx.iter().map(|&i| q[i]).collect());
            }
        }
        let cfg = LocateConfig {
            method: if paper { Method::Paper } else { Method::Fit },
            window_deg: Some((152.0, 208.0)),
            radius_mm: Some(20.0),
            reference: Some(Reference { window_deg: (170.0, 190.0), ideal_deg: 180.0 }),
            ..Default::default()
        };
        check(&scan, &cfg);
    }
}

#[test]
fn angle_order_does_not_matter() {
    let s = engine::sim::Scene::paper(engine::sim::PaperPosition::Front);
    let scan = s.render(3);
    let cfg = LocateConfig {
        window_deg: Some((152.0, 208.0)),
        radius_mm: Some(20.0),
        reference: Some(Reference {
            window_deg: (170.0, 190.0),
            ideal_deg: 180.0,
        }),
        ..Default::default()
    };
    let a = engine::locate(&scan, &cfg).unwrap();
    let mut rev = scan.clone();
    for r in &mut rev.rotations {
        r.angle_deg.reverse();
        r.distance_mm.reverse();
        if let Some(q) = r.quality.as_mut() {
            q.reverse();
        }
    }
    rev.rotations.reverse();
    let b = engine::locate(&rev, &cfg).unwrap();
    let d = (0..3)
        .map(|i| (a.center_mm[i] - b.center_mm[i]).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(d < 0.05, "{d}");
}
