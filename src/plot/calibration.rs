//! The plot of a bay's calibration: for each position, where the port was
//! found on the nominal pose and where the correction puts it, as residual
//! arrows from the measured truth, seen from above (world x, y) and from the
//! side (world x, z). Pure.

use super::svg::{self, Frame, D, FONT, FONT_CAPTION, FONT_TITLE, P, PLOT_LEFT, PLOT_RIGHT};
use crate::api::bays::CalibrationOut;
use std::fmt::Write;

const BEFORE: &str = "#c0392b";
const AFTER: &str = "#1e8449";

fn arrow(
    out: &mut String,
    f: &Frame,
    (u0, v0): (f64, f64),
    (u1, v1): (f64, f64),
    colour: &str,
    class: &str,
) {
    if ![u0, v0, u1, v1].iter().all(|v| v.is_finite()) {
        return;
    }
    let (x0, y0, x1, y1) = (f.x(u0), f.y(v0), f.x(u1), f.y(v1));
    let _ = writeln!(
        out,
        "<line class=\"{class}\" x1=\"{}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"{colour}\" stroke-width=\"2\"/>",
        P(x0),
        P(y0),
        P(x1),
        P(y1)
    );
    let _ = writeln!(
        out,
        "<circle class=\"{class}-head\" cx=\"{}\" cy=\"{}\" r=\"3\" fill=\"{colour}\"/>",
        P(x1),
        P(y1)
    );
}

/// The calibration's plot (SVG text).
pub fn calibration_svg(c: &CalibrationOut) -> String {
    let mut out = String::new();
    let cols = 3usize;
    let n = c.positions.len().max(1);
    let rows = n.div_ceil(cols);
    let cell_w = (PLOT_RIGHT - PLOT_LEFT) / cols as f64;
    let cell_h = 2.0 * 120.0 + 60.0;
    let top = 110.0;
    let height = top + rows as f64 * cell_h + 40.0;
    svg::open(
        &mut out,
        height,
        &format!("Calibration {} of bay {}", c.id, c.bay_id),
    );
    svg::text(
        &mut out,
        PLOT_LEFT,
        28.0,
        FONT_TITLE,
        "start",
        "font-weight=\"bold\"",
        &format!("Calibration of bay {} — {:?}", c.bay_id, c.status).to_lowercase(),
    );
    let summary = match (&c.residuals_mm, &c.correction) {
        (Some(r), Some(k)) => format!(
            "rms before {} mm, after {} mm, left out {} mm · correction dx {} dy {} dz {} mm, yaw {} pitch {} roll {}°",
            D(r.before.rms, 2),
            D(r.after.rms, 2),
            D(r.leave_one_out.rms, 2),
            D(k.dx_mm, 2),
            D(k.dy_mm, 2),
            D(k.dz_mm, 2),
            D(k.yaw_deg, 3),
            D(k.pitch_deg, 3),
            D(k.roll_deg, 3)
        ),
        _ => match &c.error {
            Some(e) => format!("no correction: {}", svg::truncate(&e.detail, 110)),
            None => "no correction yet".to_string(),
        },
    };
    svg::text(
        &mut out,
        PLOT_LEFT,
        50.0,
        FONT_CAPTION,
        "start",
        "",
        &summary,
    );
    if !c.fixed.is_empty() {
        svg::text(
            &mut out,
            PLOT_LEFT,
            68.0,
            FONT,
            "start",
            "",
            &format!("not observable, held at 0: {}", c.fixed.join(", ")),
        );
    }
    svg::legend(
        &mut out,
        74.0,
        &[
            (svg::Marker::Dot(BEFORE), "nominal pose − truth".to_string()),
            (svg::Marker::Dot(AFTER), "corrected − truth".to_string()),
        ],
    );
    // one scale for every panel: the largest residual
    let span = c
        .positions
        .iter()
        .flat_map(|p| {
            [p.located_mm, p.corrected_mm]
                .into_iter()
                .flatten()
                .flat_map(move |q| [q.x - p.truth_mm.x, q.y - p.truth_mm.y, q.z - p.truth_mm.z])
        })
        .filter(|v| v.is_finite())
        .fold(0.5f64, |m, v| m.max(v.abs()))
        * 1.15;
    for (i, p) in c.positions.iter().enumerate() {
        let (col, row) = (i % cols, i / cols);
        let left = PLOT_LEFT + col as f64 * cell_w + 10.0;
        let y0 = top + row as f64 * cell_h;
        let _ = writeln!(
            out,
            "<g class=\"position\" data-label=\"{}\">",
            svg::esc(&p.label)
        );
        let caption = match (p.error_before_mm, p.error_after_mm) {
            (Some(b), Some(a)) => format!("{}: {} → {} mm", p.label, D(b, 2), D(a, 2)),
            _ => format!("{}: {}", p.label, p.status),
        };
        svg::text(
            &mut out,
            left,
            y0 + 14.0,
            FONT,
            "start",
            "",
            &svg::truncate(&caption, 34),
        );
        for (k, (name, axis)) in [("x, y", 1usize), ("x, z", 2usize)].into_iter().enumerate() {
            let f = Frame::equal_aspect(
                left,
                y0 + 24.0 + k as f64 * 125.0,
                cell_w - 30.0,
                110.0,
                110.0,
                (-span, span),
                (-span, span),
            );
            f.axes(
                &mut out,
                &format!("Δ{} (mm)", &name[..1]),
                &format!("Δ{}", &name[3..]),
                0.0,
            );
            let d = |q: crate::api::dto::Point3| {
                let dv = [q.x - p.truth_mm.x, q.y - p.truth_mm.y, q.z - p.truth_mm.z];
                (dv[0], dv[axis])
            };
            if let Some(q) = p.located_mm {
                arrow(&mut out, &f, (0.0, 0.0), d(q), BEFORE, "residual-before");
            }
            if let Some(q) = p.corrected_mm {
                arrow(&mut out, &f, (0.0, 0.0), d(q), AFTER, "residual-after");
            }
        }
        out.push_str("</g>\n");
    }
    svg::close(&mut out);
    out
}
