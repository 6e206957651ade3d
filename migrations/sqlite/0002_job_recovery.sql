-- Crash recovery: retries with backoff, the step a job resumed from, and the history of its
-- attempts. Append-only, like every migration.

-- Attempts that ended abnormally (lease expired, training error). Retries are capped by
-- `max_attempts` against this count, not against `attempt`: `attempt` is the fencing token and
-- only ever grows (a job handed back at shutdown keeps its count of failures but not its token).
ALTER TABLE jobs ADD COLUMN failed_attempts INTEGER NOT NULL DEFAULT 0;
-- A queued job waiting out its retry backoff is not claimed before this time.
ALTER TABLE jobs ADD COLUMN run_after INTEGER;
-- The checkpoint step the current (or last) attempt resumed from; NULL: it started at step 0.
ALTER TABLE jobs ADD COLUMN resumed_from_step INTEGER;
-- The step of the latest checkpoint (the row in job_checkpoints), kept in the same transaction.
ALTER TABLE jobs ADD COLUMN checkpoint_step INTEGER;

-- One row per attempt: who ran it, where it started, how it ended.
CREATE TABLE job_attempts (
    job_id            INTEGER NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    attempt           INTEGER NOT NULL,
    worker_id         TEXT,
    started_at        INTEGER NOT NULL,
    resumed_from_step INTEGER,
    ended_at          INTEGER,
    -- succeeded | failed | cancelled | retried (failed, another attempt follows) |
    -- released (handed back at shutdown); NULL while it runs.
    outcome           TEXT,
    error             TEXT,
    PRIMARY KEY (job_id, attempt)
);

-- A claim bumps `attempt`: that starts a new attempt.
CREATE TRIGGER job_attempt_started AFTER UPDATE OF attempt ON jobs
WHEN NEW.attempt > OLD.attempt
BEGIN
    INSERT INTO job_attempts (job_id, attempt, worker_id, started_at)
    VALUES (NEW.id, NEW.attempt, NEW.worker_id, NEW.updated_at);
END;

-- Leaving `running` ends the attempt, whichever statement did it (finish, requeue, reaper).
CREATE TRIGGER job_attempt_ended AFTER UPDATE OF status ON jobs
WHEN OLD.status = 'running' AND NEW.status <> 'running'
BEGIN
    UPDATE job_attempts SET
        ended_at = NEW.updated_at,
        outcome = CASE
            WHEN NEW.status = 'queued' AND NEW.error IS NULL THEN 'released'
            WHEN NEW.status = 'queued' THEN 'retried'
            ELSE NEW.status END,
        error = NEW.error
    WHERE job_id = NEW.id AND attempt = OLD.attempt;
END;

CREATE TRIGGER job_attempt_resumed AFTER UPDATE OF resumed_from_step ON jobs
WHEN NEW.resumed_from_step IS NOT NULL
BEGIN
    UPDATE job_attempts SET resumed_from_step = NEW.resumed_from_step
    WHERE job_id = NEW.id AND attempt = NEW.attempt;
END;
