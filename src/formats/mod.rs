//! Parsers for the scan formats the field actually produces.
//!
//! Every parser here is pure: it takes the whole input as `&str` or `&[u8]`
//! and returns the engine's [`Rotation`](crate::engine::Rotation)s, or a [`FormatError`] that says
//! where the input is wrong. There is no IO and nothing async; the HTTP layer
//! reads the body and hands it in.
//!
//! | Format | Parser | Angles it returns |
//! |---|---|---|
//! | CSV capture (`z_mm,angle_deg,distance_mm[,quality][,rotation]`) | [`parse_csv`] | as written, in the `direction` the caller declares |
//! | RPLIDAR SDK `ultra_simple` console output (one rotation per turn, split where θ wraps, not at the `S` line: see [`ultra_simple`]) | [`parse_ultra_simple`] | as written: clockwise ([`AngleDirection::Cw`](crate::engine::AngleDirection::Cw)) |
//! | ROS `sensor_msgs/LaserScan` as rosbridge JSON | [`parse_rosbridge`] | converted from ROS (counter-clockwise radians) to degrees in the requested `direction` |
//!
//! All of them keep the capture conventions of
//! [`Rotation`](crate::engine::Rotation): distances in
//! millimetres, `0` for "no return", angles in degrees within `[0, 360]`.
//! None of them checks the engine's limits (layer count, samples per
//! rotation, maximum distance); [`Scan::validate`](crate::engine::Scan::validate)
//! does that once the caller has built the scan.

pub mod csv;
pub mod rosbridge;
pub mod ultra_simple;

pub use self::csv::parse_csv;
pub use self::rosbridge::parse_rosbridge;
pub use self::ultra_simple::parse_ultra_simple;

/// Why an input could not be parsed, and where.
///
/// * For the line-based formats (CSV, `ultra_simple`) `line` is the 1-based
///   physical line of the input, counting blank and header lines.
/// * For rosbridge JSON `line` is the 1-based number of the JSON message in
///   the stream (the first object is 1, the second 2, ...).
///
/// `column` names the field at fault when there is one: the CSV header name
/// (`"distance_mm"`), the `ultra_simple` key (`"theta"`, `"Dist"`, `"Q"`), or
/// the JSON path inside the message (`"op"`, `"msg.ranges"`,
/// `"msg.ranges[3]"`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FormatError {
    /// 1-based line (or, for rosbridge, message number).
    pub line: usize,
    /// The column or field at fault, if the error is about one.
    pub column: Option<String>,
    /// What is wrong, for a human.
    pub message: String,
}

impl FormatError {
    /// An error about the field `column` on `line`.
    pub(crate) fn at(line: usize, column: impl Into<String>, message: impl Into<String>) -> Self {
        FormatError {
            line,
            column: Some(column.into()),
            message: message.into(),
        }
    }

    /// An error about `line` as a whole.
    pub(crate) fn line(line: usize, message: impl Into<String>) -> Self {
        FormatError {
            line,
            column: None,
            message: message.into(),
        }
    }
}

impl std::fmt::Display for FormatError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.column {
            Some(c) => write!(f, "line {}, column `{}`: {}", self.line, c, self.message),
            None => write!(f, "line {}: {}", self.line, self.message),
        }
    }
}

impl std::error::Error for FormatError {}

/// The input without a leading UTF-8 byte-order mark.
pub(crate) fn strip_bom(text: &str) -> &str {
    text.strip_prefix('\u{feff}').unwrap_or(text)
}

/// Parses a finite float the way both text formats spell numbers.
///
/// Rust's `f64::from_str` also accepts `inf` and `NaN`; those are rejected
/// here, since no field of a capture may be non-finite.
pub(crate) fn parse_finite(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        Ok(_) => Err(format!("`{s}` is not a finite number")),
        Err(_) if s.is_empty() => Err("is empty; expected a number".to_string()),
        Err(_) => Err(format!("`{s}` is not a number")),
    }
}

/// Parses a scan angle in degrees: finite and within `[0, 360]`.
pub(crate) fn parse_angle_deg(s: &str) -> Result<f64, String> {
    let a = parse_finite(s)?;
    if (0.0..=360.0).contains(&a) {
        Ok(a + 0.0) // turns -0 into +0
    } else {
        Err(format!("{a} is outside [0, 360] degrees"))
    }
}

/// Parses a distance in millimetres: finite and not negative.
pub(crate) fn parse_distance_mm(s: &str) -> Result<f64, String> {
    let d = parse_finite(s)?;
    if d >= 0.0 {
        Ok(d + 0.0)
    } else {
        Err(format!("{d} is negative; use 0 for no return"))
    }
}

/// Parses a quality value: an integer in `0..=65535`.
pub(crate) fn parse_quality(s: &str) -> Result<u16, String> {
    s.parse::<u16>()
        .map_err(|_| format!("`{s}` is not an integer in 0..=65535"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::{AngleDirection, Rotation};
    use proptest::prelude::*;

    #[test]
    fn display_names_line_and_column() {
        let e = FormatError::at(3, "distance_mm", "`x` is not a number");
        assert_eq!(
            e.to_string(),
            "line 3, column `distance_mm`: `x` is not a number"
        );
        let e = FormatError::line(7, "has 2 fields");
        assert_eq!(e.to_string(), "line 7: has 2 fields");
        let boxed: Box<dyn std::error::Error> = Box::new(e);
        assert_eq!(boxed.to_string(), "line 7: has 2 fields");
    }

    #[test]
    fn shared_value_parsers() {
        assert_eq!(parse_finite("1e3"), Ok(1000.0));
        assert!(parse_finite("inf").is_err());
        assert!(parse_finite("NaN").is_err());
        assert!(parse_finite("").is_err());
        assert_eq!(parse_angle_deg("360"), Ok(360.0));
        assert_eq!(parse_angle_deg("-0").map(f64::is_sign_positive), Ok(true));
        assert!(parse_angle_deg("360.01").is_err());
        assert!(parse_distance_mm("-0.5").is_err());
        assert_eq!(parse_quality("65535"), Ok(65535));
        assert!(parse_quality("65536").is_err());
        assert!(parse_quality("4.0").is_err());
    }

    /// Every sample every parser returns keeps the capture conventions.
    fn assert_conventions(rotations: &[Rotation]) {
        for r in rotations {
            assert_eq!(r.angle_deg.len(), r.distance_mm.len());
            if let Some(q) = &r.quality {
                assert_eq!(q.len(), r.angle_deg.len());
            }
            for &a in &r.angle_deg {
                assert!(a.is_finite() && (0.0..=360.0).contains(&a), "angle {a}");
            }
            for &d in &r.distance_mm {
                assert!(d.is_finite() && d >= 0.0, "distance {d}");
            }
        }
    }

    fn run_all(text: &str) {
        for direction in [AngleDirection::Cw, AngleDirection::Ccw] {
            if let Ok(r) = parse_csv(text, direction) {
                assert_conventions(&r);
            }
            if let Ok(r) = parse_rosbridge(text.as_bytes(), 100.0, direction) {
                assert_conventions(&r);
            }
        }
        if let Ok(r) = parse_ultra_simple(text, 100.0) {
            assert_conventions(&r);
        }
    }

    /// Replaces, inserts or deletes one char at each (position, char) pair.
    fn mutate(base: &str, edits: &[(usize, char, u8)]) -> String {
        let mut chars: Vec<char> = base.chars().collect();
        for &(pos, c, op) in edits {
            let at = if chars.is_empty() {
                0
            } else {
                pos % chars.len()
            };
            match op % 3 {
                0 if !chars.is_empty() => chars[at] = c,
                1 => chars.insert(at, c),
                _ if !chars.is_empty() => {
                    chars.remove(at);
                }
                _ => chars.push(c),
            }
        }
        chars.into_iter().collect()
    }

    const CSV: &str = include_str!("../../tests/fixtures/formats/capture.csv");
    const ULTRA: &str = include_str!("../../tests/fixtures/formats/ultra_simple_sample.txt");
    const ROS: &str = include_str!("../../tests/fixtures/formats/rosbridge_laserscan.json");

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]

        #[test]
        fn arbitrary_text_never_panics(text in any::<String>()) {
            run_all(&text);
        }

        #[test]
        fn format_like_text_never_panics(
            text in "[ \t\r\nS:theta:Dist:Q:z_mmangle_degdistance_mmqualityrotation,0-9.eE+\\-{}\\[\\]\"nulinfNaIty]{0,300}"
        ) {
            run_all(&text);
        }

        #[test]
        fn arbitrary_bytes_never_panic_rosbridge(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
            if let Ok(r) = parse_rosbridge(&bytes, 0.0, AngleDirection::Cw) {
                assert_conventions(&r);
            }
        }

        #[test]
        fn mutated_fixtures_never_panic(
            which in 0usize..3,
            edits in proptest::collection::vec((any::<usize>(), any::<char>(), any::<u8>()), 1..8),
        ) {
            let base = [CSV, ULTRA, ROS][which];
            run_all(&mutate(base, &edits));
        }
    }
}
