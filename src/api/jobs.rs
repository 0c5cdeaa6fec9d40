//! Captures and jobs at the API boundary: request DTOs, validation, and the
//! `PositionLocator` the job workers call. No axum here.

use super::dto::*;
use crate::engine::{self, ScanLimits};
use crate::jobs::{PositionError, PositionLocator, PositionRun};
use crate::problem::{Kind, Problem};
use crate::storage::{Storage, StorageError};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use utoipa::ToSchema;

/// One slide position of a job: a stored capture or an inline scan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct JobPosition {
    pub label: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub capture_id: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scan: Option<ScanDto>,
}

/// `POST /v1/jobs`: a multi-position run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct JobRequest {
    pub positions: Vec<JobPosition>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<MethodDto>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub port: Option<PortDto>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference: Option<ReferenceDto>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tolerance_mm: Option<f64>,
    /// Tunables of method "paper".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub paper: Option<PaperOptionsDto>,
    /// The true centre, when known: the job then reports the paper's error figures.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth_mm: Option<Point3>,
    /// POSTed the final job JSON when the job ends; its host must be on the allow-list.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub callback_url: Option<String>,
}

impl JobRequest {
    pub fn options(&self) -> LocateOptions {
        LocateOptions {
            method: self.method,
            port: self.port.clone(),
            reference: self.reference.clone(),
            tolerance_mm: self.tolerance_mm,
            paper: self.paper.clone(),
        }
    }
}

pub const MAX_POSITIONS: usize = 32;

/// Checks a job request before it is queued, so bad input fails at
/// submission and not in a worker.
pub fn validate_job(
    req: &JobRequest,
    limits: ScanLimits,
    allow_hosts: &[String],
) -> Result<(), Problem> {
    if req.positions.is_empty() || req.positions.len() > MAX_POSITIONS {
        return Err(Problem::at(
            Kind::ValidationFailed,
            "/positions",
            format!("give 1 to {MAX_POSITIONS} positions"),
        ));
    }
    for (i, p) in req.positions.iter().enumerate() {
        match (&p.scan, &p.capture_id) {
            (Some(_), Some(_)) | (None, None) => {
                return Err(Problem::at(
                    Kind::ValidationFailed,
                    format!("/positions/{i}"),
                    "give exactly one of scan and capture_id",
                ))
            }
            (Some(s), None) => {
                let scan: engine::Scan = s.clone().into();
                scan.validate(&limits).map_err(|e| {
                    let mut segs = vec![format!("positions/{i}/scan")];
                    segs.extend(e.path.iter().cloned());
                    Problem::at(
                        Kind::ValidationFailed,
                        format!("/{}", segs.join("/")),
                        e.message,
                    )
                })?;
            }
            _ => {}
        }
    }
    let cfg = super::engine_config(&req.options(), limits);
    let probe = engine::Scan {
        sensor: engine::SensorPose::new(0.0, 0.0, 0.0, engine::AngleDirection::Cw),
        rotations: vec![engine::Rotation {
            z_mm: 0.0,
            angle_deg: vec![0.0],
            distance_mm: vec![0.0],
            quality: None,
        }],
    };
    if let Err(e @ engine::LocateError::InvalidConfig { .. }) = engine::locate(&probe, &cfg) {
        return Err(super::problem_of(&e));
    }
    if let Some(t) = req.truth_mm {
        if ![t.x, t.y, t.z].iter().all(|v| v.is_finite()) {
            return Err(Problem::at(
                Kind::ValidationFailed,
                "/truth_mm",
                "must be finite",
            ));
        }
    }
    if let Some(url) = &req.callback_url {
        check_callback(url, allow_hosts)?;
    }
    Ok(())
}

/// The callback URL must be http(s) to a host on the allow-list, so portloc
/// cannot be turned into a scanner of the plant network.
pub fn check_callback(url: &str, allow_hosts: &[String]) -> Result<(), Problem> {
    let bad = |m: String| Err(Problem::at(Kind::ValidationFailed, "/callback_url", m));
    let Ok(u) = reqwest::Url::parse(url) else {
        return bad("not a URL".into());
    };
    if u.scheme() != "http" && u.scheme() != "https" {
        return bad("must be http or https".into());
    }
    if !u.username().is_empty() || u.password().is_some() {
        return bad("must not carry credentials".into());
    }
    let host = u.host_str().unwrap_or("").to_ascii_lowercase();
    let with_port = u.port().map(|p| format!("{host}:{p}"));
    let allowed = allow_hosts.iter().any(|h| {
        let h = h.to_ascii_lowercase();
        h == host || Some(&h) == with_port.as_ref()
    });
    if !allowed {
        return bad(format!("host {host:?} is not on the callback allow-list"));
    }
    Ok(())
}

/// Runs job positions for the workers.
pub struct ApiLocator {
    pub storage: Arc<dyn Storage>,
    pub limits: ScanLimits,
    pub store_inline_scans: bool,
}

fn problem_value(p: &Problem) -> serde_json::Value {
    serde_json::to_value(p).unwrap_or_default()
}

#[async_trait::async_trait]
impl PositionLocator for ApiLocator {
    async fn locate_position(
        &self,
        job_id: &str,
        job_request: &serde_json::Value,
        index: usize,
    ) -> PositionRun {
        let t0 = std::time::Instant::now();
        let out = self.locate_inner(job_request, index).await;
        // the audit trail: every locate, here one position of a job
        let label = job_request["positions"][index]["label"]
            .as_str()
            .map(str::to_string);
        let capture_id = job_request["positions"][index]["capture_id"]
            .as_str()
            .map(str::to_string);
        let (outcome, response, confidence, engine_us) = match &out {
            Ok(v) => (
                "found",
                v.clone(),
                v["confidence"].as_f64(),
                v["diagnostics"]["engine_us"].as_u64(),
            ),
            Err(PositionError::NotFound(p)) => ("not_found", p.clone(), None, None),
            Err(PositionError::Invalid(p)) => ("error", p.clone(), None, None),
            Err(PositionError::Transient(_)) => {
                return PositionRun {
                    outcome: out,
                    record: None,
                }
            }
        };
        let mut request = job_request.clone();
        if let Some(o) = request.as_object_mut() {
            o.remove("positions");
            o.insert(
                "position".into(),
                serde_json::json!({"label": label, "capture_id": capture_id, "index": index}),
            );
        }
        let scan = if self.store_inline_scans {
            job_request["positions"][index]
                .get("scan")
                .and_then(|s| ScanDto::deserialize(s).ok())
                .map(|s| crate::storage::EncodedScan::encode(&s.into()))
        } else {
            None
        };
        let new = crate::storage::NewResult {
            source: "job".into(),
            job_id: Some(job_id.to_string()),
            position_label: label,
            position_index: u32::try_from(index).ok(),
            capture_id,
            request,
            scan,
            outcome: outcome.into(),
            response,
            confidence,
            engine_us,
            total_us: Some(t0.elapsed().as_micros() as u64),
        };
        // recorded by the runner, once per position
        PositionRun {
            outcome: out,
            record: Some(new),
        }
    }
}

impl ApiLocator {
    async fn locate_inner(
        &self,
        job_request: &serde_json::Value,
        index: usize,
    ) -> Result<serde_json::Value, PositionError> {
        let req: JobRequest = serde_json::from_value(job_request.clone()).map_err(|e| {
            PositionError::Invalid(problem_value(&Problem::new(
                Kind::InvalidJson,
                e.to_string(),
            )))
        })?;
        let pos = req.positions.get(index).ok_or_else(|| {
            PositionError::Invalid(problem_value(&Problem::at(
                Kind::ValidationFailed,
                "/positions",
                "no such position",
            )))
        })?;
        let (scan, capture_id) = match (&pos.scan, &pos.capture_id) {
            (Some(s), _) => (engine::Scan::from(s.clone()), None),
            (None, Some(id)) => match self.storage.get_capture(id).await {
                Ok(Some(c)) => {
                    let s = c.scan.decode().map_err(|e| {
                        PositionError::Invalid(problem_value(&Problem::new(
                            Kind::Internal,
                            e.to_string(),
                        )))
                    })?;
                    (s, Some(id.clone()))
                }
                Ok(None) => {
                    let p = Problem::at(
                        Kind::NotFound,
                        format!("/positions/{index}/capture_id"),
                        format!("no capture {id:?}"),
                    );
                    return Err(PositionError::Invalid(problem_value(&p)));
                }
                Err(e) => return Err(PositionError::Transient(e.to_string())),
            },
            (None, None) => {
                let p = Problem::at(
                    Kind::ValidationFailed,
                    format!("/positions/{index}"),
                    "give a scan or a capture_id",
                );
                return Err(PositionError::Invalid(problem_value(&p)));
            }
        };
        let opts = req.options();
        let limits = self.limits;
        let out = tokio::task::spawn_blocking(move || super::locate(&scan, &opts, limits))
            .await
            .map_err(|e| PositionError::Transient(format!("the locate task failed: {e}")))?;
        match out {
            Ok(mut r) => {
                r.diagnostics.capture_id = capture_id;
                Ok(serde_json::to_value(&r).unwrap_or_default())
            }
            Err(p)
                if matches!(
                    p.kind(),
                    Some(Kind::PortNotFound) | Some(Kind::ReferenceNotFound)
                ) =>
            {
                Err(PositionError::NotFound(problem_value(&p)))
            }
            Err(p) => Err(PositionError::Invalid(problem_value(&p))),
        }
    }
}

/// The problem for a storage error.
pub fn storage_problem(e: &StorageError) -> Problem {
    match e {
        StorageError::QueueFull { .. } => {
            Problem::new(Kind::TooManyRequests, e.to_string()).retry_after(5)
        }
        StorageError::IdempotencyMismatch => {
            Problem::at(Kind::IdempotencyMismatch, "", e.to_string())
        }
        StorageError::IdempotencyInFlight => {
            Problem::new(Kind::Conflict, e.to_string()).retry_after(1)
        }
        StorageError::InvalidCursor => Problem::at(
            Kind::ValidationFailed,
            "/cursor",
            "not a cursor this service gave out",
        ),
        StorageError::InvalidArgument(m) => Problem::new(Kind::ValidationFailed, m.clone()),
        _ => Problem::new(Kind::StorageUnavailable, e.to_string()).retry_after(5),
    }
}
