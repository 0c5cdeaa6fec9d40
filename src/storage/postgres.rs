//! The PostgreSQL backend, for several replicas sharing one queue.
//!
//! Claims take the oldest eligible job with `FOR UPDATE SKIP LOCKED` in one
//! statement, so concurrent claimers never wait for nor get the same job.
//! The few writes that must see a consistent picture of the queue (enqueue's
//! depth bound, deleting or pruning captures that jobs may refer to) take a
//! transaction-scoped advisory lock, keyed by the current schema, so they run
//! one at a time across replicas.

use super::sql::{
    self, capture_row, claim_set, claimable, job_columns, job_row, key_row, result_row,
};
use super::*;
use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions};
use sqlx::{Postgres, Row, Transaction};

/// The migrations, embedded at compile time.
const MIGRATIONS: &[(i64, &str, &str)] = &[
    (
        1,
        "init",
        include_str!("../../migrations/postgres/0001_init.sql"),
    ),
    (
        2,
        "results",
        include_str!("../../migrations/postgres/0002_results.sql"),
    ),
];

/// Serialises enqueue, capture deletion and pruning (per schema).
const QUEUE_LOCK: &str =
    "SELECT pg_advisory_xact_lock(hashtext(current_schema() || ':portloc-queue'))";

/// Takes and leases the oldest eligible job at `$1`; `$2`..`$5` as in `claim_set!`.
const CLAIM: &str = concat!(
    "WITH c AS (SELECT id AS cid, status AS prev_status, attempts AS prev_attempts, max_attempts AS prev_max \
     FROM jobs WHERE ",
    claimable!(),
    " ORDER BY created_at_us, id LIMIT 1 FOR UPDATE SKIP LOCKED) \
     UPDATE jobs SET ",
    claim_set!(),
    " FROM c WHERE jobs.id = c.cid RETURNING ",
    job_columns!(),
    ", c.prev_status, c.prev_attempts, c.prev_max"
);

/// Holds up to `$2` due callbacks at `$1` until `$3`.
const CLAIM_CALLBACKS: &str = concat!(
    "WITH c AS (SELECT id AS cid FROM jobs WHERE callback_status = 'pending' AND callback_next_at_us <= $1 \
     ORDER BY callback_next_at_us, id LIMIT $2 FOR UPDATE SKIP LOCKED) \
     UPDATE jobs SET callback_next_at_us = $3 FROM c WHERE jobs.id = c.cid RETURNING ",
    job_columns!()
);

const GET_KEY_FOR_UPDATE: &str =
    "SELECT request_sha256, state, job_id, updated_at_us FROM idempotency_keys WHERE key = $1 FOR UPDATE";

/// PostgreSQL storage (see the module docs).
#[derive(Debug, Clone)]
pub struct PgStorage {
    pool: PgPool,
    clock: Arc<dyn Clock>,
    results_fsync: bool,
}

enum Reservation {
    Replay(Box<JobRecord>),
    Reserved(String),
}

impl PgStorage {
    /// Connects to `url` (e.g. `postgres://user@host:5432/db`) with the
    /// system clock and default pool, and applies the migrations.
    pub async fn connect(url: &str) -> Result<Self> {
        let options: PgConnectOptions = url.parse()?;
        Self::connect_with(options, StorageOptions::default()).await
    }

    /// Connects with explicit connect options (e.g. a `search_path`) and
    /// storage options, and applies the migrations.
    pub async fn connect_with(connect: PgConnectOptions, options: StorageOptions) -> Result<Self> {
        let pool = PgPoolOptions::new()
            .max_connections(options.max_connections.max(1))
            .acquire_timeout(options.acquire_timeout)
            .connect_with(connect)
            .await?;
        // The migrator takes an advisory lock itself, so replicas starting
        // together apply each migration once.
        embedded_migrator(MIGRATIONS).run(&pool).await?;
        Ok(PgStorage {
            pool,
            clock: options.clock,
            results_fsync: options.results_fsync,
        })
    }

    fn now_us(&self) -> i64 {
        to_us(self.clock.now())
    }

    async fn begin_locked(&self) -> Result<Transaction<'static, Postgres>> {
        let mut tx = self.pool.begin().await?;
        sqlx::query(QUEUE_LOCK).execute(&mut *tx).await?;
        Ok(tx)
    }

    async fn reserve_key(&self, idem: &Idempotency, now: i64) -> Result<Reservation> {
        let sha = idem.request_sha256.to_ascii_lowercase();
        let token = new_id("rsv_");
        // Two rounds at most: a first request that loses the race to insert
        // a new key finds the winner's row on the second.
        for _ in 0..2 {
            let mut tx = self.pool.begin().await?;
            let found = sqlx::query(GET_KEY_FOR_UPDATE)
                .bind(&idem.key)
                .fetch_optional(&mut *tx)
                .await?;
            let Some(found) = found else {
                let inserted = sqlx::query(sql::INSERT_KEY)
                    .bind(&idem.key)
                    .bind(&sha)
                    .bind(&token)
                    .bind(now)
                    .execute(&mut *tx)
                    .await?;
                tx.commit().await?;
                if inserted.rows_affected() == 1 {
                    return Ok(Reservation::Reserved(token));
                }
                continue;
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
            return match decide_key(&key, &sha, now, job.is_some()) {
                KeyDecision::Replay => {
                    tx.commit().await?;
                    let row = job.ok_or_else(|| {
                        StorageError::Corrupt("a replayed key lost its job".into())
                    })?;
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
            };
        }
        Err(StorageError::IdempotencyInFlight)
    }

    async fn insert_job(
        &self,
        job: &NewJob,
        now: i64,
        reservation: Option<&str>,
    ) -> Result<JobRecord> {
        let mut tx = self.begin_locked().await?;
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
                return Err(StorageError::IdempotencyInFlight);
            }
        }
        let record = job_row(&row)?.into_record()?;
        tx.commit().await?;
        Ok(record)
    }
}

#[async_trait::async_trait]
impl Storage for PgStorage {
    fn backend(&self) -> &'static str {
        "postgres"
    }

    fn clock(&self) -> Arc<dyn Clock> {
        self.clock.clone()
    }

    async fn close(&self) {
        self.pool.close().await;
    }

    async fn ping(&self) -> Result<()> {
        sqlx::query(sql::PING).execute(&self.pool).await?;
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
            .execute(&self.pool)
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
            .execute(&self.pool)
            .await?;
        if done.rows_affected() == 0 {
            return Ok(None);
        }
        self.get_capture_meta(id).await
    }

    async fn get_capture(&self, id: &str) -> Result<Option<Capture>> {
        let Some(row) = sqlx::query(sql::GET_CAPTURE)
            .bind(id)
            .fetch_optional(&self.pool)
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
            .fetch_optional(&self.pool)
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
            .fetch_all(&self.pool)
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
        let mut tx = self.begin_locked().await?;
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
            insert.execute(&self.pool).await?;
        } else {
            // Only this transaction skips waiting for the WAL flush (see StorageOptions).
            let mut tx = self.pool.begin().await?;
            sqlx::query("SET LOCAL synchronous_commit = off")
                .execute(&mut *tx)
                .await?;
            insert.execute(&mut *tx).await?;
            tx.commit().await?;
        }
        Ok(r.meta)
    }

    async fn get_result(&self, id: &str) -> Result<Option<StoredResult>> {
        let Some(row) = sqlx::query(sql::GET_RESULT)
            .bind(id)
            .fetch_optional(&self.pool)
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
            .fetch_all(&self.pool)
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
            if let Err(e) = sqlx::query(sql::DROP_KEY)
                .bind(&idem.key)
                .bind(token)
                .execute(&self.pool)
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
            .fetch_optional(&self.pool)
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
            .fetch_all(&self.pool)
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
        let rows = sqlx::query(sql::QUEUE_DEPTH).fetch_all(&self.pool).await?;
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
        let token = new_id("lease_");
        let row = sqlx::query(CLAIM)
            .bind(now)
            .bind(now)
            .bind(owner)
            .bind(&token)
            .bind(now.saturating_add(duration_us(lease)))
            .fetch_optional(&self.pool)
            .await?;
        let Some(row) = row else { return Ok(None) };
        let prev_status: String = row.try_get("prev_status")?;
        let prev_attempts: i64 = row.try_get("prev_attempts")?;
        let prev_max: i64 = row.try_get("prev_max")?;
        Ok(Some(Claimed {
            job: job_row(&row)?.into_record()?,
            lease_token: token,
            rescued: prev_status == "running",
            exhausted: prev_attempts >= prev_max,
        }))
    }

    async fn heartbeat(&self, job_id: &str, lease_token: &str, lease: Duration) -> Result<bool> {
        let expires = self.now_us().saturating_add(duration_us(lease));
        let done = sqlx::query(sql::HEARTBEAT)
            .bind(job_id)
            .bind(lease_token)
            .bind(expires)
            .execute(&self.pool)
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
            .execute(&self.pool)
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
            .fetch_optional(&self.pool)
            .await?;
        row.map(|r| -> Result<JobStatus> { r.try_get::<String, _>("status")?.parse() })
            .transpose()
    }

    async fn release(&self, job_id: &str, lease_token: &str) -> Result<bool> {
        let done = sqlx::query(sql::RELEASE)
            .bind(job_id)
            .bind(lease_token)
            .bind(self.now_us())
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected() == 1)
    }

    async fn request_cancel(&self, job_id: &str) -> Result<Option<JobRecord>> {
        let row = sqlx::query(sql::REQUEST_CANCEL)
            .bind(job_id)
            .bind(self.now_us())
            .fetch_optional(&self.pool)
            .await?;
        row.map(|r| job_row(&r)?.into_record()).transpose()
    }

    async fn claim_callbacks(&self, limit: u32, lease: Duration) -> Result<Vec<JobRecord>> {
        let limit = check_limit(limit)?;
        let now = self.now_us();
        let rows = sqlx::query(CLAIM_CALLBACKS)
            .bind(now)
            .bind(limit)
            .bind(now.saturating_add(duration_us(lease)))
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(|r| job_row(r)?.into_record()).collect()
    }

    async fn record_callback(&self, job_id: &str, outcome: CallbackOutcome) -> Result<bool> {
        let (status, error, next_at) = callback_update(outcome);
        let done = sqlx::query(sql::RECORD_CALLBACK)
            .bind(job_id)
            .bind(status.as_str())
            .bind(error)
            .bind(next_at)
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected() == 1)
    }

    async fn prune(&self, policy: RetentionPolicy) -> Result<PruneStats> {
        let now = self.now_us();
        let cutoff = |age: Duration| now.saturating_sub(duration_us(age));
        let mut tx = self.begin_locked().await?;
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
