-- Rollouts that survive a restart, feedback stored once, and policy aliases. Append-only.

-- One row per session, written when it opens (its id is unique across restarts and servers:
-- the primary key refuses a second one); the recorded trajectory is written once the session
-- finishes, before the finishing answer is sent, so feedback on it works after a restart or
-- on another server sharing the database.
CREATE TABLE rollouts (
    session_id   TEXT PRIMARY KEY,
    policy_id    INTEGER NOT NULL REFERENCES policies (id),
    -- The id of the token that opened it.
    owner        TEXT NOT NULL,
    opened_at    INTEGER NOT NULL,
    -- NULL while the session runs (or was lost with its server before it finished).
    finished_at  INTEGER,
    -- When its client closed it (DELETE), if it did.
    closed_at    INTEGER,
    steps        INTEGER,
    terminated   INTEGER,
    truncated    INTEGER,
    -- The recorded trajectory (a learn::rollout::Rollout) as JSON, once finished.
    rollout_json TEXT
);

-- Identical feedback on a session is stored once: its fingerprint (SHA-256 of the request's
-- canonical JSON) is unique per session. Older rows have none (NULLs are distinct).
ALTER TABLE feedback ADD COLUMN fingerprint TEXT;
CREATE UNIQUE INDEX feedback_once ON feedback (session_id, fingerprint);

-- A named alias (e.g. `production`) of a dataset's lineage, pointing at one of its policies.
CREATE TABLE policy_aliases (
    dataset_id  INTEGER NOT NULL REFERENCES datasets (id) ON DELETE CASCADE,
    name        TEXT NOT NULL,
    policy_id   INTEGER NOT NULL REFERENCES policies (id),
    -- The policy it pointed at before its last move (NULL: none, it was created then).
    previous_policy_id INTEGER REFERENCES policies (id),
    moves       INTEGER NOT NULL DEFAULT 1,
    moved_at    INTEGER NOT NULL,
    PRIMARY KEY (dataset_id, name)
);

-- Every move of an alias: who (the token), when, from which policy to which.
CREATE TABLE policy_alias_moves (
    id             INTEGER PRIMARY KEY AUTOINCREMENT,
    dataset_id     INTEGER NOT NULL REFERENCES datasets (id) ON DELETE CASCADE,
    name           TEXT NOT NULL,
    from_policy_id INTEGER REFERENCES policies (id),
    to_policy_id   INTEGER NOT NULL REFERENCES policies (id),
    token_id       TEXT NOT NULL,
    token_name     TEXT NOT NULL,
    moved_at       INTEGER NOT NULL
);

CREATE INDEX policy_alias_moves_by_alias ON policy_alias_moves (dataset_id, name, id);
