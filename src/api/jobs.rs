//! Captures and jobs at the API boundary: request DTOs, validation, and the
//! `PositionLocator` the job workers call. No axum here.

use super::bays::{CalibrationJob, ResolvedBay};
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
    /// Locate every position through this bay (its sensor, settings and
    /// calibration as they are when the job runs; the fields here override
    /// its settings).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bay: Option<String>,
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
    bay: Option<&ResolvedBay>,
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
                let fallback = bay.map(|b| &b.settings.sensor);
                let scan = s
                    .clone()
                    .into_scan(fallback, &format!("/positions/{i}/scan"))?;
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
    let opts = match bay {
        Some(b) => b.options_over(&req.options()),
        None => req.options(),
    };
    let cfg = super::engine_config(&opts, limits);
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
    async fn finish(
        &self,
        job_id: &str,
        job_request: &serde_json::Value,
        outcomes: &[Result<serde_json::Value, PositionError>],
    ) -> Result<serde_json::Value, String> {
        if CalibrationJob::is_calibration(job_request) {
            self.finish_calibration(job_id, job_request, outcomes).await
        } else {
            Ok(crate::jobs::build_result(job_request, outcomes))
        }
    }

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
                .and_then(|s| {
                    let fallback = job_request
                        .pointer("/settings/sensor")
                        .and_then(|s| SensorDto::deserialize(s).ok());
                    s.into_scan(fallback.as_ref(), "/scan").ok()
                })
                .map(|s| crate::storage::EncodedScan::encode(&s))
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

/// What one position of a job is located with.
struct PositionPlan {
    scan: Option<ScanDto>,
    capture_id: Option<String>,
    opts: LocateOptions,
    bay: Option<ResolvedBay>,
}

impl ApiLocator {
    /// The bay of a locate job, as it is now.
    async fn current_bay(&self, id: &str) -> Result<ResolvedBay, PositionError> {
        match self.storage.get_bay(id).await {
            Ok(Some(b)) => {
                ResolvedBay::from_record(&b).map_err(|p| PositionError::Invalid(problem_value(&p)))
            }
            Ok(None) => Err(PositionError::Invalid(problem_value(&Problem::at(
                Kind::NotFound,
                "/bay",
                format!("no bay {id:?}"),
            )))),
            Err(e) => Err(PositionError::Transient(e.to_string())),
        }
    }

    async fn plan(
        &self,
        job_request: &serde_json::Value,
        index: usize,
    ) -> Result<PositionPlan, PositionError> {
        let bad_request = |e: serde_json::Error| {
            PositionError::Invalid(problem_value(&Problem::new(
                Kind::InvalidJson,
                e.to_string(),
            )))
        };
        let no_position = || {
            PositionError::Invalid(problem_value(&Problem::at(
                Kind::ValidationFailed,
                "/positions",
                "no such position",
            )))
        };
        if CalibrationJob::is_calibration(job_request) {
            let job: CalibrationJob =
                serde_json::from_value(job_request.clone()).map_err(bad_request)?;
            let pos = job.positions.get(index).ok_or_else(no_position)?.clone();
            return Ok(PositionPlan {
                scan: pos.scan,
                capture_id: pos.capture_id,
                opts: job.options(),
                bay: Some(job.nominal_bay()),
            });
        }
        let req: JobRequest = serde_json::from_value(job_request.clone()).map_err(bad_request)?;
        let pos = req.positions.get(index).ok_or_else(no_position)?.clone();
        let bay = match &req.bay {
            Some(id) => Some(self.current_bay(id).await?),
            None => None,
        };
        let opts = match &bay {
            Some(b) => b.options_over(&req.options()),
            None => req.options(),
        };
        Ok(PositionPlan {
            scan: pos.scan,
            capture_id: pos.capture_id,
            opts,
            bay,
        })
    }

    async fn locate_inner(
        &self,
        job_request: &serde_json::Value,
        index: usize,
    ) -> Result<serde_json::Value, PositionError> {
        let plan = self.plan(job_request, index).await?;
        let (scan, capture_id) = match (plan.scan, &plan.capture_id) {
            (Some(s), _) => {
                let fallback = plan.bay.as_ref().map(|b| &b.settings.sensor);
                let scan = s
                    .into_scan(fallback, &format!("/positions/{index}/scan"))
                    .map_err(|p| PositionError::Invalid(problem_value(&p)))?;
                (scan, None)
            }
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
        let (opts, bay) = (plan.opts, plan.bay);
        let limits = self.limits;
        let out = tokio::task::spawn_blocking(move || {
            super::bays::locate_through(&scan, &opts, limits, bay.as_ref())
        })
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

impl ApiLocator {
    /// A calibration job's result: the job's positions, and the correction
    /// estimated from them, applied to the bay when asked and still valid.
    async fn finish_calibration(
        &self,
        job_id: &str,
        request: &serde_json::Value,
        outcomes: &[Result<serde_json::Value, PositionError>],
    ) -> Result<serde_json::Value, String> {
        let job: CalibrationJob = serde_json::from_value(request.clone())
            .map_err(|e| format!("the calibration request cannot be read: {e}"))?;
        let mut outcome = super::bays::calibrate(&job, outcomes);
        if job.apply {
            if let Some(doc) = outcome.applied(job_id, job.sensor_revision) {
                let doc = serde_json::to_value(doc).map_err(|e| e.to_string())?;
                match self
                    .storage
                    .set_bay_calibration(&job.bay, job.sensor_revision, &doc)
                    .await
                {
                    Ok(Some(_)) => outcome.applied = true,
                    Ok(None) => {
                        outcome.not_applied_because = Some(
                            "the bay was deleted, or its sensor pose replaced, while the calibration ran"
                                .into(),
                        )
                    }
                    Err(e) => return Err(format!("the calibration could not be applied: {e}")),
                }
            }
        }
        let mut result = crate::jobs::build_result(request, outcomes);
        result["fused"] = serde_json::Value::Null;
        result["metrics"] = serde_json::Value::Null;
        result["calibration"] = serde_json::to_value(&outcome).map_err(|e| e.to_string())?;
        Ok(result)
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
        StorageError::PlcNumberTaken { .. } => {
            Problem::at(Kind::PlcNumberTaken, "/plc_number", e.to_string())
        }
        _ => Problem::new(Kind::StorageUnavailable, e.to_string()).retry_after(5),
    }
}
