//! Robust line (plane trace) fits and circle fits, hand-written and tested.
//!
//! Every iterative routine has an explicit tolerance and iteration cap and
//! reports non-convergence as a value.

/// A line `{p : n . p = c}` with unit normal `n`, in a 2D frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Line {
    pub nx: f64,
    pub ny: f64,
    pub c: f64,
}

impl Line {
    #[inline]
    pub fn signed_distance(&self, x: f64, y: f64) -> f64 {
        self.nx * x + self.ny * y - self.c
    }
    /// Normalises so that `c >= 0`: `n` then points from the origin to the line.
    pub fn facing_origin_out(self) -> Line {
        if self.c < 0.0 {
            Line {
                nx: -self.nx,
                ny: -self.ny,
                c: -self.c,
            }
        } else {
            self
        }
    }
}

/// The result of a robust line fit.
#[derive(Debug, Clone, PartialEq)]
pub struct LineFit {
    pub line: Line,
    /// Robust scale of the inlier residuals (mm).
    pub sigma: f64,
    pub inliers: usize,
    /// Covariance of (normal angle [rad], c [mm]).
    pub var_angle: f64,
    pub var_c: f64,
    pub cov_angle_c: f64,
    pub iterations: usize,
    pub converged: bool,
}

/// Total least squares line through weighted points.
pub fn tls_line(pts: &[(f64, f64)], w: &[f64]) -> Option<Line> {
    let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for (&(x, y), &wi) in pts.iter().zip(w) {
        sw += wi;
        sx += wi * x;
        sy += wi * y;
    }
    if sw <= 0.0 {
        return None;
    }
    let (mx, my) = (sx / sw, sy / sw);
    let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
    for (&(x, y), &wi) in pts.iter().zip(w) {
        let (dx, dy) = (x - mx, y - my);
        sxx += wi * dx * dx;
        syy += wi * dy * dy;
        sxy += wi * dx * dy;
    }
    // The normal is the eigenvector of the scatter matrix with the smaller eigenvalue.
    let theta = 0.5 * (2.0 * sxy).atan2(sxx - syy); // direction of the line
    let (nx, ny) = (-theta.sin(), theta.cos());
    if !(nx.is_finite() && ny.is_finite()) {
        return None;
    }
    Some(Line {
        nx,
        ny,
        c: nx * mx + ny * my,
    })
}

pub fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let k = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    *m
}

/// Configuration of the robust line fit.
#[derive(Debug, Clone, Copy)]
pub struct RobustLineConfig {
    /// Tukey biweight tuning constant, in robust sigmas.
    pub tukey_c: f64,
    /// Floor on the residual scale (mm): the range quantisation and then some.
    pub min_sigma: f64,
    pub max_iterations: usize,
    /// Convergence: change of the normal angle (rad) and offset (mm).
    pub tolerance: f64,
}

impl Default for RobustLineConfig {
    fn default() -> Self {
        RobustLineConfig {
            tukey_c: 4.685,
            min_sigma: 0.2,
            max_iterations: 30,
            tolerance: 1e-7,
        }
    }
}

/// Calls a kernel compiled for AVX2 where the CPU has it, else the same
/// code for the baseline instruction set. A kernel's lane structure (not
/// the instruction set) fixes the order of every addition, so both give
/// the same bits.
macro_rules! dispatch {
    ($kernel:ident($($arg:expr),* $(,)?)) => {{
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked just above).
                unsafe { simd::avx2::$kernel($($arg),*) }
            } else {
                simd::$kernel($($arg),*)
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            simd::$kernel($($arg),*)
        }
    }};
}

/// The IRLS kernels: plain loops over `LANES` interleaved accumulators,
/// which the compiler turns into vector code.
mod simd {
    use super::Line;

    pub const LANES: usize = 8;

    #[inline(always)]
    fn lane_sum(a: &[f64; LANES]) -> f64 {
        ((a[0] + a[1]) + (a[2] + a[3])) + ((a[4] + a[5]) + (a[6] + a[7]))
    }

    /// Tukey-weighted moments of the points about `(x0, y0)`: sums of
    /// w, w dx, w dy, w dx², w dy², w dx dy, with w = (1 - u²)², u = d / cut
    /// inside the cut and 0 outside (u² >= 1 exactly when |u| >= 1).
    #[inline(always)]
    pub fn moments(
        xs: &[f64],
        ys: &[f64],
        line: &Line,
        inv_cut: f64,
        x0: f64,
        y0: f64,
    ) -> [f64; 6] {
        let n = xs.len().min(ys.len());
        let (xs, ys) = (&xs[..n], &ys[..n]);
        let mut acc = [[0.0f64; LANES]; 6];
        let step = |acc: &mut [[f64; LANES]; 6], l: usize, x: f64, y: f64| {
            let u = line.signed_distance(x, y) * inv_cut;
            let v = 1.0 - (u * u).min(1.0);
            let wt = v * v;
            let (dx, dy) = (x - x0, y - y0);
            let (wx, wy) = (wt * dx, wt * dy);
            acc[0][l] += wt;
            acc[1][l] += wx;
            acc[2][l] += wy;
            acc[3][l] += wx * dx;
            acc[4][l] += wy * dy;
            acc[5][l] += wx * dy;
        };
        let m = n - n % LANES;
        for (x, y) in xs[..m].chunks_exact(LANES).zip(ys[..m].chunks_exact(LANES)) {
            for l in 0..LANES {
                step(&mut acc, l, x[l], y[l]);
            }
        }
        for i in m..n {
            step(&mut acc, i - m, xs[i], ys[i]);
        }
        let mut out = [0.0; 6];
        for (o, a) in out.iter_mut().zip(&acc) {
            *o = lane_sum(a);
        }
        out
    }

    /// How many points have a |distance| to `line` below `limit`, below
    /// `edges[0]`, and at or above each edge (while below `limit`).
    #[inline(always)]
    pub fn abs_dist_counts(
        xs: &[f64],
        ys: &[f64],
        line: &Line,
        limit: f64,
        edges: &[f64; 5],
    ) -> (usize, usize, [usize; 5]) {
        let n = xs.len().min(ys.len());
        let (xs, ys) = (&xs[..n], &ys[..n]);
        let (mut kept, mut below) = (0u64, 0u64);
        let mut ge = [0u64; 5];
        for (&x, &y) in xs.iter().zip(ys) {
            let a = line.signed_distance(x, y).abs();
            let k = a < limit;
            kept += k as u64;
            below += (k & (a < edges[0])) as u64;
            for e in 0..5 {
                ge[e] += (k & (a >= edges[e])) as u64;
            }
        }
        (kept as usize, below as usize, ge.map(|v| v as usize))
    }

    /// Sums over the points with |d| < cut of 1, t and t² (t along the line),
    /// and how many they are (the sum of ones, exact in f64: one counter
    /// fewer in the loop).
    #[inline(always)]
    pub fn inlier_moments(xs: &[f64], ys: &[f64], line: &Line, cut: f64) -> ([f64; 3], usize) {
        let n = xs.len().min(ys.len());
        let (xs, ys) = (&xs[..n], &ys[..n]);
        let (tx, ty) = (-line.ny, line.nx);
        let mut acc = [[0.0f64; LANES]; 3];
        let step = |acc: &mut [[f64; LANES]; 3], l: usize, x: f64, y: f64| {
            let keep = line.signed_distance(x, y).abs() < cut;
            let t = tx * x + ty * y;
            // a mask product, not a select: it vectorises (t × 0 adds a
            // zero of either sign, which changes no sum)
            let one = f64::from(u8::from(keep));
            let t = t * one;
            acc[0][l] += one;
            acc[1][l] += t;
            acc[2][l] += t * t;
        };
        let m = n - n % LANES;
        for (x, y) in xs[..m].chunks_exact(LANES).zip(ys[..m].chunks_exact(LANES)) {
            for l in 0..LANES {
                step(&mut acc, l, x[l], y[l]);
            }
        }
        for i in m..n {
            step(&mut acc, i - m, xs[i], ys[i]);
        }
        let ones = lane_sum(&acc[0]);
        ([ones, lane_sum(&acc[1]), lane_sum(&acc[2])], ones as usize)
    }

    /// Appends to `out` the |distances| `v` of the points to `line` with
    /// `lo <= v < hi` and `v < limit`, in order: the test of 64 values is
    /// packed into a bit mask (vector compares, no branch per value), then
    /// the few set bits are visited (their distances computed again, the
    /// same expression, so the same bits).
    #[inline(always)]
    pub fn select_range(
        (xs, ys, line): (&[f64], &[f64], &Line),
        [lo, hi, limit]: [f64; 3],
        out: &mut Vec<f64>,
    ) {
        for (cx, cy) in xs.chunks(64).zip(ys.chunks(64)) {
            let mut m = 0u64;
            for (k, (&x, &y)) in cx.iter().zip(cy).enumerate() {
                let v = line.signed_distance(x, y).abs();
                m |= (((v >= lo) & (v < hi) & (v < limit)) as u64) << k;
            }
            while m != 0 {
                let k = m.trailing_zeros() as usize;
                out.push(line.signed_distance(cx[k], cy[k]).abs());
                m &= m - 1;
            }
        }
    }

    /// How many points have a squared residual below `bm`.
    #[inline(always)]
    pub fn count_below(xs: &[f64], ys: &[f64], line: &Line, bm: f64) -> usize {
        let mut c = 0u64;
        for (&x, &y) in xs.iter().zip(ys) {
            c += (line.signed_distance(x, y).powi(2) < bm) as u64;
        }
        c as usize
    }

    #[cfg(target_arch = "x86_64")]
    pub mod avx2 {
        use super::super::Line;

        #[target_feature(enable = "avx2")]
        pub unsafe fn moments(
            xs: &[f64],
            ys: &[f64],
            line: &Line,
            inv_cut: f64,
            x0: f64,
            y0: f64,
        ) -> [f64; 6] {
            super::moments(xs, ys, line, inv_cut, x0, y0)
        }

        #[target_feature(enable = "avx2")]
        pub unsafe fn abs_dist_counts(
            xs: &[f64],
            ys: &[f64],
            line: &Line,
            limit: f64,
            edges: &[f64; 5],
        ) -> (usize, usize, [usize; 5]) {
            super::abs_dist_counts(xs, ys, line, limit, edges)
        }

        #[target_feature(enable = "avx2")]
        pub unsafe fn inlier_moments(
            xs: &[f64],
            ys: &[f64],
            line: &Line,
            cut: f64,
        ) -> ([f64; 3], usize) {
            super::inlier_moments(xs, ys, line, cut)
        }

        #[target_feature(enable = "avx2")]
        pub unsafe fn select_range(
            pts: (&[f64], &[f64], &Line),
            bounds: [f64; 3],
            out: &mut Vec<f64>,
        ) {
            super::select_range(pts, bounds, out)
        }

        #[target_feature(enable = "avx2")]
        pub unsafe fn count_below(xs: &[f64], ys: &[f64], line: &Line, bm: f64) -> usize {
            super::count_below(xs, ys, line, bm)
        }
    }
}

/// The exact `median` (element `len / 2` in order) of the kept `|d|`
/// (those below `limit`) of the points to `line`, or `None` when fewer than
/// 3 are kept. The counts locate the median's rank against a window of
/// edges guessed around the last median, so that usually only the values in
/// one quarter of it are selected from.
fn median_kept(
    (xs, ys, line): (&[f64], &[f64], &Line),
    limit: f64,
    edges: &[f64; 5],
    (kept, below, ge): (usize, usize, [usize; 5]),
    buf: &mut Vec<f64>,
) -> Option<f64> {
    if kept < 3 {
        return None;
    }
    let k = kept / 2;
    let mut from = below;
    let mut found = None;
    for q in 0..4 {
        let in_q = ge[q] - ge[q + 1];
        if k >= from && k < from + in_q {
            found = Some((edges[q], edges[q + 1], k - from));
            break;
        }
        from += in_q;
    }
    let (lo, hi, rank) = found.unwrap_or((f64::NEG_INFINITY, f64::INFINITY, k));
    // (no data-dependent branch per value: it would mispredict)
    buf.clear();
    dispatch!(select_range((xs, ys, line), [lo, hi, limit], buf));
    let (_, m, _) = buf.select_nth_unstable_by(rank, |a, b| a.total_cmp(b));
    Some(*m)
}

/// The weighted TLS line from the Tukey-weighted moments of the residuals of
/// `line` at `cut`, taken about `(x0, y0)` (the previous weighted mean,
/// close to the new one, so no precision is lost). Returns the line and the
/// new weighted mean.
fn weighted_tls(
    xs: &[f64],
    ys: &[f64],
    line: &Line,
    cut: f64,
    (x0, y0): (f64, f64),
) -> Option<(Line, (f64, f64))> {
    let [sw, sx, sy, mxx, myy, mxy] = dispatch!(moments(xs, ys, line, 1.0 / cut, x0, y0));
    if sw <= 0.0 {
        return None;
    }
    let (ex, ey) = (sx / sw, sy / sw);
    let sxx = mxx - sx * ex;
    let syy = myy - sy * ey;
    let sxy = mxy - sx * ey;
    let (mx, my) = (x0 + ex, y0 + ey);
    // The normal is the eigenvector of the scatter matrix with the smaller eigenvalue.
    let theta = 0.5 * (2.0 * sxy).atan2(sxx - syy); // direction of the line
    let (nx, ny) = (-theta.sin(), theta.cos());
    if !(nx.is_finite() && ny.is_finite()) {
        return None;
    }
    Some((
        Line {
            nx,
            ny,
            c: nx * mx + ny * my,
        },
        (mx, my),
    ))
}

/// Robust line fit: least-median-of-squares start over a deterministic set of
/// candidate pairs, then iteratively reweighted TLS with Tukey's biweight.
/// The port, what is behind it, side walls and stray returns are outliers.
pub fn robust_line(pts: &[(f64, f64)], cfg: &RobustLineConfig) -> Option<LineFit> {
    let n = pts.len();
    if n < 3 {
        return None;
    }
    // LMedS start from up to ~24 spread points.
    let k = n.min(24);
    let pick: Vec<usize> = (0..k).map(|i| i * (n - 1) / (k - 1).max(1)).collect();
    let mut best: Option<(f64, Line)> = None;
    let stride = (n / 400).max(1); // the median is judged on a subsample
    let (sx, sy): (Vec<f64>, Vec<f64>) = pts.iter().step_by(stride).copied().unzip();
    let m = sx.len();
    let kmed = m / 2;
    let mut res = Vec::with_capacity(m);
    for a in 0..k {
        for b in a + 1..k {
            let (p, q) = (pts[pick[a]], pts[pick[b]]);
            let (dx, dy) = (q.0 - p.0, q.1 - p.1);
            let len = (dx * dx + dy * dy).sqrt();
            if len < 1e-6 {
                continue;
            }
            let l = Line {
                nx: -dy / len,
                ny: dx / len,
                c: (-dy * p.0 + dx * p.1) / len,
            };
            // The median beats the best so far exactly when more than half
            // of the squared residuals lie below it: count before selecting,
            // and stop counting once the outcome is certain.
            if let Some((bm, _)) = best {
                let mut below = 0usize;
                let mut done = 0usize;
                let mut decided = false;
                for (xc, yc) in sx.chunks(128).zip(sy.chunks(128)) {
                    below += dispatch!(count_below(xc, yc, &l, bm));
                    done += xc.len();
                    if below > kmed || below + (m - done) <= kmed {
                        decided = true;
                        break;
                    }
                }
                debug_assert!(decided);
                if below <= kmed {
                    continue;
                }
            }
            res.clear();
            res.extend(
                sx.iter()
                    .zip(&sy)
                    .map(|(&x, &y)| l.signed_distance(x, y).powi(2)),
            );
            let med = median(&mut res);
            if best.as_ref().is_none_or(|(m, _)| med < *m) {
                best = Some((med, l));
            }
        }
    }
    let (med, line) = best?;
    let sigma = (1.4826 * (1.0 + 5.0 / (n as f64 - 2.0).max(1.0)) * med.sqrt()).max(cfg.min_sigma);
    robust_line_from(pts, line, sigma, cfg)
}

/// Relative change of the robust scale below which it is held fixed.
const SCALE_SETTLED: f64 = 1e-3;

/// Iteratively reweighted TLS (Tukey's biweight) from a given start line and scale.
pub fn robust_line_from(
    pts: &[(f64, f64)],
    start: Line,
    sigma0: f64,
    cfg: &RobustLineConfig,
) -> Option<LineFit> {
    let n = pts.len();
    if n < 3 {
        return None;
    }
    let mut xs = Vec::with_capacity(n);
    xs.extend(pts.iter().map(|p| p.0));
    let mut ys = Vec::with_capacity(n);
    ys.extend(pts.iter().map(|p| p.1));
    let mut line = start;
    let mut sigma = sigma0.max(cfg.min_sigma);
    let mut buf = Vec::new();
    // the median |residual| is guessed from the last one
    let mut guess = sigma / 1.4826;
    let mut mean = (
        xs.iter().sum::<f64>() / n as f64,
        ys.iter().sum::<f64>() / n as f64,
    );
    let mut converged = false;
    let mut scale_settled = false;
    let mut iterations = 0;
    for it in 0..cfg.max_iterations {
        iterations = it + 1;
        let cut = cfg.tukey_c * sigma;
        let Some((new, m)) = weighted_tls(&xs, &ys, &line, cut, mean) else {
            break;
        };
        mean = m;
        let new = if new.nx * line.nx + new.ny * line.ny < 0.0 {
            Line {
                nx: -new.nx,
                ny: -new.ny,
                c: -new.c,
            }
        } else {
            new
        };
        let dang = (new.nx * line.ny - new.ny * line.nx).abs();
        let dc = (new.c - line.c).abs();
        line = new;
        // Re-estimate the scale from the residuals of the points kept, until
        // it settles (a relative change below `SCALE_SETTLED`): from then on
        // the line alone iterates, with the scale held.
        if !scale_settled {
            let limit = 3.0 * cut;
            let g = guess;
            let edges = [g * 0.85, g * 0.925, g, g * 1.075, g * 1.15];
            let counts = dispatch!(abs_dist_counts(&xs, &ys, &line, limit, &edges));
            if let Some(m) = median_kept((&xs, &ys, &line), limit, &edges, counts, &mut buf) {
                let new_sigma = (1.4826 * m).max(cfg.min_sigma);
                scale_settled = (new_sigma - sigma).abs() <= SCALE_SETTLED * sigma;
                sigma = new_sigma;
                guess = m;
            }
        }
        if dang < cfg.tolerance && dc < cfg.tolerance * 1e3 {
            converged = true;
            break;
        }
    }
    // Covariance from the inliers: normal angle and offset.
    let cut = cfg.tukey_c * sigma;
    let ([sw, st, stt], inliers) = dispatch!(inlier_moments(&xs, &ys, &line, cut));
    if inliers < 3 {
        return None;
    }
    // Residual r = n(phi).p - c; d r/d phi = t, d r/d c = -1. Normal equations:
    // [stt, -st; -st, sw] / sigma^2.
    let det = stt * sw - st * st;
    if det <= 0.0 {
        return None;
    }
    let s2 = sigma * sigma;
    let var_angle = s2 * sw / det;
    let var_c = s2 * stt / det;
    let cov_angle_c = s2 * st / det;
    Some(LineFit {
        line,
        sigma,
        inliers,
        var_angle,
        var_c,
        cov_angle_c,
        iterations,
        converged,
    })
}

/// A circle in a 2D frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Circle {
    pub cx: f64,
    pub cy: f64,
    pub r: f64,
}

/// Taubin's algebraic circle fit (Taubin 1991, as in Chernov's "Circular and
/// linear regression"): a good start for the geometric fit, also on arcs.
pub fn taubin(pts: &[(f64, f64)]) -> Option<Circle> {
    let n = pts.len();
    if n < 3 {
        return None;
    }
    let nf = n as f64;
    let (mx, my) = pts
        .iter()
        .fold((0.0, 0.0), |(a, b), &(x, y)| (a + x, b + y));
    let (mx, my) = (mx / nf, my / nf);
    let (mut mxx, mut myy, mut mxy, mut mxz, mut myz, mut mzz) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for &(x, y) in pts {
        let (xi, yi) = (x - mx, y - my);
        let zi = xi * xi + yi * yi;
        mxy += xi * yi;
        mxx += xi * xi;
        myy += yi * yi;
        mxz += xi * zi;
        myz += yi * zi;
        mzz += zi * zi;
    }
    mxx /= nf;
    myy /= nf;
    mxy /= nf;
    mxz /= nf;
    myz /= nf;
    mzz /= nf;
    let mz = mxx + myy;
    let cov_xy = mxx * myy - mxy * mxy;
    let var_z = mzz - mz * mz;
    let a3 = 4.0 * mz;
    let a2 = -3.0 * mz * mz - mzz;
    let a1 = var_z * mz + 4.0 * cov_xy * mz - mxz * mxz - myz * myz;
    let a0 = mxz * (mxz * myy - myz * mxy) + myz * (myz * mxx - mxz * mxy) - var_z * cov_xy;
    let a22 = a2 + a2;
    let a33 = a3 + a3 + a3;
    // Newton from x = 0 on the characteristic polynomial.
    let (mut x, mut y) = (0.0f64, a0);
    for _ in 0..99 {
        let dy = a1 + x * (a22 + a33 * x);
        if dy == 0.0 {
            break;
        }
        let xnew = x - y / dy;
        if xnew == x || !xnew.is_finite() {
            break;
        }
        let ynew = a0 + xnew * (a1 + xnew * (a2 + xnew * a3));
        if ynew.abs() >= y.abs() {
            break;
        }
        x = xnew;
        y = ynew;
    }
    let det = x * x - x * mz + cov_xy;
    if det.abs() < 1e-300 {
        return None;
    }
    let cx = (mxz * (myy - x) - myz * mxy) / det / 2.0;
    let cy = (myz * (mxx - x) - mxz * mxy) / det / 2.0;
    let r = (cx * cx + cy * cy + mz).sqrt();
    let c = Circle {
        cx: cx + mx,
        cy: cy + my,
        r,
    };
    (c.cx.is_finite() && c.cy.is_finite() && c.r.is_finite()).then_some(c)
}

/// A point for the geometric circle fit, with its 1-sigma errors along x and y.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitPoint {
    pub x: f64,
    pub y: f64,
    pub sx: f64,
    pub sy: f64,
}

#[derive(Debug, Clone, Copy)]
pub struct CircleFitConfig {
    /// Optional radius prior: (radius, 1-sigma).
    pub radius_prior: Option<(f64, f64)>,
    pub max_iterations: usize,
    /// Convergence on the parameter step (same units as the points).
    pub tolerance: f64,
    /// Points whose normalised residual exceeds this are rejected.
    pub reject_sigmas: f64,
    pub max_reject_rounds: usize,
}

impl Default for CircleFitConfig {
    fn default() -> Self {
        CircleFitConfig {
            radius_prior: None,
            max_iterations: 100,
            tolerance: 1e-10,
            reject_sigmas: 4.0,
            max_reject_rounds: 4,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct CircleFit {
    pub circle: Circle,
    /// Covariance of (cx, cy, r), scaled by the reduced chi-square when that
    /// exceeds 1 (the data are noisier than their stated errors).
    pub cov: [[f64; 3]; 3],
    pub chi2: f64,
    pub dof: usize,
    /// Which input points were kept.
    pub inlier: Vec<bool>,
    /// RMS of the geometric residuals of the inliers (mm).
    pub rms: f64,
    pub iterations: usize,
    pub converged: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CircleFitError {
    TooFewPoints,
    Degenerate,
    NotConverged,
}

fn point_sigma2(p: &FitPoint, c: &Circle) -> f64 {
    // Variance of the radial residual: project the x/y errors on the radial direction.
    let (dx, dy) = (p.x - c.cx, p.y - c.cy);
    let d = (dx * dx + dy * dy).sqrt().max(1e-12);
    let (ux, uy) = (dx / d, dy / d);
    (ux * p.sx).powi(2) + (uy * p.sy).powi(2) + 1e-8
}

/// A Levenberg–Marquardt solve's circle, covariance of (cx, cy, r), chi²,
/// iterations and whether it converged.
type LmSolve = (Circle, [[f64; 3]; 3], f64, usize, bool);

/// One Levenberg–Marquardt solve on the points where `use_pt` is true.
fn lm(
    pts: &[FitPoint],
    use_pt: &[bool],
    start: Circle,
    cfg: &CircleFitConfig,
) -> Result<LmSolve, CircleFitError> {
    let cost = |c: &Circle| -> f64 {
        let mut s = 0.0;
        for (p, &u) in pts.iter().zip(use_pt) {
            if u {
                let r = ((p.x - c.cx).hypot(p.y - c.cy)) - c.r;
                s += r * r / point_sigma2(p, c);
            }
        }
        if let Some((r0, sr)) = cfg.radius_prior {
            s += ((c.r - r0) / sr).powi(2);
        }
        s
    };
    let mut c = start;
    let mut lambda = 1e-3;
    let mut f = cost(&c);
    let mut converged = false;
    let mut it = 0;
    let mut jtj = [[0.0; 3]; 3];
    while it < cfg.max_iterations {
        it += 1;
        jtj = [[0.0; 3]; 3];
        let mut jtr = [0.0; 3];
        for (p, &u) in pts.iter().zip(use_pt) {
            if !u {
                continue;
            }
            let (dx, dy) = (p.x - c.cx, p.y - c.cy);
            let d = dx.hypot(dy).max(1e-12);
            let w = 1.0 / point_sigma2(p, &c);
            let res = d - c.r;
            let j = [-dx / d, -dy / d, -1.0];
            for a in 0..3 {
                jtr[a] += w * j[a] * res;
                for b in 0..3 {
                    jtj[a][b] += w * j[a] * j[b];
                }
            }
        }
        if let Some((r0, sr)) = cfg.radius_prior {
            let w = 1.0 / (sr * sr);
            jtj[2][2] += w;
            jtr[2] += w * (c.r - r0);
        }
        let mut improved = false;
        for _ in 0..20 {
            let mut a = jtj;
            for (k, row) in a.iter_mut().enumerate() {
                row[k] *= 1.0 + lambda;
            }
            let Some(step) = solve3(&a, &[-jtr[0], -jtr[1], -jtr[2]]) else {
                lambda *= 10.0;
                continue;
            };
            let cand = Circle {
                cx: c.cx + step[0],
                cy: c.cy + step[1],
                r: c.r + step[2],
            };
            let fc = cost(&cand);
            if fc.is_finite() && fc <= f {
                let small = step.iter().map(|s| s.abs()).fold(0.0, f64::max) < cfg.tolerance;
                c = cand;
                f = fc;
                lambda = (lambda * 0.3).max(1e-12);
                improved = true;
                if small {
                    converged = true;
                }
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            // No step lowers the cost: we are at the minimum to machine precision.
            converged = true;
        }
        if converged {
            break;
        }
    }
    let cov = invert3(&jtj).ok_or(CircleFitError::Degenerate)?;
    Ok((c, cov, f, it, converged))
}

/// Geometric circle fit: Taubin start, Levenberg–Marquardt on the weighted
/// radial residuals, optional radius prior, and rounds of outlier rejection.
pub fn fit_circle(pts: &[FitPoint], cfg: &CircleFitConfig) -> Result<CircleFit, CircleFitError> {
    if pts.len() < 3 || (pts.len() < 4 && cfg.radius_prior.is_none()) {
        return Err(CircleFitError::TooFewPoints);
    }
    let xy: Vec<(f64, f64)> = pts.iter().map(|p| (p.x, p.y)).collect();
    let mut start = taubin(&xy).ok_or(CircleFitError::Degenerate)?;
    if let Some((r0, _)) = cfg.radius_prior {
        if !(start.r.is_finite() && start.r < 10.0 * r0) {
            start.r = r0;
        }
    }
    let mut use_pt = vec![true; pts.len()];
    let mut total_it = 0;
    for round in 0..=cfg.max_reject_rounds {
        let (c, cov, chi2, it, converged) = lm(pts, &use_pt, start, cfg)?;
        total_it += it;
        let n_used = use_pt.iter().filter(|u| **u).count();
        let n_par = if cfg.radius_prior.is_some() { 2 } else { 3 };
        let dof = (n_used + usize::from(cfg.radius_prior.is_some())).saturating_sub(3);
        if n_used < 3 + (3 - n_par) {
            return Err(CircleFitError::TooFewPoints);
        }
        // Normalised residuals, with the scale estimated robustly.
        let z: Vec<f64> = pts
            .iter()
            .map(|p| ((p.x - c.cx).hypot(p.y - c.cy) - c.r) / point_sigma2(p, &c).sqrt())
            .collect();
        let mut absz: Vec<f64> = z
            .iter()
            .zip(&use_pt)
            .filter(|(_, u)| **u)
            .map(|(v, _)| v.abs())
            .collect();
        let scale = (1.4826 * median(&mut absz)).max(1.0);
        let new_use: Vec<bool> = z
            .iter()
            .map(|v| v.abs() <= cfg.reject_sigmas * scale)
            .collect();
        let last = round == cfg.max_reject_rounds || new_use == use_pt;
        if last || new_use.iter().filter(|u| **u).count() < 5 {
            let red = if dof > 0 { chi2 / dof as f64 } else { 1.0 };
            let s = red.max(1.0);
            let mut cov = cov;
            for row in cov.iter_mut() {
                for v in row.iter_mut() {
                    *v *= s;
                }
            }
            let mut sq = 0.0;
            for (p, &u) in pts.iter().zip(&use_pt) {
                if u {
                    sq += ((p.x - c.cx).hypot(p.y - c.cy) - c.r).powi(2);
                }
            }
            if !converged {
                return Err(CircleFitError::NotConverged);
            }
            return Ok(CircleFit {
                circle: c,
                cov,
                chi2,
                dof,
                inlier: use_pt,
                rms: (sq / n_used as f64).sqrt(),
                iterations: total_it,
                converged,
            });
        }
        use_pt = new_use;
        start = c;
    }
    Err(CircleFitError::NotConverged)
}

pub fn solve3(a: &[[f64; 3]; 3], b: &[f64; 3]) -> Option<[f64; 3]> {
    let inv = invert3(a)?;
    Some([
        inv[0][0] * b[0] + inv[0][1] * b[1] + inv[0][2] * b[2],
        inv[1][0] * b[0] + inv[1][1] * b[1] + inv[1][2] * b[2],
        inv[2][0] * b[0] + inv[2][1] * b[1] + inv[2][2] * b[2],
    ])
}

pub fn invert3(a: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let m = nalgebra::Matrix3::from_fn(|i, j| a[i][j]);
    let inv = m.try_inverse()?;
    if inv.iter().any(|v| !v.is_finite()) {
        return None;
    }
    Some([
        [inv[(0, 0)], inv[(0, 1)], inv[(0, 2)]],
        [inv[(1, 0)], inv[(1, 1)], inv[(1, 2)]],
        [inv[(2, 0)], inv[(2, 1)], inv[(2, 2)]],
    ])
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};

    fn circle_points(
        c: Circle,
        from: f64,
        to: f64,
        n: usize,
        noise: f64,
        seed: u64,
    ) -> Vec<FitPoint> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let g = Normal::new(0.0, noise.max(1e-12)).unwrap();
        (0..n)
            .map(|i| {
                let t = from + (to - from) * i as f64 / (n - 1) as f64;
                FitPoint {
                    x: c.cx + c.r * t.cos() + g.sample(&mut rng),
                    y: c.cy + c.r * t.sin() + g.sample(&mut rng),
                    sx: noise.max(1e-3),
                    sy: noise.max(1e-3),
                }
            })
            .collect()
    }

    #[test]
    fn recovers_known_circles_full_and_partial() {
        // (circle, arc from, arc to, noise, tolerance on centre)
        let cases = [
            (
                Circle {
                    cx: 3.0,
                    cy: 170.0,
                    r: 20.0,
                },
                0.0,
                6.2,
                0.0,
                1e-7,
            ),
            (
                Circle {
                    cx: -50.0,
                    cy: 10.0,
                    r: 5.0,
                },
                0.0,
                6.2,
                0.01,
                0.01,
            ),
            (
                Circle {
                    cx: 3.0,
                    cy: 170.0,
                    r: 20.0,
                },
                0.3,
                2.0,
                0.0,
                1e-6,
            ), // quarter arc
            (
                Circle {
                    cx: 3.0,
                    cy: 170.0,
                    r: 20.0,
                },
                -0.8,
                0.8,
                0.05,
                0.5,
            ), // short noisy arc
            (
                Circle {
                    cx: 1000.0,
                    cy: -3.0,
                    r: 150.0,
                },
                1.0,
                4.0,
                0.2,
                0.3,
            ),
        ];
        for (k, (c, a, b, noise, tol)) in cases.into_iter().enumerate() {
            let pts = circle_points(c, a, b, 40, noise, k as u64);
            let xy: Vec<(f64, f64)> = pts.iter().map(|p| (p.x, p.y)).collect();
            let t = taubin(&xy).unwrap();
            assert!(
                (t.cx - c.cx).hypot(t.cy - c.cy) < 10.0 * f64::max(tol, 1e-3),
                "taubin case {k}: {t:?}"
            );
            let f = fit_circle(&pts, &CircleFitConfig::default()).unwrap();
            let e = (f.circle.cx - c.cx).hypot(f.circle.cy - c.cy);
            assert!(e < tol, "case {k}: {:?} err {e}", f.circle);
            assert!(
                (f.circle.r - c.r).abs() < tol * 2.0,
                "case {k}: r {}",
                f.circle.r
            );
        }
    }

    #[test]
    fn radius_prior_and_outliers() {
        let c = Circle {
            cx: 0.0,
            cy: 0.0,
            r: 20.0,
        };
        let mut pts = circle_points(c, 0.0, 6.2, 30, 0.1, 9);
        pts[3].x += 8.0; // a gross outlier
        pts[17].y -= 6.0;
        let cfg = CircleFitConfig {
            radius_prior: Some((20.0, 0.5)),
            ..Default::default()
        };
        let f = fit_circle(&pts, &cfg).unwrap();
        assert!(!f.inlier[3] && !f.inlier[17], "outliers must be rejected");
        assert!(f.circle.cx.hypot(f.circle.cy) < 0.1, "{:?}", f.circle);
        assert!((f.circle.r - 20.0).abs() < 0.1);
    }

    #[test]
    fn covariance_is_honest() {
        // Over many noisy fits, the spread of the centre matches the stated sigma.
        let c = Circle {
            cx: 0.0,
            cy: 0.0,
            r: 20.0,
        };
        let mut zs = Vec::new();
        for seed in 0..300 {
            let pts = circle_points(c, 0.0, 6.2, 24, 0.5, 100 + seed);
            let f = fit_circle(
                &pts,
                &CircleFitConfig {
                    max_reject_rounds: 0,
                    ..Default::default()
                },
            )
            .unwrap();
            zs.push(f.circle.cx / f.cov[0][0].sqrt());
        }
        let var = zs.iter().map(|z| z * z).sum::<f64>() / zs.len() as f64;
        assert!((0.75..1.3).contains(&var), "normalised variance {var}");
    }

    #[test]
    fn robust_line_ignores_the_hole() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let g = Normal::new(0.0, 1.5).unwrap();
        // wall y = -305 seen from the origin, with a hole whose returns are 80 mm behind
        let mut pts = Vec::new();
        for i in 0..400 {
            let x = -60.0 + 0.3 * i as f64;
            let behind = (x - 3.0).abs() < 20.0 && rng.gen_bool(0.7);
            let y = -305.0 - if behind { 80.0 } else { 0.0 } + g.sample(&mut rng);
            pts.push((x, y));
        }
        let f = robust_line(&pts, &RobustLineConfig::default()).unwrap();
        let l = f.line.facing_origin_out();
        assert!((l.c - 305.0).abs() < 0.3, "{l:?}");
        assert!(l.ny < -0.9999, "{l:?}");
        assert!(f.converged);
        assert!((f.sigma - 1.5).abs() < 0.3, "sigma {}", f.sigma);
    }

    #[test]
    fn solve3_matches() {
        let a = [[4.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 2.0]];
        let x = solve3(&a, &[1.0, 2.0, 3.0]).unwrap();
        for (i, row) in a.iter().enumerate() {
            let b = row[0] * x[0] + row[1] * x[1] + row[2] * x[2];
            assert!((b - [1.0, 2.0, 3.0][i]).abs() < 1e-12);
        }
        assert!(invert3(&[[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]]).is_none());
    }
}
