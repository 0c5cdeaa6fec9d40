//! ROS `sensor_msgs/LaserScan` messages as rosbridge publishes them.
//!
//! ```json
//! {"op": "publish", "topic": "/scan", "msg": {
//!   "header": {"stamp": {"secs": 1700000000, "nsecs": 0}, "frame_id": "laser"},
//!   "angle_min": -3.1241, "angle_max": 3.1416, "angle_increment": 0.0174533,
//!   "time_increment": 0.000183, "scan_time": 0.0659,
//!   "range_min": 0.15, "range_max": 12.0,
//!   "ranges": [0.4125, null, "inf", ...], "intensities": [47.0, 0.0, 0.0, ...]}}
//! ```
//!
//! The input is one such object or several, concatenated or one per line
//! (as a websocket log or `rostopic echo`-style dump saves them), or the
//! bare `sensor_msgs/LaserScan` (the `msg` object alone, as
//! `ros2 topic echo --json` and roslibpy give it; its error columns then
//! have no `msg.` prefix): an object with `ranges` and neither `op` nor
//! `msg`. Each message is one rotation. ROS (REP 103) measures angles counter-clockwise,
//! in radians, from `angle_min` in steps of `angle_increment`, and ranges in
//! metres; a range that is `null`, not finite, or outside
//! `[range_min, range_max]` is no return.
//!
//! Bridges disagree on how to write non-finite floats: as `null`, as the
//! strings `"inf"`, `"-inf"`, `"nan"`, `"Infinity"`, `"NaN"`, or (Python's
//! `json.dumps`) as the bare, non-standard tokens `NaN`, `Infinity` and
//! `-Infinity`. All of these are accepted wherever a number is expected.

use std::borrow::Cow;

use serde_json::{Map, Value};

use super::FormatError;
use crate::engine::{AngleDirection, Rotation};

/// Parses rosbridge `LaserScan` messages into rotations at height `z_mm`.
///
/// Ranges become millimetres, rounded to the micrometre so the float32 noise
/// of ROS ranges (`0.4124999940395355`) does not show (`412.5`); no return
/// becomes `0`. Angles become degrees in `[0, 360)` in the requested
/// `direction`: for [`AngleDirection::Ccw`] (ROS's own) `angle.rem_euclid(360)`,
/// for [`AngleDirection::Cw`] (RPLIDAR's) `(-angle).rem_euclid(360)`. Put the
/// same `direction` into the scan's sensor pose; both choices describe the
/// same points. `intensities` become the quality, rounded and clamped to
/// `0..=65535` (a non-finite intensity gives 0); if the message has none (the
/// field is absent, `null` or `[]`) the quality is `None`. Note that a
/// quality of 0 marks a sample invalid, so a driver that fills `intensities`
/// with zeros hides every return.
///
/// An input with only whitespace gives no rotations; a message with an empty
/// `ranges` array gives an empty rotation, which
/// [`Scan::validate`](crate::engine::Scan::validate) rejects.
///
/// # Errors
///
/// A [`FormatError`] whose `line` is the 1-based number of the message in
/// the stream and whose `column` is the JSON field at fault (`"op"`, `"msg"`,
/// `"msg.angle_min"`, `"msg.ranges"`, `"msg.ranges[3]"`, ...; none for a JSON
/// syntax error or a message that is not an object): invalid JSON, `op` other
/// than `"publish"`, a missing `msg`, `angle_min`, `angle_increment`,
/// `range_min`, `range_max` or `ranges`, a non-finite angle field,
/// `range_min > range_max`, `ranges` or `intensities` not an array (or of
/// different lengths), or an element that is not a number.
pub fn parse_rosbridge(
    bytes: &[u8],
    z_mm: f64,
    direction: AngleDirection,
) -> Result<Vec<Rotation>, FormatError> {
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    let json = quote_bare_non_finite(bytes);
    let mut rotations = Vec::new();
    for (i, value) in serde_json::Deserializer::from_slice(&json)
        .into_iter::<Value>()
        .enumerate()
    {
        let n = i + 1;
        let value = value.map_err(|e| FormatError::line(n, format!("invalid JSON: {e}")))?;
        rotations.push(message_to_rotation(n, &value, z_mm, direction)?);
    }
    Ok(rotations)
}

/// One rosbridge message to one rotation.
fn message_to_rotation(
    n: usize,
    value: &Value,
    z_mm: f64,
    direction: AngleDirection,
) -> Result<Rotation, FormatError> {
    let envelope = value.as_object().ok_or_else(|| {
        FormatError::line(n, format!("expected a JSON object, found {}", kind(value)))
    })?;
    // A bare sensor_msgs/LaserScan (`ros2 topic echo --json`, roslibpy):
    // the message itself, without the rosbridge envelope. Its fields are
    // then named without the `msg.` prefix.
    let bare = !envelope.contains_key("op")
        && !envelope.contains_key("msg")
        && envelope.contains_key("ranges");
    let (msg, prefix) = if bare {
        (envelope, "")
    } else {
        (rosbridge_msg(n, envelope)?, "msg.")
    };
    let col = |name: &str| format!("{prefix}{name}");
    let angle_min = scalar(n, msg, prefix, "angle_min")?;
    let angle_increment = scalar(n, msg, prefix, "angle_increment")?;
    for (name, v) in [
        ("angle_min", angle_min),
        ("angle_increment", angle_increment),
    ] {
        if !v.is_finite() {
            return Err(FormatError::at(
                n,
                col(name),
                format!("must be a finite number, found {v}"),
            ));
        }
    }
    let range_min = scalar(n, msg, prefix, "range_min")?;
    let range_max = scalar(n, msg, prefix, "range_max")?;
    if range_min.is_nan() || range_max.is_nan() || range_min > range_max {
        let field = col(if range_min.is_nan() {
            "range_min"
        } else {
            "range_max"
        });
        return Err(FormatError::at(
            n,
            field,
            format!("range_min ({range_min}) and range_max ({range_max}) must be numbers with range_min <= range_max"),
        ));
    }

    let ranges = array(n, msg, prefix, "ranges")?
        .ok_or_else(|| FormatError::at(n, col("ranges"), "missing"))?;
    let intensities = match array(n, msg, prefix, "intensities")? {
        Some(v) if !v.is_empty() => Some(v),
        _ => None,
    };
    if let Some(intensities) = intensities {
        if intensities.len() != ranges.len() {
            return Err(FormatError::at(
                n,
                col("intensities"),
                format!(
                    "holds {} values but ranges holds {}",
                    intensities.len(),
                    ranges.len()
                ),
            ));
        }
    }

    let mut angle_deg = Vec::with_capacity(ranges.len());
    let mut distance_mm = Vec::with_capacity(ranges.len());
    for (i, r) in ranges.iter().enumerate() {
        let r = number(r).ok_or_else(|| {
            FormatError::at(
                n,
                col(&format!("ranges[{i}]")),
                format!("must be a number or null, found {}", kind(r)),
            )
        })?;
        let hit = r.is_finite() && r > 0.0 && r >= range_min && r <= range_max;
        let mm = if hit { (r * 1e6).round() / 1e3 } else { 0.0 };
        if !mm.is_finite() {
            return Err(FormatError::at(
                n,
                col(&format!("ranges[{i}]")),
                format!("{r} m is too far to represent"),
            ));
        }
        let ccw_deg = (angle_min + i as f64 * angle_increment).to_degrees();
        if !ccw_deg.is_finite() {
            return Err(FormatError::at(
                n,
                col("angle_increment"),
                format!("the angle of sample {i} is not a finite number"),
            ));
        }
        angle_deg.push(to_capture_angle(ccw_deg, direction));
        distance_mm.push(mm);
    }

    let quality = match intensities {
        None => None,
        Some(values) => Some(
            values
                .iter()
                .enumerate()
                .map(|(i, v)| {
                    number(v).map(intensity_to_quality).ok_or_else(|| {
                        FormatError::at(
                            n,
                            col(&format!("intensities[{i}]")),
                            format!("must be a number or null, found {}", kind(v)),
                        )
                    })
                })
                .collect::<Result<Vec<u16>, _>>()?,
        ),
    };

    Ok(Rotation {
        z_mm,
        angle_deg,
        distance_mm,
        quality,
    })
}

/// The `msg` of a rosbridge envelope (`op` must be `"publish"`).
fn rosbridge_msg(
    n: usize,
    envelope: &Map<String, Value>,
) -> Result<&Map<String, Value>, FormatError> {
    match envelope.get("op") {
        Some(Value::String(op)) if op == "publish" => {}
        Some(other) => {
            return Err(FormatError::at(
                n,
                "op",
                format!("must be \"publish\", found {other}"),
            ))
        }
        None => return Err(FormatError::at(n, "op", "missing; expected \"publish\"")),
    }
    match envelope.get("msg") {
        Some(Value::Object(msg)) => Ok(msg),
        Some(other) => Err(FormatError::at(
            n,
            "msg",
            format!("must be an object, found {}", kind(other)),
        )),
        None => Err(FormatError::at(
            n,
            "msg",
            "missing; expected a sensor_msgs/LaserScan",
        )),
    }
}

/// A counter-clockwise angle in degrees as a capture angle in `[0, 360)`.
fn to_capture_angle(ccw_deg: f64, direction: AngleDirection) -> f64 {
    let a = match direction {
        AngleDirection::Cw => (-ccw_deg).rem_euclid(360.0),
        AngleDirection::Ccw => ccw_deg.rem_euclid(360.0),
    };
    // `rem_euclid` gives 360.0 for tiny negative inputs; +0.0 also clears -0.
    if a >= 360.0 {
        0.0
    } else {
        a + 0.0
    }
}

/// An intensity as a quality: rounded, clamped to `u16`, non-finite as 0
/// for NaN and as the nearer bound for an infinity.
fn intensity_to_quality(v: f64) -> u16 {
    if v.is_nan() {
        0
    } else {
        v.round().clamp(0.0, f64::from(u16::MAX)) as u16
    }
}

/// A required number field of `msg` (named `{prefix}{name}` in errors).
fn scalar(
    n: usize,
    msg: &Map<String, Value>,
    prefix: &str,
    name: &str,
) -> Result<f64, FormatError> {
    let field = || format!("{prefix}{name}");
    let v = msg
        .get(name)
        .ok_or_else(|| FormatError::at(n, field(), "missing"))?;
    number(v)
        .ok_or_else(|| FormatError::at(n, field(), format!("must be a number, found {}", kind(v))))
}

/// An optional array field of `msg`; `null` counts as absent.
fn array<'a>(
    n: usize,
    msg: &'a Map<String, Value>,
    prefix: &str,
    name: &str,
) -> Result<Option<&'a Vec<Value>>, FormatError> {
    match msg.get(name) {
        None | Some(Value::Null) => Ok(None),
        Some(Value::Array(a)) => Ok(Some(a)),
        Some(other) => Err(FormatError::at(
            n,
            format!("{prefix}{name}"),
            format!("must be an array, found {}", kind(other)),
        )),
    }
}

/// A JSON value as a float, if it is one: a number, `null` (NaN), or one of
/// the strings bridges use for non-finite floats.
fn number(v: &Value) -> Option<f64> {
    match v {
        Value::Number(x) => x.as_f64(),
        Value::Null => Some(f64::NAN),
        Value::String(s) => match s.trim().to_ascii_lowercase().as_str() {
            "inf" | "+inf" | "infinity" | "+infinity" => Some(f64::INFINITY),
            "-inf" | "-infinity" => Some(f64::NEG_INFINITY),
            "nan" | "+nan" | "-nan" => Some(f64::NAN),
            _ => None,
        },
        Value::Bool(_) | Value::Array(_) | Value::Object(_) => None,
    }
}

/// What kind of JSON value `v` is, for messages.
fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

/// Rewrites the bare tokens `NaN`, `Infinity` and `-Infinity` that Python's
/// `json.dumps` emits (outside strings) as the strings `"nan"`, `"inf"` and
/// `"-inf"`, so that standard JSON parsers read them. Borrows the input when
/// there is nothing to rewrite.
pub fn quote_bare_non_finite(input: &[u8]) -> Cow<'_, [u8]> {
    const TOKENS: [(&[u8], &[u8]); 3] = [
        (b"-Infinity", b"\"-inf\""),
        (b"Infinity", b"\"inf\""),
        (b"NaN", b"\"nan\""),
    ];
    let contains = |needle: &[u8]| input.windows(needle.len()).any(|w| w == needle);
    if !contains(b"NaN") && !contains(b"Infinity") {
        return Cow::Borrowed(input);
    }
    let is_word = |b: u8| b.is_ascii_alphanumeric() || b == b'_' || b == b'.';
    let mut out = Vec::with_capacity(input.len() + 16);
    let mut in_string = false;
    let mut i = 0;
    while i < input.len() {
        let b = input[i];
        if in_string {
            out.push(b);
            match b {
                b'\\' if i + 1 < input.len() => {
                    out.push(input[i + 1]);
                    i += 2;
                    continue;
                }
                b'"' => in_string = false,
                _ => {}
            }
            i += 1;
            continue;
        }
        if b == b'"' {
            in_string = true;
        } else if !out.last().is_some_and(|&p| is_word(p)) {
            let rest = &input[i..];
            let hit = TOKENS.iter().find(|(token, _)| {
                rest.starts_with(token) && !rest.get(token.len()).is_some_and(|&c| is_word(c))
            });
            if let Some((token, replacement)) = hit {
                out.extend_from_slice(replacement);
                i += token.len();
                continue;
            }
        }
        out.push(b);
        i += 1;
    }
    Cow::Owned(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    const SCAN: &str = include_str!("../../tests/fixtures/formats/rosbridge_laserscan.json");

    fn err(text: &str) -> FormatError {
        parse_rosbridge(text.as_bytes(), 0.0, AngleDirection::Cw).unwrap_err()
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    const MSG: &str = r#"{"op":"publish","topic":"/scan","msg":{"angle_min":0.0,"angle_increment":0.5,"range_min":0.1,"range_max":10.0,"ranges":[1.0,2.0]}}"#;

    /// The `msg` objects of the fixture, without their envelopes.
    fn bare_messages(text: &str) -> String {
        serde_json::Deserializer::from_slice(&quote_bare_non_finite(text.as_bytes()))
            .into_iter::<Value>()
            .map(|v| v.unwrap()["msg"].to_string())
            .collect::<Vec<_>>()
            .join("\n")
    }

    #[test]
    fn a_bare_laserscan_reads_as_its_rosbridge_message() {
        let wrapped = parse_rosbridge(SCAN.as_bytes(), 320.0, AngleDirection::Cw).unwrap();
        let bare =
            parse_rosbridge(bare_messages(SCAN).as_bytes(), 320.0, AngleDirection::Cw).unwrap();
        assert_eq!(bare, wrapped);
        // a mixed stream too, and bare errors name the field without `msg.`
        let mixed = format!("{}\n{MSG}", bare_messages(MSG));
        assert_eq!(
            parse_rosbridge(mixed.as_bytes(), 0.0, AngleDirection::Cw)
                .unwrap()
                .len(),
            2
        );
        let e = err(
            r#"{"angle_min":0.0,"angle_increment":0.5,"range_min":0.1,"range_max":10.0,"ranges":[1.0,"x"]}"#,
        );
        assert_eq!(e.column.as_deref(), Some("ranges[1]"), "{e}");
        let e = err(r#"{"angle_increment":0.5,"range_min":0.1,"range_max":10.0,"ranges":[]}"#);
        assert_eq!(e.column.as_deref(), Some("angle_min"), "{e}");
        // no ranges and no envelope: still the envelope's error
        let e = err(r#"{"angle_min":0.0}"#);
        assert_eq!(e.column.as_deref(), Some("op"), "{e}");
    }

    #[test]
    fn fixture_converts_units_and_direction() {
        let cw = parse_rosbridge(SCAN.as_bytes(), 320.0, AngleDirection::Cw).unwrap();
        let ccw = parse_rosbridge(SCAN.as_bytes(), 320.0, AngleDirection::Ccw).unwrap();
        assert_eq!(cw.len(), 2);
        assert!(cw
            .iter()
            .chain(&ccw)
            .all(|r| r.z_mm == 320.0 && r.len() == 30));

        // Sample 0 of message 1: 0.4125 m at angle_min = -3.1241 rad
        // = -178.99774477682047 degrees counter-clockwise.
        let deg = -3.1241_f64.to_degrees();
        assert!(close(deg, -178.99774477682), "{deg}");
        assert_eq!(cw[0].distance_mm[0], 412.5);
        assert!(
            close(cw[0].angle_deg[0], 178.99774477682),
            "{}",
            cw[0].angle_deg[0]
        );
        assert!(
            close(ccw[0].angle_deg[0], 181.00225522318),
            "{}",
            ccw[0].angle_deg[0]
        );
        assert_eq!(cw[0].quality.as_ref().unwrap()[0], 47);

        // Every sample steps by angle_increment = 0.2094395 rad (12.0000 deg).
        for i in 0..30 {
            let a = (-3.1241 + i as f64 * 0.2094395_f64).to_degrees();
            assert!(close(cw[0].angle_deg[i], (-a).rem_euclid(360.0)), "cw {i}");
            assert!(close(ccw[0].angle_deg[i], a.rem_euclid(360.0)), "ccw {i}");
            assert!(cw[0].angle_deg[i] < 360.0 && ccw[0].angle_deg[i] < 360.0);
            // The direction only mirrors the angle.
            assert!(
                close((cw[0].angle_deg[i] + ccw[0].angle_deg[i]) % 360.0, 0.0),
                "mirror {i}"
            );
        }
        assert_eq!(cw[0].distance_mm, ccw[0].distance_mm);

        // No returns: null, "inf", "-inf", "NaN", below range_min, above
        // range_max, "Infinity", "nan".
        let d = &cw[0].distance_mm;
        let q = cw[0].quality.as_ref().unwrap();
        for i in [1, 2, 3, 4, 5, 6, 14, 15] {
            assert_eq!(d[i], 0.0, "sample {i}");
        }
        assert_eq!(d[7], 150.0); // exactly range_min is a return
        assert_eq!(d[8], 12000.0); // exactly range_max is a return
        assert_eq!(d[9], 412.5); // float32 noise 0.4124999940395355 is rounded away
        assert_eq!(d[10], 1234.568); // micrometre rounding of 1.2345678 m
        assert_eq!(&q[..11], &[47, 0, 0, 0, 0, 12, 0, 30, 5, 47, 46]);
        assert_eq!(q[11], 65535); // 70000.4 clamps
        assert_eq!(q[12], 0); // -3 clamps
        assert_eq!(q[13], 3); // 2.5 rounds away from zero
        assert_eq!(q[15], 0); // "NaN"
        assert_eq!(d[16], 987.5);

        // Message 2 has no intensities and bare Python NaN / Infinity tokens.
        assert_eq!(cw[1].quality, None);
        assert_eq!(cw[1].distance_mm[0], 413.0);
        assert_eq!(cw[1].distance_mm[1], 0.0); // NaN
        assert_eq!(cw[1].distance_mm[2], 0.0); // Infinity
        assert_eq!(cw[1].distance_mm[3], 0.0); // -Infinity
        assert_eq!(cw[1].distance_mm[4], 410.25);
        // Its last sample, at angle_min + 29 * angle_increment = 2.9496455 rad.
        assert!(close(ccw[1].angle_deg[29], 2.9496455_f64.to_degrees()));
        assert!(close(
            cw[1].angle_deg[29],
            360.0 - 2.9496455_f64.to_degrees()
        ));
    }

    #[test]
    fn concatenated_objects_and_a_single_object() {
        let one = parse_rosbridge(MSG.as_bytes(), 5.0, AngleDirection::Ccw).unwrap();
        assert_eq!(one.len(), 1);
        assert_eq!(one[0].distance_mm, vec![1000.0, 2000.0]);
        assert!(close(one[0].angle_deg[1], 0.5_f64.to_degrees()));
        assert_eq!(one[0].quality, None);
        let glued = format!("\u{feff}{MSG}{MSG}\r\n  {MSG}");
        assert_eq!(
            parse_rosbridge(glued.as_bytes(), 5.0, AngleDirection::Ccw)
                .unwrap()
                .len(),
            3
        );
        assert_eq!(
            parse_rosbridge(b" \n\t", 5.0, AngleDirection::Ccw).unwrap(),
            vec![]
        );
    }

    #[test]
    fn angles_are_in_zero_to_360() {
        assert_eq!(to_capture_angle(0.0, AngleDirection::Cw), 0.0);
        assert!(to_capture_angle(-0.0, AngleDirection::Ccw).is_sign_positive());
        assert!(to_capture_angle(0.0, AngleDirection::Cw).is_sign_positive());
        assert_eq!(to_capture_angle(-1e-15, AngleDirection::Ccw), 0.0); // 360.0 rounds down
        assert_eq!(to_capture_angle(1e-15, AngleDirection::Cw), 0.0);
        assert_eq!(to_capture_angle(360.0, AngleDirection::Ccw), 0.0);
        assert_eq!(to_capture_angle(-90.0, AngleDirection::Ccw), 270.0);
        assert_eq!(to_capture_angle(-90.0, AngleDirection::Cw), 90.0);
        assert_eq!(to_capture_angle(90.0, AngleDirection::Cw), 270.0);
        assert_eq!(to_capture_angle(720.0 + 45.0, AngleDirection::Ccw), 45.0);
        // angle_min = -pi, as many drivers publish it.
        let text = MSG.replace(
            "\"angle_min\":0.0",
            &format!("\"angle_min\":{}", -std::f64::consts::PI),
        );
        let r = parse_rosbridge(text.as_bytes(), 0.0, AngleDirection::Cw).unwrap();
        assert!(close(r[0].angle_deg[0], 180.0));
    }

    #[test]
    fn errors_name_message_and_field() {
        let ok = MSG;
        let with = |from: &str, to: &str| {
            assert!(ok.contains(from), "{from}");
            format!("{ok}\n{}", ok.replace(from, to))
        };
        let cases: Vec<(String, usize, Option<&str>)> = vec![
            (format!("{ok}\n{{\"op\":"), 2, None),
            ("not json".to_string(), 1, None),
            (format!("{ok} [1, 2]"), 2, None),
            (
                with("\"op\":\"publish\"", "\"op\":\"subscribe\""),
                2,
                Some("op"),
            ),
            (with("\"op\":\"publish\"", "\"op\":7"), 2, Some("op")),
            (with("\"op\":\"publish\",", ""), 2, Some("op")),
            (with(",\"msg\":{", ",\"message\":{"), 2, Some("msg")),
            (
                format!("{ok}{{\"op\":\"publish\",\"msg\":[]}}"),
                2,
                Some("msg"),
            ),
            (with("\"angle_min\":0.0,", ""), 2, Some("msg.angle_min")),
            (
                with("\"angle_min\":0.0", "\"angle_min\":\"0\""),
                2,
                Some("msg.angle_min"),
            ),
            (
                with("\"angle_min\":0.0", "\"angle_min\":null"),
                2,
                Some("msg.angle_min"),
            ),
            (
                with("\"angle_increment\":0.5", "\"angle_increment\":Infinity"),
                2,
                Some("msg.angle_increment"),
            ),
            (
                with("\"angle_increment\":0.5", "\"angle_increment\":1e308"),
                2,
                Some("msg.angle_increment"),
            ),
            (with("\"range_min\":0.1,", ""), 2, Some("msg.range_min")),
            (
                with("\"range_max\":10.0", "\"range_max\":\"nan\""),
                2,
                Some("msg.range_max"),
            ),
            (
                with("\"range_min\":0.1", "\"range_min\":20"),
                2,
                Some("msg.range_max"),
            ),
            (with(",\"ranges\":[1.0,2.0]", ""), 2, Some("msg.ranges")),
            (with("[1.0,2.0]", "{\"0\":1.0}"), 2, Some("msg.ranges")),
            (with("[1.0,2.0]", "\"1.0,2.0\""), 2, Some("msg.ranges")),
            (with("[1.0,2.0]", "[1.0,true]"), 2, Some("msg.ranges[1]")),
            (with("[1.0,2.0]", "[1.0,\"far\"]"), 2, Some("msg.ranges[1]")),
            (
                with("[1.0,2.0]", "[1.0,2.0],\"intensities\":[1.0]"),
                2,
                Some("msg.intensities"),
            ),
            (
                with("[1.0,2.0]", "[1.0,2.0],\"intensities\":5"),
                2,
                Some("msg.intensities"),
            ),
            (
                with("[1.0,2.0]", "[1.0,2.0],\"intensities\":[1.0,[2]]"),
                2,
                Some("msg.intensities[1]"),
            ),
        ];
        for (text, line, column) in cases {
            let e = err(&text);
            assert_eq!((e.line, e.column.as_deref()), (line, column), "{text}: {e}");
        }
        let e = err(&with("\"op\":\"publish\"", "\"op\":\"subscribe\""));
        assert_eq!(
            e.to_string(),
            "line 2, column `op`: must be \"publish\", found \"subscribe\""
        );
    }

    #[test]
    fn optional_fields_and_empty_ranges() {
        let null_intensities = MSG.replace("[1.0,2.0]", "[1.0,2.0],\"intensities\":null");
        let r = parse_rosbridge(null_intensities.as_bytes(), 0.0, AngleDirection::Cw).unwrap();
        assert_eq!(r[0].quality, None);
        let empty = MSG.replace("[1.0,2.0]", "[],\"intensities\":[]");
        let r = parse_rosbridge(empty.as_bytes(), 0.0, AngleDirection::Cw).unwrap();
        assert!(r[0].is_empty() && r[0].quality.is_none());
    }

    #[test]
    fn bare_tokens_are_quoted_outside_strings_only() {
        let q =
            |s: &str| String::from_utf8(quote_bare_non_finite(s.as_bytes()).into_owned()).unwrap();
        assert_eq!(q("[NaN, Infinity,-Infinity]"), r#"["nan", "inf","-inf"]"#);
        assert_eq!(
            q(r#"{"a":"NaN \"Infinity\"","NaN":1}"#),
            r#"{"a":"NaN \"Infinity\"","NaN":1}"#
        );
        assert_eq!(q("[NaNa, xInfinity, 1.NaN]"), "[NaNa, xInfinity, 1.NaN]");
        assert!(matches!(quote_bare_non_finite(b"[1, 2]"), Cow::Borrowed(_)));
    }
}
