//! SQL shared by both backends, and the decoding of their rows.
//!
//! `$n` parameters work on SQLite as on PostgreSQL, `TRUE`/`FALSE` and
//! `RETURNING` too, so every statement here runs unchanged on both. In an
//! `UPDATE`, every `SET` expression sees the row as it was before the update
//! on both databases; several statements below rely on that.

macro_rules! job_columns {
    () => {
        "id, status, attempts, max_attempts, rescues, created_at_us, started_at_us, finished_at_us, run_at_us, \
         lease_owner, lease_token, lease_expires_at_us, request, result, last_error, cancel_requested, \
         idempotency_key, callback_url, callback_status, callback_attempts, callback_last_error, callback_next_at_us, \
         kind, (SELECT bay_id FROM bay_calibrations bc WHERE bc.job_id = jobs.id) AS calibration_bay"
    };
}
pub(crate) use job_columns;

/// `SELECT` of a job record.
macro_rules! select_jobs {
    () => {
        concat!("SELECT ", job_columns!(), " FROM jobs")
    };
}

/// `SELECT` of a capture's metadata.
macro_rules! select_captures {
    () => {
        "SELECT id, created_at_us, layers, samples, sha256, size_bytes, bay_id FROM captures"
    };
}

/// `SELECT` of a capture with its body.
macro_rules! select_capture_bodies {
    () => {
        "SELECT id, created_at_us, layers, samples, sha256, size_bytes, bay_id, body FROM captures"
    };
}

macro_rules! result_columns {
    () => {
        "id, created_at_us, source, job_id, position_label, capture_id, outcome, confidence, engine_us, total_us, \
         position_index"
    };
}

/// `SELECT` of a result's metadata, followed by `$more` columns.
macro_rules! select_results {
    ($more:literal) => {
        concat!("SELECT ", result_columns!(), $more, " FROM results")
    };
}

/// Eligible for a claim at `$1`: queued and due, or running with an expired lease.
macro_rules! claimable {
    () => {
        "((status = 'queued' AND run_at_us <= $1) OR (status = 'running' AND lease_expires_at_us < $1))"
    };
}
pub(crate) use claimable;

/// The `SET` list of a claim: `$2` now, `$3` owner, `$4` token, `$5` lease expiry.
macro_rules! claim_set {
    () => {
        "status = 'running', \
         attempts = CASE WHEN attempts < max_attempts THEN attempts + 1 ELSE attempts END, \
         rescues = rescues + CASE WHEN status = 'running' THEN 1 ELSE 0 END, \
         started_at_us = COALESCE(started_at_us, $2), \
         lease_owner = $3, lease_token = $4, lease_expires_at_us = $5"
    };
}
pub(crate) use claim_set;

pub(crate) const PING: &str = "SELECT 1";

pub(crate) const INSERT_CAPTURE: &str =
    "INSERT INTO captures (id, created_at_us, layers, samples, sha256, size_bytes, body, bay_id) \
     VALUES ($1, $2, $3, $4, $5, $6, $7, $8)";
/// `$1` id, `$2` the sha256 the body must still have, then the new values.
pub(crate) const REPLACE_CAPTURE: &str =
    "UPDATE captures SET layers = $3, samples = $4, sha256 = $5, size_bytes = $6, body = $7 \
     WHERE id = $1 AND sha256 = $2";
pub(crate) const GET_CAPTURE: &str = concat!(select_capture_bodies!(), " WHERE id = $1");
pub(crate) const GET_CAPTURE_META: &str = concat!(select_captures!(), " WHERE id = $1");
/// `$1` cursor time or NULL, `$2` cursor id, `$3` limit, `$4` bay or NULL.
pub(crate) const LIST_CAPTURES: &str = concat!(
    select_captures!(),
    " WHERE ($1 IS NULL OR created_at_us < $1 OR (created_at_us = $1 AND id < $2)) \
     AND ($4 IS NULL OR bay_id = $4) \
     ORDER BY created_at_us DESC, id DESC LIMIT $3"
);
pub(crate) const NEWEST_BAY_CAPTURE: &str = concat!(
    select_capture_bodies!(),
    " WHERE bay_id = $1 ORDER BY created_at_us DESC, id DESC LIMIT 1"
);

macro_rules! bay_columns {
    () => {
        "id, revision, created_at_us, updated_at_us, plc_number, settings, sensor_revision, calibration"
    };
}
/// `SELECT` of a bay.
macro_rules! select_bays {
    () => {
        concat!("SELECT ", bay_columns!(), " FROM bays")
    };
}
pub(crate) const GET_BAY: &str = concat!(select_bays!(), " WHERE id = $1");
pub(crate) const GET_BAY_BY_PLC: &str = concat!(select_bays!(), " WHERE plc_number = $1");
pub(crate) const LIST_BAYS: &str = concat!(select_bays!(), " ORDER BY id LIMIT $1");
pub(crate) const PLC_NUMBER_OWNER: &str = "SELECT id FROM bays WHERE plc_number = $1 AND id <> $2";
/// `$1` id, `$2` now, `$3` plc number, `$4` settings.
pub(crate) const INSERT_BAY: &str = concat!(
    "INSERT INTO bays (id, revision, created_at_us, updated_at_us, plc_number, settings, sensor_revision) \
     VALUES ($1, 1, $2, $2, $3, $4, 1) RETURNING ",
    bay_columns!()
);
/// `$1` id, `$2` now, `$3` plc number, `$4` settings, `$5` whether the sensor changed,
/// `$6` the revision it must still have.
pub(crate) const REPLACE_BAY: &str = concat!(
    "UPDATE bays SET revision = revision + 1, updated_at_us = $2, plc_number = $3, settings = $4, \
     sensor_revision = CASE WHEN $5 THEN revision + 1 ELSE sensor_revision END \
     WHERE id = $1 AND revision = $6 RETURNING ",
    bay_columns!()
);
/// `$1` id, `$2` now, `$3` the sensor revision it must still have, `$4` the calibration.
pub(crate) const SET_BAY_CALIBRATION: &str = concat!(
    "UPDATE bays SET revision = revision + 1, updated_at_us = $2, calibration = $4 \
     WHERE id = $1 AND sensor_revision = $3 RETURNING ",
    bay_columns!()
);
pub(crate) const DELETE_BAY: &str = "DELETE FROM bays WHERE id = $1";
pub(crate) const DELETE_BAY_CALIBRATIONS: &str = "DELETE FROM bay_calibrations WHERE bay_id = $1";
pub(crate) const INSERT_BAY_CALIBRATION: &str =
    "INSERT INTO bay_calibrations (job_id, bay_id, created_at_us) VALUES ($1, $2, $3)";
/// `$1` bay.
pub(crate) const LIST_BAY_CALIBRATIONS: &str = concat!(
    select_jobs!(),
    " WHERE id IN (SELECT job_id FROM bay_calibrations WHERE bay_id = $1) \
     ORDER BY created_at_us DESC, id DESC LIMIT $2"
);
/// `$1` bay, `$2` job.
pub(crate) const GET_BAY_CALIBRATION: &str = concat!(
    select_jobs!(),
    " WHERE id = $2 AND id IN (SELECT job_id FROM bay_calibrations WHERE bay_id = $1)"
);
pub(crate) const PRUNE_BAY_CALIBRATIONS: &str =
    "DELETE FROM bay_calibrations WHERE job_id NOT IN (SELECT id FROM jobs)";
pub(crate) const CAPTURE_EXISTS: &str = "SELECT COUNT(*) FROM captures WHERE id = $1";
pub(crate) const CAPTURE_REFERENCES: &str =
    "SELECT COUNT(*) FROM job_captures jc JOIN jobs j ON j.id = jc.job_id \
     WHERE jc.capture_id = $1 AND j.status IN ('queued', 'running')";
pub(crate) const DELETE_CAPTURE: &str = "DELETE FROM captures WHERE id = $1";

/// `$1` id, `$2` created, `$3` source, `$4` job id, `$5` position label, `$6` capture id,
/// `$7` outcome, `$8` confidence, `$9` engine µs, `$10` total µs, `$11` request,
/// `$12` scan, `$13` response (compressed: `response_zstd`, the text column
/// left empty), `$14` position index; `$relax` a `FROM` clause (PostgreSQL's
/// relaxed form) or nothing.
macro_rules! insert_result {
    (PG_RELAX) => {
        insert_result!(" FROM (SELECT set_config('synchronous_commit', 'off', true)) AS relax")
    };
    ($($relax:literal)?) => {
        concat!(
            "INSERT INTO results (",
            result_columns!(),
            ", request, scan, response, response_zstd) \
             SELECT $1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $14, $11, $12, '', $13"
            $(, $relax)?
        )
    };
}
/// A job's position, as [`insert_result!`], only while the lease token `$15`
/// holds the running job `$4`, and only if `($4, $14)` has no record yet
/// (the unique index `results_job_position`).
macro_rules! record_position {
    (PG_RELAX) => {
        concat!(insert_result!(PG_RELAX), record_position!(@guard))
    };
    (@guard) => {
        " WHERE EXISTS (SELECT 1 FROM jobs WHERE id = $4 AND lease_token = $15 AND status = 'running') \
         ON CONFLICT (job_id, position_index) DO NOTHING"
    };
    ($($relax:literal)?) => {
        concat!(insert_result!($($relax)?), record_position!(@guard))
    };
}
pub(crate) const INSERT_RESULT: &str = insert_result!();
pub(crate) const RECORD_POSITION: &str = record_position!();

/// The relaxed forms: one statement (one trip to the database) that commits
/// without waiting for the disk and leaves the connection as durable as it
/// came. PostgreSQL: `synchronous_commit` set for the statement's own
/// transaction (`set_config(…, true)`, gone at its end).
pub(crate) const PG_INSERT_RESULT_RELAXED: &str = insert_result!(PG_RELAX);
pub(crate) const PG_RECORD_POSITION_RELAXED: &str = record_position!(PG_RELAX);
/// SQLite: `synchronous = NORMAL` around the INSERT, in one query string
/// (sqlx runs its statements in order on the one connection); a failed
/// INSERT stops it before the restore, which is then run alone
/// (`SQLITE_RESTORE_COMMIT`).
macro_rules! sqlite_relaxed {
    ($($insert:tt)*) => {
        concat!("PRAGMA synchronous = NORMAL; ", $($insert)*, "; PRAGMA synchronous = FULL")
    };
}
pub(crate) const SQLITE_INSERT_RESULT_RELAXED: &str = sqlite_relaxed!(insert_result!());
pub(crate) const SQLITE_RECORD_POSITION_RELAXED: &str = sqlite_relaxed!(record_position!());
pub(crate) const SQLITE_RESTORE_COMMIT: &str = "PRAGMA synchronous = FULL";
/// `$1` job id, `$2` position index.
pub(crate) const GET_POSITION: &str = concat!(
    select_results!(", response, response_zstd"),
    " WHERE job_id = $1 AND position_index = $2"
);
/// `$1` job id.
pub(crate) const RECORDED_POSITIONS: &str = concat!(
    select_results!(", response, response_zstd"),
    " WHERE job_id = $1 AND position_index IS NOT NULL ORDER BY position_index"
);
pub(crate) const GET_RESULT: &str = concat!(
    select_results!(", request, scan, response, response_zstd"),
    " WHERE id = $1"
);
/// `$1` cursor time or NULL, `$2` cursor id, `$3` since or NULL, `$4` limit.
pub(crate) const LIST_RESULTS: &str = concat!(
    select_results!(""),
    " WHERE ($1 IS NULL OR created_at_us < $1 OR (created_at_us = $1 AND id < $2)) \
     AND ($3 IS NULL OR created_at_us >= $3) \
     ORDER BY created_at_us DESC, id DESC LIMIT $4"
);

pub(crate) const ACTIVE_JOBS: &str =
    "SELECT COUNT(*) FROM jobs WHERE status IN ('queued', 'running')";
pub(crate) const QUEUE_DEPTH: &str =
    "SELECT status, COUNT(*) AS n FROM jobs WHERE status IN ('queued', 'running') GROUP BY status";
/// `$1` id, `$2` max attempts, `$3` now, `$4` request, `$5` idempotency key,
/// `$6` callback url, `$7` callback status, `$8` kind.
pub(crate) const INSERT_JOB: &str = concat!(
    "INSERT INTO jobs (id, status, attempts, max_attempts, rescues, created_at_us, run_at_us, request, \
     cancel_requested, idempotency_key, callback_url, callback_status, callback_attempts, kind) \
     VALUES ($1, 'queued', 0, $2, 0, $3, $3, $4, FALSE, $5, $6, $7, 0, $8) RETURNING ",
    job_columns!()
);
pub(crate) const INSERT_JOB_CAPTURE: &str =
    "INSERT INTO job_captures (job_id, capture_id) VALUES ($1, $2) ON CONFLICT DO NOTHING";
pub(crate) const GET_JOB: &str = concat!(select_jobs!(), " WHERE id = $1");
/// `$1` status or NULL, `$2` cursor time or NULL, `$3` cursor id, `$4` limit,
/// `$5` kind or NULL.
pub(crate) const LIST_JOBS: &str = concat!(
    select_jobs!(),
    " WHERE ($1 IS NULL OR status = $1) AND ($5 IS NULL OR kind = $5) \
     AND ($2 IS NULL OR created_at_us < $2 OR (created_at_us = $2 AND id < $3)) \
     ORDER BY created_at_us DESC, id DESC LIMIT $4"
);

/// `$1` key.
pub(crate) const GET_KEY: &str =
    "SELECT request_sha256, state, job_id, updated_at_us FROM idempotency_keys WHERE key = $1";
/// `$1` key, `$2` body hash, `$3` reservation token, `$4` now.
pub(crate) const INSERT_KEY: &str = "INSERT INTO idempotency_keys \
     (key, request_sha256, state, job_id, reservation, created_at_us, updated_at_us) \
     VALUES ($1, $2, 'processing', NULL, $3, $4, $4) ON CONFLICT (key) DO NOTHING";
/// `$1` key, `$2` reservation token, `$3` now.
pub(crate) const TAKE_OVER_KEY: &str =
    "UPDATE idempotency_keys SET state = 'processing', job_id = NULL, \
     reservation = $2, created_at_us = $3, updated_at_us = $3 WHERE key = $1";
/// `$1` key, `$2` reservation token, `$3` job id, `$4` now.
pub(crate) const FINISH_KEY: &str =
    "UPDATE idempotency_keys SET state = 'done', job_id = $3, updated_at_us = $4 \
     WHERE key = $1 AND reservation = $2 AND state = 'processing'";
/// `$1` key, `$2` reservation token.
pub(crate) const DROP_KEY: &str =
    "DELETE FROM idempotency_keys WHERE key = $1 AND reservation = $2 AND state = 'processing'";

/// SQLite: is anything claimable at `$1`? (Read before taking the write lock.)
pub(crate) const ANY_CLAIMABLE: &str = concat!(
    "SELECT COUNT(*) FROM (SELECT 1 FROM jobs WHERE ",
    claimable!(),
    " LIMIT 1) AS t"
);
/// SQLite, inside the `BEGIN IMMEDIATE` transaction of a claim: the oldest
/// eligible job at `$1`.
pub(crate) const PICK_CLAIMABLE: &str = concat!(
    "SELECT id, status AS prev_status, attempts AS prev_attempts, max_attempts AS prev_max FROM jobs WHERE ",
    claimable!(),
    " ORDER BY created_at_us, id LIMIT 1"
);
/// SQLite: leases the picked job. `$1` id, `$2` now, `$3` owner, `$4` token, `$5` lease expiry.
pub(crate) const CLAIM_BY_ID: &str = concat!(
    "UPDATE jobs SET ",
    claim_set!(),
    " WHERE id = $1 RETURNING ",
    job_columns!()
);
/// `$1` id, `$2` token, `$3` new expiry.
pub(crate) const HEARTBEAT: &str =
    "UPDATE jobs SET lease_expires_at_us = $3 WHERE id = $1 AND lease_token = $2 AND status = 'running'";
/// `$1` id, `$2` token, `$3` final status, `$4` result, `$5` now.
pub(crate) const COMPLETE: &str = "UPDATE jobs SET status = $3, result = $4, finished_at_us = $5, \
     lease_token = NULL, lease_expires_at_us = NULL, \
     callback_next_at_us = CASE WHEN callback_status = 'pending' THEN $5 ELSE NULL END \
     WHERE id = $1 AND lease_token = $2 AND status = 'running'";
/// `$1` id, `$2` token, `$3` error, `$4` retry time or NULL, `$5` now.
pub(crate) const FAIL_ATTEMPT: &str = "UPDATE jobs SET \
     status = CASE WHEN $4 IS NOT NULL AND attempts < max_attempts AND NOT cancel_requested \
         THEN 'queued' ELSE 'failed' END, \
     run_at_us = CASE WHEN $4 IS NOT NULL AND attempts < max_attempts AND NOT cancel_requested \
         THEN $4 ELSE run_at_us END, \
     finished_at_us = CASE WHEN $4 IS NOT NULL AND attempts < max_attempts AND NOT cancel_requested \
         THEN NULL ELSE $5 END, \
     callback_next_at_us = CASE WHEN $4 IS NOT NULL AND attempts < max_attempts AND NOT cancel_requested \
         THEN NULL WHEN callback_status = 'pending' THEN $5 ELSE NULL END, \
     last_error = $3, lease_token = NULL, lease_expires_at_us = NULL \
     WHERE id = $1 AND lease_token = $2 AND status = 'running' RETURNING status";
/// `$1` id, `$2` token, `$3` now.
pub(crate) const RELEASE: &str = "UPDATE jobs SET status = 'queued', \
     attempts = CASE WHEN attempts > 0 THEN attempts - 1 ELSE 0 END, run_at_us = $3, \
     lease_owner = NULL, lease_token = NULL, lease_expires_at_us = NULL \
     WHERE id = $1 AND lease_token = $2 AND status = 'running'";
/// `$1` id, `$2` now.
pub(crate) const REQUEST_CANCEL: &str = concat!(
    "UPDATE jobs SET \
     status = CASE WHEN status = 'queued' THEN 'cancelled' ELSE status END, \
     finished_at_us = CASE WHEN status = 'queued' THEN $2 ELSE finished_at_us END, \
     callback_next_at_us = CASE WHEN status = 'queued' AND callback_status = 'pending' \
         THEN $2 ELSE callback_next_at_us END, \
     cancel_requested = CASE WHEN status IN ('queued', 'running') THEN TRUE ELSE cancel_requested END \
     WHERE id = $1 RETURNING ",
    job_columns!()
);

/// `$1` now, `$2` limit.
pub(crate) const DUE_CALLBACKS: &str = "SELECT id FROM jobs WHERE callback_status = 'pending' \
     AND callback_next_at_us <= $1 ORDER BY callback_next_at_us, id LIMIT $2";
/// `$1` id, `$2` held until, `$3` now.
pub(crate) const HOLD_CALLBACK: &str = concat!(
    "UPDATE jobs SET callback_next_at_us = $2 WHERE id = $1 AND callback_status = 'pending' \
     AND callback_next_at_us <= $3 RETURNING ",
    job_columns!()
);
/// `$1` id, `$2` new callback status, `$3` error or NULL, `$4` next attempt or NULL.
pub(crate) const RECORD_CALLBACK: &str = "UPDATE jobs SET callback_status = $2, \
     callback_attempts = callback_attempts + 1, callback_last_error = $3, callback_next_at_us = $4 \
     WHERE id = $1 AND callback_status = 'pending'";

/// Finished, old (`$1` cut-off) and with no callback left to deliver.
macro_rules! prunable_jobs {
    () => {
        "status IN ('succeeded', 'failed', 'cancelled') AND finished_at_us < $1 AND callback_status <> 'pending'"
    };
}
pub(crate) const PRUNE_JOB_CAPTURES: &str = concat!(
    "DELETE FROM job_captures WHERE job_id IN (SELECT id FROM jobs WHERE ",
    prunable_jobs!(),
    ")"
);
pub(crate) const PRUNE_JOBS: &str = concat!("DELETE FROM jobs WHERE ", prunable_jobs!());
pub(crate) const PRUNE_CAPTURES: &str =
    "DELETE FROM captures WHERE created_at_us < $1 AND NOT EXISTS \
     (SELECT 1 FROM job_captures jc JOIN jobs j ON j.id = jc.job_id \
      WHERE jc.capture_id = captures.id AND j.status IN ('queued', 'running'))";
pub(crate) const PRUNE_KEYS: &str = "DELETE FROM idempotency_keys WHERE created_at_us < $1";
pub(crate) const PRUNE_RESULTS: &str = "DELETE FROM results WHERE created_at_us < $1";
