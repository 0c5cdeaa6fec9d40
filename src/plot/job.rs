//! The plot of a multi-position job: every position's centre in the port
//! plane with its 1-sigma error bars, the fused centre, the truth, and a
//! table of the positions and their errors.

use super::svg::{
    self, legend, text, val, Frame, Marker, D, FONT, FONT_CAPTION, FONT_TITLE, P, PLOT_LEFT,
    PLOT_RIGHT,
};
use serde_json::Value;
use std::fmt::Write;

const BLUE: &str = "#1f77b4";
const GREEN: &str = "#2ca02c";
const RED: &str = "#d62728";

type V3 = [f64; 3];

fn xyz(v: Option<&Value>) -> Option<V3> {
    let v = v?;
    let c = [
        v.get("x")?.as_f64()?,
        v.get("y")?.as_f64()?,
        v.get("z")?.as_f64()?,
    ];
    c.iter().all(|x| x.is_finite()).then_some(c)
}

fn num(v: Option<&Value>) -> f64 {
    v.and_then(Value::as_f64).unwrap_or(f64::NAN)
}

fn label_of(v: Option<&Value>, index: usize) -> String {
    match v {
        Some(Value::String(s)) => s.clone(),
        Some(Value::Null) | None => index.to_string(),
        Some(v) => v.to_string(),
    }
}

/// One position of the job as the plot needs it.
#[derive(Debug, Clone)]
struct Position {
    label: String,
    status: String,
    /// The located centre, when the position has a result with one.
    centre: Option<V3>,
    normal: Option<V3>,
    uncertainty: f64,
    confidence: f64,
    /// Why there is no result.
    note: String,
}

fn positions(job: &Value) -> Vec<Position> {
    let Some(list) = job.get("positions").and_then(Value::as_array) else {
        return Vec::new();
    };
    list.iter()
        .enumerate()
        .map(|(i, p)| {
            let result = p.get("result").filter(|r| r.is_object());
            let centre = result.and_then(|r| xyz(r.get("center_mm")));
            let status = p
                .get("status")
                .and_then(Value::as_str)
                .unwrap_or(if centre.is_some() {
                    "succeeded"
                } else {
                    "failed"
                })
                .to_string();
            let err = p.get("error");
            let note = err
                .and_then(|e| {
                    e.get("title")
                        .or_else(|| e.get("detail"))
                        .and_then(Value::as_str)
                        .map(str::to_string)
                        .or_else(|| e.as_str().map(str::to_string))
                })
                .unwrap_or_default();
            Position {
                label: label_of(p.get("label"), i),
                status,
                centre,
                normal: result.and_then(|r| xyz(r.get("normal"))),
                uncertainty: num(result.and_then(|r| r.get("uncertainty_mm"))),
                confidence: num(result.and_then(|r| r.get("confidence"))),
                note,
            }
        })
        .collect()
}

/// "not found", "failed", or what the status says.
fn status_text(p: &Position) -> String {
    if p.centre.is_some() {
        return "located".to_string();
    }
    match p.status.as_str() {
        "not_found" => "not found".to_string(),
        "succeeded" => "no centre".to_string(),
        "failed" | "" => "failed".to_string(),
        other => other.replace('_', " "),
    }
}

/// The horizontal wall tangent of a normal, or None.
fn tangent(n: V3) -> Option<V3> {
    let h = (n[0] * n[0] + n[1] * n[1]).sqrt();
    (h.is_finite() && h > 1e-9).then(|| [-n[1] / h, n[0] / h, 0.0])
}

/// The SVG of a job: positions' centres in the port plane (along the wall
/// from the first result's normal, and z) with 1-sigma error bars, the
/// fused centre, the truth when the job has `truth_mm`, and a table.
///
/// Accepts the job result (`positions`, `fused`, `metrics`, `truth_mm`), or
/// a job document holding it under `result`.
pub fn job_svg(job: &Value) -> String {
    let inner = if job.get("positions").is_none() {
        job.get("result")
            .filter(|r| r.get("positions").is_some())
            .unwrap_or(job)
    } else {
        job
    };
    let truth = xyz(inner.get("truth_mm"))
        .or_else(|| xyz(job.get("truth_mm")))
        .or_else(|| xyz(job.pointer("/request/truth_mm")));
    let fused = inner.get("fused").filter(|f| f.is_object());
    let fused_c = fused.and_then(|f| xyz(f.get("center_mm")));
    let fused_u = num(fused.and_then(|f| f.get("uncertainty_mm")));
    let fused_conf = num(fused.and_then(|f| f.get("confidence")));
    let metrics = inner.get("metrics").filter(|m| m.is_object());
    let pos = positions(inner);

    let mut body = String::with_capacity(32 * 1024);
    let title = match job.get("id").and_then(Value::as_str) {
        Some(id) => format!(
            "Job {} · {} position{}",
            svg::truncate(id, 40),
            pos.len(),
            if pos.len() == 1 { "" } else { "s" }
        ),
        None => format!(
            "Job · {} position{}",
            pos.len(),
            if pos.len() == 1 { "" } else { "s" }
        ),
    };
    text(
        &mut body,
        400.0,
        28.0,
        FONT_TITLE + 3.0,
        "middle",
        "font-weight=\"bold\" class=\"title\"",
        &title,
    );

    // the port plane: the first result's normal; the origin: truth, fused, or the first centre
    let t = pos
        .iter()
        .filter(|p| p.centre.is_some())
        .find_map(|p| p.normal.and_then(tangent))
        .unwrap_or([1.0, 0.0, 0.0]);
    let first = pos.iter().find_map(|p| p.centre);
    let (origin, origin_name) = match (truth, fused_c, first) {
        (Some(o), _, _) => (Some(o), "the truth"),
        (None, Some(o), _) => (Some(o), "the fused centre"),
        (None, None, Some(o)) => (Some(o), "the first centre"),
        _ => (None, ""),
    };
    let along = |c: V3| -> f64 {
        let o = origin.unwrap_or([0.0; 3]);
        (c[0] - o[0]) * t[0] + (c[1] - o[1]) * t[1] + (c[2] - o[2]) * t[2]
    };

    text(
        &mut body,
        PLOT_LEFT - 50.0,
        56.0,
        FONT_CAPTION + 1.0,
        "start",
        "font-weight=\"bold\"",
        "Centres in the port plane (1σ error bars)",
    );
    let mut bu = (f64::INFINITY, f64::NEG_INFINITY);
    let mut bv = (f64::INFINITY, f64::NEG_INFINITY);
    let mut grow = |c: V3, e: f64| {
        let (s, z) = (along(c), c[2]);
        let e = if e.is_finite() && e > 0.0 { e } else { 0.0 };
        if s.is_finite() && z.is_finite() {
            bu = (bu.0.min(s - e), bu.1.max(s + e));
            bv = (bv.0.min(z - e), bv.1.max(z + e));
        }
    };
    for p in &pos {
        if let Some(c) = p.centre {
            grow(c, p.uncertainty);
        }
    }
    if let Some(c) = fused_c {
        grow(c, fused_u);
    }
    if let Some(c) = truth {
        grow(c, 0.0);
    }
    let span = (bu.1 - bu.0).max(bv.1 - bv.0);
    let pad = if span.is_finite() {
        (0.15 * span).max(0.5)
    } else {
        1.0
    };
    let f = Frame::equal_aspect(
        PLOT_LEFT,
        70.0,
        PLOT_RIGHT - PLOT_LEFT,
        220.0,
        360.0,
        (bu.0 - pad, bu.1 + pad),
        (bv.0 - pad, bv.1 + pad),
    );
    let _ = writeln!(
        body,
        "<g id=\"job-panel\" class=\"panel\" data-px-per-mm=\"{}\">",
        D(f.k, 6)
    );
    f.clip_path(&mut body, "clip-job");
    let u_title = if origin.is_some() {
        format!("along the wall from {origin_name} (mm)")
    } else {
        "along the wall (mm)".to_string()
    };
    f.axes(&mut body, &u_title, "z (mm)", 0.0);
    body.push_str("<g clip-path=\"url(#clip-job)\">\n");
    if origin.is_none() {
        text(
            &mut body,
            400.0,
            f.top + 0.5 * f.height,
            FONT_CAPTION,
            "middle",
            "",
            "no position was located",
        );
    }

    let error_bars = |out: &mut String, s: f64, z: f64, e: f64, color: &str| {
        if !(e.is_finite() && e > 0.0) {
            return;
        }
        let (x, y) = (f.x(s), f.y(z));
        let (dx, dy) = (e * f.k, e * f.k);
        let _ = writeln!(
            out,
            "<path class=\"error-bar\" d=\"M{} {}H{}M{} {}V{}M{} {}v8M{} {}v8M{} {}h8M{} {}h8\" stroke=\"{color}\" stroke-width=\"1.2\" fill=\"none\"/>",
            P(x - dx), P(y), P(x + dx),
            P(x), P(y - dy), P(y + dy),
            P(x - dx), P(y - 4.0),
            P(x + dx), P(y - 4.0),
            P(x - 4.0), P(y - dy),
            P(x - 4.0), P(y + dy),
        );
    };

    for p in &pos {
        let Some(c) = p.centre else { continue };
        let (s, z) = (along(c), c[2]);
        if !(s.is_finite() && z.is_finite()) {
            continue;
        }
        let _ = writeln!(
            body,
            "<g class=\"position\" data-label=\"{}\" data-s-mm=\"{}\" data-z-mm=\"{}\">",
            svg::esc(&p.label),
            D(s, 3),
            D(z, 3)
        );
        error_bars(&mut body, s, z, p.uncertainty, BLUE);
        let _ = writeln!(
            body,
            "<circle cx=\"{}\" cy=\"{}\" r=\"4\" fill=\"{BLUE}\"/>",
            P(f.x(s)),
            P(f.y(z))
        );
        text(
            &mut body,
            f.x(s) + 8.0,
            f.y(z) - 8.0,
            FONT,
            "start",
            "stroke=\"#ffffff\" stroke-width=\"3\" paint-order=\"stroke\"",
            &svg::truncate(&p.label, 24),
        );
        body.push_str("</g>\n");
    }
    if let Some(c) = fused_c {
        let (s, z) = (along(c), c[2]);
        let _ = writeln!(
            body,
            "<g class=\"fused\" id=\"fused\" data-s-mm=\"{}\" data-z-mm=\"{}\">",
            D(s, 3),
            D(z, 3)
        );
        error_bars(&mut body, s, z, fused_u, GREEN);
        let _ = writeln!(
            body,
            "<path d=\"{}\" fill=\"{GREEN}\" stroke=\"#000000\" stroke-width=\"1\"/>",
            svg::diamond(f.x(s), f.y(z), 7.0)
        );
        body.push_str("</g>\n");
    }
    if let Some(c) = truth {
        let (s, z) = (along(c), c[2]);
        let (x, y) = (f.x(s), f.y(z));
        let _ = writeln!(
            body,
            "<g class=\"truth\" id=\"truth\" data-s-mm=\"{}\" data-z-mm=\"{}\"><circle cx=\"{}\" cy=\"{}\" r=\"7\" fill=\"none\" stroke=\"{RED}\" stroke-width=\"1.6\"/><path d=\"M{} {}h20M{} {}v20\" stroke=\"{RED}\" stroke-width=\"1.2\"/></g>",
            D(s, 3),
            D(z, 3),
            P(x),
            P(y),
            P(x - 10.0),
            P(y),
            P(x),
            P(y - 10.0)
        );
    }
    body.push_str("</g>\n</g>\n");

    let mut items = vec![(Marker::Dot(BLUE), "position centre ± 1σ".to_string())];
    if fused_c.is_some() {
        items.push((
            Marker::Diamond { filled: true },
            "fused centre ± 1σ (green)".to_string(),
        ));
    }
    if truth.is_some() {
        items.push((Marker::Ring(RED), "truth".to_string()));
    }
    let mut y = legend(&mut body, f.bottom() + 48.0, &items);

    // the table
    y += 20.0;
    let per: Vec<&Value> = metrics
        .and_then(|m| m.get("per_position"))
        .and_then(Value::as_array)
        .map(|a| a.iter().collect())
        .unwrap_or_default();
    let mut taken = vec![false; per.len()];
    let cols: [(f64, &str, &str); 8] = [
        (PLOT_LEFT - 50.0, "start", "position"),
        (205.0, "start", "status"),
        (350.0, "end", "along (mm)"),
        (420.0, "end", "z (mm)"),
        (480.0, "end", "1σ (mm)"),
        (570.0, "end", "confidence"),
        (665.0, "end", "error (mm)"),
        (775.0, "end", "3D error (mm)"),
    ];
    body.push_str("<g id=\"positions-table\" class=\"table\">\n");
    for (x, anchor, h) in cols {
        text(&mut body, x, y, FONT, anchor, "font-weight=\"bold\"", h);
    }
    let _ = writeln!(
        body,
        "<line x1=\"{}\" y1=\"{}\" x2=\"780\" y2=\"{}\" stroke=\"#666666\"/>",
        P(PLOT_LEFT - 50.0),
        P(y + 5.0),
        P(y + 5.0)
    );
    y += 22.0;
    for p in &pos {
        // this position's error figures: the first unused entry with its label
        let m = per.iter().enumerate().find(|(i, e)| {
            !taken[*i]
                && e.get("label").map(|l| label_of(Some(l), usize::MAX)) == Some(p.label.clone())
        });
        let (err, err3) = match m {
            Some((i, e)) if p.centre.is_some() => {
                taken[i] = true;
                (num(e.get("error_mm")), num(e.get("error_3d_mm")))
            }
            _ => (f64::NAN, f64::NAN),
        };
        let _ = writeln!(
            body,
            "<g class=\"table-row\" data-label=\"{}\" data-status=\"{}\">",
            svg::esc(&p.label),
            svg::esc(&status_text(p))
        );
        text(
            &mut body,
            cols[0].0,
            y,
            FONT,
            "start",
            "",
            &svg::truncate(&p.label, 22),
        );
        text(&mut body, cols[1].0, y, FONT, "start", "", &status_text(p));
        match p.centre {
            Some(c) => {
                let cells = [
                    val(along(c), 2),
                    val(c[2], 2),
                    val(p.uncertainty, 2),
                    if p.confidence.is_finite() {
                        format!("{} %", val(100.0 * p.confidence, 1))
                    } else {
                        "n/a".to_string()
                    },
                    if err.is_finite() {
                        val(err, 2)
                    } else {
                        "—".to_string()
                    },
                    if err3.is_finite() {
                        val(err3, 2)
                    } else {
                        "—".to_string()
                    },
                ];
                for (k, cell) in cells.iter().enumerate() {
                    text(&mut body, cols[k + 2].0, y, FONT, "end", "", cell);
                }
            }
            None => {
                let note = if p.note.is_empty() {
                    "—".to_string()
                } else {
                    svg::truncate(&p.note, 60)
                };
                text(
                    &mut body,
                    290.0,
                    y,
                    FONT,
                    "start",
                    "fill=\"#666666\"",
                    &note,
                );
            }
        }
        body.push_str("</g>\n");
        y += 19.0;
    }
    if pos.is_empty() {
        text(
            &mut body,
            cols[0].0,
            y,
            FONT,
            "start",
            "",
            "the job has no positions",
        );
        y += 19.0;
    }
    body.push_str("</g>\n");

    // summary
    y += 10.0;
    let mut lines = Vec::new();
    lines.push(match fused_c {
        Some(c) => format!(
            "Fused centre: x = {} mm, y = {} mm, z = {} mm · uncertainty {} mm · confidence {}",
            val(c[0], 2),
            val(c[1], 2),
            val(c[2], 2),
            val(fused_u, 2),
            if fused_conf.is_finite() {
                format!("{} %", val(100.0 * fused_conf, 2))
            } else {
                "n/a".to_string()
            }
        ),
        None => "Fused centre: none".to_string(),
    });
    if let Some(c) = truth {
        lines.push(format!(
            "Truth: x = {} mm, y = {} mm, z = {} mm",
            val(c[0], 2),
            val(c[1], 2),
            val(c[2], 2)
        ));
    }
    if let Some(m) = metrics {
        lines.push(format!(
            "MAE {} mm · RMSE {} mm · RMSE 3D {} mm (errors in the port plane against the truth)",
            val(num(m.get("mae_mm")), 2),
            val(num(m.get("rmse_mm")), 2),
            val(num(m.get("rmse_3d_mm")), 2)
        ));
    }
    body.push_str("<g id=\"summary\" class=\"caption\">\n");
    for l in &lines {
        text(&mut body, PLOT_LEFT - 50.0, y, FONT_CAPTION, "start", "", l);
        y += FONT_CAPTION + 7.0;
    }
    body.push_str("</g>\n");

    let mut out = String::with_capacity(body.len() + 512);
    svg::open(&mut out, y + 10.0, &title);
    out.push_str(&body);
    svg::close(&mut out);
    out
}
