//! RFC 9457 problem details: every error a client sees.
//!
//! `type` is a stable URI reference `/problems/<slug>`; the service serves a
//! short description at that path. Field errors carry a JSON pointer.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// The problem types portloc answers with. Their slugs are stable API.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    InvalidJson,
    InvalidCbor,
    InvalidBody,
    InvalidCapture,
    InvalidParameter,
    UnsupportedMediaType,
    ValidationFailed,
    PortNotFound,
    ReferenceNotFound,
    PayloadTooLarge,
    NotFound,
    MethodNotAllowed,
    Unauthorized,
    Forbidden,
    TooManyRequests,
    Overloaded,
    Timeout,
    Conflict,
    IdempotencyMismatch,
    StorageUnavailable,
    PlcNumberTaken,
    CalibrationFailed,
    CalibrationStale,
    Internal,
}

impl Kind {
    pub const ALL: [Kind; 24] = [
        Kind::InvalidJson,
        Kind::InvalidCbor,
        Kind::InvalidBody,
        Kind::InvalidCapture,
        Kind::InvalidParameter,
        Kind::UnsupportedMediaType,
        Kind::ValidationFailed,
        Kind::PortNotFound,
        Kind::ReferenceNotFound,
        Kind::PayloadTooLarge,
        Kind::NotFound,
        Kind::MethodNotAllowed,
        Kind::Unauthorized,
        Kind::Forbidden,
        Kind::TooManyRequests,
        Kind::Overloaded,
        Kind::Timeout,
        Kind::Conflict,
        Kind::IdempotencyMismatch,
        Kind::StorageUnavailable,
        Kind::PlcNumberTaken,
        Kind::CalibrationFailed,
        Kind::CalibrationStale,
        Kind::Internal,
    ];

    pub fn slug(self) -> &'static str {
        match self {
            Kind::InvalidJson => "invalid-json",
            Kind::InvalidCbor => "invalid-cbor",
            Kind::InvalidBody => "invalid-body",
            Kind::InvalidCapture => "invalid-capture",
            Kind::InvalidParameter => "invalid-parameter",
            Kind::UnsupportedMediaType => "unsupported-media-type",
            Kind::ValidationFailed => "validation-failed",
            Kind::PortNotFound => "port-not-found",
            Kind::ReferenceNotFound => "reference-not-found",
            Kind::PayloadTooLarge => "payload-too-large",
            Kind::NotFound => "not-found",
            Kind::MethodNotAllowed => "method-not-allowed",
            Kind::Unauthorized => "unauthorized",
            Kind::Forbidden => "forbidden",
            Kind::TooManyRequests => "too-many-requests",
            Kind::Overloaded => "overloaded",
            Kind::Timeout => "timeout",
            Kind::Conflict => "conflict",
            Kind::IdempotencyMismatch => "idempotency-mismatch",
            Kind::StorageUnavailable => "storage-unavailable",
            Kind::PlcNumberTaken => "plc-number-taken",
            Kind::CalibrationFailed => "calibration-failed",
            Kind::CalibrationStale => "calibration-stale",
            Kind::Internal => "internal",
        }
    }

    pub fn from_slug(s: &str) -> Option<Kind> {
        Kind::ALL.into_iter().find(|k| k.slug() == s)
    }

    pub fn status(self) -> u16 {
        match self {
            Kind::InvalidJson
            | Kind::InvalidCbor
            | Kind::InvalidBody
            | Kind::InvalidCapture
            | Kind::InvalidParameter => 400,
            Kind::UnsupportedMediaType => 415,
            Kind::ValidationFailed
            | Kind::PortNotFound
            | Kind::ReferenceNotFound
            | Kind::IdempotencyMismatch
            | Kind::CalibrationFailed => 422,
            Kind::PayloadTooLarge => 413,
            Kind::NotFound => 404,
            Kind::MethodNotAllowed => 405,
            Kind::Unauthorized => 401,
            Kind::Forbidden => 403,
            Kind::TooManyRequests => 429,
            Kind::Overloaded | Kind::StorageUnavailable => 503,
            Kind::Timeout => 408,
            Kind::Conflict | Kind::PlcNumberTaken | Kind::CalibrationStale => 409,
            Kind::Internal => 500,
        }
    }

    pub fn title(self) -> &'static str {
        match self {
            Kind::InvalidJson => "The body is not well-formed JSON",
            Kind::InvalidCbor => "The body is not well-formed CBOR",
            Kind::InvalidBody => {
                "The body is well-formed, but a field is wrong, missing or unknown"
            }
            Kind::InvalidCapture => "The capture text could not be parsed",
            Kind::InvalidParameter => "A query or path parameter could not be decoded",
            Kind::UnsupportedMediaType => "Unsupported content type",
            Kind::ValidationFailed => "The request is well-formed but a value is invalid",
            Kind::PortNotFound => "No port found",
            Kind::ReferenceNotFound => "The reference plane was not found",
            Kind::PayloadTooLarge => "The body is larger than the configured limit",
            Kind::NotFound => "Not found",
            Kind::MethodNotAllowed => "Method not allowed",
            Kind::Unauthorized => "An API key is required",
            Kind::Forbidden => "The API key lacks the scope for this request",
            Kind::TooManyRequests => "Too many requests",
            Kind::Overloaded => "The service is saturated; retry later",
            Kind::Timeout => "The request took longer than the configured timeout",
            Kind::Conflict => "A request with this idempotency key is still being processed",
            Kind::IdempotencyMismatch => "The idempotency key was used with a different body",
            Kind::StorageUnavailable => "Storage is unavailable",
            Kind::PlcNumberTaken => "Another bay already has this plc_number",
            Kind::CalibrationFailed => "The calibration failed and was not applied",
            Kind::CalibrationStale => "The calibration was measured against an earlier sensor pose",
            Kind::Internal => "Internal error",
        }
    }

    pub fn describe(self) -> &'static str {
        match self {
            Kind::InvalidJson => "The body is not well-formed JSON (RFC 8259): `detail` gives the line and column where it broke.",
            Kind::InvalidCbor => "An application/cbor body is not well-formed CBOR (RFC 8949): cut short, a bad byte, invalid UTF-8; `detail` gives the byte offset.",
            Kind::InvalidBody => "The document (JSON or CBOR) is well-formed but does not match the request schema: a value of the wrong type (an array where an object is expected, a string for a number), a required field missing, an unknown field, an integer out of range, an array of the wrong length or an unknown enum value. `pointer` names the field itself, a missing or unknown one too.",
            Kind::InvalidCapture => "A CSV, ultra_simple or rosbridge body has a malformed line: `line` and `column` name it.",
            Kind::InvalidParameter => "A query or path parameter has the wrong type, is unknown, repeated or missing. `parameter` names it and `pointer` is `/<name>`.",
            Kind::UnsupportedMediaType => "Send application/json (or application/cbor, or text/csv, where a route says so).",
            Kind::ValidationFailed => "A value is out of range or inconsistent (NaN, lengths that differ, an angle outside [0, 360], a negative distance). `pointer` names it.",
            Kind::PortNotFound => "The scan holds no port, or none wholly inside the scanned heights and window. The arm must not move. `reason` says why.",
            Kind::ReferenceNotFound => "No flat reference plane was found in reference.window_deg, so the yaw cannot be corrected.",
            Kind::PayloadTooLarge => "The body exceeds the limit (limits.max_body_bytes in GET /v1/info).",
            Kind::NotFound => "No such resource.",
            Kind::MethodNotAllowed => "The route exists but not with this method.",
            Kind::Unauthorized => "Send Authorization: Bearer <key>.",
            Kind::Forbidden => "GETs need the read scope; locate, captures and jobs need write.",
            Kind::TooManyRequests => "A queue is full; retry after Retry-After seconds.",
            Kind::Overloaded => "All locate slots are busy; retry after Retry-After seconds.",
            Kind::Timeout => "The request did not finish within the request timeout.",
            Kind::Conflict => "The first request with this Idempotency-Key has not finished yet.",
            Kind::IdempotencyMismatch => "An Idempotency-Key is bound to the body first sent with it.",
            Kind::StorageUnavailable => "The database cannot be reached; locate with an inline scan still works.",
            Kind::PlcNumberTaken => "A PLC addresses a bay by its plc_number, so it is unique among bays: `detail` names the bay that has it. Pick another, or free it on that bay first.",
            Kind::CalibrationFailed => "A calibration run could not give a correction worth applying: fewer than 3 usable positions, a position whose port was not found, or residuals (one position's or all of them) larger than the positions' uncertainty explains. `detail` names the position; `pointer` points at it in the calibration request. A failed calibration is never applied.",
            Kind::CalibrationStale => "The calibration was measured while the bay had another nominal sensor pose, so it cannot be applied to the pose the bay has now. Run a new calibration.",
            Kind::Internal => "A bug: please report it with the request id.",
        }
    }
}

/// Every problem type portloc answers with, as an enum of `/problems/<slug>`.
fn problem_type_schema() -> utoipa::openapi::Object {
    use utoipa::openapi::{ObjectBuilder, Type};
    let slugs: Vec<String> = Kind::ALL
        .iter()
        .map(|k| format!("/problems/{}", k.slug()))
        .collect();
    let listing: Vec<String> = Kind::ALL
        .iter()
        .map(|k| format!("`{}` ({}): {}", k.slug(), k.status(), k.title()))
        .collect();
    ObjectBuilder::new()
        .schema_type(Type::String)
        .enum_values(Some(slugs))
        .description(Some(format!(
            "A stable URI reference `/problems/<slug>`; GET it for a description. The problem types: {}.",
            listing.join("; ")
        )))
        .build()
}

/// A field error inside a problem.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FieldError {
    /// JSON pointer (RFC 6901) to the offending field of the request body.
    pub pointer: String,
    pub detail: String,
}

/// RFC 9457 problem details.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Problem {
    /// A stable URI reference: `/problems/<slug>`, described at that path.
    #[serde(rename = "type")]
    #[schema(schema_with = problem_type_schema)]
    pub type_: String,
    pub title: String,
    pub status: u16,
    pub detail: String,
    /// JSON pointer to the offending field, when there is one: into the body,
    /// or `/<name>` for a query or path parameter (then also in `parameter`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pointer: Option<String>,
    /// The query or path parameter at fault, when the problem is about one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parameter: Option<String>,
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub errors: Vec<FieldError>,
    /// For port-not-found: a machine-readable reason.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// For capture text: the 1-based line and the column of the error.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub line: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub column: Option<String>,
    /// For a locate that was recorded: the stored result's id.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub result_id: Option<String>,
    /// The request id, when known.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub instance: Option<String>,
    /// Seconds to wait before a retry (429, 503).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub retry_after_s: Option<u64>,
}

impl Problem {
    pub fn new(kind: Kind, detail: impl Into<String>) -> Self {
        Problem {
            type_: format!("/problems/{}", kind.slug()),
            title: kind.title().to_string(),
            status: kind.status(),
            detail: detail.into(),
            pointer: None,
            parameter: None,
            errors: Vec::new(),
            reason: None,
            line: None,
            column: None,
            result_id: None,
            instance: None,
            retry_after_s: None,
        }
    }

    pub fn at(kind: Kind, pointer: impl Into<String>, detail: impl Into<String>) -> Self {
        let pointer = pointer.into();
        let detail = detail.into();
        let mut p = Problem::new(kind, format!("{pointer}: {detail}"));
        p.errors.push(FieldError {
            pointer: pointer.clone(),
            detail,
        });
        p.pointer = Some(pointer);
        p
    }

    /// A problem with the query or path parameter `name`: pointer `/<name>`.
    pub fn param(kind: Kind, name: &str, detail: impl Into<String>) -> Self {
        let detail = detail.into();
        let mut p = Problem::at(kind, pointer(&[name]), detail.clone());
        p.detail = format!("parameter {name}: {detail}");
        p.parameter = Some(name.to_string());
        p
    }

    pub fn kind(&self) -> Option<Kind> {
        self.type_
            .strip_prefix("/problems/")
            .and_then(Kind::from_slug)
    }

    pub fn retry_after(mut self, s: u64) -> Self {
        self.retry_after_s = Some(s);
        self
    }
}

/// Escapes one JSON pointer segment (RFC 6901).
pub fn escape_segment(s: &str) -> String {
    s.replace('~', "~0").replace('/', "~1")
}

pub fn pointer(segments: &[&str]) -> String {
    segments
        .iter()
        .map(|s| format!("/{}", escape_segment(s)))
        .collect()
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({}): {}", self.title, self.status, self.detail)
    }
}
