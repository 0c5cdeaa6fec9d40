//! The one body of [`Storage`](super::Storage) that both backends run.
//!
//! [`storage_body!`] expands to the whole trait implementation (and the
//! enqueue helpers) for a backend type, over the SQL of [`super::sql`]. It is
//! a macro rather than a generic over `sqlx::Database` because sqlx's
//! executor and codec bounds would have to be repeated on every function;
//! the expansion is the same text either way, written once here.
//!
//! A backend provides the dialect seam as inherent items:
//! - `BACKEND` (its name) and `GET_KEY` (PostgreSQL reads the key `FOR UPDATE`);
//! - `writer()` and `reader()`: the pools writes and reads go to (SQLite: one
//!   writer connection and read-only readers; PostgreSQL: one pool);
//! - `begin_write()`: a transaction that may write (SQLite takes the write
//!   lock up front with `BEGIN IMMEDIATE`);
//! - `begin_serialised()`: a transaction that runs one at a time with every
//!   other such one, across processes (enqueue's depth bound, capture
//!   deletion, pruning: SQLite's write lock, PostgreSQL's advisory lock);
//! - `write_result(query)`: runs a result's INSERT with or without waiting
//!   for its commit to reach the disk (`synchronous` / `synchronous_commit`);
//! - `claim_job()` and `hold_callbacks()`: taking work (`FOR UPDATE SKIP
//!   LOCKED` on PostgreSQL, one `BEGIN IMMEDIATE` transaction on SQLite).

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

macro_rules! storage_body {
    ($T:ty, $Row:ty) => {
        impl $T {
            fn now_us(&self) -> i64 {
                to_us(self.clock.now())
            }

            fn capture_row(row: &$Row) -> Result<CaptureRow, sqlx::Error> {
                use $crate::storage::sql::decode_row;
                Ok(decode_row!(row, CaptureRow: id created_at_us layers samples sha256 size_bytes bay_id))
            }

            fn bay_row(row: &$Row) -> Result<BayRecord> {
                use $crate::storage::sql::decode_row;
                let row: BayRow = decode_row!(row, BayRow: id revision created_at_us updated_at_us
                    plc_number settings sensor_revision calibration);
                row.into_record()
            }

            fn capture_with_body(row: &$Row) -> Result<Capture> {
                let meta = Self::capture_row(row)?.into_meta()?;
                let body: Vec<u8> = row.try_get("body")?;
                verified_capture(meta, body)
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
                            .fetch_optional(self.reader())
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

            fn job_row(row: &$Row) -> Result<JobRow, sqlx::Error> {
                use $crate::storage::sql::decode_row;
                Ok(decode_row!(row, JobRow: id status attempts max_attempts rescues created_at_us
                    started_at_us finished_at_us run_at_us lease_owner lease_token lease_expires_at_us
                    request result last_error cancel_requested idempotency_key callback_url
                    callback_status callback_attempts callback_last_error callback_next_at_us))
            }

            fn key_row(row: &$Row) -> Result<KeyRow, sqlx::Error> {
                use $crate::storage::sql::decode_row;
                Ok(decode_row!(row, KeyRow: request_sha256 state job_id updated_at_us))
            }

            fn result_row(row: &$Row) -> Result<ResultRow, sqlx::Error> {
                use $crate::storage::sql::decode_row;
                Ok(decode_row!(row, ResultRow: id created_at_us source job_id position_label
                    capture_id outcome confidence engine_us total_us position_index))
            }

            /// A row of `GET_POSITION` or `RECORDED_POSITIONS`.
            fn position_row(row: &$Row) -> Result<RecordedPosition> {
                let meta = Self::result_row(row)?.into_meta()?;
                let response: String = row.try_get("response")?;
                let index = meta.position_index.ok_or_else(|| {
                    StorageError::Corrupt(format!("result {}: no position index", meta.id))
                })?;
                Ok(RecordedPosition {
                    index,
                    response: parse_json("result response", &response)?,
                    meta,
                })
            }

            /// Reserves an idempotency key in its own transaction (or finds
            /// the job it was used for). Two rounds at most: a first request
            /// that loses the race to insert a new key finds the winner's
            /// row on the second.
            async fn reserve_key(
                &self,
                idem: &Idempotency,
                now: i64,
            ) -> Result<$crate::storage::body::Reservation> {
                use $crate::storage::body::Reservation;
                let sha = idem.request_sha256.to_ascii_lowercase();
                let token = new_id("rsv_");
                for _ in 0..2 {
                    let mut tx = self.begin_write().await?;
                    let found = sqlx::query(Self::GET_KEY)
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
                    let key = Self::key_row(&found)?;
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
                            let job = Self::job_row(&row)?;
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
                if let Some(bay) = calibration_bay(&job.request) {
                    sqlx::query(sql::INSERT_BAY_CALIBRATION)
                        .bind(&id)
                        .bind(bay)
                        .bind(now)
                        .execute(&mut *tx)
                        .await?;
                }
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
                let record = Self::job_row(&row)?.into_record()?;
                tx.commit().await?;
                Ok(record)
            }

            /// The recorded position `index` of `job_id`, if any.
            async fn recorded_position(
                &self,
                job_id: &str,
                index: i64,
            ) -> Result<Option<RecordedPosition>> {
                let row = sqlx::query(sql::GET_POSITION)
                    .bind(job_id)
                    .bind(index)
                    .fetch_optional(self.writer())
                    .await?;
                row.map(|r| Self::position_row(&r)).transpose()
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
                self.reader().close().await;
                self.writer().close().await;
            }

            async fn ping(&self) -> Result<()> {
                sqlx::query(sql::PING).execute(self.reader()).await?;
                Ok(())
            }

            async fn put_capture(&self, capture: NewCapture) -> Result<CaptureMeta> {
                use $crate::storage::body::to_i64;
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
                sqlx::query(sql::INSERT_CAPTURE)
                    .bind(&meta.id)
                    .bind(to_us(meta.created_at))
                    .bind(to_i64("layers", meta.layers)?)
                    .bind(to_i64("samples", meta.samples)?)
                    .bind(&meta.sha256)
                    .bind(to_i64("size", meta.size_bytes)?)
                    .bind(body)
                    .bind(meta.bay_id.as_deref())
                    .execute(self.writer())
                    .await?;
                Ok(meta)
            }

            async fn replace_capture(
                &self,
                id: &str,
                expected_sha256: &str,
                capture: NewCapture,
            ) -> Result<Option<CaptureMeta>> {
                use $crate::storage::body::to_i64;
                let (layers, samples) = (capture.scan.layers(), capture.scan.samples());
                let body = capture.scan.into_bytes();
                let sha = sha256_hex(&body);
                let done = sqlx::query(sql::REPLACE_CAPTURE)
                    .bind(id)
                    .bind(expected_sha256)
                    .bind(to_i64("layers", layers)?)
                    .bind(to_i64("samples", samples)?)
                    .bind(&sha)
                    .bind(to_i64("size", body.len() as u64)?)
                    .bind(body)
                    .execute(self.writer())
                    .await?;
                if done.rows_affected() == 0 {
                    return Ok(None);
                }
                self.get_capture_meta(id).await
            }

            async fn get_capture(&self, id: &str) -> Result<Option<Capture>> {
                let Some(row) = sqlx::query(sql::GET_CAPTURE)
                    .bind(id)
                    .fetch_optional(self.reader())
                    .await?
                else {
                    return Ok(None);
                };
                Self::capture_with_body(&row).map(Some)
            }

            async fn newest_bay_capture(&self, bay_id: &str) -> Result<Option<Capture>> {
                let row = sqlx::query(sql::NEWEST_BAY_CAPTURE)
                    .bind(bay_id)
                    .fetch_optional(self.reader())
                    .await?;
                row.map(|r| Self::capture_with_body(&r)).transpose()
            }

            async fn get_capture_meta(&self, id: &str) -> Result<Option<CaptureMeta>> {
                let row = sqlx::query(sql::GET_CAPTURE_META)
                    .bind(id)
                    .fetch_optional(self.reader())
                    .await?;
                row.map(|r| Self::capture_row(&r)?.into_meta()).transpose()
            }

            async fn list_captures(
                &self,
                cursor: Option<&str>,
                limit: u32,
                bay: Option<&str>,
            ) -> Result<Page<CaptureMeta>> {
                let limit = check_limit(limit)?;
                let cursor = cursor.map(|c| Cursor::decode(c, "cap_")).transpose()?;
                let rows = sqlx::query(sql::LIST_CAPTURES)
                    .bind(cursor.as_ref().map(|c| c.created_us))
                    .bind(cursor.as_ref().map(|c| c.id.as_str()))
                    .bind(limit + 1)
                    .bind(bay)
                    .fetch_all(self.reader())
                    .await?;
                let items = rows
                    .iter()
                    .map(|r| Self::capture_row(r)?.into_meta())
                    .collect::<Result<Vec<_>>>()?;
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
                sqlx::query(sql::DELETE_CAPTURE)
                    .bind(id)
                    .execute(&mut *tx)
                    .await?;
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
                    .bind(&r.response)
                    .bind(m.position_index.map(i64::from));
                self.write_result(insert).await?;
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
                let m = &r.meta;
                let (job_id, index) = (
                    m.job_id.as_deref().unwrap_or_default(),
                    i64::from(m.position_index.unwrap_or_default()),
                );
                let insert = sqlx::query(sql::RECORD_POSITION)
                    .bind(&m.id)
                    .bind(to_us(m.created_at))
                    .bind(&m.source)
                    .bind(job_id)
                    .bind(m.position_label.as_deref())
                    .bind(m.capture_id.as_deref())
                    .bind(&m.outcome)
                    .bind(m.confidence)
                    .bind(r.engine_us)
                    .bind(r.total_us)
                    .bind(&r.request)
                    .bind(r.scan)
                    .bind(&r.response)
                    .bind(index)
                    .bind(lease_token);
                if self.write_result(insert).await? == 1 {
                    return Ok(PositionRecord::Recorded(r.meta));
                }
                Ok(match self.recorded_position(job_id, index).await? {
                    Some(p) => PositionRecord::AlreadyRecorded(p),
                    None => PositionRecord::LeaseLost,
                })
            }

            async fn recorded_positions(&self, job_id: &str) -> Result<Vec<RecordedPosition>> {
                let rows = sqlx::query(sql::RECORDED_POSITIONS)
                    .bind(job_id)
                    .fetch_all(self.reader())
                    .await?;
                rows.iter().map(Self::position_row).collect()
            }

            async fn get_result(&self, id: &str) -> Result<Option<StoredResult>> {
                let Some(row) = sqlx::query(sql::GET_RESULT)
                    .bind(id)
                    .fetch_optional(self.reader())
                    .await?
                else {
                    return Ok(None);
                };
                let request: String = row.try_get("request")?;
                let scan: Option<Vec<u8>> = row.try_get("scan")?;
                let response: String = row.try_get("response")?;
                stored_result(Self::result_row(&row)?, &request, scan, &response).map(Some)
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
                    .fetch_all(self.reader())
                    .await?;
                let items = rows
                    .iter()
                    .map(|r| Self::result_row(r)?.into_meta())
                    .collect::<Result<Vec<_>>>()?;
                Ok(paginate(items, limit, |m| (to_us(m.created_at), m.id.as_str())))
            }

            async fn enqueue(&self, job: NewJob) -> Result<Enqueued> {
                use $crate::storage::body::Reservation;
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
                    if let Err(e) = sqlx::query(sql::DROP_KEY)
                        .bind(&idem.key)
                        .bind(token)
                        .execute(self.writer())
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
                    .fetch_optional(self.reader())
                    .await?;
                row.map(|r| Self::job_row(&r)?.into_record()).transpose()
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
                    .fetch_all(self.reader())
                    .await?;
                let items = rows
                    .iter()
                    .map(|r| Self::job_row(r)?.into_record())
                    .collect::<Result<Vec<_>>>()?;
                Ok(paginate(items, limit, |j| (to_us(j.created_at), j.id.as_str())))
            }

            async fn queue_depth(&self) -> Result<QueueDepth> {
                let rows = sqlx::query(sql::QUEUE_DEPTH)
                    .fetch_all(self.reader())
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
                let expires = now.saturating_add(duration_us(lease));
                self.claim_job(now, owner, &new_id("lease_"), expires).await
            }

            async fn heartbeat(
                &self,
                job_id: &str,
                lease_token: &str,
                lease: Duration,
            ) -> Result<bool> {
                let expires = self.now_us().saturating_add(duration_us(lease));
                let done = sqlx::query(sql::HEARTBEAT)
                    .bind(job_id)
                    .bind(lease_token)
                    .bind(expires)
                    .execute(self.writer())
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
                    .execute(self.writer())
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
                    .fetch_optional(self.writer())
                    .await?;
                row.map(|r| -> Result<JobStatus> { r.try_get::<String, _>("status")?.parse() })
                    .transpose()
            }

            async fn release(&self, job_id: &str, lease_token: &str) -> Result<bool> {
                let done = sqlx::query(sql::RELEASE)
                    .bind(job_id)
                    .bind(lease_token)
                    .bind(self.now_us())
                    .execute(self.writer())
                    .await?;
                Ok(done.rows_affected() == 1)
            }

            async fn request_cancel(&self, job_id: &str) -> Result<Option<JobRecord>> {
                let row = sqlx::query(sql::REQUEST_CANCEL)
                    .bind(job_id)
                    .bind(self.now_us())
                    .fetch_optional(self.writer())
                    .await?;
                row.map(|r| Self::job_row(&r)?.into_record()).transpose()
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
                let done = sqlx::query(sql::RECORD_CALLBACK)
                    .bind(job_id)
                    .bind(status.as_str())
                    .bind(error)
                    .bind(next_at)
                    .execute(self.writer())
                    .await?;
                Ok(done.rows_affected() == 1)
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
                let old = sqlx::query(sql::GET_BAY)
                    .bind(&bay.id)
                    .fetch_optional(&mut *tx)
                    .await?
                    .map(|r| Self::bay_row(&r))
                    .transpose()?;
                let written = match &old {
                    None => sqlx::query(sql::INSERT_BAY)
                        .bind(&bay.id)
                        .bind(now)
                        .bind(plc)
                        .bind(&settings)
                        .fetch_one(&mut *tx)
                        .await,
                    Some(old) => {
                        let sensor_changed = old.settings.get("sensor") != bay.settings.get("sensor");
                        sqlx::query(sql::REPLACE_BAY)
                            .bind(&bay.id)
                            .bind(now)
                            .bind(plc)
                            .bind(&settings)
                            .bind(sensor_changed)
                            .bind($crate::storage::body::to_i64("revision", old.revision)?)
                            .fetch_one(&mut *tx)
                            .await
                    }
                };
                let row = match written {
                    Ok(row) => row,
                    Err(e) => {
                        drop(tx);
                        return Err(self.plc_conflict(e, &bay).await);
                    }
                };
                let record = Self::bay_row(&row)?;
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
                let row = sqlx::query(sql::GET_BAY)
                    .bind(id)
                    .fetch_optional(self.reader())
                    .await?;
                row.map(|r| Self::bay_row(&r)).transpose()
            }

            async fn get_bay_by_plc(&self, plc_number: u16) -> Result<Option<BayRecord>> {
                let row = sqlx::query(sql::GET_BAY_BY_PLC)
                    .bind(i64::from(plc_number))
                    .fetch_optional(self.reader())
                    .await?;
                row.map(|r| Self::bay_row(&r)).transpose()
            }

            async fn list_bays(&self) -> Result<Vec<BayRecord>> {
                let rows = sqlx::query(sql::LIST_BAYS)
                    .bind(i64::from(MAX_BAYS))
                    .fetch_all(self.reader())
                    .await?;
                rows.iter().map(Self::bay_row).collect()
            }

            async fn delete_bay(&self, id: &str) -> Result<bool> {
                let mut tx = self.begin_write().await?;
                let done = sqlx::query(sql::DELETE_BAY).bind(id).execute(&mut *tx).await?;
                sqlx::query(sql::DELETE_BAY_CALIBRATIONS)
                    .bind(id)
                    .execute(&mut *tx)
                    .await?;
                tx.commit().await?;
                Ok(done.rows_affected() == 1)
            }

            async fn set_bay_calibration(
                &self,
                bay_id: &str,
                sensor_revision: u64,
                calibration: &serde_json::Value,
            ) -> Result<Option<BayRecord>> {
                let row = sqlx::query(sql::SET_BAY_CALIBRATION)
                    .bind(bay_id)
                    .bind(self.now_us())
                    .bind($crate::storage::body::to_i64("sensor_revision", sensor_revision)?)
                    .bind(calibration.to_string())
                    .fetch_optional(self.writer())
                    .await?;
                row.map(|r| Self::bay_row(&r)).transpose()
            }

            async fn list_bay_calibrations(
                &self,
                bay_id: &str,
                limit: u32,
            ) -> Result<Vec<JobRecord>> {
                let limit = check_limit(limit)?;
                let rows = sqlx::query(sql::LIST_BAY_CALIBRATIONS)
                    .bind(bay_id)
                    .bind(limit)
                    .fetch_all(self.reader())
                    .await?;
                rows.iter()
                    .map(|r| Self::job_row(r)?.into_record())
                    .collect()
            }

            async fn get_bay_calibration(
                &self,
                bay_id: &str,
                job_id: &str,
            ) -> Result<Option<JobRecord>> {
                let row = sqlx::query(sql::GET_BAY_CALIBRATION)
                    .bind(bay_id)
                    .bind(job_id)
                    .fetch_optional(self.reader())
                    .await?;
                row.map(|r| Self::job_row(&r)?.into_record()).transpose()
            }

            async fn prune(&self, policy: RetentionPolicy) -> Result<PruneStats> {
                let now = self.now_us();
                let cutoff = |age: Duration| now.saturating_sub(duration_us(age));
                let mut tx = self.begin_serialised().await?;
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
                sqlx::query(sql::PRUNE_BAY_CALIBRATIONS)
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
    };
}
pub(crate) use storage_body;
