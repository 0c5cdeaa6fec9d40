//! The job document, and delivery of completion callbacks.
//!
//! Delivery is durable: a finished job with a callback URL has its callback
//! `pending` with a due time in the jobs table. The runner's callback task
//! claims due callbacks (holding them for a while, so one replica delivers
//! each), POSTs each in its own task, and records every attempt: delivered,
//! retry later (exponential backoff with full jitter), or failed for good
//! after the configured number of attempts. A crash between a job's end and
//! its delivery only delays the callback.

use super::backoff::{persist, Jitter};
use super::{CallbackConfig, JobStats};
use crate::storage::{CallbackOutcome, JobRecord, JobStatus, Storage};
use serde_json::{json, Value};
use std::sync::Arc;
use time::format_description::well_known::Rfc3339;
use time::OffsetDateTime;

fn rfc3339(t: Option<OffsetDateTime>) -> Value {
    t.and_then(|t| t.format(&Rfc3339).ok())
        .map_or(Value::Null, Value::String)
}

/// The public JSON document of a job (also the callback body).
pub fn job_json(job: &JobRecord) -> Value {
    let field = |name: &str| job.result.as_ref().and_then(|r| r.get(name)).cloned();
    let callback = job.callback.url.as_ref().map(|url| {
        json!({
            "url": url,
            "status": job.callback.status,
            "attempts": job.callback.attempts,
            "last_error": job.callback.last_error,
        })
    });
    let calibration_url = job
        .calibration_bay
        .as_ref()
        .map(|bay| format!("/v1/bays/{bay}/calibrations/{}", job.id));
    json!({
        "id": job.id,
        "status": job.status,
        "kind": job.kind,
        "bay": job.request.get("bay").and_then(Value::as_str),
        "calibration_url": calibration_url,
        "attempts": job.attempts,
        "max_attempts": job.max_attempts,
        "created_at": rfc3339(Some(job.created_at)),
        "started_at": rfc3339(job.started_at),
        "finished_at": rfc3339(job.finished_at),
        "cancel_requested": job.cancel_requested,
        "worker": job.lease.owner,
        "positions": field("positions").unwrap_or_else(|| json!([])),
        "fused": field("fused").unwrap_or(Value::Null),
        "metrics": field("metrics").unwrap_or(Value::Null),
        "error": if job.status == JobStatus::Failed { job.last_error.clone().unwrap_or(Value::Null) } else { Value::Null },
        "callback": callback,
    })
}

/// What delivering callbacks needs: no more of the runner than this.
pub(crate) struct Deliverer {
    pub(crate) storage: Arc<dyn Storage>,
    pub(crate) http: reqwest::Client,
    pub(crate) config: CallbackConfig,
    pub(crate) stats: Arc<JobStats>,
    pub(crate) jitter: Arc<Jitter>,
}

impl Deliverer {
    /// One delivery attempt of `job`'s callback, recorded on the job row.
    pub(crate) async fn deliver(&self, job: JobRecord) {
        let Some(url) = job.callback.url.clone() else {
            return;
        };
        let cfg = &self.config;
        let attempt = job.callback.attempts + 1;
        let sent = self
            .http
            .post(&url)
            .header("x-portloc-job-id", &job.id)
            .header("x-portloc-delivery-attempt", attempt.to_string())
            .json(&job_json(&job))
            .send()
            .await;
        let error = match sent {
            Ok(response) if response.status().is_success() => None,
            Ok(response) => Some(format!(
                "the callback answered HTTP {}",
                response.status().as_u16()
            )),
            Err(e) if e.is_timeout() => {
                Some(format!("no answer within {} ms", cfg.timeout.as_millis()))
            }
            Err(e) => Some(format!("delivery failed: {}", e.without_url())),
        };
        let outcome = match error {
            None => {
                JobStats::bump(&self.stats.callbacks_delivered);
                CallbackOutcome::Delivered
            }
            Some(error) => {
                JobStats::bump(&self.stats.callback_failures);
                tracing::warn!(attempt, %error, "callback delivery failed");
                if attempt >= cfg.max_attempts {
                    CallbackOutcome::Failed { error }
                } else {
                    let delay = self.jitter.delay(&cfg.backoff, attempt);
                    CallbackOutcome::Retry {
                        error,
                        next_at: self.storage.clock().now() + delay,
                    }
                }
            }
        };
        persist("record a callback attempt", || {
            self.storage.record_callback(&job.id, outcome.clone())
        })
        .await;
    }
}
