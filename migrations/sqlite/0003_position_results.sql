-- A job position's result is recorded exactly once: unique on
-- (job_id, position_index). A direct locate has neither, and NULLs never
-- conflict, so only job results are constrained.
--
-- Rows written before this migration carry the index in their request
-- document (`position.index`). A position that was run again by a worker
-- that rescued its job left two rows; the later one is the answer its job
-- recorded (the rescuer completed the job), so the earlier ones go.

ALTER TABLE results ADD COLUMN position_index BIGINT;

UPDATE results SET position_index = json_extract(request, '$.position.index')
WHERE source = 'job';

DELETE FROM results
WHERE source = 'job' AND position_index IS NOT NULL AND EXISTS (
    SELECT 1 FROM results later
    WHERE later.source = 'job'
      AND later.job_id = results.job_id
      AND later.position_index = results.position_index
      AND (later.created_at_us > results.created_at_us
           OR (later.created_at_us = results.created_at_us AND later.id > results.id)));

DROP INDEX results_by_job;
CREATE UNIQUE INDEX results_job_position ON results (job_id, position_index);
