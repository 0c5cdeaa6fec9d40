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

/// `libm::erf(x)` is exactly 1.0 for x >= 6 (it returns `1 - tiny` there).
const ERF_ONE: f64 = 6.0;

#[inline]
fn erf_or_one(x: f64) -> f64 {
    if x >= ERF_ONE {
        1.0
    } else {
        libm::erf(x)
    }
}

/// The value the quadrature takes when the ball holds the whole
/// integration range (every node at the 8.5 clamp, every erf exactly 1):
/// the same sums, computed once.
fn saturated() -> f64 {
    static P: OnceLock<f64> = OnceLock::new();
    *P.get_or_init(|| {
        let q = normal_integral(8.5, |_| 1.0);
        normal_integral(8.5, |_| q).clamp(0.0, 1.0)
    })
}

fn nodes() -> &'static [(f64, f64)] {
    static N: OnceLock<Vec<(f64, f64)>> = OnceLock::new();
    N.get_or_init(|| gauss_legendre(40))
}

/// ∫_{-a}^{a} f(z) φ(z) dz by Gauss–Legendre, φ the standard normal density.
fn normal_integral(a: f64, f: impl Fn(f64) -> f64) -> f64 {
    let c = 1.0 / (2.0 * std::f64::consts::PI).sqrt();
    nodes()
        .iter()
        .map(|&(x, w)| {
            let z = a * x;
            w * a * f(z) * c * (-z * z / 2.0).exp()
        })
        .sum()
}

/// P(|e| <= t) for e ~ N(0, cov) in 3D.
///
/// In the eigenbasis, |e|^2 = l1 z1^2 + l2 z2^2 + l3 z3^2 with standard normal
/// z and l1 >= l2 >= l3. The z1 part is exact (an erf); z3 and z2 are
/// integrated by Gauss–Legendre over the range where the ball is reached,
/// so flat or needle-like covariances are as exact as round ones.
pub fn prob_within_ball(cov: &nalgebra::Matrix3<f64>, t: f64) -> f64 {
    if t.is_nan() || t <= 0.0 {
        return 0.0;
    }
    let mut lam: Vec<f64> = cov
        .symmetric_eigen()
        .eigenvalues
        .iter()
        .map(|l| l.max(1e-18))
        .collect();
    if lam.iter().any(|l| !l.is_finite()) {
        return 0.0;
    }
    lam.sort_by(|a, b| b.total_cmp(a));
    let (l1, l2, l3) = (lam[0], lam[1], lam[2]);
    let t2 = t * t;
    // Far inside the ball (t beyond ~8.5 sigma on every axis): z3max and
    // every z2max sit at the 8.5 clamp and every erf argument is >= 6, so
    // the quadrature below is a constant. Its value, without 1600 erfs.
    if t2 >= (72.25 * (l2 + l3) + 2.0 * ERF_ONE * ERF_ONE * l1) * (1.0 + 1e-9) {
        return saturated();
    }
    quadrature(t2, l1, l2, l3)
}

/// The nested Gauss–Legendre quadrature of `prob_within_ball`.
fn quadrature(t2: f64, l1: f64, l2: f64, l3: f64) -> f64 {
    let z3max = (t2 / l3).sqrt().min(8.5);
    let p = normal_integral(z3max, |z3| {
        let s3 = t2 - l3 * z3 * z3;
        if s3 <= 0.0 {
            return 0.0;
        }
        let z2max = (s3 / l2).sqrt().min(8.5);
        normal_integral(z2max, |z2| {
            let s2 = s3 - l2 * z2 * z2;
            if s2 <= 0.0 {
                0.0
            } else {
                erf_or_one((s2 / (2.0 * l1)).sqrt())
            }
        })
    });
    p.clamp(0.0, 1.0)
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
            assert!((got - want).abs() < 1e-5, "s={s} t={t}: {got} vs {want}");
        }
    }

    #[test]
    fn shortcuts_are_exact() {
        // erf is exactly 1 from 6 on, as erf_or_one assumes
        for x in [6.0, 6.5, 8.0, 30.0, 1e300] {
            assert_eq!(libm::erf(x), 1.0);
        }
        // the saturated value is what the quadrature gives there, bit for bit
        for &(l1, l2, l3, t) in &[
            (0.04, 0.01, 1e-6, 5.0),
            (0.1, 0.1, 0.05, 5.0),
            (1e-18, 1e-18, 1e-18, 0.1),
        ] {
            let t2: f64 = t * t;
            assert!(t2 >= 72.25 * (l2 + l3) + 72.0 * l1);
            assert_eq!(
                quadrature(t2, l1, l2, l3).clamp(0.0, 1.0).to_bits(),
                saturated().to_bits()
            );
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
