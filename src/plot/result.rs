//! The plot of one located port: the wall unrolled around the port, the top
//! view of one layer, and a caption.

use super::svg::{
    self, clip_segment, legend, text, val, Frame, Marker, D, FONT, FONT_CAPTION, FONT_TITLE, P,
    PLOT_LEFT, PLOT_RIGHT,
};
use super::PlotOptions;
use crate::api::dto::{LocateResponse, MethodDto};
use crate::engine::scan::group_by_height;
use crate::engine::Scan;
use std::collections::HashSet;
use std::fmt::Write;

const BLUE: &str = "#1f77b4";
const ORANGE: &str = "#ff7f0e";
const RED: &str = "#d62728";
const GREY: &str = "#999999";
const GREEN: &str = "#2ca02c";
const PURPLE: &str = "#9467bd";
const DARK: &str = "#222222";

/// Returns farther than the plane by more than this are behind the port (mm).
const BEHIND_MM: f64 = 12.0;
/// The wall band's floor (mm), and its width in noise sigmas.
const WALL_BAND_FLOOR_MM: f64 = 4.0;
const WALL_BAND_SIGMAS: f64 = 3.0;
/// Samples beyond this distance from the sensor do not set the top view's scale.
const TOP_VIEW_RANGE_MM: f64 = 2000.0;
/// An uncertainty ellipse smaller than this (px) is magnified.
const MIN_ELLIPSE_PX: f64 = 12.0;

type V3 = [f64; 3];

fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn finite3(a: V3) -> bool {
    a.iter().all(|x| x.is_finite())
}

/// The port plane as the response states it: centre, unit normal (towards
/// the sensor) and the horizontal wall tangent t = (-n.y, n.x, 0).
#[derive(Debug, Clone, Copy)]
struct Plane {
    c: V3,
    n: V3,
    t: V3,
}

impl Plane {
    fn of(scan: &Scan, resp: &LocateResponse) -> Option<Plane> {
        let c: V3 = resp.center_mm.into();
        if !finite3(c) {
            return None;
        }
        let n: V3 = resp.normal.into();
        let norm = dot(n, n).sqrt();
        let horizontal = (n[0] * n[0] + n[1] * n[1]).sqrt();
        let n = if finite3(n) && norm > 1e-9 && horizontal > 1e-6 * norm {
            [n[0] / norm, n[1] / norm, n[2] / norm]
        } else {
            // no usable normal: face the sensor
            let d = [scan.sensor.x_mm - c[0], scan.sensor.y_mm - c[1], 0.0];
            let l = (d[0] * d[0] + d[1] * d[1]).sqrt();
            if l.is_finite() && l > 1e-9 {
                [d[0] / l, d[1] / l, 0.0]
            } else {
                [0.0, 1.0, 0.0]
            }
        };
        let h = (n[0] * n[0] + n[1] * n[1]).sqrt();
        let t = [-n[1] / h, n[0] / h, 0.0];
        Some(Plane { c, n, t })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Class {
    Wall,
    Behind,
    Outlier,
    Dropout,
}

/// A sample placed on the unrolled wall: along-wall s (mm, from the centre), z.
#[derive(Debug, Clone, Copy)]
struct WallSample {
    s: f64,
    z: f64,
    class: Class,
}

/// The unit direction of sample `angle` in the world (bearing from the
/// corrected yaw).
fn beam(scan: &Scan, yaw_deg: f64, angle_deg: f64) -> (f64, f64) {
    let phi = (yaw_deg + scan.sensor.direction.sign() * angle_deg).to_radians();
    (phi.cos(), phi.sin())
}

/// The yaw the response used, or the nominal one when it is not finite.
fn used_yaw(scan: &Scan, resp: &LocateResponse) -> f64 {
    if resp.sensor_yaw_deg.is_finite() {
        resp.sensor_yaw_deg
    } else {
        scan.sensor.yaw_deg
    }
}

/// Every sample whose beam meets the wall within `limit` of the centre along
/// the wall, with the signed depth of its return (+ towards the sensor).
fn wall_samples(
    scan: &Scan,
    resp: &LocateResponse,
    pl: &Plane,
    limit: f64,
) -> Vec<(f64, f64, Option<f64>)> {
    let yaw = used_yaw(scan, resp);
    let mut out = Vec::new();
    for r in &scan.rotations {
        let z = r.z_mm;
        if !z.is_finite() {
            continue;
        }
        let p0 = [scan.sensor.x_mm, scan.sensor.y_mm, z];
        let off = dot(sub(pl.c, p0), pl.n);
        for i in 0..r.len().min(r.distance_mm.len()) {
            let (ux, uy) = beam(scan, yaw, r.angle_deg[i]);
            let u = [ux, uy, 0.0];
            let un = dot(u, pl.n);
            if un.abs() < 1e-9 {
                continue;
            }
            let lambda = off / un;
            if !(lambda.is_finite() && lambda > 0.0) {
                continue;
            }
            let hit = [p0[0] + lambda * ux, p0[1] + lambda * uy, z];
            let s = dot(sub(hit, pl.c), pl.t);
            if !(s.is_finite() && s.abs() <= limit) {
                continue;
            }
            let ok_quality = r
                .quality
                .as_ref()
                .is_none_or(|q| q.get(i).is_none_or(|&q| q != 0));
            let d = r.distance_mm[i];
            let depth = if d > 0.0 && d.is_finite() && ok_quality {
                let p = [p0[0] + d * ux, p0[1] + d * uy, z];
                Some(dot(sub(p, pl.c), pl.n))
            } else {
                None
            };
            out.push((s, z, depth));
        }
    }
    out
}

/// The range noise: the wall fit's sigma, or a robust estimate from the
/// returns near the plane.
fn noise_mm(resp: &LocateResponse, raw: &[(f64, f64, Option<f64>)]) -> f64 {
    if let Some(f) = &resp.diagnostics.fit {
        if f.wall_sigma_mm.is_finite() && f.wall_sigma_mm > 0.0 {
            return f.wall_sigma_mm;
        }
    }
    let mut near: Vec<f64> = raw
        .iter()
        .filter_map(|x| x.2)
        .filter(|d| d.abs() <= 20.0)
        .map(f64::abs)
        .collect();
    if near.len() < 5 {
        return 1.5;
    }
    near.sort_by(f64::total_cmp);
    let mad = near[near.len() / 2] * 1.4826;
    if mad.is_finite() && mad > 0.0 {
        mad
    } else {
        1.5
    }
}

fn classify(raw: &[(f64, f64, Option<f64>)], band: f64) -> Vec<WallSample> {
    raw.iter()
        .map(|&(s, z, depth)| WallSample {
            s,
            z,
            class: match depth {
                None => Class::Dropout,
                Some(d) if d.abs() <= band => Class::Wall,
                Some(d) if d < -BEHIND_MM => Class::Behind,
                Some(_) => Class::Outlier,
            },
        })
        .collect()
}

/// The 1-sigma ellipse of the centre in the (t, z) plane: semi-axes (mm)
/// and the major axis' angle from t (radians). None when degenerate.
fn ellipse(cov: &[[f64; 3]; 3], t: V3) -> Option<(f64, f64, f64)> {
    if !cov.iter().flatten().all(|x| x.is_finite()) {
        return None;
    }
    let ct = [dot(cov[0], t), dot(cov[1], t), dot(cov[2], t)];
    let a = dot(t, ct);
    let b = ct[2]; // e_z' C t
    let d = cov[2][2];
    let m = 0.5 * (a + d);
    let r = (0.25 * (a - d).powi(2) + b * b).sqrt();
    let l1 = m + r;
    let l2 = (m - r).max(0.0);
    if !(l1.is_finite() && l1 > 0.0) {
        return None;
    }
    let theta = 0.5 * (2.0 * b).atan2(a - d);
    Some((
        l1.sqrt(),
        l2.sqrt(),
        if theta.is_finite() { theta } else { 0.0 },
    ))
}

/// The smallest factor of 1, 2, 5 × 10^n that makes `px` at least `min_px`.
fn magnification(px: f64, min_px: f64) -> f64 {
    if !(px.is_finite() && px > 0.0) || px >= min_px {
        return 1.0;
    }
    let mut k = 1.0;
    for e in 0..7 {
        for m in [1.0, 2.0, 5.0] {
            k = m * 10f64.powi(e);
            if px * k >= min_px {
                return k;
            }
        }
    }
    k
}

fn heading(out: &mut String, y: f64, s: &str) {
    text(
        out,
        PLOT_LEFT - 50.0,
        y,
        FONT_CAPTION + 1.0,
        "start",
        "font-weight=\"bold\"",
        s,
    );
}

/// The SVG of a located port for the operator: the wall unrolled around the
/// port with every sample classified, the edge points, the fitted circle and
/// the centre's uncertainty; the top view of one layer; a caption.
pub fn result_svg(scan: &Scan, resp: &LocateResponse, opts: &PlotOptions) -> String {
    let mut body = String::with_capacity(256 * 1024);
    let title = opts
        .title
        .clone()
        .unwrap_or_else(|| "Filling port located".to_string());
    text(
        &mut body,
        400.0,
        28.0,
        FONT_TITLE + 3.0,
        "middle",
        "font-weight=\"bold\" class=\"title\"",
        &title,
    );

    let plane = Plane::of(scan, resp);
    let y = wall_panel(&mut body, scan, resp, plane.as_ref(), 56.0);
    let (y, layer) = top_panel(&mut body, scan, resp, plane.as_ref(), opts, y + 16.0);
    let y = caption(&mut body, scan, resp, opts, layer, y + 16.0);

    let mut out = String::with_capacity(body.len() + 512);
    svg::open(&mut out, y + 16.0, &title);
    out.push_str(&body);
    svg::close(&mut out);
    out
}

/// Panel 1; returns the y below it.
fn wall_panel(
    out: &mut String,
    scan: &Scan,
    resp: &LocateResponse,
    plane: Option<&Plane>,
    top: f64,
) -> f64 {
    heading(
        out,
        top,
        "1 · The wall unrolled around the port (seen from the sensor)",
    );
    let frame_top = top + 14.0;
    let width = PLOT_RIGHT - PLOT_LEFT;
    let Some(pl) = plane else {
        let f = Frame::equal_aspect(
            PLOT_LEFT,
            frame_top,
            width,
            120.0,
            120.0,
            (-1.0, 1.0),
            (-1.0, 1.0),
        );
        let _ = writeln!(out, "<g id=\"wall-panel\" class=\"panel\">");
        let _ = writeln!(
            out,
            "<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"#fafafa\" stroke=\"#666666\"/>",
            P(f.left),
            P(f.top),
            P(f.width),
            P(f.height)
        );
        text(
            out,
            400.0,
            f.top + 0.5 * f.height,
            FONT_CAPTION,
            "middle",
            "",
            "no finite port centre: nothing to unroll",
        );
        out.push_str("</g>\n");
        return f.bottom() + 8.0;
    };

    let r = resp.radius_mm;
    let r_ok = r.is_finite() && r > 0.0;
    let limit = if r_ok { 3.0 * r + 30.0 } else { 90.0 };
    let raw = wall_samples(scan, resp, pl, limit);
    let noise = noise_mm(resp, &raw);
    let band = WALL_BAND_FLOOR_MM.max(WALL_BAND_SIGMAS * noise);
    let samples = classify(&raw, band);

    // vertical extent: the scanned heights near the port, the circle, the edges
    let cz = pl.c[2];
    let (mut zlo, mut zhi) = scan
        .rotations
        .iter()
        .map(|r| r.z_mm)
        .filter(|z| z.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), z| {
            (a.min(z), b.max(z))
        });
    zlo = zlo.max(cz - limit);
    zhi = zhi.min(cz + limit);
    if zlo.partial_cmp(&zhi).is_none_or(|o| o.is_gt()) {
        zlo = cz;
        zhi = cz;
    }
    if r_ok {
        zlo = zlo.min(cz - r);
        zhi = zhi.max(cz + r);
    }
    for e in &resp.edge_points {
        if e.z_mm.is_finite() && (e.z_mm - cz).abs() <= limit {
            zlo = zlo.min(e.z_mm);
            zhi = zhi.max(e.z_mm);
        }
    }
    let pad = 6f64.max(0.05 * (zhi - zlo));
    let f = Frame::equal_aspect(
        PLOT_LEFT,
        frame_top,
        width,
        160.0,
        400.0,
        (-limit, limit),
        (zlo - pad, zhi + pad),
    );

    let _ = writeln!(
        out,
        "<g id=\"wall-panel\" class=\"panel\" data-px-per-mm=\"{}\" data-wall-band-mm=\"{}\">",
        D(f.k, 6),
        D(band, 3)
    );
    f.clip_path(out, "clip-wall");
    f.axes(
        out,
        "along the wall from the port centre (mm)",
        "z (mm)",
        0.0,
    );
    out.push_str("<g clip-path=\"url(#clip-wall)\">\n");

    // samples, by class
    // One path per class: zero-length round (square) capped segments are
    // dots (squares). Markers on the same pixel are drawn once, so the plot
    // stays small.
    for (class, name, paint) in [
        (
            Class::Dropout,
            "samples-dropout",
            format!("stroke=\"{GREY}\" stroke-width=\"1.2\""),
        ),
        (
            Class::Behind,
            "samples-behind",
            format!("stroke=\"{ORANGE}\" stroke-width=\"4\" stroke-linecap=\"round\""),
        ),
        (
            Class::Wall,
            "samples-wall",
            format!("stroke=\"{BLUE}\" stroke-width=\"4\" stroke-linecap=\"round\""),
        ),
        (
            Class::Outlier,
            "samples-outlier",
            format!("stroke=\"{RED}\" stroke-width=\"3.5\" stroke-linecap=\"square\""),
        ),
    ] {
        let sel: Vec<&WallSample> = samples
            .iter()
            .filter(|s| s.class == class && f.contains(s.s, s.z, 4.0))
            .collect();
        let mut d = String::new();
        let mut seen = HashSet::new();
        for s in &sel {
            let (x, y) = (f.x(s.s), f.y(s.z));
            if !seen.insert((x.round() as i64, y.round() as i64)) {
                continue;
            }
            let _ = if class == Class::Dropout {
                write!(d, "M{} {}l5 5m0-5l-5 5", P(x - 2.5), P(y - 2.5))
            } else {
                write!(d, "M{} {}h0", P(x), P(y))
            };
        }
        if d.is_empty() {
            d.push_str("M0 0");
        }
        let _ = writeln!(
            out,
            "<path class=\"{name}\" data-count=\"{}\" fill=\"none\" {paint} d=\"{d}\"/>",
            sel.len()
        );
    }

    // the paper's target sections
    let mut is_paper = false;
    if resp.method == MethodDto::Paper {
        if let Some(p) = &resp.diagnostics.paper {
            is_paper = true;
            for (z, label) in [
                (p.bottom.z_mm, "bottom target section"),
                (p.top.z_mm, "top target section"),
            ] {
                if !z.is_finite() {
                    continue;
                }
                let y = f.y(z);
                let _ = writeln!(
                    out,
                    "<line class=\"target-section\" x1=\"{}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"{PURPLE}\" stroke-width=\"1.5\" stroke-dasharray=\"7 4\" data-z-mm=\"{}\"/>",
                    P(f.left),
                    P(y),
                    P(f.right()),
                    P(y),
                    D(z, 3)
                );
                let lbl = format!("{label} (z = {} mm)", val(z, 2));
                text(
                    out,
                    f.left + 6.0,
                    if label.starts_with("bottom") { y + 15.0 } else { y - 5.0 },
                    FONT,
                    "start",
                    &format!("class=\"target-section-label\" fill=\"{PURPLE}\" stroke=\"#ffffff\" stroke-width=\"3\" paint-order=\"stroke\""),
                    &lbl,
                );
            }
        }
    }

    // the fitted circle
    let (cx, cy) = (f.x(0.0), f.y(cz));
    if r_ok {
        let _ = writeln!(
            out,
            "<circle class=\"fit-circle\" id=\"fit-circle\" cx=\"{}\" cy=\"{}\" r=\"{}\" data-radius-mm=\"{}\" fill=\"none\" stroke=\"{GREEN}\" stroke-width=\"1.8\"/>",
            D(cx, 3),
            D(cy, 3),
            D(r * f.k, 3),
            D(r, 3)
        );
    }

    // the centre and its uncertainty
    let ell = ellipse(&resp.covariance_mm2, pl.t);
    let mut mag = 1.0;
    if let Some((a, b, theta)) = ell {
        mag = magnification(a * f.k, MIN_ELLIPSE_PX);
        let _ = writeln!(
            out,
            "<ellipse class=\"uncertainty\" id=\"uncertainty\" cx=\"0\" cy=\"0\" rx=\"{}\" ry=\"{}\" transform=\"translate({} {}) rotate({})\" data-sigma-major-mm=\"{}\" data-sigma-minor-mm=\"{}\" data-magnification=\"{}\" fill=\"{RED}\" fill-opacity=\"0.18\" stroke=\"{RED}\" stroke-width=\"1.2\"/>",
            D((a * f.k * mag).max(0.75), 3),
            D((b * f.k * mag).max(0.75), 3),
            D(cx, 3),
            D(cy, 3),
            D(-theta.to_degrees(), 3),
            D(a, 4),
            D(b, 4),
            mag
        );
    }
    let _ = writeln!(
        out,
        "<path class=\"centre\" d=\"M{} {}h16M{} {}v16\" stroke=\"{DARK}\" stroke-width=\"1.5\" fill=\"none\"/>",
        P(cx - 8.0),
        P(cy),
        P(cx),
        P(cy - 8.0)
    );

    // edge points
    let mut n_used = 0;
    let mut n_rejected = 0;
    for e in &resp.edge_points {
        let p = [e.x_mm, e.y_mm, e.z_mm];
        if !finite3(p) {
            continue;
        }
        let s = dot(sub(p, pl.c), pl.t);
        if e.used {
            n_used += 1;
        } else {
            n_rejected += 1;
        }
        let _ = writeln!(
            out,
            "<path class=\"edge-point{}\" d=\"{}\" fill=\"{}\" stroke=\"#000000\" stroke-width=\"1.2\" data-x-mm=\"{}\" data-y-mm=\"{}\" data-z-mm=\"{}\" data-s-mm=\"{}\" data-used=\"{}\"/>",
            if e.used { " used" } else { " rejected" },
            svg::diamond(f.x(s), f.y(e.z_mm), 4.5),
            if e.used { "#000000" } else { "#ffffff" },
            D(e.x_mm, 3),
            D(e.y_mm, 3),
            D(e.z_mm, 3),
            D(s, 3),
            e.used
        );
    }
    out.push_str("</g>\n"); // clip
    out.push_str("</g>\n"); // panel

    let count = |c: Class| samples.iter().filter(|s| s.class == c).count();
    let mut items = vec![
        (
            Marker::Dot(BLUE),
            format!("wall (|depth| ≤ {} mm): {}", D(band, 1), count(Class::Wall)),
        ),
        (
            Marker::Dot(ORANGE),
            format!(
                "behind the port (> {BEHIND_MM} mm): {}",
                count(Class::Behind)
            ),
        ),
        (
            Marker::Square(RED),
            format!("outlier: {}", count(Class::Outlier)),
        ),
        (
            Marker::Cross(GREY),
            format!("no return: {}", count(Class::Dropout)),
        ),
        (
            Marker::Diamond { filled: true },
            format!("edge point used: {n_used}"),
        ),
        (
            Marker::Diamond { filled: false },
            format!("edge point rejected: {n_rejected}"),
        ),
    ];
    if r_ok {
        items.push((
            Marker::Line {
                color: GREEN,
                dash: false,
                width: 1.8,
            },
            format!("fitted circle r = {} mm", val(r, 2)),
        ));
    }
    items.push((Marker::Plus(DARK), "centre".to_string()));
    items.push((
        Marker::Ellipse(RED),
        match ell {
            Some(_) if mag > 1.0 => format!("1σ uncertainty ×{mag} (magnified)"),
            Some(_) => "1σ uncertainty".to_string(),
            None => "1σ uncertainty: n/a".to_string(),
        },
    ));
    if is_paper {
        items.push((
            Marker::Line {
                color: PURPLE,
                dash: true,
                width: 1.5,
            },
            "paper target sections".to_string(),
        ));
    }
    legend(out, f.bottom() + 48.0, &items)
}

/// Panel 2; returns the y below it and the layer shown (index, z, rotations, count).
fn top_panel(
    out: &mut String,
    scan: &Scan,
    resp: &LocateResponse,
    plane: Option<&Plane>,
    opts: &PlotOptions,
    top: f64,
) -> (f64, Option<(usize, f64, usize, usize)>) {
    let groups = group_by_height(&scan.rotations);
    let layer = if groups.is_empty() {
        None
    } else {
        let i = match opts.layer {
            Some(i) => i.min(groups.len() - 1),
            None => {
                let cz = resp.center_mm.z;
                if cz.is_finite() {
                    groups
                        .iter()
                        .enumerate()
                        .min_by(|a, b| (a.1 .0 - cz).abs().total_cmp(&(b.1 .0 - cz).abs()))
                        .map_or(0, |(i, _)| i)
                } else {
                    groups.len() / 2
                }
            }
        };
        Some(i)
    };
    let title = match layer {
        Some(i) => format!(
            "2 · Top view of layer {i} (z = {} mm), world x–y",
            val(groups[i].0, 2)
        ),
        None => "2 · Top view: the scan holds no layer".to_string(),
    };
    heading(out, top, &title);

    let (sx, sy) = (scan.sensor.x_mm, scan.sensor.y_mm);
    let yaw = used_yaw(scan, resp);
    let mut pts: Vec<(f64, f64)> = Vec::new();
    if let Some(i) = layer {
        for &ri in &groups[i].1 {
            let r = &scan.rotations[ri];
            for k in 0..r.len().min(r.distance_mm.len()) {
                let d = r.distance_mm[k];
                let ok_quality = r
                    .quality
                    .as_ref()
                    .is_none_or(|q| q.get(k).is_none_or(|&q| q != 0));
                if !(d > 0.0 && d.is_finite() && ok_quality) {
                    continue;
                }
                let (ux, uy) = beam(scan, yaw, r.angle_deg[k]);
                pts.push((sx + d * ux, sy + d * uy));
            }
        }
    }
    let sensor_ok = sx.is_finite() && sy.is_finite();
    let mut bx = (f64::INFINITY, f64::NEG_INFINITY);
    let mut by = (f64::INFINITY, f64::NEG_INFINITY);
    let mut grow = |x: f64, y: f64| {
        if x.is_finite() && y.is_finite() {
            bx = (bx.0.min(x), bx.1.max(x));
            by = (by.0.min(y), by.1.max(y));
        }
    };
    for &(x, y) in &pts {
        if !sensor_ok || ((x - sx).powi(2) + (y - sy).powi(2)).sqrt() <= TOP_VIEW_RANGE_MM {
            grow(x, y);
        }
    }
    grow(sx, sy);
    if let Some(pl) = plane {
        grow(pl.c[0], pl.c[1]);
    }
    let span = (bx.1 - bx.0).max(by.1 - by.0);
    let pad = if span.is_finite() {
        (0.06 * span).max(20.0)
    } else {
        20.0
    };
    let f = Frame::equal_aspect(
        PLOT_LEFT,
        top + 14.0,
        PLOT_RIGHT - PLOT_LEFT,
        200.0,
        440.0,
        (bx.0 - pad, bx.1 + pad),
        (by.0 - pad, by.1 + pad),
    );
    let _ = writeln!(
        out,
        "<g id=\"top-panel\" class=\"panel\" data-px-per-mm=\"{}\" data-layer-index=\"{}\">",
        D(f.k, 6),
        layer.map_or(-1, |i| i as i64)
    );
    f.clip_path(out, "clip-top");
    f.axes(out, "world x (mm)", "world y (mm)", 0.0);
    out.push_str("<g clip-path=\"url(#clip-top)\">\n");
    let shown: Vec<&(f64, f64)> = pts.iter().filter(|p| f.contains(p.0, p.1, 3.0)).collect();
    let mut d = String::new();
    let mut seen = HashSet::new();
    for p in &shown {
        let (x, y) = (f.x(p.0), f.y(p.1));
        if seen.insert((x.round() as i64, y.round() as i64)) {
            let _ = write!(d, "M{} {}h0", P(x), P(y));
        }
    }
    if d.is_empty() {
        d.push_str("M0 0");
    }
    let _ = writeln!(
        out,
        "<path class=\"layer-samples\" data-count=\"{}\" fill=\"none\" stroke=\"{BLUE}\" stroke-width=\"3\" stroke-linecap=\"round\" d=\"{d}\"/>",
        shown.len()
    );

    // the wall fit's trace
    if let Some(pl) = plane {
        let l = 1e7;
        let a = (pl.c[0] - l * pl.t[0], pl.c[1] - l * pl.t[1]);
        let b = (pl.c[0] + l * pl.t[0], pl.c[1] + l * pl.t[1]);
        if let Some((p, q)) = clip_segment(a, b, (f.u_min, f.u_max), (f.v_min, f.v_max)) {
            let _ = writeln!(
                out,
                "<line class=\"wall-trace\" x1=\"{}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"{GREEN}\" stroke-width=\"1.5\"/>",
                P(f.x(p.0)),
                P(f.y(p.1)),
                P(f.x(q.0)),
                P(f.y(q.1))
            );
            // label a little way in from one end, on the sensor's side
            let (lx, ly) = (p.0 + 0.12 * (q.0 - p.0), p.1 + 0.12 * (q.1 - p.1));
            let off = 10.0 / f.k;
            let (lx, ly) = (lx + off * pl.n[0], ly + off * pl.n[1]);
            text(
                out,
                f.x(lx),
                f.y(ly),
                FONT,
                "middle",
                &format!("class=\"wall-trace-label\" fill=\"{GREEN}\" stroke=\"#ffffff\" stroke-width=\"3\" paint-order=\"stroke\""),
                "wall fit",
            );
        }
    }

    // the sensor and its 0° marks
    if sensor_ok {
        let (px, py) = (f.x(sx), f.y(sy));
        let len = 0.3 * f.width.min(f.height);
        for (deg, dash, class, color) in [
            (scan.sensor.yaw_deg, true, "yaw-nominal", GREY),
            (yaw, false, "yaw-corrected", DARK),
        ] {
            if !deg.is_finite() {
                continue;
            }
            let (c, s) = (deg.to_radians().cos(), deg.to_radians().sin());
            let _ = writeln!(
                out,
                "<line class=\"{class}\" x1=\"{}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"{color}\" stroke-width=\"1.6\"{}/>",
                P(px),
                P(py),
                P(px + len * c),
                P(py - len * s),
                if dash { " stroke-dasharray=\"6 4\"" } else { "" }
            );
        }
        let _ = writeln!(
            out,
            "<circle class=\"sensor\" cx=\"{}\" cy=\"{}\" r=\"5\" fill=\"{DARK}\"/>",
            P(px),
            P(py)
        );
        let corr = if resp.yaw_correction_deg.is_finite() {
            resp.yaw_correction_deg
        } else {
            yaw - scan.sensor.yaw_deg
        };
        text(
            out,
            px + 10.0,
            py + 18.0,
            FONT,
            "start",
            "class=\"yaw-correction\" stroke=\"#ffffff\" stroke-width=\"3\" paint-order=\"stroke\"",
            &format!("sensor · yaw correction {}°", svg::signed(corr, 3)),
        );
    }
    if let Some(pl) = plane {
        let (px, py) = (f.x(pl.c[0]), f.y(pl.c[1]));
        let _ = writeln!(
            out,
            "<g class=\"port-centre\"><circle cx=\"{}\" cy=\"{}\" r=\"5\" fill=\"none\" stroke=\"{RED}\" stroke-width=\"1.5\"/><path d=\"M{} {}h16M{} {}v16\" stroke=\"{RED}\" stroke-width=\"1.5\"/></g>",
            P(px),
            P(py),
            P(px - 8.0),
            P(py),
            P(px),
            P(py - 8.0)
        );
    }
    out.push_str("</g>\n</g>\n");

    let items = vec![
        (
            Marker::Dot(BLUE),
            format!(
                "returns of this layer ({} rotations)",
                layer.map_or(0, |i| groups[i].1.len())
            ),
        ),
        (Marker::Dot(DARK), "sensor".to_string()),
        (
            Marker::Line {
                color: GREY,
                dash: true,
                width: 1.6,
            },
            format!("nominal 0° mark (yaw {}°)", val(scan.sensor.yaw_deg, 2)),
        ),
        (
            Marker::Line {
                color: DARK,
                dash: false,
                width: 1.6,
            },
            format!("corrected 0° mark (yaw {}°)", val(yaw, 2)),
        ),
        (
            Marker::Line {
                color: GREEN,
                dash: false,
                width: 1.5,
            },
            "wall fit".to_string(),
        ),
        (Marker::Ring(RED), "port centre".to_string()),
    ];
    let y = legend(out, f.bottom() + 48.0, &items);
    (
        y,
        layer.map(|i| (i, groups[i].0, groups[i].1.len(), groups.len())),
    )
}

/// The caption lines of a result.
pub(crate) fn caption_lines(
    resp: &LocateResponse,
    opts: &PlotOptions,
    layer: Option<(usize, f64, usize, usize)>,
) -> Vec<String> {
    let c = resp.center_mm;
    let used = resp.edge_points.iter().filter(|e| e.used).count();
    let mut lines = vec![
        format!(
            "Centre: x = {} mm, y = {} mm, z = {} mm",
            val(c.x, 2),
            val(c.y, 2),
            val(c.z, 2)
        ),
        format!(
            "Radius: {} mm (1σ {} mm)",
            val(resp.radius_mm, 2),
            val(resp.radius_sigma_mm, 2)
        ),
        format!(
            "Uncertainty (1σ, worst in-plane axis): {} mm",
            val(resp.uncertainty_mm, 2)
        ),
        format!(
            "Confidence: {} % that the centre is within the tolerance of {} mm",
            val(resp.confidence * 100.0, 2),
            val(resp.tolerance_mm, 2)
        ),
        format!(
            "Method: {} · yaw {}° (correction {}°) · edge points: {} ({} used)",
            match resp.method {
                MethodDto::Fit => "fit",
                MethodDto::Paper => "paper",
            },
            val(resp.sensor_yaw_deg, 3),
            svg::signed(resp.yaw_correction_deg, 3),
            resp.edge_points.len(),
            used
        ),
    ];
    if let Some(t) = &opts.created_at {
        lines.push(format!("Time: {}", svg::truncate(t, 80)));
    }
    if let Some(id) = &resp.result_id {
        lines.push(format!("Result: {}", svg::truncate(id, 80)));
    }
    lines.push(match layer {
        Some((i, z, rots, n)) => format!(
            "Layer shown in the top view: index {i} of {n} (lowest first), z = {} mm, {rots} rotation{}",
            val(z, 2),
            if rots == 1 { "" } else { "s" }
        ),
        None => "Layer shown in the top view: none".to_string(),
    });
    lines
}

/// Panel 3; returns the y below it.
fn caption(
    out: &mut String,
    _scan: &Scan,
    resp: &LocateResponse,
    opts: &PlotOptions,
    layer: Option<(usize, f64, usize, usize)>,
    top: f64,
) -> f64 {
    heading(out, top, "3 · Result");
    out.push_str("<g id=\"caption\" class=\"caption\">\n");
    let mut y = top + 22.0;
    for l in caption_lines(resp, opts, layer) {
        text(out, PLOT_LEFT - 30.0, y, FONT_CAPTION, "start", "", &l);
        y += FONT_CAPTION + 7.0;
    }
    out.push_str("</g>\n");
    y - FONT
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ellipse_of_an_axis_aligned_covariance() {
        let cov = [[4.0, 0.0, 0.0], [0.0, 9.0, 0.0], [0.0, 0.0, 1.0]];
        // t along x: sigma 2 along the wall, 1 in z
        let (a, b, th) = ellipse(&cov, [1.0, 0.0, 0.0]).unwrap();
        assert!((a - 2.0).abs() < 1e-12 && (b - 1.0).abs() < 1e-12 && th.abs() < 1e-12);
        // t along y: sigma 3 along the wall
        let (a, _, _) = ellipse(&cov, [0.0, 1.0, 0.0]).unwrap();
        assert!((a - 3.0).abs() < 1e-12);
        assert!(ellipse(&[[0.0; 3]; 3], [1.0, 0.0, 0.0]).is_none());
        assert!(ellipse(&[[f64::NAN; 3]; 3], [1.0, 0.0, 0.0]).is_none());
    }

    #[test]
    fn magnification_is_a_round_factor() {
        assert_eq!(magnification(20.0, 12.0), 1.0);
        assert_eq!(magnification(1.0, 12.0), 20.0);
        assert_eq!(magnification(0.5, 12.0), 50.0);
        assert_eq!(magnification(0.0, 12.0), 1.0);
        assert_eq!(magnification(f64::NAN, 12.0), 1.0);
    }
}
