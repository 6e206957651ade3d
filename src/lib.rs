//! hilt: a training service for hierarchical imitation learning.
//!
//! - [`domain`]: types that parse their input (schema, trace, hierarchy).
//! - [`envs`]: built-in environments and their teachers, found by name through one registry.
//! - [`policy`]: the call-stack executor shared by training, evaluation and serving.
//! - [`learn`]: candle models, losses and the training loop.
//! - [`telemetry`]: the Prometheus metrics, one registry per service (below jobs and HTTP).
//! - [`serving`]: loaded policies, rollout sessions and the `/act` state key (below HTTP).
//! - [`bench`]: the `hilt bench` harnesses (training, serving and queue throughput).
//! - [`wire`]: the request and response bodies of the HTTP API, and its typed client.

pub mod bench;
pub mod cli;
pub mod config;
pub mod domain;
pub mod envs;
pub mod http;
pub mod jobs;
pub mod learn;
pub mod policy;
pub mod serving;
pub mod store;
pub mod telemetry;
pub mod wire;
