-- The curve of each job: the progress reports its worker kept (thinned as the run grows),
-- written at heartbeats under the attempt fence. A page opened late, on another process than
-- the worker's, or after the job ended draws the run from its start. When an attempt starts,
-- the points past the step it resumes from (all of them, when it starts over) are dropped, so
-- the curve is the one of the run that counts.
CREATE TABLE job_progress (
    job_id INTEGER NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    step INTEGER NOT NULL,
    progress_json TEXT NOT NULL,
    PRIMARY KEY (job_id, step)
) WITHOUT ROWID;
