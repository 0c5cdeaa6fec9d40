-- Results: every locate, direct or one position of a job, as answered.
--
-- job_id and capture_id are plain text, not foreign keys: a result never
-- keeps its job or capture from being deleted or pruned, and it still reads
-- back after they are gone. Results are pruned by age alone.

CREATE TABLE results (
    id             TEXT    PRIMARY KEY NOT NULL,
    created_at_us  BIGINT  NOT NULL,
    source         TEXT    NOT NULL CHECK (source IN ('locate', 'job')),
    job_id         TEXT,
    position_label TEXT,
    capture_id     TEXT,
    outcome        TEXT    NOT NULL CHECK (outcome IN ('found', 'not_found', 'error')),
    confidence     DOUBLE PRECISION,
    engine_us      BIGINT,
    total_us       BIGINT,
    -- the request parameters without the scan (JSON)
    request        TEXT    NOT NULL,
    -- a stored copy of the inline scan JSON, when configured
    scan           BLOB,
    -- the locate answer or the problem (JSON)
    response       TEXT    NOT NULL
);
CREATE INDEX results_by_age ON results (created_at_us DESC, id DESC);
CREATE INDEX results_by_job ON results (job_id);
