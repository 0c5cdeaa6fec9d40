//! Hand-written SVG building blocks: number formatting that never prints a
//! non-finite value, XML escaping, an equal-aspect data frame, axis ticks and
//! legend swatches.

use std::fmt::{self, Write};

/// The width of every plot (px); everything is laid out in viewBox units.
pub(crate) const WIDTH: f64 = 800.0;
/// Left and right edges of a plot area.
pub(crate) const PLOT_LEFT: f64 = 70.0;
pub(crate) const PLOT_RIGHT: f64 = 770.0;
/// Font sizes (px): never below 12 so the plot reads at 800 px.
pub(crate) const FONT: f64 = 12.0;
pub(crate) const FONT_CAPTION: f64 = 13.0;
pub(crate) const FONT_TITLE: f64 = 15.0;

/// A number for an attribute, one decimal; a non-finite value prints as 0
/// (callers skip non-finite geometry; this is the last safety net).
pub(crate) struct P(pub f64);

impl fmt::Display for P {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let v = if self.0.is_finite() { self.0 } else { 0.0 };
        let r = (v * 10.0).round() / 10.0;
        if r == r.trunc() {
            write!(f, "{}", r as i64)
        } else {
            write!(f, "{r:.1}")
        }
    }
}

/// A number with a fixed number of decimals; non-finite prints as 0.
pub(crate) struct D(pub f64, pub usize);

impl fmt::Display for D {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let v = if self.0.is_finite() { self.0 } else { 0.0 };
        // no "-0.00"
        let s = format!("{:.*}", self.1, v);
        if s.starts_with('-') && s[1..].chars().all(|c| c == '0' || c == '.') {
            f.write_str(&s[1..])
        } else {
            f.write_str(&s)
        }
    }
}

/// A value for a caption: fixed decimals, or "n/a" when not finite.
pub(crate) fn val(x: f64, decimals: usize) -> String {
    if x.is_finite() {
        D(x, decimals).to_string()
    } else {
        "n/a".to_string()
    }
}

/// A signed value for a caption ("+0.12"), or "n/a".
pub(crate) fn signed(x: f64, decimals: usize) -> String {
    if x.is_finite() {
        let s = D(x, decimals).to_string();
        if s.starts_with('-') {
            s
        } else {
            format!("+{s}")
        }
    } else {
        "n/a".to_string()
    }
}

/// Escapes text for XML character data and attribute values.
pub(crate) fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            // characters XML 1.0 does not allow
            c if (c as u32) < 0x20 && !matches!(c, '\t' | '\n' | '\r') => out.push(' '),
            '\u{FFFE}' | '\u{FFFF}' => out.push(' '),
            c => out.push(c),
        }
    }
    out
}

/// At most `n` characters, with an ellipsis when cut.
pub(crate) fn truncate(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        let mut t: String = s.chars().take(n.saturating_sub(1)).collect();
        t.push('…');
        t
    }
}

/// Width of a text in px, roughly (sans-serif averages ~0.56 em).
pub(crate) fn text_width(s: &str, font: f64) -> f64 {
    s.chars().count() as f64 * font * 0.56
}

/// The document's opening: prolog, root element with width and viewBox.
pub(crate) fn open(out: &mut String, height: f64, title: &str) {
    let h = height.max(1.0).ceil();
    let _ = write!(
        out,
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n\
         <svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" \
         font-family=\"sans-serif\" font-size=\"{f}\" role=\"img\">\n<title>{t}</title>\n\
         <rect x=\"0\" y=\"0\" width=\"{w}\" height=\"{h}\" fill=\"#ffffff\"/>\n",
        w = WIDTH,
        h = h,
        f = FONT,
        t = esc(title),
    );
}

pub(crate) fn close(out: &mut String) {
    out.push_str("</svg>\n");
}

/// A text element. `anchor` is start, middle or end.
pub(crate) fn text(
    out: &mut String,
    x: f64,
    y: f64,
    size: f64,
    anchor: &str,
    extra: &str,
    s: &str,
) {
    let _ = writeln!(
        out,
        "<text x=\"{}\" y=\"{}\" font-size=\"{}\" text-anchor=\"{}\"{}{}{}>{}</text>",
        P(x),
        P(y),
        P(size.max(FONT)),
        anchor,
        if extra.contains("fill=") {
            ""
        } else {
            " fill=\"#222222\""
        },
        if extra.is_empty() { "" } else { " " },
        extra,
        esc(s)
    );
}

/// A rectangular data frame with equal scales on both axes: data (u, v)
/// maps to px with u to the right and v up.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Frame {
    pub left: f64,
    pub top: f64,
    pub width: f64,
    pub height: f64,
    pub u_min: f64,
    pub u_max: f64,
    pub v_min: f64,
    pub v_max: f64,
    /// px per mm on both axes.
    pub k: f64,
}

impl Frame {
    /// A frame `width` px wide, at most `max_h` and at least `min_h` tall,
    /// showing at least the data box [u0, u1] × [v0, v1] at equal scales.
    /// Degenerate or non-finite boxes get a default span.
    pub fn equal_aspect(
        left: f64,
        top: f64,
        width: f64,
        min_h: f64,
        max_h: f64,
        (u0, u1): (f64, f64),
        (v0, v1): (f64, f64),
    ) -> Frame {
        let fix = |a: f64, b: f64| -> (f64, f64) {
            let (a, b) = if a.is_finite() && b.is_finite() {
                (a.min(b), a.max(b))
            } else {
                (-1.0, 1.0)
            };
            if b - a < 1e-6 {
                let m = 0.5 * (a + b);
                (m - 1.0, m + 1.0)
            } else {
                (a, b)
            }
        };
        let (u0, u1) = fix(u0, u1);
        let (v0, v1) = fix(v0, v1);
        let k = (width / (u1 - u0)).min(max_h / (v1 - v0));
        let k = if k.is_finite() && k > 0.0 { k } else { 1.0 };
        let height = ((v1 - v0) * k).clamp(min_h, max_h);
        let (uc, vc) = (0.5 * (u0 + u1), 0.5 * (v0 + v1));
        let (hu, hv) = (0.5 * width / k, 0.5 * height / k);
        Frame {
            left,
            top,
            width,
            height,
            u_min: uc - hu,
            u_max: uc + hu,
            v_min: vc - hv,
            v_max: vc + hv,
            k,
        }
    }

    pub fn x(&self, u: f64) -> f64 {
        self.left + (u - self.u_min) * self.k
    }

    pub fn y(&self, v: f64) -> f64 {
        self.top + (self.v_max - v) * self.k
    }

    pub fn bottom(&self) -> f64 {
        self.top + self.height
    }

    pub fn right(&self) -> f64 {
        self.left + self.width
    }

    /// Whether a data point lies within the frame (with a margin in px).
    pub fn contains(&self, u: f64, v: f64, margin_px: f64) -> bool {
        let m = margin_px / self.k;
        u.is_finite()
            && v.is_finite()
            && u >= self.u_min - m
            && u <= self.u_max + m
            && v >= self.v_min - m
            && v <= self.v_max + m
    }

    /// A clip path for the frame.
    pub fn clip_path(&self, out: &mut String, id: &str) {
        let _ = writeln!(
            out,
            "<clipPath id=\"{id}\"><rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\"/></clipPath>",
            P(self.left),
            P(self.top),
            P(self.width),
            P(self.height)
        );
    }

    /// Background, grid, border, ticks with labels, axis titles.
    pub fn axes(&self, out: &mut String, u_title: &str, v_title: &str, u_origin: f64) {
        let _ = writeln!(
            out,
            "<rect class=\"plot-area\" x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"#fafafa\" stroke=\"none\"/>",
            P(self.left),
            P(self.top),
            P(self.width),
            P(self.height)
        );
        out.push_str("<g class=\"grid\" stroke=\"#e2e2e2\" stroke-width=\"1\">\n");
        let ut = ticks(
            self.u_min - u_origin,
            self.u_max - u_origin,
            (self.width / 80.0).max(2.0),
        );
        let vt = ticks(self.v_min, self.v_max, (self.height / 50.0).max(2.0));
        for &(t, _) in &ut {
            let x = self.x(t + u_origin);
            let _ = writeln!(
                out,
                "<line x1=\"{}\" y1=\"{}\" x2=\"{}\" y2=\"{}\"/>",
                P(x),
                P(self.top),
                P(x),
                P(self.bottom())
            );
        }
        for &(t, _) in &vt {
            let y = self.y(t);
            let _ = writeln!(
                out,
                "<line x1=\"{}\" y1=\"{}\" x2=\"{}\" y2=\"{}\"/>",
                P(self.left),
                P(y),
                P(self.right()),
                P(y)
            );
        }
        out.push_str("</g>\n");
        let _ = writeln!(
            out,
            "<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"none\" stroke=\"#666666\" stroke-width=\"1\"/>",
            P(self.left),
            P(self.top),
            P(self.width),
            P(self.height)
        );
        out.push_str("<g class=\"ticks\" stroke=\"#666666\" stroke-width=\"1\">\n");
        for &(t, _) in &ut {
            let x = self.x(t + u_origin);
            let _ = writeln!(
                out,
                "<line x1=\"{}\" y1=\"{}\" x2=\"{}\" y2=\"{}\"/>",
                P(x),
                P(self.bottom()),
                P(x),
                P(self.bottom() + 5.0)
            );
        }
        for &(t, _) in &vt {
            let y = self.y(t);
            let _ = writeln!(
                out,
                "<line x1=\"{}\" y1=\"{}\" x2=\"{}\" y2=\"{}\"/>",
                P(self.left - 5.0),
                P(y),
                P(self.left),
                P(y)
            );
        }
        out.push_str("</g>\n");
        for (t, label) in &ut {
            text(
                out,
                self.x(t + u_origin),
                self.bottom() + 18.0,
                FONT,
                "middle",
                "class=\"tick-label\"",
                label,
            );
        }
        for (t, label) in &vt {
            text(
                out,
                self.left - 8.0,
                self.y(*t) + 4.0,
                FONT,
                "end",
                "class=\"tick-label\"",
                label,
            );
        }
        text(
            out,
            self.left + 0.5 * self.width,
            self.bottom() + 36.0,
            FONT,
            "middle",
            "class=\"axis-title\"",
            u_title,
        );
        let (xv, yv) = (self.left - 52.0, self.top + 0.5 * self.height);
        let _ = writeln!(
            out,
            "<text class=\"axis-title\" x=\"{}\" y=\"{}\" font-size=\"{}\" text-anchor=\"middle\" fill=\"#222222\" transform=\"rotate(-90 {} {})\">{}</text>",
            P(xv),
            P(yv),
            P(FONT),
            P(xv),
            P(yv),
            esc(v_title)
        );
    }
}

/// "Nice" tick values within [lo, hi], about `target` of them, with labels.
pub(crate) fn ticks(lo: f64, hi: f64, target: f64) -> Vec<(f64, String)> {
    let span = hi - lo;
    if !(span.is_finite() && span > 0.0 && target.is_finite() && target >= 1.0) {
        return Vec::new();
    }
    let raw = span / target;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= 0.7 * raw)
        .unwrap_or(10.0 * mag);
    if !(step.is_finite() && step > 0.0) {
        return Vec::new();
    }
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10()).ceil().clamp(0.0, 6.0) as usize
    };
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    if last < first || last - first > 200 {
        return Vec::new();
    }
    (first..=last)
        .map(|i| {
            let v = i as f64 * step;
            (v, D(v, decimals).to_string())
        })
        .collect()
}

/// Clips the segment a–b to the box; None when it misses (Liang–Barsky).
pub(crate) fn clip_segment(
    a: (f64, f64),
    b: (f64, f64),
    (u0, u1): (f64, f64),
    (v0, v1): (f64, f64),
) -> Option<((f64, f64), (f64, f64))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let mut t0: f64 = 0.0;
    let mut t1: f64 = 1.0;
    for (p, q) in [
        (-dx, a.0 - u0),
        (dx, u1 - a.0),
        (-dy, a.1 - v0),
        (dy, v1 - a.1),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    if !(t0.is_finite() && t1.is_finite()) || t0 > t1 {
        return None;
    }
    Some((
        (a.0 + t0 * dx, a.1 + t0 * dy),
        (a.0 + t1 * dx, a.1 + t1 * dy),
    ))
}

/// Marker shapes, drawn centred at (x, y) px.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Marker {
    Dot(&'static str),
    Square(&'static str),
    Cross(&'static str),
    Diamond {
        filled: bool,
    },
    Line {
        color: &'static str,
        dash: bool,
        width: f64,
    },
    Ring(&'static str),
    Ellipse(&'static str),
    Plus(&'static str),
}

pub(crate) fn marker(out: &mut String, m: Marker, x: f64, y: f64) {
    match m {
        Marker::Dot(c) => {
            let _ = writeln!(
                out,
                "<circle cx=\"{}\" cy=\"{}\" r=\"2\" fill=\"{c}\"/>",
                P(x),
                P(y)
            );
        }
        Marker::Square(c) => {
            let _ = writeln!(
                out,
                "<rect x=\"{}\" y=\"{}\" width=\"3.5\" height=\"3.5\" fill=\"{c}\"/>",
                P(x - 1.75),
                P(y - 1.75)
            );
        }
        Marker::Cross(c) => {
            let _ = writeln!(
                out,
                "<path d=\"M{} {}l5 5m0 -5l-5 5\" stroke=\"{c}\" stroke-width=\"1.2\" fill=\"none\"/>",
                P(x - 2.5),
                P(y - 2.5)
            );
        }
        Marker::Diamond { filled } => {
            let _ = writeln!(
                out,
                "<path d=\"{}\" fill=\"{}\" stroke=\"#000000\" stroke-width=\"1.2\"/>",
                diamond(x, y, 4.5),
                if filled { "#000000" } else { "#ffffff" }
            );
        }
        Marker::Line { color, dash, width } => {
            let _ = writeln!(
                out,
                "<line x1=\"{}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"{color}\" stroke-width=\"{}\"{}/>",
                P(x - 9.0),
                P(y),
                P(x + 9.0),
                P(y),
                P(width),
                if dash { " stroke-dasharray=\"5 3\"" } else { "" }
            );
        }
        Marker::Ring(c) => {
            let _ = writeln!(
                out,
                "<circle cx=\"{}\" cy=\"{}\" r=\"5\" fill=\"none\" stroke=\"{c}\" stroke-width=\"1.5\"/>",
                P(x),
                P(y)
            );
        }
        Marker::Ellipse(c) => {
            let _ = writeln!(
                out,
                "<ellipse cx=\"{}\" cy=\"{}\" rx=\"8\" ry=\"4\" fill=\"{c}\" fill-opacity=\"0.25\" stroke=\"{c}\" stroke-width=\"1.2\"/>",
                P(x),
                P(y)
            );
        }
        Marker::Plus(c) => {
            let _ = writeln!(
                out,
                "<path d=\"M{} {}h12M{} {}v12\" stroke=\"{c}\" stroke-width=\"1.5\" fill=\"none\"/>",
                P(x - 6.0),
                P(y),
                P(x),
                P(y - 6.0)
            );
        }
    }
}

/// The path of a diamond of half-diagonal `r` px.
pub(crate) fn diamond(x: f64, y: f64, r: f64) -> String {
    format!(
        "M{} {}L{} {}L{} {}L{} {}Z",
        P(x),
        P(y - r),
        P(x + r),
        P(y),
        P(x),
        P(y + r),
        P(x - r),
        P(y)
    )
}

/// A legend laid out in rows within [PLOT_LEFT, PLOT_RIGHT]; returns the y
/// below it.
pub(crate) fn legend(out: &mut String, top: f64, items: &[(Marker, String)]) -> f64 {
    if items.is_empty() {
        return top;
    }
    out.push_str("<g class=\"legend\">\n");
    let row_h = 20.0;
    let (mut x, mut y) = (PLOT_LEFT, top + 10.0);
    for (m, label) in items {
        let w = 26.0 + text_width(label, FONT) + 18.0;
        if x + w > PLOT_RIGHT && x > PLOT_LEFT {
            x = PLOT_LEFT;
            y += row_h;
        }
        marker(out, *m, x + 9.0, y);
        text(out, x + 24.0, y + 4.0, FONT, "start", "", label);
        x += w;
    }
    out.push_str("</g>\n");
    y + row_h - 4.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_are_always_finite_text() {
        assert_eq!(P(f64::NAN).to_string(), "0");
        assert_eq!(P(f64::INFINITY).to_string(), "0");
        assert_eq!(P(1.25).to_string(), "1.3");
        assert_eq!(P(2.0).to_string(), "2");
        assert_eq!(D(-0.0001, 2).to_string(), "0.00");
        assert_eq!(D(-1.5, 2).to_string(), "-1.50");
        assert_eq!(val(f64::NAN, 2), "n/a");
        assert_eq!(signed(0.25, 2), "+0.25");
    }

    #[test]
    fn escapes_markup() {
        assert_eq!(
            esc("a<b & \"c\" 'd'>"),
            "a&lt;b &amp; &quot;c&quot; &apos;d&apos;&gt;"
        );
        assert_eq!(esc("x\u{1}y"), "x y");
    }

    #[test]
    fn ticks_are_nice_and_guarded() {
        let t = ticks(-90.0, 90.0, 8.0);
        assert!(t.iter().any(|(v, l)| *v == 0.0 && l == "0"));
        let step = t[1].0 - t[0].0;
        assert!(step > 0.0 && t.windows(2).all(|w| (w[1].0 - w[0].0 - step).abs() < 1e-9));
        assert!(ticks(f64::NAN, 1.0, 5.0).is_empty());
        assert!(ticks(1.0, 1.0, 5.0).is_empty());
        let t = ticks(0.0, 0.5, 5.0);
        assert_eq!(t[1].1, "0.1");
    }

    #[test]
    fn frames_keep_equal_scales_and_survive_degenerate_boxes() {
        let f = Frame::equal_aspect(0.0, 0.0, 700.0, 100.0, 400.0, (-90.0, 90.0), (140.0, 200.0));
        assert!((f.x(90.0) - f.x(-90.0) - 180.0 * f.k).abs() < 1e-9);
        assert!(f.contains(0.0, 170.0, 0.0));
        let g = Frame::equal_aspect(0.0, 0.0, 700.0, 100.0, 400.0, (f64::NAN, 1.0), (3.0, 3.0));
        assert!(g.k.is_finite() && g.k > 0.0 && g.height >= 100.0);
    }

    #[test]
    fn clipping_segments() {
        let c = clip_segment((-10.0, 0.0), (10.0, 0.0), (-1.0, 1.0), (-1.0, 1.0)).unwrap();
        assert_eq!(c, ((-1.0, 0.0), (1.0, 0.0)));
        assert!(clip_segment((-10.0, 5.0), (10.0, 5.0), (-1.0, 1.0), (-1.0, 1.0)).is_none());
    }
}
