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
    // gzip was decoded (and its header removed) by the decompression layer,
    // which passes any other encoding through to be refused here
    if let Some(enc) = headers.get(header::CONTENT_ENCODING) {
        let e = enc.to_str().unwrap_or("").trim().to_ascii_lowercase();
        if !e.is_empty() && e != "identity" {
            return Err(Problem::new(
                Kind::UnsupportedMediaType,
                format!("Content-Encoding {e:?} is not supported: send gzip or none"),
            ));
        }
    }
    if let Some(len) = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok())
    {
        if len > limit as u64 {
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

/// Reads and drops a body that will not be used (a shed locate), chunk by
/// chunk, up to `limit` bytes and for at most [`DISCARD_BUDGET`]: the
/// connection then stays open for the client's retry, instead of being
/// closed under a body still arriving (which costs a reconnect and can reset
/// the connection before the client reads the 503).
async fn discard_body(body: Body, limit: usize) {
    let mut body = Limited::new(body, limit);
    let _ = tokio::time::timeout(DISCARD_BUDGET, async {
        while let Some(Ok(_)) = body.frame().await {}
    })
    .await;
}

/// The longest a shed locate spends discarding its body.
pub const DISCARD_BUDGET: std::time::Duration = std::time::Duration::from_millis(500);

/// Requires `application/json` (any charset).
pub fn require_json(headers: &HeaderMap) -> Result<(), Problem> {
    match body_format(headers) {
        Ok(api::BodyFormat::Json) => Ok(()),
        _ => Err(Problem::new(
            Kind::UnsupportedMediaType,
            format!("expected application/json, got {:?}", content_type(headers)),
        )),
    }
}

fn content_type(headers: &HeaderMap) -> &str {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
}

/// `application/json` (any charset, or `+json`) or `application/cbor`
/// (or `+cbor`); any other content type is a 415.
pub fn body_format(headers: &HeaderMap) -> Result<api::BodyFormat, Problem> {
    let ct = content_type(headers);
    let mime = ct
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    if mime == "application/json" || (mime.starts_with("application/") && mime.ends_with("+json")) {
        Ok(api::BodyFormat::Json)
    } else if mime == "application/cbor"
        || (mime.starts_with("application/") && mime.ends_with("+cbor"))
    {
        Ok(api::BodyFormat::Cbor)
    } else {
        Err(Problem::new(
            Kind::UnsupportedMediaType,
            format!("expected application/json or application/cbor, got {ct:?}"),
        ))
    }
}

/// Locate the filling port in a layered scan.
#[utoipa::path(
    post,
    path = "/v1/locate",
    tag = "locate",
    request_body(
        description = "The request as JSON, or the same fields as CBOR (RFC 8949): numbers may be floats of any width or integers, a null distance means no return",
        content(
            (LocateRequest = "application/json"),
            (LocateRequest = "application/cbor"),
        )
    ),
    responses(
        (status = 200, description = "The port", body = LocateResponse),
        (status = 400, description = "Malformed JSON or CBOR, a wrong type, an unknown field", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown capture_id", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body too large", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Neither JSON nor CBOR", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid values, port-not-found or reference-not-found", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Saturated (overloaded), or the storage is down for a capture_id locate (storage-unavailable): retry after Retry-After", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn locate(State(state): State<AppState>, headers: HeaderMap, body: Body) -> Response {
    let t0 = std::time::Instant::now();
    let (outcome, record) = run(state.clone(), headers, body).await;
    let outcome = match (outcome, record) {
        (out, Some(rec)) => record_result(&state, rec, out, t0).await,
        (out, None) => out,
    };
    match outcome {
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

/// What a decoded locate leaves for the audit trail.
pub struct Record {
    /// The request without its scan.
    pub request: LocateRequest,
    /// The inline scan in its stored form, when it is to be kept.
    pub scan: Option<crate::storage::EncodedScan>,
    /// The locate slot, held until the result is recorded: what waits for
    /// the database counts against `max_concurrent_locates` too, so a slow
    /// write sheds new work (503) instead of queueing it in memory.
    pub permit: Option<tokio::sync::OwnedSemaphorePermit>,
}

/// How long a locate waits for its result to be recorded before it answers
/// without it (storage down or congested: the answer is never held hostage).
pub const RECORD_BUDGET: std::time::Duration = std::time::Duration::from_secs(2);

/// Stores the result and puts its id into the answer. Storage being down
/// (or slower than [`RECORD_BUDGET`]) does not stop a locate: the answer
/// then has no `result_id`.
async fn record_result(
    state: &AppState,
    rec: Record,
    out: Result<LocateResponse, Problem>,
    t0: std::time::Instant,
) -> Result<LocateResponse, Problem> {
    let _permit = rec.permit; // released once the result is recorded (or given up)
    let (outcome, response, confidence, engine_us) = match &out {
        Ok(r) => (
            "found",
            serde_json::to_value(r).unwrap_or_default(),
            Some(r.confidence),
            Some(r.diagnostics.engine_us),
        ),
        Err(p) => (
            if p.kind() == Some(Kind::PortNotFound) {
                "not_found"
            } else {
                "error"
            },
            serde_json::to_value(p).unwrap_or_default(),
            None,
            None,
        ),
    };
    let new = crate::storage::NewResult {
        source: "locate".into(),
        job_id: None,
        position_label: None,
        position_index: None,
        capture_id: rec.request.capture_id.clone(),
        request: serde_json::to_value(&rec.request).unwrap_or_default(),
        scan: rec.scan,
        outcome: outcome.into(),
        response,
        confidence,
        engine_us,
        total_us: Some(t0.elapsed().as_micros() as u64),
    };
    let stored = match tokio::time::timeout(RECORD_BUDGET, state.storage.put_result(new)).await {
        Ok(r) => r.map_err(|e| e.to_string()),
        Err(_) => Err(format!("no answer within {} ms", RECORD_BUDGET.as_millis())),
    };
    match stored {
        Ok(meta) => match out {
            Ok(mut r) => {
                r.result_id = Some(meta.id);
                Ok(r)
            }
            Err(mut p) => {
                p.result_id = Some(meta.id);
                Err(p)
            }
        },
        Err(e) => {
            tracing::warn!(error = %e, "the result could not be stored; answering without result_id");
            metrics::counter!("portloc_results_store_failures_total").increment(1);
            out
        }
    }
}

async fn run(
    state: AppState,
    headers: HeaderMap,
    body: Body,
) -> (Result<LocateResponse, Problem>, Option<Record>) {
    let format = match body_format(&headers) {
        Ok(f) => f,
        Err(p) => return (Err(p), None),
    };
    // Bounded: past the cap a client is told to come back, nothing queues in memory.
    let Ok(permit) = state.locate_permits.clone().try_acquire_owned() else {
        discard_body(body, state.config.limits.max_body_bytes).await;
        return (
            Err(Problem::new(Kind::Overloaded, "all locate slots are busy").retry_after(1)),
            None,
        );
    };
    let bytes = match read_body(&headers, body, state.config.limits.max_body_bytes).await {
        Ok(b) => b,
        Err(p) => return (Err(p), None),
    };
    let limits = state.config.limits.scan_limits();
    let keep_scan = state.config.results_store_inline_scans;
    let joined = tokio::task::spawn_blocking(move || {
        // moved in: a client that goes away does not free the slot while the engine runs
        let permit = permit;
        let t = std::time::Instant::now();
        let mut req: LocateRequest = api::decode(format, &bytes)?;
        let decode_us = t.elapsed().as_micros() as u64;
        let scan: Option<crate::engine::Scan> = req.scan.take().map(Into::into);
        let out =
            api::check_source_parts(scan.is_some(), req.capture_id.is_some()).and_then(|_| {
                match &scan {
                    Some(scan) => api::locate(scan, &req.options(), limits).map(|mut r| {
                        r.diagnostics.decode_us = Some(decode_us);
                        Some(r)
                    }),
                    None => Ok(None),
                }
            });
        // the inline scan for the record, encoded here under the slot
        let kept = scan
            .filter(|_| keep_scan && req.capture_id.is_none())
            .map(|s| crate::storage::EncodedScan::encode(&s));
        Ok::<_, Problem>((req, out, kept, permit))
    })
    .await;
    let (req, out, kept, permit) = match joined {
        Ok(Ok(x)) => x,
        Ok(Err(p)) => return (Err(p), None),
        Err(e) => {
            return (
                Err(Problem::new(
                    Kind::Internal,
                    format!("the locate task failed: {e}"),
                )),
                None,
            )
        }
    };
    // located (or refused) inline; Ok(None) is a stored capture's locate
    if let Some(out) = out.transpose() {
        return (
            out,
            Some(Record {
                request: req,
                scan: kept,
                permit: Some(permit),
            }),
        );
    }
    // A stored capture: no slot is held while it is read.
    drop(permit);
    let id = req.capture_id.clone().unwrap_or_default();
    let capture = match state.storage.get_capture(&id).await {
        Ok(Some(c)) => c,
        Ok(None) => {
            return (
                Err(Problem::at(
                    Kind::NotFound,
                    "/capture_id",
                    format!("no capture {id:?}"),
                )),
                None,
            )
        }
        Err(e) => return (Err(crate::api::jobs::storage_problem(&e)), None),
    };
    let Ok(permit) = state.locate_permits.clone().try_acquire_owned() else {
        return (
            Err(Problem::new(Kind::Overloaded, "all locate slots are busy").retry_after(1)),
            None,
        );
    };
    let opts = req.options();
    let joined = tokio::task::spawn_blocking(move || {
        let permit = permit;
        let out = capture
            .scan
            .decode()
            .map_err(|e| Problem::new(Kind::Internal, e.to_string()))
            .and_then(|scan| api::locate(&scan, &opts, limits));
        (out, permit)
    })
    .await;
    let (out, permit) = match joined {
        Ok((out, permit)) => (out, Some(permit)),
        Err(e) => (
            Err(Problem::new(
                Kind::Internal,
                format!("the locate task failed: {e}"),
            )),
            None,
        ),
    };
    let out = out.map(|mut r| {
        r.diagnostics.capture_id = Some(id);
        r
    });
    (
        out,
        Some(Record {
            request: req,
            scan: None,
            permit,
        }),
    )
}
