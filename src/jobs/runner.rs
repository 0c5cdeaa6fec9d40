//! The worker pool.

use super::backoff::{persist, Jitter};
use super::callback::Deliverer;
use super::result::build_result;
use super::{problem, Backoff, JobStats, PositionError, PositionLocator, PositionRun};
use crate::storage::{
    Claimed, JobRecord, JobStatus, Lease, PositionRecord, RecordedPosition, Storage,
};
use serde_json::Value;
use std::collections::BTreeMap;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::Notify;
use tokio::task::JoinSet;
use tokio::time::{interval, interval_at, Instant, MissedTickBehavior};
use tokio_util::sync::CancellationToken;
use tracing::Instrument;

/// Callback delivery settings.
#[derive(Debug, Clone)]
pub struct CallbackConfig {
    /// Timeout of one POST.
    pub timeout: Duration,
    /// Attempts before the callback is marked failed.
    pub max_attempts: u32,
    pub backoff: Backoff,
    /// How often due callbacks are looked for (besides being woken).
    pub poll_interval: Duration,
    /// Deliveries in flight at once.
    pub max_in_flight: u32,
}

impl Default for CallbackConfig {
    fn default() -> Self {
        CallbackConfig {
            timeout: Duration::from_secs(5),
            max_attempts: 5,
            backoff: Backoff {
                base: Duration::from_secs(1),
                cap: Duration::from_secs(300),
            },
            poll_interval: Duration::from_secs(1),
            max_in_flight: 16,
        }
    }
}

/// Worker pool settings.
#[derive(Debug, Clone)]
pub struct JobRunnerConfig {
    /// Jobs executed at once.
    pub concurrency: usize,
    /// How long a claim holds a job without a heartbeat.
    pub lease: Duration,
    /// How often a running job's lease is extended; below `lease`.
    pub heartbeat_interval: Duration,
    /// How often idle workers look for work (besides being woken).
    pub poll_interval: Duration,
    /// Attempts a job gets: what the enqueuer should put in `NewJob::max_attempts`.
    pub max_attempts: u32,
    /// Delay before a job that failed transiently is tried again.
    pub backoff: Backoff,
    /// Seed of the jitter RNG; `None` seeds from the OS.
    pub rng_seed: Option<u64>,
    /// After shutdown, how long running jobs may go on before they are
    /// handed back to the queue.
    pub grace_period: Duration,
    /// Prefix of the lease owner names (`<name>-w<n>`), for diagnostics.
    pub worker_name: String,
    pub callback: CallbackConfig,
}

impl Default for JobRunnerConfig {
    fn default() -> Self {
        JobRunnerConfig {
            concurrency: std::thread::available_parallelism().map_or(2, |n| n.get()),
            lease: Duration::from_secs(30),
            heartbeat_interval: Duration::from_secs(10),
            poll_interval: Duration::from_secs(1),
            max_attempts: 3,
            backoff: Backoff {
                base: Duration::from_secs(1),
                cap: Duration::from_secs(60),
            },
            rng_seed: None,
            grace_period: Duration::from_secs(20),
            worker_name: format!(
                "portloc-{}-{}",
                std::process::id(),
                crate::storage::new_id("")[..8].to_owned()
            ),
            callback: CallbackConfig::default(),
        }
    }
}

impl JobRunnerConfig {
    /// Checks the settings fit together.
    pub fn validate(&self) -> Result<(), RunnerError> {
        let bad = |m: &str| Err(RunnerError::InvalidConfig(m.to_string()));
        if self.concurrency == 0 {
            return bad("concurrency must be at least 1");
        }
        if self.max_attempts == 0 || self.callback.max_attempts == 0 {
            return bad("max_attempts must be at least 1");
        }
        if self.heartbeat_interval.is_zero() || self.heartbeat_interval >= self.lease {
            return bad("heartbeat_interval must be positive and shorter than the lease");
        }
        if self.poll_interval.is_zero() || self.callback.poll_interval.is_zero() {
            return bad("poll intervals must be positive");
        }
        if self.callback.timeout.is_zero() || self.callback.max_in_flight == 0 {
            return bad("the callback timeout and max_in_flight must be positive");
        }
        if self.backoff.base > self.backoff.cap
            || self.callback.backoff.base > self.callback.backoff.cap
        {
            return bad("a backoff base must not exceed its cap");
        }
        Ok(())
    }
}

/// Why a runner could not start.
#[derive(Debug, thiserror::Error)]
pub enum RunnerError {
    #[error("invalid job runner configuration: {0}")]
    InvalidConfig(String),
    #[error("could not build the callback HTTP client: {0}")]
    Http(#[from] reqwest::Error),
}

/// Wakes idle workers and the callback task at once (e.g. after an enqueue
/// or a cancel) instead of at their next poll.
#[derive(Debug, Clone)]
pub struct JobWaker {
    jobs: Arc<Notify>,
    callbacks: Arc<Notify>,
}

impl JobWaker {
    pub fn wake(&self) {
        self.jobs.notify_one();
        self.callbacks.notify_one();
    }
}

/// A running worker pool. Stops when the shutdown token passed to
/// [`JobRunner::spawn`] is cancelled: workers claim nothing more, running
/// jobs go on for the grace period and whatever is unfinished then is
/// released back to the queue (without spending an attempt).
///
/// Cancel the token, then `join` the runner. Dropping a `JobRunner` aborts
/// its tasks at once: their jobs stay leased until the leases expire and
/// another worker rescues them.
pub struct JobRunner {
    inner: Arc<Inner>,
    tasks: JoinSet<()>,
    grace: tokio::task::JoinHandle<()>,
}

struct Inner {
    storage: Arc<dyn Storage>,
    locator: Arc<dyn PositionLocator>,
    config: JobRunnerConfig,
    stats: Arc<JobStats>,
    /// Delivers callbacks; shares the stats and the jitter.
    deliverer: Arc<Deliverer>,
    shutdown: CancellationToken,
    /// Cancelled when the grace period after shutdown is over.
    hard_stop: CancellationToken,
    wake_jobs: Arc<Notify>,
    wake_callbacks: Arc<Notify>,
    jitter: Arc<Jitter>,
}

/// How executing a job's positions ended.
enum Outcome {
    /// All positions ran, or a cancel was asked for: record `result` as `status`.
    Finished { status: JobStatus, result: Value },
    /// A transient error: retry later (unless a cancel was asked for meanwhile).
    Retry { error: Value, partial: Value },
    /// The request cannot run at all.
    Fail { error: Value },
    /// The grace period ran out: hand the job back.
    Release,
    /// Another worker holds the job now: record nothing.
    LeaseLost,
}

impl JobRunner {
    /// Starts `config.concurrency` workers and the callback task on the
    /// current tokio runtime.
    pub fn spawn(
        storage: Arc<dyn Storage>,
        locator: Arc<dyn PositionLocator>,
        config: JobRunnerConfig,
        shutdown: CancellationToken,
    ) -> Result<JobRunner, RunnerError> {
        config.validate()?;
        let http = reqwest::Client::builder()
            .timeout(config.callback.timeout)
            .redirect(reqwest::redirect::Policy::none())
            .user_agent(concat!("portloc/", env!("CARGO_PKG_VERSION")))
            .build()?;
        let jitter = Arc::new(Jitter::new(config.rng_seed.unwrap_or_else(rand::random)));
        let stats = Arc::new(JobStats::default());
        let deliverer = Arc::new(Deliverer {
            storage: storage.clone(),
            http,
            config: config.callback.clone(),
            stats: stats.clone(),
            jitter: jitter.clone(),
        });
        let inner = Arc::new(Inner {
            storage,
            locator,
            stats,
            deliverer,
            hard_stop: CancellationToken::new(),
            wake_jobs: Arc::new(Notify::new()),
            wake_callbacks: Arc::new(Notify::new()),
            jitter,
            shutdown,
            config,
        });
        let mut tasks = JoinSet::new();
        for n in 0..inner.config.concurrency {
            tasks.spawn(inner.clone().worker(n));
        }
        tasks.spawn(inner.clone().callback_loop());
        let grace = {
            let inner = inner.clone();
            tokio::spawn(async move {
                inner.shutdown.cancelled().await;
                tokio::time::sleep(inner.config.grace_period).await;
                inner.hard_stop.cancel();
            })
        };
        Ok(JobRunner {
            inner,
            tasks,
            grace,
        })
    }

    /// The pool's counters.
    pub fn stats(&self) -> Arc<JobStats> {
        self.inner.stats.clone()
    }

    /// A handle that wakes idle workers.
    pub fn waker(&self) -> JobWaker {
        JobWaker {
            jobs: self.inner.wake_jobs.clone(),
            callbacks: self.inner.wake_callbacks.clone(),
        }
    }

    /// Waits until every worker has stopped: after the shutdown token was
    /// cancelled, at most about the grace period (plus the last writes).
    pub async fn join(mut self) {
        while let Some(done) = self.tasks.join_next().await {
            if let Err(e) = done {
                tracing::error!(error = %e, "a job runner task failed");
            }
        }
        self.inner.hard_stop.cancel();
        self.grace.abort();
    }
}

impl Inner {
    async fn worker(self: Arc<Self>, n: usize) {
        let owner = format!("{}-w{n}", self.config.worker_name);
        let mut tick = interval(self.config.poll_interval);
        tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
        while !self.shutdown.is_cancelled() {
            match self.storage.claim(&owner, self.config.lease).await {
                Ok(Some(claimed)) => {
                    // every line about this job, from any of its tasks, carries its id
                    let span = tracing::info_span!("job", job_id = %claimed.job.id, attempt = claimed.job.attempts, worker = %owner);
                    self.run(claimed).instrument(span).await;
                    continue;
                }
                Ok(None) => {}
                Err(e) => tracing::warn!(error = %e, worker = %owner, "could not claim a job"),
            }
            tokio::select! {
                _ = tick.tick() => {}
                _ = self.wake_jobs.notified() => {}
                _ = self.shutdown.cancelled() => break,
            }
        }
    }

    /// Executes a claimed job and records how it ended.
    async fn run(&self, claimed: Claimed) {
        let Claimed {
            job,
            lease_token: token,
            rescued,
            exhausted,
        } = claimed;
        self.stats.running.fetch_add(1, Ordering::Relaxed);
        let _running = scopeguard(|| {
            self.stats.running.fetch_sub(1, Ordering::Relaxed);
        });
        if rescued {
            JobStats::bump(&self.stats.rescues);
            tracing::info!(
                attempts = job.attempts,
                "rescued a job whose lease had expired"
            );
        } else {
            tracing::info!("job claimed");
        }
        let outcome = if exhausted {
            Outcome::Fail {
                error: problem(
                    "lease-expired",
                    "the job's worker stopped",
                    "every attempt of this job ended with its worker's lease expiring",
                ),
            }
        } else {
            let stop_heartbeat = CancellationToken::new();
            // a worker aborted (its runner dropped) stops heartbeating too,
            // so its lease expires and the job is rescued
            let _stop_on_drop = stop_heartbeat.clone().drop_guard();
            let lost = CancellationToken::new();
            let heartbeat = tokio::spawn(
                heartbeat(
                    self.storage.clone(),
                    job.id.clone(),
                    token.clone(),
                    self.config.lease,
                    self.config.heartbeat_interval,
                    stop_heartbeat.clone(),
                    lost.clone(),
                )
                .in_current_span(),
            );
            let outcome = self.execute(&job, &token, &lost).await;
            stop_heartbeat.cancel();
            if let Err(e) = heartbeat.await {
                tracing::error!(error = %e, "a heartbeat task failed");
            }
            outcome
        };
        self.record(&job, &token, outcome).await;
    }

    async fn execute(&self, job: &JobRecord, token: &str, lost: &CancellationToken) -> Outcome {
        let request = Arc::new(job.request.clone());
        let count = match request.get("positions").and_then(Value::as_array) {
            Some(p) if !p.is_empty() => p.len(),
            _ => {
                return Outcome::Fail {
                    error: problem(
                        "invalid-request",
                        "the job has no positions",
                        "positions must be a non-empty array",
                    ),
                }
            }
        };
        // What earlier holders of this job recorded is not run again: a
        // rescued or retried job resumes after its recorded positions.
        let mut recorded: BTreeMap<u32, RecordedPosition> =
            match self.storage.recorded_positions(&job.id).await {
                Ok(r) => r.into_iter().map(|p| (p.index, p)).collect(),
                Err(e) => {
                    return Outcome::Retry {
                        error: problem(
                            "transient",
                            "the job's recorded positions could not be read",
                            e.to_string(),
                        ),
                        partial: build_result(&request, &[]),
                    }
                }
            };
        let mut outcomes: Vec<Result<Value, PositionError>> = Vec::with_capacity(count);
        for index in 0..count {
            if lost.is_cancelled() {
                return Outcome::LeaseLost;
            }
            if self.hard_stop.is_cancelled() {
                return Outcome::Release;
            }
            match self.storage.get_job(&job.id).await {
                Ok(Some(now))
                    if now.status != JobStatus::Running
                        || now.lease.token.as_deref() != Some(token) =>
                {
                    return Outcome::LeaseLost;
                }
                Ok(Some(now)) if now.cancel_requested => {
                    return Outcome::Finished {
                        status: JobStatus::Cancelled,
                        result: build_result(&request, &outcomes),
                    };
                }
                Ok(Some(_)) => {}
                Ok(None) => return Outcome::LeaseLost,
                Err(e) => {
                    tracing::warn!(error = %e, "could not check the job for a cancel request")
                }
            }
            let position = tracing::info_span!("position", job_id = %job.id, index);
            if let Some(p) = u32::try_from(index).ok().and_then(|i| recorded.remove(&i)) {
                JobStats::bump(&self.stats.positions_resumed);
                metrics::counter!("portloc_jobs_positions_resumed_total").increment(1);
                position.in_scope(|| tracing::info!(result_id = %p.meta.id, "position already recorded; not run again"));
                outcomes.push(recorded_outcome(p));
                continue;
            }
            let locate = {
                let locator = self.locator.clone();
                let request = request.clone();
                let job_id = job.id.clone();
                tokio::spawn(
                    async move { locator.locate_position(&job_id, &request, index).await }
                        .instrument(position.clone()),
                )
            };
            let abort = locate.abort_handle();
            let _abort_on_drop = scopeguard(|| abort.abort());
            let located = tokio::select! {
                r = locate => r,
                _ = lost.cancelled() => return Outcome::LeaseLost,
                _ = self.hard_stop.cancelled() => return Outcome::Release,
            };
            match located {
                Ok(PositionRun {
                    outcome: Err(PositionError::Transient(message)),
                    ..
                }) => {
                    let error = serde_json::json!({
                        "type": "urn:portloc:job-error:transient",
                        "title": "a position failed transiently",
                        "detail": message,
                        "position": index,
                    });
                    position.in_scope(|| tracing::warn!(%message, "position failed transiently"));
                    return Outcome::Retry {
                        error,
                        partial: build_result(&request, &outcomes),
                    };
                }
                Ok(PositionRun { outcome, record }) => {
                    let status = match &outcome {
                        Ok(_) => "found",
                        Err(PositionError::NotFound(_)) => "not_found",
                        Err(_) => "failed",
                    };
                    position.in_scope(|| tracing::info!(status, "position located"));
                    let Some(new) = record else {
                        outcomes.push(outcome);
                        continue;
                    };
                    let recorded = persist("record a position's result", || {
                        self.storage.record_position(token, new.clone())
                    })
                    .instrument(position.clone())
                    .await;
                    match recorded {
                        Some(PositionRecord::Recorded(meta)) => {
                            outcomes.push(outcome.map(|mut body| {
                                body["result_id"] = Value::String(meta.id);
                                body
                            }));
                        }
                        Some(PositionRecord::AlreadyRecorded(p)) => {
                            // an earlier holder recorded it meanwhile: its record stands
                            JobStats::bump(&self.stats.positions_already_recorded);
                            position.in_scope(|| tracing::warn!(result_id = %p.meta.id, "position recorded before; keeping that record"));
                            outcomes.push(recorded_outcome(p));
                        }
                        Some(PositionRecord::LeaseLost) => return Outcome::LeaseLost,
                        None => {
                            return Outcome::Retry {
                                error: problem(
                                    "transient",
                                    "a position's result could not be recorded",
                                    format!("position {index}: the storage failed"),
                                ),
                                partial: build_result(&request, &outcomes),
                            }
                        }
                    }
                }
                Err(e) => {
                    let _in = position.enter();
                    tracing::error!(error = %e, "locating a position panicked");
                    outcomes.push(Err(PositionError::Invalid(problem(
                        "internal",
                        "internal error",
                        "locating this position failed unexpectedly",
                    ))));
                }
            }
        }
        match self.locator.finish(&job.id, &request, &outcomes).await {
            Ok(result) => Outcome::Finished {
                status: JobStatus::Succeeded,
                result,
            },
            Err(message) => Outcome::Retry {
                error: problem("transient", "the job's result could not be made", message),
                partial: build_result(&request, &outcomes),
            },
        }
    }

    async fn record(&self, job: &JobRecord, token: &str, outcome: Outcome) {
        let id = job.id.as_str();
        match outcome {
            Outcome::Finished { status, result } => self.finish(job, token, &result, status).await,
            Outcome::Retry { error, partial } => {
                let cancel =
                    matches!(self.storage.get_job(id).await, Ok(Some(j)) if j.cancel_requested);
                if cancel {
                    return self
                        .finish(job, token, &partial, JobStatus::Cancelled)
                        .await;
                }
                let retry_at = self.storage.clock().now()
                    + self.jitter.delay(&self.config.backoff, job.attempts);
                let status = persist("record a failed attempt", || {
                    self.storage
                        .fail_attempt(Lease::new(id, token), &error, Some(retry_at))
                })
                .await;
                match status {
                    Some(Some(JobStatus::Queued)) => {
                        JobStats::bump(&self.stats.retries);
                        tracing::info!(attempts = job.attempts, %retry_at, "a job failed transiently; retrying later");
                    }
                    Some(Some(_)) => self.ended(job, JobStatus::Failed),
                    Some(None) => {
                        tracing::warn!("lost the lease before recording a failed attempt")
                    }
                    None => {}
                }
            }
            Outcome::Fail { error } => {
                match persist("record a failed job", || {
                    self.storage
                        .fail_attempt(Lease::new(id, token), &error, None)
                })
                .await
                {
                    Some(Some(_)) => self.ended(job, JobStatus::Failed),
                    Some(None) => {
                        tracing::warn!("lost the lease before recording a failure")
                    }
                    None => {}
                }
            }
            Outcome::Release => {
                match persist("release a job", || {
                    self.storage.release(Lease::new(id, token))
                })
                .await
                {
                    Some(true) => {
                        JobStats::bump(&self.stats.released);
                        tracing::info!("handed an unfinished job back at shutdown");
                    }
                    Some(false) => tracing::warn!("lost the lease before releasing the job"),
                    None => {}
                }
            }
            Outcome::LeaseLost => {
                tracing::warn!("lost the lease; another worker has the job")
            }
        }
    }

    async fn finish(&self, job: &JobRecord, token: &str, result: &Value, status: JobStatus) {
        match persist("record a job's result", || {
            self.storage
                .complete(Lease::new(&job.id, token), result, status)
        })
        .await
        {
            Some(true) => self.ended(job, status),
            Some(false) => {
                tracing::warn!("lost the lease before recording the result")
            }
            None => {}
        }
    }

    /// Counts a job that ended and hurries its callback.
    fn ended(&self, job: &JobRecord, status: JobStatus) {
        tracing::info!(%status, "job finished");
        let counter = match status {
            JobStatus::Succeeded => &self.stats.succeeded,
            JobStatus::Cancelled => &self.stats.cancelled,
            _ => &self.stats.failed,
        };
        JobStats::bump(counter);
        if job.callback.url.is_some() {
            self.wake_callbacks.notify_one();
        }
    }

    /// Claims due callbacks and delivers each in its own task.
    async fn callback_loop(self: Arc<Self>) {
        let cfg = self.config.callback.clone();
        // Held long enough for the POST to time out and the outcome to be written.
        let hold = cfg.timeout * 2 + Duration::from_secs(10);
        let mut tick = interval(cfg.poll_interval);
        tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
        let mut in_flight = JoinSet::new();
        loop {
            tokio::select! {
                _ = tick.tick() => {}
                _ = self.wake_callbacks.notified() => {}
                _ = self.shutdown.cancelled() => break,
            }
            while in_flight.try_join_next().is_some() {}
            let room = cfg.max_in_flight.saturating_sub(in_flight.len() as u32);
            if room == 0 {
                continue;
            }
            match self.storage.claim_callbacks(room, hold).await {
                Ok(due) => {
                    for job in due {
                        let span = tracing::info_span!("callback", job_id = %job.id);
                        let deliverer = self.deliverer.clone();
                        in_flight
                            .spawn(async move { deliverer.deliver(job).await }.instrument(span));
                    }
                }
                Err(e) => tracing::warn!(error = %e, "could not look for due callbacks"),
            }
        }
        // Shutting down: let deliveries under way end within the grace period;
        // any cut short stays pending and is delivered after a restart.
        tokio::select! {
            _ = async { while in_flight.join_next().await.is_some() {} } => {}
            _ = self.hard_stop.cancelled() => in_flight.abort_all(),
        }
    }
}

/// A recorded position as the outcome it recorded (a located port carries
/// its `result_id`).
fn recorded_outcome(p: RecordedPosition) -> Result<Value, PositionError> {
    match p.meta.outcome.as_str() {
        "found" => {
            let mut body = p.response;
            body["result_id"] = Value::String(p.meta.id);
            Ok(body)
        }
        "not_found" => Err(PositionError::NotFound(p.response)),
        _ => Err(PositionError::Invalid(p.response)),
    }
}

/// Extends a job's lease every `every` until stopped; cancels `lost` when
/// the lease turns out to be gone.
async fn heartbeat(
    storage: Arc<dyn Storage>,
    job_id: String,
    token: String,
    lease: Duration,
    every: Duration,
    stop: CancellationToken,
    lost: CancellationToken,
) {
    let mut tick = interval_at(Instant::now() + every, every);
    tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = stop.cancelled() => return,
            _ = tick.tick() => {}
        }
        match storage.heartbeat(Lease::new(&job_id, &token), lease).await {
            Ok(true) => {}
            Ok(false) => {
                tracing::warn!("the job's lease was lost");
                lost.cancel();
                return;
            }
            // The lease may well still be ours: try again at the next beat.
            Err(e) => tracing::warn!(error = %e, "heartbeat failed"),
        }
    }
}

/// Runs `f` when dropped.
fn scopeguard<F: FnOnce()>(f: F) -> impl Drop {
    struct Guard<F: FnOnce()>(Option<F>);
    impl<F: FnOnce()> Drop for Guard<F> {
        fn drop(&mut self) {
            if let Some(f) = self.0.take() {
                f();
            }
        }
    }
    Guard(Some(f))
}
