-- Crash recovery, as migrations/sqlite/0002_job_recovery.sql: retries with backoff, the step
-- a job resumed from, and the history of its attempts.

ALTER TABLE jobs ADD COLUMN failed_attempts BIGINT NOT NULL DEFAULT 0;
ALTER TABLE jobs ADD COLUMN run_after BIGINT;
ALTER TABLE jobs ADD COLUMN resumed_from_step BIGINT;
ALTER TABLE jobs ADD COLUMN checkpoint_step BIGINT;

CREATE TABLE job_attempts (
    job_id            BIGINT NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    attempt           BIGINT NOT NULL,
    worker_id         TEXT,
    started_at        BIGINT NOT NULL,
    resumed_from_step BIGINT,
    ended_at          BIGINT,
    outcome           TEXT,
    error             TEXT,
    PRIMARY KEY (job_id, attempt)
);

-- The three triggers of the SQLite set, as one row trigger: a claim (attempt bumped) starts
-- an attempt, leaving `running` ends it, and a resume records its step.
CREATE FUNCTION job_attempts_track() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    IF NEW.attempt > OLD.attempt THEN
        INSERT INTO job_attempts (job_id, attempt, worker_id, started_at)
        VALUES (NEW.id, NEW.attempt, NEW.worker_id, NEW.updated_at);
    END IF;
    IF OLD.status = 'running' AND NEW.status <> 'running' THEN
        UPDATE job_attempts SET
            ended_at = NEW.updated_at,
            outcome = CASE
                WHEN NEW.status = 'queued' AND NEW.error IS NULL THEN 'released'
                WHEN NEW.status = 'queued' THEN 'retried'
                ELSE NEW.status END,
            error = NEW.error
        WHERE job_id = NEW.id AND attempt = OLD.attempt;
    END IF;
    IF NEW.resumed_from_step IS NOT NULL
       AND NEW.resumed_from_step IS DISTINCT FROM OLD.resumed_from_step THEN
        UPDATE job_attempts SET resumed_from_step = NEW.resumed_from_step
        WHERE job_id = NEW.id AND attempt = NEW.attempt;
    END IF;
    RETURN NULL;
END;
$$;
CREATE TRIGGER job_attempts_track AFTER UPDATE ON jobs
FOR EACH ROW EXECUTE FUNCTION job_attempts_track();
