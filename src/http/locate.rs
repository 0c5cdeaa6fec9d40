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
        (status = 404, description = "Unknown capture_id or bay", body = Problem, content_type = "application/problem+json"),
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

/// Records the time a stage of an inline locate took since `since`, in
/// `portloc_locate_stage_seconds{stage}` (read, wait for a core, decode,
/// engine, encode, record): where a locate's time goes, by the
/// server's own clock.
fn stage_time(stage: &'static str, since: std::time::Instant) {
    metrics::histogram!("portloc_locate_stage_seconds", "stage" => stage)
        .record(since.elapsed().as_secs_f64());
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
    let t_record = std::time::Instant::now();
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
    // its own task: a write that outlasts the budget is not cut off half-way
    // (it still lands, and leaves the writer as it found it); only the
    // answer stops waiting for it
    let storage = state.storage.clone();
    let write = tokio::spawn(async move { storage.put_result(new).await });
    let stored = match tokio::time::timeout(RECORD_BUDGET, write).await {
        Ok(Ok(r)) => r.map_err(|e| e.to_string()),
        Ok(Err(e)) => Err(format!("the record task failed: {e}")),
        Err(_) => Err(format!("no answer within {} ms", RECORD_BUDGET.as_millis())),
    };
    stage_time("record", t_record);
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
    let t_read = std::time::Instant::now();
    let bytes = match read_body(&headers, body, state.config.limits.max_body_bytes).await {
        Ok(b) => b,
        Err(p) => return (Err(p), None),
    };
    stage_time("read", t_read);
    let limits = state.config.limits.scan_limits();
    let keep_scan = state.config.results_store_inline_scans;
    let pool = tokio::runtime::Handle::current();
    let cpu = cpu_permit(&state).await;
    let joined = tokio::task::spawn_blocking(move || {
        // moved in: a client that goes away does not free the slot while the engine runs
        let permit = permit;
        let _cpu = cpu;
        let t = std::time::Instant::now();
        let mut req: LocateRequest = api::decode_locate(format, &bytes)?;
        drop(bytes);
        let decode_us = t.elapsed().as_micros() as u64;
        stage_time("decode", t);
        api::check_source_parts(req.scan.is_some(), req.capture_id.is_some())?;
        let dto = match req.scan.take() {
            Some(dto) if req.bay.is_none() => dto,
            scan => {
                // a bay or a stored capture must be read first
                req.scan = scan;
                return Ok::<_, Problem>(Stage::Deferred { req, permit });
            }
        };
        let scan = std::sync::Arc::new(dto.into_scan(None, "/scan")?);
        // the inline scan for the record, encoded on another blocking
        // thread while the engine runs (both under this slot: the scan is
        // shared, not copied)
        let kept = keep_scan.then(|| {
            let scan = scan.clone();
            pool.spawn_blocking(move || {
                let t = std::time::Instant::now();
                let e = crate::storage::EncodedScan::encode(&scan);
                stage_time("encode", t);
                e
            })
        });
        let t = std::time::Instant::now();
        let out = api::locate(&scan, &req.options(), limits).map(|mut r| {
            r.diagnostics.decode_us = Some(decode_us);
            r
        });
        stage_time("engine", t);
        // waited for here, so that the slot is held until both are done
        // even when the client goes away
        let kept = kept.and_then(|task| pool.block_on(task).ok());
        Ok(Stage::Done {
            req,
            out,
            kept,
            permit,
        })
    })
    .await;
    let (mut req, permit) = match joined {
        Ok(Ok(Stage::Done {
            req,
            out,
            kept,
            permit,
        })) => {
            return (
                out,
                Some(Record {
                    request: req,
                    scan: kept,
                    permit: Some(permit),
                }),
            );
        }
        Ok(Ok(Stage::Deferred { req, permit })) => (req, permit),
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
    // No slot is held while the bay or the capture is read.
    drop(permit);
    let bay = match &req.bay {
        Some(id) => match super::store::fetch_bay(&state, id, None).await {
            Ok(b) => Some(b),
            Err(ProblemResponse(p)) => return (Err(p), None),
        },
        None => None,
    };
    let inline = req.scan.take();
    let scan = match inline {
        Some(dto) => match dto.into_scan(bay.as_ref().map(|b| &b.settings.sensor), "/scan") {
            Ok(s) => s,
            Err(p) => return (Err(p), None),
        },
        None => {
            let id = req.capture_id.clone().unwrap_or_default();
            match state.storage.get_capture(&id).await {
                Ok(Some(c)) => match super::store::decode_scan(c.scan).await {
                    Ok(s) => s,
                    Err(ProblemResponse(p)) => return (Err(p), None),
                },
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
            }
        }
    };
    let Ok(permit) = state.locate_permits.clone().try_acquire_owned() else {
        return (
            Err(Problem::new(Kind::Overloaded, "all locate slots are busy").retry_after(1)),
            None,
        );
    };
    let opts = match &bay {
        Some(b) => b.options_over(&req.options()),
        None => req.options(),
    };
    let inline = req.capture_id.is_none();
    let cpu = cpu_permit(&state).await;
    let joined = tokio::task::spawn_blocking(move || {
        let permit = permit;
        let _cpu = cpu;
        let out = api::bays::locate_through(&scan, &opts, limits, bay.as_ref());
        let kept = (keep_scan && inline).then(|| crate::storage::EncodedScan::encode(&scan));
        (out, kept, permit)
    })
    .await;
    let (out, kept, permit) = match joined {
        Ok((out, kept, permit)) => (out, kept, Some(permit)),
        Err(e) => (
            Err(Problem::new(
                Kind::Internal,
                format!("the locate task failed: {e}"),
            )),
            None,
            None,
        ),
    };
    let capture_id = req.capture_id.clone();
    let out = out.map(|mut r| {
        r.diagnostics.capture_id = capture_id;
        r
    });
    (
        out,
        Some(Record {
            request: req,
            scan: kept,
            permit,
        }),
    )
}

/// A turn on a core for a locate's decode and engine (see
/// `AppState::cpu_permits`), waited for in the locate's slot. The semaphore
/// is never closed; were it, the locate would run without a turn.
async fn cpu_permit(state: &AppState) -> Option<tokio::sync::OwnedSemaphorePermit> {
    let t = std::time::Instant::now();
    let permit = state.cpu_permits.clone().acquire_owned().await.ok();
    stage_time("wait", t);
    permit
}

/// The first stage of a locate, on the blocking pool: decoded and, for an
/// inline scan without a bay, located.
enum Stage {
    Done {
        req: LocateRequest,
        out: Result<LocateResponse, Problem>,
        kept: Option<crate::storage::EncodedScan>,
        permit: tokio::sync::OwnedSemaphorePermit,
    },
    Deferred {
        req: LocateRequest,
        permit: tokio::sync::OwnedSemaphorePermit,
    },
}
