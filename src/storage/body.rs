//! The one body of [`Storage`](super::Storage) that both backends run.
//!
//! [`storage_body!`] expands to the whole trait implementation (and the
//! enqueue helpers) for a backend type, over the SQL of [`super::sql`] and
//! the row readers of [`super::rows`]. It is a macro rather than a generic
//! over `sqlx::Database` because sqlx's executor and codec bounds would have
//! to be repeated on every function; the expansion is the same text either
//! way, written once here.
//!
//! A backend provides the dialect seam as inherent items:
//! - the fields `writer` and `reader`: the pools writes and reads go to
//!   (SQLite: one writer connection and read-only readers; PostgreSQL: one
//!   pool, twice), `clock` and `results_fsync`;
//! - `BACKEND` (its name) and `GET_KEY` (PostgreSQL reads the key `FOR UPDATE`);
//! - `RELAXED_INSERTS`: a result's INSERT and a job position's, each as one
//!   statement that commits without waiting for the disk and leaves the
//!   connection as it was (SQLite: `synchronous` set and restored around it
//!   in one query string; PostgreSQL: `synchronous_commit` set for that
//!   statement's transaction), and `RESTORE_COMMIT`, what restores the
//!   connection when such a statement fails part-way (SQLite only);
//! - `BEGIN_WRITE`: how a transaction that may write begins (SQLite takes
//!   the write lock up front with `BEGIN IMMEDIATE`);
//! - `SERIALISE`: what makes a transaction run one at a time with every
//!   other such one, across processes (enqueue's depth bound, capture
//!   deletion, pruning): nothing more on SQLite, whose write lock does it;
//!   PostgreSQL's advisory lock;
//! - `wrote_result(bytes)`: told after each result written (SQLite
//!   checkpoints its WAL off the request path; nothing on PostgreSQL), and
//!   `close_checkpoints()`, which closes what those use;
//! - `claim_job()` and `hold_callbacks()`: taking work (`FOR UPDATE SKIP
//!   LOCKED` on PostgreSQL, one `BEGIN IMMEDIATE` transaction on SQLite).

/// Closes a pooled connection on drop unless [`CloseUnlessDone::done`] was
/// called: a relaxed write whose future is dropped half-way (a cut-off task)
/// may leave its connection relaxed, and such a connection is closed, never
/// handed back (the pool opens a fresh, durable one).
pub(crate) struct CloseUnlessDone<'a, DB: sqlx::Database> {
    conn: &'a mut sqlx::pool::PoolConnection<DB>,
    done: bool,
}

impl<'a, DB: sqlx::Database> CloseUnlessDone<'a, DB> {
    pub(crate) fn new(conn: &'a mut sqlx::pool::PoolConnection<DB>) -> Self {
        CloseUnlessDone { conn, done: false }
    }

    pub(crate) fn conn(&mut self) -> &mut DB::Connection {
        &mut *self.conn
    }

    pub(crate) fn done(mut self) {
        self.done = true;
    }
}

impl<DB: sqlx::Database> Drop for CloseUnlessDone<'_, DB> {
    fn drop(&mut self) {
        if !self.done {
            self.conn.close_on_drop();
        }
    }
}

/// What reserving an idempotency key gave.
pub(crate) enum Reservation {
    Replay(Box<super::JobRecord>),
    Reserved(String),
}

/// `v` as a stored BIGINT.
pub(crate) fn to_i64(what: &str, v: u64) -> super::Result<i64> {
    i64::try_from(v)
        .map_err(|_| super::StorageError::InvalidArgument(format!("{what} is too large")))
}

/// A statement with its parameters bound in order: `bound!(sql::X, a, b)`.
/// `bound!(statement; c, d)` binds more to a statement.
macro_rules! bound {
    ($statement:expr; $($arg:expr),* $(,)?) => {
        $statement$(.bind($arg))*
    };
    ($sql:expr $(, $arg:expr)* $(,)?) => {
        sqlx::query($sql)$(.bind($arg))*
    };
}
pub(crate) use bound;

macro_rules! storage_body {
    ($T:ty, $Row:ty, $Db:ty) => {
        use $crate::storage::body::{bound, to_i64, CloseUnlessDone, Reservation};
        use $crate::storage::rows::{self, Columns, SqlType, Stored};

        /// A statement of this backend, with its parameters.
        type Statement = sqlx::query::Query<'static, $Db, <$Db as sqlx::Database>::Arguments>;

        impl Columns for $Row {
            fn column(&self, name: &str, ty: SqlType) -> Result<Option<Stored>> {
                use sqlx::Row as _;
                Ok(match ty {
                    SqlType::Int => self.try_get::<Option<i64>, _>(name)?.map(Stored::Int),
                    SqlType::Real => self.try_get::<Option<f64>, _>(name)?.map(Stored::Real),
                    SqlType::Text => self.try_get::<Option<String>, _>(name)?.map(Stored::Text),
                    SqlType::Blob => self.try_get::<Option<Vec<u8>>, _>(name)?.map(Stored::Blob),
                    SqlType::Bool => self.try_get::<Option<bool>, _>(name)?.map(Stored::Bool),
                })
            }
        }

        impl $T {
            fn now_us(&self) -> i64 {
                to_us(self.clock.now())
            }

            /// A transaction that may write (`BEGIN_WRITE`).
            async fn begin_write(&self) -> Result<sqlx::Transaction<'static, $Db>> {
                Ok(self.writer.begin_with(Self::BEGIN_WRITE).await?)
            }

            /// A transaction that runs one at a time with every other such one,
            /// across processes (`BEGIN_WRITE`, then `SERIALISE` if any).
            async fn begin_serialised(&self) -> Result<sqlx::Transaction<'static, $Db>> {
                let mut tx = self.begin_write().await?;
                if let Some(lock) = Self::SERIALISE {
                    sqlx::query(lock).execute(&mut *tx).await?;
                }
                Ok(tx)
            }

            /// The row `statement` gives on `pool` (the readers, or the
            /// writer for a write's `RETURNING` or a read that must see the
            /// writer's last commit), if any, as `map` reads it.
            async fn one<R>(
                pool: &sqlx::Pool<$Db>,
                statement: Statement,
                map: fn(&dyn Columns) -> Result<R>,
            ) -> Result<Option<R>> {
                let row = statement.fetch_optional(pool).await?;
                row.as_ref().map(|r| map(r)).transpose()
            }

            /// Every row `statement` reads, as `map` reads it.
            async fn all<R>(
                &self,
                statement: Statement,
                map: fn(&dyn Columns) -> Result<R>,
            ) -> Result<Vec<R>> {
                let rows = statement.fetch_all(&self.reader).await?;
                rows.iter().map(|r| map(r)).collect()
            }

            /// Runs `statement` on the writer; the rows it changed.
            async fn write(&self, statement: Statement) -> Result<u64> {
                Ok(statement.execute(&self.writer).await?.rows_affected())
            }

            /// Runs a result's INSERT (`RECORD_POSITION` when a job's lease
            /// token is given, else `INSERT_RESULT`); rows written. Unless
            /// results wait for the disk, it is sent in the backend's relaxed
            /// form (`RELAXED_INSERTS`): one statement, one trip, that skips
            /// waiting for the disk for this commit only and leaves the writer
            /// as durable as it came (see StorageOptions). A relaxed form that
            /// fails part-way is followed by `RESTORE_COMMIT`; a connection it
            /// cannot restore, or whose write is cut off (its future dropped),
            /// is closed, never handed back less durable.
            async fn write_result(&self, r: &ResultInsert, lease_token: Option<&str>) -> Result<u64> {
                let [insert, record] = if self.results_fsync {
                    [sql::INSERT_RESULT, sql::RECORD_POSITION]
                } else {
                    Self::RELAXED_INSERTS
                };
                let statement = match lease_token {
                    Some(token) => Self::bind_result(record, r).bind(token),
                    None => Self::bind_result(insert, r),
                };
                let mut conn = self.writer.acquire().await?;
                let mut guard = CloseUnlessDone::<$Db>::new(&mut conn);
                let done = statement.execute(guard.conn()).await;
                guard.done();
                if done.is_ok() {
                    self.wrote_result(r.scan.as_ref().map_or(0, Vec::len) + r.response.len());
                }
                if let (Err(_), Some(restore), false) = (&done, Self::RESTORE_COMMIT, self.results_fsync) {
                    if sqlx::query(restore).execute(&mut *conn).await.is_err() {
                        conn.close_on_drop();
                    }
                }
                Ok(done?.rows_affected())
            }

            /// `statement` (`INSERT_RESULT` or `RECORD_POSITION`) with a result's columns bound.
            fn bind_result(statement: &'static str, r: &ResultInsert) -> Statement {
                let m = &r.meta;
                bound!(
                    statement,
                    &m.id,
                    to_us(m.created_at),
                    &m.source,
                    m.job_id.as_deref(),
                    m.position_label.as_deref(),
                    m.capture_id.as_deref(),
                    &m.outcome,
                    m.confidence,
                    r.engine_us,
                    r.total_us,
                    &r.request,
                    r.scan.as_deref(),
                    r.response.as_slice(),
                    m.position_index.map(i64::from),
                )
            }

            /// A `PlcNumberTaken` for a unique violation on `plc_number`
            /// (a concurrent `put_bay` that won the race).
            async fn plc_conflict(&self, e: sqlx::Error, bay: &NewBay) -> StorageError {
                let unique = e.as_database_error().is_some_and(|d| d.is_unique_violation());
                match (unique, bay.plc_number) {
                    (true, Some(n)) => {
                        let owner: Option<String> = sqlx::query_scalar(sql::PLC_NUMBER_OWNER)
                            .bind(i64::from(n))
                            .bind(&bay.id)
                            .fetch_optional(&self.reader)
                            .await
                            .ok()
                            .flatten();
                        StorageError::PlcNumberTaken {
                            plc_number: n,
                            bay_id: owner.unwrap_or_default(),
                        }
                    }
                    _ => e.into(),
                }
            }

            /// Reserves an idempotency key in its own transaction (or finds
            /// the job it was used for). Two rounds at most: a first request
            /// that loses the race to insert a new key finds the winner's
            /// row on the second.
            async fn reserve_key(&self, idem: &Idempotency, now: i64) -> Result<Reservation> {
                let sha = idem.request_sha256.to_ascii_lowercase();
                let token = new_id("rsv_");
                for _ in 0..2 {
                    let mut tx = self.begin_write().await?;
                    let found = bound!(Self::GET_KEY, &idem.key)
                        .fetch_optional(&mut *tx)
                        .await?;
                    let Some(found) = found else {
                        let inserted = bound!(sql::INSERT_KEY, &idem.key, &sha, &token, now)
                            .execute(&mut *tx)
                            .await?;
                        tx.commit().await?;
                        if inserted.rows_affected() == 1 {
                            return Ok(Reservation::Reserved(token));
                        }
                        continue;
                    };
                    let key = rows::key(&found)?;
                    let job = match (&key.job_id, key.state.as_str()) {
                        (Some(job_id), "done") => {
                            bound!(sql::GET_JOB, job_id).fetch_optional(&mut *tx).await?
                        }
                        _ => None,
                    };
                    return match decide_key(&key, &sha, now, job.is_some()) {
                        KeyDecision::Replay => {
                            tx.commit().await?;
                            let row = job.ok_or_else(|| {
                                StorageError::Corrupt("a replayed key lost its job".into())
                            })?;
                            Ok(Reservation::Replay(Box::new(rows::job(&row)?)))
                        }
                        KeyDecision::Mismatch => Err(StorageError::IdempotencyMismatch),
                        KeyDecision::InFlight => Err(StorageError::IdempotencyInFlight),
                        KeyDecision::TakeOver => {
                            bound!(sql::TAKE_OVER_KEY, &idem.key, &token, now)
                                .execute(&mut *tx)
                                .await?;
                            tx.commit().await?;
                            Ok(Reservation::Reserved(token))
                        }
                    };
                }
                Err(StorageError::IdempotencyInFlight)
            }

            /// Inserts the job, its capture references and (if reserved)
            /// marks its idempotency key done, in one serialised transaction.
            async fn insert_job(
                &self,
                job: &NewJob,
                now: i64,
                reservation: Option<&str>,
            ) -> Result<JobRecord> {
                let mut tx = self.begin_serialised().await?;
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
                let callback_status = match url {
                    Some(_) => CallbackStatus::Pending,
                    None => CallbackStatus::None,
                };
                // first, so that the job's row reads back with its bay
                if let Some(bay) = calibration_bay(&job.request) {
                    bound!(sql::INSERT_BAY_CALIBRATION, &id, bay, now)
                        .execute(&mut *tx)
                        .await?;
                }
                let row = bound!(
                    sql::INSERT_JOB,
                    &id,
                    i64::from(job.max_attempts),
                    now,
                    job.request.to_string(),
                    job.idempotency.as_ref().map(|i| i.key.as_str()),
                    url.as_deref(),
                    callback_status.as_str(),
                    JobKind::of_request(&job.request).as_str(),
                )
                .fetch_one(&mut *tx)
                .await?;
                for capture_id in referenced_capture_ids(&job.request) {
                    bound!(sql::INSERT_JOB_CAPTURE, &id, &capture_id)
                        .execute(&mut *tx)
                        .await?;
                }
                if let (Some(token), Some(idem)) = (reservation, &job.idempotency) {
                    let done = bound!(sql::FINISH_KEY, &idem.key, token, &id, now)
                        .execute(&mut *tx)
                        .await?;
                    if done.rows_affected() != 1 {
                        // The reservation was taken over meanwhile: that request owns the key.
                        return Err(StorageError::IdempotencyInFlight);
                    }
                }
                let record = rows::job(&row)?;
                tx.commit().await?;
                Ok(record)
            }

            /// `statement` (`INSERT_CAPTURE` or `REPLACE_CAPTURE`, its first two
            /// parameters bound) with a capture's `$3` layers, `$4` samples,
            /// `$5` sha256, `$6` size and `$7` body.
            fn bind_capture(
                statement: Statement,
                m: &CaptureMeta,
                body: Vec<u8>,
            ) -> Result<Statement> {
                let layers = to_i64("layers", m.layers)?;
                let samples = to_i64("samples", m.samples)?;
                let size = to_i64("size", m.size_bytes)?;
                Ok(bound!(statement; layers, samples, &m.sha256, size, body))
            }

            /// A capture to write: its metadata and its body.
            fn new_capture(&self, capture: NewCapture) -> Result<(CaptureMeta, Vec<u8>)> {
                let (layers, samples) = (capture.scan.layers(), capture.scan.samples());
                let body = capture.scan.into_bytes();
                let meta = CaptureMeta {
                    id: new_id("cap_"),
                    created_at: from_us(self.now_us())?,
                    layers,
                    samples,
                    sha256: sha256_hex(&body),
                    size_bytes: body.len() as u64,
                    bay_id: capture.bay_id,
                };
                Ok((meta, body))
            }
        }

        #[async_trait::async_trait]
        impl Storage for $T {
            fn backend(&self) -> &'static str {
                Self::BACKEND
            }

            fn clock(&self) -> Arc<dyn Clock> {
                self.clock.clone()
            }

            async fn close(&self) {
                self.reader.close().await;
                self.close_checkpoints().await;
                // the writer last: SQLite's last connection checkpoints the
                // WAL into the database and removes it
                self.writer.close().await;
            }

            async fn ping(&self) -> Result<()> {
                sqlx::query(sql::PING).execute(&self.reader).await?;
                Ok(())
            }

            async fn put_capture(&self, capture: NewCapture) -> Result<CaptureMeta> {
                let (m, body) = self.new_capture(capture)?;
                let first = bound!(sql::INSERT_CAPTURE, &m.id, to_us(m.created_at));
                let insert = Self::bind_capture(first, &m, body)?.bind(m.bay_id.as_deref());
                self.write(insert).await?;
                Ok(m)
            }

            async fn replace_capture(
                &self,
                id: &str,
                expected_sha256: &str,
                capture: NewCapture,
            ) -> Result<Option<CaptureMeta>> {
                let (m, body) = self.new_capture(capture)?;
                let first = bound!(sql::REPLACE_CAPTURE, id, expected_sha256);
                if self.write(Self::bind_capture(first, &m, body)?).await? == 0 {
                    return Ok(None);
                }
                self.get_capture_meta(id).await
            }

            async fn get_capture(&self, id: &str) -> Result<Option<Capture>> {
                Self::one(&self.reader, bound!(sql::GET_CAPTURE, id), rows::capture).await
            }

            async fn newest_bay_capture(&self, bay_id: &str) -> Result<Option<Capture>> {
                let newest = bound!(sql::NEWEST_BAY_CAPTURE, bay_id);
                Self::one(&self.reader, newest, rows::capture).await
            }

            async fn get_capture_meta(&self, id: &str) -> Result<Option<CaptureMeta>> {
                let get = bound!(sql::GET_CAPTURE_META, id);
                Self::one(&self.reader, get, rows::capture_meta).await
            }

            async fn list_captures(
                &self,
                page: PageRequest<'_>,
                bay: Option<&str>,
            ) -> Result<Page<CaptureMeta>> {
                let (limit, after_us, after_id) = page.bounds("cap_")?;
                let list = bound!(sql::LIST_CAPTURES, after_us, after_id, limit + 1, bay);
                let items = self.all(list, rows::capture_meta).await?;
                Ok(paginate(items, limit, |m| (to_us(m.created_at), m.id.as_str())))
            }

            async fn delete_capture(&self, id: &str) -> Result<CaptureDeletion> {
                let mut tx = self.begin_serialised().await?;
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
                bound!(sql::DELETE_CAPTURE, id).execute(&mut *tx).await?;
                tx.commit().await?;
                Ok(CaptureDeletion::Deleted)
            }

            async fn put_result(&self, result: NewResult) -> Result<ResultMeta> {
                if result.source == "job" {
                    return Err(StorageError::InvalidArgument(
                        "a job's position is recorded with record_position".into(),
                    ));
                }
                let r = prepare_result(result, self.now_us())?;
                self.write_result(&r, None).await?;
                Ok(r.meta)
            }

            async fn record_position(
                &self,
                lease_token: &str,
                result: NewResult,
            ) -> Result<PositionRecord> {
                if result.source != "job" {
                    return Err(StorageError::InvalidArgument(
                        "record_position records a job's position".into(),
                    ));
                }
                let r = prepare_result(result, self.now_us())?;
                if self.write_result(&r, Some(lease_token)).await? == 1 {
                    return Ok(PositionRecord::Recorded(r.meta));
                }
                // read on the writer: the record that won is committed there
                let job_id = r.meta.job_id.as_deref().unwrap_or_default();
                let index = r.meta.position_index.map(i64::from);
                let get = bound!(sql::GET_POSITION, job_id, index);
                let earlier = Self::one(&self.writer, get, rows::position).await?;
                Ok(earlier.map_or(PositionRecord::LeaseLost, PositionRecord::AlreadyRecorded))
            }

            async fn recorded_positions(&self, job_id: &str) -> Result<Vec<RecordedPosition>> {
                self.all(bound!(sql::RECORDED_POSITIONS, job_id), rows::position).await
            }

            async fn get_result(&self, id: &str) -> Result<Option<StoredResult>> {
                Self::one(&self.reader, bound!(sql::GET_RESULT, id), rows::result).await
            }

            async fn list_results(
                &self,
                page: PageRequest<'_>,
                since: Option<OffsetDateTime>,
            ) -> Result<Page<ResultMeta>> {
                let (limit, after_us, after_id) = page.bounds("res_")?;
                let since = since.map(to_us);
                let list = bound!(sql::LIST_RESULTS, after_us, after_id, since, limit + 1);
                let items = self.all(list, rows::result_meta).await?;
                Ok(paginate(items, limit, |m| (to_us(m.created_at), m.id.as_str())))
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
                if let (Err(_), Some(token), Some(idem)) =
                    (&inserted, &reservation, &job.idempotency)
                {
                    // Free the key again, so the client may retry with it; if
                    // this fails, the reservation is abandoned and times out.
                    if let Err(e) = self.write(bound!(sql::DROP_KEY, &idem.key, token)).await {
                        tracing::warn!(
                            error = %e,
                            "could not release an idempotency key reservation"
                        );
                    }
                }
                inserted.map(|job| Enqueued {
                    job,
                    replayed: false,
                })
            }

            async fn get_job(&self, id: &str) -> Result<Option<JobRecord>> {
                Self::one(&self.reader, bound!(sql::GET_JOB, id), rows::job).await
            }

            async fn list_jobs(
                &self,
                filter: JobFilter,
                page: PageRequest<'_>,
            ) -> Result<Page<JobRecord>> {
                let (limit, after_us, after_id) = page.bounds("job_")?;
                let status = filter.status.map(JobStatus::as_str);
                let kind = filter.kind.map(JobKind::as_str);
                let list = bound!(sql::LIST_JOBS, status, after_us, after_id, limit + 1, kind);
                let items = self.all(list, rows::job).await?;
                Ok(paginate(items, limit, |j| (to_us(j.created_at), j.id.as_str())))
            }

            async fn queue_depth(&self) -> Result<QueueDepth> {
                let counts = self.all(bound!(sql::QUEUE_DEPTH), rows::status_count).await?;
                Ok(QueueDepth::from_counts(counts))
            }

            async fn claim(&self, owner: &str, lease: Duration) -> Result<Option<Claimed>> {
                let now = self.now_us();
                let grant = LeaseGrant {
                    now,
                    owner,
                    token: &new_id("lease_"),
                    expires: now.saturating_add(duration_us(lease)),
                };
                self.claim_job(&grant).await
            }

            async fn heartbeat(&self, lease: Lease<'_>, duration: Duration) -> Result<bool> {
                let expires = self.now_us().saturating_add(duration_us(duration));
                let update = bound!(sql::HEARTBEAT, lease.job_id, lease.token, expires);
                Ok(self.write(update).await? == 1)
            }

            async fn complete(
                &self,
                lease: Lease<'_>,
                result: &Value,
                status: JobStatus,
            ) -> Result<bool> {
                check_final_status(status)?;
                let (status, result, now) = (status.as_str(), result.to_string(), self.now_us());
                let update = bound!(sql::COMPLETE, lease.job_id, lease.token, status, result, now);
                Ok(self.write(update).await? == 1)
            }

            async fn fail_attempt(
                &self,
                lease: Lease<'_>,
                error: &Value,
                retry_at: Option<OffsetDateTime>,
            ) -> Result<Option<JobStatus>> {
                let (error, retry_at) = (error.to_string(), retry_at.map(to_us));
                let (job_id, token, now) = (lease.job_id, lease.token, self.now_us());
                let update = bound!(sql::FAIL_ATTEMPT, job_id, token, error, retry_at, now);
                Self::one(&self.writer, update, |r| rows::get(r, "status")).await
            }

            async fn release(&self, lease: Lease<'_>) -> Result<bool> {
                let update = bound!(sql::RELEASE, lease.job_id, lease.token, self.now_us());
                Ok(self.write(update).await? == 1)
            }

            async fn request_cancel(&self, job_id: &str) -> Result<Option<JobRecord>> {
                let update = bound!(sql::REQUEST_CANCEL, job_id, self.now_us());
                Self::one(&self.writer, update, rows::job).await
            }

            async fn claim_callbacks(&self, limit: u32, lease: Duration) -> Result<Vec<JobRecord>> {
                let limit = check_limit(limit)?;
                let now = self.now_us();
                self.hold_callbacks(now, limit, now.saturating_add(duration_us(lease)))
                    .await
            }

            async fn record_callback(
                &self,
                job_id: &str,
                outcome: CallbackOutcome,
            ) -> Result<bool> {
                let (status, error, next_at) = callback_update(outcome);
                let update = bound!(sql::RECORD_CALLBACK, job_id, status.as_str(), error, next_at);
                Ok(self.write(update).await? == 1)
            }

            async fn put_bay(&self, bay: NewBay) -> Result<BayPut> {
                let now = self.now_us();
                let settings = bay.settings.to_string();
                let plc = bay.plc_number.map(i64::from);
                let mut tx = self.begin_write().await?;
                if let Some(n) = bay.plc_number {
                    let owner: Option<String> = sqlx::query_scalar(sql::PLC_NUMBER_OWNER)
                        .bind(i64::from(n))
                        .bind(&bay.id)
                        .fetch_optional(&mut *tx)
                        .await?;
                    if let Some(bay_id) = owner {
                        return Err(StorageError::PlcNumberTaken { plc_number: n, bay_id });
                    }
                }
                let old = bound!(sql::GET_BAY, &bay.id).fetch_optional(&mut *tx).await?;
                let old = old.as_ref().map(|r| rows::bay(r)).transpose()?;
                let write = match &old {
                    None => bound!(sql::INSERT_BAY, &bay.id, now, plc, &settings),
                    Some(old) => {
                        let sensor = (old.settings.get("sensor"), bay.settings.get("sensor"));
                        let revision = to_i64("revision", old.revision)?;
                        let changed = sensor.0 != sensor.1;
                        bound!(sql::REPLACE_BAY, &bay.id, now, plc, &settings, changed, revision)
                    }
                };
                let row = match write.fetch_one(&mut *tx).await {
                    Ok(row) => row,
                    Err(e) => {
                        drop(tx);
                        return Err(self.plc_conflict(e, &bay).await);
                    }
                };
                let record = rows::bay(&row)?;
                if let Err(e) = tx.commit().await {
                    return Err(self.plc_conflict(e, &bay).await);
                }
                Ok(if old.is_some() {
                    BayPut::Replaced(record)
                } else {
                    BayPut::Created(record)
                })
            }

            async fn get_bay(&self, id: &str) -> Result<Option<BayRecord>> {
                Self::one(&self.reader, bound!(sql::GET_BAY, id), rows::bay).await
            }

            async fn get_bay_by_plc(&self, plc_number: u16) -> Result<Option<BayRecord>> {
                let get = bound!(sql::GET_BAY_BY_PLC, i64::from(plc_number));
                Self::one(&self.reader, get, rows::bay).await
            }

            async fn list_bays(&self) -> Result<Vec<BayRecord>> {
                self.all(bound!(sql::LIST_BAYS, i64::from(MAX_BAYS)), rows::bay).await
            }

            async fn delete_bay(&self, id: &str) -> Result<bool> {
                let mut tx = self.begin_write().await?;
                let done = bound!(sql::DELETE_BAY, id).execute(&mut *tx).await?;
                bound!(sql::DELETE_BAY_CALIBRATIONS, id).execute(&mut *tx).await?;
                tx.commit().await?;
                Ok(done.rows_affected() == 1)
            }

            async fn set_bay_calibration(
                &self,
                bay_id: &str,
                sensor_revision: u64,
                calibration: &Value,
            ) -> Result<Option<BayRecord>> {
                let revision = to_i64("sensor_revision", sensor_revision)?;
                let (calibration, now) = (calibration.to_string(), self.now_us());
                let update = bound!(sql::SET_BAY_CALIBRATION, bay_id, now, revision, calibration);
                Self::one(&self.writer, update, rows::bay).await
            }

            async fn list_bay_calibrations(
                &self,
                bay_id: &str,
                limit: u32,
            ) -> Result<Vec<JobRecord>> {
                let list = bound!(sql::LIST_BAY_CALIBRATIONS, bay_id, check_limit(limit)?);
                self.all(list, rows::job).await
            }

            async fn get_bay_calibration(
                &self,
                bay_id: &str,
                job_id: &str,
            ) -> Result<Option<JobRecord>> {
                let get = bound!(sql::GET_BAY_CALIBRATION, bay_id, job_id);
                Self::one(&self.reader, get, rows::job).await
            }

            async fn prune(&self, policy: RetentionPolicy) -> Result<PruneStats> {
                let now = self.now_us();
                let cutoff = |age: Duration| now.saturating_sub(duration_us(age));
                let jobs_cutoff = cutoff(policy.finished_jobs);
                let keys_cutoff = cutoff(idempotency_retention(policy.idempotency_keys));
                let mut tx = self.begin_serialised().await?;
                let mut removed = [0u64; 4];
                let steps = [
                    (sql::PRUNE_JOB_CAPTURES, jobs_cutoff, None),
                    (sql::PRUNE_JOBS, jobs_cutoff, Some(0)),
                    (sql::PRUNE_CAPTURES, cutoff(policy.captures), Some(1)),
                    (sql::PRUNE_KEYS, keys_cutoff, Some(2)),
                    (sql::PRUNE_RESULTS, cutoff(policy.results), Some(3)),
                ];
                for (statement, cutoff, counted) in steps {
                    let done = bound!(statement, cutoff).execute(&mut *tx).await?;
                    if let Some(i) = counted {
                        removed[i] = done.rows_affected();
                    }
                }
                sqlx::query(sql::PRUNE_BAY_CALIBRATIONS)
                    .execute(&mut *tx)
                    .await?;
                tx.commit().await?;
                let [jobs, captures, idempotency_keys, results] = removed;
                Ok(PruneStats {
                    jobs,
                    captures,
                    idempotency_keys,
                    results,
                })
            }
        }
    };
}
pub(crate) use storage_body;
