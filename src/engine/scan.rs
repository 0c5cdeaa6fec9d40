//! The scan model: what the scanner recorded, in the engine's own types.
//!
//! These are plain domain types, not serde DTOs. The HTTP layer decodes its
//! DTOs and moves their vectors in here without copying.

/// Which way the scanner's angles turn, seen from above.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AngleDirection {
    /// Clockwise, as RPLIDAR reports: a sample at scan angle `a` travels
    /// along world bearing `yaw - a`.
    #[default]
    Cw,
    /// Counter-clockwise (ROS `LaserScan`): bearing `yaw + a`.
    Ccw,
}

impl AngleDirection {
    /// +1 for ccw, -1 for cw: the sign that turns a scan angle into a
    /// counter-clockwise angle in the sensor frame.
    pub fn sign(self) -> f64 {
        match self {
            AngleDirection::Cw => -1.0,
            AngleDirection::Ccw => 1.0,
        }
    }
}

/// Where the scanner's optical centre is, and how it is turned.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorPose {
    pub x_mm: f64,
    pub y_mm: f64,
    /// World bearing of the scanner's 0° mark, counter-clockwise from +x.
    pub yaw_deg: f64,
    pub direction: AngleDirection,
    /// 1-sigma of the scanner's 0° mark against `yaw_deg` (mounting),
    /// degrees. A reference window replaces it with its measured yaw.
    pub yaw_sigma_deg: f64,
    /// 1-sigma of the unknown tilt of the scan plane (mounting), degrees,
    /// on each of its two axes. It cannot be seen from a vertical wall, so it
    /// enters the uncertainty.
    pub tilt_sigma_deg: f64,
    /// 1-sigma of the optical centre's position (x, y and z), millimetres.
    pub position_sigma_mm: f64,
}

impl SensorPose {
    /// The defaults are an uncalibrated, bolted-on scanner (README, "The
    /// API in brief"): the A1's 0° mark against its housing and the bracket's
    /// holes give about 1° of yaw, the optical centre against its drawing
    /// about 1 mm, the scan plane about 0.2° of tilt.
    pub const DEFAULT_YAW_SIGMA_DEG: f64 = 1.0;
    pub const DEFAULT_TILT_SIGMA_DEG: f64 = 0.2;
    pub const DEFAULT_POSITION_SIGMA_MM: f64 = 1.0;

    pub fn new(x_mm: f64, y_mm: f64, yaw_deg: f64, direction: AngleDirection) -> Self {
        SensorPose {
            x_mm,
            y_mm,
            yaw_deg,
            direction,
            yaw_sigma_deg: Self::DEFAULT_YAW_SIGMA_DEG,
            tilt_sigma_deg: Self::DEFAULT_TILT_SIGMA_DEG,
            position_sigma_mm: Self::DEFAULT_POSITION_SIGMA_MM,
        }
    }

    /// The independent pose sigmas the sensor declares.
    pub fn sigmas(&self) -> super::pose::PoseSigmas {
        super::pose::PoseSigmas {
            yaw_sigma_deg: self.yaw_sigma_deg,
            tilt_sigma_deg: self.tilt_sigma_deg,
            position_sigma_mm: self.position_sigma_mm,
        }
    }
}

/// One rotation of the scanner at one height. Several rotations may share a
/// height. `distance_mm == 0` means no return.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Rotation {
    pub z_mm: f64,
    pub angle_deg: Vec<f64>,
    pub distance_mm: Vec<f64>,
    /// Optional quality per sample; 0 marks an invalid sample.
    pub quality: Option<Vec<u16>>,
}

impl Rotation {
    pub fn len(&self) -> usize {
        self.angle_deg.len()
    }

    pub fn is_empty(&self) -> bool {
        self.angle_deg.is_empty()
    }

    /// The distance of sample `i`, or `None` for no return (0, or quality 0).
    #[inline]
    pub fn range(&self, i: usize) -> Option<f64> {
        let d = self.distance_mm[i];
        let q_ok = self.quality.as_ref().is_none_or(|q| q[i] != 0);
        if d > 0.0 && q_ok {
            Some(d)
        } else {
            None
        }
    }
}

/// A layered scan: the slide moved the scanner up past the port.
#[derive(Debug, Clone, PartialEq)]
pub struct Scan {
    pub sensor: SensorPose,
    pub rotations: Vec<Rotation>,
}

/// What is wrong with a scan, and where. The adapter turns `path` into a
/// JSON pointer below `/scan`.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanError {
    /// Path segments below the scan, e.g. `["layers", "3", "distance_mm", "17"]`.
    pub path: Vec<String>,
    pub message: String,
}

impl ScanError {
    fn at(path: &[&str], message: impl Into<String>) -> Self {
        ScanError {
            path: path.iter().map(|s| s.to_string()).collect(),
            message: message.into(),
        }
    }
}

impl std::fmt::Display for ScanError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "/{}: {}", self.path.join("/"), self.message)
    }
}

/// Limits a scan must keep to. The service sets them from its config.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanLimits {
    pub max_layers: usize,
    pub max_samples_per_rotation: usize,
    /// The RPLIDAR A1 measures up to 6 m; anything past this is nonsense.
    pub max_distance_mm: f64,
}

impl Default for ScanLimits {
    fn default() -> Self {
        ScanLimits {
            max_layers: 4096,
            max_samples_per_rotation: 16384,
            max_distance_mm: 100_000.0,
        }
    }
}

impl Scan {
    /// Checks everything the engine relies on. The engine calls it itself, so
    /// no caller can hand it a scan that would make it misbehave.
    pub fn validate(&self, limits: &ScanLimits) -> Result<(), ScanError> {
        let s = &self.sensor;
        for (name, v) in [("x_mm", s.x_mm), ("y_mm", s.y_mm), ("yaw_deg", s.yaw_deg)] {
            if !v.is_finite() || v.abs() > 1e7 {
                return Err(ScanError::at(&["sensor", name], "must be a finite number"));
            }
        }
        if !(s.yaw_sigma_deg.is_finite() && (0.0..=30.0).contains(&s.yaw_sigma_deg)) {
            return Err(ScanError::at(
                &["sensor", "yaw_sigma_deg"],
                "must be between 0 and 30",
            ));
        }
        if !(s.tilt_sigma_deg.is_finite() && (0.0..=10.0).contains(&s.tilt_sigma_deg)) {
            return Err(ScanError::at(
                &["sensor", "tilt_sigma_deg"],
                "must be between 0 and 10",
            ));
        }
        if !(s.position_sigma_mm.is_finite() && (0.0..=100.0).contains(&s.position_sigma_mm)) {
            return Err(ScanError::at(
                &["sensor", "position_sigma_mm"],
                "must be between 0 and 100",
            ));
        }
        if self.rotations.is_empty() {
            return Err(ScanError::at(&["layers"], "must hold at least one layer"));
        }
        if self.rotations.len() > limits.max_layers {
            return Err(ScanError::at(
                &["layers"],
                format!(
                    "holds {} layers; the limit is {}",
                    self.rotations.len(),
                    limits.max_layers
                ),
            ));
        }
        for (li, r) in self.rotations.iter().enumerate() {
            // the layer's path segment, made only for an error
            let l = || li.to_string();
            if !r.z_mm.is_finite() || r.z_mm.abs() > 1e7 {
                return Err(ScanError::at(
                    &["layers", &l(), "z_mm"],
                    "must be a finite number",
                ));
            }
            if r.angle_deg.is_empty() {
                return Err(ScanError::at(
                    &["layers", &l(), "angle_deg"],
                    "must hold at least one sample",
                ));
            }
            if r.angle_deg.len() > limits.max_samples_per_rotation {
                return Err(ScanError::at(
                    &["layers", &l(), "angle_deg"],
                    format!(
                        "holds {} samples; the limit is {} per rotation",
                        r.angle_deg.len(),
                        limits.max_samples_per_rotation
                    ),
                ));
            }
            if r.distance_mm.len() != r.angle_deg.len() {
                return Err(ScanError::at(
                    &["layers", &l(), "distance_mm"],
                    format!(
                        "holds {} values but angle_deg holds {}",
                        r.distance_mm.len(),
                        r.angle_deg.len()
                    ),
                ));
            }
            if let Some(q) = &r.quality {
                if q.len() != r.angle_deg.len() {
                    return Err(ScanError::at(
                        &["layers", &l(), "quality"],
                        format!(
                            "holds {} values but angle_deg holds {}",
                            q.len(),
                            r.angle_deg.len()
                        ),
                    ));
                }
            }
            // Branch-free checks first (they vectorise); the exact index only on failure.
            if any_outside(&r.angle_deg, 0.0, 360.0) {
                for (i, &a) in r.angle_deg.iter().enumerate() {
                    if !a.is_finite() || !(0.0..=360.0).contains(&a) {
                        return Err(ScanError::at(
                            &["layers", &l(), "angle_deg", &i.to_string()],
                            "must be a finite angle in [0, 360] degrees",
                        ));
                    }
                }
            }
            if any_outside(&r.distance_mm, 0.0, limits.max_distance_mm) {
                for (i, &d) in r.distance_mm.iter().enumerate() {
                    if !d.is_finite() || d < 0.0 || d > limits.max_distance_mm {
                        return Err(ScanError::at(
                            &["layers", &l(), "distance_mm", &i.to_string()],
                            format!(
                                "must be 0 (no return) or a positive distance up to {} mm",
                                limits.max_distance_mm
                            ),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    pub fn sample_count(&self) -> usize {
        self.rotations.iter().map(|r| r.len()).sum()
    }
}

/// True when some value is not finite or lies outside `[lo, hi]`: a
/// superset test of the per-sample checks, written as a count of the values
/// inside so that it vectorises (NaN fails both comparisons).
#[inline]
fn any_outside(v: &[f64], lo: f64, hi: f64) -> bool {
    if !(lo.is_finite() && hi.is_finite()) {
        return v.iter().any(|&x| !(x.is_finite() && x >= lo && x <= hi));
    }
    let mut inside = 0u64;
    for &x in v {
        inside += ((x >= lo) & (x <= hi)) as u64;
    }
    inside != v.len() as u64
}

/// Rotations grouped by height, lowest first. Heights closer than 1 µm are
/// one layer.
pub fn group_by_height(rotations: &[Rotation]) -> Vec<(f64, Vec<usize>)> {
    let mut idx: Vec<usize> = (0..rotations.len()).collect();
    idx.sort_by(|&a, &b| {
        rotations[a]
            .z_mm
            .total_cmp(&rotations[b].z_mm)
            .then(a.cmp(&b))
    });
    let mut out: Vec<(f64, Vec<usize>)> = Vec::new();
    for i in idx {
        let z = rotations[i].z_mm;
        match out.last_mut() {
            Some((z0, v)) if (z - *z0).abs() < 1e-3 => v.push(i),
            _ => out.push((z, vec![i])),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rot(z: f64, a: Vec<f64>, d: Vec<f64>) -> Rotation {
        Rotation {
            z_mm: z,
            angle_deg: a,
            distance_mm: d,
            quality: None,
        }
    }

    #[test]
    fn validate_names_the_field() {
        let good = Scan {
            sensor: SensorPose::new(0.0, 0.0, 90.0, AngleDirection::Cw),
            rotations: vec![rot(1.0, vec![1.0, 2.0], vec![300.0, 0.0])],
        };
        assert!(good.validate(&ScanLimits::default()).is_ok());
        let cases: Vec<(Scan, &str)> = vec![
            (
                Scan {
                    rotations: vec![],
                    ..good.clone()
                },
                "layers",
            ),
            (
                Scan {
                    rotations: vec![rot(1.0, vec![1.0], vec![1.0, 2.0])],
                    ..good.clone()
                },
                "layers/0/distance_mm",
            ),
            (
                Scan {
                    rotations: vec![rot(f64::NAN, vec![1.0], vec![1.0])],
                    ..good.clone()
                },
                "layers/0/z_mm",
            ),
            (
                Scan {
                    rotations: vec![rot(1.0, vec![1.0, 400.0], vec![1.0, 1.0])],
                    ..good.clone()
                },
                "layers/0/angle_deg/1",
            ),
            (
                Scan {
                    rotations: vec![rot(1.0, vec![1.0, 4.0], vec![1.0, -1.0])],
                    ..good.clone()
                },
                "layers/0/distance_mm/1",
            ),
            (
                Scan {
                    rotations: vec![rot(1.0, vec![], vec![])],
                    ..good.clone()
                },
                "layers/0/angle_deg",
            ),
            (
                Scan {
                    rotations: vec![rot(1.0, vec![1.0], vec![f64::INFINITY])],
                    ..good.clone()
                },
                "layers/0/distance_mm/0",
            ),
        ];
        for (scan, path) in cases {
            let e = scan.validate(&ScanLimits::default()).unwrap_err();
            assert_eq!(e.path.join("/"), path, "{e}");
        }
    }

    #[test]
    fn grouping_is_by_height() {
        let r = vec![
            rot(4.0, vec![1.0], vec![1.0]),
            rot(2.0, vec![1.0], vec![1.0]),
            rot(4.0, vec![1.0], vec![1.0]),
        ];
        let g = group_by_height(&r);
        assert_eq!(g, vec![(2.0, vec![1]), (4.0, vec![0, 2])]);
    }
}
