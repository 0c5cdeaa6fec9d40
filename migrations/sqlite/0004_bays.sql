-- Bays: one loading bay's rig (its scanner's nominal pose, its locate
-- settings) and the calibration applied to it.
--
-- `settings` is the bay's settings document (JSON). `sensor_revision` is the
-- revision at which the nominal sensor pose last changed; the applied
-- `calibration` (JSON, with the sensor_revision it was measured at) is stale
-- when the two differ, and a stale calibration is never applied.
CREATE TABLE bays (
    id              TEXT    PRIMARY KEY NOT NULL,
    revision        BIGINT  NOT NULL,
    created_at_us   BIGINT  NOT NULL,
    updated_at_us   BIGINT  NOT NULL,
    plc_number      BIGINT  UNIQUE CHECK (plc_number BETWEEN 1 AND 65535),
    settings        TEXT    NOT NULL,
    sensor_revision BIGINT  NOT NULL,
    calibration     TEXT
);

-- A bay's calibration runs. Each is a job on the durable queue (its id is
-- the job's); this table says whose bay it is. Written with the job.
CREATE TABLE bay_calibrations (
    job_id        TEXT   PRIMARY KEY NOT NULL,
    bay_id        TEXT   NOT NULL,
    created_at_us BIGINT NOT NULL
);
CREATE INDEX bay_calibrations_by_bay ON bay_calibrations (bay_id, created_at_us DESC, job_id DESC);

-- A capture may belong to a bay (plain text like results' ids: deleting a
-- bay keeps its captures). A bay's newest capture is what a PLC locates.
ALTER TABLE captures ADD COLUMN bay_id TEXT;
CREATE INDEX captures_by_bay ON captures (bay_id, created_at_us DESC, id DESC);

-- Results gain the source 'plc' (a locate a PLC triggered over Modbus).
-- SQLite cannot alter a CHECK: the table is rebuilt with the same rows.
CREATE TABLE results_v4 (
    id             TEXT    PRIMARY KEY NOT NULL,
    created_at_us  BIGINT  NOT NULL,
    source         TEXT    NOT NULL CHECK (source IN ('locate', 'job', 'plc')),
    job_id         TEXT,
    position_label TEXT,
    capture_id     TEXT,
    outcome        TEXT    NOT NULL CHECK (outcome IN ('found', 'not_found', 'error')),
    confidence     DOUBLE PRECISION,
    engine_us      BIGINT,
    total_us       BIGINT,
    request        TEXT    NOT NULL,
    scan           BLOB,
    response       TEXT    NOT NULL,
    position_index BIGINT
);
INSERT INTO results_v4 (id, created_at_us, source, job_id, position_label, capture_id, outcome,
                        confidence, engine_us, total_us, request, scan, response, position_index)
SELECT id, created_at_us, source, job_id, position_label, capture_id, outcome,
       confidence, engine_us, total_us, request, scan, response, position_index
FROM results;
DROP TABLE results;
ALTER TABLE results_v4 RENAME TO results;
CREATE INDEX results_by_age ON results (created_at_us DESC, id DESC);
CREATE UNIQUE INDEX results_job_position ON results (job_id, position_index);
