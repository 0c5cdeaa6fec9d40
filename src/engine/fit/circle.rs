//! Stage 5, circle: the edges are fitted by a circle in wall coordinates
//! (Taubin start, Levenberg–Marquardt, optional radius prior, outlier
//! rejection), and the fit is checked: a circle, of the nominal radius,
//! inside the scanned heights, with edges on both sides.

use super::super::geom::{fit_circle, CircleFit, CircleFitConfig, FitPoint};
use super::super::{LocateConfig, NotFound};

/// The port's circle, and the radius an unconstrained fit gives when a
/// radius prior was used.
pub(super) struct PortCircle {
    pub(super) fit: CircleFit,
    pub(super) unconstrained_r: Option<f64>,
}

pub(super) fn fit_port_circle(
    points: &[FitPoint],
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
    let circle = fit_circle(points, &ccfg)
        .map_err(|e| NotFound::NotAPort(format!("the circle fit failed: {e:?}")))?;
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

    #[test]
    fn a_port_inside_the_heights_is_fitted() {
        let zs: Vec<f64> = (0..30).map(|k| 144.0 + 2.0 * k as f64).collect();
        let cfg = LocateConfig {
            radius_mm: Some(20.0),
            ..Default::default()
        };
        let f = fit_port_circle(&ring(3.0, 170.0, 20.0, &zs), &cfg, &rows(&zs)).unwrap();
        let c = f.fit.circle;
        assert!(
            (c.cx - 3.0).abs() < 1e-6 && (c.cy - 170.0).abs() < 1e-6 && (c.r - 20.0).abs() < 1e-6
        );
        assert!((f.unconstrained_r.unwrap() - 20.0).abs() < 1e-6);
    }

    #[test]
    fn the_checks_refuse() {
        let zs: Vec<f64> = (0..30).map(|k| 144.0 + 2.0 * k as f64).collect();
        let cfg = LocateConfig {
            radius_mm: Some(20.0),
            ..Default::default()
        };
        // the port reaches above the highest layer
        let e = fit_port_circle(&ring(0.0, 190.0, 20.0, &zs), &cfg, &rows(&zs)).err();
        assert_eq!(e, Some(NotFound::OutsideScannedHeights));
        // a radius of 12 where 20 is expected
        let e = fit_port_circle(&ring(0.0, 172.0, 12.0, &zs), &cfg, &rows(&zs)).err();
        assert!(matches!(e, Some(NotFound::NotAPort(_))), "{e:?}");
        // edges on one side only
        let half: Vec<FitPoint> = ring(0.0, 170.0, 20.0, &zs)
            .into_iter()
            .filter(|p| p.x > 0.0)
            .collect();
        assert!(fit_port_circle(&half, &LocateConfig::default(), &rows(&zs)).is_err());
        // edges in 3 scattered layers of the 14 through the middle
        let sparse: Vec<FitPoint> = ring(0.0, 170.0, 20.0, &zs)
            .into_iter()
            .filter(|p| [160.0, 170.0, 180.0].contains(&p.y))
            .collect();
        let e = fit_port_circle(&sparse, &cfg, &rows(&zs)).err();
        assert!(
            matches!(&e, Some(NotFound::NotAPort(m)) if m.contains("3 of the")),
            "{e:?}"
        );
    }
}
