//! Stage 2, candidates: hole cells form connected components; a candidate
//! port is one inside the port window, of a width that matches its height
//! and, given a nominal radius, of a height that fits it.

use super::super::transform::wrap180;
use super::super::{LocateConfig, NotFound};
use super::grid::{bin_of, Grid, BINS};
use super::FitParams;

/// A connected set of hole cells.
#[derive(Debug, Clone)]
pub(super) struct Component {
    pub(super) cells: Vec<(usize, usize)>,
    pub(super) row_lo: usize,
    pub(super) row_hi: usize,
    /// centre bin and half-span in degrees, measured around the centre
    pub(super) center_deg: f64,
    pub(super) half_span_deg: f64,
}

impl Component {
    fn from_cells(cells: Vec<(usize, usize)>) -> Component {
        let row_lo = cells.iter().map(|c| c.0).min().unwrap_or(0);
        let row_hi = cells.iter().map(|c| c.0).max().unwrap_or(0);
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
        Component {
            cells,
            row_lo,
            row_hi,
            center_deg: center,
            half_span_deg: half,
        }
    }
}

/// Components stacked over the same bins with at most `max_gap` rows
/// between them are one hole: at long range a port spans two or three bins,
/// and a row whose samples straddle its edge breaks it into strips.
pub(super) fn merge_stacked(mut comps: Vec<Component>, max_gap: usize) -> Vec<Component> {
    loop {
        let mut merged = false;
        'pairs: for i in 0..comps.len() {
            for j in i + 1..comps.len() {
                let (a, b) = (&comps[i], &comps[j]);
                let overlap = wrap180(a.center_deg - b.center_deg).abs()
                    < a.half_span_deg.min(b.half_span_deg);
                let gap_ok =
                    b.row_lo <= a.row_hi + max_gap + 1 && a.row_lo <= b.row_hi + max_gap + 1;
                if overlap && gap_ok {
                    let b = comps.swap_remove(j);
                    let mut cells = std::mem::take(&mut comps[i].cells);
                    cells.extend(b.cells);
                    comps[i] = Component::from_cells(cells);
                    merged = true;
                    break 'pairs;
                }
            }
        }
        if !merged {
            return comps;
        }
    }
}

pub(super) fn components(g: &Grid) -> Vec<Component> {
    let mut seen = vec![false; g.rows * BINS];
    let mut out = Vec::new();
    // hole cells lie only in the active bins (`Grid::find_near`)
    for r in 0..g.rows {
        for &b in &g.active {
            if seen[g.idx(r, b)] || !g.hole[g.idx(r, b)] {
                continue;
            }
            let mut stack = vec![(r, b)];
            seen[g.idx(r, b)] = true;
            let mut cells = Vec::new();
            while let Some((cr, cb)) = stack.pop() {
                cells.push((cr, cb));
                let nb = [
                    Some(((cb + 1) % BINS, cr)),
                    Some(((cb + BINS - 1) % BINS, cr)),
                    (cr > 0).then(|| (cb, cr - 1)),
                    (cr + 1 < g.rows).then(|| (cb, cr + 1)),
                ];
                for (nb_b, nb_r) in nb.into_iter().flatten() {
                    let i = g.idx(nb_r, nb_b);
                    if !seen[i] && g.hole[i] {
                        seen[i] = true;
                        stack.push((nb_r, nb_b));
                    }
                }
            }
            out.push(Component::from_cells(cells));
        }
    }
    out
}

pub(super) struct Candidate {
    pub(super) comp: Component,
}

/// The most telling reason a locate found no port, kept while candidates
/// are screened and analysed: outside heights or window > not a port > none.
#[derive(Debug, Default)]
pub(super) struct Reasons(Option<NotFound>);

impl Reasons {
    pub(super) fn note(&mut self, r: NotFound) {
        let rank = |r: &NotFound| match r {
            NotFound::OutsideScannedHeights | NotFound::OutsideWindow => 3,
            NotFound::NotAPort(_) => 2,
            _ => 1,
        };
        if self.0.as_ref().is_none_or(|old| rank(&r) > rank(old)) {
            self.0 = Some(r);
        }
    }

    pub(super) fn into_reason(self) -> NotFound {
        self.0.unwrap_or(NotFound::NoCandidate)
    }
}

/// The components that may be a port; why the others are not is noted.
pub(super) fn screen(
    comps: Vec<Component>,
    grid: &Grid,
    rows: &[(f64, Vec<usize>)],
    cfg: &LocateConfig,
    reason: &mut Reasons,
) -> Vec<Candidate> {
    let p: &FitParams = &cfg.fit;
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
        // A component reaching the lowest or the highest layer is analysed
        // all the same: whether the port lies outside the scanned heights is
        // judged on its fitted circle (circle.rs), not on hole cells. One
        // reaching both has no wall seen above or below it: a slot, a gap
        // (a doorway in a real room stacked as layers), never a port.
        if comp.row_lo == 0 && comp.row_hi + 1 == rows.len() {
            reason.note(NotFound::OutsideScannedHeights);
            continue;
        }
        if let Some((lo, hi)) = cfg.window_deg {
            let a = comp.center_deg - comp.half_span_deg;
            let b = comp.center_deg + comp.half_span_deg;
            if a <= lo + 1.0 || b >= hi - 1.0 {
                reason.note(NotFound::OutsideWindow);
                continue;
            }
        }
        // roundish: its width in mm against its height
        let wall_r = grid.wall[bin_of(comp.center_deg)];
        let width = 2.0 * comp.half_span_deg.to_radians() * wall_r;
        let height = n_rows as f64 * dz;
        if !(width.is_finite() && width > 0.3 * height && width < 3.0 * height + 6.0) {
            reason.note(NotFound::NotAPort(format!(
                "its width {width:.0} mm does not match its height {height:.0} mm"
            )));
            continue;
        }
        if let Some(r0) = cfg.radius_mm {
            if height > 2.0 * r0 * 1.6 + 2.0 * dz || height + 2.0 * dz < 2.0 * r0 * 0.5 {
                reason.note(NotFound::NotAPort(format!(
                    "its height {height:.0} mm does not fit radius {r0} mm"
                )));
                continue;
            }
        }
        cands.push(Candidate { comp });
    }
    cands
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grid with a wall at 300 mm in every bin and hole cells where `hole`.
    fn grid(rows: usize, hole: impl Fn(usize, usize) -> bool) -> Grid {
        let mut g = Grid::new(rows);
        g.wall = vec![300.0; BINS];
        for r in 0..rows {
            for b in 0..BINS {
                let i = g.idx(r, b);
                g.total[i] = 2;
                g.holey[i] = if hole(r, b) { 2 } else { 0 };
            }
        }
        g.find_active();
        g.find_near();
        g
    }

    #[test]
    fn components_are_connected_and_wrap_around_0() {
        let g = grid(12, |r, b| (3..=8).contains(&r) && (b >= 358 || b <= 2));
        let c = components(&g);
        assert_eq!(c.len(), 1);
        assert_eq!((c[0].row_lo, c[0].row_hi, c[0].cells.len()), (3, 8, 6 * 5));
        assert!(
            c[0].center_deg < 0.6 || c[0].center_deg > 359.4,
            "{}",
            c[0].center_deg
        );
        assert!((c[0].half_span_deg - 2.5).abs() < 1e-6);
        // two separate holes are two components
        let g = grid(12, |r, b| (3..=8).contains(&r) && (b == 100 || b == 200));
        assert_eq!(components(&g).len(), 2);
    }

    #[test]
    fn strips_of_one_port_are_merged() {
        // rows 3-4 and 7-9 over bins 10-12, a gap of two rows: one hole
        let g = grid(12, |r, b| {
            ((3..=4).contains(&r) || (7..=9).contains(&r)) && (10..=12).contains(&b)
        });
        assert_eq!(components(&g).len(), 2);
        let m = merge_stacked(components(&g), 2);
        assert_eq!(m.len(), 1);
        assert_eq!((m[0].row_lo, m[0].row_hi, m[0].cells.len()), (3, 9, 15));
        // a gap of three rows, or other bins, is another hole
        assert_eq!(merge_stacked(components(&g), 1).len(), 2);
        let g = grid(12, |r, b| {
            (r <= 3 && (10..=12).contains(&b)) || (r >= 6 && (20..=22).contains(&b))
        });
        assert_eq!(merge_stacked(components(&g), 2).len(), 2);
    }

    #[test]
    fn screening_keeps_a_port_and_says_why_not() {
        let rows: Vec<(f64, Vec<usize>)> = (0..30).map(|k| (k as f64 * 2.0, vec![k])).collect();
        // a 20 mm port at 300 mm: ±3.8°, 20 rows of 2 mm
        let g = grid(30, |r, b| (5..=24).contains(&r) && (176..=183).contains(&b));
        let cfg = LocateConfig {
            radius_mm: Some(20.0),
            ..Default::default()
        };
        let mut why = Reasons::default();
        assert_eq!(screen(components(&g), &g, &rows, &cfg, &mut why).len(), 1);
        // touching the lowest layer: still a candidate (its circle decides)
        let g = grid(30, |r, b| r <= 19 && (176..=183).contains(&b));
        let mut why = Reasons::default();
        assert_eq!(screen(components(&g), &g, &rows, &cfg, &mut why).len(), 1);
        // through every layer: no wall above or below, a slot
        let g = grid(12, |_, b| (176..=183).contains(&b));
        let mut why = Reasons::default();
        assert!(screen(components(&g), &g, &rows[..12], &cfg, &mut why).is_empty());
        assert_eq!(why.into_reason(), NotFound::OutsideScannedHeights);
        // a slot much wider than high is no port
        let g = grid(30, |r, b| {
            (10..=13).contains(&r) && (150..=210).contains(&b)
        });
        let mut why = Reasons::default();
        assert!(screen(components(&g), &g, &rows, &cfg, &mut why).is_empty());
        assert!(matches!(why.into_reason(), NotFound::NotAPort(_)));
    }

    #[test]
    fn the_most_telling_reason_is_kept() {
        let mut r = Reasons::default();
        assert_eq!(Reasons::default().into_reason(), NotFound::NoCandidate);
        r.note(NotFound::NotAPort("a".into()));
        r.note(NotFound::NoEdges);
        r.note(NotFound::NotAPort("b".into()));
        assert_eq!(r.into_reason(), NotFound::NotAPort("a".into()));
        let mut r = Reasons::default();
        r.note(NotFound::NotAPort("a".into()));
        r.note(NotFound::OutsideWindow);
        assert_eq!(r.into_reason(), NotFound::OutsideWindow);
    }
}
