//! Stage 3, wall and reference planes: robust line fits to the samples
//! around a candidate (the port, what is behind it and stray returns are
//! outliers), grown along the plane; the reference plane's fit gives the yaw.

use super::super::geom::{robust_line, robust_line_from, LineFit, RobustLineConfig};
use super::super::transform::wrap180;
use super::super::{LocateError, Reference};
use super::grid::{sample_bin, sin_cos_deg, valid, Grid, Intervals, Near, Samples, BINS};

/// The wall as seen from the sensor: the foot direction `u` (unit), distance `dist`.
#[derive(Debug, Clone, Copy)]
pub(super) struct Wall {
    pub(super) foot_angle: f64,
    pub(super) dist: f64,
    pub(super) sigma: f64,
    pub(super) var_angle: f64,
    pub(super) var_dist: f64,
    pub(super) inliers: usize,
}

impl Wall {
    pub(super) fn from_fit(f: &LineFit) -> Wall {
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
    /// The half-width of the beam's footprint on the wall (mm), for a full
    /// cone angle `divergence_deg`.
    pub(super) fn half_footprint(&self, divergence_deg: f64) -> f64 {
        self.dist * (divergence_deg.to_radians() / 2.0).tan()
    }
    /// Coordinate along the wall (ccw positive) of the beam at sensor angle `theta`.
    #[inline]
    pub(super) fn s_of(&self, theta: f64) -> f64 {
        self.dist * (theta - self.foot_angle).tan()
    }
    #[inline]
    pub(super) fn range_at(&self, theta: f64) -> f64 {
        self.dist / (theta - self.foot_angle).cos()
    }
    /// `s_of` and `range_at` from a beam's (sin, cos) (the samples' come
    /// from a table): no tangent or cosine per sample.
    pub(super) fn trace(&self) -> Trace {
        let (sf, cf) = self.foot_angle.sin_cos();
        Trace {
            dist: self.dist,
            sf,
            cf,
        }
    }
}

/// The wall's trace for beams given by their (sin, cos).
#[derive(Debug, Clone, Copy)]
pub(super) struct Trace {
    dist: f64,
    sf: f64,
    cf: f64,
}

impl Trace {
    /// (sin, cos) of the beam's angle from the foot of the perpendicular
    #[inline]
    fn off(&self, (s, c): (f64, f64)) -> (f64, f64) {
        (s * self.cf - c * self.sf, c * self.cf + s * self.sf)
    }
    /// [`Wall::s_of`] of the beam
    #[inline]
    pub(super) fn s_of(&self, sc: (f64, f64)) -> f64 {
        let (s, c) = self.off(sc);
        self.dist * s / c
    }
    /// [`Wall::range_at`] of the beam
    #[inline]
    pub(super) fn range_at(&self, sc: (f64, f64)) -> f64 {
        self.dist / self.off(sc).1
    }
}

/// Sensor-frame points of the valid samples near an angle, leaving out
/// hole cells and their neighbours (edge pixels bias a wall fit).
pub(super) fn wall_points(
    sm: &mut Samples,
    grid: &Grid,
    center_deg: f64,
    half_deg: f64,
) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    wall_points_with(sm, grid, center_deg, half_deg, &mut out, |_| (), |_| ());
    out
}

/// [`wall_points`] at `half_deg`, and in the same pass those within
/// `narrow_deg` of the centre: the points of the narrower window, in the
/// order its own pass would give them.
pub(super) fn wall_points_nested(
    sm: &mut Samples,
    grid: &Grid,
    center_deg: f64,
    narrow_deg: f64,
    half_deg: f64,
) -> (Vec<(f64, f64)>, Vec<(f64, f64)>) {
    let (mut wide, mut narrow) = (Vec::new(), Vec::new());
    let keep = std::cell::Cell::new(false);
    wall_points_with(
        sm,
        grid,
        center_deg,
        half_deg,
        &mut wide,
        |a| {
            keep.set(wrap180(a - center_deg).abs() <= narrow_deg);
        },
        |p| {
            if keep.get() {
                narrow.push(p)
            }
        },
    );
    (narrow, wide)
}

/// The pass of [`wall_points`]: each kept point is pushed onto `out` and
/// handed to `also`, after `pre` has seen its angle.
fn wall_points_with(
    sm: &mut Samples,
    grid: &Grid,
    center_deg: f64,
    half_deg: f64,
    out: &mut Vec<(f64, f64)>,
    mut pre: impl FnMut(f64),
    mut also: impl FnMut((f64, f64)),
) {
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
    out.reserve(cap);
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
                            pre(a);
                            let (s, c) = sin_cos_deg(sign, a);
                            out.push((d * c, d * s));
                            also((d * c, d * s));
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
                        pre(a);
                        let (s, c) = sin_cos_deg(sign, a);
                        let d = dist[i];
                        out.push((d * c, d * s));
                        also((d * c, d * s));
                    }
                }
            }
        }
    }
}

/// A plane already fitted wide (the reference's): its fit, and the angles
/// its trace covers (`center_deg ± reach_deg`).
#[derive(Debug, Clone)]
pub(super) struct Plane {
    pub(super) fit: LineFit,
    pub(super) center_deg: f64,
    pub(super) reach_deg: f64,
}

impl Plane {
    /// Is `narrow` (a fit around an angle inside the trace) a stretch of
    /// this plane: its normal and offset within 3 sigma of both fits'?
    pub(super) fn holds(&self, narrow: &LineFit, at_deg: f64) -> bool {
        let (a, b) = (self.fit.line, narrow.line);
        let flip = if a.nx * b.nx + a.ny * b.ny < 0.0 {
            -1.0
        } else {
            1.0
        };
        let dang = (a.nx * b.ny - a.ny * b.nx).abs();
        let dc = (a.c - flip * b.c).abs();
        wrap180(at_deg - self.center_deg).abs() <= self.reach_deg
            && dang <= 3.0 * (self.fit.var_angle + narrow.var_angle).sqrt()
            && dc <= 3.0 * (self.fit.var_c + narrow.var_c).sqrt()
    }
}

/// Robust wall fit in a window, then grown along the same plane up to
/// `grow_deg` either side: the longer the trace, the better its direction.
/// When the window's fit is a stretch of a plane already fitted wide
/// (`shared`: on the paper's rig the port's wall is the reference plane),
/// that fit is the wall: growing again would fit the same plane from
/// nearly the same samples.
pub(super) fn fit_wall(
    sm: &mut Samples,
    grid: &Grid,
    center_deg: f64,
    half_deg: f64,
    grow_deg: f64,
    shared: Option<&Plane>,
) -> Option<LineFit> {
    let cfg = RobustLineConfig::default();
    // Without a shared plane the wide window's points are needed too: one
    // pass gives both.
    let (pts, mut wide) = if shared.is_none() && grow_deg > half_deg {
        let (narrow, wide) = wall_points_nested(sm, grid, center_deg, half_deg, grow_deg);
        (narrow, Some(wide))
    } else {
        (wall_points(sm, grid, center_deg, half_deg), None)
    };
    // The common case first: the window's samples, iterated from the shared
    // plane (a few passes, no search for a start), mostly lie on it.
    if let Some(plane) = shared.filter(|_| grow_deg > half_deg) {
        let on_plane = robust_line_from(&pts, plane.fit.line, plane.fit.sigma, &cfg);
        if on_plane.is_some_and(|f| 10 * f.inliers >= 7 * pts.len() && plane.holds(&f, center_deg))
        {
            return Some(plane.fit.clone());
        }
    }
    let first = robust_line(&pts, &cfg)?;
    if grow_deg <= half_deg {
        return Some(first);
    }
    if let Some(plane) = shared.filter(|p| p.holds(&first, center_deg)) {
        return Some(plane.fit.clone());
    }
    let band = (4.0 * first.sigma).max(4.0);
    let mut wide = wide
        .take()
        .unwrap_or_else(|| wall_points(sm, grid, center_deg, grow_deg));
    wide.retain(|&(x, y)| first.line.signed_distance(x, y).abs() <= band);
    robust_line_from(&wide, first.line, first.sigma, &cfg).or(Some(first))
}

/// Fits the reference plane in its window: returns the wall and the scan
/// angle beta at which its foot is seen.
pub(super) fn fit_reference(
    sm: &mut Samples,
    r: &Reference,
    grid: &Grid,
    grow_deg: f64,
) -> Result<(Wall, f64, Plane), LocateError> {
    let scan = sm.scan;
    let (lo, hi) = r.window_deg;
    let center = (lo + hi) / 2.0;
    let half = (hi - lo) / 2.0;
    let fit = fit_wall(sm, grid, center, half, grow_deg, None).ok_or_else(|| {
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
    let plane = Plane {
        fit,
        center_deg: center,
        reach_deg: grow_deg.max(half),
    };
    Ok((wall, beta, plane))
}

/// Is the hole framed by wall on both sides: at least 20 wall samples
/// (within `band` of the wall) left of the span `c_theta ± half`, and 20 right?
pub(super) fn framed_on_both_sides(
    near: &[Near],
    wall_range: &[f64],
    c_theta: f64,
    half: f64,
    band: f64,
) -> bool {
    let (mut left_n, mut right_n) = (0, 0);
    for (s, &rw) in near.iter().zip(wall_range) {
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
    left_n >= 20 && right_n >= 20
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wall_coordinates() {
        // the wall y = -300 seen from the origin: foot at -90°
        let w = Wall {
            foot_angle: -std::f64::consts::FRAC_PI_2,
            dist: 300.0,
            sigma: 0.5,
            var_angle: 0.0,
            var_dist: 0.0,
            inliers: 100,
        };
        let theta = -std::f64::consts::FRAC_PI_2 + (30f64 / 300.0).atan();
        assert!((w.s_of(theta) - 30.0).abs() < 1e-9);
        assert!((w.range_at(theta) - 300f64.hypot(30.0)).abs() < 1e-9);
        // the same from the beam's (sin, cos)
        let t = w.trace();
        assert!((t.s_of(theta.sin_cos()) - 30.0).abs() < 1e-9);
        assert!((t.range_at(theta.sin_cos()) - 300f64.hypot(30.0)).abs() < 1e-9);
        let from_fit = Wall::from_fit(&LineFit {
            line: super::super::super::geom::Line {
                nx: 0.0,
                ny: 1.0,
                c: -300.0,
            },
            sigma: 0.5,
            var_angle: 1e-6,
            var_c: 0.01,
            cov_angle_c: 0.0,
            inliers: 10,
            iterations: 3,
            converged: true,
        });
        assert!((from_fit.dist - 300.0).abs() < 1e-12);
        assert!((from_fit.foot_angle + std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn a_stretch_of_a_plane_is_held_by_it() {
        use super::super::super::geom::Line;
        let fit = |nx: f64, ny: f64, c: f64, var_c: f64| LineFit {
            line: Line { nx, ny, c },
            sigma: 1.0,
            var_angle: 1e-8,
            var_c,
            cov_angle_c: 0.0,
            inliers: 100,
            iterations: 3,
            converged: true,
        };
        let plane = Plane {
            fit: fit(0.0, 1.0, -300.0, 1e-4),
            center_deg: 180.0,
            reach_deg: 50.0,
        };
        // the same plane, either orientation of its normal
        assert!(plane.holds(&fit(0.0, 1.0, -300.02, 1e-3), 182.0));
        assert!(plane.holds(&fit(0.0, -1.0, 300.02, 1e-3), 182.0));
        // 2 mm nearer, or tilted by 0.01 rad, or outside the trace: another
        let t = 0.01f64;
        assert!(!plane.holds(&fit(0.0, 1.0, -298.0, 1e-3), 182.0));
        assert!(!plane.holds(&fit(t.sin(), t.cos(), -300.0, 1e-3), 182.0));
        assert!(!plane.holds(&fit(0.0, 1.0, -300.0, 1e-3), 240.0));
    }

    #[test]
    fn framing_needs_wall_on_both_sides() {
        let sample = |deg: f64, range: Option<f64>| Near {
            theta: deg.to_radians(),
            sc: deg.to_radians().sin_cos(),
            range,
            row: 0,
        };
        let mut near: Vec<Near> = (0..40)
            .map(|k| sample(-10.0 + k as f64 * 0.1, Some(300.0)))
            .collect();
        let right: Vec<Near> = (0..40)
            .map(|k| sample(6.0 + k as f64 * 0.1, Some(300.0)))
            .collect();
        let ranges = vec![300.0; 80];
        assert!(!framed_on_both_sides(
            &near,
            &ranges[..40],
            0.0,
            5f64.to_radians(),
            4.0
        ));
        near.extend(right);
        assert!(framed_on_both_sides(
            &near,
            &ranges,
            0.0,
            5f64.to_radians(),
            4.0
        ));
        // the right side's returns far behind the wall are not wall
        let far: Vec<f64> = (0..80)
            .map(|k| if k < 40 { 300.0 } else { 360.0 })
            .collect();
        assert!(!framed_on_both_sides(
            &near,
            &far,
            0.0,
            5f64.to_radians(),
            4.0
        ));
    }
}
