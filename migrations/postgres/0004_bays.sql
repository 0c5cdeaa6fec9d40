-- Bays: one loading bay's rig (its scanner's nominal pose, its locate
-- settings) and the calibration applied to it. See the SQLite migration of
-- the same number for the meaning of each column.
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

CREATE TABLE bay_calibrations (
    job_id        TEXT   PRIMARY KEY NOT NULL,
    bay_id        TEXT   NOT NULL,
    created_at_us BIGINT NOT NULL
);
CREATE INDEX bay_calibrations_by_bay ON bay_calibrations (bay_id, created_at_us DESC, job_id DESC);

ALTER TABLE captures ADD COLUMN bay_id TEXT;
CREATE INDEX captures_by_bay ON captures (bay_id, created_at_us DESC, id DESC);

ALTER TABLE results DROP CONSTRAINT results_source_check;
ALTER TABLE results ADD CONSTRAINT results_source_check CHECK (source IN ('locate', 'job', 'plc'));
