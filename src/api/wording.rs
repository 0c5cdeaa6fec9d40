//! Decoding errors in the client's words.
//!
//! serde, serde_json and minicbor speak Rust: "invalid type: sequence,
//! expected struct ScanDto", "expected f64", "missing field `yaw_deg`"
//! (pointing at the parent object). This module turns each such message
//! into what a client of the HTTP API understands ("expected a number
//! (mm), found the string \"high\"", "`yaw_deg` is required") and says
//! which kind of mistake it is, so that the problem gets the right `type`,
//! title and pointer. [`scrub`] is the last line of defence: no detail
//! leaves the service with a Rust type name in it.

/// The kind of mistake a decoding error is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mistake {
    /// Not well-formed JSON or CBOR at all.
    Malformed,
    /// A value of the wrong type (an array for an object, a string for a number...).
    WrongType,
    /// A required field is absent.
    Missing,
    /// A field the object does not have.
    Unknown,
    /// A field given twice.
    Duplicate,
    /// A value of the right type outside what the field takes (an integer too large).
    OutOfRange,
    /// An array of the wrong length.
    WrongLength,
    /// A string that is none of an enum's values.
    UnknownValue,
}

/// A decoding error, worded.
#[derive(Debug, Clone, PartialEq)]
pub struct Worded {
    pub mistake: Mistake,
    /// A field to append to the error's path: the missing, unknown or
    /// repeated field itself, which serde reports at its parent.
    pub field: Option<String>,
    /// The problem's detail (without the pointer).
    pub detail: String,
    /// The detail of the field error in `errors[]`.
    pub field_detail: String,
}

/// Words a serde (or serde_json, or minicbor) message for the field
/// `field` (the last named segment of its path, for a unit hint).
/// `malformed` is the format's own verdict on syntax errors.
pub fn word(msg: &str, field: Option<&str>, malformed: bool) -> Worded {
    // minicbor-serde prefixes serde's own messages
    let msg = msg.trim();
    // ("decode error: ..." or "decode error at position 12: ...")
    let msg = match msg.strip_prefix("decode error") {
        Some(rest) => rest.split_once(": ").map_or(msg, |(_, m)| m),
        None => msg,
    };
    let plain = |mistake, detail: String| Worded {
        mistake,
        field: None,
        field_detail: detail.clone(),
        detail,
    };
    if let Some(name) = ticked(msg, "missing field `") {
        return Worded {
            mistake: Mistake::Missing,
            detail: format!("`{name}` is required"),
            field_detail: "required field missing".into(),
            field: Some(name),
        };
    }
    if let Some(name) = ticked(msg, "unknown field `") {
        let fields = msg
            .split_once(", expected ")
            .map(|(_, e)| e.trim_start_matches("one of "))
            .filter(|e| !e.is_empty())
            .map(|e| e.replace('`', ""));
        let detail = match fields {
            Some(f) => format!("`{name}` is not a field here; the fields are {f}"),
            None => format!("`{name}` is not a field here; this object takes no fields"),
        };
        return Worded {
            mistake: Mistake::Unknown,
            field: Some(name),
            field_detail: "unknown field".into(),
            detail,
        };
    }
    if let Some(name) = ticked(msg, "duplicate field `") {
        return Worded {
            mistake: Mistake::Duplicate,
            detail: format!("`{name}` is given more than once"),
            field_detail: "field given more than once".into(),
            field: Some(name),
        };
    }
    if let Some(value) = ticked(msg, "unknown variant `") {
        let choices = msg
            .split_once(", expected ")
            .map(|(_, e)| choices(e))
            .unwrap_or_default();
        return plain(
            Mistake::UnknownValue,
            format!("expected one of {choices}, found \"{}\"", clip(&value)),
        );
    }
    if let Some(rest) = msg.strip_prefix("invalid type: ") {
        if let Some((found, expected)) = rest.split_once(", expected ") {
            return plain(
                Mistake::WrongType,
                format!(
                    "expected {}{}, found {}",
                    expected_words(expected),
                    unit_hint(expected, field),
                    found_words(found)
                ),
            );
        }
    }
    if let Some(rest) = msg.strip_prefix("invalid value: ") {
        if let Some((found, expected)) = rest.split_once(", expected ") {
            return plain(
                Mistake::OutOfRange,
                format!(
                    "out of range: expected {}, found {}",
                    expected_words(expected),
                    found_words(found)
                ),
            );
        }
    }
    if let Some(rest) = msg.strip_prefix("invalid length ") {
        if let Some((n, expected)) = rest.split_once(", expected ") {
            let n = n.trim();
            let values = if n == "1" { "value" } else { "values" };
            return plain(
                Mistake::WrongLength,
                format!("expected {}, found {n} {values}", expected_words(expected)),
            );
        }
    }
    if msg.starts_with("number out of range") {
        return plain(
            Mistake::OutOfRange,
            "out of range: the number is too large to be represented".into(),
        );
    }
    // minicbor: "unexpected type array at position 12: expected map"
    if let Some(rest) = msg.strip_prefix("unexpected type ") {
        let (found, expected) = match rest.split_once(": expected ") {
            Some((f, e)) => (f, Some(e)),
            None => (rest, None),
        };
        let found = found.split(" at position ").next().unwrap_or(found);
        // a break outside an indefinite item, or a reserved header: not CBOR
        if found == "break" || found.starts_with("unknown") {
            return plain(Mistake::Malformed, scrub(msg));
        }
        let detail = match expected {
            Some(e) => format!(
                "expected {}{}, found {}",
                expected_words(e),
                unit_hint(e, field),
                cbor_type_words(found)
            ),
            None => format!(
                "found {}, which this field does not take",
                cbor_type_words(found)
            ),
        };
        return plain(Mistake::WrongType, detail);
    }
    // minicbor: "70000 overflows target type at position 9"
    if let Some((n, _)) = msg.split_once(" overflows target type") {
        return plain(
            Mistake::OutOfRange,
            format!("out of range: {n} is too large for this field"),
        );
    }
    if malformed {
        return plain(Mistake::Malformed, scrub(msg));
    }
    plain(Mistake::WrongType, scrub(msg))
}

/// The name between backticks after `prefix`: "missing field `z_mm`" → "z_mm".
fn ticked(msg: &str, prefix: &str) -> Option<String> {
    msg.strip_prefix(prefix)
        .and_then(|rest| rest.split('`').next())
        .map(str::to_string)
}

/// "one of `fit`, `paper`" / "`fit` or `paper`" / "`fit`" → "\"fit\", \"paper\"".
fn choices(expected: &str) -> String {
    let e = expected.trim().trim_start_matches("one of ");
    let items: Vec<&str> = e
        .split('`')
        .enumerate()
        .filter(|(i, _)| i % 2 == 1)
        .map(|(_, s)| s)
        .collect();
    if items.is_empty() {
        return expected_words(e);
    }
    items
        .iter()
        .map(|s| format!("\"{s}\""))
        .collect::<Vec<_>>()
        .join(", ")
}

/// What was expected, in wire words (serde's primitive visitors and
/// minicbor name Rust or CBOR types).
pub fn expected_words(e: &str) -> String {
    let e = e.trim();
    let w = match e {
        "u8" => "an integer from 0 to 255",
        "u16" => "an integer from 0 to 65535",
        "u32" | "u64" | "u128" | "usize" => "a non-negative integer",
        "i8" | "i16" | "i32" | "i64" | "i128" | "isize" => "an integer",
        "f16" | "f32" | "f64" | "float" => "a number",
        "map" | "a map" => "an object",
        "array" | "a sequence" | "sequence" => "an array",
        "string" | "str" | "a borrowed string" | "text" => "a string",
        "bool" | "a boolean" => "true or false",
        "option" => "a value or null",
        "unit" | "null" => "null",
        _ => "",
    };
    if !w.is_empty() {
        return w.to_string();
    }
    if e.starts_with("struct ") {
        return "an object".into();
    }
    if let Some(n) = e
        .strip_prefix("an array of length ")
        .or_else(|| e.strip_prefix("a tuple of size "))
        .or_else(|| e.strip_prefix("tuple of size "))
    {
        return format!("an array of {n} values");
    }
    if e.contains('`') {
        return format!("one of {}", choices(e));
    }
    scrub(e)
}

/// What was found, from serde's `Unexpected` display.
fn found_words(f: &str) -> String {
    let f = f.trim();
    let inner = |prefix: &str| {
        f.strip_prefix(prefix)
            .map(|r| r.trim_matches('`').to_string())
    };
    if let Some(v) = inner("integer ").or_else(|| inner("floating point ")) {
        return format!("the number {v}");
    }
    if let Some(v) = inner("boolean ") {
        return v;
    }
    if let Some(v) = f.strip_prefix("string ") {
        return format!("the string {}", clip(v));
    }
    if let Some(v) = inner("character ") {
        return format!("the string \"{}\"", clip(&v));
    }
    match f {
        "sequence" | "array" => "an array".into(),
        "map" | "object" => "an object".into(),
        "unit value" | "null" | "unit" => "null".into(),
        "byte array" => "bytes".into(),
        "Option value" => "a value".into(),
        other => scrub(other),
    }
}

/// A CBOR data type (minicbor's names) in wire words.
fn cbor_type_words(t: &str) -> String {
    let t = t.trim();
    let t = t.strip_prefix("indefinite ").unwrap_or(t);
    match t {
        "array" => "an array".into(),
        "map" => "an object".into(),
        "string" => "a string".into(),
        "bytes" => "bytes".into(),
        "bool" => "a boolean".into(),
        "null" | "undefined" => "null".into(),
        "f16" | "f32" | "f64" => "a number".into(),
        "u8" | "u16" | "u32" | "u64" | "i8" | "i16" | "i32" | "i64" | "int" => "an integer".into(),
        "tag" => "a tagged value".into(),
        other => format!("a CBOR {}", scrub(other)),
    }
}

/// " (mm)" for a number expected in a `*_mm` field, " (degrees)" in `*_deg`.
fn unit_hint(expected: &str, field: Option<&str>) -> &'static str {
    if expected_words(expected) != "a number" {
        return "";
    }
    match field {
        Some(f) if f.ends_with("_mm") => " (mm)",
        Some(f) if f.ends_with("_deg") => " (degrees)",
        Some(f) if f.ends_with("_mm2") => " (mm²)",
        Some(f) if f.ends_with("_ms") => " (ms)",
        _ => "",
    }
}

/// A value quoted back to the client, at most 40 characters of it.
fn clip(s: &str) -> String {
    const MAX: usize = 40;
    if s.chars().count() <= MAX {
        return s.to_string();
    }
    let cut: String = s.chars().take(MAX).collect();
    format!("{cut}…")
}

/// Words that name Rust types, which no client should read: each is
/// replaced by what the wire holds. Applied to every decoding detail.
pub fn scrub(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for (i, word) in text.split(' ').enumerate() {
        if i > 0 {
            out.push(' ');
        }
        let (core, tail) = split_punct(word);
        let w = match core {
            "f16" | "f32" | "f64" => "a number",
            "u8" | "u16" | "u32" | "u64" | "u128" | "usize" | "i8" | "i16" | "i32" | "i64"
            | "i128" | "isize" => "an integer",
            "Vec" | "sequence" => "array",
            "struct" => "object",
            "String" => "string",
            "Option" => "optional value",
            c if c.ends_with("Dto") => "object",
            c if c.starts_with("Vec<") => "array",
            _ => core,
        };
        out.push_str(w);
        out.push_str(tail);
    }
    out
}

fn split_punct(word: &str) -> (&str, &str) {
    let end = word
        .char_indices()
        .rev()
        .find(|(_, c)| !matches!(c, ',' | '.' | ':' | ';' | ')'))
        .map_or(0, |(i, c)| i + c.len_utf8());
    word.split_at(end)
}

/// Whether `text` names a Rust type (what [`scrub`] removes).
pub fn names_a_rust_type(text: &str) -> bool {
    const NAMES: [&str; 8] = ["Dto", "struct", "f64", "f32", "u32", "u16", "usize", "Vec"];
    NAMES.iter().any(|n| text.contains(n))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_messages_of_serde_are_worded() {
        let cases = [
            (
                "invalid type: string \"high\", expected a number",
                Some("z_mm"),
                Mistake::WrongType,
                "expected a number (mm), found the string \"high\"",
            ),
            (
                "invalid type: sequence, expected an object with x, y, z",
                Some("truth_mm"),
                Mistake::WrongType,
                "expected an object with x, y, z, found an array",
            ),
            (
                "invalid value: integer `70000`, expected u16",
                Some("quality"),
                Mistake::OutOfRange,
                "out of range: expected an integer from 0 to 65535, found the number 70000",
            ),
            (
                "unknown variant `magic`, expected `fit` or `paper`",
                Some("method"),
                Mistake::UnknownValue,
                "expected one of \"fit\", \"paper\", found \"magic\"",
            ),
            (
                "invalid length 3, expected an array of 2 values",
                Some("window_deg"),
                Mistake::WrongLength,
                "expected an array of 2 values, found 3 values",
            ),
            (
                "unexpected type array at position 12: expected map",
                None,
                Mistake::WrongType,
                "expected an object, found an array",
            ),
        ];
        for (msg, field, mistake, detail) in cases {
            let w = word(msg, field, false);
            assert_eq!(w.mistake, mistake, "{msg}");
            assert_eq!(w.detail, detail, "{msg}");
            assert!(!names_a_rust_type(&w.detail), "{}", w.detail);
        }
    }

    #[test]
    fn missing_and_unknown_fields_name_the_field_itself() {
        let w = word("missing field `yaw_deg`", Some("sensor"), false);
        assert_eq!(w.field.as_deref(), Some("yaw_deg"));
        assert_eq!(w.detail, "`yaw_deg` is required");
        assert_eq!(w.field_detail, "required field missing");
        let w = word(
            "unknown field `yaw`, expected one of `x_mm`, `y_mm`",
            None,
            false,
        );
        assert_eq!(w.field.as_deref(), Some("yaw"));
        assert_eq!(
            w.detail,
            "`yaw` is not a field here; the fields are x_mm, y_mm"
        );
    }

    #[test]
    fn scrub_leaves_no_rust_type_names() {
        let s = scrub("expected f64, struct ScanDto or Vec<u32>.");
        assert!(!names_a_rust_type(&s), "{s}");
        assert_eq!(
            scrub("expected value at line 1 column 1"),
            "expected value at line 1 column 1"
        );
    }
}
