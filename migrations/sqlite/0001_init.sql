-- hilt's first schema. Migrations are append-only: never edit a file once it has shipped.
-- Times are Unix milliseconds (INTEGER). Floats are packed little-endian f32 BLOBs.

-- Bearer tokens: only the SHA-256 of the secret is kept. `id` is the public part of the token
-- (`hilt_<id>_<secret>`), so a lookup needs no secret and the hash compare is constant-time.
CREATE TABLE tokens (
    id          TEXT PRIMARY KEY,
    secret_hash BLOB NOT NULL CHECK (length(secret_hash) = 32),
    -- The highest scope granted: read < write < admin.
    scope       TEXT NOT NULL CHECK (scope IN ('read', 'write', 'admin')),
    name        TEXT NOT NULL DEFAULT '',
    created_at  INTEGER NOT NULL,
    revoked_at  INTEGER
);

CREATE TABLE datasets (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    name        TEXT NOT NULL,
    -- The validated schema as JSON: {observation_dim, actions, task_dim}.
    schema_json TEXT NOT NULL,
    -- Kept in the same transaction as every trace insert, so a get needs no scan.
    trace_count INTEGER NOT NULL DEFAULT 0,
    step_count  INTEGER NOT NULL DEFAULT 0,
    annotated_count INTEGER NOT NULL DEFAULT 0,
    created_at  INTEGER NOT NULL
);

-- One row a trace; the steps are packed into blobs.
CREATE TABLE traces (
    id           INTEGER PRIMARY KEY AUTOINCREMENT,
    dataset_id   INTEGER NOT NULL REFERENCES datasets (id) ON DELETE CASCADE,
    -- Steps, the final termination included (T + 1).
    steps        INTEGER NOT NULL CHECK (steps >= 2),
    -- task_dim f32 values.
    task         BLOB NOT NULL,
    -- steps × observation_dim f32 values, row-major.
    observations BLOB NOT NULL,
    -- steps − 1 u16 action ids (the final termination is implicit).
    actions      BLOB NOT NULL,
    -- steps − 1 u32 arguments (0xFFFFFFFF: none); NULL when no action takes one.
    args         BLOB,
    -- The teacher's call-stack decisions as JSON, when annotated.
    annotation   TEXT,
    created_at   INTEGER NOT NULL
);
CREATE INDEX traces_by_dataset ON traces (dataset_id, id);

-- Training jobs, and the queue they wait in.
--
-- Life cycle: queued → running → succeeded | failed | cancelled. A worker claims a job in one
-- UPDATE … RETURNING that bumps `attempt`; `attempt` is the fencing token: every write the worker
-- makes afterwards says `WHERE id = ? AND attempt = ?`, so a worker whose lease was taken over
-- cannot overwrite its successor. The lease is renewed by heartbeat; a running job whose lease
-- has expired may be claimed again while attempt < max_attempts, resuming from its checkpoint.
CREATE TABLE jobs (
    id               INTEGER PRIMARY KEY AUTOINCREMENT,
    dataset_id       INTEGER NOT NULL REFERENCES datasets (id),
    algorithm        TEXT NOT NULL,
    -- The hierarchy spec as JSON (NULL for flat algorithms).
    hierarchy_json   TEXT,
    -- The full TrainConfig, defaults filled in.
    config_json      TEXT NOT NULL,
    status           TEXT NOT NULL DEFAULT 'queued'
                     CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    attempt          INTEGER NOT NULL DEFAULT 0,
    max_attempts     INTEGER NOT NULL DEFAULT 3,
    worker_id        TEXT,
    lease_expires_at INTEGER,
    heartbeat_at     INTEGER,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    -- The last Progress the worker reported, as JSON.
    progress_json    TEXT,
    error            TEXT,
    policy_id        INTEGER REFERENCES policies (id),
    created_at       INTEGER NOT NULL,
    started_at       INTEGER,
    finished_at      INTEGER,
    updated_at       INTEGER NOT NULL
);
CREATE INDEX jobs_by_status ON jobs (status, id);
CREATE INDEX jobs_by_dataset ON jobs (dataset_id, id);

-- The latest checkpoint of a job (one row a job, replaced as training goes on). `attempt` is the
-- attempt that wrote it.
CREATE TABLE job_checkpoints (
    job_id     INTEGER PRIMARY KEY REFERENCES jobs (id) ON DELETE CASCADE,
    attempt    INTEGER NOT NULL,
    step       INTEGER NOT NULL,
    bytes      BLOB NOT NULL,
    created_at INTEGER NOT NULL
);

-- Trained policies: immutable once written.
CREATE TABLE policies (
    id           INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id       INTEGER NOT NULL UNIQUE REFERENCES jobs (id),
    dataset_id   INTEGER NOT NULL REFERENCES datasets (id),
    algorithm    TEXT NOT NULL,
    -- PolicyConfig (config.json): algorithm, schema, hierarchy, model sizes.
    config_json  TEXT NOT NULL,
    -- The TrainConfig the job ran with.
    train_config_json TEXT NOT NULL,
    -- TrainMetrics.
    metrics_json TEXT NOT NULL,
    -- safetensors.
    weights      BLOB NOT NULL,
    created_at   INTEGER NOT NULL
);
CREATE INDEX policies_by_dataset ON policies (dataset_id, id);

CREATE TRIGGER policies_are_immutable BEFORE UPDATE ON policies
BEGIN
    SELECT RAISE(ABORT, 'policies are immutable');
END;
