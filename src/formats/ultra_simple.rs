//! The console output of the RPLIDAR SDK's `ultra_simple` example.
//!
//! The SDK prints a few header lines, then one line per sample with
//! `printf("%s theta: %03.2f Dist: %08.2f Q: %d \n", sync ? "S " : "  ", ...)`:
//!
//! ```text
//! Ultra simple LIDAR data grabber for SLAMTEC LIDAR.
//! Version: 2.1.0
//! SLAMTEC Lidar health status : 0
//! S  theta: 0.28 Dist: 00412.50 Q: 47
//!    theta: 1.30 Dist: 00410.75 Q: 47
//!    theta: 2.33 Dist: 00000.00 Q: 0
//! ```
//!
//! A sample line is one whose first word is `theta:` (or `S` and then
//! `theta:`). Every other line (the banner, the serial number, health
//! status, blank lines) is skipped.
//!
//! **Rotations are split where θ wraps, not at the `S` line.** The `S` is
//! the scanner's sync flag (it passed its 0° mark), but `ultra_simple` sorts
//! each grabbed batch by angle (`ascendScanData()`) before printing, so the
//! flagged sample is printed at its sorted angle (θ ≈ 354° in a real A1
//! capture, 13–14 lines before the batch ends), not first. A batch, one
//! turn, ends where θ falls back by more than half a turn; the `S` flag is
//! read and checked, and otherwise ignored. Angles are RPLIDAR's own:
//! clockwise degrees; `Dist` is in millimetres, `0` for no return; `Q` is the
//! quality.

use super::{parse_angle_deg, parse_distance_mm, parse_quality, strip_bom, FormatError};
use crate::engine::Rotation;

/// Parses `ultra_simple` output into rotations at height `z_mm`.
///
/// A sample whose θ is more than 180° below the previous one's starts a new
/// rotation (the wrap from `359.xx` or `360.00` to `0.xx`); the first sample
/// starts the first one, so a capture that began mid-turn gives a partial
/// first rotation. Angles are returned as printed, so they are clockwise
/// ([`AngleDirection::Cw`](crate::engine::AngleDirection::Cw)). Every rotation carries the `Q` values as its
/// quality. Non-sample lines are skipped, so output with no samples gives no
/// rotations. CRLF line ends and a UTF-8 byte-order mark are accepted.
///
/// # Errors
///
/// A sample line that does not read `theta: <deg> Dist: <mm> Q: <int>` is an
/// error naming its 1-based line and the field at fault (`"theta"`, `"Dist"`
/// or `"Q"`, or none for trailing text): a value that is not a finite number,
/// an angle outside `[0, 360]`, a negative distance, a quality outside
/// `0..=65535`, or a missing or misspelt key. A capture cut off in the middle
/// of a line is such an error too; trim the last line.
pub fn parse_ultra_simple(text: &str, z_mm: f64) -> Result<Vec<Rotation>, FormatError> {
    let mut rotations: Vec<Rotation> = Vec::new();
    let mut prev_theta = f64::NEG_INFINITY;
    for (i, line) in strip_bom(text).lines().enumerate() {
        let line_no = i + 1;
        let Some(sample) = parse_line(line_no, line)? else {
            continue;
        };
        let wraps = sample.theta_deg < prev_theta - 180.0;
        prev_theta = sample.theta_deg;
        if wraps || rotations.is_empty() {
            rotations.push(Rotation {
                z_mm,
                angle_deg: Vec::new(),
                distance_mm: Vec::new(),
                quality: Some(Vec::new()),
            });
        }
        let r = rotations.last_mut().expect("a rotation was pushed above");
        r.angle_deg.push(sample.theta_deg);
        r.distance_mm.push(sample.dist_mm);
        r.quality.get_or_insert_with(Vec::new).push(sample.quality);
    }
    Ok(rotations)
}

/// One sample line (its `S` flag is accepted and not kept: see the module
/// docs).
struct Sample {
    theta_deg: f64,
    dist_mm: f64,
    quality: u16,
}

/// The sample on `line`, `None` if it is not a sample line.
fn parse_line(line_no: usize, line: &str) -> Result<Option<Sample>, FormatError> {
    let mut words = line.split_whitespace().peekable();
    words.next_if_eq(&"S");
    if !words.peek().is_some_and(|w| w.starts_with("theta:")) {
        return Ok(None);
    }
    let theta = field(line_no, &mut words, "theta")?;
    let theta_deg = parse_angle_deg(theta).map_err(|m| FormatError::at(line_no, "theta", m))?;
    let dist = field(line_no, &mut words, "Dist")?;
    let dist_mm = parse_distance_mm(dist).map_err(|m| FormatError::at(line_no, "Dist", m))?;
    let q = field(line_no, &mut words, "Q")?;
    let quality = parse_quality(q).map_err(|m| FormatError::at(line_no, "Q", m))?;
    if let Some(extra) = words.next() {
        return Err(FormatError::line(
            line_no,
            format!("unexpected `{extra}` after the Q value"),
        ));
    }
    Ok(Some(Sample {
        theta_deg,
        dist_mm,
        quality,
    }))
}

/// The value after `key:`, written either as `key: value` or `key:value`.
fn field<'a>(
    line_no: usize,
    words: &mut impl Iterator<Item = &'a str>,
    key: &str,
) -> Result<&'a str, FormatError> {
    let missing = || FormatError::at(line_no, key, format!("missing `{key}:` value"));
    let word = words.next().ok_or_else(missing)?;
    match word.strip_prefix(key).and_then(|w| w.strip_prefix(':')) {
        Some("") => words.next().ok_or_else(missing),
        Some(value) => Ok(value),
        None => Err(FormatError::at(
            line_no,
            key,
            format!("expected `{key}:`, found `{word}`"),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SAMPLE: &str = include_str!("../../tests/fixtures/formats/ultra_simple_sample.txt");

    fn err(text: &str) -> FormatError {
        parse_ultra_simple(text, 0.0).unwrap_err()
    }

    #[test]
    fn fixture_splits_where_theta_wraps() {
        let r = parse_ultra_simple(SAMPLE, 250.0).unwrap();
        assert_eq!(r.len(), 2);
        assert!(r.iter().all(|r| r.z_mm == 250.0));
        assert_eq!(r[0].len(), 20);
        assert_eq!(r[1].len(), 20);
        // First rotation: starts at the first S line, wraps at 359.98.
        assert_eq!(r[0].angle_deg[..3], [0.28, 1.30, 2.33]);
        assert_eq!(r[0].distance_mm[..3], [412.5, 410.75, 0.0]);
        assert_eq!(r[0].quality.as_ref().unwrap()[..3], [47, 47, 0]);
        assert_eq!(r[0].angle_deg.last(), Some(&359.98));
        assert_eq!(r[0].distance_mm.last(), Some(&412.25));
        // Second rotation: from the second S line to the end, ends at 360.00.
        assert_eq!(r[1].angle_deg[0], 0.59);
        assert_eq!(r[1].distance_mm[0], 413.0);
        assert_eq!(r[1].quality.as_ref().unwrap()[0], 47);
        assert_eq!(r[1].angle_deg.last(), Some(&360.0));
        assert_eq!(r[1].distance_mm.last(), Some(&412.5));
        // A no-return sample keeps its place with distance 0 and quality 0.
        let i = r[1].angle_deg.iter().position(|&a| a == 90.41).unwrap();
        assert_eq!(
            (r[1].distance_mm[i], r[1].quality.as_ref().unwrap()[i]),
            (0.0, 0)
        );
        assert_eq!(r[1].range(i), None);
    }

    #[test]
    fn samples_before_the_first_sync_form_a_partial_rotation() {
        let text = "Version: 2.1.0\r\n   theta: 358.50 Dist: 00500.00 Q: 40 \r\n   theta: 359.98 Dist: 00501.00 Q: 41 \r\nS  theta: 0.31 Dist: 00502.00 Q: 42 \r\n   theta: 1.33 Dist: 00503.00 Q: 43 \r\n";
        let r = parse_ultra_simple(text, 7.0).unwrap();
        assert_eq!(r.len(), 2);
        assert_eq!(r[0].angle_deg, vec![358.5, 359.98]);
        assert_eq!(r[0].distance_mm, vec![500.0, 501.0]);
        assert_eq!(r[0].quality, Some(vec![40, 41]));
        assert_eq!(r[1].angle_deg, vec![0.31, 1.33]);
        assert_eq!(r[1].quality, Some(vec![42, 43]));
    }

    /// Real output: the batch is sorted, so the `S` sample sits near 354°,
    /// a dozen lines before the wrap. The turn ends at the wrap.
    #[test]
    fn a_sync_line_inside_a_sorted_batch_does_not_split_it() {
        let text = "   theta: 352.10 Dist: 00600.00 Q: 47 \nS  theta: 353.80 Dist: 00601.00 Q: 47 \n   theta: 359.70 Dist: 00602.00 Q: 47 \n   theta: 0.20 Dist: 00603.00 Q: 47 \n   theta: 1.10 Dist: 00604.00 Q: 47 \nS  theta: 353.90 Dist: 00605.00 Q: 47 \n   theta: 0.40 Dist: 00606.00 Q: 47 \n";
        let r = parse_ultra_simple(text, 0.0).unwrap();
        let turns: Vec<&[f64]> = r.iter().map(|r| &r.angle_deg[..]).collect();
        assert_eq!(
            turns,
            vec![&[352.1, 353.8, 359.7][..], &[0.2, 1.1, 353.9], &[0.4]]
        );
    }

    #[test]
    fn compact_spacing_and_bom_are_accepted() {
        let r = parse_ultra_simple(
            "\u{feff}S theta:10.5 Dist:100 Q:3\ntheta: 11 Dist: 0 Q: 0",
            1.0,
        )
        .unwrap();
        assert_eq!(r.len(), 1);
        assert_eq!(r[0].angle_deg, vec![10.5, 11.0]);
        assert_eq!(r[0].distance_mm, vec![100.0, 0.0]);
        assert_eq!(r[0].quality, Some(vec![3, 0]));
    }

    #[test]
    fn header_only_gives_no_rotations() {
        let header = SAMPLE
            .lines()
            .take_while(|l| !l.contains("theta:"))
            .collect::<Vec<_>>()
            .join("\n");
        assert!(header.contains("S/N"));
        assert_eq!(parse_ultra_simple(&header, 0.0).unwrap(), vec![]);
        assert_eq!(parse_ultra_simple("", 0.0).unwrap(), vec![]);
    }

    #[test]
    fn malformed_sample_lines_name_line_and_field() {
        let head = "Version: 2.1.0\nS  theta: 0.28 Dist: 00412.50 Q: 47 \n";
        let cases: &[(&str, Option<&str>)] = &[
            ("   theta: abc Dist: 00412.50 Q: 47", Some("theta")),
            ("   theta: 360.01 Dist: 00412.50 Q: 47", Some("theta")),
            ("   theta: nan Dist: 00412.50 Q: 47", Some("theta")),
            ("   theta:", Some("theta")),
            ("   theta: 1.0", Some("Dist")),
            ("   theta: 1.0 Dist: 004", Some("Q")),
            ("   theta: 1.0 Dist: -1 Q: 4", Some("Dist")),
            ("   theta: 1.0 dist: 1 Q: 4", Some("Dist")),
            ("   theta: 1.0 Dist: inf Q: 4", Some("Dist")),
            ("   theta: 1.0 Dist: 1 Q: 70000", Some("Q")),
            ("   theta: 1.0 Dist: 1 Q: 4.5", Some("Q")),
            ("S  theta: 1.0 Dist: 1 Quality: 4", Some("Q")),
            ("   theta: 1.0 Dist: 1 Q: 4 extra", None),
        ];
        for &(bad, column) in cases {
            let e = err(&format!("{head}{bad}\n   theta: 2.0 Dist: 1 Q: 4\n"));
            assert_eq!((e.line, e.column.as_deref()), (3, column), "{bad:?}: {e}");
        }
        let e = err(&format!("{head}   theta: abc Dist: 00412.50 Q: 47"));
        assert_eq!(
            e.to_string(),
            "line 3, column `theta`: `abc` is not a number"
        );
    }

    #[test]
    fn non_sample_lines_are_skipped() {
        let text =
            "SLAMTEC LIDAR S/N: 8AA4\nS\nStheta: 1 Dist: 1 Q: 1\nerror, code: 80008000\n   theta: 5 Dist: 6 Q: 7\n";
        let r = parse_ultra_simple(text, 0.0).unwrap();
        assert_eq!(r.len(), 1);
        assert_eq!(r[0].angle_deg, vec![5.0]);
    }
}
