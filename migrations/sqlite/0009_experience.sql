-- hg-DAgger/Q over HTTP: the environment's reward and termination that a session's client
-- sent for each action, as replay data with its provenance. Append-only.
--
-- One row per transition (s_t, a_t, r_t, s_{t+1}) of a recorded session: its observations are
-- the session's recorded trajectory (rollouts.rollout_json, steps `step` and `step + 1`), not
-- copied here. Written in the transaction that stores the finished trajectory.
CREATE TABLE experience (
    session_id   TEXT NOT NULL REFERENCES rollouts (session_id),
    -- The step of the action the reward is for (its observation is the trajectory's step).
    step         INTEGER NOT NULL,
    -- The option in force (the index of the root's callee that chose the action); NULL for a
    -- flat policy.
    option_index INTEGER,
    -- The action taken (its index in the schema's actions).
    action       INTEGER NOT NULL,
    reward       REAL NOT NULL,
    -- The environment ended the episode after this action (no bootstrapping past it).
    terminal     INTEGER NOT NULL,
    PRIMARY KEY (session_id, step)
);
