//! `POST /v1/locate`.

use super::{AppState, ProblemResponse};
use crate::api::{self, dto::*};
use crate::problem::{Kind, Problem};
use axum::body::{Body, Bytes};
use axum::extract::State;
use axum::http::{header, HeaderMap};
use axum::response::{IntoResponse, Response};
use axum::Json;
use http_body_util::{BodyExt, LengthLimitError, Limited};

/// Reads a body up to `limit` bytes (after gzip decoding), or a 413 problem.
pub async fn read_body(headers: &HeaderMap, body: Body, limit: usize) -> Result<Bytes, Problem> {
    let too_large = || {
        Problem::new(
            Kind::PayloadTooLarge,
            format!("the body exceeds the limit of {limit} bytes"),
        )
    };
    if let Some(len) = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok())
    {
        let gz = headers.get(header::CONTENT_ENCODING).is_some();
        if !gz && len > limit as u64 {
            return Err(too_large());
        }
    }
    match Limited::new(body, limit).collect().await {
        Ok(c) => Ok(c.to_bytes()),
        Err(e) if e.downcast_ref::<LengthLimitError>().is_some() => Err(too_large()),
        Err(e) => Err(Problem::new(
            Kind::InvalidJson,
            format!("the body could not be read: {e}"),
        )),
    }
}

/// Requires `application/json` (any charset).
pub fn require_json(headers: &HeaderMap) -> Result<(), Problem> {
    let ct = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let mime = ct
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    if mime == "application/json" || (mime.starts_with("application/") && mime.ends_with("+json")) {
        Ok(())
    } else {
        Err(Problem::new(
            Kind::UnsupportedMediaType,
            format!("expected application/json, got {ct:?}"),
        ))
    }
}

/// Locate the filling port in a layered scan.
#[utoipa::path(
    post,
    path = "/v1/locate",
    tag = "locate",
    request_body(content = LocateRequest, content_type = "application/json"),
    responses(
        (status = 200, description = "The port", body = LocateResponse),
        (status = 400, description = "Malformed JSON, a wrong type, an unknown field", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown capture_id", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body too large", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid values, port-not-found or reference-not-found", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Saturated: retry after Retry-After", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn locate(State(state): State<AppState>, headers: HeaderMap, body: Body) -> Response {
    match run(state, headers, body).await {
        Ok(r) => {
            metrics::counter!("portloc_locate_outcomes_total", "outcome" => "found", "method" => r.method_str()).increment(1);
            metrics::histogram!("portloc_locate_confidence").record(r.confidence);
            Json(r).into_response()
        }
        Err(p) => {
            let outcome = if p.kind() == Some(Kind::PortNotFound) {
                "not_found"
            } else {
                "error"
            };
            metrics::counter!("portloc_locate_outcomes_total", "outcome" => outcome, "method" => "-").increment(1);
            ProblemResponse(p).into_response()
        }
    }
}

async fn run(state: AppState, headers: HeaderMap, body: Body) -> Result<LocateResponse, Problem> {
    require_json(&headers)?;
    // Bounded: past the cap a client is told to come back, nothing queues in memory.
    let permit = state
        .locate_permits
        .clone()
        .try_acquire_owned()
        .map_err(|_| Problem::new(Kind::Overloaded, "all locate slots are busy").retry_after(1))?;
    let bytes = read_body(&headers, body, state.config.limits.max_body_bytes).await?;
    let limits = state.config.limits.scan_limits();
    let (req, resp) = tokio::task::spawn_blocking(move || {
        let _permit = permit;
        api::locate_inline(&bytes, limits)
    })
    .await
    .map_err(|e| Problem::new(Kind::Internal, format!("the locate task failed: {e}")))??;
    if let Some(r) = resp {
        return Ok(r);
    }
    // A stored capture.
    let id = req.capture_id.clone().unwrap_or_default();
    let capture = state
        .storage
        .get_capture(&id)
        .await
        .map_err(|e| crate::api::jobs::storage_problem(&e))?;
    let Some(capture) = capture else {
        return Err(Problem::at(
            Kind::NotFound,
            "/capture_id",
            format!("no capture {id:?}"),
        ));
    };
    let permit = state
        .locate_permits
        .clone()
        .try_acquire_owned()
        .map_err(|_| Problem::new(Kind::Overloaded, "all locate slots are busy").retry_after(1))?;
    let opts = req.options();
    let mut r = tokio::task::spawn_blocking(move || {
        let _permit = permit;
        let scan: ScanDto = api::decode_json(&capture.body)?;
        let scan: crate::engine::Scan = scan.into();
        api::locate(&scan, &opts, limits)
    })
    .await
    .map_err(|e| Problem::new(Kind::Internal, format!("the locate task failed: {e}")))??;
    r.diagnostics.capture_id = Some(id);
    Ok(r)
}
