-- portloc storage schema (SQLite).
--
-- Every time is an INTEGER count of microseconds since the Unix epoch (UTC),
-- the same on both backends, so comparisons are exact and index-friendly.
-- JSON documents are stored as TEXT exactly as written.

CREATE TABLE captures (
    id            TEXT    PRIMARY KEY NOT NULL,
    created_at_us BIGINT  NOT NULL,
    layers        BIGINT  NOT NULL,
    samples       BIGINT  NOT NULL,
    sha256        TEXT    NOT NULL,
    size_bytes    BIGINT  NOT NULL,
    body          BLOB    NOT NULL
);
CREATE INDEX captures_by_age ON captures (created_at_us DESC, id DESC);

CREATE TABLE jobs (
    id                  TEXT    PRIMARY KEY NOT NULL,
    status              TEXT    NOT NULL
        CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    attempts            BIGINT  NOT NULL DEFAULT 0,
    max_attempts        BIGINT  NOT NULL,
    rescues             BIGINT  NOT NULL DEFAULT 0,
    created_at_us       BIGINT  NOT NULL,
    started_at_us       BIGINT,
    finished_at_us      BIGINT,
    -- next time the job may be claimed (backoff after a failed attempt)
    run_at_us           BIGINT  NOT NULL,
    lease_owner         TEXT,
    lease_token         TEXT,
    lease_expires_at_us BIGINT,
    request             TEXT    NOT NULL,
    result              TEXT,
    last_error          TEXT,
    cancel_requested    BOOLEAN NOT NULL DEFAULT FALSE,
    idempotency_key     TEXT,
    callback_url        TEXT,
    callback_status     TEXT    NOT NULL
        CHECK (callback_status IN ('none', 'pending', 'delivered', 'failed')),
    callback_attempts   BIGINT  NOT NULL DEFAULT 0,
    callback_last_error TEXT,
    -- when the next delivery attempt is due; NULL until the job has finished
    callback_next_at_us BIGINT
);
CREATE INDEX jobs_claim ON jobs (status, created_at_us, id);
CREATE INDEX jobs_by_age ON jobs (created_at_us DESC, id DESC);
CREATE INDEX jobs_callbacks ON jobs (callback_status, callback_next_at_us);

-- Which captures a job's request refers to, written with the job, so that
-- retention never prunes a capture that a queued or running job needs.
CREATE TABLE job_captures (
    job_id     TEXT NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    capture_id TEXT NOT NULL,
    PRIMARY KEY (job_id, capture_id)
);
CREATE INDEX job_captures_by_capture ON job_captures (capture_id);

-- Idempotency keys (Stripe / IETF draft semantics). A key is reserved in
-- state 'processing' before its job is inserted, then marked 'done' in the
-- transaction that inserts the job.
CREATE TABLE idempotency_keys (
    key            TEXT   PRIMARY KEY NOT NULL,
    request_sha256 TEXT   NOT NULL,
    state          TEXT   NOT NULL CHECK (state IN ('processing', 'done')),
    job_id         TEXT,
    -- random token of the reservation, so a taken-over reservation cannot be completed
    reservation    TEXT   NOT NULL,
    created_at_us  BIGINT NOT NULL,
    updated_at_us  BIGINT NOT NULL
);
CREATE INDEX idempotency_keys_by_age ON idempotency_keys (created_at_us);
