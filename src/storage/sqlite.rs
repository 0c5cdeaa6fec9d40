//! The embedded backend: one SQLite file in the data directory.
//!
//! WAL journal, `synchronous = FULL` (a committed write survives a power
//! cut), foreign keys on. All writes go through a pool of exactly one
//! connection, so writers never race for SQLite's lock inside the process;
//! multi-statement writes run in `BEGIN IMMEDIATE` transactions, which take
//! the write lock up front (and so also serialise with any other process that
//! opens the file). Reads use a separate pool of read-only connections,
//! which WAL lets run beside the writer.

use super::sql::{self, capture_row, job_row, key_row, result_row};
use super::*;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{Row, Sqlite, Transaction};
use std::path::{Path, PathBuf};

/// The migrations, embedded at compile time.
const MIGRATIONS: &[(i64, &str, &str)] = &[
    (
        1,
        "init",
        include_str!("../../migrations/sqlite/0001_init.sql"),
    ),
    (
        2,
        "results",
        include_str!("../../migrations/sqlite/0002_results.sql"),
    ),
];

/// SQLite storage (see the module docs).
#[derive(Debug, Clone)]
pub struct SqliteStorage {
    writer: SqlitePool,
    reader: SqlitePool,
    clock: Arc<dyn Clock>,
    path: PathBuf,
    results_fsync: bool,
}

/// What reserving an idempotency key gave.
enum Reservation {
    Replay(Box<JobRecord>),
    Reserved(String),
}

impl SqliteStorage {
    /// The database file's name inside the data directory.
    pub const FILE_NAME: &'static str = "portloc.sqlite3";

    /// Opens (creating if needed) `data_dir/portloc.sqlite3` with the system
    /// clock and default pools, and applies the migrations.
    pub async fn open(data_dir: impl AsRef<Path>) -> Result<Self> {
        Self::open_with(data_dir, StorageOptions::default()).await
    }

    /// Like [`SqliteStorage::open`], with the given clock and pool settings.
    pub async fn open_with(data_dir: impl AsRef<Path>, options: StorageOptions) -> Result<Self> {
        let dir = data_dir.as_ref();
        tokio::fs::create_dir_all(dir).await?;
        let path = dir.join(Self::FILE_NAME);
        let base = SqliteConnectOptions::new()
            .filename(&path)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(5));
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .acquire_timeout(options.acquire_timeout)
            .test_before_acquire(false)
            .connect_with(
                base.clone()
                    .create_if_missing(true)
                    .journal_mode(SqliteJournalMode::Wal)
                    .synchronous(SqliteSynchronous::Full),
            )
            .await?;
        embedded_migrator(MIGRATIONS).run(&writer).await?;
        let reader = SqlitePoolOptions::new()
            .max_connections(options.max_connections.max(1))
            .acquire_timeout(options.acquire_timeout)
            .test_before_acquire(false)
            .connect_with(base.read_only(true))
            .await?;
        Ok(SqliteStorage {
            writer,
            reader,
            clock: options.clock,
            path,
            results_fsync: options.results_fsync,
        })
    }

    /// The database file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn now_us(&self) -> i64 {
        to_us(self.clock.now())
    }

    async fn begin_write(&self) -> Result<Transaction<'static, Sqlite>> {
        Ok(self.writer.begin_with("BEGIN IMMEDIATE").await?)
    }

    /// Reserves an idempotency key in its own transaction (or finds the job
    /// it was used for).
    async fn reserve_key(&self, idem: &Idempotency, now: i64) -> Result<Reservation> {
        let sha = idem.request_sha256.to_ascii_lowercase();
        let token = new_id("rsv_");
        let mut tx = self.begin_write().await?;
        let found = sqlx::query(sql::GET_KEY)
            .bind(&idem.key)
            .fetch_optional(&mut *tx)
            .await?;
        let Some(found) = found else {
            sqlx::query(sql::INSERT_KEY)
                .bind(&idem.key)
                .bind(&sha)
                .bind(&token)
                .bind(now)
                .execute(&mut *tx)
                .await?;
            tx.commit().await?;
            return Ok(Reservation::Reserved(token));
        };
        let key = key_row(&found)?;
        let job = match (&key.job_id, key.state.as_str()) {
            (Some(job_id), "done") => {
                sqlx::query(sql::GET_JOB)
                    .bind(job_id)
                    .fetch_optional(&mut *tx)
                    .await?
            }
            _ => None,
        };
        match decide_key(&key, &sha, now, job.is_some()) {
            KeyDecision::Replay => {
                tx.commit().await?;
                let row =
                    job.ok_or_else(|| StorageError::Corrupt("a replayed key lost its job".into()))?;
                let job = job_row(&row)?;
                Ok(Reservation::Replay(Box::new(job.into_record()?)))
            }
            KeyDecision::Mismatch => Err(StorageError::IdempotencyMismatch),
            KeyDecision::InFlight => Err(StorageError::IdempotencyInFlight),
            KeyDecision::TakeOver => {
                sqlx::query(sql::TAKE_OVER_KEY)
                    .bind(&idem.key)
                    .bind(&token)
                    .bind(now)
                    .execute(&mut *tx)
                    .await?;
                tx.commit().await?;
                Ok(Reservation::Reserved(token))
            }
        }
    }

    /// Inserts the job, its capture references and (if reserved) marks its
    /// idempotency key done, in one transaction.
    async fn insert_job(
        &self,
        job: &NewJob,
        now: i64,
        reservation: Option<&str>,
    ) -> Result<JobRecord> {
        let mut tx = self.begin_write().await?;
        let depth: i64 = sqlx::query_scalar(sql::ACTIVE_JOBS)
            .fetch_one(&mut *tx)
            .await?;
        let depth = depth.max(0) as u64;
        if depth >= job.max_queue {
            return Err(StorageError::QueueFull {
                depth,
                max: job.max_queue,
            });
        }
        let id = new_id("job_");
        let url = callback_url(&job.request);
        let callback_status = if url.is_some() {
            CallbackStatus::Pending
        } else {
            CallbackStatus::None
        };
        let row = sqlx::query(sql::INSERT_JOB)
            .bind(&id)
            .bind(i64::from(job.max_attempts))
            .bind(now)
            .bind(job.request.to_string())
            .bind(job.idempotency.as_ref().map(|i| i.key.as_str()))
            .bind(url.as_deref())
            .bind(callback_status.as_str())
            .fetch_one(&mut *tx)
            .await?;
        for capture_id in referenced_capture_ids(&job.request) {
            sqlx::query(sql::INSERT_JOB_CAPTURE)
                .bind(&id)
                .bind(&capture_id)
                .execute(&mut *tx)
                .await?;
        }
        if let (Some(token), Some(idem)) = (reservation, &job.idempotency) {
            let done = sqlx::query(sql::FINISH_KEY)
                .bind(&idem.key)
                .bind(token)
                .bind(&id)
                .bind(now)
                .execute(&mut *tx)
                .await?;
            if done.rows_affected() != 1 {
                // The reservation was taken over meanwhile: that request owns the key.
                return Err(StorageError::IdempotencyInFlight);
            }
        }
        let record = job_row(&row)?.into_record()?;
        tx.commit().await?;
        Ok(record)
    }
}

#[async_trait::async_trait]
impl Storage for SqliteStorage {
    fn backend(&self) -> &'static str {
        "sqlite"
    }

    fn clock(&self) -> Arc<dyn Clock> {
        self.clock.clone()
    }

    async fn close(&self) {
        self.reader.close().await;
        self.writer.close().await;
    }

    async fn ping(&self) -> Result<()> {
        sqlx::query(sql::PING).execute(&self.reader).await?;
        Ok(())
    }

    async fn put_capture(&self, capture: NewCapture) -> Result<CaptureMeta> {
        let meta = CaptureMeta {
            id: new_id("cap_"),
            created_at: from_us(self.now_us())?,
            layers: capture.layers,
            samples: capture.samples,
            sha256: sha256_hex(&capture.body),
            size_bytes: capture.body.len() as u64,
        };
        let as_i64 = |what: &str, v: u64| {
            i64::try_from(v)
                .map_err(|_| StorageError::InvalidArgument(format!("{what} is too large")))
        };
        sqlx::query(sql::INSERT_CAPTURE)
            .bind(&meta.id)
            .bind(to_us(meta.created_at))
            .bind(as_i64("layers", meta.layers)?)
            .bind(as_i64("samples", meta.samples)?)
            .bind(&meta.sha256)
            .bind(as_i64("size", meta.size_bytes)?)
            .bind(capture.body)
            .execute(&self.writer)
            .await?;
        Ok(meta)
    }

    async fn replace_capture(
        &self,
        id: &str,
        expected_sha256: &str,
        capture: NewCapture,
    ) -> Result<Option<CaptureMeta>> {
        let as_i64 = |what: &str, v: u64| {
            i64::try_from(v)
                .map_err(|_| StorageError::InvalidArgument(format!("{what} is too large")))
        };
        let sha = sha256_hex(&capture.body);
        let done = sqlx::query(sql::REPLACE_CAPTURE)
            .bind(id)
            .bind(expected_sha256)
            .bind(as_i64("layers", capture.layers)?)
            .bind(as_i64("samples", capture.samples)?)
            .bind(&sha)
            .bind(as_i64("size", capture.body.len() as u64)?)
            .bind(capture.body)
            .execute(&self.writer)
            .await?;
        if done.rows_affected() == 0 {
            return Ok(None);
        }
        self.get_capture_meta(id).await
    }

    async fn get_capture(&self, id: &str) -> Result<Option<Capture>> {
        let Some(row) = sqlx::query(sql::GET_CAPTURE)
            .bind(id)
            .fetch_optional(&self.reader)
            .await?
        else {
            return Ok(None);
        };
        let meta = capture_row(&row)?.into_meta()?;
        let body: Vec<u8> = row.try_get("body")?;
        verified_capture(meta, body).map(Some)
    }

    async fn get_capture_meta(&self, id: &str) -> Result<Option<CaptureMeta>> {
        let row = sqlx::query(sql::GET_CAPTURE_META)
            .bind(id)
            .fetch_optional(&self.reader)
            .await?;
        row.map(|r| capture_row(&r)?.into_meta()).transpose()
    }

    async fn list_captures(&self, cursor: Option<&str>, limit: u32) -> Result<Page<CaptureMeta>> {
        let limit = check_limit(limit)?;
        let cursor = cursor.map(|c| Cursor::decode(c, "cap_")).transpose()?;
        let rows = sqlx::query(sql::LIST_CAPTURES)
            .bind(cursor.as_ref().map(|c| c.created_us))
            .bind(cursor.as_ref().map(|c| c.id.as_str()))
            .bind(limit + 1)
            .fetch_all(&self.reader)
            .await?;
        let items = rows
            .iter()
            .map(|r| capture_row(r)?.into_meta())
            .collect::<Result<Vec<_>>>()?;
        Ok(paginate(items, limit, |m| {
            (to_us(m.created_at), m.id.as_str())
        }))
    }

    async fn delete_capture(&self, id: &str) -> Result<CaptureDeletion> {
        let mut tx = self.begin_write().await?;
        let exists: i64 = sqlx::query_scalar(sql::CAPTURE_EXISTS)
            .bind(id)
            .fetch_one(&mut *tx)
            .await?;
        if exists == 0 {
            return Ok(CaptureDeletion::NotFound);
        }
        let refs: i64 = sqlx::query_scalar(sql::CAPTURE_REFERENCES)
            .bind(id)
            .fetch_one(&mut *tx)
            .await?;
        if refs > 0 {
            return Ok(CaptureDeletion::Referenced);
        }
        sqlx::query(sql::DELETE_CAPTURE)
            .bind(id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(CaptureDeletion::Deleted)
    }

    async fn put_result(&self, result: NewResult) -> Result<ResultMeta> {
        let r = prepare_result(result, self.now_us())?;
        let m = &r.meta;
        let insert = sqlx::query(sql::INSERT_RESULT)
            .bind(&m.id)
            .bind(to_us(m.created_at))
            .bind(&m.source)
            .bind(m.job_id.as_deref())
            .bind(m.position_label.as_deref())
            .bind(m.capture_id.as_deref())
            .bind(&m.outcome)
            .bind(m.confidence)
            .bind(r.engine_us)
            .bind(r.total_us)
            .bind(&r.request)
            .bind(r.scan)
            .bind(&r.response);
        if self.results_fsync {
            insert.execute(&self.writer).await?;
        } else {
            // The single writer connection, held for the three statements:
            // only this commit skips the fsync (see StorageOptions).
            let mut conn = self.writer.acquire().await?;
            sqlx::query("PRAGMA synchronous = NORMAL")
                .execute(&mut *conn)
                .await?;
            let done = insert.execute(&mut *conn).await;
            let restored = sqlx::query("PRAGMA synchronous = FULL")
                .execute(&mut *conn)
                .await;
            if restored.is_err() {
                // never hand the connection back less durable than it came
                conn.close_on_drop();
            }
            done?;
            restored?;
        }
        Ok(r.meta)
    }

    async fn get_result(&self, id: &str) -> Result<Option<StoredResult>> {
        let Some(row) = sqlx::query(sql::GET_RESULT)
            .bind(id)
            .fetch_optional(&self.reader)
            .await?
        else {
            return Ok(None);
        };
        let request: String = row.try_get("request")?;
        let scan: Option<Vec<u8>> = row.try_get("scan")?;
        let response: String = row.try_get("response")?;
        stored_result(result_row(&row)?, &request, scan, &response).map(Some)
    }

    async fn list_results(
        &self,
        cursor: Option<&str>,
        limit: u32,
        since: Option<OffsetDateTime>,
    ) -> Result<Page<ResultMeta>> {
        let limit = check_limit(limit)?;
        let cursor = cursor.map(|c| Cursor::decode(c, "res_")).transpose()?;
        let rows = sqlx::query(sql::LIST_RESULTS)
            .bind(cursor.as_ref().map(|c| c.created_us))
            .bind(cursor.as_ref().map(|c| c.id.as_str()))
            .bind(since.map(to_us))
            .bind(limit + 1)
            .fetch_all(&self.reader)
            .await?;
        let items = rows
            .iter()
            .map(|r| result_row(r)?.into_meta())
            .collect::<Result<Vec<_>>>()?;
        Ok(paginate(items, limit, |m| {
            (to_us(m.created_at), m.id.as_str())
        }))
    }

    async fn enqueue(&self, job: NewJob) -> Result<Enqueued> {
        validate_new_job(&job)?;
        let now = self.now_us();
        let reservation = match &job.idempotency {
            None => None,
            Some(idem) => match self.reserve_key(idem, now).await? {
                Reservation::Replay(job) => {
                    return Ok(Enqueued {
                        job: *job,
                        replayed: true,
                    })
                }
                Reservation::Reserved(token) => Some(token),
            },
        };
        let inserted = self.insert_job(&job, now, reservation.as_deref()).await;
        if let (Err(_), Some(token), Some(idem)) = (&inserted, &reservation, &job.idempotency) {
            // Free the key again, so the client may retry with it; if this
            // fails, the reservation is abandoned and times out.
            if let Err(e) = sqlx::query(sql::DROP_KEY)
                .bind(&idem.key)
                .bind(token)
                .execute(&self.writer)
                .await
            {
                tracing::warn!(error = %e, "could not release an idempotency key reservation");
            }
        }
        inserted.map(|job| Enqueued {
            job,
            replayed: false,
        })
    }

    async fn get_job(&self, id: &str) -> Result<Option<JobRecord>> {
        let row = sqlx::query(sql::GET_JOB)
            .bind(id)
            .fetch_optional(&self.reader)
            .await?;
        row.map(|r| job_row(&r)?.into_record()).transpose()
    }

    async fn list_jobs(
        &self,
        status: Option<JobStatus>,
        cursor: Option<&str>,
        limit: u32,
    ) -> Result<Page<JobRecord>> {
        let limit = check_limit(limit)?;
        let cursor = cursor.map(|c| Cursor::decode(c, "job_")).transpose()?;
        let rows = sqlx::query(sql::LIST_JOBS)
            .bind(status.map(JobStatus::as_str))
            .bind(cursor.as_ref().map(|c| c.created_us))
            .bind(cursor.as_ref().map(|c| c.id.as_str()))
            .bind(limit + 1)
            .fetch_all(&self.reader)
            .await?;
        let items = rows
            .iter()
            .map(|r| job_row(r)?.into_record())
            .collect::<Result<Vec<_>>>()?;
        Ok(paginate(items, limit, |j| {
            (to_us(j.created_at), j.id.as_str())
        }))
    }

    async fn queue_depth(&self) -> Result<QueueDepth> {
        let rows = sqlx::query(sql::QUEUE_DEPTH)
            .fetch_all(&self.reader)
            .await?;
        let mut depth = QueueDepth::default();
        for row in rows {
            let status: String = row.try_get("status")?;
            let n: i64 = row.try_get("n")?;
            match status.as_str() {
                "queued" => depth.queued = n.max(0) as u64,
                "running" => depth.running = n.max(0) as u64,
                _ => {}
            }
        }
        Ok(depth)
    }

    async fn claim(&self, owner: &str, lease: Duration) -> Result<Option<Claimed>> {
        let now = self.now_us();
        // Idle polls only read; the write lock is taken when there is work.
        let any: i64 = sqlx::query_scalar(sql::ANY_CLAIMABLE)
            .bind(now)
            .fetch_one(&self.reader)
            .await?;
        if any == 0 {
            return Ok(None);
        }
        let mut tx = self.begin_write().await?;
        let Some(pick) = sqlx::query(sql::PICK_CLAIMABLE)
            .bind(now)
            .fetch_optional(&mut *tx)
            .await?
        else {
            tx.rollback().await?;
            return Ok(None);
        };
        let id: String = pick.try_get("id")?;
        let prev_status: String = pick.try_get("status")?;
        let prev_attempts: i64 = pick.try_get("attempts")?;
        let max_attempts: i64 = pick.try_get("max_attempts")?;
        let token = new_id("lease_");
        let row = sqlx::query(sql::CLAIM_BY_ID)
            .bind(&id)
            .bind(now)
            .bind(owner)
            .bind(&token)
            .bind(now.saturating_add(duration_us(lease)))
            .fetch_one(&mut *tx)
            .await?;
        let job = job_row(&row)?.into_record()?;
        tx.commit().await?;
        Ok(Some(Claimed {
            job,
            lease_token: token,
            rescued: prev_status == "running",
            exhausted: prev_attempts >= max_attempts,
        }))
    }

    async fn heartbeat(&self, job_id: &str, lease_token: &str, lease: Duration) -> Result<bool> {
        let expires = self.now_us().saturating_add(duration_us(lease));
        let done = sqlx::query(sql::HEARTBEAT)
            .bind(job_id)
            .bind(lease_token)
            .bind(expires)
            .execute(&self.writer)
            .await?;
        Ok(done.rows_affected() == 1)
    }

    async fn complete(
        &self,
        job_id: &str,
        lease_token: &str,
        result: &serde_json::Value,
        status: JobStatus,
    ) -> Result<bool> {
        check_final_status(status)?;
        let done = sqlx::query(sql::COMPLETE)
            .bind(job_id)
            .bind(lease_token)
            .bind(status.as_str())
            .bind(result.to_string())
            .bind(self.now_us())
            .execute(&self.writer)
            .await?;
        Ok(done.rows_affected() == 1)
    }

    async fn fail_attempt(
        &self,
        job_id: &str,
        lease_token: &str,
        error: &serde_json::Value,
        retry_at: Option<OffsetDateTime>,
    ) -> Result<Option<JobStatus>> {
        let row = sqlx::query(sql::FAIL_ATTEMPT)
            .bind(job_id)
            .bind(lease_token)
            .bind(error.to_string())
            .bind(retry_at.map(to_us))
            .bind(self.now_us())
            .fetch_optional(&self.writer)
            .await?;
        row.map(|r| -> Result<JobStatus> { r.try_get::<String, _>("status")?.parse() })
            .transpose()
    }

    async fn release(&self, job_id: &str, lease_token: &str) -> Result<bool> {
        let done = sqlx::query(sql::RELEASE)
            .bind(job_id)
            .bind(lease_token)
            .bind(self.now_us())
            .execute(&self.writer)
            .await?;
        Ok(done.rows_affected() == 1)
    }

    async fn request_cancel(&self, job_id: &str) -> Result<Option<JobRecord>> {
        let row = sqlx::query(sql::REQUEST_CANCEL)
            .bind(job_id)
            .bind(self.now_us())
            .fetch_optional(&self.writer)
            .await?;
        row.map(|r| job_row(&r)?.into_record()).transpose()
    }

    async fn claim_callbacks(&self, limit: u32, lease: Duration) -> Result<Vec<JobRecord>> {
        let limit = check_limit(limit)?;
        let now = self.now_us();
        let mut tx = self.begin_write().await?;
        let ids: Vec<String> = sqlx::query_scalar(sql::DUE_CALLBACKS)
            .bind(now)
            .bind(limit)
            .fetch_all(&mut *tx)
            .await?;
        let mut jobs = Vec::with_capacity(ids.len());
        for id in ids {
            let held = sqlx::query(sql::HOLD_CALLBACK)
                .bind(&id)
                .bind(now.saturating_add(duration_us(lease)))
                .bind(now)
                .fetch_optional(&mut *tx)
                .await?;
            if let Some(row) = held {
                jobs.push(job_row(&row)?.into_record()?);
            }
        }
        tx.commit().await?;
        Ok(jobs)
    }

    async fn record_callback(&self, job_id: &str, outcome: CallbackOutcome) -> Result<bool> {
        let (status, error, next_at) = callback_update(outcome);
        let done = sqlx::query(sql::RECORD_CALLBACK)
            .bind(job_id)
            .bind(status.as_str())
            .bind(error)
            .bind(next_at)
            .execute(&self.writer)
            .await?;
        Ok(done.rows_affected() == 1)
    }

    async fn prune(&self, policy: RetentionPolicy) -> Result<PruneStats> {
        let now = self.now_us();
        let cutoff = |age: Duration| now.saturating_sub(duration_us(age));
        let mut tx = self.begin_write().await?;
        sqlx::query(sql::PRUNE_JOB_CAPTURES)
            .bind(cutoff(policy.finished_jobs))
            .execute(&mut *tx)
            .await?;
        let jobs = sqlx::query(sql::PRUNE_JOBS)
            .bind(cutoff(policy.finished_jobs))
            .execute(&mut *tx)
            .await?;
        let captures = sqlx::query(sql::PRUNE_CAPTURES)
            .bind(cutoff(policy.captures))
            .execute(&mut *tx)
            .await?;
        let keys = sqlx::query(sql::PRUNE_KEYS)
            .bind(cutoff(idempotency_retention(policy.idempotency_keys)))
            .execute(&mut *tx)
            .await?;
        let results = sqlx::query(sql::PRUNE_RESULTS)
            .bind(cutoff(policy.results))
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(PruneStats {
            jobs: jobs.rows_affected(),
            captures: captures.rows_affected(),
            idempotency_keys: keys.rows_affected(),
            results: results.rows_affected(),
        })
    }
}
