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
//!
//! One module per stage: [`grid`] (1), [`candidates`] (2), [`wall`] (3),
//! [`edges`] (4), [`circle`] (5) and [`confidence`] (6); this module runs
//! them in order.

mod candidates;
mod circle;
mod confidence;
mod edges;
mod grid;
mod wall;

use super::geom::FitPoint;
use super::scan::{group_by_height, Scan};
use super::transform::corrected_yaw;
use super::transform::wrap180;
use super::{LocateConfig, LocateError, Location, NotFound};
use candidates::{components, merge_stacked, screen, Component, Reasons};
use grid::{build_grid, build_grid_within, gather, Grid, Intervals, Samples, Span};
use nalgebra::Vector3;
use wall::{fit_reference, fit_wall, Plane, Wall};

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
    /// Wall and reference fits grow along their plane up to this half-angle.
    pub wall_grow_deg: f64,
    /// Full cone angle of the scanner's beam (the A1's is about 0.5°):
    /// an edge is placed within the beam's footprint at that range, on the
    /// wall and in height, so its sigma grows with range.
    pub beam_divergence_deg: f64,
    /// The edge's placement error as a fraction of the half footprint
    /// (uniform over it would be 1/sqrt 3 = 0.58): 0.28 was chosen on the
    /// envelope's tuning seeds 1000..4000 (0.25-0.30 all keep every range
    /// band's ECE near 0.05 there; the asserted study's seeds never tuned it).
    pub footprint_sigma_fraction: f64,
    /// The same in a layer whose hole is read from missing returns (nothing
    /// behind the port). There a mixed pixel either drops (read as hole) or
    /// returns the wall's range, so the split also wanders over the mixed
    /// part of the footprint: the beam centre from 0.35 of the half
    /// footprint outside the circle to 0.35 inside (a return needs three
    /// quarters of the footprint on the wall to read pure wall, and one
    /// quarter to read anything), 0.7 wide, uniform: 0.2. hypot(0.28, 0.2)
    /// = 0.34. Measured on the tuning seeds 1000..4000 with the two terms
    /// below, those scenes' normalised squared errors are 1.01, 1.04, 0.97
    /// (they were 1.21, 1.04, 1.14 at 0.28).
    pub footprint_sigma_fraction_open: f64,
    /// A port wall that is a stretch of the reference plane takes the
    /// reference's wide fit instead of growing its own (the paper's rig:
    /// one plane, fitted once). `false` fits both, as before this was added
    /// (benches/engine.rs compares the two).
    pub share_reference_plane: bool,
    /// The wall returns of the layers without edges bound the circle
    /// (circle.rs, `apply_probes`), from every layer that shows none, beyond
    /// the candidate's rows too. On: at long range a small port's top and
    /// bottom layers show no edge, and their wall returns are all that holds
    /// its height (README, accuracy). Alone, with the edge sigmas of before,
    /// it made the answers at confidence 0.90-0.95 overconfident; with the
    /// edge sigmas by background (`footprint_sigma_fraction_open`,
    /// `split_sigma_from_ties`, `behind_gap_mixed_fraction`) they are not.
    pub wall_return_probes: bool,
    /// A wall return in a layer without edges bounds the circle (circle.rs,
    /// `WallReturn`): the depth of the beam's centre inside the circle at
    /// which such a return is as likely as not, as a fraction of the half
    /// footprint. With a surface behind the port a mixed pixel returns a
    /// range between the two and is not read as wall: a wall return needs
    /// about three quarters of the footprint on the wall, its centre 0.35 of
    /// the half footprint outside the circle (-0.35).
    pub probe_depth_fraction: f64,
    /// The same where the hole is read from missing returns (nothing
    /// behind): a mixed pixel that returns reads the wall's range, so a
    /// quarter of the footprint on the wall is enough (+0.35).
    pub probe_depth_fraction_open: f64,
    /// That threshold's spread, as a fraction of the half footprint: the
    /// A1's angle jitter (0.05°) is 0.2 of its half cone (0.25°).
    pub probe_softness_fraction: f64,
    /// An edge's split sigma spans every split that explains the layer's
    /// samples as well (ties), not only the gap at the one chosen. With
    /// nothing behind the port the mixed pixels read wall or hole at random
    /// (dropped or not), and several splits tie; the gap at the middle one
    /// alone understated where the edge may be. `false`: the gap alone, as
    /// before this was added.
    pub split_sigma_from_ties: bool,
    /// With a surface behind the port, the gap between an edge's last wall
    /// sample and its first hole sample holds the mixed pixels (dropped, or
    /// a range between the two), whose zone is the beam's own: 0.7 of the
    /// half footprint wide (see `footprint_sigma_fraction_open`), centred on
    /// the edge. That part of the gap is not doubt about where the edge is,
    /// and is taken off before the gap's sigma (gap / sqrt 12). Not where
    /// wall and hole are parted halfway to a surface close behind
    /// (edges.rs, `close_behind_split`): there the ranges between are wall
    /// or hole, and the gap is the samples' own. 0: the whole gap, as before
    /// this was added, when those scenes were underconfident (normalised
    /// squared errors 0.71, 1.02, 0.78 on the tuning seeds; with 0.7 and the
    /// other terms of 2026-12-20, 0.95, 1.02, 0.88).
    pub behind_gap_mixed_fraction: f64,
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
            wall_grow_deg: 50.0,
            beam_divergence_deg: 0.5,
            footprint_sigma_fraction: 0.28,
            footprint_sigma_fraction_open: 0.34,
            share_reference_plane: true,
            wall_return_probes: true,
            probe_depth_fraction: -0.35,
            probe_depth_fraction_open: 0.35,
            probe_softness_fraction: 0.2,
            split_sigma_from_ties: true,
            behind_gap_mixed_fraction: 0.7,
        }
    }
}

/// What the fit found for one candidate, before the world transform.
struct Found {
    wall: Wall,
    yaw_deg: f64,
    /// The variance of the yaw measured from a reference; `None`: nominal.
    yaw_var_rad2: Option<f64>,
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
    reference: Option<&(Wall, f64, f64, Plane)>,
) -> Result<Found, NotFound> {
    let p = &cfg.fit;
    let (scan, rows) = (sm.scan, sm.rows);
    let ext = (2.5 * comp.half_span_deg).max(comp.half_span_deg + 8.0);
    let all_rows = (0, rows.len() - 1);
    let near = gather(sm, all_rows, comp.center_deg, ext);
    let shared = reference.filter(|_| p.share_reference_plane).map(|r| &r.3);
    let first = fit_wall(sm, grid, comp.center_deg, ext, p.wall_grow_deg, shared)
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
    let sign = scan.sensor.direction.sign();
    let c_theta = (sign * comp.center_deg).to_radians();
    let half = comp.half_span_deg.to_radians();
    // the wall's range along each sample's beam, computed once (NaN: no return)
    let trace = wall.trace();
    let wall_range: Vec<f64> = near
        .iter()
        .map(|s| s.range.map_or(f64::NAN, |_| trace.range_at(s.sc)))
        .collect();
    if !wall::framed_on_both_sides(&near, &wall_range, c_theta, half, band) {
        return Err(NotFound::NotAPort(
            "the hole is not framed by wall on both sides".into(),
        ));
    }

    // Yaw: from the reference plane when given.
    let (yaw_deg, yaw_var, ref_beta, ref_sigma) = match reference {
        Some(&(rw, beta, ideal, _)) => {
            let yaw = corrected_yaw(scan.sensor.direction, scan.sensor.yaw_deg, beta, ideal);
            (
                yaw,
                Some(rw.var_angle),
                Some(beta),
                Some(rw.var_angle.sqrt().to_degrees()),
            )
        }
        // the yaw prior enters with the pose (src/engine/pose.rs)
        None => (scan.sensor.yaw_deg, None, None, None),
    };

    // Edges per layer, then the circle through them.
    let frame = edges::Frame {
        wall: &wall,
        c_theta,
        half,
        band,
        jump,
    };
    let edges::Edges {
        points,
        rows_with_edges,
        probes,
        open,
    } = edges::edge_points(&near, &wall_range, rows, comp, &frame, p)?;
    let half_footprint = wall.half_footprint(p.beam_divergence_deg);
    let wall_return = circle::WallReturn::for_footprint(half_footprint, open, p);
    let fitted = circle::fit_port_circle(&points, &probes, wall_return, cfg, rows)?;
    let (circle, unconstrained) = (fitted.fit, fitted.unconstrained_r);
    let c = circle.circle;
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
    // The reference plane may lie outside the port window: its fit looks at
    // a grid of all samples, needed only around the reference window.
    let full_grid = match (&cfg.reference, cfg.window_deg) {
        (Some(r), Some(_)) => {
            let (lo, hi) = r.window_deg;
            let reach = ((hi - lo) / 2.0).max(p.wall_grow_deg) + 3.0;
            let center = (lo + hi) / 2.0;
            let span = Span::Around(Intervals::new(center, reach));
            let g = build_grid(scan, &rows, &sm.index, span, p.hole_jump_mm);
            Some((g, center, reach))
        }
        _ => None,
    };
    // The reference plane is fitted on the reference's grid first: the port
    // window's grid is then built in its storage where it holds the window
    // (the paper's rig), taking its cells from there.
    let reference = match (&cfg.reference, &full_grid) {
        (Some(r), Some((full, _, _))) => {
            Some((r, fit_reference(&mut sm, r, full, p.wall_grow_deg)?))
        }
        _ => None,
    };
    let within = full_grid.and_then(|(g, center, reach)| {
        let (lo, hi) = cfg.window_deg?;
        let (a, b) = (wrap180(lo - center), wrap180(hi - center));
        (a.abs() <= reach && b.abs() <= reach && a <= b).then_some(g)
    });
    let grid = build_grid_within(scan, &rows, &sm.index, window_span, p.hole_jump_mm, within);
    // without a window the port's grid is the reference's
    let reference = match (&cfg.reference, reference) {
        (_, Some(fitted)) => Some(fitted),
        (Some(r), None) => Some((r, fit_reference(&mut sm, r, &grid, p.wall_grow_deg)?)),
        (None, None) => None,
    };
    let reference = reference.map(|(r, (w, beta, plane))| (w, beta, r.ideal_deg, plane));
    let mut reason = Reasons::default();
    let comps = merge_stacked(components(&grid), 2);
    let cands = screen(comps, &grid, &rows, cfg, &mut reason);
    let n_cands = cands.len();
    let mut found: Vec<Found> = Vec::new();
    for c in &cands {
        match analyse(&mut sm, &grid, &c.comp, cfg, reference.as_ref()) {
            Ok(f) => found.push(f),
            Err(r) => reason.note(r),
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
        return Err(LocateError::PortNotFound(reason.into_reason()));
    };
    let r = confidence::to_location(scan, cfg, f, &rows, n_cands);
    Ok(r)
}
