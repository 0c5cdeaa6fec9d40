//! CSV captures: one sample per row.
//!
//! ```text
//! z_mm,angle_deg,distance_mm,quality,rotation
//! 100,0.28,412.5,47,0
//! 100,1.30,,0,0
//! ```
//!
//! The header row is required and names the columns, in any order:
//!
//! | Column | Required | Value |
//! |---|---|---|
//! | `z_mm` | yes | finite number: the height of the scan plane |
//! | `angle_deg` | yes | finite number in `[0, 360]` |
//! | `distance_mm` | yes | finite number `>= 0`; empty or `0` is no return |
//! | `quality` | no | integer in `0..=65535` (0 marks an invalid sample) |
//! | `rotation` | no | non-negative integer naming the rotation at that height |
//!
//! Header names are matched exactly (case-sensitive) after trimming blanks;
//! an unknown or repeated column is an error, as is a missing required one.
//!
//! # Grouping rows into rotations
//!
//! * With a `rotation` column, all rows with the same `(z_mm, rotation)` pair
//!   form one [`Rotation`], wherever they are in the file; rotations come out
//!   in the order their first row appears.
//! * Without one, each run of consecutive rows with the same `z_mm` is one
//!   rotation; a height that comes back after another one starts a new
//!   rotation.
//!
//! # Why a hand-written reader
//!
//! The format is numeric only: no quoting, no embedded commas or newlines.
//! A dozen lines of splitting give exact 1-based physical line numbers
//! (counting blank lines and a BOM) and the column name in every error,
//! without pulling in the `csv` crate and mapping its positions back. A field
//! holding a quote is simply not a number and is reported as such.

use std::collections::HashMap;

use super::{
    parse_angle_deg, parse_distance_mm, parse_finite, parse_quality, strip_bom, FormatError,
};
use crate::engine::{AngleDirection, Rotation};

/// The columns a capture may have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Column {
    Z,
    Angle,
    Distance,
    Quality,
    Rotation,
}

impl Column {
    const ALL: [Column; 5] = [
        Column::Z,
        Column::Angle,
        Column::Distance,
        Column::Quality,
        Column::Rotation,
    ];

    fn name(self) -> &'static str {
        match self {
            Column::Z => "z_mm",
            Column::Angle => "angle_deg",
            Column::Distance => "distance_mm",
            Column::Quality => "quality",
            Column::Rotation => "rotation",
        }
    }

    fn required(self) -> bool {
        matches!(self, Column::Z | Column::Angle | Column::Distance)
    }

    fn from_name(name: &str) -> Option<Column> {
        Column::ALL.into_iter().find(|c| c.name() == name)
    }
}

/// The header: which column each field position holds.
struct Header {
    columns: Vec<Column>,
}

impl Header {
    fn parse(line_no: usize, line: &str) -> Result<Header, FormatError> {
        let mut columns = Vec::new();
        for raw in line.split(',') {
            let name = raw.trim();
            let column = Column::from_name(name).ok_or_else(|| {
                let message = if name.is_empty() {
                    "the header has an empty column name".to_string()
                } else {
                    format!(
                        "unknown column `{name}`; expected z_mm, angle_deg, distance_mm and optionally quality, rotation"
                    )
                };
                FormatError::at(line_no, name, message)
            })?;
            if columns.contains(&column) {
                return Err(FormatError::at(
                    line_no,
                    name,
                    format!("column `{name}` appears twice"),
                ));
            }
            columns.push(column);
        }
        if let Some(missing) = Column::ALL
            .into_iter()
            .find(|c| c.required() && !columns.contains(c))
        {
            return Err(FormatError::at(
                line_no,
                missing.name(),
                format!("the header lacks the required column `{}`", missing.name()),
            ));
        }
        Ok(Header { columns })
    }

    fn has(&self, column: Column) -> bool {
        self.columns.contains(&column)
    }
}

/// One parsed row.
struct Sample {
    z_mm: f64,
    angle_deg: f64,
    distance_mm: f64,
    quality: Option<u16>,
    rotation: u64,
}

fn parse_row(line_no: usize, line: &str, header: &Header) -> Result<Sample, FormatError> {
    let fields: Vec<&str> = line.split(',').map(str::trim).collect();
    if fields.len() > header.columns.len() {
        return Err(FormatError::line(
            line_no,
            format!(
                "has {} fields but the header has {} columns",
                fields.len(),
                header.columns.len()
            ),
        ));
    }
    if let Some(&missing) = header.columns.get(fields.len()) {
        return Err(FormatError::at(
            line_no,
            missing.name(),
            format!(
                "has {} fields but the header has {} columns",
                fields.len(),
                header.columns.len()
            ),
        ));
    }
    let mut sample = Sample {
        z_mm: 0.0,
        angle_deg: 0.0,
        distance_mm: 0.0,
        quality: None,
        rotation: 0,
    };
    for (&column, &field) in header.columns.iter().zip(&fields) {
        let at = |message: String| FormatError::at(line_no, column.name(), message);
        match column {
            Column::Z => sample.z_mm = parse_finite(field).map_err(at)? + 0.0,
            Column::Angle => sample.angle_deg = parse_angle_deg(field).map_err(at)?,
            Column::Distance if field.is_empty() => sample.distance_mm = 0.0,
            Column::Distance => sample.distance_mm = parse_distance_mm(field).map_err(at)?,
            Column::Quality => sample.quality = Some(parse_quality(field).map_err(at)?),
            Column::Rotation => {
                sample.rotation = field
                    .parse::<u64>()
                    .map_err(|_| at(format!("`{field}` is not a non-negative integer")))?
            }
        }
    }
    Ok(sample)
}

/// Parses a CSV capture into rotations (see the [module docs](self)).
///
/// `direction` is the convention the `angle_deg` column is written in. The
/// engine's [`Rotation`] carries no direction of its own — the caller states
/// it in [`SensorPose::direction`](crate::engine::SensorPose::direction) —
/// so the angles are returned exactly as written and the caller should put
/// this same `direction` into the scan's sensor pose.
///
/// Blank lines are skipped (but counted for line numbers); CRLF line ends, a
/// trailing newline and a UTF-8 byte-order mark are accepted. A header with
/// no rows gives no rotations.
///
/// # Errors
///
/// A [`FormatError`] with the 1-based line and, for a bad value, the column
/// name: an input with no header, an unknown, repeated or missing column, a
/// row with too few or too many fields, a value that is not a finite number,
/// an angle outside `[0, 360]`, a negative distance, a quality outside
/// `0..=65535`, or a rotation that is not a non-negative integer.
pub fn parse_csv(text: &str, direction: AngleDirection) -> Result<Vec<Rotation>, FormatError> {
    // Declarative only: the angles are already in `direction` (see above).
    let _ = direction;
    let mut lines = strip_bom(text)
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l))
        .filter(|(_, l)| !l.trim().is_empty());
    let Some((header_line, header_text)) = lines.next() else {
        return Err(FormatError::line(
            1,
            "the input is empty; expected a header row",
        ));
    };
    let header = Header::parse(header_line, header_text)?;
    let with_quality = header.has(Column::Quality);
    let with_rotation = header.has(Column::Rotation);

    let mut rotations: Vec<Rotation> = Vec::new();
    // With a rotation column: (z bits, rotation) -> index into `rotations`.
    let mut index: HashMap<(u64, u64), usize> = HashMap::new();
    for (line_no, line) in lines {
        let s = parse_row(line_no, line, &header)?;
        let slot = if with_rotation {
            *index
                .entry((s.z_mm.to_bits(), s.rotation))
                .or_insert_with(|| {
                    rotations.push(new_rotation(s.z_mm, with_quality));
                    rotations.len() - 1
                })
        } else {
            match rotations.last() {
                Some(r) if r.z_mm == s.z_mm => rotations.len() - 1,
                _ => {
                    rotations.push(new_rotation(s.z_mm, with_quality));
                    rotations.len() - 1
                }
            }
        };
        let r = &mut rotations[slot];
        r.angle_deg.push(s.angle_deg);
        r.distance_mm.push(s.distance_mm);
        if let (Some(q), Some(v)) = (r.quality.as_mut(), s.quality) {
            q.push(v);
        }
    }
    Ok(rotations)
}

fn new_rotation(z_mm: f64, with_quality: bool) -> Rotation {
    Rotation {
        z_mm,
        angle_deg: Vec::new(),
        distance_mm: Vec::new(),
        quality: with_quality.then(Vec::new),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CAPTURE: &str = include_str!("../../tests/fixtures/formats/capture.csv");

    fn err(text: &str) -> FormatError {
        parse_csv(text, AngleDirection::Cw).unwrap_err()
    }

    fn col(e: &FormatError) -> Option<&str> {
        e.column.as_deref()
    }

    #[test]
    fn fixture_groups_by_height_and_rotation() {
        let r = parse_csv(CAPTURE, AngleDirection::Cw).unwrap();
        // Rotations in order of first appearance: (100,0), (100,1), (110,0).
        assert_eq!(r.len(), 3);
        assert_eq!(
            r.iter().map(|r| r.z_mm).collect::<Vec<_>>(),
            vec![100.0, 100.0, 110.0]
        );
        assert_eq!(r[0].angle_deg, vec![0.28, 1.3, 2.33, 3.36, 359.5]);
        assert_eq!(r[0].distance_mm, vec![412.5, 410.75, 0.0, 0.0, 413.25]);
        assert_eq!(r[0].quality, Some(vec![47, 47, 0, 0, 46]));
        assert_eq!(r[1].angle_deg, vec![0.59, 1.61, 2.64]);
        assert_eq!(r[1].distance_mm, vec![413.0, 411.0, 409.5]);
        assert_eq!(r[1].quality, Some(vec![47, 47, 46]));
        assert_eq!(r[2].angle_deg, vec![0.0, 120.0, 240.0, 360.0]);
        assert_eq!(r[2].distance_mm, vec![1500.0, 2250.25, 0.0, 1499.75]);
        assert_eq!(r[2].quality, Some(vec![15, 12, 0, 15]));
        // The direction is declarative: angles come back as written.
        assert_eq!(parse_csv(CAPTURE, AngleDirection::Ccw).unwrap(), r);
    }

    #[test]
    fn without_rotation_column_consecutive_heights_group() {
        let text = "angle_deg , z_mm,distance_mm\n10,5,100\n20,5,0\n10,6,200\n30,5,300\n40,5,\n";
        let r = parse_csv(text, AngleDirection::Cw).unwrap();
        assert_eq!(r.len(), 3);
        assert_eq!(
            (r[0].z_mm, r[0].angle_deg.clone(), r[0].distance_mm.clone()),
            (5.0, vec![10.0, 20.0], vec![100.0, 0.0])
        );
        assert_eq!((r[1].z_mm, r[1].angle_deg.clone()), (6.0, vec![10.0]));
        assert_eq!(
            (r[2].z_mm, r[2].angle_deg.clone(), r[2].distance_mm.clone()),
            (5.0, vec![30.0, 40.0], vec![300.0, 0.0])
        );
        assert!(r.iter().all(|r| r.quality.is_none()));
    }

    #[test]
    fn bom_crlf_blank_lines_and_no_trailing_newline() {
        let text = "\u{feff}\r\nz_mm,angle_deg,distance_mm,quality\r\n\r\n1.5,90,250.5,10\r\n  \r\n1.5,91,251,11";
        let r = parse_csv(text, AngleDirection::Cw).unwrap();
        assert_eq!(r.len(), 1);
        assert_eq!(r[0].z_mm, 1.5);
        assert_eq!(r[0].angle_deg, vec![90.0, 91.0]);
        assert_eq!(r[0].distance_mm, vec![250.5, 251.0]);
        assert_eq!(r[0].quality, Some(vec![10, 11]));
        // Line numbers count the BOM line and blank lines.
        let e = err("\u{feff}\r\nz_mm,angle_deg,distance_mm\r\n\r\n1,2,x\r\n");
        assert_eq!((e.line, col(&e)), (4, Some("distance_mm")));
    }

    #[test]
    fn header_only_gives_no_rotations() {
        assert_eq!(
            parse_csv("z_mm,angle_deg,distance_mm\n", AngleDirection::Cw).unwrap(),
            vec![]
        );
    }

    #[test]
    fn header_errors() {
        let e = err("");
        assert_eq!((e.line, col(&e)), (1, None));
        let e = err("\n\n   \n");
        assert_eq!((e.line, col(&e)), (1, None));
        let e = err("\nz_mm,angle_deg,distance_mm,intensity\n1,2,3,4\n");
        assert_eq!((e.line, col(&e)), (2, Some("intensity")));
        assert!(e.message.contains("unknown column `intensity`"), "{e}");
        let e = err("z_mm,Angle_deg,distance_mm\n");
        assert_eq!((e.line, col(&e)), (1, Some("Angle_deg")));
        let e = err("z_mm,angle_deg\n1,2\n");
        assert_eq!((e.line, col(&e)), (1, Some("distance_mm")));
        assert!(e.message.contains("required"), "{e}");
        let e = err("z_mm,angle_deg,distance_mm,z_mm\n");
        assert_eq!((e.line, col(&e)), (1, Some("z_mm")));
        assert!(e.message.contains("twice"), "{e}");
        let e = err("z_mm,,angle_deg,distance_mm\n");
        assert_eq!((e.line, col(&e)), (1, Some("")));
    }

    #[test]
    fn value_errors_name_line_and_column() {
        let h = "z_mm,angle_deg,distance_mm,quality,rotation\n";
        let cases: &[(&str, usize, Option<&str>)] = &[
            ("1,2,3,4,0\nabc,2,3,4,0\n", 3, Some("z_mm")),
            ("nan,2,3,4,0\n", 2, Some("z_mm")),
            (",2,3,4,0\n", 2, Some("z_mm")),
            ("1,360.5,3,4,0\n", 2, Some("angle_deg")),
            ("1,-1,3,4,0\n", 2, Some("angle_deg")),
            ("1,inf,3,4,0\n", 2, Some("angle_deg")),
            ("1,,3,4,0\n", 2, Some("angle_deg")),
            ("1,2,-3,4,0\n", 2, Some("distance_mm")),
            ("1,2,Infinity,4,0\n", 2, Some("distance_mm")),
            ("1,2,\"3\",4,0\n", 2, Some("distance_mm")),
            ("1,2,3,65536,0\n", 2, Some("quality")),
            ("1,2,3,-1,0\n", 2, Some("quality")),
            ("1,2,3,4.5,0\n", 2, Some("quality")),
            ("1,2,3,,0\n", 2, Some("quality")),
            ("1,2,3,4,-1\n", 2, Some("rotation")),
            ("1,2,3,4,a\n", 2, Some("rotation")),
            ("1,2,3,4\n", 2, Some("rotation")),
            ("1,2\n", 2, Some("distance_mm")),
            ("1,2,3,4,0,9\n", 2, None),
        ];
        for &(rows, line, column) in cases {
            let e = err(&format!("{h}{rows}"));
            assert_eq!((e.line, col(&e)), (line, column), "{rows:?}: {e}");
        }
        let e = err(&format!("{h}1,2,abc,4,0\n"));
        assert_eq!(
            e.to_string(),
            "line 2, column `distance_mm`: `abc` is not a number"
        );
    }
}
