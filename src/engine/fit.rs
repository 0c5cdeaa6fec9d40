//! The default method: fuse every layer and rotation, place edges finer than
//! one beam step, fit a circle, and know the uncertainty.
//!
//! 1. Cells: every sample goes into a (layer, 1° bin) cell. Each bin's wall
//!    range is the lowest cluster of cell ranges that holds enough layers.
//! 2. Candidates: cells whose samples are mostly far or missing form
//!    connected components. A port is one bounded on all four sides: by wall
//!    in the layers below and above and in the bins left and right.
//! 3. The wall (and the reference plane) are robust line fits to the
//!    samples around the candidate (the port, what is behind it and stray
//!    returns are outliers). The reference fit corrects the yaw.
//! 4. Edges: each layer's rotations are pooled and projected onto the wall;
//!    an edge is placed at the split that best separates wall samples from
//!    hole samples, so its precision is the pooled sample spacing, not the
//!    beam step.
//! 5. A circle is fitted to the edges in wall coordinates (Taubin start,
//!    Levenberg–Marquardt, optional radius prior, outlier rejection), and the
//!    covariance, with the pose's own uncertainty, gives the confidence.

use super::geom::{
    fit_circle, robust_line, robust_line_from, CircleFitConfig, FitPoint, LineFit, RobustLineConfig,
};
use super::prob::prob_within_ball;
use super::scan::{group_by_height, Scan};
use super::transform::{corrected_yaw, wrap180};
use super::{
    EdgePoint, FitDiagnostics, LocateConfig, LocateError, Location, Method, NotFound, Reference,
};
use nalgebra::{Matrix3, Vector3};

/// Tunables of the fit method, with explicit tolerances.
#[derive(Debug, Clone, PartialEq)]
pub struct FitParams {
    /// A sample this much farther than the wall is "behind" the port (mm).
    pub hole_jump_mm: f64,
    /// Wall band: residuals within max(k sigma, floor) are wall.
    pub wall_band_sigmas: f64,
    pub wall_band_floor_mm: f64,
    /// A port must span at least this many layers.
    pub min_layers: usize,
    /// 1-sigma of the radius prior, as a fraction of the nominal radius plus a floor.
    pub radius_prior_fraction: f64,
    pub radius_prior_floor_mm: f64,
    /// A fitted radius farther than this fraction from the nominal is no port.
    pub radius_tolerance_fraction: f64,
    /// The circle fit must explain the edges this well (reduced chi-square).
    pub max_chi2_per_dof: f64,
    /// At most this fraction of edge points may be rejected as outliers.
    pub max_outlier_fraction: f64,
    /// Floor on an edge point's placement sigma (mm).
    pub min_edge_sigma_mm: f64,
    /// 1-sigma of a layer's effective height (mm): the beam's vertical footprint.
    pub layer_z_sigma_mm: f64,
    /// The nominal yaw's 1-sigma when there is no reference plane (degrees).
    pub nominal_yaw_sigma_deg: f64,
    /// Wall and reference fits grow along their plane up to this half-angle.
    pub wall_grow_deg: f64,
    /// Scale on the circle fit's covariance. Edge placements are not quite
    /// independent errors uniform within their gaps (the footprint mixes
    /// neighbours); the calibration study (tests/engine_calibration.rs)
    /// measured this factor, and guards it.
    pub fit_covariance_scale: f64,
}

impl Default for FitParams {
    fn default() -> Self {
        FitParams {
            hole_jump_mm: 12.0,
            wall_band_sigmas: 4.0,
            wall_band_floor_mm: 4.0,
            min_layers: 3,
            radius_prior_fraction: 0.05,
            radius_prior_floor_mm: 0.5,
            radius_tolerance_fraction: 0.25,
            max_chi2_per_dof: 30.0,
            max_outlier_fraction: 0.3,
            min_edge_sigma_mm: 0.05,
            layer_z_sigma_mm: 0.15,
            nominal_yaw_sigma_deg: 0.05,
            wall_grow_deg: 50.0,
            fit_covariance_scale: 1.6,
        }
    }
}

const BINS: usize = 360;

#[inline]
fn bin_of(a: f64) -> usize {
    (a.floor() as i64).rem_euclid(BINS as i64) as usize
}

/// `bin_of` for a validated sample angle in [0, 360]: truncation is the
/// floor there, and only 360 wraps. No libm call, no division.
#[inline]
fn sample_bin(a: f64) -> usize {
    debug_assert!((0.0..=360.0).contains(&a));
    let b = a as i32 as usize; // a cheaper conversion than straight to usize
    if b >= BINS {
        b - BINS
    } else {
        b
    }
}

/// Is sample `i` a return (`Rotation::range`, without the `Option`)?
#[inline]
fn valid(d: f64, q: Option<&[u16]>, i: usize) -> bool {
    d > 0.0 && q.is_none_or(|q| q[i] != 0)
}

/// `(sign * a).to_radians().sin_cos()`, bit for bit. Scanner angles come on
/// a 1/64° grid (the RPLIDAR's q6 fixed point); those are looked up in a
/// table computed once with the same call, anything else is computed.
#[inline]
fn sin_cos_deg(sign: f64, a: f64) -> (f64, f64) {
    let k = a * 64.0; // exact: a power of two
    if (0.0..=23040.0).contains(&k) {
        let ki = k as usize;
        if ki as f64 == k {
            let t = trig_table();
            if sign > 0.0 {
                return t.pos[ki];
            }
            if let Some(neg) = &t.neg {
                return neg[ki];
            }
            let (s, c) = t.pos[ki];
            return (-s, c);
        }
    }
    (sign * a).to_radians().sin_cos()
}

struct TrigTable {
    /// `(k / 64).to_radians().sin_cos()` for k in 0..=23040
    pos: Vec<(f64, f64)>,
    /// the same for the negated angles, kept only where the platform's sine
    /// is not exactly odd (it is with glibc and musl: then `None`)
    neg: Option<Vec<(f64, f64)>>,
}

fn trig_table() -> &'static TrigTable {
    static T: std::sync::OnceLock<TrigTable> = std::sync::OnceLock::new();
    T.get_or_init(|| {
        let pos: Vec<(f64, f64)> = (0..=23040)
            .map(|k| (k as f64 / 64.0).to_radians().sin_cos())
            .collect();
        let neg: Vec<(f64, f64)> = (0..=23040)
            .map(|k| (-(k as f64 / 64.0)).to_radians().sin_cos())
            .collect();
        let odd = pos
            .iter()
            .zip(&neg)
            .all(|(p, n)| (-p.0).to_bits() == n.0.to_bits() && p.1.to_bits() == n.1.to_bits());
        TrigTable {
            pos,
            neg: (!odd).then_some(neg),
        }
    })
}

/// The (layer, bin) grid.
struct Grid {
    rows: usize,
    /// per cell: minimum valid range (INFINITY if none)
    min: Vec<f64>,
    total: Vec<u32>,
    /// per cell: samples that are far (behind the wall) or missing
    holey: Vec<u32>,
    /// per bin: the wall range, NaN where none
    wall: Vec<f64>,
    /// per cell: a hole cell or next to one (samples there may be edge pixels)
    near: Vec<bool>,
}

impl Grid {
    fn new(rows: usize) -> Grid {
        let n = rows * BINS;
        Grid {
            rows,
            min: vec![f64::INFINITY; n],
            total: vec![0; n],
            holey: vec![0; n],
            wall: vec![f64::NAN; BINS],
            near: Vec::new(),
        }
    }
    #[inline]
    fn idx(&self, r: usize, b: usize) -> usize {
        r * BINS + b
    }
    fn is_hole(&self, r: usize, b: usize) -> bool {
        let i = self.idx(r, b);
        self.wall[b].is_finite() && self.total[i] > 0 && 2 * self.holey[i] > self.total[i]
    }
    /// Wall range per bin: the lowest cluster of cell ranges holding a quarter
    /// of the layers (at least 3). Nearer clusters that are too small (a table
    /// edge, stray returns) are passed over; the port's far cells lie above.
    fn find_walls(&mut self, jump: f64) {
        let rows = self.rows;
        let mut col = Vec::with_capacity(rows);
        for b in 0..BINS {
            col.clear();
            col.extend(
                (0..rows)
                    .map(|r| self.min[r * BINS + b])
                    .filter(|v| v.is_finite()),
            );
            if col.len() < 3 {
                continue;
            }
            col.sort_by(|a, b| a.total_cmp(b));
            let need = (rows / 4).max(3);
            let band = (jump / 2.0).max(3.0);
            // j = the first index with col[j] > col[i] + band (a partition
            // point that only moves up as i does)
            let mut j = 0;
            for i in 0..col.len() {
                j = j.max(i);
                while j < col.len() && col[j] <= col[i] + band {
                    j += 1;
                }
                if j - i >= need {
                    self.wall[b] = col[(i + j) / 2];
                    break;
                }
            }
        }
    }
    /// The hole mask, then each cell's 3×3 neighbourhood of it (rows clamped,
    /// bins around the circle).
    fn find_near(&mut self) {
        let rows = self.rows;
        let mut hole = vec![false; rows * BINS];
        for r in 0..rows {
            for b in 0..BINS {
                hole[r * BINS + b] = self.is_hole(r, b);
            }
        }
        // rows first: a hole in the row below, this one or the one above
        let mut vert = vec![false; rows * BINS];
        for r in 0..rows {
            let (r0, r1) = (r.saturating_sub(1), (r + 1).min(rows - 1));
            for b in 0..BINS {
                vert[r * BINS + b] = hole[r0 * BINS + b] | hole[r * BINS + b] | hole[r1 * BINS + b];
            }
        }
        // then the bins either side, around the circle
        let mut near = vec![false; rows * BINS];
        for r in 0..rows {
            let v = &vert[r * BINS..(r + 1) * BINS];
            for b in 0..BINS {
                near[r * BINS + b] = v[(b + BINS - 1) % BINS] | v[b] | v[(b + 1) % BINS];
            }
        }
        self.near = near;
    }
}

/// Which samples a grid is built from.
#[derive(Clone, Copy)]
enum Span {
    All,
    /// `lo <= a <= hi`, the port window's test
    Window(f64, f64),
    /// a superset of the angles near a centre: enough for every cell a
    /// query of those angles (and its neighbours) looks at to be complete
    Around(Intervals),
}

/// The grid of the samples in `span`: ranges and totals, the wall per bin,
/// the far counts, the hole neighbourhoods. Only the samples in the span are
/// visited (by binary search in each rotation's angle order).
fn build_grid(
    scan: &Scan,
    rows: &[(f64, Vec<usize>)],
    ix: &AngleIndex,
    span: Span,
    jump: f64,
) -> Grid {
    let mut g = Grid::new(rows.len());
    let ranges = |ri: usize| -> [(usize, usize); 2] {
        let ang = ix.angles(scan, ri);
        match span {
            Span::All => [(0, ang.len()), (0, 0)],
            Span::Window(lo, hi) => {
                let p0 = partition_near(ang, lo, |a| a < lo);
                let p1 = partition_near(ang, hi, |a| a <= hi).max(p0);
                [(p0, p1), (0, 0)]
            }
            Span::Around(iv) => ix.ranges(scan, ri, &iv),
        }
    };
    // visits (original index, angle) of the span's samples of rotation `ri`
    #[inline(always)]
    fn visit(
        ix: &AngleIndex,
        scan: &Scan,
        ri: usize,
        ranges: [(usize, usize); 2],
        mut f: impl FnMut(usize, f64),
    ) {
        let ang = ix.angles(scan, ri);
        for (p0, p1) in ranges {
            match &ix.sorted[ri] {
                None => {
                    for (k, &a) in ang[p0..p1].iter().enumerate() {
                        f(p0 + k, a);
                    }
                }
                Some((_, idx)) => {
                    for (&i, &a) in idx[p0..p1].iter().zip(&ang[p0..p1]) {
                        f(i as usize, a);
                    }
                }
            }
        }
    }
    for (r, (_, rots)) in rows.iter().enumerate() {
        let base = r * BINS;
        for &ri in rots {
            let rot = &scan.rotations[ri];
            let q = rot.quality.as_deref();
            let dist = &rot.distance_mm[..];
            let (total, min) = (
                &mut g.total[base..base + BINS],
                &mut g.min[base..base + BINS],
            );
            visit(ix, scan, ri, ranges(ri), |i, a| {
                let b = sample_bin(a);
                total[b] += 1;
                let d = dist[i];
                if valid(d, q, i) && d < min[b] {
                    min[b] = d;
                }
            });
        }
    }
    g.find_walls(jump);
    for (r, (_, rots)) in rows.iter().enumerate() {
        let base = r * BINS;
        for &ri in rots {
            let rot = &scan.rotations[ri];
            let q = rot.quality.as_deref();
            let dist = &rot.distance_mm[..];
            let (wall, holey) = (&g.wall[..], &mut g.holey[base..base + BINS]);
            visit(ix, scan, ri, ranges(ri), |i, a| {
                let b = sample_bin(a);
                let w = wall[b];
                // far: no return, or a return behind the wall
                let d = dist[i];
                if w.is_finite() && (!valid(d, q, i) || d > w + jump) {
                    holey[b] += 1;
                }
            });
        }
    }
    g.find_near();
    g
}

/// Every rotation's samples in angle order, so that a window of angles is
/// found by binary search instead of a pass over every sample.
struct AngleIndex {
    /// per rotation: `None` when already in ascending order, else the sorted
    /// angles and their original indices
    sorted: Vec<Option<(Vec<f64>, Vec<u32>)>>,
}

/// Angle intervals that hold every `a` in [0, 360] with
/// `wrap180(a - center).abs() <= half` (a superset: the exact test follows).
#[derive(Clone, Copy)]
struct Intervals {
    iv: [(f64, f64); 2],
    n: usize,
}

impl Intervals {
    fn new(center: f64, half: f64) -> Intervals {
        const EPS: f64 = 1e-6;
        let all = Intervals {
            iv: [(f64::NEG_INFINITY, f64::INFINITY); 2],
            n: 1,
        };
        if !(center.is_finite() && half.is_finite()) || half + EPS >= 179.0 {
            return all;
        }
        let c = center.rem_euclid(360.0);
        let (lo, hi) = (c - half - EPS, c + half + EPS);
        if lo < 0.0 {
            Intervals {
                iv: [(0.0, hi), (lo + 360.0, 360.0)],
                n: 2,
            }
        } else if hi > 360.0 {
            Intervals {
                iv: [(0.0, hi - 360.0), (lo, 360.0)],
                n: 2,
            }
        } else {
            Intervals {
                iv: [(lo, hi), (0.0, -1.0)],
                n: 1,
            }
        }
    }
}

impl AngleIndex {
    fn new(scan: &Scan) -> AngleIndex {
        let sorted = scan
            .rotations
            .iter()
            .map(|rot| {
                let a = &rot.angle_deg;
                // a count, not an early exit: it vectorises
                let descents: usize = a.windows(2).map(|w| (w[0] > w[1]) as usize).sum();
                if descents == 0 {
                    return None;
                }
                let mut idx: Vec<u32> = (0..a.len() as u32).collect();
                idx.sort_by(|&x, &y| a[x as usize].total_cmp(&a[y as usize]));
                let ang = idx.iter().map(|&i| a[i as usize]).collect();
                Some((ang, idx))
            })
            .collect();
        AngleIndex { sorted }
    }
    #[inline]
    fn angles<'a>(&'a self, scan: &'a Scan, ri: usize) -> &'a [f64] {
        match &self.sorted[ri] {
            None => &scan.rotations[ri].angle_deg,
            Some((a, _)) => a,
        }
    }
    /// Ranges of sorted positions of rotation `ri` covering the intervals.
    fn ranges(&self, scan: &Scan, ri: usize, iv: &Intervals) -> [(usize, usize); 2] {
        let ang = self.angles(scan, ri);
        let mut out = [(0, 0); 2];
        for (o, &(lo, hi)) in out.iter_mut().zip(&iv.iv[..iv.n]) {
            let p0 = partition_near(ang, lo, |a| a < lo);
            let p1 = partition_near(ang, hi, |a| a <= hi).max(p0);
            *o = (p0, p1);
        }
        out
    }
    /// Calls `f(original index, sorted position, angle)` for every sample of
    /// rotation `ri` with `wrap180(a - center).abs() <= half`, in the
    /// rotation's original order (as a pass over all samples would).
    #[allow(clippy::too_many_arguments)]
    fn visit(
        &self,
        scan: &Scan,
        ri: usize,
        center: f64,
        half: f64,
        ranges: [(usize, usize); 2],
        scratch: &mut Vec<(u32, u32)>,
        mut f: impl FnMut(usize, usize, f64),
    ) {
        match &self.sorted[ri] {
            None => {
                let ang = &scan.rotations[ri].angle_deg;
                for &(p0, p1) in &ranges {
                    for (p, &a) in ang[p0..p1].iter().enumerate() {
                        if wrap180(a - center).abs() <= half {
                            f(p0 + p, p0 + p, a);
                        }
                    }
                }
            }
            Some((ang, idx)) => {
                scratch.clear();
                for &(p0, p1) in &ranges {
                    for p in p0..p1 {
                        if wrap180(ang[p] - center).abs() <= half {
                            scratch.push((idx[p], p as u32));
                        }
                    }
                }
                scratch.sort_unstable();
                for &(i, p) in scratch.iter() {
                    f(i as usize, p as usize, ang[p as usize]);
                }
            }
        }
    }
}

/// `ang.partition_point(pred)` for angles sorted in [0, 360], starting from
/// where `at` would lie if the samples were evenly spread and walking from
/// there (a few steps), instead of a binary search's chain of dependent loads.
#[inline]
fn partition_near(ang: &[f64], at: f64, pred: impl Fn(f64) -> bool) -> usize {
    let n = ang.len();
    let g = if at.is_finite() {
        ((at / 360.0 * n as f64).max(0.0) as usize).min(n)
    } else if at > 0.0 {
        n
    } else {
        0
    };
    let mut p = g;
    if p < n && pred(ang[p]) {
        while p < n && pred(ang[p]) {
            p += 1;
        }
    } else {
        while p > 0 && !pred(ang[p - 1]) {
            p -= 1;
        }
    }
    p
}

/// The scan with its angle index: what the window queries need.
struct Samples<'a> {
    scan: &'a Scan,
    rows: &'a [(f64, Vec<usize>)],
    index: AngleIndex,
    scratch: Vec<(u32, u32)>,
}

impl<'a> Samples<'a> {
    fn new(scan: &'a Scan, rows: &'a [(f64, Vec<usize>)]) -> Samples<'a> {
        Samples {
            scan,
            rows,
            index: AngleIndex::new(scan),
            scratch: Vec::new(),
        }
    }
}

/// Sensor-frame samples near an angle: (sensor angle rad, range or None, row, scan angle).
struct Near {
    theta: f64,
    range: Option<f64>,
    row: usize,
}

fn gather(
    sm: &mut Samples,
    row_range: (usize, usize),
    center_deg: f64,
    half_deg: f64,
) -> Vec<Near> {
    let scan = sm.scan;
    let sign = scan.sensor.direction.sign();
    let iv = Intervals::new(center_deg, half_deg);
    let mut out = Vec::new();
    for (r, (_, rots)) in sm
        .rows
        .iter()
        .enumerate()
        .take(row_range.1 + 1)
        .skip(row_range.0)
    {
        for &ri in rots {
            let rot = &scan.rotations[ri];
            let ranges = sm.index.ranges(scan, ri, &iv);
            sm.index.visit(
                scan,
                ri,
                center_deg,
                half_deg,
                ranges,
                &mut sm.scratch,
                |i, _, a| {
                    out.push(Near {
                        theta: (sign * a).to_radians(),
                        range: rot.range(i),
                        row: r,
                    })
                },
            );
        }
    }
    out
}

/// A connected set of hole cells.
#[derive(Debug, Clone)]
struct Component {
    cells: Vec<(usize, usize)>,
    row_lo: usize,
    row_hi: usize,
    /// centre bin and half-span in degrees, measured around the centre
    center_deg: f64,
    half_span_deg: f64,
}

fn components(g: &Grid) -> Vec<Component> {
    let mut seen = vec![false; g.rows * BINS];
    let mut out = Vec::new();
    for r in 0..g.rows {
        for b in 0..BINS {
            if seen[g.idx(r, b)] || !g.is_hole(r, b) {
                continue;
            }
            let mut stack = vec![(r, b)];
            seen[g.idx(r, b)] = true;
            let mut cells = Vec::new();
            while let Some((cr, cb)) = stack.pop() {
                cells.push((cr, cb));
                let mut nb = vec![((cb + 1) % BINS, cr), ((cb + BINS - 1) % BINS, cr)];
                if cr > 0 {
                    nb.push((cb, cr - 1));
                }
                if cr + 1 < g.rows {
                    nb.push((cb, cr + 1));
                }
                for (nb_b, nb_r) in nb {
                    let i = g.idx(nb_r, nb_b);
                    if !seen[i] && g.is_hole(nb_r, nb_b) {
                        seen[i] = true;
                        stack.push((nb_r, nb_b));
                    }
                }
            }
            let row_lo = cells.iter().map(|c| c.0).min().unwrap();
            let row_hi = cells.iter().map(|c| c.0).max().unwrap();
            // circular mean of the bins, then the span around it
            let (mut sx, mut sy) = (0.0, 0.0);
            for &(_, cb) in &cells {
                let t = (cb as f64 + 0.5).to_radians();
                sx += t.cos();
                sy += t.sin();
            }
            let center = sy.atan2(sx).to_degrees().rem_euclid(360.0);
            let half = cells
                .iter()
                .map(|&(_, cb)| wrap180(cb as f64 + 0.5 - center).abs() + 0.5)
                .fold(0.0, f64::max);
            out.push(Component {
                cells,
                row_lo,
                row_hi,
                center_deg: center,
                half_span_deg: half,
            });
        }
    }
    out
}

/// The wall as seen from the sensor: the foot direction `u` (unit), distance `dist`.
#[derive(Debug, Clone, Copy)]
struct Wall {
    foot_angle: f64,
    dist: f64,
    sigma: f64,
    var_angle: f64,
    var_dist: f64,
    inliers: usize,
}

impl Wall {
    fn from_fit(f: &LineFit) -> Wall {
        let l = f.line.facing_origin_out();
        Wall {
            foot_angle: l.ny.atan2(l.nx),
            dist: l.c,
            sigma: f.sigma,
            var_angle: f.var_angle,
            var_dist: f.var_c,
            inliers: f.inliers,
        }
    }
    /// Coordinate along the wall (ccw positive) of the beam at sensor angle `theta`.
    #[inline]
    fn s_of(&self, theta: f64) -> f64 {
        self.dist * (theta - self.foot_angle).tan()
    }
    #[inline]
    fn range_at(&self, theta: f64) -> f64 {
        self.dist / (theta - self.foot_angle).cos()
    }
}

/// Sensor-frame points of the valid samples near an angle, leaving out
/// hole cells and their neighbours (edge pixels bias a wall fit).
fn wall_points(sm: &mut Samples, grid: &Grid, center_deg: f64, half_deg: f64) -> Vec<(f64, f64)> {
    let scan = sm.scan;
    let sign = scan.sensor.direction.sign();
    let iv = Intervals::new(center_deg, half_deg);
    // every rotation's runs of sorted positions, and room for all of them
    let runs: Vec<[(usize, usize); 2]> = (0..scan.rotations.len())
        .map(|ri| sm.index.ranges(scan, ri, &iv))
        .collect();
    let cap = runs
        .iter()
        .flatten()
        .map(|&(p0, p1)| p1.saturating_sub(p0))
        .sum();
    let mut out = Vec::with_capacity(cap);
    for (r, (_, rots)) in sm.rows.iter().enumerate() {
        let near = &grid.near[r * BINS..(r + 1) * BINS];
        for &ri in rots {
            let rot = &scan.rotations[ri];
            let q = rot.quality.as_deref();
            let dist = &rot.distance_mm[..];
            match &sm.index.sorted[ri] {
                None => {
                    // samples already in angle order: straight runs
                    let ang = &rot.angle_deg[..];
                    for (p0, p1) in runs[ri] {
                        for i in p0..p1 {
                            let a = ang[i];
                            let d = dist[i];
                            if wrap180(a - center_deg).abs() > half_deg
                                || near[sample_bin(a)]
                                || !valid(d, q, i)
                            {
                                continue;
                            }
                            let (s, c) = sin_cos_deg(sign, a);
                            out.push((d * c, d * s));
                        }
                    }
                }
                Some(_) => {
                    let mut kept = Vec::new();
                    sm.index.visit(
                        scan,
                        ri,
                        center_deg,
                        half_deg,
                        runs[ri],
                        &mut sm.scratch,
                        |i, _, a| {
                            let d = dist[i];
                            if !near[sample_bin(a)] && valid(d, q, i) {
                                kept.push((i, a));
                            }
                        },
                    );
                    for (i, a) in kept {
                        let (s, c) = sin_cos_deg(sign, a);
                        let d = dist[i];
                        out.push((d * c, d * s));
                    }
                }
            }
        }
    }
    out
}

/// Robust wall fit in a window, then grown along the same plane up to
/// `grow_deg` either side: the longer the trace, the better its direction.
fn fit_wall(
    sm: &mut Samples,
    grid: &Grid,
    center_deg: f64,
    half_deg: f64,
    grow_deg: f64,
) -> Option<LineFit> {
    let cfg = RobustLineConfig::default();
    let pts = wall_points(sm, grid, center_deg, half_deg);
    let first = robust_line(&pts, &cfg)?;
    if grow_deg <= half_deg {
        return Some(first);
    }
    let band = (4.0 * first.sigma).max(4.0);
    let mut wide = wall_points(sm, grid, center_deg, grow_deg);
    wide.retain(|&(x, y)| first.line.signed_distance(x, y).abs() <= band);
    robust_line_from(&wide, first.line, first.sigma, &cfg).or(Some(first))
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Class {
    Wall,
    Hole,
    Ambiguous,
    Ignore,
}

struct RowEdges {
    z: f64,
    left: Option<(f64, f64)>,
    right: Option<(f64, f64)>,
}

/// Best split between a "wall" side and a "hole" side of a sorted sequence.
/// `wall_first`: wall samples are expected before the split. Returns the
/// edge position and its sigma (gap / sqrt 12).
fn best_split(seq: &[(f64, Class)], wall_first: bool) -> Option<(f64, f64)> {
    let pts: Vec<(f64, bool)> = seq
        .iter()
        .filter_map(|&(s, c)| match c {
            Class::Wall => Some((s, true)),
            Class::Hole => Some((s, false)),
            _ => None,
        })
        .collect();
    if pts.len() < 2 {
        return None;
    }
    // cost(k) = misclassified if the split is before pts[k]
    let n = pts.len();
    let before_wrong = |p: &(f64, bool)| if wall_first { !p.1 } else { p.1 };
    let total_after_wrong: usize = pts.iter().filter(|p| !before_wrong(p)).count();
    let mut best = usize::MAX;
    let mut best_ks: Vec<usize> = Vec::new();
    let (mut wrong_before, mut wrong_after) = (0usize, total_after_wrong);
    for k in 0..=n {
        let cost = wrong_before + wrong_after;
        if cost < best {
            best = cost;
            best_ks.clear();
        }
        if cost == best {
            best_ks.push(k);
        }
        if k < n {
            if before_wrong(&pts[k]) {
                wrong_before += 1;
            } else {
                wrong_after -= 1;
            }
        }
    }
    // ties: the middle of the tied range of split positions
    let k = best_ks[best_ks.len() / 2];
    if k == 0 || k == n {
        return None;
    }
    let (a, b) = (pts[k - 1].0, pts[k].0);
    Some(((a + b) / 2.0, (b - a).abs() / 12f64.sqrt()))
}

struct Candidate {
    comp: Component,
}

/// What the fit found for one candidate, before the world transform.
struct Found {
    wall: Wall,
    yaw_deg: f64,
    yaw_var_rad2: f64,
    ref_beta_deg: Option<f64>,
    ref_sigma_deg: Option<f64>,
    circle: super::geom::CircleFit,
    unconstrained_r: Option<f64>,
    points: Vec<FitPoint>,
    rows_with_edges: usize,
    span_deg: (f64, f64),
}

impl Found {
    /// The centre in the sensor frame (ccw), z up.
    fn sensor_centre(&self) -> Vector3<f64> {
        let (s, c) = self.wall.foot_angle.sin_cos();
        let k = self.circle.circle;
        Vector3::new(
            c * self.wall.dist - s * k.cx,
            s * self.wall.dist + c * k.cx,
            k.cy,
        )
    }
}

fn analyse(
    sm: &mut Samples,
    grid: &Grid,
    comp: &Component,
    cfg: &LocateConfig,
    reference: Option<(Wall, f64, f64)>,
) -> Result<Found, NotFound> {
    let p = &cfg.fit;
    let (scan, rows) = (sm.scan, sm.rows);
    let ext = (2.5 * comp.half_span_deg).max(comp.half_span_deg + 8.0);
    let all_rows = (0, rows.len() - 1);
    let near = gather(sm, all_rows, comp.center_deg, ext);
    let first = fit_wall(sm, grid, comp.center_deg, ext, p.wall_grow_deg)
        .ok_or(NotFound::NotAPort("no wall around the hole".into()))?;
    let wall = Wall::from_fit(&first);
    if wall.sigma > 15.0 {
        return Err(NotFound::NotAPort(format!(
            "the wall around it is not flat ({:.1} mm)",
            wall.sigma
        )));
    }
    let band = (p.wall_band_sigmas * wall.sigma).max(p.wall_band_floor_mm);
    let jump = p.hole_jump_mm.max(band + 2.0);
    // Support on both sides of the hole.
    let (mut left_n, mut right_n) = (0, 0);
    let sign = scan.sensor.direction.sign();
    let c_theta = (sign * comp.center_deg).to_radians();
    let half = comp.half_span_deg.to_radians();
    // the wall's range along each sample's beam, computed once (NaN: no return)
    let wall_range: Vec<f64> = near
        .iter()
        .map(|s| s.range.map_or(f64::NAN, |_| wall.range_at(s.theta)))
        .collect();
    for (s, &rw) in near.iter().zip(&wall_range) {
        if let Some(d) = s.range {
            if (d - rw).abs() <= band {
                let off = wrap180((s.theta - c_theta).to_degrees()).to_radians();
                if off < -half {
                    left_n += 1;
                } else if off > half {
                    right_n += 1;
                }
            }
        }
    }
    if left_n < 20 || right_n < 20 {
        return Err(NotFound::NotAPort(
            "the hole is not framed by wall on both sides".into(),
        ));
    }

    // Yaw: from the reference plane when given.
    let (yaw_deg, yaw_var, ref_beta, ref_sigma) = match reference {
        Some((rw, beta, ideal)) => {
            let yaw = corrected_yaw(scan.sensor.direction, scan.sensor.yaw_deg, beta, ideal);
            (
                yaw,
                rw.var_angle,
                Some(beta),
                Some(rw.var_angle.sqrt().to_degrees()),
            )
        }
        None => (
            scan.sensor.yaw_deg,
            p.nominal_yaw_sigma_deg.to_radians().powi(2),
            None,
            None,
        ),
    };

    // Edges per layer.
    let lo = comp.row_lo.saturating_sub(1);
    let hi = (comp.row_hi + 1).min(rows.len() - 1);
    let s_center = wall.s_of(c_theta);
    let s_half = wall.dist * (half + 1f64.to_radians()).tan();
    let mut by_row: Vec<Vec<(f64, Class, bool)>> = vec![Vec::new(); hi - lo + 1];
    for (smp, &rw) in near
        .iter()
        .zip(&wall_range)
        .filter(|(s, _)| s.row >= lo && s.row <= hi)
    {
        let s = wall.s_of(smp.theta);
        let (class, is_drop) = match smp.range {
            None => (Class::Ambiguous, true),
            Some(d) => {
                let e = d - rw;
                if e.abs() <= band {
                    (Class::Wall, false)
                } else if e > jump {
                    (Class::Hole, false)
                } else if e > band {
                    (Class::Ambiguous, false)
                } else {
                    (Class::Ignore, false)
                }
            }
        };
        by_row[smp.row - lo].push((s, class, is_drop));
    }
    let mut edges: Vec<RowEdges> = Vec::new();
    for (k, v) in by_row.iter_mut().enumerate() {
        let z = rows[lo + k].0;
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
        // Without far returns in the hole (nothing behind the port), missing
        // returns are the hole; with them, missing returns are edge pixels.
        let core: Vec<&(f64, Class, bool)> = v
            .iter()
            .filter(|x| (x.0 - s_center).abs() <= s_half)
            .collect();
        let far_in_core = core.iter().filter(|x| x.1 == Class::Hole).count();
        let drop_in_core = core.iter().filter(|x| x.2).count();
        let walls_in_core = core.iter().filter(|x| x.1 == Class::Wall).count();
        let drop_is_hole = far_in_core < 2 && drop_in_core >= 2;
        let seq: Vec<(f64, Class)> = v
            .iter()
            .map(|&(s, c, d)| (s, if d && drop_is_hole { Class::Hole } else { c }))
            .collect();
        let holes: Vec<f64> = seq
            .iter()
            .filter(|x| x.1 == Class::Hole && (x.0 - s_center).abs() <= s_half)
            .map(|x| x.0)
            .collect();
        if holes.len() < 2 || (walls_in_core > 4 * holes.len()) {
            edges.push(RowEdges {
                z,
                left: None,
                right: None,
            });
            continue;
        }
        let mut hs = holes.clone();
        let mid = super::geom::median(&mut hs);
        let left: Vec<(f64, Class)> = seq.iter().copied().filter(|x| x.0 <= mid).collect();
        let right: Vec<(f64, Class)> = seq.iter().copied().filter(|x| x.0 >= mid).collect();
        edges.push(RowEdges {
            z,
            left: best_split(&left, true),
            right: best_split(&right, false),
        });
    }
    let mut points = Vec::new();
    let mut rows_with_edges = 0;
    for e in &edges {
        let mut any = false;
        for (s, sd) in [e.left, e.right].into_iter().flatten() {
            points.push(FitPoint {
                x: s,
                y: e.z,
                sx: sd.max(p.min_edge_sigma_mm),
                sy: p.layer_z_sigma_mm,
            });
            any = true;
        }
        rows_with_edges += usize::from(any);
    }
    if rows_with_edges < p.min_layers || points.len() < 6 {
        return Err(NotFound::NotAPort(format!(
            "edges in only {rows_with_edges} layers"
        )));
    }
    let prior = cfg
        .radius_mm
        .map(|r0| (r0, p.radius_prior_floor_mm + p.radius_prior_fraction * r0));
    let ccfg = CircleFitConfig {
        radius_prior: prior,
        ..Default::default()
    };
    let circle = fit_circle(&points, &ccfg)
        .map_err(|e| NotFound::NotAPort(format!("the circle fit failed: {e:?}")))?;
    let unconstrained = if prior.is_some() {
        fit_circle(
            &points,
            &CircleFitConfig {
                radius_prior: None,
                ..Default::default()
            },
        )
        .ok()
        .map(|f| f.circle.r)
    } else {
        None
    };
    let c = circle.circle;
    let dof = circle.dof.max(1);
    let red = circle.chi2 / dof as f64;
    if red > p.max_chi2_per_dof {
        return Err(NotFound::NotAPort(format!(
            "the edges are not a circle (chi2/dof {red:.1})"
        )));
    }
    let n_out = circle.inlier.iter().filter(|u| !**u).count();
    if n_out as f64 > p.max_outlier_fraction * points.len() as f64 {
        return Err(NotFound::NotAPort(format!(
            "{n_out} of {} edge points are outliers",
            points.len()
        )));
    }
    if let Some(r0) = cfg.radius_mm {
        let tol = p.radius_tolerance_fraction * r0 + 1.0;
        for r in [Some(c.r), unconstrained].into_iter().flatten() {
            if (r - r0).abs() > tol {
                return Err(NotFound::NotAPort(format!(
                    "its radius is {r:.1} mm, not {r0:.1} mm"
                )));
            }
        }
    }
    if !(c.r > 1.0) || c.r > 2000.0 {
        return Err(NotFound::NotAPort(format!(
            "implausible radius {:.1} mm",
            c.r
        )));
    }
    let (zmin, zmax) = (rows[0].0, rows[rows.len() - 1].0);
    if c.cy - c.r < zmin || c.cy + c.r > zmax {
        return Err(NotFound::OutsideScannedHeights);
    }
    let both_sides = circle
        .inlier
        .iter()
        .zip(&points)
        .filter(|(u, q)| **u && q.x < c.cx)
        .count()
        >= 3
        && circle
            .inlier
            .iter()
            .zip(&points)
            .filter(|(u, q)| **u && q.x > c.cx)
            .count()
            >= 3;
    if !both_sides {
        return Err(NotFound::NotAPort("edges on one side only".into()));
    }
    let to_deg = |s: f64| (wall.foot_angle + (s / wall.dist).atan()).to_degrees() * sign;
    let a1 = to_deg(c.cx - c.r).rem_euclid(360.0);
    let a2 = to_deg(c.cx + c.r).rem_euclid(360.0);
    Ok(Found {
        wall,
        yaw_deg,
        yaw_var_rad2: yaw_var,
        ref_beta_deg: ref_beta,
        ref_sigma_deg: ref_sigma,
        circle,
        unconstrained_r: unconstrained,
        points,
        rows_with_edges,
        span_deg: (a1.min(a2), a1.max(a2)),
    })
}

/// Fits the reference plane in its window: returns the wall and the scan
/// angle beta at which its foot is seen.
fn fit_reference(
    sm: &mut Samples,
    r: &Reference,
    grid: &Grid,
    grow_deg: f64,
) -> Result<(Wall, f64), LocateError> {
    let scan = sm.scan;
    let (lo, hi) = r.window_deg;
    let center = (lo + hi) / 2.0;
    let half = (hi - lo) / 2.0;
    let fit = fit_wall(sm, grid, center, half, grow_deg).ok_or_else(|| {
        LocateError::ReferenceNotFound("too few returns in the reference window".into())
    })?;
    let wall = Wall::from_fit(&fit);
    if fit.inliers < 20 || wall.sigma > 15.0 {
        return Err(LocateError::ReferenceNotFound(format!(
            "no flat plane in the reference window ({} inliers, sigma {:.1} mm)",
            fit.inliers, wall.sigma
        )));
    }
    let beta = (scan.sensor.direction.sign() * wall.foot_angle.to_degrees()).rem_euclid(360.0);
    let inside = wrap180(beta - center).abs() <= half;
    if !inside {
        return Err(LocateError::ReferenceNotFound(format!(
            "the foot of the perpendicular is seen at {beta:.2} deg, outside the window [{lo}, {hi}]"
        )));
    }
    let beta = center + wrap180(beta - center);
    Ok((wall, beta))
}

pub fn locate(scan: &Scan, cfg: &LocateConfig) -> Result<Location, LocateError> {
    let p = &cfg.fit;
    let rows = group_by_height(&scan.rotations);
    if rows.len() < p.min_layers + 2 {
        return Err(LocateError::PortNotFound(NotFound::TooFewLayers));
    }
    let mut sm = Samples::new(scan, &rows);
    let window_span = cfg
        .window_deg
        .map_or(Span::All, |(lo, hi)| Span::Window(lo, hi));
    let grid = build_grid(scan, &rows, &sm.index, window_span, p.hole_jump_mm);
    // The reference plane may lie outside the port window: its fit looks at
    // a grid of all samples, needed only around the reference window.
    let full_grid = match (&cfg.reference, cfg.window_deg) {
        (Some(r), Some(_)) => {
            let (lo, hi) = r.window_deg;
            let reach = ((hi - lo) / 2.0).max(p.wall_grow_deg);
            let span = Span::Around(Intervals::new((lo + hi) / 2.0, reach + 3.0));
            Some(build_grid(scan, &rows, &sm.index, span, p.hole_jump_mm))
        }
        _ => None,
    };
    let reference = match &cfg.reference {
        Some(r) => {
            let full = full_grid.as_ref().unwrap_or(&grid);
            let (w, beta) = fit_reference(&mut sm, r, full, p.wall_grow_deg)?;
            Some((w, beta, r.ideal_deg))
        }
        None => None,
    };
    let comps = components(&grid);
    let mut reason: Option<NotFound> = None;
    let note = |reason: &mut Option<NotFound>, r: NotFound| {
        // keep the most telling reason: outside heights > not a port > none
        let rank = |r: &NotFound| match r {
            NotFound::OutsideScannedHeights | NotFound::OutsideWindow => 3,
            NotFound::NotAPort(_) => 2,
            _ => 1,
        };
        if reason.as_ref().is_none_or(|old| rank(&r) > rank(old)) {
            *reason = Some(r);
        }
    };
    let mut cands = Vec::new();
    let dz = if rows.len() > 1 {
        (rows[rows.len() - 1].0 - rows[0].0) / (rows.len() - 1) as f64
    } else {
        1.0
    };
    for comp in comps {
        let n_rows = comp.row_hi - comp.row_lo + 1;
        if n_rows < p.min_layers || comp.cells.len() < 4 {
            continue; // specks: stray dropouts
        }
        if comp.row_lo == 0 || comp.row_hi + 1 == rows.len() {
            note(&mut reason, NotFound::OutsideScannedHeights);
            continue;
        }
        if let Some((lo, hi)) = cfg.window_deg {
            let a = comp.center_deg - comp.half_span_deg;
            let b = comp.center_deg + comp.half_span_deg;
            if a <= lo + 1.0 || b >= hi - 1.0 {
                note(&mut reason, NotFound::OutsideWindow);
                continue;
            }
        }
        // roundish: its width in mm against its height
        let wall_r = grid.wall[bin_of(comp.center_deg)];
        let width = 2.0 * comp.half_span_deg.to_radians() * wall_r;
        let height = n_rows as f64 * dz;
        if !(width.is_finite() && width > 0.3 * height && width < 3.0 * height + 6.0) {
            note(
                &mut reason,
                NotFound::NotAPort(format!(
                    "its width {width:.0} mm does not match its height {height:.0} mm"
                )),
            );
            continue;
        }
        if let Some(r0) = cfg.radius_mm {
            if height > 2.0 * r0 * 1.6 + 2.0 * dz || height + 2.0 * dz < 2.0 * r0 * 0.5 {
                note(
                    &mut reason,
                    NotFound::NotAPort(format!(
                        "its height {height:.0} mm does not fit radius {r0} mm"
                    )),
                );
                continue;
            }
        }
        cands.push(Candidate { comp });
    }
    let n_cands = cands.len();
    let mut found: Vec<Found> = Vec::new();
    for c in &cands {
        match analyse(&mut sm, &grid, &c.comp, cfg, reference) {
            Ok(f) => found.push(f),
            Err(r) => note(&mut reason, r),
        }
    }
    // One port can show as several components (a row of edge pixels splits
    // it): candidates that found the same circle are one port.
    found.sort_by_key(|f| std::cmp::Reverse(f.circle.inlier.iter().filter(|u| **u).count()));
    let mut distinct: Vec<Found> = Vec::new();
    for f in found {
        let c = f.sensor_centre();
        if !distinct
            .iter()
            .any(|d| (d.sensor_centre() - c).norm() < d.circle.circle.r.max(f.circle.circle.r))
        {
            distinct.push(f);
        }
    }
    let mut found = distinct;
    if found.len() > 1 {
        return Err(LocateError::PortNotFound(NotFound::Ambiguous(found.len())));
    }
    let Some(f) = found.pop() else {
        return Err(LocateError::PortNotFound(
            reason.unwrap_or(NotFound::NoCandidate),
        ));
    };
    let r = to_location(scan, cfg, f, &rows, n_cands);
    Ok(r)
}

fn to_location(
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
    // Sensor frame (ccw): foot direction u, tangent t = u rotated +90°.
    let (su, cu) = w.foot_angle.sin_cos();
    let u = Vector3::new(cu, su, 0.0);
    let t = Vector3::new(-su, cu, 0.0);
    let yaw_rad = f.yaw_deg.to_radians();
    let rot = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_rad);
    let origin = Vector3::new(sensor.x_mm, sensor.y_mm, 0.0);
    let to_world = |s: f64, z: f64| -> Vector3<f64> {
        let v = u * w.dist + t * s;
        origin + rot * v + Vector3::new(0.0, 0.0, z)
    };
    let centre = to_world(c.cx, c.cy);
    let u_w = rot * u;
    let t_w = rot * t;
    let normal = -u_w;

    // Covariance in the (t, u, z) wall frame, then in the world.
    let k = cfg.fit.fit_covariance_scale;
    let cov_fit = f.circle.cov.map(|row| row.map(|v| v * k));
    let mut cw = Matrix3::zeros();
    cw[(0, 0)] = cov_fit[0][0];
    cw[(2, 2)] = cov_fit[1][1];
    cw[(0, 2)] = cov_fit[0][1];
    cw[(2, 0)] = cov_fit[0][1];
    // depth: the wall offset, and its tilt at the centre's lateral offset
    cw[(1, 1)] = w.var_dist + c.cx * c.cx * w.var_angle;
    // yaw: the centre turns about the sensor
    // (the centre is c.cx t + dist u; turning it by +d moves it by d (dist t - c.cx u))
    let dyaw = Vector3::new(w.dist, -c.cx, 0.0);
    cw += dyaw * dyaw.transpose() * f.yaw_var_rad2;
    // unknown tilt of the scan plane: a height error growing with range
    let tilt = sensor.tilt_sigma_deg.to_radians();
    cw[(2, 2)] += (w.dist * w.dist + c.cx * c.cx) * tilt * tilt;
    let basis = Matrix3::from_columns(&[t_w, u_w, Vector3::z()]);
    let mut cov = basis * cw * basis.transpose();
    cov += Matrix3::identity() * sensor.position_sigma_mm.powi(2);
    let in_plane = {
        let m = nalgebra::Matrix2::new(cw[(0, 0)], cw[(0, 2)], cw[(2, 0)], cw[(2, 2)]);
        let s2 = sensor.position_sigma_mm.powi(2);
        (m + nalgebra::Matrix2::identity() * s2)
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
            let pw = to_world(q.x, q.y);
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
        sensor_yaw_deg: f.yaw_deg,
        yaw_correction_deg: wrap180(f.yaw_deg - sensor.yaw_deg),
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
