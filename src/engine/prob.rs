//! Probabilities from a Gaussian error model: the calibrated confidence.

use std::sync::OnceLock;

/// Gauss–Legendre nodes and weights on [-1, 1].
fn gauss_legendre(n: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let mut x = (std::f64::consts::PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
        let mut dp = 0.0;
        for _ in 0..100 {
            let (mut p0, mut p1) = (1.0, x);
            for k in 2..=n {
                let p2 = ((2 * k - 1) as f64 * x * p1 - (k - 1) as f64 * p0) / k as f64;
                p0 = p1;
                p1 = p2;
            }
            dp = n as f64 * (x * p1 - p0) / (x * x - 1.0);
            let dx = p1 / dp;
            x -= dx;
            if dx.abs() < 1e-15 {
                break;
            }
        }
        out.push((x, 2.0 / ((1.0 - x * x) * dp * dp)));
    }
    out
}

fn nodes() -> &'static [(f64, f64)] {
    static N: OnceLock<Vec<(f64, f64)>> = OnceLock::new();
    N.get_or_init(|| gauss_legendre(32))
}

/// P(|e| <= t) for e ~ N(0, cov) in 3D, by quadrature over directions with
/// the radial integral in closed form.
pub fn prob_within_ball(cov: &nalgebra::Matrix3<f64>, t: f64) -> f64 {
    if !(t > 0.0) {
        return 0.0;
    }
    let sym = cov.symmetric_eigen();
    let lam: Vec<f64> = sym.eigenvalues.iter().map(|l| l.max(1e-12)).collect();
    let det_sqrt = (lam[0] * lam[1] * lam[2]).sqrt();
    let norm = (2.0 * std::f64::consts::PI).powf(-1.5) / det_sqrt;
    let gl = nodes();
    let n_phi = 64;
    let sq_pi_2 = (std::f64::consts::PI / 2.0).sqrt();
    let mut total = 0.0;
    for &(ct, wt) in gl {
        let st = (1.0 - ct * ct).max(0.0).sqrt();
        for k in 0..n_phi {
            let phi = 2.0 * std::f64::consts::PI * (k as f64 + 0.5) / n_phi as f64;
            let u = [st * phi.cos(), st * phi.sin(), ct];
            let q = u[0] * u[0] / lam[0] + u[1] * u[1] / lam[1] + u[2] * u[2] / lam[2];
            let tt = t * q.sqrt();
            let radial = q.powf(-1.5)
                * (sq_pi_2 * libm::erf(tt / 2f64.sqrt()) - tt * (-tt * tt / 2.0).exp());
            total += wt * (2.0 * std::f64::consts::PI / n_phi as f64) * radial;
        }
    }
    (norm * total).clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    #[test]
    fn isotropic_matches_chi3() {
        // For an isotropic Gaussian, P(|e| <= t) is the chi distribution with 3 dof.
        for &(s, t) in &[(1.0, 1.0), (1.0, 2.0), (0.5, 0.3), (2.0, 5.0)] {
            let x = t / s;
            let want = libm::erf(x / 2f64.sqrt())
                - (2.0 / std::f64::consts::PI).sqrt() * x * (-x * x / 2.0).exp();
            let got = prob_within_ball(&(Matrix3::identity() * (s * s)), t);
            assert!((got - want).abs() < 1e-6, "s={s} t={t}: {got} vs {want}");
        }
    }

    #[test]
    fn flat_covariance_is_the_2d_case() {
        // Two equal axes and a tiny third: P = 1 - exp(-t^2 / (2 s^2)).
        let cov = Matrix3::from_diagonal(&nalgebra::Vector3::new(0.04, 0.04, 1e-10));
        let got = prob_within_ball(&cov, 0.3);
        let want = 1.0 - (-0.09f64 / 0.08).exp();
        assert!((got - want).abs() < 1e-4, "{got} vs {want}");
        // one axis dominating: the 1D case, erf(t / (s sqrt 2))
        let cov = Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, 1e-10, 1e-10));
        assert!((prob_within_ball(&cov, 1.0) - libm::erf(1.0 / 2f64.sqrt())).abs() < 1e-3);
    }
}
