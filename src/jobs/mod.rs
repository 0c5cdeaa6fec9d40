//! Asynchronous location jobs: the worker pool, results and callbacks.
//!
//! # Why a hand-written leased jobs table, and not apalis
//!
//! The queue is the `jobs` table of [`crate::storage`], with leases written
//! here rather than a job framework such as apalis, because:
//! - **exact control of exactly-once completion**: a result is recorded by
//!   one conditional `UPDATE` that succeeds only while the worker's lease
//!   token still holds the job, so a worker whose lease expired and whose job
//!   was rescued by another can never record a second result; a framework's
//!   own ack protocol would sit between us and that guarantee;
//! - **the same semantics on both backends**: SQLite (embedded default) and
//!   PostgreSQL (replicas) run the same statements, tested by one suite;
//! - **no extra runtime**: workers are plain tokio tasks in the service's
//!   runtime; there is no second scheduler, storage schema or monitor.
//!
//! # Execution
//!
//! A job's request is `{"positions": [{"label", "capture_id"} | {"label",
//! "scan"}], "method", "port", "reference", "tolerance_mm", "truth_mm"?,
//! "callback_url"?}`. [`JobRunner`] workers claim jobs, run their positions
//! one by one through a [`PositionLocator`], heartbeat the lease meanwhile,
//! check for a cancel request between positions, and record the result:
//! `{"positions": [{"label", "status": "succeeded" | "not_found" | "failed",
//! "result"?, "error"?}], "fused": {..} | null, "metrics": {..} | null}`.
//! A job whose positions all ran is `succeeded`, whatever each position's
//! own status; a transient error retries the job with backoff.

mod backoff;
mod callback;
mod result;
mod runner;

pub use backoff::Backoff;
pub use callback::job_json;
pub use result::build_result;
pub use runner::{CallbackConfig, JobRunner, JobRunnerConfig, JobWaker, RunnerError};

use serde::Serialize;
use std::sync::atomic::{AtomicU64, Ordering};

/// Locates one position of a job; implemented by the HTTP/engine layer.
#[async_trait::async_trait]
pub trait PositionLocator: Send + Sync + 'static {
    /// Locates one position of job `job_id`. `job_request` is the whole job
    /// request JSON, `index` the position. The runner records the run's
    /// [`PositionRun::record`] (once per position, while it holds the lease)
    /// and goes on with what was recorded.
    async fn locate_position(
        &self,
        job_id: &str,
        job_request: &serde_json::Value,
        index: usize,
    ) -> PositionRun;

    /// The result of a job whose positions all ran, `outcomes` in order:
    /// by default [`build_result`] (positions, fusion, metrics). `Err` is
    /// transient: the job is retried.
    async fn finish(
        &self,
        _job_id: &str,
        job_request: &serde_json::Value,
        outcomes: &[Result<serde_json::Value, PositionError>],
    ) -> Result<serde_json::Value, String> {
        Ok(build_result(job_request, outcomes))
    }
}

/// How locating one position ended, and its audit record.
#[derive(Debug, Clone, PartialEq)]
pub struct PositionRun {
    /// Ok(body) is the locate 200 body; Err(PositionError::NotFound(problem))
    /// is a definite "port not found" (that position's result; NOT retried);
    /// Err(PositionError::Invalid(problem)) is a permanent input error (e.g.
    /// unknown capture id, no retry, the position records it);
    /// Err(PositionError::Transient(msg)) is retried with backoff.
    pub outcome: Result<serde_json::Value, PositionError>,
    /// The result to record (`source` `"job"`, its `outcome` and `response`
    /// those of `outcome`); `None` for a transient error, which records nothing.
    pub record: Option<crate::storage::NewResult>,
}

/// Why a position has no located port.
#[derive(Debug, Clone, PartialEq)]
pub enum PositionError {
    NotFound(serde_json::Value),
    Invalid(serde_json::Value),
    Transient(String),
}

/// Counters of the worker pool, read by the metrics layer.
#[derive(Debug, Default)]
pub struct JobStats {
    /// Jobs being executed now (a gauge).
    pub running: AtomicU64,
    pub succeeded: AtomicU64,
    pub failed: AtomicU64,
    pub cancelled: AtomicU64,
    /// Failed attempts put back in the queue with backoff.
    pub retries: AtomicU64,
    /// Jobs taken over from a worker whose lease had expired.
    pub rescues: AtomicU64,
    /// Running jobs handed back to the queue at shutdown.
    pub released: AtomicU64,
    /// Positions of a rescued or retried job taken from their record
    /// instead of being run again.
    pub positions_resumed: AtomicU64,
    /// Positions run again whose record lost to one written before (by an
    /// earlier holder of the job): the earlier record stands.
    pub positions_already_recorded: AtomicU64,
    pub callbacks_delivered: AtomicU64,
    /// Failed callback delivery attempts.
    pub callback_failures: AtomicU64,
}

/// A plain copy of [`JobStats`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct JobStatsSnapshot {
    pub running: u64,
    pub succeeded: u64,
    pub failed: u64,
    pub cancelled: u64,
    pub retries: u64,
    pub rescues: u64,
    pub released: u64,
    pub positions_resumed: u64,
    pub positions_already_recorded: u64,
    pub callbacks_delivered: u64,
    pub callback_failures: u64,
}

impl JobStats {
    pub fn snapshot(&self) -> JobStatsSnapshot {
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
        JobStatsSnapshot {
            running: get(&self.running),
            succeeded: get(&self.succeeded),
            failed: get(&self.failed),
            cancelled: get(&self.cancelled),
            retries: get(&self.retries),
            rescues: get(&self.rescues),
            released: get(&self.released),
            positions_resumed: get(&self.positions_resumed),
            positions_already_recorded: get(&self.positions_already_recorded),
            callbacks_delivered: get(&self.callbacks_delivered),
            callback_failures: get(&self.callback_failures),
        }
    }

    pub(crate) fn bump(counter: &AtomicU64) {
        counter.fetch_add(1, Ordering::Relaxed);
    }
}

/// A problem document (RFC 9457 shape) for an error the job runner itself records.
pub(crate) fn problem(kind: &str, title: &str, detail: impl Into<String>) -> serde_json::Value {
    serde_json::json!({
        "type": format!("urn:portloc:job-error:{kind}"),
        "title": title,
        "detail": detail.into(),
    })
}
