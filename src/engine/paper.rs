//! The paper's method, reproduced faithfully (see ARCHITECTURE.md, "Readings
//! of the paper"): angle-window filter, not-a-knot cubic spline per layer at
//! 1° nodes (matrix W), range-jump edge screening with eq. (2)-(5) in rounds
//! of 1..4 points in the hole, centre by eq. (6)-(8), yaw from the minimum of
//! the reference window resampled at 0.25° (eq. 9), world coordinates by the
//! homogeneous transform of eq. (10).

use super::prob::prob_within_ball;
use super::scan::{group_by_height, Scan};
use super::spline::CubicSpline;
use super::transform::{corrected_yaw, polar_point, sensor_to_world, world_bearing_deg, wrap180};
use super::{
    EdgePoint, LocateError, Location, Method, NotFound, PaperDiagnostics, Reference, TargetSection,
};
use nalgebra::{Matrix3, Vector3};

/// How the screening rounds run. The paper's text: round 1 (one point in
/// the hole) over every layer, then round 2 for a side still missing, and so
/// on. The peer script instead tries 1..4 points at each layer in turn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Screening {
    #[default]
    Rounds,
    LayerFirst,
}

/// Which layer the yaw comes from. The paper's: the layer at height H, or,
/// where its reference window crosses the port, the nearest one that does
/// not. The peer script's: the lowest layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum YawLayer {
    #[default]
    NearestClear,
    Lowest,
}

/// The paper method's tunables. The defaults are the paper's.
#[derive(Debug, Clone, PartialEq)]
pub struct PaperParams {
    pub screening: Screening,
    pub yaw_layer: YawLayer,
    /// Eq. (2)/(3): a jump into the hole, mm.
    pub jump_mm: f64,
    /// Eq. (4)/(5): the adjacent layer is flat, mm.
    pub flat_mm: f64,
    /// Which rotation of each height is used (the paper picks one of its 5).
    pub rotation: usize,
    /// Samples this far outside the window still feed the spline (degrees).
    pub margin_deg: f64,
}

impl Default for PaperParams {
    fn default() -> Self {
        PaperParams {
            screening: Screening::Rounds,
            yaw_layer: YawLayer::NearestClear,
            jump_mm: 15.0,
            flat_mm: 10.0,
            rotation: 0,
            margin_deg: 3.0,
        }
    }
}

/// The peer's (and the paper rig's) default windows, used when none is given.
pub const DEFAULT_WINDOW_DEG: (f64, f64) = (152.0, 208.0);
pub const DEFAULT_REFERENCE: Reference = Reference {
    window_deg: (170.0, 190.0),
    ideal_deg: 180.0,
};

/// Spline through one rotation's valid samples inside `[lo - m, hi + m]`,
/// evaluated at `nodes`. Equal angles keep their first sample, as numpy's
/// `unique`. `None` with fewer than 4 samples.
fn resample(
    scan: &Scan,
    rot: usize,
    lo: f64,
    hi: f64,
    margin: f64,
    nodes: &[f64],
) -> Option<Vec<f64>> {
    let r = &scan.rotations[rot];
    let (a0, a1) = (lo - margin, hi + margin);
    let ang = &r.angle_deg;
    let (x, y): (Vec<f64>, Vec<f64>) = if ang.windows(2).all(|w| w[0] < w[1]) {
        // Strictly increasing (a scanner's usual order): the window is one
        // run, found by binary search, with nothing to sort or merge.
        let p0 = ang.partition_point(|&a| a < a0);
        let p1 = ang.partition_point(|&a| a <= a1).max(p0);
        (p0..p1)
            .filter_map(|i| r.range(i).map(|d| (ang[i], d)))
            .unzip()
    } else {
        let mut pts: Vec<(f64, f64, usize)> = (0..r.len())
            .filter_map(|i| {
                let a = ang[i];
                (a >= a0 && a <= a1).then_some(())?;
                r.range(i).map(|d| (a, d, i))
            })
            .collect();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.2.cmp(&b.2)));
        pts.dedup_by(|b, a| a.0 == b.0);
        pts.iter().map(|p| (p.0, p.1)).unzip()
    };
    if x.len() < 4 {
        return None;
    }
    let s = CubicSpline::not_a_knot(&x, &y).ok()?;
    let mut out = Vec::with_capacity(nodes.len());
    s.eval_sorted(nodes, &mut out);
    Some(out)
}

fn nodes(lo: f64, hi: f64, step: f64) -> Vec<f64> {
    let n = ((hi - lo) / step + 1e-9).floor() as usize + 1;
    (0..n).map(|i| lo + i as f64 * step).collect()
}

/// One screening hit: layer `i` sees a hole of `n` nodes starting at node `j`,
/// confirmed by the flat adjacent layer `k`.
#[derive(Debug, Clone, Copy)]
struct Hit {
    i: usize,
    k: usize,
    j: usize,
    n: usize,
}

pub fn locate(
    scan: &Scan,
    window: Option<(f64, f64)>,
    reference: Option<Reference>,
    tolerance_mm: f64,
    p: &PaperParams,
) -> Result<Location, LocateError> {
    let (lo, hi) = window.unwrap_or(DEFAULT_WINDOW_DEG);
    let reference = reference.unwrap_or(DEFAULT_REFERENCE);
    let groups = group_by_height(&scan.rotations);
    let zs: Vec<f64> = groups.iter().map(|g| g.0).collect();
    let picked: Vec<usize> = groups
        .iter()
        .map(|(_, v)| v[p.rotation.min(v.len() - 1)])
        .collect();
    let wn = nodes(lo, hi, 1.0);
    // Matrix W: one row of spline values per layer (None: too few samples).
    let w: Vec<Option<Vec<f64>>> = picked
        .iter()
        .map(|&r| resample(scan, r, lo, hi, p.margin_deg, &wn))
        .collect();
    let n_layers = w.len();
    let n_nodes = wn.len();
    if n_layers < 3 || n_nodes < 3 {
        return Err(LocateError::PortNotFound(NotFound::TooFewLayers));
    }
    let is_hole = |i: usize, j: usize, n: usize| -> bool {
        // eq. (2) for n = 1; for n > 1 the jump in at j and the jump out after j + n - 1
        w[i].as_ref().is_some_and(|row| {
            row[j] - row[j - 1] > p.jump_mm && row[j + n - 1] - row[j + n] > p.jump_mm
        })
    };
    let is_flat = |k: usize, j: usize| -> bool {
        // eq. (4)/(5), read as |.| < flat: the adjacent layer "does not change drastically"
        w[k].as_ref().is_some_and(|row| {
            (row[j] - row[j - 1]).abs() < p.flat_mm && (row[j] - row[j + 1]).abs() < p.flat_mm
        })
    };
    // Rounds of 1, 2, 3 and 4 points in the hole; each side keeps its first hit.
    let search = |upward: bool, n: usize| -> Option<Hit> {
        let order: Vec<usize> = if upward {
            (1..n_layers).collect()
        } else {
            (0..n_layers - 1).rev().collect()
        };
        for i in order {
            let k = if upward { i - 1 } else { i + 1 };
            if let Some(j) =
                (1..n_nodes.saturating_sub(n)).find(|&j| is_hole(i, j, n) && is_flat(k, j))
            {
                return Some(Hit { i, k, j, n });
            }
        }
        None
    };
    let layer_first = |upward: bool| -> Option<Hit> {
        let order: Vec<usize> = if upward {
            (1..n_layers).collect()
        } else {
            (0..n_layers - 1).rev().collect()
        };
        for i in order {
            let k = if upward { i - 1 } else { i + 1 };
            for n in 1..=4usize {
                if n + 1 >= n_nodes {
                    break;
                }
                if let Some(j) = (1..n_nodes - n).find(|&j| is_hole(i, j, n) && is_flat(k, j)) {
                    return Some(Hit { i, k, j, n });
                }
            }
        }
        None
    };
    let (bottom, top) = match p.screening {
        Screening::Rounds => {
            let (mut bottom, mut top) = (None, None);
            for n in 1..=4usize {
                if n + 1 >= n_nodes {
                    break;
                }
                if bottom.is_none() {
                    bottom = search(true, n);
                }
                if top.is_none() {
                    top = search(false, n);
                }
                if bottom.is_some() && top.is_some() {
                    break;
                }
            }
            (bottom, top)
        }
        Screening::LayerFirst => (layer_first(true), layer_first(false)),
    };
    let (Some(b), Some(t)) = (bottom, top) else {
        return Err(LocateError::PortNotFound(NotFound::NoEdges));
    };
    if zs[b.k] >= zs[t.k] {
        return Err(LocateError::PortNotFound(NotFound::NoEdges));
    }
    let rec = |h: &Hit| (wn[h.j], w[h.k].as_ref().unwrap()[h.j], zs[h.k]);
    let (a1, q1, u1) = rec(&b);
    let (a2, q2, u2) = rec(&t);
    // eq. (6)-(8)
    let pa = (a1 + a2) / 2.0;
    let pd = (q1 + q2) / 2.0;
    let h = (u1 + u2) / 2.0;

    // Yaw (eq. 9) from the layer at height H; where its reference window
    // crosses the port, the nearest layer that does not.
    let (rlo, rhi) = reference.window_deg;
    let crosses = pa >= rlo && pa <= rhi;
    let ref_layer = if p.yaw_layer == YawLayer::Lowest {
        0
    } else if crosses {
        // the layers strictly between the two recorded sections see the port
        if (h - zs[b.k]) <= (zs[t.k] - h) {
            b.k
        } else {
            t.k
        }
    } else {
        (0..n_layers)
            .min_by(|&x, &y| (zs[x] - h).abs().total_cmp(&(zs[y] - h).abs()))
            .unwrap()
    };
    let sn = nodes(rlo, rhi, 0.25);
    let s = resample(scan, picked[ref_layer], rlo, rhi, p.margin_deg, &sn).ok_or(
        LocateError::ReferenceNotFound("too few returns in the reference window".into()),
    )?;
    let (imin, _) = s
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .ok_or(LocateError::ReferenceNotFound(
            "empty reference window".into(),
        ))?;
    let beta = sn[imin];
    let dir = scan.sensor.direction;
    let yaw = corrected_yaw(dir, scan.sensor.yaw_deg, beta, reference.ideal_deg);

    // eq. (10): M = Trans(Xa, Ya, H) Rot(Z, yaw) [Ka Kd 0 1]^T
    let to_world = |a: f64, d: f64, z: f64| {
        let m =
            sensor_to_world(scan.sensor.x_mm, scan.sensor.y_mm, z, yaw) * polar_point(dir, a, d);
        Vector3::new(m.x, m.y, m.z)
    };
    let c = to_world(pa, pd, h);
    let pb = to_world(a1, q1, u1);
    let pt = to_world(a2, q2, u2);
    // "the distance between the two points is the diameter"
    let radius = (pt - pb).norm() / 2.0;
    let foot = world_bearing_deg(dir, yaw, beta).to_radians();
    let normal = Vector3::new(-foot.cos(), -foot.sin(), 0.0);

    // The paper gives no error model. This one counts what the method
    // quantises: the 1° nodes (two points averaged), the layer step at each
    // target section, and the spread of the reference minimum.
    let dz = if n_layers > 1 {
        (zs[n_layers - 1] - zs[0]) / (n_layers - 1) as f64
    } else {
        2.0
    };
    let node_mm = pd * 1f64.to_radians();
    let noise = row_noise(&w).max(0.25);
    // angles whose spline value is within 2 noise sigmas of the minimum
    let smin = s[imin];
    let flat: Vec<f64> = sn
        .iter()
        .zip(&s)
        .filter(|(_, v)| **v <= smin + 2.0 * noise)
        .map(|(a, _)| *a)
        .collect();
    let beta_sd = ((flat.last().unwrap() - flat[0]) / 12f64.sqrt()).max(0.25 / 12f64.sqrt());
    let lateral_var = node_mm * node_mm / 24.0 + (pd * beta_sd.to_radians()).powi(2);
    let z_var = dz * dz / 24.0;
    let depth_var = noise * noise / 2.0;
    let tangent = Vector3::new(-normal.y, normal.x, 0.0);
    let basis = Matrix3::from_columns(&[tangent, normal, Vector3::z()]);
    let cov = basis
        * Matrix3::from_diagonal(&Vector3::new(lateral_var, depth_var, z_var))
        * basis.transpose();
    let uncertainty = lateral_var.max(z_var).sqrt();
    let confidence = prob_within_ball(&cov, tolerance_mm);
    let section = |hit: &Hit, (a, d, z): (f64, f64, f64)| TargetSection {
        layer_index: hit.k,
        hole_layer_index: hit.i,
        z_mm: z,
        angle_deg: a,
        distance_mm: d,
        points_in_hole: hit.n,
    };
    let edge = |pw: Vector3<f64>, (a, d, _z): (f64, f64, f64)| EdgePoint {
        x_mm: pw.x,
        y_mm: pw.y,
        z_mm: pw.z,
        angle_deg: a,
        distance_mm: d,
        sigma_mm: node_mm / 12f64.sqrt(),
        used: true,
    };
    Ok(Location {
        method: Method::Paper,
        center_mm: [c.x, c.y, c.z],
        radius_mm: radius,
        radius_sigma_mm: node_mm,
        normal: [normal.x, normal.y, normal.z],
        covariance: cov,
        uncertainty_mm: uncertainty,
        confidence,
        tolerance_mm,
        edge_points: vec![edge(pb, (a1, q1, u1)), edge(pt, (a2, q2, u2))],
        sensor_yaw_deg: yaw,
        yaw_correction_deg: wrap180(yaw - scan.sensor.yaw_deg),
        sensor_frame: None,
        uncertainty: None,
        fit: None,
        paper: Some(PaperDiagnostics {
            bottom: section(&b, (a1, q1, u1)),
            top: section(&t, (a2, q2, u2)),
            reference_layer_z_mm: zs[ref_layer],
            beta_deg: beta,
            theta_deg: beta - reference.ideal_deg,
            window_deg: (lo, hi),
            layers: n_layers,
        }),
    })
}

/// Robust noise of the W rows from their second differences.
fn row_noise(w: &[Option<Vec<f64>>]) -> f64 {
    let mut d2: Vec<f64> = w
        .iter()
        .flatten()
        .flat_map(|row| row.windows(3).map(|x| (x[0] - 2.0 * x[1] + x[2]).abs()))
        .collect();
    if d2.is_empty() {
        return 1.0;
    }
    // for white noise, the second difference has sd sqrt(6) sigma
    1.4826 * super::geom::median(&mut d2) / 6f64.sqrt()
}
