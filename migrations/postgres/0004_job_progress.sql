-- The curve of each job, as migrations/sqlite/0004_job_progress.sql.
CREATE TABLE job_progress (
    job_id BIGINT NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    step BIGINT NOT NULL,
    progress_json TEXT NOT NULL,
    PRIMARY KEY (job_id, step)
);
