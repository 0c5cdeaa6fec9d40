//! Durable storage: captures, the job queue, idempotency keys and the
//! recorded results of every locate.
//!
//! One object-safe trait, [`Storage`], with two implementations:
//! [`SqliteStorage`] (the embedded default: one file in a data directory, WAL,
//! migrations applied at start) and [`PgStorage`] (PostgreSQL, for several
//! replicas sharing one queue). Both run the same SQL where the dialects
//! agree (`$n` parameters work on both) and differ only where they must: how
//! a job is claimed (`FOR UPDATE SKIP LOCKED` on PostgreSQL, one `BEGIN
//! IMMEDIATE` transaction on SQLite) and how writers are serialised.
//!
//! Conventions shared by both backends:
//! - times are stored as microseconds since the Unix epoch (UTC) and every
//!   time written comes from the storage's [`Clock`];
//! - JSON documents (job requests, results, errors) are stored as text;
//! - scans (captures, and the inline scans results keep) are stored in the
//!   binary, columnar, compressed form of [`EncodedScan`] (see `codec.rs`);
//!   rows written before it hold the scan's JSON or CBOR text, and
//!   [`StoredScan::decode`] reads both;
//! - ids are opaque: a prefix and 128 random bits in hex (`cap_…`, `job_…`,
//!   `res_…`); no filesystem path is ever derived from any of them;
//! - list cursors are opaque strings encoding `(created_at, id)`.

mod body;
mod clock;
mod codec;
mod postgres;
mod rows;
mod sql;
mod sqlite;

pub use clock::{Clock, ManualClock, SystemClock};
pub use codec::{EncodedScan, StoredScan};
pub use postgres::PgStorage;
pub use sqlite::SqliteStorage;

use rand::RngCore;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use sha2::{Digest, Sha256};
use std::sync::Arc;
use std::time::Duration;
use time::OffsetDateTime;

/// Largest page a list call returns.
pub const MAX_PAGE: u32 = 1000;
/// The shortest time an idempotency key is kept.
pub const MIN_IDEMPOTENCY_RETENTION: Duration = Duration::from_secs(24 * 3600);
/// A key reservation (`processing`) older than this is taken to be abandoned
/// (its request died between reserving the key and inserting the job) and may
/// be taken over by a new request with the same key and body.
pub const IDEMPOTENCY_RESERVATION_TIMEOUT: Duration = Duration::from_secs(60);
/// Longest accepted idempotency key, in bytes.
pub const MAX_IDEMPOTENCY_KEY_LEN: usize = 255;
/// How long results are kept unless configured otherwise (90 days).
pub const DEFAULT_RESULT_RETENTION: Duration = Duration::from_secs(90 * 24 * 3600);
/// The accepted [`NewResult::source`] values.
pub const RESULT_SOURCES: [&str; 3] = ["locate", "job", "plc"];
/// Most bays a site keeps (what `list_bays` returns at most).
pub const MAX_BAYS: u32 = 1000;
/// The accepted [`NewResult::outcome`] values.
pub const RESULT_OUTCOMES: [&str; 3] = ["found", "not_found", "error"];

/// Everything that can go wrong in the storage layer.
#[derive(Debug, thiserror::Error)]
pub enum StorageError {
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    #[error("migration error: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("i/o error: {0}")]
    Io(#[from] std::io::Error),
    /// `queued + running >= max_queue`: the job was not enqueued.
    #[error("the job queue is full ({depth} queued or running, at most {max})")]
    QueueFull { depth: u64, max: u64 },
    /// The idempotency key was used before with a different request body.
    #[error("the idempotency key was already used with a different request body")]
    IdempotencyMismatch,
    /// The original request with this idempotency key is still being processed.
    #[error("a request with this idempotency key is still being processed")]
    IdempotencyInFlight,
    /// Another bay already has this `plc_number`.
    #[error("plc_number {plc_number} is already bay {bay_id:?}'s")]
    PlcNumberTaken { plc_number: u16, bay_id: String },
    #[error("invalid cursor")]
    InvalidCursor,
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// A stored row that cannot be read back (bad JSON, bad status, bad time).
    #[error("corrupt stored data: {0}")]
    Corrupt(String),
}

pub type Result<T, E = StorageError> = std::result::Result<T, E>;

/// A capture to store. The storage computes its sha256 and size itself.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NewCapture {
    /// The scan in its stored form (its layers and samples are counted).
    pub scan: EncodedScan,
    /// The bay it was scanned at (plain text: deleting the bay keeps it).
    pub bay_id: Option<String>,
}

/// A stored capture's metadata.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct CaptureMeta {
    pub id: String,
    #[serde(with = "time::serde::rfc3339")]
    pub created_at: OffsetDateTime,
    pub layers: u64,
    pub samples: u64,
    /// Lower-case hex sha256 of the stored scan.
    pub sha256: String,
    /// Size of the stored scan.
    pub size_bytes: u64,
    /// The bay it was scanned at.
    pub bay_id: Option<String>,
}

/// A stored capture with its scan.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Capture {
    pub meta: CaptureMeta,
    pub scan: StoredScan,
}

/// What [`Storage::delete_capture`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CaptureDeletion {
    Deleted,
    NotFound,
    /// Not deleted: a queued or running job refers to it.
    Referenced,
}

/// One page of a newest-first list.
#[derive(Debug, Clone, PartialEq)]
pub struct Page<T> {
    pub items: Vec<T>,
    /// Pass back to get the next page; `None` on the last page.
    pub next_cursor: Option<String>,
}

/// Which page of a newest-first list to read: the items after `cursor` (the
/// previous page's `next_cursor`; `None` for the first page), at most
/// `limit` of them (1..=1000).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PageRequest<'a> {
    pub cursor: Option<&'a str>,
    pub limit: u32,
}

impl<'a> PageRequest<'a> {
    pub fn new(cursor: Option<&'a str>, limit: u32) -> PageRequest<'a> {
        PageRequest { cursor, limit }
    }

    /// The first page of at most `limit` items.
    pub fn first(limit: u32) -> PageRequest<'static> {
        PageRequest {
            cursor: None,
            limit,
        }
    }

    /// The checked limit, then the `(created_at, id)` to continue after
    /// (both `None` on the first page), for items whose ids start with `prefix`.
    pub(crate) fn bounds(&self, prefix: &str) -> Result<(i64, Option<i64>, Option<String>)> {
        let limit = check_limit(self.limit)?;
        Ok(match self.cursor {
            None => (limit, None, None),
            Some(c) => {
                let c = Cursor::decode(c, prefix)?;
                (limit, Some(c.created_us), Some(c.id))
            }
        })
    }
}

/// A bay to create or replace: one loading bay's rig.
#[derive(Debug, Clone, PartialEq)]
pub struct NewBay {
    /// A slug, `[a-z0-9][a-z0-9-]{0,62}` (checked by the caller).
    pub id: String,
    /// Unique among bays: how a PLC addresses the bay.
    pub plc_number: Option<u16>,
    /// The bay's settings document (sensor, port, reference, tolerance,
    /// method, description). Its `sensor` member is compared with the
    /// stored one: a change marks the applied calibration stale.
    pub settings: serde_json::Value,
}

/// A stored bay.
#[derive(Debug, Clone, PartialEq)]
pub struct BayRecord {
    pub id: String,
    /// 1 when created; every change (a replacement, an applied
    /// calibration) adds one.
    pub revision: u64,
    pub created_at: OffsetDateTime,
    pub updated_at: OffsetDateTime,
    pub plc_number: Option<u16>,
    pub settings: serde_json::Value,
    /// The revision at which the nominal sensor pose last changed.
    pub sensor_revision: u64,
    /// The applied calibration's document (it names the `sensor_revision`
    /// it was measured at); `None` when none was applied.
    pub calibration: Option<serde_json::Value>,
}

impl BayRecord {
    /// The `sensor_revision` the applied calibration was measured at.
    pub fn calibration_sensor_revision(&self) -> Option<u64> {
        self.calibration
            .as_ref()
            .and_then(|c| c.get("sensor_revision"))
            .and_then(|r| r.as_u64())
    }

    /// An applied calibration measured against a sensor pose since replaced.
    pub fn calibration_is_stale(&self) -> bool {
        self.calibration.is_some()
            && self.calibration_sensor_revision() != Some(self.sensor_revision)
    }
}

/// What [`Storage::put_bay`] did.
#[derive(Debug, Clone, PartialEq)]
pub enum BayPut {
    Created(BayRecord),
    Replaced(BayRecord),
}

/// A stored enum: its variants and their names in the database and on the wire.
macro_rules! stored_enum {
    ($(#[$m:meta])* $T:ident ($what:literal) { $($(#[$vm:meta])* $V:ident = $s:literal,)* }) => {
        $(#[$m])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
        #[serde(rename_all = "lowercase")]
        pub enum $T { $($(#[$vm])* $V,)* }

        impl $T {
            /// Every variant, in declaration order.
            pub const ALL: &'static [$T] = &[$($T::$V,)*];

            /// The stored (and serialised) name.
            pub fn as_str(self) -> &'static str {
                match self { $($T::$V => $s,)* }
            }
        }

        impl std::fmt::Display for $T {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl std::str::FromStr for $T {
            type Err = StorageError;
            fn from_str(s: &str) -> Result<Self> {
                let found = $T::ALL.iter().copied().find(|v| v.as_str() == s);
                found.ok_or_else(|| StorageError::InvalidArgument(format!(concat!("unknown ", $what, " {:?}"), s)))
            }
        }
    };
}

stored_enum! {
    /// A job's state: waiting or running, then finished one of three ways.
    JobStatus ("job status") {
        Queued = "queued", Running = "running",
        Succeeded = "succeeded", Failed = "failed", Cancelled = "cancelled",
    }
}

impl JobStatus {
    /// Succeeded, failed or cancelled: the job will not change any more.
    pub fn is_finished(self) -> bool {
        matches!(
            self,
            JobStatus::Succeeded | JobStatus::Failed | JobStatus::Cancelled
        )
    }
}

stored_enum! {
    /// Delivery state of a job's completion callback.
    CallbackStatus ("callback status") {
        /// The job has no callback URL.
        None = "none",
        /// Not delivered yet (the job may still be running).
        Pending = "pending",
        Delivered = "delivered",
        /// Every delivery attempt failed.
        Failed = "failed",
    }
}

stored_enum! {
    /// What a job runs: located positions (`POST /v1/jobs`), or a bay's
    /// calibration run (`POST /v1/bays/{id}/calibrations`), whose request
    /// has `"kind": "calibration"`.
    JobKind ("job kind") {
        Positions = "positions",
        Calibration = "calibration",
    }
}

impl JobKind {
    /// The kind of a job request.
    pub fn of_request(request: &serde_json::Value) -> JobKind {
        match request.get("kind").and_then(|k| k.as_str()) {
            Some("calibration") => JobKind::Calibration,
            _ => JobKind::Positions,
        }
    }
}

/// A job row.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRecord {
    pub id: String,
    pub status: JobStatus,
    pub kind: JobKind,
    /// A calibration run: the bay whose calibrations list it (`None` once
    /// that bay was deleted; the job itself stays).
    pub calibration_bay: Option<String>,
    /// Times the job was claimed (a released attempt is given back).
    pub attempts: u32,
    pub max_attempts: u32,
    /// Times the job was taken over from a worker whose lease had expired.
    pub rescues: u32,
    pub created_at: OffsetDateTime,
    pub started_at: Option<OffsetDateTime>,
    pub finished_at: Option<OffsetDateTime>,
    /// The earliest time the job may be claimed (backoff after a failure).
    pub run_at: OffsetDateTime,
    /// Who holds the job, while it runs.
    pub lease: LeaseState,
    /// The job's request body.
    pub request: serde_json::Value,
    /// The final result, `None` until the job has finished.
    pub result: Option<serde_json::Value>,
    /// The error of the last failed attempt.
    pub last_error: Option<serde_json::Value>,
    pub cancel_requested: bool,
    pub idempotency_key: Option<String>,
    pub callback: CallbackState,
}

/// A running job's lease: all three are set while a worker holds it, none
/// once it is released or the job has finished.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LeaseState {
    /// The worker that holds it.
    pub owner: Option<String>,
    /// The token its writes must show ([`Lease`]).
    pub token: Option<String>,
    /// When it lapses unless heartbeated; past it, another worker may rescue the job.
    pub expires_at: Option<OffsetDateTime>,
}

/// A job's callback bookkeeping.
#[derive(Debug, Clone, PartialEq)]
pub struct CallbackState {
    /// Where the job's outcome is POSTed (`None`: the job has no callback).
    pub url: Option<String>,
    pub status: CallbackStatus,
    /// Delivery attempts made so far.
    pub attempts: u32,
    /// Why the last attempt failed (the receiver's status, or the transport error).
    pub last_error: Option<String>,
    /// When the next delivery attempt is due (`None` until the job finished).
    pub next_at: Option<OffsetDateTime>,
}

/// An idempotency key of an enqueue, with the sha256 (hex) of the request body.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Idempotency {
    pub key: String,
    pub request_sha256: String,
}

/// A job to enqueue.
///
/// The capture ids the job refers to (`positions[].capture_id`) and its
/// callback URL (`callback_url`) are read from `request` by the storage.
#[derive(Debug, Clone, PartialEq)]
pub struct NewJob {
    pub request: serde_json::Value,
    /// At least 1.
    pub max_attempts: u32,
    /// Refuse with [`StorageError::QueueFull`] when `queued + running >= max_queue`.
    pub max_queue: u64,
    pub idempotency: Option<Idempotency>,
}

/// The outcome of an enqueue.
#[derive(Debug, Clone, PartialEq)]
pub struct Enqueued {
    pub job: JobRecord,
    /// True when an earlier job with the same idempotency key and body was
    /// returned instead of a new one.
    pub replayed: bool,
}

/// A job claimed by a worker.
#[derive(Debug, Clone, PartialEq)]
pub struct Claimed {
    /// The job as it is now (status running, attempts counted).
    pub job: JobRecord,
    /// The token of this lease: heartbeat, complete, fail and release need it.
    pub lease_token: String,
    /// The job was taken from a worker whose lease had expired.
    pub rescued: bool,
    /// A rescued job that had already used all its attempts: the claimer
    /// should record it failed at once (`fail_attempt` with no retry).
    pub exhausted: bool,
}

impl Claimed {
    /// The lease this claim holds.
    pub fn lease(&self) -> Lease<'_> {
        Lease::new(&self.job.id, &self.lease_token)
    }
}

/// A worker's hold on a running job: the job and the token `claim` handed
/// out. Every change a worker makes to its job is conditional on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Lease<'a> {
    pub job_id: &'a str,
    pub token: &'a str,
}

impl<'a> Lease<'a> {
    pub fn new(job_id: &'a str, token: &'a str) -> Lease<'a> {
        Lease { job_id, token }
    }
}

/// Which jobs a list returns: all, or only those of a status, a kind or both.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct JobFilter {
    pub status: Option<JobStatus>,
    pub kind: Option<JobKind>,
}

impl JobFilter {
    /// Only jobs in `status`.
    pub fn status(status: JobStatus) -> JobFilter {
        JobFilter {
            status: Some(status),
            kind: None,
        }
    }
}

/// What a claim grants, for a backend's `claim_job`: the job is leased at
/// `now` (µs) to `owner` with `token` until `expires` (µs).
pub(crate) struct LeaseGrant<'a> {
    pub now: i64,
    pub owner: &'a str,
    pub token: &'a str,
    pub expires: i64,
}

/// Numbers of queued and running jobs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct QueueDepth {
    pub queued: u64,
    pub running: u64,
}

impl QueueDepth {
    /// From `(status, count)` pairs; other statuses are not counted.
    pub(crate) fn from_counts(counts: Vec<(JobStatus, i64)>) -> QueueDepth {
        let mut depth = QueueDepth::default();
        for (status, n) in counts {
            let n = n.max(0) as u64;
            match status {
                JobStatus::Queued => depth.queued = n,
                JobStatus::Running => depth.running = n,
                _ => {}
            }
        }
        depth
    }
}

/// The outcome of one callback delivery attempt.
#[derive(Debug, Clone, PartialEq)]
pub enum CallbackOutcome {
    Delivered,
    /// Failed; try again at `next_at`.
    Retry {
        error: String,
        next_at: OffsetDateTime,
    },
    /// Failed for good.
    Failed {
        error: String,
    },
}

/// How long finished things are kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RetentionPolicy {
    /// Finished jobs (whose callback is no longer pending), by finish time.
    pub finished_jobs: Duration,
    /// Captures that no queued or running job refers to, by creation time.
    pub captures: Duration,
    /// Idempotency keys, by creation time; never less than 24 h
    /// ([`MIN_IDEMPOTENCY_RETENTION`]) whatever is asked.
    pub idempotency_keys: Duration,
    /// Results, by creation time (whatever their job or capture).
    pub results: Duration,
}

impl Default for RetentionPolicy {
    /// 30 days for jobs and captures, 90 for results, 24 h for idempotency keys.
    fn default() -> Self {
        RetentionPolicy {
            finished_jobs: Duration::from_secs(30 * 24 * 3600),
            captures: Duration::from_secs(30 * 24 * 3600),
            idempotency_keys: MIN_IDEMPOTENCY_RETENTION,
            results: DEFAULT_RESULT_RETENTION,
        }
    }
}

/// What a prune removed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct PruneStats {
    pub jobs: u64,
    pub captures: u64,
    pub idempotency_keys: u64,
    pub results: u64,
}

/// A result to record: one locate, direct (`source` `"locate"`) or one
/// position of a job (`source` `"job"`, with its `job_id`).
///
/// The storage keeps `capture_id` and `job_id` as plain text: a result never
/// keeps a capture or a job from being deleted or pruned, and it still reads
/// back after they are gone.
#[derive(Debug, Clone, PartialEq)]
pub struct NewResult {
    /// `"locate"` or `"job"` ([`RESULT_SOURCES`]).
    pub source: String,
    /// Required when `source` is `"job"`, absent when it is `"locate"`.
    pub job_id: Option<String>,
    /// The job position's label.
    pub position_label: Option<String>,
    /// The job position's index: required when `source` is `"job"`, absent
    /// when it is `"locate"`. A job's position is recorded once
    /// ([`Storage::record_position`]).
    pub position_index: Option<u32>,
    /// The stored capture located, if it was one.
    pub capture_id: Option<String>,
    /// The request parameters, without the scan.
    pub request: serde_json::Value,
    /// The inline scan, kept when so configured.
    pub scan: Option<EncodedScan>,
    /// `"found"`, `"not_found"` or `"error"` ([`RESULT_OUTCOMES`]).
    pub outcome: String,
    /// The locate 200 body, or the problem.
    pub response: serde_json::Value,
    /// Finite when given.
    pub confidence: Option<f64>,
    /// Time spent in the engine, microseconds.
    pub engine_us: Option<u64>,
    /// Time of the whole locate, microseconds.
    pub total_us: Option<u64>,
}

/// A stored result's metadata (what lists return).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ResultMeta {
    pub id: String,
    #[serde(with = "time::serde::rfc3339")]
    pub created_at: OffsetDateTime,
    /// `locate` (a direct locate), `plc` (from the Modbus face) or `job`.
    pub source: String,
    /// A job's position: its job, its label and its index in the request.
    pub job_id: Option<String>,
    pub position_label: Option<String>,
    pub position_index: Option<u32>,
    /// The stored capture the scan came from, if it was not inline.
    pub capture_id: Option<String>,
    /// `found`, `not_found` or `error`.
    pub outcome: String,
    pub confidence: Option<f64>,
    /// The engine's time and the whole locate's, microseconds.
    pub engine_us: Option<u64>,
    pub total_us: Option<u64>,
}

/// The recorded result of one position of a job (what a rescuer resumes from).
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedPosition {
    pub meta: ResultMeta,
    /// The position's index in the job request.
    pub index: u32,
    /// The locate 200 body, or the problem, as recorded.
    pub response: serde_json::Value,
}

/// What [`Storage::record_position`] did.
#[derive(Debug, Clone, PartialEq)]
pub enum PositionRecord {
    /// This call recorded the position.
    Recorded(ResultMeta),
    /// The position had been recorded before (by an earlier holder of the
    /// job): that record stands and nothing was written.
    AlreadyRecorded(RecordedPosition),
    /// The lease token no longer holds the running job: nothing was written.
    LeaseLost,
}

/// A stored result with its documents.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredResult {
    pub meta: ResultMeta,
    pub request: serde_json::Value,
    pub scan: Option<StoredScan>,
    pub response: serde_json::Value,
}

/// Pool and clock settings shared by both backends.
#[derive(Debug, Clone)]
pub struct StorageOptions {
    pub clock: Arc<dyn Clock>,
    /// Most connections the pool opens (SQLite: readers; it has one writer).
    pub max_connections: u32,
    /// How long a call waits for a free connection before failing.
    pub acquire_timeout: Duration,
    /// Whether a recorded result waits for its commit to reach the disk.
    /// Off (the default), a result is committed without waiting for the
    /// fsync (SQLite: `synchronous = NORMAL` in WAL mode; PostgreSQL:
    /// `synchronous_commit = off` for that transaction): it survives the
    /// process being killed, while an OS crash or power loss can drop the
    /// last results. Jobs, captures and idempotency keys always wait.
    pub results_fsync: bool,
}

impl Default for StorageOptions {
    fn default() -> Self {
        StorageOptions {
            clock: Arc::new(SystemClock),
            max_connections: 8,
            acquire_timeout: Duration::from_secs(30),
            results_fsync: false,
        }
    }
}

/// The storage layer. Object safe: the service holds an `Arc<dyn Storage>`.
///
/// Job state changes made by a worker (`heartbeat`, `complete`,
/// `fail_attempt`, `release`) are conditional on the lease token that
/// `claim` handed out and on the job still running: once a lease is lost
/// (expired and rescued by another worker) its holder can change nothing,
/// so a job's result is recorded exactly once.
#[async_trait::async_trait]
pub trait Storage: Send + Sync + 'static {
    /// `"sqlite"` or `"postgres"`.
    fn backend(&self) -> &'static str;
    /// The clock every stored time comes from.
    fn clock(&self) -> Arc<dyn Clock>;
    /// Readiness: one round trip to the database.
    async fn ping(&self) -> Result<()>;
    /// Closes the connection pools; later calls fail. For a clean shutdown,
    /// after the job runner has stopped.
    async fn close(&self);

    /// Stores a capture in one statement: after a crash it exists whole or not at all.
    async fn put_capture(&self, capture: NewCapture) -> Result<CaptureMeta>;
    /// Replaces a capture's body in one statement if its sha256 is still
    /// `expected_sha256` (appending layers): `None` if it is gone or changed.
    async fn replace_capture(
        &self,
        id: &str,
        expected_sha256: &str,
        capture: NewCapture,
    ) -> Result<Option<CaptureMeta>>;
    async fn get_capture(&self, id: &str) -> Result<Option<Capture>>;
    async fn get_capture_meta(&self, id: &str) -> Result<Option<CaptureMeta>>;
    /// Newest first; `limit` in 1..=1000; with `bay`, only that bay's.
    async fn list_captures(
        &self,
        page: PageRequest<'_>,
        bay: Option<&str>,
    ) -> Result<Page<CaptureMeta>>;
    /// The newest capture of a bay, with its scan.
    async fn newest_bay_capture(&self, bay_id: &str) -> Result<Option<Capture>>;
    /// Deletes a capture unless a queued or running job refers to it.
    async fn delete_capture(&self, id: &str) -> Result<CaptureDeletion>;

    /// Records a direct or PLC locate's result (`source` `"locate"` or `"plc"`) in one
    /// statement (it exists whole or not at all), with a new `res_…` id and
    /// the clock's time. A job's position goes through [`Storage::record_position`].
    async fn put_result(&self, result: NewResult) -> Result<ResultMeta>;
    /// Records the result of one position of a job (`source` `"job"`, with
    /// its `job_id` and `position_index`) in one statement, if `lease_token`
    /// still holds the running job and the position has no record yet: a
    /// position's result is unique on (job, position index) by a constraint.
    async fn record_position(&self, lease_token: &str, result: NewResult)
        -> Result<PositionRecord>;
    /// The recorded positions of a job, by index.
    async fn recorded_positions(&self, job_id: &str) -> Result<Vec<RecordedPosition>>;
    async fn get_result(&self, id: &str) -> Result<Option<StoredResult>>;
    /// Newest first; `limit` in 1..=1000; with `since`, only results created
    /// at or after it (pass the same `since` with the cursor).
    async fn list_results(
        &self,
        page: PageRequest<'_>,
        since: Option<OffsetDateTime>,
    ) -> Result<Page<ResultMeta>>;

    /// Enqueues a job (see [`NewJob`] and the idempotency rules on
    /// [`StorageError::IdempotencyMismatch`] and [`StorageError::IdempotencyInFlight`]).
    async fn enqueue(&self, job: NewJob) -> Result<Enqueued>;
    async fn get_job(&self, id: &str) -> Result<Option<JobRecord>>;
    /// Newest first, optionally of one status or kind; `limit` in 1..=1000.
    async fn list_jobs(&self, filter: JobFilter, page: PageRequest<'_>) -> Result<Page<JobRecord>>;
    async fn queue_depth(&self) -> Result<QueueDepth>;

    /// Atomically takes the oldest eligible job (queued with `run_at <= now`,
    /// or running with an expired lease: a rescue) and gives it a fresh lease
    /// of `lease` for `owner`. Counts an attempt (not past `max_attempts`).
    async fn claim(&self, owner: &str, lease: Duration) -> Result<Option<Claimed>>;
    /// Extends the lease to `now + lease`; false if the lease was lost.
    async fn heartbeat(&self, lease: Lease<'_>, duration: Duration) -> Result<bool>;
    /// Records the final result (`status` succeeded or cancelled) while the
    /// lease holds; false (and nothing written) otherwise.
    async fn complete(&self, lease: Lease<'_>, result: &Value, status: JobStatus) -> Result<bool>;
    /// Records a failed attempt: queued again at `retry_at` while attempts are
    /// left (and no cancel was asked for), else failed. `retry_at = None`
    /// fails the job for good. Returns the new status, `None` if the lease was lost.
    async fn fail_attempt(
        &self,
        lease: Lease<'_>,
        error: &Value,
        retry_at: Option<OffsetDateTime>,
    ) -> Result<Option<JobStatus>>;
    /// Hands a running job back to the queue without spending an attempt
    /// (graceful shutdown). False if the lease was lost.
    async fn release(&self, lease: Lease<'_>) -> Result<bool>;
    /// Queued: cancelled at once (it never runs). Running: `cancel_requested`
    /// is set and its worker stops at the next position. Finished: unchanged.
    /// Returns the job after the change, `None` if there is no such job.
    async fn request_cancel(&self, job_id: &str) -> Result<Option<JobRecord>>;

    /// Takes up to `limit` finished jobs whose callback delivery is due and
    /// holds them for `lease` (no other caller gets them meanwhile).
    async fn claim_callbacks(&self, limit: u32, lease: Duration) -> Result<Vec<JobRecord>>;
    /// Records one delivery attempt of a job's callback; false if the
    /// callback was not pending.
    async fn record_callback(&self, job_id: &str, outcome: CallbackOutcome) -> Result<bool>;

    /// Creates or replaces a bay in one transaction: a replacement bumps the
    /// revision, and one whose `settings.sensor` differs from the stored one
    /// moves `sensor_revision` to the new revision (the applied calibration
    /// becomes stale). [`StorageError::PlcNumberTaken`] if another bay has
    /// its `plc_number`.
    async fn put_bay(&self, bay: NewBay) -> Result<BayPut>;
    async fn get_bay(&self, id: &str) -> Result<Option<BayRecord>>;
    async fn get_bay_by_plc(&self, plc_number: u16) -> Result<Option<BayRecord>>;
    /// Every bay (at most [`MAX_BAYS`]), by id.
    async fn list_bays(&self) -> Result<Vec<BayRecord>>;
    /// Deletes a bay and its list of calibration runs; its captures, jobs
    /// and results stay. False if there was no such bay.
    async fn delete_bay(&self, id: &str) -> Result<bool>;
    /// Applies a calibration document to a bay (bumping its revision), if
    /// the bay's `sensor_revision` is still `sensor_revision`: `None` if the
    /// bay is gone or its sensor pose changed since.
    async fn set_bay_calibration(
        &self,
        bay_id: &str,
        sensor_revision: u64,
        calibration: &serde_json::Value,
    ) -> Result<Option<BayRecord>>;
    /// A bay's calibration runs (jobs whose request has `"kind":
    /// "calibration"` and this `bay`, recorded at enqueue), newest first.
    async fn list_bay_calibrations(&self, bay_id: &str, limit: u32) -> Result<Vec<JobRecord>>;
    async fn get_bay_calibration(&self, bay_id: &str, job_id: &str) -> Result<Option<JobRecord>>;

    /// Deletes what is older than the policy allows (see [`RetentionPolicy`]);
    /// a capture that a queued or running job refers to is never deleted.
    /// Results are pruned by age alone, and never keep a capture or a job.
    async fn prune(&self, policy: RetentionPolicy) -> Result<PruneStats>;
}

// ---------------------------------------------------------------------------
// Helpers shared by both backends.

/// A new opaque id: `prefix` + 128 random bits in lower-case hex.
pub(crate) fn new_id(prefix: &str) -> String {
    let mut bytes = [0u8; 16];
    rand::rngs::OsRng.fill_bytes(&mut bytes);
    format!("{prefix}{}", hex::encode(bytes))
}

/// Lower-case hex sha256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

pub(crate) fn to_us(t: OffsetDateTime) -> i64 {
    // i64 microseconds cover ±292 000 years.
    (t.unix_timestamp_nanos() / 1000) as i64
}

pub(crate) fn from_us(us: i64) -> Result<OffsetDateTime> {
    OffsetDateTime::from_unix_timestamp_nanos(i128::from(us) * 1000)
        .map_err(|e| StorageError::Corrupt(format!("time {us}: {e}")))
}

pub(crate) fn duration_us(d: Duration) -> i64 {
    i64::try_from(d.as_micros()).unwrap_or(i64::MAX)
}

pub(crate) fn check_limit(limit: u32) -> Result<i64> {
    if (1..=MAX_PAGE).contains(&limit) {
        Ok(i64::from(limit))
    } else {
        Err(StorageError::InvalidArgument(format!(
            "limit must be in 1..={MAX_PAGE}, got {limit}"
        )))
    }
}

/// A decoded list cursor: the `(created_at, id)` of the last item returned.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Cursor {
    pub created_us: i64,
    pub id: String,
}

impl Cursor {
    /// Opaque (hex) encoding of `(created_us, id)`.
    pub(crate) fn encode(created_us: i64, id: &str) -> String {
        hex::encode(format!("{created_us}:{id}"))
    }

    /// Decodes a cursor of items whose ids start with `prefix`.
    pub(crate) fn decode(s: &str, prefix: &str) -> Result<Cursor> {
        let bytes = hex::decode(s).map_err(|_| StorageError::InvalidCursor)?;
        let text = String::from_utf8(bytes).map_err(|_| StorageError::InvalidCursor)?;
        let (us, id) = text.split_once(':').ok_or(StorageError::InvalidCursor)?;
        let created_us = us.parse::<i64>().map_err(|_| StorageError::InvalidCursor)?;
        let ok_id = id.len() == prefix.len() + 32
            && id.starts_with(prefix)
            && id[prefix.len()..].bytes().all(|b| b.is_ascii_hexdigit());
        if !ok_id {
            return Err(StorageError::InvalidCursor);
        }
        Ok(Cursor {
            created_us,
            id: id.to_string(),
        })
    }
}

/// Splits a fetched `limit + 1` rows into a page.
pub(crate) fn paginate<T>(
    mut items: Vec<T>,
    limit: i64,
    key: impl Fn(&T) -> (i64, &str),
) -> Page<T> {
    let limit = limit as usize;
    let next_cursor = if items.len() > limit {
        items.truncate(limit);
        items.last().map(|last| {
            let (us, id) = key(last);
            Cursor::encode(us, id)
        })
    } else {
        None
    };
    Page { items, next_cursor }
}

/// The capture ids a job request refers to (`positions[].capture_id`), each once.
pub fn referenced_capture_ids(request: &serde_json::Value) -> Vec<String> {
    let mut ids: Vec<String> = request
        .get("positions")
        .and_then(|p| p.as_array())
        .into_iter()
        .flatten()
        .filter_map(|p| p.get("capture_id").and_then(|c| c.as_str()))
        .map(str::to_string)
        .collect();
    ids.sort();
    ids.dedup();
    ids
}

/// The callback URL of a job request, if any.
pub(crate) fn callback_url(request: &serde_json::Value) -> Option<String> {
    request
        .get("callback_url")
        .and_then(|u| u.as_str())
        .map(str::to_string)
}

pub(crate) fn validate_new_job(job: &NewJob) -> Result<()> {
    if job.max_attempts == 0 {
        return Err(StorageError::InvalidArgument(
            "max_attempts must be at least 1".into(),
        ));
    }
    if let Some(idem) = &job.idempotency {
        let key_ok = !idem.key.is_empty()
            && idem.key.len() <= MAX_IDEMPOTENCY_KEY_LEN
            && idem.key.bytes().all(|b| (0x21..=0x7e).contains(&b));
        if !key_ok {
            return Err(StorageError::InvalidArgument(format!(
                "an idempotency key is 1..={MAX_IDEMPOTENCY_KEY_LEN} visible ASCII characters"
            )));
        }
        if idem.request_sha256.len() != 64
            || !idem.request_sha256.bytes().all(|b| b.is_ascii_hexdigit())
        {
            return Err(StorageError::InvalidArgument(
                "request_sha256 must be 64 hex digits".into(),
            ));
        }
    }
    Ok(())
}

pub(crate) fn parse_json(what: &str, text: &str) -> Result<serde_json::Value> {
    serde_json::from_str(text).map_err(|e| StorageError::Corrupt(format!("{what}: {e}")))
}

/// The bay of a calibration job request (`"kind": "calibration"`, `"bay"`).
pub(crate) fn calibration_bay(request: &serde_json::Value) -> Option<&str> {
    (request.get("kind")?.as_str()? == "calibration")
        .then(|| request.get("bay")?.as_str())
        .flatten()
}

/// A result validated and converted for its INSERT.
pub(crate) struct ResultInsert {
    pub meta: ResultMeta,
    pub engine_us: Option<i64>,
    pub total_us: Option<i64>,
    pub request: String,
    pub scan: Option<Vec<u8>>,
    /// The response's JSON text, zstd-compressed.
    pub response: Vec<u8>,
}

/// Checks a new result and gives it its id and creation time.
pub(crate) fn prepare_result(r: NewResult, now_us: i64) -> Result<ResultInsert> {
    let bad = |m: String| Err(StorageError::InvalidArgument(m));
    if !RESULT_SOURCES.contains(&r.source.as_str()) {
        return bad(format!("unknown result source {:?}", r.source));
    }
    if !RESULT_OUTCOMES.contains(&r.outcome.as_str()) {
        return bad(format!("unknown result outcome {:?}", r.outcome));
    }
    match (r.source.as_str(), &r.job_id, r.position_index) {
        ("job", None, _) => return bad("a job's result needs its job_id".into()),
        ("job", _, None) => return bad("a job's result needs its position_index".into()),
        ("locate" | "plc", Some(_), _) => {
            return bad("a direct or PLC locate's result has no job_id".into())
        }
        ("locate" | "plc", _, Some(_)) => {
            return bad("a direct or PLC locate's result has no position_index".into())
        }
        _ => {}
    }
    if r.confidence.is_some_and(|c| !c.is_finite()) {
        return bad("confidence must be finite".into());
    }
    let as_i64 = |what: &str, v: Option<u64>| {
        v.map(|v| {
            i64::try_from(v)
                .map_err(|_| StorageError::InvalidArgument(format!("{what} is too large")))
        })
        .transpose()
    };
    let engine_us = as_i64("engine_us", r.engine_us)?;
    let total_us = as_i64("total_us", r.total_us)?;
    Ok(ResultInsert {
        meta: ResultMeta {
            id: new_id("res_"),
            created_at: from_us(now_us)?,
            source: r.source,
            job_id: r.job_id,
            position_label: r.position_label,
            position_index: r.position_index,
            capture_id: r.capture_id,
            outcome: r.outcome,
            confidence: r.confidence,
            engine_us: r.engine_us,
            total_us: r.total_us,
        },
        engine_us,
        total_us,
        request: r.request.to_string(),
        scan: r.scan.map(EncodedScan::into_bytes),
        response: codec::pack_json(&r.response),
    })
}

/// The state of an idempotency key row, as read inside the reserving transaction.
pub(crate) struct KeyRow {
    pub request_sha256: String,
    pub state: String,
    pub job_id: Option<String>,
    pub updated_at_us: i64,
}

/// What reserving an idempotency key decided.
pub(crate) enum KeyDecision {
    /// Return the job the key was first used for.
    Replay,
    Mismatch,
    InFlight,
    /// Take the key over (abandoned reservation, or its job was pruned).
    TakeOver,
}

/// The idempotency rules, given the key's row. `job_exists` tells whether a
/// `done` key's job is still stored.
pub(crate) fn decide_key(
    row: &KeyRow,
    request_sha256: &str,
    now_us: i64,
    job_exists: bool,
) -> KeyDecision {
    if !row.request_sha256.eq_ignore_ascii_case(request_sha256) {
        return KeyDecision::Mismatch;
    }
    match (row.state.as_str(), &row.job_id) {
        ("done", Some(_)) if job_exists => KeyDecision::Replay,
        ("done", _) => KeyDecision::TakeOver,
        _ if now_us - row.updated_at_us > duration_us(IDEMPOTENCY_RESERVATION_TIMEOUT) => {
            KeyDecision::TakeOver
        }
        _ => KeyDecision::InFlight,
    }
}

/// The migrations of `migrations/<dir>/`, embedded in the binary at compile
/// time: `(version, description, sql)`, one list for both backends' folders.
macro_rules! embedded_migrations {
    ($dir:literal) => {
        $crate::storage::migration_files!($dir:
            1 "init" "0001_init.sql",
            2 "results" "0002_results.sql",
            3 "position results" "0003_position_results.sql",
            4 "bays" "0004_bays.sql",
            5 "job kinds" "0005_job_kinds.sql",
            6 "compressed responses" "0006_compressed_responses.sql",
        )
    };
}

/// `(version, description, the file's text)` for each migration file of `$dir`.
macro_rules! migration_files {
    ($dir:literal: $($version:literal $description:literal $file:literal,)*) => {
        &[$(($version, $description, include_str!(concat!("../../migrations/", $dir, "/", $file))),)*]
    };
}
pub(crate) use embedded_migrations;
pub(crate) use migration_files;

/// A migrator over migrations embedded in the binary at compile time
/// (`(version, description, sql)`), so no migration file is read at run time.
pub(crate) fn embedded_migrator(
    migrations: &[(i64, &'static str, &'static str)],
) -> sqlx::migrate::Migrator {
    use sqlx::migrate::{Migration, MigrationType, Migrator};
    use sqlx::SqlSafeStr;
    Migrator::with_migrations(
        migrations
            .iter()
            .map(|&(version, description, sql)| {
                Migration::new(
                    version,
                    description.into(),
                    MigrationType::Simple,
                    sql.into_sql_str(),
                    false,
                )
            })
            .collect(),
    )
}

/// `complete` records only these final states (a failure goes through `fail_attempt`).
pub(crate) fn check_final_status(status: JobStatus) -> Result<()> {
    match status {
        JobStatus::Succeeded | JobStatus::Cancelled => Ok(()),
        other => Err(StorageError::InvalidArgument(format!(
            "complete records succeeded or cancelled, not {other}"
        ))),
    }
}

/// The callback columns an outcome writes: (status, last error, next attempt).
pub(crate) fn callback_update(
    outcome: CallbackOutcome,
) -> (CallbackStatus, Option<String>, Option<i64>) {
    match outcome {
        CallbackOutcome::Delivered => (CallbackStatus::Delivered, None, None),
        CallbackOutcome::Retry { error, next_at } => {
            (CallbackStatus::Pending, Some(error), Some(to_us(next_at)))
        }
        CallbackOutcome::Failed { error } => (CallbackStatus::Failed, Some(error), None),
    }
}

/// The idempotency retention actually applied.
pub(crate) fn idempotency_retention(asked: Duration) -> Duration {
    asked.max(MIN_IDEMPOTENCY_RETENTION)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A result of `source` to record, as the storage tests write it.
    pub(crate) fn a_result(source: &str) -> NewResult {
        let job = source == "job";
        NewResult {
            source: source.into(),
            job_id: job.then(|| "job_1".into()),
            position_label: job.then(|| "front".into()),
            position_index: job.then_some(0),
            capture_id: None,
            request: serde_json::json!({"method": "fit"}),
            scan: None,
            outcome: "found".into(),
            response: serde_json::json!({"radius_mm": 25.0}),
            confidence: Some(0.5),
            engine_us: Some(7),
            total_us: Some(9),
        }
    }

    #[test]
    fn cursor_round_trip_and_rejects_garbage() {
        let id = new_id("job_");
        let c = Cursor::encode(1_700_000_000_123_456, &id);
        assert_eq!(
            Cursor::decode(&c, "job_").unwrap(),
            Cursor {
                created_us: 1_700_000_000_123_456,
                id: id.clone()
            }
        );
        assert!(matches!(
            Cursor::decode(&c, "cap_"),
            Err(StorageError::InvalidCursor)
        ));
        for bad in [
            "",
            "zz",
            "00",
            &hex::encode("12:job_x"),
            &hex::encode(format!("x:{id}")),
        ] {
            assert!(
                matches!(
                    Cursor::decode(bad, "job_"),
                    Err(StorageError::InvalidCursor)
                ),
                "{bad}"
            );
        }
    }

    #[test]
    fn ids_are_prefixed_random_hex() {
        let a = new_id("cap_");
        let b = new_id("cap_");
        assert_ne!(a, b);
        assert_eq!(a.len(), 4 + 32);
        assert!(a[4..].bytes().all(|c| c.is_ascii_hexdigit()));
    }

    #[test]
    fn time_round_trips_at_microsecond_precision() {
        let t = OffsetDateTime::from_unix_timestamp_nanos(1_767_225_600_123_456_789).unwrap();
        let back = from_us(to_us(t)).unwrap();
        assert_eq!(to_us(back), to_us(t));
        assert_eq!(back.nanosecond(), 123_456_000);
    }

    #[test]
    fn capture_ids_are_read_from_positions() {
        let req = serde_json::json!({"positions": [
            {"label": "a", "capture_id": "cap_2"}, {"label": "b", "scan": {}}, {"label": "c", "capture_id": "cap_1"},
            {"label": "d", "capture_id": "cap_2"}
        ]});
        assert_eq!(
            referenced_capture_ids(&req),
            vec!["cap_1".to_string(), "cap_2".to_string()]
        );
        assert!(referenced_capture_ids(&serde_json::json!({})).is_empty());
    }

    #[test]
    fn results_are_checked_before_they_are_written() {
        let ok = a_result("job");
        let r = prepare_result(ok.clone(), 1_767_225_600_000_001).unwrap();
        assert!(r.meta.id.starts_with("res_") && r.meta.id.len() == 36);
        assert_eq!(to_us(r.meta.created_at), 1_767_225_600_000_001);
        assert_eq!((r.engine_us, r.total_us), (Some(7), Some(9)));
        assert_eq!(r.request, r#"{"method":"fit"}"#);
        let rejected = [
            NewResult {
                source: "other".into(),
                ..ok.clone()
            },
            NewResult {
                outcome: "found ".into(),
                ..ok.clone()
            },
            NewResult {
                job_id: None,
                ..ok.clone()
            },
            NewResult {
                position_index: None,
                ..ok.clone()
            },
            NewResult {
                source: "locate".into(),
                ..ok.clone()
            },
            NewResult {
                source: "locate".into(),
                job_id: None,
                ..ok.clone()
            },
            NewResult {
                confidence: Some(f64::NEG_INFINITY),
                ..ok.clone()
            },
            NewResult {
                total_us: Some(u64::MAX),
                ..ok.clone()
            },
        ];
        for r in rejected {
            assert!(
                matches!(
                    prepare_result(r.clone(), 0),
                    Err(StorageError::InvalidArgument(_))
                ),
                "{r:?}"
            );
        }
    }

    #[test]
    fn idempotency_decisions() {
        let row = |state: &str, job: Option<&str>, at: i64| KeyRow {
            request_sha256: "ab".repeat(32),
            state: state.into(),
            job_id: job.map(Into::into),
            updated_at_us: at,
        };
        let h = "ab".repeat(32);
        assert!(matches!(
            decide_key(&row("done", Some("job_1"), 0), &h, 10, true),
            KeyDecision::Replay
        ));
        assert!(matches!(
            decide_key(&row("done", Some("job_1"), 0), &"cd".repeat(32), 10, true),
            KeyDecision::Mismatch
        ));
        assert!(matches!(
            decide_key(&row("done", Some("job_1"), 0), &h, 10, false),
            KeyDecision::TakeOver
        ));
        assert!(matches!(
            decide_key(&row("processing", None, 0), &h, 10, false),
            KeyDecision::InFlight
        ));
        let late = duration_us(IDEMPOTENCY_RESERVATION_TIMEOUT) + 1;
        assert!(matches!(
            decide_key(&row("processing", None, 0), &h, late, false),
            KeyDecision::TakeOver
        ));
    }
}
