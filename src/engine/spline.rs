//! Cubic spline interpolation with the not-a-knot end condition, as MATLAB's
//! `spline` and scipy's `CubicSpline(bc_type="not-a-knot")`.
//!
//! Not-a-knot is what the paper's MATLAB code used, and it needs no end
//! slopes we do not have. With 3 points it is the parabola through them and
//! with 2 the line, as in scipy. Outside the knots the end pieces extrapolate.

/// A piecewise cubic. Piece `i` on `[x[i], x[i+1]]` is
/// `y[i] + b[i] t + c[i] t^2 + d[i] t^3` with `t = x - x[i]`.
#[derive(Debug, Clone)]
pub struct CubicSpline {
    x: Vec<f64>,
    y: Vec<f64>,
    b: Vec<f64>,
    c: Vec<f64>,
    d: Vec<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SplineError {
    TooFewPoints,
    NotIncreasing,
    NotFinite,
}

impl CubicSpline {
    /// Builds the spline through `(x[i], y[i])`; `x` must be strictly increasing.
    pub fn not_a_knot(x: &[f64], y: &[f64]) -> Result<Self, SplineError> {
        let n = x.len();
        if n != y.len() || n < 2 {
            return Err(SplineError::TooFewPoints);
        }
        if x.iter().chain(y).any(|v| !v.is_finite()) {
            return Err(SplineError::NotFinite);
        }
        if x.windows(2).any(|w| w[1] <= w[0]) {
            return Err(SplineError::NotIncreasing);
        }
        let h: Vec<f64> = x.windows(2).map(|w| w[1] - w[0]).collect();
        let delta: Vec<f64> = (0..n - 1).map(|i| (y[i + 1] - y[i]) / h[i]).collect();
        // Second derivatives m[i] at the knots.
        let m: Vec<f64> = match n {
            2 => vec![0.0, 0.0],
            3 => {
                // The parabola through three points: constant second derivative.
                let c2 = 2.0 * (delta[1] - delta[0]) / (h[0] + h[1]);
                vec![c2, c2, c2]
            }
            _ => {
                // Interior equations i = 1..n-2, with m[0] and m[n-1]
                // eliminated by the not-a-knot conditions at x[1] and x[n-2].
                let k = n - 2;
                let mut sub = vec![0.0; k];
                let mut dia = vec![0.0; k];
                let mut sup = vec![0.0; k];
                let mut rhs = vec![0.0; k];
                for r in 0..k {
                    let i = r + 1;
                    sub[r] = h[i - 1];
                    dia[r] = 2.0 * (h[i - 1] + h[i]);
                    sup[r] = h[i];
                    rhs[r] = 6.0 * (delta[i] - delta[i - 1]);
                }
                // m0 = ((h0+h1) m1 - h0 m2) / h1
                let (h0, h1) = (h[0], h[1]);
                dia[0] += h0 * (h0 + h1) / h1;
                sup[0] -= h0 * h0 / h1;
                // m[n-1] = ((ha+hb) m[n-2] - hb m[n-3]) / ha, ha = h[n-3], hb = h[n-2]
                let (ha, hb) = (h[n - 3], h[n - 2]);
                dia[k - 1] += hb * (ha + hb) / ha;
                sub[k - 1] -= hb * hb / ha;
                let inner = solve_tridiagonal(&sub, &dia, &sup, &rhs);
                let mut m = Vec::with_capacity(n);
                let m1 = inner[0];
                let m2 = if k > 1 { inner[1] } else { inner[0] };
                m.push(((h0 + h1) * m1 - h0 * m2) / h1);
                m.extend_from_slice(&inner);
                let mb = inner[k - 1];
                let ma = if k > 1 { inner[k - 2] } else { inner[0] };
                m.push(((ha + hb) * mb - hb * ma) / ha);
                m
            }
        };
        let mut b = Vec::with_capacity(n - 1);
        let mut c = Vec::with_capacity(n - 1);
        let mut d = Vec::with_capacity(n - 1);
        for i in 0..n - 1 {
            b.push(delta[i] - h[i] * (2.0 * m[i] + m[i + 1]) / 6.0);
            c.push(m[i] / 2.0);
            d.push((m[i + 1] - m[i]) / (6.0 * h[i]));
        }
        Ok(CubicSpline {
            x: x.to_vec(),
            y: y.to_vec(),
            b,
            c,
            d,
        })
    }

    #[inline]
    fn piece(&self, i: usize, xv: f64) -> f64 {
        let t = xv - self.x[i];
        self.y[i] + t * (self.b[i] + t * (self.c[i] + t * self.d[i]))
    }

    fn index(&self, xv: f64) -> usize {
        let last = self.x.len() - 2;
        match self.x.partition_point(|&k| k <= xv) {
            0 => 0,
            p => (p - 1).min(last),
        }
    }

    pub fn eval(&self, xv: f64) -> f64 {
        self.piece(self.index(xv), xv)
    }

    /// Evaluates at increasing nodes in one walk over the pieces.
    pub fn eval_sorted(&self, nodes: &[f64], out: &mut Vec<f64>) {
        out.clear();
        let last = self.x.len() - 2;
        let mut i = 0usize;
        for &xv in nodes {
            while i < last && self.x[i + 1] <= xv {
                i += 1;
            }
            out.push(self.piece(i, xv));
        }
    }
}

/// Thomas algorithm. The not-a-knot system is diagonally dominant for any
/// increasing knots with bounded spacing ratios, which the caller's data have.
fn solve_tridiagonal(sub: &[f64], dia: &[f64], sup: &[f64], rhs: &[f64]) -> Vec<f64> {
    let n = dia.len();
    let mut cp = vec![0.0; n];
    let mut dp = vec![0.0; n];
    cp[0] = sup[0] / dia[0];
    dp[0] = rhs[0] / dia[0];
    for i in 1..n {
        let den = dia[i] - sub[i] * cp[i - 1];
        cp[i] = sup[i] / den;
        dp[i] = (rhs[i] - sub[i] * dp[i - 1]) / den;
    }
    let mut xs = vec![0.0; n];
    xs[n - 1] = dp[n - 1];
    for i in (0..n - 1).rev() {
        xs[i] = dp[i] - cp[i] * xs[i + 1];
    }
    xs
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_on_cubics() {
        let f = |x: f64| 0.3 * x * x * x - 2.0 * x * x + 0.5 * x + 7.0;
        let x = [0.0, 0.7, 1.1, 2.5, 3.0, 4.2, 5.9, 6.0];
        let y: Vec<f64> = x.iter().map(|&v| f(v)).collect();
        let s = CubicSpline::not_a_knot(&x, &y).unwrap();
        for k in 0..=140 {
            let v = -0.5 + k as f64 * 0.05;
            assert!(
                (s.eval(v) - f(v)).abs() < 1e-9,
                "at {v}: {} vs {}",
                s.eval(v),
                f(v)
            );
        }
        // four points: the one cubic through them
        let s4 = CubicSpline::not_a_knot(&x[..4], &y[..4]).unwrap();
        assert!((s4.eval(1.7) - f(1.7)).abs() < 1e-9);
        // three points: a parabola, exact on quadratics
        let q = |x: f64| 2.0 * x * x - x + 1.0;
        let s3 = CubicSpline::not_a_knot(&[0.0, 1.0, 3.0], &[q(0.0), q(1.0), q(3.0)]).unwrap();
        assert!((s3.eval(2.2) - q(2.2)).abs() < 1e-12);
    }

    /// Reference values from scipy 1.x `CubicSpline(x, y)(xq)` (not-a-knot),
    /// made by `tests/fixtures/spline/make_reference.py` and committed.
    #[test]
    fn matches_scipy() {
        let text = include_str!("../../tests/fixtures/spline/scipy_reference.json");
        let cases: serde_json::Value = serde_json::from_str(text).unwrap();
        let cases = cases.as_array().unwrap();
        assert!(cases.len() >= 4);
        for case in cases {
            let get = |k: &str| -> Vec<f64> {
                case[k]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect()
            };
            let (x, y, xq, yq) = (get("x"), get("y"), get("xq"), get("yq"));
            let s = CubicSpline::not_a_knot(&x, &y).unwrap();
            let mut out = Vec::new();
            s.eval_sorted(&xq, &mut out);
            for (i, (&got, &want)) in out.iter().zip(&yq).enumerate() {
                assert!(
                    (got - want).abs() <= 1e-9 * want.abs().max(1.0),
                    "case {}: at {} got {got} want {want}",
                    case["name"],
                    xq[i]
                );
                assert!((s.eval(xq[i]) - want).abs() <= 1e-9 * want.abs().max(1.0));
            }
        }
    }

    #[test]
    fn rejects_bad_knots() {
        assert_eq!(
            CubicSpline::not_a_knot(&[1.0], &[1.0]).unwrap_err(),
            SplineError::TooFewPoints
        );
        assert_eq!(
            CubicSpline::not_a_knot(&[1.0, 1.0, 2.0], &[1.0, 2.0, 3.0]).unwrap_err(),
            SplineError::NotIncreasing
        );
        assert_eq!(
            CubicSpline::not_a_knot(&[1.0, 2.0], &[f64::NAN, 2.0]).unwrap_err(),
            SplineError::NotFinite
        );
    }
}
