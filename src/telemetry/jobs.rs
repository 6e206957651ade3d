//! What the job workers count: attempts by outcome, checkpoints, and the wall time of the
//! attempts that ended jobs. Kept by the job system (`Jobs`) (in every process that trains, a
//! `hilt worker` too) and exposed by the server's registry.

use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::histogram::Histogram;

/// Upper bounds of the job duration buckets, in seconds: training runs take seconds to hours.
pub const JOB_BUCKETS: [f64; 12] = [
    1.0, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0, 7200.0, 14400.0,
];

/// A job's final status, as a label.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct StatusLabel {
    pub status: &'static str,
}

fn job_histogram() -> Histogram {
    Histogram::new(JOB_BUCKETS)
}

/// The job metrics of one process (cheap handles: a clone counts into the same series).
#[derive(Debug, Clone)]
pub struct JobMetrics {
    /// Job attempts started by this process.
    pub claimed: Counter,
    /// Jobs that made a policy.
    pub succeeded: Counter,
    /// Jobs that failed.
    pub failed: Counter,
    /// Jobs cancelled while running here.
    pub cancelled: Counter,
    /// Attempts whose result was dropped because the lease was lost.
    pub lease_lost: Counter,
    /// Training checkpoints saved.
    pub checkpoints: Counter,
    /// Wall time of the attempt that ended a job, by how it ended.
    pub(super) durations: Family<StatusLabel, Histogram, fn() -> Histogram>,
}

impl Default for JobMetrics {
    fn default() -> Self {
        JobMetrics {
            claimed: Counter::default(),
            succeeded: Counter::default(),
            failed: Counter::default(),
            cancelled: Counter::default(),
            lease_lost: Counter::default(),
            checkpoints: Counter::default(),
            durations: Family::new_with_constructor(job_histogram),
        }
    }
}

impl JobMetrics {
    /// Records how long the attempt that ended a job with `status` took.
    pub fn observe_end(&self, status: &'static str, took: Duration) {
        self.durations
            .get_or_create(&StatusLabel { status })
            .observe(took.as_secs_f64());
    }
}
