//! Stage 4, edges: each layer's rotations are pooled and projected onto the
//! wall; an edge is placed at the split that best separates wall samples
//! from hole samples, so its precision is the pooled sample spacing, not
//! the beam step.

use super::super::geom::{median, FitPoint};
use super::super::transform::wrap180;
use super::super::NotFound;
use super::candidates::Component;
use super::grid::Near;
use super::wall::Wall;
use super::FitParams;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Class {
    Wall,
    Hole,
    Ambiguous,
    Ignore,
}

struct RowEdges {
    z: f64,
    /// the hole was read from missing returns (nothing behind the port)
    open: bool,
    left: Option<(f64, f64)>,
    right: Option<(f64, f64)>,
}

/// Best split between a "wall" side and a "hole" side of a sorted sequence.
/// `wall_first`: wall samples are expected before the split. Returns the
/// edge position and its sigma (gap / sqrt 12).
pub(super) fn best_split(
    seq: &[(f64, Class)],
    wall_first: bool,
    ties_widen: bool,
) -> Option<(f64, f64)> {
    let mut pts: Vec<(f64, bool)> = Vec::with_capacity(seq.len());
    pts.extend(seq.iter().filter_map(|&(s, c)| match c {
        Class::Wall => Some((s, true)),
        Class::Hole => Some((s, false)),
        _ => None,
    }));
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
    // split positions 0..=n: before pts[k], the last one after every point
    for (k, p) in pts
        .iter()
        .map(Some)
        .chain(std::iter::once(None))
        .enumerate()
    {
        let cost = wrong_before + wrong_after;
        if cost < best {
            best = cost;
            best_ks.clear();
        }
        if cost == best {
            best_ks.push(k);
        }
        if let Some(p) = p {
            if before_wrong(p) {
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
    let spread = if ties_widen {
        // every tied split explains the samples as well: the edge lies
        // anywhere from the sample before the first to the one after the last
        let (lo, hi) = (best_ks[0].max(1), best_ks[best_ks.len() - 1].min(n - 1));
        (pts[hi].0 - pts[lo - 1].0).abs()
    } else {
        (b - a).abs()
    };
    Some(((a + b) / 2.0, spread / 12f64.sqrt()))
}

/// Sorts `v` by `cmp`, a total order with no two elements equal (so every
/// correct sort gives the same order), by merging its ascending runs: a
/// layer's samples are its rotations one after the other, each in angle
/// order, so a handful of runs (reversed first when they descend, as a
/// clockwise scan's do). More than `MAX_RUNS` runs: an ordinary sort.
pub(super) fn sort_runs<T: Copy>(
    v: &mut [T],
    cmp: impl Fn(&T, &T) -> std::cmp::Ordering,
    buf: &mut Vec<T>,
) {
    use std::cmp::Ordering::Greater;
    const MAX_RUNS: usize = 16;
    let n = v.len();
    if n < 2 {
        return;
    }
    let descents = v
        .windows(2)
        .filter(|w| cmp(&w[0], &w[1]) == Greater)
        .count();
    if 2 * descents > n - 1 {
        v.reverse();
    }
    // run boundaries: 0, the start of every run after the first, n
    let mut bounds = vec![0];
    bounds.extend((1..n).filter(|&i| cmp(&v[i - 1], &v[i]) == Greater));
    bounds.push(n);
    if bounds.len() - 1 > MAX_RUNS {
        v.sort_unstable_by(cmp);
        return;
    }
    // merge neighbouring runs pairwise until one is left
    while bounds.len() > 2 {
        let mut next = Vec::with_capacity(bounds.len() / 2 + 2);
        let mut k = 0;
        while k + 1 < bounds.len() {
            next.push(bounds[k]);
            if k + 2 < bounds.len() {
                merge(v, bounds[k], bounds[k + 1], bounds[k + 2], &cmp, buf);
                k += 2;
            } else {
                k += 1; // a lone last run
            }
        }
        next.push(n);
        bounds = next;
    }
}

/// Merges the ascending runs `v[lo..mid]` and `v[mid..hi]`; of two equal
/// elements the left run's comes first.
fn merge<T: Copy>(
    v: &mut [T],
    lo: usize,
    mid: usize,
    hi: usize,
    cmp: &impl Fn(&T, &T) -> std::cmp::Ordering,
    buf: &mut Vec<T>,
) {
    buf.clear();
    buf.extend_from_slice(&v[lo..mid]);
    let (mut i, mut j, mut o) = (0, mid, lo);
    while i < buf.len() && j < hi {
        if cmp(&v[j], &buf[i]) == std::cmp::Ordering::Less {
            v[o] = v[j];
            j += 1;
        } else {
            v[o] = buf[i];
            i += 1;
        }
        o += 1;
    }
    // what is left of the right run is in place already
    v[o..o + buf.len() - i].copy_from_slice(&buf[i..]);
}

/// The wall a candidate's edges are placed on, and how its samples are told
/// apart: within `band` of the wall is wall, beyond `jump` is hole.
pub(super) struct Frame<'a> {
    pub(super) wall: &'a Wall,
    /// the candidate's centre (sensor angle, rad) and half-span (rad)
    pub(super) c_theta: f64,
    pub(super) half: f64,
    pub(super) band: f64,
    pub(super) jump: f64,
}

/// Where wall and hole samples part when the surface seen through the port
/// lies close behind the wall: halfway between the two. Beyond the wall's
/// band (4 sigma) and the jump a return must clear to be far, a surface 4-8
/// sigma behind gives hole samples that count as wall (a sixth of them at
/// 5 sigma) or are ignored, and the edges move by a beam step; at the
/// midpoint a sample is misread with the probability of half that distance
/// (0.6 % at 5 sigma). The surface's offset is the median of the returns
/// beyond half the band in the middle of the hole (its inner rows, the inner
/// half of its span); `None` when fewer than 5 such returns are seen, or
/// the surface lies twice the band or more behind (the band and the jump
/// part it from the wall as they are).
pub(super) fn close_behind_split(
    near: &[Near],
    wall_range: &[f64],
    comp: &Component,
    f: &Frame,
) -> Option<f64> {
    let (r0, r1) = (comp.row_lo + 1, comp.row_hi.saturating_sub(1));
    let mut e: Vec<f64> = near
        .iter()
        .zip(wall_range)
        .filter(|(s, _)| s.row >= r0 && s.row <= r1)
        .filter(|(s, _)| {
            let off = wrap180((s.theta - f.c_theta).to_degrees()).to_radians();
            off.abs() <= 0.5 * f.half
        })
        .filter_map(|(s, &rw)| s.range.map(|d| d - rw))
        .filter(|&e| e > 0.5 * f.band)
        .collect();
    if e.len() < 5 {
        return None;
    }
    let behind = median(&mut e);
    (behind < 2.0 * f.band).then_some(0.5 * behind)
}

/// A candidate's edges: the fit points, how many layers gave any, and the
/// wall returns of the layers that gave none (`probes`, (wall coordinate,
/// height)): the port cannot cover a beam's whole footprint where the wall
/// answered (circle.rs, `apply_probes`).
pub(super) struct Edges {
    pub(super) points: Vec<FitPoint>,
    pub(super) rows_with_edges: usize,
    pub(super) probes: Vec<(f64, f64)>,
    /// most layers with edges read the hole from missing returns
    pub(super) open: bool,
}

/// The edge points of a candidate: per layer (the candidate's rows and one
/// either side) the left and right edge along the wall, as fit points in
/// (wall coordinate, height); and how many layers gave any. With the
/// probes, every other layer without an edge gives its wall returns: the
/// fitted circle can reach beyond the rows where the hole showed (a surface
/// close behind the port in a noisy scan hides the hole in its top and
/// bottom layers), and only those layers say it does not.
pub(super) fn edge_points(
    near: &[Near],
    wall_range: &[f64],
    rows: &[(f64, Vec<usize>)],
    comp: &Component,
    f: &Frame,
    p: &FitParams,
) -> Result<Edges, NotFound> {
    let (wall, band, jump) = (f.wall, f.band, f.jump);
    // edges from the candidate's rows and one either side; with the probes,
    // every layer is looked at, for the circle may reach beyond them
    let (edge_lo, edge_hi) = (
        comp.row_lo.saturating_sub(1),
        (comp.row_hi + 1).min(rows.len() - 1),
    );
    let (lo, hi) = if p.wall_return_probes {
        (0, rows.len() - 1)
    } else {
        (edge_lo, edge_hi)
    };
    let s_center = wall.s_of(f.c_theta);
    let s_half = wall.dist * (f.half + 1f64.to_radians()).tan();
    // Wall below `wall_hi` (and above -band), hole beyond `hole_lo`; in
    // between ambiguous. A surface close behind the port moves both to the
    // midpoint between it and the wall (see `close_behind_split`).
    let split_at_mid = close_behind_split(near, wall_range, comp, f);
    let (wall_hi, hole_lo) = match split_at_mid {
        Some(t) => (t, t),
        None => (band, jump),
    };
    let trace = wall.trace();
    // (s, class, a missing return, the sample's place: ties keep their order)
    // room for an even share of the samples in each row
    let share = near.len() / rows.len().max(1) + 16;
    let mut by_row: Vec<Vec<(f64, Class, bool, u32)>> =
        (lo..=hi).map(|_| Vec::with_capacity(share)).collect();
    for (n, (smp, &rw)) in near
        .iter()
        .zip(wall_range)
        .filter(|(s, _)| s.row >= lo && s.row <= hi)
        .enumerate()
    {
        let s = trace.s_of(smp.sc);
        let (class, is_drop) = match smp.range {
            None => (Class::Ambiguous, true),
            Some(d) => {
                let e = d - rw;
                if e >= -band && e <= wall_hi {
                    (Class::Wall, false)
                } else if e > hole_lo {
                    (Class::Hole, false)
                } else if e > wall_hi {
                    (Class::Ambiguous, false)
                } else {
                    (Class::Ignore, false)
                }
            }
        };
        by_row[smp.row - lo].push((s, class, is_drop, n as u32));
    }
    let mut edges: Vec<RowEdges> = Vec::new();
    let (mut scratch, mut seq, mut holes) = (Vec::new(), Vec::new(), Vec::new());
    let mut probes = Vec::new();
    let probe_half = 2.0 * s_half;
    for (k, v) in by_row.iter_mut().enumerate() {
        let z = rows[lo + k].0;
        // the stable sort's order: sorted on (s, place), a total order
        sort_runs(
            v,
            |a, b| a.0.total_cmp(&b.0).then(a.3.cmp(&b.3)),
            &mut scratch,
        );
        // Without far returns in the hole (nothing behind the port), missing
        // returns are the hole; with them, missing returns are edge pixels.
        let in_core = |x: f64| (x - s_center).abs() <= s_half;
        let (mut far_in_core, mut drop_in_core, mut walls_in_core) = (0, 0, 0);
        for x in v.iter().filter(|x| in_core(x.0)) {
            far_in_core += usize::from(x.1 == Class::Hole);
            drop_in_core += usize::from(x.2);
            walls_in_core += usize::from(x.1 == Class::Wall);
        }
        let drop_is_hole = far_in_core < 2 && drop_in_core >= 2;
        seq.clear();
        seq.extend(
            v.iter()
                .map(|&(s, c, d, _)| (s, if d && drop_is_hole { Class::Hole } else { c })),
        );
        holes.clear();
        holes.extend(
            seq.iter()
                .filter(|x| x.1 == Class::Hole && in_core(x.0))
                .map(|x| x.0),
        );
        // One hole sample is enough for a layer's edges: at 800 mm a small
        // port spans about one beam step of a single rotation.
        let (left, right) = if holes.is_empty() || (walls_in_core > 4 * holes.len()) {
            (None, None)
        } else {
            let mid = median(&mut holes);
            // `seq` is sorted by s: the samples at or before the middle are a
            // prefix of it, those at or after it a suffix
            let left = &seq[..seq.partition_point(|x| x.0 <= mid)];
            let right = &seq[seq.partition_point(|x| x.0 < mid)..];
            (
                best_split(left, true, p.split_sigma_from_ties),
                best_split(right, false, p.split_sigma_from_ties),
            )
        };
        // a layer without edges: its wall returns bound the circle
        if p.wall_return_probes && left.is_none() && right.is_none() {
            probes.extend(
                seq.iter()
                    .filter(|x| x.1 == Class::Wall && (x.0 - s_center).abs() <= probe_half)
                    .map(|x| (x.0, z)),
            );
        }
        if (edge_lo..=edge_hi).contains(&(lo + k)) {
            edges.push(RowEdges {
                z,
                open: drop_is_hole,
                left,
                right,
            });
        }
    }
    // the beam's footprint at the wall: the edge lies somewhere within it
    let half_footprint = wall.half_footprint(p.beam_divergence_deg);
    let mut points = Vec::new();
    let mut rows_with_edges = 0;
    for e in &edges {
        let fraction = if e.open {
            p.footprint_sigma_fraction_open
        } else {
            p.footprint_sigma_fraction
        };
        let footprint = half_footprint * fraction;
        let mut any = false;
        for (s, sd) in [e.left, e.right].into_iter().flatten() {
            // with a surface behind, the gap holds the mixed pixels' zone
            // (their ranges between wall and hole are neither), whose width
            // is the beam's, not doubt about the edge; parted halfway to a
            // surface close behind, those ranges are wall or hole, and the
            // gap is the samples' own
            let sd = if e.open || split_at_mid.is_some() {
                sd
            } else {
                (sd * 12f64.sqrt() - p.behind_gap_mixed_fraction * half_footprint).max(0.0)
                    / 12f64.sqrt()
            };
            points.push(FitPoint {
                x: s,
                y: e.z,
                sx: sd.max(p.min_edge_sigma_mm).hypot(footprint),
                sy: p.layer_z_sigma_mm.hypot(footprint),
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
    let open_rows = edges
        .iter()
        .filter(|e| e.open && (e.left.is_some() || e.right.is_some()))
        .count();
    Ok(Edges {
        points,
        rows_with_edges,
        probes,
        open: 2 * open_rows >= rows_with_edges,
    })
}

#[cfg(test)]
mod tests {
    use super::super::grid::Near;
    use super::*;
    use Class::{Hole, Ignore, Wall as W};

    #[test]
    fn sorting_by_runs_is_sorting() {
        // rotations one after the other, ascending or descending, with equal
        // keys (told apart by their place), and data without runs
        let mut x: u64 = 7;
        let mut next = || {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 33) as f64 / (1u64 << 31) as f64
        };
        let cmp = |a: &(f64, u32), b: &(f64, u32)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        let mut buf = Vec::new();
        for case in 0..60 {
            let runs = 1 + case % 7;
            let per = [0, 1, 2, 13, 40][case % 5];
            let mut v: Vec<(f64, u32)> = Vec::new();
            for _ in 0..runs {
                let start = next() * 10.0;
                let mut s = start;
                for _ in 0..per {
                    // quantised: equal keys happen
                    s += (next() * 4.0).floor() * 0.25;
                    v.push((if case % 2 == 0 { s } else { -s }, 0));
                }
            }
            if case % 11 == 0 {
                v = (0..200).map(|_| ((next() * 8.0).floor(), 0)).collect();
            }
            for (k, e) in v.iter_mut().enumerate() {
                e.1 = k as u32;
            }
            let mut want = v.clone();
            want.sort_unstable_by(cmp);
            sort_runs(&mut v, cmp, &mut buf);
            assert_eq!(v, want, "case {case}");
        }
    }

    const WALL: super::super::wall::Wall = super::super::wall::Wall {
        foot_angle: 0.0,
        dist: 700.0,
        sigma: 2.0,
        var_angle: 0.0,
        var_dist: 0.0,
        inliers: 100,
    };

    fn component() -> Component {
        Component {
            cells: vec![],
            row_lo: 2,
            row_hi: 8,
            center_deg: 0.0,
            half_span_deg: 1.5,
        }
    }

    fn frame() -> Frame<'static> {
        Frame {
            wall: &WALL,
            c_theta: 0.0,
            half: 1.5f64.to_radians(),
            band: 8.0,
            jump: 12.0,
        }
    }

    /// Rows 0..=10, a sample every 0.25° over ±3°; inside the port's span
    /// (rows 3..=7, ±1.25°) the returns come from `behind` mm beyond the
    /// wall (a ±1.5 mm pattern of noise; `None`: no return), outside from
    /// the wall.
    fn scene(behind: Option<f64>) -> (Vec<Near>, Vec<f64>) {
        let mut near = Vec::new();
        let mut wall_range = Vec::new();
        for row in 0..=10 {
            for k in -12i32..=12 {
                let theta = (f64::from(k) * 0.25).to_radians();
                let rw = WALL.range_at(theta);
                let inside = (3..=7).contains(&row) && k.abs() <= 5;
                let noise = [-1.5, 0.0, 1.5][(k + 12) as usize % 3];
                let range = if inside {
                    behind.map(|b| rw + b + noise)
                } else {
                    Some(rw + noise)
                };
                near.push(Near {
                    theta,
                    sc: theta.sin_cos(),
                    range,
                    row,
                });
                wall_range.push(rw);
            }
        }
        (near, wall_range)
    }

    /// The scene's 11 layers, 2 mm apart from 100 mm.
    fn layers() -> Vec<(f64, Vec<usize>)> {
        (0..=10)
            .map(|r| (100.0 + 2.0 * r as f64, vec![r]))
            .collect()
    }

    #[test]
    fn layers_without_edges_give_their_wall_returns_as_probes() {
        let rows = layers();
        let (comp, f) = (component(), frame());
        let on = FitParams::default();
        assert!(on.wall_return_probes);
        let no_probes = FitParams {
            wall_return_probes: false,
            ..FitParams::default()
        };
        for behind in [None, Some(60.0)] {
            let (near, wr) = scene(behind);
            // off: no probes are gathered
            let off = edge_points(&near, &wr, &rows, &comp, &f, &no_probes).unwrap();
            assert!(off.probes.is_empty());
            let e = edge_points(&near, &wr, &rows, &comp, &f, &on).unwrap();
            // the probes add no edge
            assert_eq!(e.points, off.points);
            // edges in the port's rows 3..=7, probes from every other layer,
            // beyond the candidate's rows too (its rows 2..=8 and one either
            // side give the edges): the circle may reach past them
            assert_eq!(e.rows_with_edges, 5);
            let mut zs: Vec<f64> = e.probes.iter().map(|p| p.1).collect();
            zs.dedup();
            assert_eq!(zs, [100.0, 102.0, 104.0, 116.0, 118.0, 120.0], "{behind:?}");
            // every sample of those rows within twice the core is a probe
            let s_half = WALL.dist * (f.half + 1f64.to_radians()).tan();
            let per_row = near
                .iter()
                .filter(|n| n.row == 1 && WALL.s_of(n.theta).abs() <= 2.0 * s_half)
                .count();
            assert_eq!(e.probes.len(), 6 * per_row);
            // the hole read from missing returns, or from far ones
            assert_eq!(e.open, behind.is_none());
        }
    }

    #[test]
    fn a_surface_close_behind_moves_the_split_to_the_midpoint() {
        let (comp, frame) = (component(), frame());
        // 10 mm behind (5 sigma of the wall): halfway, 5 mm
        let (near, wr) = scene(Some(10.0));
        let t = close_behind_split(&near, &wr, &comp, &frame).unwrap();
        assert!((t - 5.0).abs() < 0.8, "{t}");
        // 60 mm behind, or nothing behind (no returns): the band and the jump
        let (near, wr) = scene(Some(60.0));
        assert_eq!(close_behind_split(&near, &wr, &comp, &frame), None);
        let (near, wr) = scene(None);
        assert_eq!(close_behind_split(&near, &wr, &comp, &frame), None);
    }

    #[test]
    fn the_split_is_midway_in_the_gap() {
        // wall at 0..4, hole from 5: the edge is at 4.5, sigma gap / sqrt 12
        let seq: Vec<(f64, Class)> =
            [(0.0, W), (2.0, W), (4.0, W), (5.0, Hole), (7.0, Hole)].into();
        let (s, sd) = best_split(&seq, true, false).unwrap();
        assert_eq!(s, 4.5);
        assert!((sd - 1.0 / 12f64.sqrt()).abs() < 1e-12);
        // the mirror: hole first, then wall
        let seq: Vec<(f64, Class)> = [(0.0, Hole), (1.0, Hole), (3.0, W), (4.0, W)].into();
        assert_eq!(best_split(&seq, false, false).unwrap().0, 2.0);
    }

    #[test]
    fn a_stray_sample_costs_one_and_ignored_ones_nothing() {
        // one stray hole sample inside the wall does not move the edge
        let seq: Vec<(f64, Class)> = [
            (0.0, W),
            (1.0, Hole),
            (2.0, W),
            (3.0, W),
            (3.5, Ignore),
            (4.0, Hole),
            (5.0, Hole),
        ]
        .into();
        assert_eq!(best_split(&seq, true, false).unwrap().0, 3.5);
        // all wall: no edge
        let seq: Vec<(f64, Class)> = [(0.0, W), (1.0, W)].into();
        assert_eq!(best_split(&seq, true, false), None);
    }

    #[test]
    fn tied_splits_widen_the_sigma() {
        // a mixed pixel read as hole at 2 and one read as wall at 3: the
        // splits after 1 and after 3 explain the samples equally (one wrong
        // each); the edge is placed in the later gap, and may lie anywhere
        // from 1 to 4
        let seq: Vec<(f64, Class)> = [
            (0.0, W),
            (1.0, W),
            (2.0, Hole),
            (3.0, W),
            (4.0, Hole),
            (5.0, Hole),
        ]
        .into();
        let (s, sd) = best_split(&seq, true, false).unwrap();
        assert_eq!(s, 3.5);
        assert!((sd - 1.0 / 12f64.sqrt()).abs() < 1e-12);
        let (s, sd) = best_split(&seq, true, true).unwrap();
        assert_eq!(s, 3.5);
        assert!((sd - 3.0 / 12f64.sqrt()).abs() < 1e-12, "{sd}");
        // one best split: the same either way
        let clean: Vec<(f64, Class)> =
            [(0.0, W), (2.0, W), (4.0, W), (5.0, Hole), (7.0, Hole)].into();
        assert_eq!(
            best_split(&clean, true, true),
            best_split(&clean, true, false)
        );
    }

    #[test]
    fn the_mixed_zone_is_taken_off_the_gap_with_a_surface_behind() {
        let rows = layers();
        let (comp, f) = (component(), frame());
        let with = |fraction: f64| FitParams {
            behind_gap_mixed_fraction: fraction,
            ..FitParams::default()
        };
        let h = WALL.half_footprint(FitParams::default().beam_divergence_deg);
        let footprint = h * FitParams::default().footprint_sigma_fraction;
        // a surface 60 mm behind: samples every 0.25 deg (3.05 mm at 700 mm),
        // so each edge's gap is one step; the mixed zone (0.7 of the half
        // footprint, 2.14 mm) comes off it
        let (near, wr) = scene(Some(60.0));
        let whole = edge_points(&near, &wr, &rows, &comp, &f, &with(0.0)).unwrap();
        let less = edge_points(&near, &wr, &rows, &comp, &f, &with(0.7)).unwrap();
        assert_eq!(whole.points.len(), less.points.len());
        assert!(!whole.points.is_empty());
        let step = WALL.dist * 0.25f64.to_radians();
        for (a, b) in whole.points.iter().zip(&less.points) {
            assert_eq!((a.x, a.y, a.sy), (b.x, b.y, b.sy));
            let split = |q: &FitPoint| (q.sx * q.sx - footprint * footprint).sqrt();
            assert!((split(a) - step / 12f64.sqrt()).abs() < 0.05, "{a:?}");
            let want = (step - 0.7 * h) / 12f64.sqrt();
            assert!((split(b) - want).abs() < 0.05, "{b:?} {want}");
        }
        // nothing behind: the gap is the samples' own, and stays whole
        let (near, wr) = scene(None);
        let a = edge_points(&near, &wr, &rows, &comp, &f, &with(0.0)).unwrap();
        let b = edge_points(&near, &wr, &rows, &comp, &f, &with(0.7)).unwrap();
        assert_eq!(a.points, b.points);
    }
}
