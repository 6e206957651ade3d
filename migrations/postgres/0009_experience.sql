-- hg-DAgger/Q's replay data, as migrations/sqlite/0009_experience.sql.

CREATE TABLE experience (
    session_id   TEXT NOT NULL REFERENCES rollouts (session_id),
    step         BIGINT NOT NULL,
    option_index BIGINT,
    action       BIGINT NOT NULL,
    reward       DOUBLE PRECISION NOT NULL,
    terminal     BIGINT NOT NULL,
    PRIMARY KEY (session_id, step)
);
