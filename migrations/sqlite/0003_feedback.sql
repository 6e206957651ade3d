-- Interactive imitation: a teacher's feedback on finished rollout sessions, and warm-started
-- jobs. Append-only, like every migration.

-- One row per piece of feedback on one session's rollout.
CREATE TABLE feedback (
    id            INTEGER PRIMARY KEY AUTOINCREMENT,
    dataset_id    INTEGER NOT NULL REFERENCES datasets (id) ON DELETE CASCADE,
    -- Provenance: the interactive round (client-chosen), the session and the policy it ran.
    round         INTEGER NOT NULL CHECK (round >= 0),
    session_id    TEXT NOT NULL,
    policy_id     INTEGER NOT NULL REFERENCES policies (id),
    kind          TEXT NOT NULL CHECK (kind IN ('full_inspection', 'full_labels',
                      'high_level_labels', 'low_level_labels', 'low_level_inspection')),
    -- Expert cost of this feedback: one per label, one per inspection.
    cost          INTEGER NOT NULL CHECK (cost >= 0),
    -- Inspections: the verdict (0/1); NULL for labels.
    passed        INTEGER,
    -- Low-level kinds: the segment (the root's n-th call) it is about.
    segment       INTEGER,
    -- Label kinds: the rollout and the labels on it as JSON (a LabelledRollout), training data.
    labelled_json TEXT,
    created_at    INTEGER NOT NULL
);

CREATE INDEX feedback_by_dataset ON feedback (dataset_id, id);

-- A job that starts from a trained policy's weights.
ALTER TABLE jobs ADD COLUMN warm_start_policy_id INTEGER REFERENCES policies (id);
