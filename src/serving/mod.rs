//! Serving: what rollouts run on, below the HTTP layer and above jobs, learn and the store.
//!
//! - [`cache`]: loaded policies (read from the store once, kept until least recently used) and
//!   the step that answers one observation.
//! - [`sessions`]: open rollouts (capped, closed when idle) with the trajectory each one
//!   records for the teacher's feedback.
//! - [`state`]: the key that signs the opaque rollout states of the stateless `/act` route.
//!
//! Nothing here knows about HTTP: failures are an [`Error`] that names what went wrong (and,
//! for bad input, the field), which the HTTP layer turns into its problem answers.

pub mod cache;
pub mod sessions;
pub mod state;

pub use crate::wire::StepAnswer;
pub use cache::{Loaded, PolicyCache};
pub use sessions::{Recorded, Session, Sessions, MAX_TRAJECTORY_STEPS};
pub use state::StateKey;

use crate::domain::FieldError;

/// Why a serving call failed.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The policy or session asked for does not exist (or no longer does).
    #[error("{0}")]
    NotFound(String),
    /// Bad caller input; the pointer is into the request (e.g. `/steps/2/observation/3`).
    #[error(transparent)]
    Invalid(#[from] FieldError),
    /// The input fits, but not the rollout's current state (e.g. the episode is over).
    #[error("{0}")]
    Conflict(String),
    /// The session's rollout state is gone (its server restarted, another server holds it):
    /// the episode must restart.
    #[error("{0}")]
    Gone(String),
    /// A capacity limit (open sessions) is reached; worth retrying after `retry_after_secs`.
    #[error("{message}")]
    Capacity {
        message: String,
        retry_after_secs: u64,
    },
    #[error("database: {0}")]
    Database(#[from] sqlx::Error),
    /// A failure of the service itself (e.g. stored weights that do not load).
    #[error("{0:#}")]
    Internal(anyhow::Error),
}

pub type Result<T> = std::result::Result<T, Error>;

/// A policy's refusal of a rollout call: bad input (a [`FieldError`], pointer relative to the
/// call's arguments) becomes [`Error::Invalid`] under `prefix`, the request's path to them;
/// anything else (episode over, step limit, a state of another policy) a [`Error::Conflict`]
/// that starts with `what`.
fn refused(e: anyhow::Error, prefix: &str, what: &str) -> Error {
    match e.downcast::<FieldError>() {
        Ok(field) => Error::Invalid(field.under(prefix)),
        Err(e) => Error::Conflict(format!("{what}: {e:#}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_field_error_from_the_policy_is_invalid_input_under_the_requests_prefix() {
        let e = anyhow::Error::new(FieldError::new("/observation/3", "not finite"));
        match refused(e, "/steps/2", "the rollout cannot go on") {
            Error::Invalid(f) => {
                assert_eq!(f.pointer, "/steps/2/observation/3");
                assert_eq!(f.message, "not finite");
            }
            other => panic!("{other:?}"),
        }
        let wrapped = anyhow::Error::new(FieldError::new("/task", "too short")).context("start");
        assert!(matches!(refused(wrapped, "", "x"), Error::Invalid(f) if f.pointer == "/task"));
    }

    #[test]
    fn any_other_policy_error_is_a_conflict() {
        let e = anyhow::anyhow!("the episode is over");
        match refused(e, "", "the rollout cannot go on") {
            Error::Conflict(m) => assert_eq!(m, "the rollout cannot go on: the episode is over"),
            other => panic!("{other:?}"),
        }
    }
}
