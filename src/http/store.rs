//! Captures and jobs routes.

use super::extract::{ProblemPath, ProblemQuery};
use super::locate::{read_body, require_json};
use super::{AppState, ProblemResponse};
use crate::api::{self, dto::*, jobs::*};
use crate::engine;
use crate::problem::{Kind, Problem};
use crate::storage::{
    CaptureDeletion, EncodedScan, Idempotency, JobFilter, NewCapture, NewJob, PageRequest,
    StoredScan,
};
use axum::body::Body;
use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

type Res = Result<Response, ProblemResponse>;

fn sp(e: crate::storage::StorageError) -> ProblemResponse {
    ProblemResponse(storage_problem(&e))
}

/// Encodes a scan into its stored form on a blocking thread (CPU-bound).
pub(crate) async fn encode_scan(scan: engine::Scan) -> Result<EncodedScan, ProblemResponse> {
    tokio::task::spawn_blocking(move || EncodedScan::encode(&scan))
        .await
        .map_err(|e| ProblemResponse(Problem::new(Kind::Internal, e.to_string())))
}

/// Decodes a stored scan on a blocking thread; a scan that cannot be read
/// back is the service's fault (500), not the client's.
pub(crate) async fn decode_scan(scan: StoredScan) -> Result<engine::Scan, ProblemResponse> {
    let decoded = tokio::task::spawn_blocking(move || scan.decode())
        .await
        .map_err(|e| ProblemResponse(Problem::new(Kind::Internal, e.to_string())))?;
    decoded.map_err(|e| ProblemResponse(Problem::new(Kind::Internal, e.to_string())))
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct CaptureCreated {
    pub id: String,
    pub created_at: String,
    pub layers: u64,
    pub samples: u64,
    pub sha256: String,
    pub size_bytes: u64,
    /// The bay it was scanned at.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bay_id: Option<String>,
}

/// The bay a request names (a path or query parameter `name`, or a body
/// field at `/bay`), read now: 400 for a malformed id, 404 for none.
pub(crate) async fn fetch_bay(
    st: &AppState,
    id: &str,
    param: Option<&str>,
) -> Result<api::bays::ResolvedBay, ProblemResponse> {
    match param {
        Some(name) => api::bays::check_bay_param(name, id)?,
        None => api::bays::check_bay_field("/bay", id)?,
    }
    let Some(rec) = st.storage.get_bay(id).await.map_err(sp)? else {
        let p = match param {
            Some(name) => Problem::param(Kind::NotFound, name, format!("no bay {id:?}")),
            None => Problem::at(Kind::NotFound, "/bay", format!("no bay {id:?}")),
        };
        return Err(ProblemResponse(p));
    };
    Ok(api::bays::ResolvedBay::from_record(&rec)?)
}

fn rfc3339(t: time::OffsetDateTime) -> String {
    t.format(&time::format_description::well_known::Rfc3339)
        .unwrap_or_default()
}

impl From<crate::storage::CaptureMeta> for CaptureCreated {
    fn from(m: crate::storage::CaptureMeta) -> Self {
        CaptureCreated {
            id: m.id,
            created_at: rfc3339(m.created_at),
            layers: m.layers,
            samples: m.samples,
            sha256: m.sha256,
            size_bytes: m.size_bytes,
            bay_id: m.bay_id,
        }
    }
}

/// Query of a CSV capture: the sensor pose.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct CsvPose {
    /// The bay it is scanned at: its sensor is the default pose, and the
    /// bay's newest capture is what its PLC locates.
    pub bay: Option<String>,
    pub x_mm: Option<f64>,
    pub y_mm: Option<f64>,
    pub yaw_deg: Option<f64>,
    pub angle_direction: Option<AngleDirectionDto>,
}

/// Store a layered scan: JSON (the `scan` object of a locate) or CSV
/// (`z_mm,angle_deg,distance_mm[,quality][,rotation]`, pose in the query).
#[utoipa::path(post, path = "/v1/captures", tag = "captures", params(CsvPose),
    request_body(content(
        (ScanDto = "application/json"),
        (String = "text/csv")
    )),
    responses(
        (status = 201, description = "Stored", body = CaptureCreated, headers(("location" = String, description = "/v1/captures/{id}"))),
        (status = 400, description = "Malformed JSON or CSV (line and column named)", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown bay (the `bay` parameter)", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Too large", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Neither JSON nor CSV", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid values", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn create_capture(
    State(st): State<AppState>,
    ProblemQuery(pose): ProblemQuery<CsvPose>,
    headers: HeaderMap,
    body: Body,
) -> Res {
    let ct = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_ascii_lowercase();
    let is_csv = ct.starts_with("text/csv");
    if !is_csv {
        require_json(&headers)?;
    }
    let bay = match &pose.bay {
        Some(id) => Some(fetch_bay(&st, id, Some("bay")).await?),
        None => None,
    };
    let bay_sensor = bay.as_ref().map(|b| &b.settings.sensor);
    let bytes = read_body(&headers, body, st.config.limits.max_body_bytes).await?;
    let limits = st.config.limits.scan_limits();
    let scan: engine::Scan = if is_csv {
        let pose = CsvPose {
            x_mm: pose.x_mm.or(bay_sensor.map(|s| s.x_mm)),
            y_mm: pose.y_mm.or(bay_sensor.map(|s| s.y_mm)),
            yaw_deg: pose.yaw_deg.or(bay_sensor.map(|s| s.yaw_deg)),
            angle_direction: pose
                .angle_direction
                .or(bay_sensor.map(|s| s.angle_direction)),
            bay: None,
        };
        let (Some(x), Some(y), Some(yaw)) = (pose.x_mm, pose.y_mm, pose.yaw_deg) else {
            let missing = [
                ("x_mm", pose.x_mm),
                ("y_mm", pose.y_mm),
                ("yaw_deg", pose.yaw_deg),
            ]
            .into_iter()
            .find(|(_, v)| v.is_none())
            .map_or("x_mm", |(n, _)| n);
            return Err(ProblemResponse(Problem::param(
                Kind::ValidationFailed,
                missing,
                "a CSV capture needs x_mm, y_mm and yaw_deg in the query (or a bay)",
            )));
        };
        let dir = pose.angle_direction.unwrap_or_default();
        let text = std::str::from_utf8(&bytes).map_err(|_| {
            ProblemResponse(Problem::new(Kind::InvalidCapture, "the CSV is not UTF-8"))
        })?;
        let rotations = crate::formats::parse_csv(text, dir.into()).map_err(|e| {
            let mut p = Problem::new(Kind::InvalidCapture, e.to_string());
            p.line = Some(e.line);
            p.column = e.column.clone();
            ProblemResponse(p)
        })?;
        // the bay's sigmas go with its pose when the query gives none of it
        let mut sensor = match bay_sensor {
            Some(b) => engine::SensorPose::from(b),
            None => engine::SensorPose::new(x, y, yaw, dir.into()),
        };
        (sensor.x_mm, sensor.y_mm, sensor.yaw_deg, sensor.direction) = (x, y, yaw, dir.into());
        engine::Scan { sensor, rotations }
    } else {
        api::decode_scan_json(&bytes)?.into_scan(bay_sensor, "")?
    };
    scan.validate(&limits)
        .map_err(|e| ProblemResponse(api::problem_of(&engine::LocateError::InvalidScan(e))))?;
    let meta = st
        .storage
        .put_capture(NewCapture {
            scan: encode_scan(scan).await?,
            bay_id: bay.map(|b| b.id),
        })
        .await
        .map_err(sp)?;
    let loc = format!("/v1/captures/{}", meta.id);
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, loc)],
        Json(CaptureCreated::from(meta)),
    )
        .into_response())
}

#[derive(Debug, Serialize, ToSchema)]
pub struct CaptureOut {
    #[serde(flatten)]
    pub meta: CaptureCreated,
    pub scan: ScanDto,
}

/// A stored capture, with its scan.
#[utoipa::path(get, path = "/v1/captures/{id}", tag = "captures", params(("id" = String, Path, description = "Capture id")),
    responses((status = 200, description = "The capture", body = CaptureOut),
              (status = 404, description = "No such capture", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn get_capture(State(st): State<AppState>, ProblemPath(id): ProblemPath<String>) -> Res {
    let c = st.storage.get_capture(&id).await.map_err(sp)?;
    let Some(c) = c else {
        return Err(ProblemResponse(Problem::new(
            Kind::NotFound,
            format!("no capture {id:?}"),
        )));
    };
    // the JSON the client sent, regenerated from the stored scan
    let scan = ScanDto::from(&decode_scan(c.scan).await?);
    Ok(Json(CaptureOut {
        meta: c.meta.into(),
        scan,
    })
    .into_response())
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct CaptureListQuery {
    /// 1..=1000, default 50.
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<u32>,
    /// From `next_cursor` of the previous page.
    pub cursor: Option<String>,
    /// Only this bay's captures (pass the same bay with the cursor).
    pub bay: Option<String>,
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct JobListQuery {
    /// 1..=1000, default 50.
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<u32>,
    /// From `next_cursor` of the previous page.
    pub cursor: Option<String>,
    /// Only jobs in this state (another value: 422).
    #[param(value_type = Option<JobStatusDto>)]
    pub status: Option<String>,
    /// Only jobs of this kind: `positions` or `calibration` (another value: 422).
    #[param(value_type = Option<JobKindDto>)]
    pub kind: Option<String>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct CaptureList {
    pub items: Vec<CaptureCreated>,
    /// Give it as `cursor` for the next page; null on the last.
    #[schema(required = true)]
    pub next_cursor: Option<String>,
}

fn limit_of(limit: Option<u32>) -> Result<u32, ProblemResponse> {
    match limit {
        None => Ok(50),
        Some(l) if (1..=1000).contains(&l) => Ok(l),
        Some(_) => Err(ProblemResponse(Problem::param(
            Kind::ValidationFailed,
            "limit",
            "must be 1..=1000",
        ))),
    }
}

/// Captures, newest first.
#[utoipa::path(get, path = "/v1/captures", tag = "captures", params(CaptureListQuery),
    responses((status = 200, description = "A page", body = CaptureList),
              (status = 422, description = "Bad limit or cursor", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn list_captures(
    State(st): State<AppState>,
    ProblemQuery(q): ProblemQuery<CaptureListQuery>,
) -> Res {
    let limit = limit_of(q.limit)?;
    if let Some(b) = &q.bay {
        api::bays::check_bay_param("bay", b)?;
    }
    let page = st
        .storage
        .list_captures(
            PageRequest::new(q.cursor.as_deref(), limit),
            q.bay.as_deref(),
        )
        .await
        .map_err(sp)?;
    Ok(Json(CaptureList {
        items: page.items.into_iter().map(Into::into).collect(),
        next_cursor: page.next_cursor,
    })
    .into_response())
}

/// Delete a capture (refused while a queued or running job refers to it).
#[utoipa::path(delete, path = "/v1/captures/{id}", tag = "captures", params(("id" = String, Path, description = "Capture id")),
    responses((status = 204, description = "Deleted"),
              (status = 404, description = "No such capture", body = Problem, content_type = "application/problem+json"),
              (status = 409, description = "A queued or running job refers to it", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn delete_capture(
    State(st): State<AppState>,
    ProblemPath(id): ProblemPath<String>,
) -> Res {
    match st.storage.delete_capture(&id).await.map_err(sp)? {
        CaptureDeletion::Deleted => Ok(StatusCode::NO_CONTENT.into_response()),
        CaptureDeletion::NotFound => Err(ProblemResponse(Problem::new(
            Kind::NotFound,
            format!("no capture {id:?}"),
        ))),
        CaptureDeletion::Referenced => Err(ProblemResponse(Problem::new(
            Kind::Conflict,
            "a queued or running job refers to this capture",
        ))),
    }
}

/// Submit a multi-position run.
#[utoipa::path(post, path = "/v1/jobs", tag = "jobs",
    params(("Idempotency-Key" = Option<String>, Header, description = "Same key and body: the original job; kept at least 24 h")),
    request_body(content = JobRequest, content_type = "application/json"),
    responses(
        (status = 202, description = "Queued", body = JobAccepted, headers(("location" = String, description = "/v1/jobs/{id}"))),
        (status = 200, description = "A replay of an earlier request with the same Idempotency-Key", body = JobAccepted),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The first request with this key is still being processed", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Too large", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid values, an unknown capture_id (pointer /positions/<i>/capture_id), a callback host not allowed, or a key reused with another body", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "The job queue is full", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn create_job(State(st): State<AppState>, headers: HeaderMap, body: Body) -> Res {
    require_json(&headers)?;
    let bytes = read_body(&headers, body, st.config.limits.max_body_bytes).await?;
    let req: JobRequest = api::decode_json(&bytes)?;
    let bay = match &req.bay {
        Some(id) => Some(fetch_bay(&st, id, None).await?),
        None => None,
    };
    validate_job(
        &req,
        st.config.limits.scan_limits(),
        &st.config.callback_allow_hosts,
        bay.as_ref(),
    )?;
    for (i, p) in req.positions.iter().enumerate() {
        if let Some(id) = &p.capture_id {
            if st.storage.get_capture_meta(id).await.map_err(sp)?.is_none() {
                return Err(ProblemResponse(Problem::at(
                    Kind::ValidationFailed,
                    format!("/positions/{i}/capture_id"),
                    format!("no capture {id:?}"),
                )));
            }
        }
    }
    let idempotency = match headers.get("idempotency-key") {
        None => None,
        Some(v) => {
            let key = v
                .to_str()
                .ok()
                .filter(|k| !k.is_empty() && k.len() <= 255)
                .ok_or_else(|| {
                    ProblemResponse(Problem::new(
                        Kind::ValidationFailed,
                        "Idempotency-Key must be 1..255 visible ASCII characters",
                    ))
                })?;
            Some(Idempotency {
                key: key.to_string(),
                request_sha256: crate::storage::sha256_hex(&bytes),
            })
        }
    };
    let request = serde_json::to_value(&req)
        .map_err(|e| ProblemResponse(Problem::new(Kind::Internal, e.to_string())))?;
    let enq = st
        .storage
        .enqueue(NewJob {
            request,
            max_attempts: st.config.jobs.max_attempts,
            max_queue: st.config.jobs.max_queue,
            idempotency,
        })
        .await
        .map_err(sp)?;
    st.job_waker.wake();
    tracing::Span::current().record("job_id", enq.job.id.as_str());
    tracing::info!(replayed = enq.replayed, "job submitted");
    let loc = format!("/v1/jobs/{}", enq.job.id);
    let status = if enq.replayed {
        StatusCode::OK
    } else {
        StatusCode::ACCEPTED
    };
    Ok((
        status,
        [(header::LOCATION, loc)],
        Json(JobAccepted {
            id: enq.job.id,
            status: enq.job.status.into(),
        }),
    )
        .into_response())
}

/// The job document of the runner (also the callback body), as its DTO: what
/// is served is what the spec declares.
pub fn job_out(j: &crate::storage::JobRecord) -> Result<JobOut, ProblemResponse> {
    serde_json::from_value(crate::jobs::job_json(j)).map_err(|e| {
        ProblemResponse(Problem::new(
            Kind::Internal,
            format!("job {:?} cannot be represented: {e}", j.id),
        ))
    })
}

/// A job with its positions, fused centre and, given the truth, the paper's error figures.
#[utoipa::path(get, path = "/v1/jobs/{id}", tag = "jobs", params(("id" = String, Path, description = "Job id")),
    responses((status = 200, description = "The job", body = JobOut),
              (status = 404, description = "No such job", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn get_job(State(st): State<AppState>, ProblemPath(id): ProblemPath<String>) -> Res {
    match st.storage.get_job(&id).await.map_err(sp)? {
        Some(j) => Ok(Json(job_out(&j)?).into_response()),
        None => Err(ProblemResponse(Problem::new(
            Kind::NotFound,
            format!("no job {id:?}"),
        ))),
    }
}

/// Jobs, newest first, optionally by status and kind.
///
/// Every job: positions jobs (`POST /v1/jobs`) and bays' calibration runs
/// (`POST /v1/bays/{bay_id}/calibrations`), told apart by `kind`; a
/// calibration run names its bay and its `calibration_url`.
#[utoipa::path(get, path = "/v1/jobs", tag = "jobs", params(JobListQuery),
    responses((status = 200, description = "A page, newest first", body = JobList),
              (status = 422, description = "Bad status, kind, limit or cursor", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn list_jobs(
    State(st): State<AppState>,
    ProblemQuery(q): ProblemQuery<JobListQuery>,
) -> Res {
    let limit = limit_of(q.limit)?;
    let status = enum_param(
        q.status.as_deref(),
        "status",
        "queued, running, succeeded, failed or cancelled",
    )?;
    let kind = enum_param(q.kind.as_deref(), "kind", "positions or calibration")?;
    let page = st
        .storage
        .list_jobs(
            JobFilter { status, kind },
            PageRequest::new(q.cursor.as_deref(), limit),
        )
        .await
        .map_err(sp)?;
    let items = page
        .items
        .iter()
        .map(job_out)
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Json(JobList {
        items,
        next_cursor: page.next_cursor,
    })
    .into_response())
}

/// A query parameter naming one of a stored enum's values, if given: a 422
/// naming `param` and the `expected` values otherwise.
fn enum_param<T: std::str::FromStr>(
    value: Option<&str>,
    param: &'static str,
    expected: &'static str,
) -> Result<Option<T>, ProblemResponse> {
    value
        .map(|v| v.parse::<T>())
        .transpose()
        .map_err(|_| ProblemResponse(Problem::param(Kind::ValidationFailed, param, expected)))
}

/// Cancel: a queued job never runs; a running one stops at the next position.
#[utoipa::path(post, path = "/v1/jobs/{id}/cancel", tag = "jobs", params(("id" = String, Path, description = "Job id")),
    responses((status = 200, description = "The job after the request", body = JobOut),
              (status = 404, description = "No such job", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn cancel_job(State(st): State<AppState>, ProblemPath(id): ProblemPath<String>) -> Res {
    match st.storage.request_cancel(&id).await.map_err(sp)? {
        Some(j) => {
            st.job_waker.wake();
            Ok(Json(job_out(&j)?).into_response())
        }
        None => Err(ProblemResponse(Problem::new(
            Kind::NotFound,
            format!("no job {id:?}"),
        ))),
    }
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct AppendQuery {
    /// Height of the appended rotations (mm).
    pub z_mm: f64,
}

/// Append the rotations of one slide height to a capture, as the capture
/// agent records them: RPLIDAR `ultra_simple` output (`text/plain`) or ROS
/// `sensor_msgs/LaserScan` messages as rosbridge JSON (`application/json`),
/// converted to the capture's conventions.
#[utoipa::path(post, path = "/v1/captures/{id}/layers", tag = "captures",
    params(("id" = String, Path, description = "Capture id"), AppendQuery),
    request_body(content(
        (String = "text/plain"),
        (RosbridgeMessageDto = "application/json")
    )),
    responses(
        (status = 200, description = "The capture after the append", body = CaptureCreated),
        (status = 400, description = "A malformed line or message (line and column named)", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such capture", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The capture changed concurrently; retry", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Too large", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Neither text/plain nor application/json", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid values", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn append_layers(
    State(st): State<AppState>,
    ProblemPath(id): ProblemPath<String>,
    ProblemQuery(q): ProblemQuery<AppendQuery>,
    headers: HeaderMap,
    body: Body,
) -> Res {
    let ct = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_ascii_lowercase();
    let ultra = ct.starts_with("text/plain");
    if !ultra {
        require_json(&headers)?;
    }
    if !q.z_mm.is_finite() {
        return Err(ProblemResponse(Problem::param(
            Kind::ValidationFailed,
            "z_mm",
            "must be finite",
        )));
    }
    let bytes = read_body(&headers, body, st.config.limits.max_body_bytes).await?;
    let fmt_err = |e: crate::formats::FormatError| {
        let mut p = Problem::new(Kind::InvalidCapture, e.to_string());
        p.line = Some(e.line);
        p.column = e.column.clone();
        ProblemResponse(p)
    };
    for _ in 0..3 {
        let Some(c) = st.storage.get_capture(&id).await.map_err(sp)? else {
            return Err(ProblemResponse(Problem::new(
                Kind::NotFound,
                format!("no capture {id:?}"),
            )));
        };
        let mut scan = decode_scan(c.scan).await?;
        let dir = scan.sensor.direction;
        let mut rotations = if ultra {
            let text = std::str::from_utf8(&bytes)
                .map_err(|_| ProblemResponse(Problem::new(Kind::InvalidCapture, "not UTF-8")))?;
            let mut r = crate::formats::parse_ultra_simple(text, q.z_mm).map_err(fmt_err)?;
            if dir == engine::AngleDirection::Ccw {
                // ultra_simple angles are clockwise (RPLIDAR)
                for rot in &mut r {
                    for a in &mut rot.angle_deg {
                        *a = (360.0 - *a).rem_euclid(360.0);
                    }
                }
            }
            r
        } else {
            crate::formats::parse_rosbridge(&bytes, q.z_mm, dir).map_err(fmt_err)?
        };
        if rotations.is_empty() {
            return Err(ProblemResponse(Problem::new(
                Kind::InvalidCapture,
                "the body holds no samples",
            )));
        }
        scan.rotations.append(&mut rotations);
        scan.validate(&st.config.limits.scan_limits())
            .map_err(|e| ProblemResponse(api::problem_of(&engine::LocateError::InvalidScan(e))))?;
        let new = NewCapture {
            scan: encode_scan(scan).await?,
            bay_id: None,
        };
        if let Some(meta) = st
            .storage
            .replace_capture(&id, &c.meta.sha256, new)
            .await
            .map_err(sp)?
        {
            return Ok(Json(CaptureCreated::from(meta)).into_response());
        }
    }
    Err(ProblemResponse(
        Problem::new(Kind::Conflict, "the capture changed while appending; retry").retry_after(1),
    ))
}
