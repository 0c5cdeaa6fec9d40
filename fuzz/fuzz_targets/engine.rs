//! The engine itself: arbitrary layers into `engine::locate`.
//!
//! An input is either fully raw layers (any floats, NaN and infinities
//! included, mismatched lengths, empty rotations) or a scene: a flat wall
//! with round holes, sampled like an RPLIDAR (step, offset, several
//! rotations per height, noise, dropouts) and then edited sample by sample.
//! Scenes get the engine past validation and into the candidate search,
//! the edge screening and the circle fit.
//!
//! Each scan is located with both methods, with the port window off and on
//! (plus the input's reference, radius and tolerance, and the paper
//! method's screening/yaw-layer variants). Every outcome must be a value; a
//! location must hold finite numbers and a confidence in [0, 1].
//!
//! `PORTLOC_FUZZ_DUMP=FILE` writes the scan built from an input as the JSON
//! `scan` of a locate request (NaN/inf become null), for a regression test;
//! `PORTLOC_FUZZ_TRACE=1` prints each outcome (to pick seeds that find a port).
#![no_main]

use arbitrary::Arbitrary;
use libfuzzer_sys::fuzz_target;
use portloc::api::dto::ScanDto;
use portloc::engine::paper::{Screening, YawLayer};
use portloc::engine::{
    self, AngleDirection, LocateConfig, LocateError, Method, Reference, Rotation, Scan, SensorPose,
};

#[derive(Arbitrary, Debug)]
enum SensorIn {
    /// Whole mm and tenths of a degree: always valid.
    Plain {
        x: i16,
        y: i16,
        yaw_decideg: u16,
        ccw: bool,
    },
    /// Any floats at all.
    Raw {
        x: f64,
        y: f64,
        yaw: f64,
        ccw: bool,
        tilt: Option<f64>,
        position: Option<f64>,
    },
}

#[derive(Arbitrary, Debug)]
struct RawLayer {
    z_mm: f64,
    angle_deg: Vec<f64>,
    distance_mm: Vec<f64>,
    quality: Option<Vec<u16>>,
}

#[derive(Arbitrary, Debug)]
struct Hole {
    /// Bearing off the wall's normal, in tenths of a degree (mod ±60°).
    angle_decideg: i16,
    /// Centre height as a fraction of the scanned span (and a bit beyond).
    z_frac: i16,
    radius: u8,
    /// How far behind the wall the returns through it land; 0: no return.
    behind: u16,
}

#[derive(Arbitrary, Debug)]
enum EditValue {
    NoReturn,
    Dist(u16),
    Raw(f64),
    Angle(f64),
    QualityZero,
    Truncate,
}

#[derive(Arbitrary, Debug)]
struct Edit {
    rotation: u16,
    sample: u16,
    value: EditValue,
}

#[derive(Arbitrary, Debug)]
struct Scene {
    layers: u8,
    z0: i16,
    dz_decimm: u16,
    rotations: u8,
    step_centideg: u16,
    offset_frac: u8,
    wall_mm: u16,
    wall_decideg: u16,
    holes: Vec<Hole>,
    /// Background beyond ±75° off the wall: 0 = no return, else a range.
    background: u16,
    noise_decimm: u8,
    dropout_per_256: u8,
    seed: u64,
    edits: Vec<Edit>,
    reverse_odd_rotations: bool,
    with_quality: bool,
}

#[derive(Arbitrary, Debug)]
enum LayersIn {
    Scene(Scene),
    Raw(Vec<RawLayer>),
}

#[derive(Arbitrary, Debug)]
enum WindowIn {
    /// Around the first hole's bearing (or the wall's): shift in hundredths
    /// of a degree, half-width 20° + width/20.
    AroundPort {
        shift_decideg: i16,
        width_decideg: u16,
    },
    /// Anywhere, [lo, lo + 2 + width] clipped to 360.
    Absolute { lo_decideg: u16, width_decideg: u16 },
    /// Anything at all: mostly refused by the config check.
    Raw(f64, f64),
}

#[derive(Arbitrary, Debug)]
struct Options {
    window: WindowIn,
    reference: Option<(u16, u16, u16)>,
    radius_decimm: Option<u16>,
    /// Tenths of a mm; u16::MAX takes `raw_tolerance` instead.
    tolerance_decimm: u16,
    raw_tolerance: f64,
    layer_first: bool,
    lowest_yaw_layer: bool,
    paper_rotation: u8,
}

#[derive(Arbitrary, Debug)]
struct Input {
    // options first: a short input still gets to choose them
    opts: Options,
    sensor: SensorIn,
    layers: LayersIn,
}

fn sensor(s: &SensorIn) -> SensorPose {
    let dir = |ccw: bool| {
        if ccw {
            AngleDirection::Ccw
        } else {
            AngleDirection::Cw
        }
    };
    match *s {
        SensorIn::Plain {
            x,
            y,
            yaw_decideg,
            ccw,
        } => SensorPose::new(
            x as f64,
            y as f64,
            (yaw_decideg % 3600) as f64 / 10.0,
            dir(ccw),
        ),
        SensorIn::Raw {
            x,
            y,
            yaw,
            ccw,
            tilt,
            position,
        } => {
            let mut p = SensorPose::new(x, y, yaw, dir(ccw));
            if let Some(t) = tilt {
                p.tilt_sigma_deg = t;
            }
            if let Some(q) = position {
                p.position_sigma_mm = q;
            }
            p
        }
    }
}

static TRACE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        // xorshift64*
        let mut x = self.0 | 1;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    /// Uniform in [-1, 1).
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
}

fn wrap180(a: f64) -> f64 {
    let mut d = (a + 180.0).rem_euclid(360.0) - 180.0;
    if d <= -180.0 {
        d += 360.0;
    }
    d
}

fn scene(s: &Scene) -> Vec<Rotation> {
    let layers = 1 + (s.layers % 40) as usize;
    let per_height = 1 + (s.rotations % 2) as usize;
    let step = 0.5 + (s.step_centideg % 400) as f64 / 100.0; // 0.5..4.5°
    let samples = (360.0 / step).floor() as usize;
    let dz = (s.dz_decimm % 200) as f64 / 10.0; // 0..20 mm, 0: one height
    let z0 = s.z0 as f64 / 10.0;
    let span = dz * (layers - 1) as f64;
    let wall = 50.0 + (s.wall_mm % 3000) as f64;
    let wall_a = (s.wall_decideg % 3600) as f64 / 10.0;
    let holes: Vec<(f64, f64, f64, f64)> = s
        .holes
        .iter()
        .take(3)
        .map(|h| {
            let da = (h.angle_decideg % 600) as f64 / 10.0;
            let zc = z0 + span / 2.0 + (h.z_frac as f64 / i16::MAX as f64) * (span / 2.0 + 20.0);
            let r = 3.0 + (h.radius % 80) as f64;
            (wall * da.to_radians().tan(), zc, r, h.behind as f64)
        })
        .collect();
    let mut rng = Rng(s.seed);
    let noise = s.noise_decimm as f64 / 10.0;
    let mut out = Vec::with_capacity(layers * per_height);
    for li in 0..layers {
        let z = z0 + dz * li as f64;
        for ri in 0..per_height {
            let offset =
                step * (s.offset_frac as f64 / 256.0) * (ri as f64 + 1.0) / per_height as f64;
            let mut angle = Vec::with_capacity(samples);
            let mut dist = Vec::with_capacity(samples);
            for k in 0..samples {
                let a = (offset + step * k as f64).min(360.0);
                let d = wrap180(a - wall_a);
                let mut r = if d.abs() < 75.0 {
                    let c = d.to_radians().cos();
                    let sw = wall * d.to_radians().tan();
                    let through = holes
                        .iter()
                        .find(|&&(hs, hz, hr, _)| (sw - hs).powi(2) + (z - hz).powi(2) < hr * hr);
                    match through {
                        Some(&(_, _, _, behind)) if behind == 0.0 => 0.0,
                        Some(&(_, _, _, behind)) => (wall + behind) / c,
                        None => wall / c,
                    }
                } else {
                    s.background as f64
                };
                if r > 0.0 {
                    r = (r + noise * rng.unit()).max(0.0);
                }
                if (rng.next() & 0xff) < s.dropout_per_256 as u64 {
                    r = 0.0;
                }
                angle.push(a);
                dist.push(r);
            }
            if s.reverse_odd_rotations && ri % 2 == 1 {
                angle.reverse();
                dist.reverse();
            }
            let quality = s.with_quality.then(|| vec![47u16; angle.len()]);
            out.push(Rotation {
                z_mm: z,
                angle_deg: angle,
                distance_mm: dist,
                quality,
            });
        }
    }
    for e in s.edits.iter().take(64) {
        let n = out.len();
        let r = &mut out[e.rotation as usize % n];
        if r.angle_deg.is_empty() {
            continue;
        }
        let i = e.sample as usize % r.angle_deg.len();
        match e.value {
            EditValue::NoReturn => r.distance_mm[i] = 0.0,
            EditValue::Dist(d) => r.distance_mm[i] = d as f64,
            EditValue::Raw(v) => r.distance_mm[i] = v,
            EditValue::Angle(v) => r.angle_deg[i] = v,
            EditValue::QualityZero => {
                if let Some(q) = r.quality.as_mut() {
                    q[i] = 0;
                }
            }
            EditValue::Truncate => {
                r.angle_deg.truncate(i);
                r.distance_mm.truncate(i);
                if let Some(q) = r.quality.as_mut() {
                    q.truncate(i);
                }
            }
        }
    }
    out
}

/// The scan angle of the first hole (or of the wall's normal, or 180°).
fn port_bearing(input: &Input) -> f64 {
    match &input.layers {
        LayersIn::Scene(s) => {
            let wall_a = (s.wall_decideg % 3600) as f64 / 10.0;
            let da = s
                .holes
                .first()
                .map_or(0.0, |h| (h.angle_decideg % 600) as f64 / 10.0);
            (wall_a + da).rem_euclid(360.0)
        }
        LayersIn::Raw(_) => 180.0,
    }
}

fn scan_of(input: &Input) -> Scan {
    let rotations = match &input.layers {
        LayersIn::Scene(s) => scene(s),
        LayersIn::Raw(raw) => raw
            .iter()
            .take(64)
            .map(|l| Rotation {
                z_mm: l.z_mm,
                angle_deg: l.angle_deg.clone(),
                distance_mm: l.distance_mm.clone(),
                quality: l.quality.clone(),
            })
            .collect(),
    };
    Scan {
        sensor: sensor(&input.sensor),
        rotations,
    }
}

fn check(loc: &engine::Location, cfg: &LocateConfig) {
    let finite = |v: f64| v.is_finite();
    assert!(
        loc.center_mm.iter().copied().all(finite),
        "centre {:?} ({cfg:?})",
        loc.center_mm
    );
    assert!(
        loc.normal.iter().copied().all(finite),
        "normal {:?}",
        loc.normal
    );
    assert!(
        finite(loc.radius_mm) && loc.radius_mm > 0.0,
        "radius {}",
        loc.radius_mm
    );
    assert!(
        finite(loc.radius_sigma_mm),
        "radius sigma {}",
        loc.radius_sigma_mm
    );
    assert!(
        finite(loc.uncertainty_mm) && loc.uncertainty_mm >= 0.0,
        "uncertainty {}",
        loc.uncertainty_mm
    );
    assert!(
        (0.0..=1.0).contains(&loc.confidence),
        "confidence {} outside [0, 1]",
        loc.confidence
    );
    assert!(
        loc.covariance.iter().copied().all(finite),
        "covariance {}",
        loc.covariance
    );
    assert!(finite(loc.sensor_yaw_deg) && finite(loc.yaw_correction_deg));
    for e in &loc.edge_points {
        assert!(
            [
                e.x_mm,
                e.y_mm,
                e.z_mm,
                e.angle_deg,
                e.distance_mm,
                e.sigma_mm
            ]
            .into_iter()
            .all(finite),
            "edge point {e:?}"
        );
    }
}

fuzz_target!(|input: Input| {
    let scan = scan_of(&input);
    if let Ok(path) = std::env::var("PORTLOC_FUZZ_DUMP") {
        let dto = ScanDto::from(&scan);
        std::fs::write(&path, serde_json::to_vec(&dto).unwrap()).unwrap();
        eprintln!("options: {:?}", input.opts);
    }
    let o = &input.opts;
    let window = match o.window {
        WindowIn::AroundPort {
            shift_decideg,
            width_decideg,
        } => {
            let centre = port_bearing(&input) + shift_decideg as f64 / 100.0;
            let half = 20.0 + (width_decideg % 1600) as f64 / 20.0; // ±20..100°
            (
                (centre - half).clamp(0.0, 358.0),
                (centre + half).clamp(2.0, 360.0),
            )
        }
        WindowIn::Absolute {
            lo_decideg,
            width_decideg,
        } => {
            let lo = (lo_decideg % 3580) as f64 / 10.0;
            (
                lo,
                (lo + 2.0 + (width_decideg % 3600) as f64 / 10.0).min(360.0),
            )
        }
        WindowIn::Raw(a, b) => (a, b),
    };
    let reference = o.reference.map(|(l, h, i)| {
        let (l, h) = ((l % 3601) as f64 / 10.0, (h % 3601) as f64 / 10.0);
        Reference {
            window_deg: (l.min(h), l.max(h)),
            ideal_deg: (i % 3601) as f64 / 10.0,
        }
    });
    let mut base = LocateConfig {
        radius_mm: o.radius_decimm.map(|r| r as f64 / 10.0),
        reference,
        tolerance_mm: if o.tolerance_decimm == u16::MAX {
            o.raw_tolerance
        } else {
            0.1 + (o.tolerance_decimm % 10000) as f64 / 10.0
        },
        ..LocateConfig::default()
    };
    base.paper.screening = if o.layer_first {
        Screening::LayerFirst
    } else {
        Screening::Rounds
    };
    base.paper.yaw_layer = if o.lowest_yaw_layer {
        YawLayer::Lowest
    } else {
        YawLayer::NearestClear
    };
    base.paper.rotation = (o.paper_rotation % 4) as usize;
    for method in [Method::Fit, Method::Paper] {
        for window_deg in [None, Some(window)] {
            let cfg = LocateConfig {
                method,
                window_deg,
                ..base.clone()
            };
            let out = engine::locate(&scan, &cfg);
            if *TRACE.get_or_init(|| std::env::var_os("PORTLOC_FUZZ_TRACE").is_some()) {
                eprintln!(
                    "outcome {:?} window {}: {}",
                    method,
                    window_deg.is_some(),
                    match &out {
                        Ok(l) => format!("found {:?} r {:.2}", l.center_mm, l.radius_mm),
                        Err(e) => format!("{e}"),
                    }
                );
            }
            match out {
                Ok(loc) => check(&loc, &cfg),
                Err(LocateError::InvalidScan(_))
                | Err(LocateError::InvalidConfig { .. })
                | Err(LocateError::PortNotFound(_))
                | Err(LocateError::ReferenceNotFound(_)) => {}
            }
        }
    }
});
