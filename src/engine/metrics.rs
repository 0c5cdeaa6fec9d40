//! Error figures (paper eq. 11-13) and the fusion of several positions.

use super::prob::prob_within_ball;
use nalgebra::{Matrix3, Vector3};

/// The paper's figures over n located centres against one true centre.
#[derive(Debug, Clone, PartialEq)]
pub struct ErrorMetrics {
    pub mae_mm: f64,
    pub mse_mm2: f64,
    pub rmse_mm: f64,
    pub rmse_3d_mm: f64,
    /// (v_i in the port plane, full 3D distance) per position.
    pub per_position: Vec<(f64, f64)>,
}

/// v_i is the distance between the located and the true centre in the port
/// plane (the paper's x-z plane: the normal component is dropped);
/// MAE = mean |v_i|, MSE = mean v_i^2, RMSE = sqrt(MSE). `rmse_3d_mm` uses the
/// full 3D distance.
pub fn error_metrics(
    centres: &[[f64; 3]],
    normal: [f64; 3],
    truth: [f64; 3],
) -> Option<ErrorMetrics> {
    if centres.is_empty() {
        return None;
    }
    let n = Vector3::from(normal);
    let n = if n.norm() > 0.0 {
        n.normalize()
    } else {
        Vector3::y()
    };
    let t = Vector3::from(truth);
    let per: Vec<(f64, f64)> = centres
        .iter()
        .map(|c| {
            let e = Vector3::from(*c) - t;
            let in_plane = e - n * e.dot(&n);
            (in_plane.norm(), e.norm())
        })
        .collect();
    let k = per.len() as f64;
    let mae = per.iter().map(|p| p.0.abs()).sum::<f64>() / k;
    let mse = per.iter().map(|p| p.0 * p.0).sum::<f64>() / k;
    let mse3 = per.iter().map(|p| p.1 * p.1).sum::<f64>() / k;
    Some(ErrorMetrics {
        mae_mm: mae,
        mse_mm2: mse,
        rmse_mm: mse.sqrt(),
        rmse_3d_mm: mse3.sqrt(),
        per_position: per,
    })
}

#[derive(Debug, Clone, PartialEq)]
pub struct Fused {
    pub center_mm: [f64; 3],
    pub covariance: Matrix3<f64>,
    pub uncertainty_mm: f64,
    pub confidence: f64,
    /// Chi-square of the positions about the fused centre, and its dof.
    pub chi2: f64,
    pub dof: usize,
}

fn floor_inverse(c: &Matrix3<f64>) -> Matrix3<f64> {
    let e = c.symmetric_eigen();
    let inv = e.eigenvalues.map(|l| 1.0 / l.max(1e-6));
    e.eigenvectors * Matrix3::from_diagonal(&inv) * e.eigenvectors.transpose()
}

/// Inverse-covariance weighted mean of several located centres. When they
/// disagree more than their covariances allow, the covariance is inflated by
/// the reduced chi-square, so the fused confidence stays honest.
pub fn fuse(
    items: &[([f64; 3], Matrix3<f64>)],
    normal: [f64; 3],
    tolerance_mm: f64,
) -> Option<Fused> {
    if items.is_empty() {
        return None;
    }
    let mut info = Matrix3::zeros();
    let mut acc = Vector3::zeros();
    for (c, cov) in items {
        let w = floor_inverse(cov);
        info += w;
        acc += w * Vector3::from(*c);
    }
    let mut cov = floor_inverse(&info);
    let c = cov * acc;
    let mut chi2 = 0.0;
    for (ci, covi) in items {
        let d = Vector3::from(*ci) - c;
        chi2 += (d.transpose() * floor_inverse(covi) * d)[(0, 0)];
    }
    let dof = 3 * (items.len() - 1);
    if dof > 0 && chi2 / dof as f64 > 1.0 {
        cov *= chi2 / dof as f64;
    }
    let n = Vector3::from(normal);
    let n = if n.norm() > 0.0 {
        n.normalize()
    } else {
        Vector3::y()
    };
    let p = Matrix3::identity() - n * n.transpose();
    let in_plane = p * cov * p;
    let unc = in_plane.symmetric_eigen().eigenvalues.max().max(0.0).sqrt();
    Some(Fused {
        center_mm: [c.x, c.y, c.z],
        covariance: cov,
        uncertainty_mm: unc,
        confidence: prob_within_ball(&cov, tolerance_mm),
        chi2,
        dof,
    })
}

/// One bin of a reliability table: answers whose confidence fell in
/// `[lo, hi)`, their mean confidence and how many were within tolerance.
#[derive(Debug, Clone, PartialEq)]
pub struct ReliabilityBin {
    pub lo: f64,
    pub hi: f64,
    pub n: usize,
    pub mean_confidence: f64,
    pub hit_rate: f64,
}

/// The reliability table of (confidence, hit) pairs over `bins` equal bins
/// of [0, 1] (the last one closed), and the expected calibration error:
/// the count-weighted mean of |mean confidence - hit rate| over the bins.
pub fn reliability(pairs: &[(f64, bool)], bins: usize) -> (Vec<ReliabilityBin>, f64) {
    let bins = bins.max(1);
    let mut out: Vec<ReliabilityBin> = (0..bins)
        .map(|k| ReliabilityBin {
            lo: k as f64 / bins as f64,
            hi: (k + 1) as f64 / bins as f64,
            n: 0,
            mean_confidence: 0.0,
            hit_rate: 0.0,
        })
        .collect();
    for &(c, hit) in pairs {
        let k = ((c.clamp(0.0, 1.0) * bins as f64) as usize).min(bins - 1);
        out[k].n += 1;
        out[k].mean_confidence += c;
        out[k].hit_rate += f64::from(u8::from(hit));
    }
    let mut ece = 0.0;
    for b in &mut out {
        if b.n > 0 {
            b.mean_confidence /= b.n as f64;
            b.hit_rate /= b.n as f64;
            ece += b.n as f64 * (b.mean_confidence - b.hit_rate).abs();
        }
    }
    let total = pairs.len().max(1) as f64;
    (out, ece / total)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reliability_by_hand() {
        // bin [0.8, 1]: 0.9 and 0.9, one hit: |0.9 - 0.5|; bin [0, 0.2): 0.1, a miss: 0.1
        let (t, ece) = reliability(&[(0.9, true), (0.9, false), (0.1, false), (1.0, true)], 5);
        assert_eq!((t[4].n, t[0].n, t[2].n), (3, 1, 0));
        assert!((t[4].mean_confidence - 2.8 / 3.0).abs() < 1e-12);
        assert!((t[4].hit_rate - 2.0 / 3.0).abs() < 1e-12);
        assert!((ece - (3.0 * (2.8 / 3.0 - 2.0 / 3.0) + 0.1) / 4.0).abs() < 1e-12);
    }

    #[test]
    fn paper_figures_by_the_formulas() {
        // The paper's three centres against (305, 0, 170): in the x-z plane
        // (normal +y) the errors are |(2.5846, 1)|, |(7.8808, 1)|, |(0.3776, 1)|.
        let c = [
            [307.5846, 9.8332, 171.0],
            [312.8808, 8.2293, 171.0],
            [305.3776, 9.4684, 171.0],
        ];
        let m = error_metrics(&c, [0.0, 1.0, 0.0], [305.0, 0.0, 170.0]).unwrap();
        let v: Vec<f64> = [(2.5846f64, 1.0f64), (7.8808, 1.0), (0.3776, 1.0)]
            .iter()
            .map(|(a, b)| a.hypot(*b))
            .collect();
        let mae = v.iter().sum::<f64>() / 3.0;
        let mse = v.iter().map(|x| x * x).sum::<f64>() / 3.0;
        assert!((m.mae_mm - mae).abs() < 1e-9);
        assert!((m.mse_mm2 - mse).abs() < 1e-9);
        assert!((m.rmse_mm - mse.sqrt()).abs() < 1e-9);
        // The paper's own MAE 3.9281 and RMSE 4.8966 are of this size.
        assert!(
            (m.mae_mm - 3.93).abs() < 0.6 && (m.rmse_mm - 4.90).abs() < 0.6,
            "{m:?}"
        );
        assert!(m.rmse_3d_mm > m.rmse_mm);
    }

    #[test]
    fn fusion_weights_by_covariance() {
        let a = ([0.0, 0.0, 0.0], Matrix3::identity() * 0.01);
        let b = ([1.0, 0.0, 0.0], Matrix3::identity() * 1.0);
        let f = fuse(&[a, b], [0.0, 1.0, 0.0], 1.0).unwrap();
        assert!(
            f.center_mm[0] > 0.0 && f.center_mm[0] < 0.05,
            "{:?}",
            f.center_mm
        );
        // consistent inputs: no inflation, the fused sigma is below the best input
        let f2 = fuse(
            &[
                ([0.0; 3], Matrix3::identity() * 0.04),
                ([0.01, 0.0, 0.0], Matrix3::identity() * 0.04),
            ],
            [0.0, 1.0, 0.0],
            1.0,
        )
        .unwrap();
        assert!(f2.uncertainty_mm < 0.2 && f2.uncertainty_mm > 0.13);
    }
}
