//! The pose model: how a centre located in the scanner frame becomes a world
//! point, and how the pose's uncertainty reaches that point.
//!
//! Scanner frame S: origin at the optical centre, x toward the 0° mark, y 90°
//! counter-clockwise from it seen from above, z up. A cw sample at scan angle
//! `a` lies at S-angle `-a`, a ccw one at `+a`. A located centre is, in S, the
//! planar point `q = (qx, qy)` at the slide height `z_c`, and
//!
//! ```text
//! world = Trans(x, y, z_c) · Rz(yaw) · (R_c · (qx, qy, 0) + d)
//! R_c   = Rz(dyaw) · Ry(pitch) · Rx(roll)
//! ```
//!
//! with the mounting correction `d = (dx, dy, dz)` and the angles of
//! [`MountCorrection`] (rotations about S's own axes, right-handed). With no
//! correction `R_c = I` and `d = 0`. When the yaw comes from a reference
//! window it is the measured yaw of the whole rig: `dyaw` is then not applied
//! (the measurement supersedes it), the offsets, pitch and roll still are.
//!
//! The pose's uncertainty is a covariance over the six correction parameters
//! `p = (dx, dy, dz [mm], dyaw, pitch, roll [rad])`: independent sigmas for an
//! uncalibrated rig, or a calibration's full covariance plus residual sigmas.
//! It reaches the centre through the Jacobian of the transform above.

use nalgebra::{Matrix3, Matrix3x6, Matrix6, Vector3, Vector6};

/// A rig's mounting correction: how the real scanner sits relative to its
/// nominal pose, in S (offsets in mm, angles in degrees).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MountCorrection {
    pub dx_mm: f64,
    pub dy_mm: f64,
    pub dz_mm: f64,
    pub yaw_deg: f64,
    pub pitch_deg: f64,
    pub roll_deg: f64,
}

impl MountCorrection {
    /// The parameter vector `(dx, dy, dz [mm], dyaw, pitch, roll [rad])`.
    pub fn params(&self) -> Vector6<f64> {
        Vector6::new(
            self.dx_mm,
            self.dy_mm,
            self.dz_mm,
            self.yaw_deg.to_radians(),
            self.pitch_deg.to_radians(),
            self.roll_deg.to_radians(),
        )
    }

    pub fn from_params(p: &Vector6<f64>) -> MountCorrection {
        MountCorrection {
            dx_mm: p[0],
            dy_mm: p[1],
            dz_mm: p[2],
            yaw_deg: p[3].to_degrees(),
            pitch_deg: p[4].to_degrees(),
            roll_deg: p[5].to_degrees(),
        }
    }

    /// The first non-finite field, as its name.
    pub fn invalid_field(&self) -> Option<&'static str> {
        [
            ("dx_mm", self.dx_mm, 1000.0),
            ("dy_mm", self.dy_mm, 1000.0),
            ("dz_mm", self.dz_mm, 1000.0),
            ("yaw_deg", self.yaw_deg, 180.0),
            ("pitch_deg", self.pitch_deg, 45.0),
            ("roll_deg", self.roll_deg, 45.0),
        ]
        .into_iter()
        .find(|(_, v, lim)| !(v.is_finite() && v.abs() <= *lim))
        .map(|(n, _, _)| n)
    }
}

/// Independent 1-sigma pose errors of a rig.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSigmas {
    /// The scanner's 0° mark against its nominal yaw (degrees).
    pub yaw_sigma_deg: f64,
    /// Each of the two tilts (pitch and roll) of the scan plane (degrees).
    pub tilt_sigma_deg: f64,
    /// The optical centre on each axis (mm).
    pub position_sigma_mm: f64,
}

impl PoseSigmas {
    /// The diagonal covariance over `p`.
    pub fn covariance(&self) -> Matrix6<f64> {
        let (y, t, s) = (
            self.yaw_sigma_deg.to_radians(),
            self.tilt_sigma_deg.to_radians(),
            self.position_sigma_mm,
        );
        Matrix6::from_diagonal(&Vector6::new(s * s, s * s, s * s, y * y, t * t, t * t))
    }
}

/// What is known about the pose's error.
#[derive(Debug, Clone, PartialEq)]
pub enum PosePrior {
    /// An uncalibrated rig: the sigmas its sensor declares.
    Independent(PoseSigmas),
    /// A calibrated rig: the correction's 6×6 covariance over `p`, plus
    /// what remains of the pose sigmas (slide play, drift since then).
    Calibrated {
        covariance: Box<Matrix6<f64>>,
        residual: PoseSigmas,
    },
}

/// Where a part of the centre's uncertainty comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UncertaintySource {
    /// The edges, the circle fit and the wall fit.
    Fit,
    /// The yaw measured from the reference window.
    Reference,
    YawPrior,
    TiltPrior,
    PositionPrior,
    /// A calibration's correction covariance.
    Calibration,
}

impl UncertaintySource {
    pub fn as_str(self) -> &'static str {
        match self {
            UncertaintySource::Fit => "fit",
            UncertaintySource::Reference => "reference",
            UncertaintySource::YawPrior => "yaw_prior",
            UncertaintySource::TiltPrior => "tilt_prior",
            UncertaintySource::PositionPrior => "position_prior",
            UncertaintySource::Calibration => "calibration",
        }
    }
}

/// The centre's world covariance split by source.
#[derive(Debug, Clone, PartialEq)]
pub struct UncertaintyBudget {
    /// Each source's covariance of the world centre (mm²), in a fixed order.
    pub parts: Vec<(UncertaintySource, Matrix3<f64>)>,
}

impl UncertaintyBudget {
    pub fn total(&self) -> Matrix3<f64> {
        self.parts.iter().map(|(_, c)| c).sum()
    }

    /// Each source's 3D 1-sigma (mm): the RMS centre error it alone would
    /// cause, `sqrt(trace)` of its covariance.
    pub fn sigmas_mm(&self) -> Vec<(UncertaintySource, f64)> {
        self.parts
            .iter()
            .map(|(s, c)| (*s, c.trace().max(0.0).sqrt()))
            .collect()
    }

    /// The source with the largest share.
    pub fn dominant(&self) -> UncertaintySource {
        self.sigmas_mm()
            .into_iter()
            .fold((UncertaintySource::Fit, -1.0), |best, (s, v)| {
                if v > best.1 {
                    (s, v)
                } else {
                    best
                }
            })
            .0
    }
}

fn rz(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}
fn drz(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(-s, -c, 0.0, c, -s, 0.0, 0.0, 0.0, 0.0)
}
fn ry(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}
fn dry(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(-s, 0.0, c, 0.0, 0.0, 0.0, -c, 0.0, -s)
}
fn rx(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}
fn drx(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(0.0, 0.0, 0.0, 0.0, -s, -c, 0.0, c, -s)
}

/// A rig's pose for one locate: the nominal position and the yaw in use
/// (nominal, or measured by a reference), with its correction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigPose {
    pub x_mm: f64,
    pub y_mm: f64,
    /// The yaw in use (radians): nominal, or measured from a reference.
    pub yaw_rad: f64,
    /// True when `yaw_rad` was measured: the correction's yaw is not applied.
    pub yaw_measured: bool,
    pub correction: MountCorrection,
}

impl RigPose {
    fn angles(&self) -> (f64, f64, f64) {
        let p = self.correction.params();
        let dyaw = if self.yaw_measured { 0.0 } else { p[3] };
        (dyaw, p[4], p[5])
    }

    /// `R_c` as applied (without `dyaw` when the yaw is measured).
    pub fn mount_rotation(&self) -> Matrix3<f64> {
        let (a, b, c) = self.angles();
        rz(a) * ry(b) * rx(c)
    }

    /// The rotation from S to the world: `Rz(yaw) · R_c`.
    pub fn rotation(&self) -> Matrix3<f64> {
        rz(self.yaw_rad) * self.mount_rotation()
    }

    /// The effective yaw of the 0° mark (degrees): the yaw in use plus the
    /// correction's yaw when it applies.
    pub fn effective_yaw_deg(&self) -> f64 {
        (self.yaw_rad + self.angles().0).to_degrees()
    }

    fn offset(&self) -> Vector3<f64> {
        Vector3::new(
            self.correction.dx_mm,
            self.correction.dy_mm,
            self.correction.dz_mm,
        )
    }

    /// The world point of an S point `q = (qx, qy)` at slide height `z_c`.
    pub fn to_world(&self, q: [f64; 2], z_c: f64) -> Vector3<f64> {
        let v = self.mount_rotation() * Vector3::new(q[0], q[1], 0.0) + self.offset();
        Vector3::new(self.x_mm, self.y_mm, z_c) + rz(self.yaw_rad) * v
    }

    /// d world / d (qx, qy, z_c).
    pub fn jacobian_centre(&self) -> Matrix3<f64> {
        let r = self.rotation();
        Matrix3::from_columns(&[r.column(0).into(), r.column(1).into(), Vector3::z()])
    }

    /// d world / d yaw_rad (the yaw in use).
    pub fn jacobian_yaw(&self, q: [f64; 2]) -> Vector3<f64> {
        let v = self.mount_rotation() * Vector3::new(q[0], q[1], 0.0) + self.offset();
        drz(self.yaw_rad) * v
    }

    /// d world / d p, p = (dx, dy, dz, dyaw, pitch, roll). The dyaw column is
    /// zero when the yaw is measured.
    pub fn jacobian_params(&self, q: [f64; 2]) -> Matrix3x6<f64> {
        let (a, b, c) = self.angles();
        let q3 = Vector3::new(q[0], q[1], 0.0);
        let ry_ = rz(self.yaw_rad);
        let d_yaw = if self.yaw_measured {
            Vector3::zeros()
        } else {
            ry_ * drz(a) * ry(b) * rx(c) * q3
        };
        let d_pitch = ry_ * rz(a) * dry(b) * rx(c) * q3;
        let d_roll = ry_ * rz(a) * ry(b) * drx(c) * q3;
        Matrix3x6::from_columns(&[
            ry_.column(0).into(),
            ry_.column(1).into(),
            ry_.column(2).into(),
            d_yaw,
            d_pitch,
            d_roll,
        ])
    }
}

/// The parts of the world covariance of a centre `q, z_c` whose own (fit)
/// covariance in S is `cov_s`. `yaw_var_rad2` is the variance of a measured
/// yaw (a reference), `None` when the yaw is nominal.
pub fn propagate(
    pose: &RigPose,
    q: [f64; 2],
    cov_s: &Matrix3<f64>,
    yaw_var_rad2: Option<f64>,
    prior: &PosePrior,
) -> UncertaintyBudget {
    let jc = pose.jacobian_centre();
    let jp = pose.jacobian_params(q);
    let mut parts = vec![(UncertaintySource::Fit, jc * cov_s * jc.transpose())];
    if let Some(v) = yaw_var_rad2 {
        let jy = pose.jacobian_yaw(q);
        parts.push((UncertaintySource::Reference, jy * jy.transpose() * v));
    }
    // one source's share: the parameters `idx` of a covariance over p
    let share = |cov: &Matrix6<f64>, idx: &[usize]| -> Matrix3<f64> {
        let mut m = Matrix6::zeros();
        for &i in idx {
            for &j in idx {
                m[(i, j)] = cov[(i, j)];
            }
        }
        jp * m * jp.transpose()
    };
    let sigmas = match prior {
        PosePrior::Independent(s) => s,
        PosePrior::Calibrated {
            covariance,
            residual,
        } => {
            // with a measured yaw the dyaw column of jp is zero: its rows drop out
            parts.push((
                UncertaintySource::Calibration,
                jp * **covariance * jp.transpose(),
            ));
            residual
        }
    };
    let c = sigmas.covariance();
    if yaw_var_rad2.is_none() {
        parts.push((UncertaintySource::YawPrior, share(&c, &[3])));
    }
    parts.push((UncertaintySource::TiltPrior, share(&c, &[4, 5])));
    parts.push((UncertaintySource::PositionPrior, share(&c, &[0, 1, 2])));
    UncertaintyBudget { parts }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn no_correction_is_the_plain_transform() {
        // the paper rig: sensor (302, 305), yaw 90°, the wall's foot straight
        // ahead at S-angle -180° (cw 180°): q = (-305, 0) lands on (302, 0)
        let p = RigPose {
            x_mm: 302.0,
            y_mm: 305.0,
            yaw_rad: 90f64.to_radians(),
            yaw_measured: false,
            correction: MountCorrection::default(),
        };
        let w = p.to_world([-305.0, 0.0], 170.0);
        assert!(close(w.x, 302.0, 1e-9) && close(w.y, 0.0, 1e-9) && close(w.z, 170.0, 1e-12));
        assert!(close(p.effective_yaw_deg(), 90.0, 1e-12));
    }

    #[test]
    fn correction_by_hand() {
        // yaw 0, correction: offsets (1, 2, 3), dyaw 90°, pitch 0, roll 0.
        // q = (10, 0): R_c q = (0, 10, 0); + d = (1, 12, 3); + T(5, 6, 100)
        let mut p = RigPose {
            x_mm: 5.0,
            y_mm: 6.0,
            yaw_rad: 0.0,
            yaw_measured: false,
            correction: MountCorrection {
                dx_mm: 1.0,
                dy_mm: 2.0,
                dz_mm: 3.0,
                yaw_deg: 90.0,
                pitch_deg: 0.0,
                roll_deg: 0.0,
            },
        };
        let w = p.to_world([10.0, 0.0], 100.0);
        assert!(close(w.x, 6.0, 1e-9) && close(w.y, 18.0, 1e-9) && close(w.z, 103.0, 1e-9));
        // a measured yaw supersedes dyaw: R_c = I, world = (16, 8, 103)
        p.yaw_measured = true;
        let w = p.to_world([10.0, 0.0], 100.0);
        assert!(close(w.x, 16.0, 1e-9) && close(w.y, 8.0, 1e-9) && close(w.z, 103.0, 1e-9));
        // pitch +90° (about S's y, right-handed) takes +x to -z
        p.correction = MountCorrection {
            pitch_deg: 90.0,
            ..Default::default()
        };
        let w = p.to_world([10.0, 0.0], 100.0);
        assert!(close(w.x, 5.0, 1e-9) && close(w.y, 6.0, 1e-9) && close(w.z, 90.0, 1e-9));
        // roll +90° (about S's x) takes +y to +z
        p.correction = MountCorrection {
            roll_deg: 90.0,
            ..Default::default()
        };
        let w = p.to_world([0.0, 10.0], 100.0);
        assert!(close(w.x, 5.0, 1e-9) && close(w.y, 6.0, 1e-9) && close(w.z, 110.0, 1e-9));
        // the order: Rz(dyaw) Ry(pitch) Rx(roll): roll first, yaw last.
        // (0, 10, 0) -roll 90-> (0, 0, 10) -pitch 90-> (10, 0, 0) -dyaw 90-> (0, 10, 0)
        p.correction = MountCorrection {
            yaw_deg: 90.0,
            pitch_deg: 90.0,
            roll_deg: 90.0,
            ..Default::default()
        };
        p.yaw_measured = false;
        let w = p.to_world([0.0, 10.0], 0.0);
        assert!(close(w.x, 5.0, 1e-9) && close(w.y, 16.0, 1e-9) && close(w.z, 0.0, 1e-9));
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let base = MountCorrection {
            dx_mm: 1.2,
            dy_mm: -0.9,
            dz_mm: 1.4,
            yaw_deg: 1.5,
            pitch_deg: 0.2,
            roll_deg: -0.15,
        };
        for measured in [false, true] {
            let pose = RigPose {
                x_mm: 302.0,
                y_mm: 305.0,
                yaw_rad: 1.6,
                yaw_measured: measured,
                correction: base,
            };
            let q = [-300.0, 25.0];
            let jp = pose.jacobian_params(q);
            let h = 1e-6;
            for k in 0..6 {
                let mut pp = base.params();
                pp[k] += h;
                let up = RigPose {
                    correction: MountCorrection::from_params(&pp),
                    ..pose
                };
                pp[k] -= 2.0 * h;
                let dn = RigPose {
                    correction: MountCorrection::from_params(&pp),
                    ..pose
                };
                let fd = (up.to_world(q, 170.0) - dn.to_world(q, 170.0)) / (2.0 * h);
                assert!(
                    (fd - jp.column(k)).norm() < 1e-5,
                    "param {k}: {fd} vs {}",
                    jp.column(k)
                );
            }
            let fd = (RigPose {
                yaw_rad: pose.yaw_rad + h,
                ..pose
            }
            .to_world(q, 170.0)
                - RigPose {
                    yaw_rad: pose.yaw_rad - h,
                    ..pose
                }
                .to_world(q, 170.0))
                / (2.0 * h);
            assert!((fd - pose.jacobian_yaw(q)).norm() < 1e-5);
            let jc = pose.jacobian_centre();
            let fd = (pose.to_world([q[0] + h, q[1]], 170.0)
                - pose.to_world([q[0] - h, q[1]], 170.0))
                / (2.0 * h);
            assert!((fd - jc.column(0)).norm() < 1e-6);
        }
    }

    /// The propagated covariance against a Monte-Carlo of the transform.
    #[test]
    fn propagation_matches_monte_carlo() {
        let mean = MountCorrection {
            dx_mm: 1.2,
            dy_mm: -0.9,
            dz_mm: 1.4,
            yaw_deg: 1.5,
            pitch_deg: 0.25,
            roll_deg: 0.1,
        };
        // a correlated calibration covariance: A A^T
        let a = Matrix6::from_fn(|i, j| {
            let s = [
                0.3,
                0.2,
                0.4,
                0.3f64.to_radians(),
                0.1f64.to_radians(),
                0.1f64.to_radians(),
            ];
            if i == j {
                s[i]
            } else if j < i {
                0.3 * s[i]
            } else {
                0.0
            }
        });
        let cov = a * a.transpose();
        let residual = PoseSigmas {
            yaw_sigma_deg: 0.2,
            tilt_sigma_deg: 0.05,
            position_sigma_mm: 0.1,
        };
        let prior = PosePrior::Calibrated {
            covariance: Box::new(cov),
            residual,
        };
        let pose = RigPose {
            x_mm: 302.0,
            y_mm: 305.0,
            yaw_rad: 90f64.to_radians(),
            yaw_measured: false,
            correction: mean,
        };
        let q = [-520.0, 40.0];
        let cov_s = Matrix3::new(0.04, 0.01, 0.0, 0.01, 0.09, 0.0, 0.0, 0.0, 0.02);
        let b = propagate(&pose, q, &cov_s, None, &prior);
        let want = b.total();
        // Monte-Carlo: p ~ N(mean, cov + residual), (q, z) ~ N(q, cov_s)
        let lp = (cov + residual.covariance()).cholesky().unwrap().l();
        let lq = cov_s.cholesky().unwrap().l();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let n = 40_000;
        let mut pts = Vec::with_capacity(n);
        for _ in 0..n {
            let zp = Vector6::from_fn(|_, _| StandardNormal.sample(&mut rng));
            let zq = Vector3::from_fn(|_, _| StandardNormal.sample(&mut rng));
            let p = mean.params() + lp * zp;
            let e = lq * zq;
            let pose_k = RigPose {
                correction: MountCorrection::from_params(&p),
                ..pose
            };
            pts.push(pose_k.to_world([q[0] + e[0], q[1] + e[1]], 170.0 + e[2]));
        }
        let m: Vector3<f64> = pts.iter().sum::<Vector3<f64>>() / n as f64;
        let got: Matrix3<f64> = pts
            .iter()
            .map(|p| (p - m) * (p - m).transpose())
            .sum::<Matrix3<f64>>()
            / (n - 1) as f64;
        for i in 0..3 {
            let rel = (got[(i, i)] - want[(i, i)]).abs() / want[(i, i)];
            assert!(
                rel < 0.04,
                "axis {i}: mc {} vs propagated {}",
                got[(i, i)],
                want[(i, i)]
            );
        }
        // the mean moved by the correction, not by the noise
        assert!((m - pose.to_world(q, 170.0)).norm() < 0.05);
        // the largest share here is the calibration's
        assert_eq!(b.dominant(), UncertaintySource::Calibration);
    }

    #[test]
    fn budget_names_the_dominant_prior() {
        let pose = RigPose {
            x_mm: 302.0,
            y_mm: 305.0,
            yaw_rad: 90f64.to_radians(),
            yaw_measured: false,
            correction: MountCorrection::default(),
        };
        let q = [-305.0, 3.0];
        let cov_s = Matrix3::identity() * 0.01;
        let prior = PosePrior::Independent(PoseSigmas {
            yaw_sigma_deg: 1.0,
            tilt_sigma_deg: 0.2,
            position_sigma_mm: 1.0,
        });
        let b = propagate(&pose, q, &cov_s, None, &prior);
        assert_eq!(b.dominant(), UncertaintySource::YawPrior);
        let s = b.sigmas_mm();
        let yaw = s
            .iter()
            .find(|x| x.0 == UncertaintySource::YawPrior)
            .unwrap()
            .1;
        // 1° at 305 mm: 5.3 mm sideways
        assert!(close(yaw, 305.0 * 1f64.to_radians(), 0.05), "{yaw}");
        let tilt = s
            .iter()
            .find(|x| x.0 == UncertaintySource::TiltPrior)
            .unwrap()
            .1;
        assert!(close(tilt, 305.0 * 0.2f64.to_radians(), 0.01), "{tilt}");
        let pos = s
            .iter()
            .find(|x| x.0 == UncertaintySource::PositionPrior)
            .unwrap()
            .1;
        assert!(close(pos, 3f64.sqrt(), 1e-9), "{pos}");
        // a measured yaw replaces the yaw prior
        let b = propagate(&pose, q, &cov_s, Some(0.01f64.to_radians().powi(2)), &prior);
        assert!(b.parts.iter().all(|p| p.0 != UncertaintySource::YawPrior));
        assert_eq!(b.dominant(), UncertaintySource::PositionPrior);
    }
}
