//! The probes: `GET /healthz` and `GET /readyz`.

use serde::{Deserialize, Serialize};

/// `GET /healthz`: the process is up.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Health {
    /// `ok`.
    pub status: String,
}

/// `GET /readyz` when the process can serve.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ready {
    /// `ready`.
    pub status: String,
    /// `ok`.
    pub database: String,
    pub workers: Workers,
}

/// The training workers of this process (also the `workers` member of a 503 from `/readyz`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Workers {
    /// `--workers`.
    pub configured: usize,
    /// Those that looped in the last 10 s.
    pub alive: usize,
}
