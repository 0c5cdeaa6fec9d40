//! Bays and their calibrations: `/v1/bays/...`.

use super::extract::ProblemPath;
use super::locate::{read_body, require_json};
use super::store::fetch_bay;
use super::{AppState, ProblemResponse};
use crate::api::bays::*;
use crate::api::{self, jobs::storage_problem};
use crate::problem::{Kind, Problem};
use crate::storage::{BayPut, NewBay, NewJob};
use axum::body::Body;
use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;

type Res = Result<Response, ProblemResponse>;

fn sp(e: crate::storage::StorageError) -> ProblemResponse {
    ProblemResponse(storage_problem(&e))
}

fn resolved(rec: &crate::storage::BayRecord) -> Result<ResolvedBay, ProblemResponse> {
    Ok(ResolvedBay::from_record(rec)?)
}

/// Create or replace a bay.
#[utoipa::path(put, path = "/v1/bays/{bay_id}", tag = "bays",
    params(("bay_id" = String, Path, description = "The bay's id: [a-z0-9][a-z0-9-]{0,62}", pattern = "^[a-z0-9][a-z0-9-]{0,62}$")),
    request_body(content = BayIn, content_type = "application/json"),
    responses(
        (status = 201, description = "Created", body = BayOut, headers(("location" = String, description = "/v1/bays/{bay_id}"))),
        (status = 200, description = "Replaced (revision + 1; a new sensor pose marks the calibration stale)", body = BayOut),
        (status = 400, description = "Malformed JSON, a wrong field, or a bay_id that is not a slug", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "Another bay has this plc_number", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Too large", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid values (pointer names the field)", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn put_bay(
    State(st): State<AppState>,
    ProblemPath(id): ProblemPath<String>,
    headers: HeaderMap,
    body: Body,
) -> Res {
    check_bay_param("bay_id", &id)?;
    require_json(&headers)?;
    let bytes = read_body(&headers, body, st.config.limits.max_body_bytes).await?;
    let bay: BayIn = api::decode_json(&bytes)?;
    let plc_number = bay.validate(st.config.limits.scan_limits())?;
    let settings = serde_json::to_value(&bay)
        .map_err(|e| ProblemResponse(Problem::new(Kind::Internal, e.to_string())))?;
    let put = st
        .storage
        .put_bay(NewBay {
            id: id.clone(),
            plc_number,
            settings,
        })
        .await
        .map_err(sp)?;
    let (status, rec) = match put {
        BayPut::Created(r) => (StatusCode::CREATED, r),
        BayPut::Replaced(r) => (StatusCode::OK, r),
    };
    tracing::info!(bay = %id, revision = rec.revision, "bay stored");
    let out = resolved(&rec)?.out();
    Ok((
        status,
        [(header::LOCATION, format!("/v1/bays/{id}"))],
        Json(out),
    )
        .into_response())
}

/// Every bay, by id.
#[utoipa::path(get, path = "/v1/bays", tag = "bays",
    responses((status = 200, description = "The bays", body = BayList),
              (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn list_bays(State(st): State<AppState>) -> Res {
    let items = st
        .storage
        .list_bays()
        .await
        .map_err(sp)?
        .iter()
        .map(|r| resolved(r).map(|b| b.out()))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Json(BayList { items }).into_response())
}

/// A bay, with its calibration.
#[utoipa::path(get, path = "/v1/bays/{bay_id}", tag = "bays",
    params(("bay_id" = String, Path, description = "The bay's id")),
    responses((status = 200, description = "The bay", body = BayOut),
              (status = 400, description = "Not a bay id", body = Problem, content_type = "application/problem+json"),
              (status = 404, description = "No such bay", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn get_bay(State(st): State<AppState>, ProblemPath(id): ProblemPath<String>) -> Res {
    let bay = fetch_bay(&st, &id, Some("bay_id")).await?;
    Ok(Json(bay.out()).into_response())
}

/// Delete a bay (its captures, jobs and results stay).
#[utoipa::path(delete, path = "/v1/bays/{bay_id}", tag = "bays",
    params(("bay_id" = String, Path, description = "The bay's id")),
    responses((status = 204, description = "Deleted"),
              (status = 400, description = "Not a bay id", body = Problem, content_type = "application/problem+json"),
              (status = 404, description = "No such bay", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn delete_bay(State(st): State<AppState>, ProblemPath(id): ProblemPath<String>) -> Res {
    check_bay_param("bay_id", &id)?;
    if st.storage.delete_bay(&id).await.map_err(sp)? {
        Ok(StatusCode::NO_CONTENT.into_response())
    } else {
        Err(ProblemResponse(Problem::param(
            Kind::NotFound,
            "bay_id",
            format!("no bay {id:?}"),
        )))
    }
}

/// Calibrate a bay from known-truth positions (runs on the job queue).
#[utoipa::path(post, path = "/v1/bays/{bay_id}/calibrations", tag = "bays",
    params(("bay_id" = String, Path, description = "The bay's id")),
    request_body(content = CalibrationIn, content_type = "application/json"),
    responses(
        (status = 202, description = "Queued", body = CalibrationAccepted, headers(("location" = String, description = "/v1/bays/{bay_id}/calibrations/{id}"))),
        (status = 400, description = "Malformed JSON, a wrong or missing field (e.g. truth_mm)", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such bay", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Too large", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Fewer than 3 positions, invalid values, an unknown capture_id", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "The job queue is full", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn create_calibration(
    State(st): State<AppState>,
    ProblemPath(id): ProblemPath<String>,
    headers: HeaderMap,
    body: Body,
) -> Res {
    let bay = fetch_bay(&st, &id, Some("bay_id")).await?;
    require_json(&headers)?;
    let bytes = read_body(&headers, body, st.config.limits.max_body_bytes).await?;
    let req: CalibrationIn = api::decode_json(&bytes)?;
    let job = CalibrationJob::new(&bay, req, st.config.limits.scan_limits())?;
    for (i, p) in job.positions.iter().enumerate() {
        if let Some(cid) = &p.capture_id {
            if st
                .storage
                .get_capture_meta(cid)
                .await
                .map_err(sp)?
                .is_none()
            {
                return Err(ProblemResponse(Problem::at(
                    Kind::ValidationFailed,
                    format!("/positions/{i}/capture_id"),
                    format!("no capture {cid:?}"),
                )));
            }
        }
    }
    let request = serde_json::to_value(&job)
        .map_err(|e| ProblemResponse(Problem::new(Kind::Internal, e.to_string())))?;
    let enq = st
        .storage
        .enqueue(NewJob {
            request,
            max_attempts: st.config.jobs.max_attempts,
            max_queue: st.config.jobs.max_queue,
            idempotency: None,
        })
        .await
        .map_err(sp)?;
    st.job_waker.wake();
    tracing::info!(bay = %id, calibration = %enq.job.id, "calibration submitted");
    let location = format!("/v1/bays/{id}/calibrations/{}", enq.job.id);
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, location.clone())],
        Json(CalibrationAccepted {
            id: enq.job.id,
            status: CalibrationStatusDto::Queued,
            location,
        }),
    )
        .into_response())
}

/// A bay's calibrations, newest first (at most 100).
#[utoipa::path(get, path = "/v1/bays/{bay_id}/calibrations", tag = "bays",
    params(("bay_id" = String, Path, description = "The bay's id")),
    responses((status = 200, description = "The calibrations", body = CalibrationList),
              (status = 400, description = "Not a bay id", body = Problem, content_type = "application/problem+json"),
              (status = 404, description = "No such bay", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn list_calibrations(
    State(st): State<AppState>,
    ProblemPath(id): ProblemPath<String>,
) -> Res {
    let bay = fetch_bay(&st, &id, Some("bay_id")).await?;
    let jobs = st
        .storage
        .list_bay_calibrations(&id, 100)
        .await
        .map_err(sp)?;
    let items = jobs
        .iter()
        .map(|j| calibration_out(j, Some(&bay)))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Json(CalibrationList { items }).into_response())
}

async fn fetch_calibration(
    st: &AppState,
    bay_id: &str,
    cal_id: &str,
) -> Result<(ResolvedBay, crate::storage::JobRecord, CalibrationOut), ProblemResponse> {
    let bay = fetch_bay(st, bay_id, Some("bay_id")).await?;
    let Some(job) = st
        .storage
        .get_bay_calibration(bay_id, cal_id)
        .await
        .map_err(sp)?
    else {
        return Err(ProblemResponse(Problem::param(
            Kind::NotFound,
            "calibration_id",
            format!("bay {bay_id:?} has no calibration {cal_id:?}"),
        )));
    };
    let out = calibration_out(&job, Some(&bay))?;
    Ok((bay, job, out))
}

/// A calibration: its correction, sigmas, residuals and positions.
#[utoipa::path(get, path = "/v1/bays/{bay_id}/calibrations/{calibration_id}", tag = "bays",
    params(("bay_id" = String, Path, description = "The bay's id"),
           ("calibration_id" = String, Path, description = "The calibration's id")),
    responses((status = 200, description = "The calibration", body = CalibrationOut),
              (status = 400, description = "Not a bay id", body = Problem, content_type = "application/problem+json"),
              (status = 404, description = "No such bay or calibration", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn get_calibration(
    State(st): State<AppState>,
    ProblemPath((bay_id, cal_id)): ProblemPath<(String, String)>,
) -> Res {
    let (_, _, out) = fetch_calibration(&st, &bay_id, &cal_id).await?;
    Ok(Json(out).into_response())
}

/// Apply an earlier successful calibration to the bay again (roll back).
#[utoipa::path(post, path = "/v1/bays/{bay_id}/calibrations/{calibration_id}/apply", tag = "bays",
    params(("bay_id" = String, Path, description = "The bay's id"),
           ("calibration_id" = String, Path, description = "The calibration's id")),
    responses((status = 200, description = "Applied: the bay, revision + 1", body = BayOut),
              (status = 400, description = "Not a bay id", body = Problem, content_type = "application/problem+json"),
              (status = 404, description = "No such bay or calibration", body = Problem, content_type = "application/problem+json"),
              (status = 409, description = "Measured against an earlier sensor pose (calibration-stale)", body = Problem, content_type = "application/problem+json"),
              (status = 422, description = "The calibration did not succeed (calibration-failed)", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn apply_calibration(
    State(st): State<AppState>,
    ProblemPath((bay_id, cal_id)): ProblemPath<(String, String)>,
) -> Res {
    let (bay, job, out) = fetch_calibration(&st, &bay_id, &cal_id).await?;
    if out.status != CalibrationStatusDto::Succeeded {
        let why = out
            .error
            .as_ref()
            .map_or_else(|| format!("it is {:?}", out.status), |e| e.detail.clone());
        return Err(ProblemResponse(Problem::param(
            Kind::CalibrationFailed,
            "calibration_id",
            format!("calibration {cal_id:?} cannot be applied: {why}").to_lowercase(),
        )));
    }
    if out.stale {
        return Err(ProblemResponse(Problem::param(
            Kind::CalibrationStale,
            "calibration_id",
            format!(
                "calibration {cal_id:?} was measured at sensor revision {}; the bay's sensor pose is now revision {}",
                out.sensor_revision, bay.sensor_revision
            ),
        )));
    }
    let doc = job
        .result
        .as_ref()
        .and_then(|r| r.get("calibration"))
        .and_then(|c| serde_json::from_value::<CalibrationOutcome>(c.clone()).ok())
        .and_then(|o| o.applied(&cal_id, out.sensor_revision))
        .ok_or_else(|| {
            ProblemResponse(Problem::new(
                Kind::Internal,
                format!("calibration {cal_id:?} has no correction to apply"),
            ))
        })?;
    let doc = serde_json::to_value(doc)
        .map_err(|e| ProblemResponse(Problem::new(Kind::Internal, e.to_string())))?;
    let Some(rec) = st
        .storage
        .set_bay_calibration(&bay_id, out.sensor_revision, &doc)
        .await
        .map_err(sp)?
    else {
        return Err(ProblemResponse(Problem::param(
            Kind::CalibrationStale,
            "calibration_id",
            "the bay's sensor pose was replaced meanwhile",
        )));
    };
    tracing::info!(bay = %bay_id, calibration = %cal_id, revision = rec.revision, "calibration applied");
    Ok(Json(resolved(&rec)?.out()).into_response())
}

/// The calibration's plot: each position's residual before and after.
#[utoipa::path(get, path = "/v1/bays/{bay_id}/calibrations/{calibration_id}/plot.svg", tag = "bays",
    params(("bay_id" = String, Path, description = "The bay's id"),
           ("calibration_id" = String, Path, description = "The calibration's id")),
    responses((status = 200, description = "SVG", content_type = "image/svg+xml", body = String),
              (status = 400, description = "Not a bay id", body = Problem, content_type = "application/problem+json"),
              (status = 404, description = "No such bay or calibration", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "Storage unavailable", body = Problem, content_type = "application/problem+json")))]
pub async fn calibration_plot(
    State(st): State<AppState>,
    ProblemPath((bay_id, cal_id)): ProblemPath<(String, String)>,
) -> Res {
    let (_, _, out) = fetch_calibration(&st, &bay_id, &cal_id).await?;
    Ok((
        [
            (header::CONTENT_TYPE, "image/svg+xml"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        crate::plot::calibration_svg(&out),
    )
        .into_response())
}
