//! Stage 5, circle: the edges are fitted by a circle in wall coordinates
//! (Taubin start, Levenberg–Marquardt, optional radius prior, outlier
//! rejection), and the fit is checked: a circle, of the nominal radius,
//! inside the scanned heights, with edges on both sides.

use super::super::geom::{fit_circle, Circle, CircleFit, CircleFitConfig, FitPoint};
use super::super::{LocateConfig, NotFound};
use super::FitParams;

/// The probability that a wall return is seen at depth `d` inside the port
/// (mm; negative: outside its circle): a return from the wall needs a part
/// of the beam's footprint on the wall, and none is left once the footprint
/// lies wholly within the hole. `Phi((d0 - d) / soft)`.
#[derive(Debug, Clone, Copy)]
pub(super) struct WallReturn {
    /// the depth at which a wall return is as likely as not (mm)
    pub(super) d0: f64,
    /// the spread of that threshold (mm)
    pub(super) soft: f64,
}

impl WallReturn {
    /// The beam's footprint of half-width `half` (mm) at the wall.
    pub(super) fn for_footprint(half: f64, open: bool, p: &FitParams) -> WallReturn {
        let fraction = if open {
            p.probe_depth_fraction_open
        } else {
            p.probe_depth_fraction
        };
        WallReturn {
            d0: fraction * half,
            soft: (p.probe_softness_fraction * half).max(1e-3),
        }
    }
}

/// phi(z) / Phi(z), the inverse Mills ratio of a one-sided constraint, for
/// any z (its asymptote -z far below).
fn mills(z: f64) -> f64 {
    if z < -30.0 {
        return -z + 1.0 / -z;
    }
    let phi = (-0.5 * z * z).exp() / (2.0 * std::f64::consts::PI).sqrt();
    let cdf = 0.5 * libm::erfc(-z / std::f64::consts::SQRT_2);
    phi / cdf
}

/// The wall returns of the layers without edges (`probes`, (s, z), layer
/// by layer) are one-sided constraints on the circle: each saw wall, so
/// the circle does not hold the beam's footprint there (`WallReturn`).
/// Where the free fit says it would (a top or bottom layer that saw no
/// edge, the circle reaching into it), its Gaussian is multiplied by the
/// probability of that layer's deepest return and moment-matched
/// (assumed-density filtering: the depth linearised at the current mean,
/// the mean and covariance of the product along its gradient (nx, ny, 1)
/// from the inverse Mills ratio). One return per layer, the one deepest in
/// the circle: the threshold's error is shared by a layer's returns, so
/// their many probabilities are not independent evidence. A layer far
/// outside the circle changes nothing. Returns how many layers moved it.
pub(super) fn apply_probes(fit: &mut CircleFit, probes: &[(f64, f64)], model: WallReturn) -> usize {
    let mut m = [fit.circle.cx, fit.circle.cy, fit.circle.r];
    let mut cov = fit.cov;
    let depth = |m: &[f64; 3], p: &(f64, f64)| m[2] - (p.0 - m[0]).hypot(p.1 - m[1]);
    let deepest = |m: &[f64; 3], layer: &[(f64, f64)]| {
        layer
            .iter()
            .copied()
            .max_by(|a, b| depth(m, a).total_cmp(&depth(m, b)))
    };
    // the layers, the most violated first
    let mut layers: Vec<(f64, &[(f64, f64)])> = probes
        .chunk_by(|a, b| a.1 == b.1)
        .filter_map(|l| deepest(&m, l).map(|p| (depth(&m, &p), l)))
        .collect();
    layers.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut used = 0;
    for (_, layer) in layers {
        let Some((px, py)) = deepest(&m, layer) else {
            continue;
        };
        let (dx, dy) = (px - m[0], py - m[1]);
        let dist = dx.hypot(dy).max(1e-9);
        let j = [dx / dist, dy / dist, 1.0];
        // P j and j' P j
        let pj: [f64; 3] = std::array::from_fn(|a| (0..3).map(|b| cov[a][b] * j[b]).sum());
        let var_d = (0..3).map(|a| j[a] * pj[a]).sum::<f64>().max(0.0);
        let total = var_d + model.soft * model.soft;
        let z = (model.d0 - (m[2] - dist)) / total.sqrt();
        if z > 8.0 {
            continue;
        }
        let lam = mills(z);
        let shift = lam / total.sqrt();
        let shrink = (lam * (lam + z) / total).min(1.0 / var_d.max(1e-300));
        for a in 0..3 {
            m[a] -= pj[a] * shift;
        }
        for a in 0..3 {
            for b in 0..3 {
                cov[a][b] -= pj[a] * pj[b] * shrink;
            }
        }
        used += 1;
    }
    fit.circle = Circle {
        cx: m[0],
        cy: m[1],
        r: m[2],
    };
    fit.cov = cov;
    used
}

/// The port's circle, and the radius an unconstrained fit gives when a
/// radius prior was used.
pub(super) struct PortCircle {
    pub(super) fit: CircleFit,
    pub(super) unconstrained_r: Option<f64>,
}

pub(super) fn fit_port_circle(
    points: &[FitPoint],
    probes: &[(f64, f64)],
    wall_return: WallReturn,
    cfg: &LocateConfig,
    rows: &[(f64, Vec<usize>)],
) -> Result<PortCircle, NotFound> {
    let p = &cfg.fit;
    let prior = cfg
        .radius_mm
        .map(|r0| (r0, p.radius_prior_floor_mm + p.radius_prior_fraction * r0));
    let ccfg = CircleFitConfig {
        radius_prior: prior,
        ..Default::default()
    };
    let mut circle = fit_circle(points, &ccfg)
        .map_err(|e| NotFound::NotAPort(format!("the circle fit failed: {e:?}")))?;
    if p.wall_return_probes {
        apply_probes(&mut circle, probes, wall_return);
    }
    let unconstrained = if prior.is_some() {
        fit_circle(
            points,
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
    if c.r.is_nan() || c.r <= 1.0 || c.r > 2000.0 {
        return Err(NotFound::NotAPort(format!(
            "implausible radius {:.1} mm",
            c.r
        )));
    }
    // Outside the scanned heights, judged on the fitted circle: its bottom
    // (cy - r) and top (cy + r) must lie within the lowest and highest
    // layer. Which rows show hole samples does not decide it: at long range
    // a beam's footprint makes the rows next to the port look holed, or a
    // small port's top row empty.
    let (zmin, zmax) = (rows[0].0, rows[rows.len() - 1].0);
    if c.cy - c.r < zmin || c.cy + c.r > zmax {
        return Err(NotFound::OutsideScannedHeights);
    }
    // Every layer through the circle's middle sees the hole: a "circle"
    // through edges in a few scattered layers of a tall span is clutter (a
    // real room stacked as layers shows such).
    let inner: Vec<f64> = rows
        .iter()
        .map(|r| r.0)
        .filter(|z| (z - c.cy).abs() <= 0.7 * c.r)
        .collect();
    let with_edges = inner
        .iter()
        .filter(|&&z| points.iter().any(|q| (q.y - z).abs() < 1e-6))
        .count();
    if with_edges < 3.max(inner.len().div_ceil(2)) {
        return Err(NotFound::NotAPort(format!(
            "edges in only {with_edges} of the {} layers through its middle",
            inner.len()
        )));
    }
    let on_side = |left: bool| {
        circle
            .inlier
            .iter()
            .zip(points)
            .filter(|(u, q)| **u && if left { q.x < c.cx } else { q.x > c.cx })
            .count()
    };
    if on_side(true) < 3 || on_side(false) < 3 {
        return Err(NotFound::NotAPort("edges on one side only".into()));
    }
    Ok(PortCircle {
        fit: circle,
        unconstrained_r: unconstrained,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ring(cx: f64, cz: f64, r: f64, zs: &[f64]) -> Vec<FitPoint> {
        zs.iter()
            .filter(|z| (*z - cz).abs() < r)
            .flat_map(|&z| {
                let h = (r * r - (z - cz).powi(2)).sqrt();
                [cx - h, cx + h].map(|x| FitPoint {
                    x,
                    y: z,
                    sx: 0.1,
                    sy: 0.15,
                })
            })
            .collect()
    }

    fn rows(zs: &[f64]) -> Vec<(f64, Vec<usize>)> {
        zs.iter().enumerate().map(|(i, &z)| (z, vec![i])).collect()
    }

    fn fit_without_probes(
        points: &[FitPoint],
        cfg: &LocateConfig,
        zs: &[f64],
    ) -> Result<PortCircle, NotFound> {
        let model = WallReturn { d0: 0.0, soft: 1.0 };
        fit_port_circle(points, &[], model, cfg, &rows(zs))
    }

    #[test]
    fn the_mills_ratio() {
        // phi(z) / Phi(z) at known points, and its asymptote far below
        for (z, want) in [
            (0.0, 0.797_884_560_8),
            (2.0, 0.055_247_862),
            (-3.0, 3.283_099_4),
        ] {
            assert!((mills(z) - want).abs() < 1e-6 * want.max(1.0), "{z}");
        }
        let (a, b) = (mills(-29.999), mills(-30.001));
        assert!((a - b).abs() < 1e-2 && b > a, "{a} {b}");
        assert!(mills(40.0) < 1e-300 && mills(40.0) >= 0.0);
    }

    fn loose(cy: f64, sd_cy: f64) -> CircleFit {
        CircleFit {
            circle: Circle {
                cx: 0.0,
                cy,
                r: 15.0,
            },
            cov: [
                [0.04, 0.0, 0.0],
                [0.0, sd_cy * sd_cy, 0.0],
                [0.0, 0.0, 0.25],
            ],
            chi2: 10.0,
            dof: 10,
            inlier: vec![true; 12],
            rms: 0.2,
            iterations: 5,
            converged: true,
        }
    }

    #[test]
    fn the_wall_return_threshold_follows_what_is_behind() {
        let p = FitParams::default();
        // 800 mm: a half footprint of 3.49 mm
        let half = 800.0 * 0.25f64.to_radians().tan();
        let open = WallReturn::for_footprint(half, true, &p);
        let behind = WallReturn::for_footprint(half, false, &p);
        // a quarter of the footprint on the wall is a wall return with
        // nothing behind, three quarters with a surface behind
        assert!((open.d0 - 0.35 * half).abs() < 1e-12);
        assert!((behind.d0 + 0.35 * half).abs() < 1e-12);
        assert!((open.soft - 0.2 * half).abs() < 1e-12 && open.soft == behind.soft);
    }

    #[test]
    fn wall_returns_bound_the_circle() {
        let model = WallReturn { d0: 1.0, soft: 0.5 };
        // a layer at 187 mm saw only wall from s = -20 to 20; the true
        // circle (centre 170, radius 15) tops out at 185
        let top: Vec<(f64, f64)> = (-20..=20).map(|k| (f64::from(k), 187.0)).collect();
        // the free fit put the centre 4 mm too high, 2 mm loose: its top
        // reaches 3 mm into that layer, 2 mm beyond what a wall return allows
        let mut f = loose(174.0, 2.0);
        let n = apply_probes(&mut f, &top, model);
        assert!(n > 0);
        let c = f.circle;
        // pushed below the bound (top + r - d0 <= 188 - ...), and tighter
        assert!(c.cy + c.r < 187.0 + model.d0 + 0.3, "{c:?}");
        assert!(c.cy < 173.0, "{c:?}");
        assert!(f.cov[1][1] < 4.0 * 0.5, "{:?}", f.cov);
        // no lateral pull from a symmetric row
        assert!(c.cx.abs() < 1e-6, "{c:?}");
        // one return per layer counts, its deepest: the row's others add
        // nothing
        let mut one = loose(174.0, 2.0);
        assert_eq!(apply_probes(&mut one, &[(0.0, 187.0)], model), 1);
        assert_eq!(one, f);
        // a circle well below the layer: nothing changes
        let mut g = loose(165.0, 0.5);
        let before = g.clone();
        assert_eq!(apply_probes(&mut g, &top, model), 0);
        assert_eq!(g, before);
        // one layer on either side, the truth between: the height is held
        // from both sides and its variance falls below the free fit's
        let bottom: Vec<(f64, f64)> = (-20..=20).map(|k| (f64::from(k), 153.0)).collect();
        let both: Vec<(f64, f64)> = top.iter().chain(&bottom).copied().collect();
        let mut h = loose(170.0, 3.0);
        apply_probes(&mut h, &both, model);
        assert!((h.circle.cy - 170.0).abs() < 0.3, "{:?}", h.circle);
        assert!(h.cov[1][1] < 9.0 / 2.0, "{:?}", h.cov);
        // the covariance stays a covariance
        let m = nalgebra::Matrix3::from_fn(|i, j| h.cov[i][j]);
        assert!(m.symmetric_eigen().eigenvalues.min() > 0.0);
    }

    #[test]
    fn a_port_inside_the_heights_is_fitted() {
        let zs: Vec<f64> = (0..30).map(|k| 144.0 + 2.0 * k as f64).collect();
        let cfg = LocateConfig {
            radius_mm: Some(20.0),
            ..Default::default()
        };
        let f = fit_without_probes(&ring(3.0, 170.0, 20.0, &zs), &cfg, &zs).unwrap();
        let c = f.fit.circle;
        assert!(
            (c.cx - 3.0).abs() < 1e-6 && (c.cy - 170.0).abs() < 1e-6 && (c.r - 20.0).abs() < 1e-6
        );
        assert!((f.unconstrained_r.unwrap() - 20.0).abs() < 1e-6);
    }

    #[test]
    fn the_probes_apply_when_asked() {
        let zs: Vec<f64> = (0..30).map(|k| 144.0 + 2.0 * k as f64).collect();
        // edges in the middle layers only: the height is loosely held
        let mid: Vec<f64> = zs
            .iter()
            .copied()
            .filter(|z| (z - 170.0).abs() <= 8.0)
            .collect();
        let points: Vec<FitPoint> = ring(0.0, 170.0, 20.0, &mid)
            .into_iter()
            .map(|p| FitPoint { sx: 0.5, ..p })
            .collect();
        // a wall return 4 mm inside the circle's top
        let probes = [(0.0, 186.0)];
        let model = WallReturn { d0: 0.5, soft: 0.3 };
        let fit = |on: bool| {
            let cfg = LocateConfig {
                radius_mm: Some(20.0),
                fit: FitParams {
                    wall_return_probes: on,
                    ..FitParams::default()
                },
                ..Default::default()
            };
            fit_port_circle(&points, &probes, model, &cfg, &rows(&zs))
                .unwrap()
                .fit
        };
        let (off, on) = (fit(false), fit(true));
        assert!((off.circle.cy - 170.0).abs() < 1e-6, "{:?}", off.circle);
        assert!(on.circle.cy + on.circle.r < off.circle.cy + off.circle.r - 0.1);
        assert!(on.cov[1][1] < off.cov[1][1]);
    }

    #[test]
    fn the_checks_refuse() {
        let zs: Vec<f64> = (0..30).map(|k| 144.0 + 2.0 * k as f64).collect();
        let cfg = LocateConfig {
            radius_mm: Some(20.0),
            ..Default::default()
        };
        // the port reaches above the highest layer
        let e = fit_without_probes(&ring(0.0, 190.0, 20.0, &zs), &cfg, &zs).err();
        assert_eq!(e, Some(NotFound::OutsideScannedHeights));
        // a radius of 12 where 20 is expected
        let e = fit_without_probes(&ring(0.0, 172.0, 12.0, &zs), &cfg, &zs).err();
        assert!(matches!(e, Some(NotFound::NotAPort(_))), "{e:?}");
        // edges on one side only
        let half: Vec<FitPoint> = ring(0.0, 170.0, 20.0, &zs)
            .into_iter()
            .filter(|p| p.x > 0.0)
            .collect();
        assert!(fit_without_probes(&half, &LocateConfig::default(), &zs).is_err());
        // edges in 3 scattered layers of the 14 through the middle
        let sparse: Vec<FitPoint> = ring(0.0, 170.0, 20.0, &zs)
            .into_iter()
            .filter(|p| [160.0, 170.0, 180.0].contains(&p.y))
            .collect();
        let e = fit_without_probes(&sparse, &cfg, &zs).err();
        assert!(
            matches!(&e, Some(NotFound::NotAPort(m)) if m.contains("3 of the")),
            "{e:?}"
        );
    }
}
