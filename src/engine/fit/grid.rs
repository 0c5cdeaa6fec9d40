//! Stage 1, cells and grid: every sample goes into a (layer, 1° bin) cell;
//! each bin's wall range is the lowest cluster of cell ranges that holds
//! enough layers; hole cells are those mostly far or missing. With the
//! angle index that answers window queries without a pass over every sample.

use super::super::scan::Scan;
use super::super::transform::wrap180;

pub(super) const BINS: usize = 360;

#[inline]
pub(super) fn bin_of(a: f64) -> usize {
    (a.floor() as i64).rem_euclid(BINS as i64) as usize
}

/// `bin_of` for a validated sample angle in [0, 360]: truncation is the
/// floor there, and only 360 wraps. No libm call, no division.
#[inline]
pub(super) fn sample_bin(a: f64) -> usize {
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
pub(super) fn valid(d: f64, q: Option<&[u16]>, i: usize) -> bool {
    (d > 0.0) & q.is_none_or(|q| q[i] != 0)
}

/// `(sign * a).to_radians().sin_cos()`, bit for bit. Scanner angles come on
/// a 1/64° grid (the RPLIDAR's q6 fixed point); those are looked up in a
/// table computed once with the same call, anything else is computed.
#[inline]
pub(super) fn sin_cos_deg(sign: f64, a: f64) -> (f64, f64) {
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

pub(super) struct TrigTable {
    /// `(k / 64).to_radians().sin_cos()` for k in 0..=23040
    pub(super) pos: Vec<(f64, f64)>,
    /// the same for the negated angles, kept only where the platform's sine
    /// is not exactly odd (it is with glibc and musl: then `None`)
    pub(super) neg: Option<Vec<(f64, f64)>>,
}

pub(super) fn trig_table() -> &'static TrigTable {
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
#[derive(Clone)]
pub(super) struct Grid {
    pub(super) rows: usize,
    /// per cell: minimum valid range (INFINITY if none)
    pub(super) min: Vec<f64>,
    pub(super) total: Vec<u32>,
    /// per cell: samples that are far (behind the wall) or missing
    pub(super) holey: Vec<u32>,
    /// per bin: the wall range, NaN where none
    pub(super) wall: Vec<f64>,
    /// per cell: a hole cell or next to one (samples there may be edge pixels)
    pub(super) near: Vec<bool>,
    /// per cell: a hole cell ([`Grid::is_hole`]), set with `near`
    pub(super) hole: Vec<bool>,
    /// the bins that hold a sample in any row, ascending: no other bin has
    /// a wall, a hole cell or a cell next to one but in the bins beside them
    pub(super) active: Vec<usize>,
    /// The range noise of one sample, estimated from the scan (mm): see
    /// [`range_noise`].
    pub(super) noise_mm: f64,
    /// A return this much beyond the wall is far (mm): the configured jump,
    /// or more where the scan's noise needs it.
    pub(super) jump_mm: f64,
    /// per cell: the sum and the count of the valid ranges
    pub(super) sum: Vec<f64>,
    pub(super) n_valid: Vec<u32>,
}

impl Grid {
    pub(super) fn new(rows: usize) -> Grid {
        let n = rows * BINS;
        Grid {
            rows,
            min: vec![f64::INFINITY; n],
            total: vec![0; n],
            holey: vec![0; n],
            wall: vec![f64::NAN; BINS],
            near: Vec::new(),
            hole: Vec::new(),
            active: Vec::new(),
            noise_mm: 0.0,
            jump_mm: 0.0,
            sum: vec![0.0; n],
            n_valid: vec![0; n],
        }
    }
    #[inline]
    pub(super) fn idx(&self, r: usize, b: usize) -> usize {
        r * BINS + b
    }
    pub(super) fn is_hole(&self, r: usize, b: usize) -> bool {
        let i = self.idx(r, b);
        self.wall[b].is_finite() && self.total[i] > 0 && 2 * self.holey[i] > self.total[i]
    }
    /// Wall range per bin: the lowest cluster of cell ranges holding a quarter
    /// of the layers (at least 3). Nearer clusters that are too small (a table
    /// edge, stray returns) are passed over; the port's far cells lie above.
    /// The bins in `known` (a range) are left as they are: their walls were
    /// taken from a grid with the same columns and threshold.
    pub(super) fn find_walls(&mut self, jump: f64, known: std::ops::Range<usize>) {
        let rows = self.rows;
        let mut col = Vec::with_capacity(rows);
        // a bin outside `active` has no cell range, so no wall
        for &b in &self.active {
            if known.contains(&b) {
                continue;
            }
            col.clear();
            col.extend(
                (0..rows)
                    .map(|r| self.min[r * BINS + b])
                    .filter(|v| v.is_finite()),
            );
            if col.len() < 3 {
                continue;
            }
            // (unstable: equal values are the same bits, so the order is
            // the stable sort's)
            col.sort_unstable_by(|a, b| a.total_cmp(b));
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
    /// The bins with a sample in any row (`active`), from the totals.
    pub(super) fn find_active(&mut self) {
        let mut any = [false; BINS];
        for row in self.total.chunks_exact(BINS) {
            for (a, &t) in any.iter_mut().zip(row) {
                *a |= t > 0;
            }
        }
        self.active = (0..BINS).filter(|&b| any[b]).collect();
    }
    /// The hole mask, then each cell's 3×3 neighbourhood of it (rows clamped,
    /// bins around the circle). Only the `active` bins can hold a hole cell
    /// (a cell without samples is none), so only they and the bins beside
    /// them are visited; every other cell is false.
    pub(super) fn find_near(&mut self) {
        let rows = self.rows;
        let mut hole = vec![false; rows * BINS];
        for r in 0..rows {
            for &b in &self.active {
                hole[r * BINS + b] = self.is_hole(r, b);
            }
        }
        // the bins either side, around the circle: the active bins and
        // their neighbours; a cell is near when a hole cell lies in the row
        // below, this one or the one above, in its bin or the bins beside
        let mut reach = [false; BINS];
        for &b in &self.active {
            reach[(b + BINS - 1) % BINS] = true;
            reach[b] = true;
            reach[(b + 1) % BINS] = true;
        }
        let mut near = vec![false; rows * BINS];
        for r in 0..rows {
            let (r0, r1) = (r.saturating_sub(1), (r + 1).min(rows - 1));
            let vert = |b: usize| hole[r0 * BINS + b] | hole[r * BINS + b] | hole[r1 * BINS + b];
            for b in (0..BINS).filter(|&b| reach[b]) {
                near[r * BINS + b] = vert((b + BINS - 1) % BINS) | vert(b) | vert((b + 1) % BINS);
            }
        }
        self.near = near;
        self.hole = hole;
    }
}

/// Which samples a grid is built from.
#[derive(Clone, Copy)]
pub(super) enum Span {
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
pub(super) fn build_grid(
    scan: &Scan,
    rows: &[(f64, Vec<usize>)],
    ix: &AngleIndex,
    span: Span,
    jump: f64,
) -> Grid {
    build_grid_within(scan, rows, ix, span, jump, None)
}

/// [`build_grid`] of a `Span::Window`, taking the cells of its whole bins
/// from `within`, a grid of the same scan whose span holds them, and built
/// in its storage (it is used up): only the samples of the window's partial
/// end bins are visited again (and every sample of the window, for the far
/// counts, if the noise gives another threshold), and the cells outside the
/// whole bins are emptied. The grid is the one `build_grid` builds, bit for
/// bit.
pub(super) fn build_grid_within(
    scan: &Scan,
    rows: &[(f64, Vec<usize>)],
    ix: &AngleIndex,
    span: Span,
    jump: f64,
    within: Option<Grid>,
) -> Grid {
    // the whole bins [b0, b1) a `within` grid gives
    let whole = match (span, &within) {
        (Span::Window(lo, hi), Some(w))
            if lo > 0.0 && hi < 360.0 && lo.ceil() < hi.floor() && w.rows == rows.len() =>
        {
            Some((lo, hi, lo.ceil() as usize, hi.floor() as usize))
        }
        _ => None,
    };
    let partial = |ri: usize| -> [(usize, usize); 2] {
        let ang = ix.angles(scan, ri);
        let Some((lo, hi, b0, b1)) = whole else {
            return [(0, 0), (0, 0)];
        };
        let (c0, c1) = (b0 as f64, b1 as f64);
        let p0 = partition_near(ang, lo, |a| a < lo);
        let p1 = partition_near(ang, c0, |a| a < c0).max(p0);
        let p2 = partition_near(ang, c1, |a| a < c1).max(p1);
        let p3 = partition_near(ang, hi, |a| a <= hi).max(p2);
        [(p0, p1), (p2, p3)]
    };
    // `within`'s storage with every cell outside the whole bins as a new
    // grid's (its far counts and walls are judged once the threshold is
    // known), and `within`'s threshold; else a new grid
    let (mut g, within_jump) = match (whole, within) {
        (Some((_, _, b0, b1)), Some(mut w)) => {
            for r in 0..rows.len() {
                let c = r * BINS;
                for out in [c..c + b0, c + b1..c + BINS] {
                    w.min[out.clone()].fill(f64::INFINITY);
                    w.total[out.clone()].fill(0);
                    w.sum[out.clone()].fill(0.0);
                    w.n_valid[out.clone()].fill(0);
                    w.holey[out].fill(0);
                }
            }
            w.wall[..b0].fill(f64::NAN);
            w.wall[b1..].fill(f64::NAN);
            let jump = w.jump_mm;
            (w, Some(jump))
        }
        _ => (Grid::new(rows.len()), None),
    };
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
    let first_pass = |ri: usize| {
        if whole.is_some() {
            partial(ri)
        } else {
            ranges(ri)
        }
    };
    let (mut sum, mut n_valid) = (std::mem::take(&mut g.sum), std::mem::take(&mut g.n_valid));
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
            let (sum, n_valid) = (&mut sum[base..base + BINS], &mut n_valid[base..base + BINS]);
            // without a branch on the sample (a missing return or a new
            // minimum is a coin toss): adding 0 to a sum of positive ranges
            // and taking the minimum with infinity change no bit
            visit(ix, scan, ri, first_pass(ri), |i, a| {
                let b = sample_bin(a);
                total[b] += 1;
                let d = dist[i];
                let ok = valid(d, q, i);
                sum[b] += if ok { d } else { 0.0 };
                n_valid[b] += u32::from(ok);
                min[b] = min[b].min(if ok { d } else { f64::INFINITY });
            });
        }
    }
    g.find_active();
    g.noise_mm = range_noise(&sum, &n_valid, rows.len(), &g.active);
    (g.sum, g.n_valid) = (sum, n_valid);
    // The wall per bin is the median of its lowest cluster of cell minima,
    // up to about 1.2 sigma below the wall for five returns a cell; a return
    // is far when it lies beyond that by 3 sigma more, and never nearer
    // than the configured jump. At the A1's noise near the paper rig's range
    // (sigma about 1.7 mm) that is the configured 12 mm; at 900 mm and 2.5
    // times the noise (sigma about 9 mm) it is 38 mm, or every cell of the
    // wall would look holed.
    let jump = jump.max(NOISE_JUMP_SIGMAS * g.noise_mm);
    g.jump_mm = jump;
    // the walls and the far counts of the whole bins are `within`'s when its
    // threshold is this one (a bin's wall is its column's); else none is
    let reuse = match (whole, within_jump) {
        (Some((_, _, b0, b1)), Some(wj)) if wj == jump => Some(b0..b1),
        (_, Some(_)) => {
            g.wall.fill(f64::NAN);
            g.holey.fill(0);
            None
        }
        _ => None,
    };
    g.find_walls(jump, reuse.clone().unwrap_or(0..0));
    let reuse = reuse.is_some();
    let second_pass = |ri: usize| if reuse { partial(ri) } else { ranges(ri) };
    for (r, (_, rots)) in rows.iter().enumerate() {
        let base = r * BINS;
        for &ri in rots {
            let rot = &scan.rotations[ri];
            let q = rot.quality.as_deref();
            let dist = &rot.distance_mm[..];
            let (wall, holey) = (&g.wall[..], &mut g.holey[base..base + BINS]);
            visit(ix, scan, ri, second_pass(ri), |i, a| {
                let b = sample_bin(a);
                let w = wall[b];
                // far: no return, or a return behind the wall
                let d = dist[i];
                holey[b] += u32::from(w.is_finite() & (!valid(d, q, i) | (d > w + jump)));
            });
        }
    }
    g.find_near();
    g
}

/// A return is far beyond the wall at this many sigmas of range noise.
pub(super) const NOISE_JUMP_SIGMAS: f64 = 4.2;

/// The range noise of one sample (mm), from the scan itself: the
/// differences of the mean cell ranges of consecutive layers in each bin (a
/// vertical wall's range does not change with height), each scaled to one
/// sample's, then 1.4826 × their median absolute value. The port's edges
/// and what lies behind it are a minority of the pairs; 0 without pairs.
/// `bins` holds (at least) every bin with a return in some row, ascending.
pub(super) fn range_noise(sum: &[f64], n_valid: &[u32], rows: usize, bins: &[usize]) -> f64 {
    // The bins that hold returns in any row (a window's grid: a few dozen of
    // the 360), each cell's mean range once (each is in two pairs), and the
    // scale sqrt(1/na + 1/nb) from a table for the small counts: the same
    // values as computing each pair's on its own, without its chain of four
    // divisions and a square root.
    let used: Vec<usize> = bins
        .iter()
        .copied()
        .filter(|&k| (0..rows).any(|r| n_valid[r * BINS + k] > 0))
        .collect();
    let mean: Vec<f64> = (0..rows)
        .flat_map(|r| used.iter().map(move |&k| r * BINS + k))
        .map(|i| {
            let n = n_valid[i];
            if n == 0 {
                f64::NAN
            } else {
                sum[i] / f64::from(n)
            }
        })
        .collect();
    const SMALL: usize = 16;
    let scale = |na: u32, nb: u32| (1.0 / f64::from(na) + 1.0 / f64::from(nb)).sqrt();
    let table: Vec<f64> = (0..SMALL * SMALL)
        .map(|i| scale((i / SMALL) as u32, (i % SMALL) as u32))
        .collect();
    let mut z: Vec<f64> = Vec::with_capacity(rows.saturating_sub(1) * used.len());
    let m = used.len();
    for r in 0..rows.saturating_sub(1) {
        for (j, &k) in used.iter().enumerate() {
            let (na, nb) = (n_valid[r * BINS + k], n_valid[(r + 1) * BINS + k]);
            if na == 0 || nb == 0 {
                continue;
            }
            let d = mean[r * m + j] - mean[(r + 1) * m + j];
            let s = if (na as usize) < SMALL && (nb as usize) < SMALL {
                table[na as usize * SMALL + nb as usize]
            } else {
                scale(na, nb)
            };
            z.push(d.abs() / s);
        }
    }
    if z.is_empty() {
        return 0.0;
    }
    let k = z.len() / 2;
    let (_, m, _) = z.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    1.4826 * *m
}

/// Every rotation's samples in angle order, so that a window of angles is
/// found by binary search instead of a pass over every sample.
pub(super) struct AngleIndex {
    /// per rotation: `None` when already in ascending order, else the sorted
    /// angles and their original indices
    pub(super) sorted: Vec<Option<(Vec<f64>, Vec<u32>)>>,
}

/// Angle intervals that hold every `a` in [0, 360] with
/// `wrap180(a - center).abs() <= half` (a superset: the exact test follows).
#[derive(Clone, Copy)]
pub(super) struct Intervals {
    pub(super) iv: [(f64, f64); 2],
    pub(super) n: usize,
}

impl Intervals {
    pub(super) fn new(center: f64, half: f64) -> Intervals {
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
    pub(super) fn new(scan: &Scan) -> AngleIndex {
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
                let n = a.len();
                // one turn started mid-circle: two ascending runs, the second
                // wholly below the first, so the stable sort puts the second
                // before the first (no sort needed)
                let wrap = if descents == 1 {
                    let d = a.windows(2).position(|w| w[0] > w[1]).unwrap_or(0) + 1;
                    (a[n - 1] < a[0]).then_some(d)
                } else {
                    None
                };
                let idx: Vec<u32> = match wrap {
                    Some(d) => (d as u32..n as u32).chain(0..d as u32).collect(),
                    None => {
                        let mut idx: Vec<u32> = (0..n as u32).collect();
                        idx.sort_by(|&x, &y| a[x as usize].total_cmp(&a[y as usize]));
                        idx
                    }
                };
                let ang = idx.iter().map(|&i| a[i as usize]).collect();
                Some((ang, idx))
            })
            .collect();
        AngleIndex { sorted }
    }
    #[inline]
    pub(super) fn angles<'a>(&'a self, scan: &'a Scan, ri: usize) -> &'a [f64] {
        match &self.sorted[ri] {
            None => &scan.rotations[ri].angle_deg,
            Some((a, _)) => a,
        }
    }
    /// Ranges of sorted positions of rotation `ri` covering the intervals.
    pub(super) fn ranges(&self, scan: &Scan, ri: usize, iv: &Intervals) -> [(usize, usize); 2] {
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
    pub(super) fn visit(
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
pub(super) fn partition_near(ang: &[f64], at: f64, pred: impl Fn(f64) -> bool) -> usize {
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
pub(super) struct Samples<'a> {
    pub(super) scan: &'a Scan,
    pub(super) rows: &'a [(f64, Vec<usize>)],
    pub(super) index: AngleIndex,
    pub(super) scratch: Vec<(u32, u32)>,
}

impl<'a> Samples<'a> {
    pub(super) fn new(scan: &'a Scan, rows: &'a [(f64, Vec<usize>)]) -> Samples<'a> {
        Samples {
            scan,
            rows,
            index: AngleIndex::new(scan),
            scratch: Vec::new(),
        }
    }
}

/// Sensor-frame samples near an angle: (sensor angle rad, range or None, row, scan angle).
pub(super) struct Near {
    pub(super) theta: f64,
    /// `theta.sin_cos()`
    pub(super) sc: (f64, f64),
    pub(super) range: Option<f64>,
    pub(super) row: usize,
}

pub(super) fn gather(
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
                        sc: sin_cos_deg(sign, a),
                        range: rot.range(i),
                        row: r,
                    })
                },
            );
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::super::super::scan::{AngleDirection, Rotation, SensorPose};
    use super::*;

    #[test]
    fn bins_and_intervals() {
        assert_eq!(
            (bin_of(0.0), bin_of(359.9), bin_of(360.0), bin_of(-0.5)),
            (0, 359, 0, 359)
        );
        assert_eq!(
            (sample_bin(0.0), sample_bin(180.7), sample_bin(360.0)),
            (0, 180, 0)
        );
        // an interval across 0° splits in two
        let iv = Intervals::new(2.0, 5.0);
        assert_eq!(iv.n, 2);
        let inside = |a: f64| iv.iv[..iv.n].iter().any(|&(lo, hi)| lo <= a && a <= hi);
        for a in [0.0, 6.9, 357.1, 359.9] {
            assert!(inside(a), "{a}");
        }
        assert!(!inside(8.0) && !inside(350.0));
        assert_eq!(Intervals::new(100.0, 179.5).iv[0].0, f64::NEG_INFINITY);
    }

    #[test]
    fn range_noise_is_one_samples_sigma() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let g = Normal::new(0.0, 4.0).unwrap();
        let rows = 30;
        let (mut sum, mut n) = (vec![0.0; rows * BINS], vec![0u32; rows * BINS]);
        // a wall at 500 mm, one to three returns a cell, sigma 4 mm
        for i in 0..rows * BINS {
            n[i] = 1 + (i % 3) as u32;
            for _ in 0..n[i] {
                sum[i] += 500.0 + g.sample(&mut rng);
            }
        }
        // a port's far cells do not count: 8 rows of 10 bins 80 mm behind
        for r in 10..18 {
            for b in 170..180 {
                sum[r * BINS + b] += 80.0 * f64::from(n[r * BINS + b]);
            }
        }
        let all: Vec<usize> = (0..BINS).collect();
        let s = range_noise(&sum, &n, rows, &all);
        assert!((s - 4.0).abs() < 0.2, "{s}");
        assert_eq!(range_noise(&sum, &n, 1, &all), 0.0);
    }

    #[test]
    fn partition_near_is_partition_point() {
        let ang: Vec<f64> = (0..700).map(|k| (k as f64 * 0.514).min(360.0)).collect();
        for at in [-1.0, 0.0, 0.3, 100.0, 200.26, 359.0, 360.0, 400.0] {
            assert_eq!(
                partition_near(&ang, at, |a| a < at),
                ang.partition_point(|&a| a < at),
                "{at}"
            );
        }
    }

    #[test]
    fn sin_cos_table_is_bit_exact() {
        for k in [0u32, 1, 64, 11_520, 23_039, 23_040] {
            let a = k as f64 / 64.0;
            for sign in [-1.0, 1.0] {
                let want = (sign * a).to_radians().sin_cos();
                let got = sin_cos_deg(sign, a);
                assert_eq!(
                    (got.0.to_bits(), got.1.to_bits()),
                    (want.0.to_bits(), want.1.to_bits())
                );
            }
        }
    }

    /// A wall at 300 mm all around, with a hole (no return) at 170-175° in
    /// layers 3-6 of 10.
    fn holed_scan() -> (Scan, Vec<(f64, Vec<usize>)>) {
        let rotations: Vec<Rotation> = (0..10)
            .map(|r| {
                let angle_deg: Vec<f64> = (0..720).map(|k| k as f64 * 0.5).collect();
                let distance_mm = angle_deg
                    .iter()
                    .map(|&a| {
                        if (3..=6).contains(&r) && (170.0..176.0).contains(&a) {
                            0.0
                        } else {
                            300.0
                        }
                    })
                    .collect();
                Rotation {
                    z_mm: r as f64 * 2.0,
                    angle_deg,
                    distance_mm,
                    quality: None,
                }
            })
            .collect();
        let scan = Scan {
            sensor: SensorPose::new(0.0, 0.0, 0.0, AngleDirection::Cw),
            rotations,
        };
        let rows = super::super::super::scan::group_by_height(&scan.rotations);
        (scan, rows)
    }

    #[test]
    fn the_angle_index_is_the_stable_sort() {
        let rot = |angle_deg: Vec<f64>| Rotation {
            z_mm: 0.0,
            distance_mm: vec![300.0; angle_deg.len()],
            angle_deg,
            quality: None,
        };
        let turn: Vec<f64> = (0..720).map(|k| k as f64 * 0.5).collect();
        let mid = [&turn[300..], &turn[..300]].concat();
        // the same angle at both ends, a repeated angle, two descents
        let mut ends = mid.clone();
        ends.push(150.0);
        let mut twice = mid.clone();
        twice[10] = twice[9];
        let two = [&turn[500..], &turn[..200], &turn[200..500]].concat();
        let rotations: Vec<Rotation> = [turn, mid, ends, twice, two].into_iter().map(rot).collect();
        let scan = Scan {
            sensor: SensorPose::new(0.0, 0.0, 0.0, AngleDirection::Cw),
            rotations,
        };
        let ix = AngleIndex::new(&scan);
        assert!(ix.sorted[0].is_none());
        for (ri, r) in scan.rotations.iter().enumerate().skip(1) {
            let a = &r.angle_deg;
            let mut want: Vec<u32> = (0..a.len() as u32).collect();
            want.sort_by(|&x, &y| a[x as usize].total_cmp(&a[y as usize]));
            let (ang, idx) = ix.sorted[ri].as_ref().unwrap();
            assert_eq!(idx, &want, "rotation {ri}");
            assert!(ang.iter().zip(idx).all(|(&x, &i)| x == a[i as usize]));
        }
    }

    #[test]
    fn the_grid_finds_the_wall_and_the_hole() {
        let (scan, rows) = holed_scan();
        let ix = AngleIndex::new(&scan);
        assert!(ix.sorted.iter().all(|s| s.is_none()), "already in order");
        for span in [Span::All, Span::Window(150.0, 200.0)] {
            let g = build_grid(&scan, &rows, &ix, span, 12.0);
            assert_eq!(g.wall[172], 300.0);
            assert!(g.is_hole(4, 172) && g.is_hole(3, 175));
            assert!(!g.is_hole(2, 172) && !g.is_hole(4, 176) && !g.is_hole(4, 169));
            // the neighbourhood reaches one row and one bin around the hole
            assert!(g.near[g.idx(2, 169)] && !g.near[g.idx(1, 172)] && !g.near[g.idx(4, 177)]);
        }
        // a window leaves the rest of the circle out
        let g = build_grid(&scan, &rows, &ix, Span::Window(150.0, 200.0), 12.0);
        assert!(g.wall[10].is_nan() && g.total[g.idx(0, 10)] == 0);
    }

    #[test]
    fn a_window_within_a_wider_grid_is_the_same_grid() {
        let (scan, rows) = holed_scan();
        let ix = AngleIndex::new(&scan);
        let wide = build_grid(
            &scan,
            &rows,
            &ix,
            Span::Around(Intervals::new(175.0, 40.0)),
            12.0,
        );
        for (lo, hi) in [(150.0, 200.0), (150.5, 199.75), (170.25, 173.5)] {
            let direct = build_grid(&scan, &rows, &ix, Span::Window(lo, hi), 12.0);
            let taken = build_grid_within(
                &scan,
                &rows,
                &ix,
                Span::Window(lo, hi),
                12.0,
                Some(wide.clone()),
            );
            assert_eq!(direct.min, taken.min);
            assert_eq!((&direct.total, &direct.holey), (&taken.total, &taken.holey));
            assert_eq!((&direct.sum, &direct.n_valid), (&taken.sum, &taken.n_valid));
            assert_eq!(direct.near, taken.near);
            let same_wall = direct
                .wall
                .iter()
                .zip(&taken.wall)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same_wall && direct.jump_mm == taken.jump_mm);
        }
    }

    #[test]
    fn gather_visits_the_window_in_every_row() {
        let (scan, rows) = holed_scan();
        let mut sm = Samples::new(&scan, &rows);
        let near = gather(&mut sm, (2, 4), 172.0, 3.0);
        // rows 2, 3 and 4; 169..=175 at 0.5° steps: 13 samples each
        assert_eq!(near.len(), 3 * 13);
        assert_eq!(near.iter().filter(|s| s.range.is_none()).count(), 2 * 11);
        assert!(near
            .iter()
            .all(|s| (s.theta + 172f64.to_radians()).abs() <= 3.01f64.to_radians()));
    }
}
