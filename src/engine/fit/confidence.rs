//! Stage 6, covariance and confidence: the circle's covariance and the
//! wall's, in the scanner frame, then the pose's own uncertainty through the
//! pose model (src/engine/pose.rs), and the probability of the tolerance.

use super::super::pose::{propagate, RigPose};
use super::super::prob::prob_within_ball;
use super::super::scan::Scan;
use super::super::transform::wrap180;
use super::super::{EdgePoint, FitDiagnostics, LocateConfig, Location, Method, SensorFrameCentre};
use super::Found;
use nalgebra::{Matrix3, Vector3};

pub(super) fn to_location(
    scan: &Scan,
    cfg: &LocateConfig,
    f: Found,
    rows: &[(f64, Vec<usize>)],
    n_cands: usize,
) -> Location {
    let sensor = &scan.sensor;
    let sign = sensor.direction.sign();
    let w = f.wall;
    let c = f.circle.circle;
    // Sensor frame S (ccw): foot direction u, tangent t = u rotated +90°.
    let (su, cu) = w.foot_angle.sin_cos();
    let u = Vector3::new(cu, su, 0.0);
    let t = Vector3::new(-su, cu, 0.0);
    // the S point of wall coordinate s (the centre's q is s_point(c.cx))
    let s_point = |s: f64| -> [f64; 2] {
        let v = u * w.dist + t * s;
        [v.x, v.y]
    };
    let pose = RigPose {
        x_mm: sensor.x_mm,
        y_mm: sensor.y_mm,
        yaw_rad: f.yaw_deg.to_radians(),
        yaw_measured: f.yaw_var_rad2.is_some(),
        correction: cfg.mount.unwrap_or_default(),
    };
    let q = s_point(c.cx);
    let centre = pose.to_world(q, c.cy);
    let rot = pose.rotation();
    let t_w = rot * t;
    let normal = -(rot * u);

    // The fit's own covariance in the (t, u, z) wall frame, then in S.
    let cov_fit = f.circle.cov;
    let mut cw = Matrix3::zeros();
    cw[(0, 0)] = cov_fit[0][0];
    cw[(2, 2)] = cov_fit[1][1];
    cw[(0, 2)] = cov_fit[0][1];
    cw[(2, 0)] = cov_fit[0][1];
    // depth: the wall offset, and its tilt at the centre's lateral offset
    cw[(1, 1)] = w.var_dist + c.cx * c.cx * w.var_angle;
    let basis = Matrix3::from_columns(&[t, u, Vector3::z()]);
    let cov_s = basis * cw * basis.transpose();
    // The pose: the yaw (measured or prior), tilt and position, or a calibration.
    let budget = propagate(&pose, q, &cov_s, f.yaw_var_rad2, &cfg.prior_for(sensor));
    let cov = budget.total();
    let in_plane = {
        let b = nalgebra::Matrix3x2::from_columns(&[t_w, Vector3::z()]);
        (b.transpose() * cov * b)
            .symmetric_eigen()
            .eigenvalues
            .max()
    };
    let confidence = prob_within_ball(&cov, cfg.tolerance_mm);

    let edge_points = f
        .points
        .iter()
        .zip(&f.circle.inlier)
        .map(|(q, &used)| {
            let pw = pose.to_world(s_point(q.x), q.y);
            let theta = w.foot_angle + (q.x / w.dist).atan();
            EdgePoint {
                x_mm: pw.x,
                y_mm: pw.y,
                z_mm: pw.z,
                angle_deg: (sign * theta.to_degrees()).rem_euclid(360.0),
                distance_mm: w.range_at(theta),
                sigma_mm: q.sx,
                used,
            }
        })
        .collect();
    let dof = f.circle.dof.max(1);
    Location {
        method: Method::Fit,
        center_mm: [centre.x, centre.y, centre.z],
        radius_mm: c.r,
        radius_sigma_mm: cov_fit[2][2].max(0.0).sqrt(),
        normal: [normal.x, normal.y, normal.z],
        covariance: cov,
        uncertainty_mm: in_plane.max(0.0).sqrt(),
        confidence,
        tolerance_mm: cfg.tolerance_mm,
        edge_points,
        sensor_yaw_deg: pose.effective_yaw_deg(),
        yaw_correction_deg: wrap180(pose.effective_yaw_deg() - sensor.yaw_deg),
        sensor_frame: Some(SensorFrameCentre {
            q_mm: q,
            z_c_mm: c.cy,
            covariance: cov_s,
        }),
        uncertainty: Some(budget),
        fit: Some(FitDiagnostics {
            layers: rows.len(),
            rotations: scan.rotations.len(),
            samples: scan.sample_count(),
            candidates: n_cands,
            wall_distance_mm: w.dist,
            wall_sigma_mm: w.sigma,
            wall_inliers: w.inliers,
            reference_beta_deg: f.ref_beta_deg,
            reference_sigma_deg: f.ref_sigma_deg,
            circle_rms_mm: f.circle.rms,
            chi2_per_dof: f.circle.chi2 / dof as f64,
            edge_points: f.points.len(),
            outliers: f.circle.inlier.iter().filter(|u| !**u).count(),
            rows_with_edges: f.rows_with_edges,
            iterations: f.circle.iterations,
            port_angle_deg: f.span_deg,
            unconstrained_radius_mm: f.unconstrained_r,
        }),
        paper: None,
    }
}
