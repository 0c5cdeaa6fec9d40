//! Rig calibration: how the real scanner sits relative to its nominal pose,
//! estimated from located centres against known truths.
//!
//! # Frames
//!
//! Those of [`super::pose`]: the scanner frame S has its origin at the
//! optical centre, x toward the 0° mark, y 90° counter-clockwise from it seen
//! from above, z up. A located centre is, in S, the planar point
//! `q = (qx, qy)` seen at slide height `z_c`. The world point is
//!
//! ```text
//! p = Trans(x, y, z_c) · Rz(yaw) · (R_c · (qx, qy, 0) + d)
//! R_c = Rz(dyaw) · Ry(pitch) · Rx(roll),   d = (dx, dy, dz)
//! ```
//!
//! where (x, y, yaw) is the nominal pose of that position and
//! θ = (dx, dy, dz, dyaw, pitch, roll) the mounting correction, the same for
//! every position of one rig. Where a position's yaw was measured by a
//! reference window, the measurement supersedes dyaw: it is not applied
//! there (its column of the Jacobian is zero).
//!
//! # Estimator
//!
//! Weighted least squares (Gauss–Newton) of the residuals `p_i(θ) − truth_i`,
//! each weighted by the inverse of its covariance: the located centre's own
//! covariance in S carried through the transform, the truth's measurement
//! sigma and the slide's repeatability. The prior (an uncalibrated rig's
//! mounting sigmas, mean zero) regularises. Parameters the positions cannot
//! observe — whose information, conditional on the parameters already taken
//! and relative to the prior, stays below `min_information` — are held at
//! zero with their prior sigma and listed in `fixed` (all positions at one
//! range: pitch and dz cannot be told apart). The correction's covariance
//! comes from the normal equations and includes what the fixed parameters'
//! prior does to the free ones. Pure and deterministic.

use super::pose::{MountCorrection, RigPose};
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

pub type Matrix6 = SMatrix<f64, 6, 6>;
pub type Vector6 = SVector<f64, 6>;

/// The six parameters of a mounting correction, in their order in θ.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Param {
    Dx,
    Dy,
    Dz,
    Yaw,
    Pitch,
    Roll,
}

impl Param {
    pub const ALL: [Param; 6] = [
        Param::Dx,
        Param::Dy,
        Param::Dz,
        Param::Yaw,
        Param::Pitch,
        Param::Roll,
    ];

    pub fn index(self) -> usize {
        self as usize
    }

    /// The API's name of the parameter (with its unit).
    pub fn as_str(self) -> &'static str {
        match self {
            Param::Dx => "dx_mm",
            Param::Dy => "dy_mm",
            Param::Dz => "dz_mm",
            Param::Yaw => "yaw_deg",
            Param::Pitch => "pitch_deg",
            Param::Roll => "roll_deg",
        }
    }

    pub fn is_angle(self) -> bool {
        matches!(self, Param::Yaw | Param::Pitch | Param::Roll)
    }
}

/// One calibration position: the nominal pose it was scanned at, where the
/// port was located in the scanner frame, and the measured truth.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Nominal optical centre in the world (mm) and yaw (degrees, ccw).
    pub x_mm: f64,
    pub y_mm: f64,
    pub yaw_deg: f64,
    /// The yaw was measured by a reference window: dyaw is not applied.
    pub yaw_measured: bool,
    /// The located centre in S: (qx, qy) and the slide height z_c (mm).
    pub q_mm: [f64; 2],
    pub z_c_mm: f64,
    /// Covariance of (qx, qy, z_c) in S, mm², from the fit alone.
    pub cov_s: Matrix3<f64>,
    /// The known true centre in the world (mm).
    pub truth_mm: Vector3<f64>,
}

/// Settings of the estimator; explicit tolerances and caps.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibConfig {
    /// Prior 1-sigma of each parameter in API units (mm, degrees): an
    /// uncalibrated bolted-on scanner.
    pub prior_sigma: [f64; 6],
    /// 1-sigma of each truth's measurement, mm, per axis.
    pub truth_sigma_mm: f64,
    /// 1-sigma of the slide's repeatability between positions, mm, per axis.
    pub repeatability_sigma_mm: f64,
    /// A parameter is estimated when the positions' information about it,
    /// given those already taken, is at least this many times the prior's
    /// (its sigma shrinks at least √(1 + this) fold).
    pub min_information: f64,
    pub min_positions: usize,
    pub max_iterations: usize,
    /// Gauss–Newton stops when the step's largest component (mm or mrad)
    /// is below this.
    pub step_tolerance: f64,
    /// A position whose after-residual has a squared Mahalanobis distance
    /// above this (3 dof) is not explained by its uncertainty.
    pub max_position_d2: f64,
    /// The whole set fails when χ² is improbable beyond this one-sided
    /// normal quantile (Wilson–Hilferty).
    pub max_chi2_z: f64,
}

impl Default for CalibConfig {
    fn default() -> Self {
        CalibConfig {
            prior_sigma: [2.0, 2.0, 2.0, 2.0, 0.5, 0.5],
            truth_sigma_mm: 0.05,
            repeatability_sigma_mm: 0.02,
            min_information: 4.0,
            min_positions: 3,
            max_iterations: 30,
            step_tolerance: 1e-9,
            // P(χ²₃ > 25) ≈ 1.6e-5
            max_position_d2: 25.0,
            // one-sided p ≈ 5e-4
            max_chi2_z: 3.29,
        }
    }
}

/// RMS and maximum of 3D residual lengths, mm.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ResidualStats {
    pub rms_mm: f64,
    pub max_mm: f64,
}

impl ResidualStats {
    fn of(errors: &[f64]) -> ResidualStats {
        if errors.is_empty() {
            return ResidualStats::default();
        }
        let ms = errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64;
        ResidualStats {
            rms_mm: ms.sqrt(),
            max_mm: errors.iter().cloned().fold(0.0, f64::max),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct PositionResidual {
    /// |p(0) − truth| and |p(θ̂) − truth|, mm.
    pub error_before_mm: f64,
    pub error_after_mm: f64,
    /// The position left out of the estimate, predicted by the others, mm.
    pub error_left_out_mm: f64,
    /// Squared Mahalanobis distance of the after-residual (3 dof).
    pub d2: f64,
    /// The same for the left-out prediction, in its own and the others'
    /// uncertainty.
    pub left_out_d2: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub correction: MountCorrection,
    /// Covariance of θ's error (mm, mm, mm, rad, rad, rad): what a locate
    /// through the calibrated rig propagates.
    pub covariance: Matrix6,
    /// Parameters the positions cannot observe: held at 0 with their prior.
    pub fixed: Vec<Param>,
    /// Parameters measured per scan instead (dyaw with a reference window).
    pub measured_per_scan: Vec<Param>,
    pub before: ResidualStats,
    pub after: ResidualStats,
    pub leave_one_out: ResidualStats,
    pub positions: Vec<PositionResidual>,
    pub chi2: f64,
    pub dof: usize,
    pub iterations: usize,
}

impl Calibration {
    /// 1-sigma of each parameter in API units (mm, degrees).
    pub fn sigma(&self) -> MountCorrection {
        let d = SVector::<f64, 6>::from_fn(|i, _| self.covariance[(i, i)].max(0.0).sqrt());
        MountCorrection::from_params(&d)
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum CalibError {
    /// Fewer usable positions than the estimator needs.
    TooFewPositions { got: usize, need: usize },
    /// A position's input is not usable (non-finite, covariance not
    /// positive definite).
    InvalidPosition { index: usize, why: String },
    /// One position's truth lies farther from where its port was found than
    /// its uncertainty explains: the others' correction does not predict it
    /// (`error_mm` and `d2` are of that prediction).
    PositionUnexplained {
        index: usize,
        error_mm: f64,
        d2: f64,
    },
    /// The residuals as a whole are larger than the positions' uncertainty
    /// explains.
    ResidualsUnexplained { chi2: f64, dof: usize, rms_mm: f64 },
    /// Gauss–Newton did not converge within the cap.
    NotConverged { iterations: usize },
}

impl std::fmt::Display for CalibError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CalibError::TooFewPositions { got, need } => write!(
                f,
                "{got} usable positions; a calibration needs at least {need}"
            ),
            CalibError::InvalidPosition { index, why } => write!(f, "position {index}: {why}"),
            CalibError::PositionUnexplained {
                index,
                error_mm,
                d2,
            } => write!(
                f,
                "position {index}: its truth is {error_mm:.2} mm from where the port was \
                 found after the correction, {:.1} sigma, more than its uncertainty explains",
                d2.sqrt()
            ),
            CalibError::ResidualsUnexplained { chi2, dof, rms_mm } => write!(
                f,
                "the residuals after the correction (rms {rms_mm:.2} mm, chi² {chi2:.1} on \
                 {dof} degrees of freedom) are larger than the positions' uncertainty explains"
            ),
            CalibError::NotConverged { iterations } => {
                write!(
                    f,
                    "the estimate did not converge in {iterations} iterations"
                )
            }
        }
    }
}

/// The world point of a located centre under the correction θ, and its
/// Jacobians: 3×6 with respect to θ, and 3×3 with respect to (qx, qy, z_c).
pub fn world_point(
    o: &Observation,
    theta: &Vector6,
) -> (Vector3<f64>, SMatrix<f64, 3, 6>, Matrix3<f64>) {
    let pose = RigPose {
        x_mm: o.x_mm,
        y_mm: o.y_mm,
        yaw_rad: o.yaw_deg.to_radians(),
        yaw_measured: o.yaw_measured,
        correction: MountCorrection::from_params(theta),
    };
    (
        pose.to_world(o.q_mm, o.z_c_mm),
        pose.jacobian_params(o.q_mm),
        pose.jacobian_centre(),
    )
}

/// The residual's covariance at θ: the located centre's, carried through
/// the transform, plus the truth's and the slide's.
fn residual_cov(o: &Observation, jq: &Matrix3<f64>, cfg: &CalibConfig) -> Matrix3<f64> {
    let extra = cfg.truth_sigma_mm.powi(2) + cfg.repeatability_sigma_mm.powi(2);
    jq * o.cov_s * jq.transpose() + Matrix3::identity() * extra
}

fn validate(obs: &[Observation]) -> Result<(), CalibError> {
    for (i, o) in obs.iter().enumerate() {
        let finite = [o.x_mm, o.y_mm, o.yaw_deg, o.q_mm[0], o.q_mm[1], o.z_c_mm]
            .iter()
            .chain(o.truth_mm.iter())
            .chain(o.cov_s.iter())
            .all(|v| v.is_finite());
        if !finite {
            return Err(CalibError::InvalidPosition {
                index: i,
                why: "a value is not finite".into(),
            });
        }
        let sym =
            (o.cov_s - o.cov_s.transpose()).abs().max() <= 1e-9 * o.cov_s.abs().max().max(1e-30);
        if !sym || o.cov_s.cholesky().is_none() {
            return Err(CalibError::InvalidPosition {
                index: i,
                why: "its covariance is not symmetric positive definite".into(),
            });
        }
    }
    Ok(())
}

/// Normal equations at θ: H = Σ JᵀWJ, g = Σ JᵀW r, χ² = Σ rᵀWr, and the
/// per-position residuals.
struct Normal {
    h: Matrix6,
    g: Vector6,
    chi2: f64,
    residuals: Vec<(Vector3<f64>, f64)>,
}

fn normal(obs: &[Observation], theta: &Vector6, cfg: &CalibConfig) -> Normal {
    let mut h = Matrix6::zeros();
    let mut g = Vector6::zeros();
    let mut chi2 = 0.0;
    let mut residuals = Vec::with_capacity(obs.len());
    for o in obs {
        let (p, j, jq) = world_point(o, theta);
        let r = p - o.truth_mm;
        // validated positive definite; the extra terms keep it so
        let w = residual_cov(o, &jq, cfg)
            .try_inverse()
            .unwrap_or_else(Matrix3::zeros);
        let jtw = j.transpose() * w;
        h += jtw * j;
        g += jtw * r;
        let d2 = (r.transpose() * w * r)[0];
        chi2 += d2;
        residuals.push((r, d2));
    }
    Normal {
        h,
        g,
        chi2,
        residuals,
    }
}

fn prior_theta_sigma(cfg: &CalibConfig) -> Vector6 {
    Vector6::from_fn(|i, _| {
        let s = cfg.prior_sigma[i];
        if Param::ALL[i].is_angle() {
            s.to_radians()
        } else {
            s
        }
    })
}

/// Greedy pivoted selection on the prior-whitened information: the
/// parameters the positions observe, most informative first.
fn observable(h: &Matrix6, prior: &Vector6, cfg: &CalibConfig) -> Vec<usize> {
    let hw = Matrix6::from_fn(|i, j| h[(i, j)] * prior[i] * prior[j]);
    let mut free: Vec<usize> = Vec::new();
    loop {
        let mut best: Option<(usize, f64)> = None;
        for j in 0..6 {
            if free.contains(&j) {
                continue;
            }
            let pivot = schur_diag(&hw, &free, j);
            if best.is_none_or(|(_, b)| pivot > b) {
                best = Some((j, pivot));
            }
        }
        match best {
            Some((j, pivot)) if pivot >= cfg.min_information => free.push(j),
            _ => break,
        }
    }
    free.sort_unstable();
    free
}

/// H_jj − H_jF H_FF⁻¹ H_Fj: the information about j given the set F.
fn schur_diag(h: &Matrix6, f: &[usize], j: usize) -> f64 {
    if f.is_empty() {
        return h[(j, j)];
    }
    let n = f.len();
    let hff = nalgebra::DMatrix::from_fn(n, n, |a, b| h[(f[a], f[b])]);
    let hfj = nalgebra::DVector::from_fn(n, |a, _| h[(f[a], j)]);
    match hff.cholesky() {
        Some(c) => h[(j, j)] - hfj.dot(&c.solve(&hfj)),
        None => 0.0,
    }
}

fn sub(h: &Matrix6, rows: &[usize], cols: &[usize]) -> nalgebra::DMatrix<f64> {
    nalgebra::DMatrix::from_fn(rows.len(), cols.len(), |a, b| h[(rows[a], cols[b])])
}

/// MAP estimate of the free parameters (the others at 0), by Gauss–Newton.
fn solve(
    obs: &[Observation],
    free: &[usize],
    prior: &Vector6,
    cfg: &CalibConfig,
) -> Result<(Vector6, usize), CalibError> {
    let mut theta = Vector6::zeros();
    if free.is_empty() {
        return Ok((theta, 0));
    }
    for it in 1..=cfg.max_iterations {
        let n = normal(obs, &theta, cfg);
        let mut a = sub(&n.h, free, free);
        let mut b = nalgebra::DVector::from_fn(free.len(), |k, _| -n.g[free[k]]);
        for (k, &i) in free.iter().enumerate() {
            let p = 1.0 / (prior[i] * prior[i]);
            a[(k, k)] += p;
            b[k] -= p * theta[i];
        }
        let Some(c) = a.cholesky() else {
            return Err(CalibError::NotConverged { iterations: it });
        };
        let step = c.solve(&b);
        let mut biggest: f64 = 0.0;
        for (k, &i) in free.iter().enumerate() {
            theta[i] += step[k];
            let scale = if Param::ALL[i].is_angle() { 1e3 } else { 1.0 };
            biggest = biggest.max((step[k] * scale).abs());
        }
        if !theta.iter().all(|v| v.is_finite()) {
            return Err(CalibError::NotConverged { iterations: it });
        }
        if biggest < cfg.step_tolerance {
            return Ok((theta, it));
        }
    }
    Err(CalibError::NotConverged {
        iterations: cfg.max_iterations,
    })
}

/// The covariance of θ̂'s error: the free block from the normal equations
/// (with the prior), widened by what the fixed parameters' prior does
/// through their coupling; the fixed block is the prior.
fn covariance(h: &Matrix6, free: &[usize], fixed: &[usize], prior: &Vector6) -> Matrix6 {
    let mut cov = Matrix6::zeros();
    for &x in fixed {
        cov[(x, x)] = prior[x] * prior[x];
    }
    if free.is_empty() {
        return cov;
    }
    let mut a = sub(h, free, free);
    for (k, &i) in free.iter().enumerate() {
        a[(k, k)] += 1.0 / (prior[i] * prior[i]);
    }
    let k = a.try_inverse().unwrap_or_else(|| {
        nalgebra::DMatrix::from_fn(free.len(), free.len(), |a, b| {
            if a == b {
                prior[free[a]].powi(2)
            } else {
                0.0
            }
        })
    });
    // e_f = K (Jᵀ W n − H_fx θ_x): cov = K + K H_fx P_x H_xf K, cross = −K H_fx P_x
    let (kf, cross) = if fixed.is_empty() {
        (k.clone(), nalgebra::DMatrix::zeros(free.len(), 0))
    } else {
        let hfx = sub(h, free, fixed);
        let px = nalgebra::DMatrix::from_fn(fixed.len(), fixed.len(), |a, b| {
            if a == b {
                prior[fixed[a]].powi(2)
            } else {
                0.0
            }
        });
        let khp = &k * &hfx * &px;
        (&k + &khp * hfx.transpose() * &k, -khp)
    };
    for (a, &i) in free.iter().enumerate() {
        for (b, &j) in free.iter().enumerate() {
            cov[(i, j)] = kf[(a, b)];
        }
        for (b, &x) in fixed.iter().enumerate() {
            cov[(i, x)] = cross[(a, b)];
            cov[(x, i)] = cross[(a, b)];
        }
    }
    cov
}

/// Wilson–Hilferty: the normal quantile of χ² on `dof` degrees of freedom.
fn chi2_z(chi2: f64, dof: usize) -> f64 {
    if dof == 0 {
        return 0.0;
    }
    let k = dof as f64;
    let v = 2.0 / (9.0 * k);
    ((chi2 / k).cbrt() - (1.0 - v)) / v.sqrt()
}

/// Estimates the mounting correction from located positions and their truths.
pub fn calibrate(obs: &[Observation], cfg: &CalibConfig) -> Result<Calibration, CalibError> {
    if obs.len() < cfg.min_positions.max(1) {
        return Err(CalibError::TooFewPositions {
            got: obs.len(),
            need: cfg.min_positions.max(1),
        });
    }
    validate(obs)?;
    let prior = prior_theta_sigma(cfg);
    let zero = Vector6::zeros();
    let at_zero = normal(obs, &zero, cfg);
    let measured: Vec<usize> = if obs.iter().all(|o| o.yaw_measured) {
        vec![Param::Yaw.index()]
    } else {
        Vec::new()
    };
    let free: Vec<usize> = observable(&at_zero.h, &prior, cfg)
        .into_iter()
        .filter(|i| !measured.contains(i))
        .collect();
    let fixed: Vec<usize> = (0..6)
        .filter(|i| !free.contains(i) && !measured.contains(i))
        .collect();
    let (theta, iterations) = solve(obs, &free, &prior, cfg)?;
    let at = normal(obs, &theta, cfg);
    let mut cov = covariance(&at.h, &free, &fixed, &prior);
    for &m in &measured {
        cov[(m, m)] = 0.0;
    }
    let before: Vec<f64> = at_zero.residuals.iter().map(|(r, _)| r.norm()).collect();
    let after: Vec<f64> = at.residuals.iter().map(|(r, _)| r.norm()).collect();

    // Leave one out: the others' estimate predicts the one left out; its
    // distance in the others' and its own uncertainty names an outlier that
    // the full fit would smear over every parameter.
    let mut left_out = Vec::with_capacity(obs.len());
    let mut left_out_d2 = Vec::with_capacity(obs.len());
    for i in 0..obs.len() {
        let rest: Vec<Observation> = obs
            .iter()
            .enumerate()
            .filter(|(k, _)| *k != i)
            .map(|(_, o)| o.clone())
            .collect();
        let (t, c) = match solve(&rest, &free, &prior, cfg) {
            Ok((t, _)) => {
                let h = normal(&rest, &t, cfg).h;
                (t, covariance(&h, &free, &fixed, &prior))
            }
            Err(_) => (theta, cov),
        };
        let (p, j, jq) = world_point(&obs[i], &t);
        let r = p - obs[i].truth_mm;
        let s = residual_cov(&obs[i], &jq, cfg) + j * c * j.transpose();
        let d2 = s
            .try_inverse()
            .map_or(f64::INFINITY, |w| (r.transpose() * w * r)[0]);
        left_out.push(r.norm());
        left_out_d2.push(d2);
    }

    let dof = (3 * obs.len()).saturating_sub(free.len());
    let positions: Vec<PositionResidual> = (0..obs.len())
        .map(|i| PositionResidual {
            error_before_mm: before[i],
            error_after_mm: after[i],
            error_left_out_mm: left_out[i],
            d2: at.residuals[i].1,
            left_out_d2: left_out_d2[i],
        })
        .collect();
    let after_stats = ResidualStats::of(&after);
    let worst_fit = positions.iter().map(|p| p.d2).fold(0.0, f64::max);
    let chi2_bad = chi2_z(at.chi2, dof) > cfg.max_chi2_z;
    if chi2_bad || worst_fit > cfg.max_position_d2 {
        // the culprit is the position the others explain least
        let (index, d2) = left_out_d2
            .iter()
            .cloned()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap_or((0, 0.0));
        if d2 > cfg.max_position_d2 {
            return Err(CalibError::PositionUnexplained {
                index,
                error_mm: left_out[index],
                d2,
            });
        }
        return Err(CalibError::ResidualsUnexplained {
            chi2: at.chi2,
            dof,
            rms_mm: after_stats.rms_mm,
        });
    }
    Ok(Calibration {
        correction: MountCorrection::from_params(&theta),
        covariance: cov,
        fixed: fixed.iter().map(|&i| Param::ALL[i]).collect(),
        measured_per_scan: measured.iter().map(|&i| Param::ALL[i]).collect(),
        before: ResidualStats::of(&before),
        after: after_stats,
        leave_one_out: ResidualStats::of(&left_out),
        positions,
        chi2: at.chi2,
        dof,
        iterations,
    })
}

/// The covariance a calibration adds to a centre located through the rig:
/// J_θ Σ_θ J_θᵀ at that position.
pub fn propagate(o: &Observation, cal: &Calibration) -> Matrix3<f64> {
    let (_, j, _) = world_point(o, &cal.correction.params());
    j * cal.covariance * j.transpose()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    /// The true rig: 1.2 / −0.9 / +1.4 mm off, yaw 1.5°, tilted 0.25°.
    fn truth() -> MountCorrection {
        MountCorrection {
            dx_mm: 1.2,
            dy_mm: -0.9,
            dz_mm: 1.4,
            yaw_deg: 1.5,
            pitch_deg: 0.2,
            roll_deg: -0.15,
        }
    }

    fn sigma_s() -> Matrix3<f64> {
        Matrix3::from_diagonal(&Vector3::new(
            0.08f64.powi(2),
            0.06f64.powi(2),
            0.07f64.powi(2),
        ))
    }

    /// A position at slide (x, y), range `range` toward S-angle `ang_deg`,
    /// given as `(x, y, z, range, ang_deg)`,
    /// the port's true centre from the true correction; the located q is the
    /// true one in S plus noise drawn from `cov_s` (and the truth's sigma).
    fn position(
        rng: &mut ChaCha8Rng,
        (x, y, z, range, ang_deg): (f64, f64, f64, f64, f64),
        yaw_measured: bool,
        c: &MountCorrection,
    ) -> Observation {
        let a = ang_deg.to_radians();
        let q_true = [range * a.cos(), range * a.sin()];
        let mut o = Observation {
            x_mm: x,
            y_mm: y,
            yaw_deg: 90.0,
            yaw_measured,
            q_mm: q_true,
            z_c_mm: z,
            cov_s: sigma_s(),
            truth_mm: Vector3::zeros(),
        };
        let (p, _, _) = world_point(&o, &c.params());
        let cfg = CalibConfig::default();
        let n = |rng: &mut ChaCha8Rng, s: f64| -> f64 {
            let z: f64 = StandardNormal.sample(rng);
            z * s
        };
        o.truth_mm = p + Vector3::new(
            n(rng, cfg.truth_sigma_mm),
            n(rng, cfg.truth_sigma_mm),
            n(rng, cfg.truth_sigma_mm),
        );
        o.q_mm = [q_true[0] + n(rng, 0.08), q_true[1] + n(rng, 0.06)];
        o.z_c_mm = z + n(rng, 0.07);
        o
    }

    fn six_positions(seed: u64, yaw_measured: bool) -> Vec<Observation> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let c = truth();
        [
            (300.0, -50.0, 300.0, 180.0),
            (300.0, 0.0, 450.0, 175.0),
            (300.0, 50.0, 600.0, 185.0),
            (250.0, -30.0, 350.0, 190.0),
            (250.0, 30.0, 700.0, 170.0),
            (280.0, 10.0, 500.0, 181.0),
        ]
        .iter()
        .map(|&(x, y, r, a)| {
            let z = 150.0 + rng.gen_range(0.0..40.0);
            position(&mut rng, (x, y, z, r, a), yaw_measured, &c)
        })
        .collect()
    }

    #[test]
    fn jacobians_match_central_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let o = position(
            &mut rng,
            (300.0, 10.0, 170.0, 420.0, 172.0),
            false,
            &truth(),
        );
        let t = truth().params();
        let (_, j, jq) = world_point(&o, &t);
        for k in 0..6 {
            let h = if Param::ALL[k].is_angle() { 1e-7 } else { 1e-5 };
            let (mut tp, mut tm) = (t, t);
            tp[k] += h;
            tm[k] -= h;
            let d = (world_point(&o, &tp).0 - world_point(&o, &tm).0) / (2.0 * h);
            assert!(
                (d - j.column(k)).norm() < 1e-5,
                "θ column {k}: {d} vs {}",
                j.column(k)
            );
        }
        for k in 0..3 {
            let h = 1e-5;
            let (mut op, mut om) = (o.clone(), o.clone());
            match k {
                0 | 1 => {
                    op.q_mm[k] += h;
                    om.q_mm[k] -= h;
                }
                _ => {
                    op.z_c_mm += h;
                    om.z_c_mm -= h;
                }
            }
            let d = (world_point(&op, &t).0 - world_point(&om, &t).0) / (2.0 * h);
            assert!((d - jq.column(k)).norm() < 1e-6, "q column {k}");
        }
    }

    #[test]
    fn zero_correction_is_the_nominal_transform() {
        // yaw 90°: S's x is the world's +y; q = (−300, 0) sits at world (x, y − 300).
        let o = Observation {
            x_mm: 302.0,
            y_mm: 355.0,
            yaw_deg: 90.0,
            yaw_measured: false,
            q_mm: [-300.0, 3.0],
            z_c_mm: 170.0,
            cov_s: sigma_s(),
            truth_mm: Vector3::zeros(),
        };
        let (p, _, _) = world_point(&o, &Vector6::zeros());
        assert!((p - Vector3::new(302.0 - 3.0, 355.0 - 300.0, 170.0)).norm() < 1e-9);
        // a pure pitch tips the far point down: z −= qx·sin(pitch)
        let c = MountCorrection {
            pitch_deg: 0.25,
            ..Default::default()
        };
        let (p2, _, _) = world_point(&o, &c.params());
        let dz = 300.0 * 0.25f64.to_radians().sin();
        assert!((p2.z - (170.0 + dz)).abs() < 1e-9, "{}", p2.z);
    }

    #[test]
    fn recovers_the_mounting_error_within_its_sigmas() {
        let mut worst: f64 = 0.0;
        for seed in 0..40 {
            let obs = six_positions(seed, false);
            let cal = calibrate(&obs, &CalibConfig::default()).expect("calibrates");
            assert!(cal.fixed.is_empty(), "seed {seed}: fixed {:?}", cal.fixed);
            let e = cal.correction.params() - truth().params();
            let d2 = (e.transpose() * cal.covariance.try_inverse().unwrap() * e)[0];
            worst = worst.max(d2);
            assert!(cal.before.rms_mm > 5.0, "the yaw error shows before");
            assert!(cal.after.rms_mm < 0.3, "seed {seed}: after {:?}", cal.after);
            // extrapolating from five positions to the sixth
            assert!(
                cal.leave_one_out.rms_mm < 0.6,
                "seed {seed}: {:?}",
                cal.leave_one_out
            );
            assert!(
                cal.leave_one_out.max_mm < 1.0,
                "seed {seed}: {:?}",
                cal.leave_one_out
            );
            for p in &cal.positions {
                assert!(p.left_out_d2 < 25.0, "seed {seed}: {p:?}");
            }
        }
        // 6 dof: P(χ²₆ > 30) ≈ 4e-5 — the sigmas are honest, not loose by much
        assert!(worst < 30.0, "worst squared Mahalanobis {worst}");
    }

    #[test]
    fn sigmas_are_honest_over_many_seeds() {
        // the mean squared Mahalanobis error of θ̂ should be close to 6
        let n = 200;
        let mut sum = 0.0;
        for seed in 100..100 + n {
            let obs = six_positions(seed, false);
            let cal = calibrate(&obs, &CalibConfig::default()).unwrap();
            let e = cal.correction.params() - truth().params();
            sum += (e.transpose() * cal.covariance.try_inverse().unwrap() * e)[0];
        }
        let mean = sum / n as f64;
        assert!((4.5..7.5).contains(&mean), "mean d² {mean}, expected ≈ 6");
    }

    #[test]
    fn a_reference_measures_the_yaw_per_scan() {
        let obs = six_positions(3, true);
        let mut truth_no_yaw = truth();
        truth_no_yaw.yaw_deg = 0.0;
        let cal = calibrate(&obs, &CalibConfig::default()).unwrap();
        assert_eq!(cal.measured_per_scan, vec![Param::Yaw]);
        assert!(!cal.fixed.contains(&Param::Yaw));
        assert_eq!(cal.correction.yaw_deg, 0.0);
        let e = cal.correction.params() - truth_no_yaw.params();
        assert!(e.fixed_rows::<3>(0).norm() < 0.3, "{:?}", cal.correction);
    }

    #[test]
    fn one_range_cannot_tell_pitch_from_dz() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let c = truth();
        // the same range and direction everywhere, only slid along x/y
        let obs: Vec<Observation> = (0..6)
            .map(|k| {
                let z = 150.0 + 5.0 * k as f64;
                let (x, y) = (300.0 + 10.0 * k as f64, -20.0 + 8.0 * k as f64);
                position(&mut rng, (x, y, z, 400.0, 180.0), true, &c)
            })
            .collect();
        let cal = calibrate(&obs, &CalibConfig::default()).expect("degenerate is not an error");
        assert!(
            cal.fixed.contains(&Param::Pitch) || cal.fixed.contains(&Param::Dz),
            "fixed {:?}",
            cal.fixed
        );
        assert!(!(cal.fixed.contains(&Param::Pitch) && cal.fixed.contains(&Param::Dz)));
        // it still corrects what it can at that range
        assert!(cal.before.rms_mm > 1.0);
        assert!(cal.after.rms_mm < 0.3, "{:?}", cal.after);
        // a new position at that range is predicted well, and honestly
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        let o = position(&mut rng, (310.0, 5.0, 160.0, 400.0, 180.0), true, &c);
        let (p, _, _) = world_point(&o, &cal.correction.params());
        let e = (p - o.truth_mm).norm();
        assert!(e < 0.4, "error {e}");
        // at another range the fixed parameter's prior shows in the propagated sigma
        let far = position(&mut rng, (310.0, 5.0, 160.0, 800.0, 180.0), true, &c);
        let near_s = propagate(&o, &cal).trace().sqrt();
        let far_s = propagate(&far, &cal).trace().sqrt();
        assert!(far_s > 2.0 * near_s, "near {near_s}, far {far_s}");
    }

    #[test]
    fn too_few_positions_fail() {
        let obs = six_positions(1, false);
        assert_eq!(
            calibrate(&obs[..2], &CalibConfig::default()),
            Err(CalibError::TooFewPositions { got: 2, need: 3 })
        );
    }

    #[test]
    fn a_truth_far_from_its_port_fails_naming_it() {
        let mut obs = six_positions(5, false);
        obs[4].truth_mm.z += 6.0;
        match calibrate(&obs, &CalibConfig::default()) {
            Err(CalibError::PositionUnexplained { index, .. }) => assert_eq!(index, 4),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn noise_larger_than_declared_fails() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut obs = six_positions(6, false);
        for o in &mut obs {
            o.truth_mm += Vector3::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), 0.0);
        }
        assert!(calibrate(&obs, &CalibConfig::default()).is_err());
    }

    #[test]
    fn bad_input_is_a_value() {
        let mut obs = six_positions(2, false);
        obs[1].cov_s[(0, 0)] = f64::NAN;
        assert!(matches!(
            calibrate(&obs, &CalibConfig::default()),
            Err(CalibError::InvalidPosition { index: 1, .. })
        ));
        let mut obs = six_positions(2, false);
        obs[2].cov_s = -Matrix3::identity();
        assert!(matches!(
            calibrate(&obs, &CalibConfig::default()),
            Err(CalibError::InvalidPosition { index: 2, .. })
        ));
    }

    #[test]
    fn deterministic() {
        let obs = six_positions(8, false);
        let a = calibrate(&obs, &CalibConfig::default()).unwrap();
        let b = calibrate(&obs, &CalibConfig::default()).unwrap();
        assert_eq!(a, b);
    }
}
