//! Telemetry: the Prometheus metrics of one service, below jobs and HTTP (prometheus-client).
//!
//! Each [`Telemetry`] has its own registry, so servers started side by side in one process
//! (the tests start many) never mix their counts. Jobs keep their own [`JobMetrics`] (a
//! `hilt worker` has no registry and nothing scrapes it), which the server's registry exposes.
//!
//! `/metrics` is the OpenMetrics text format ([`CONTENT_TYPE`]): a counter's `# HELP` and
//! `# TYPE` lines name its family (`hilt_http_requests`), its sample is `<family>_total`, and
//! the exposition ends with `# EOF`.

mod jobs;
mod requests;

use std::sync::atomic::AtomicU64;
use std::sync::Mutex;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::registry::{Registry, Unit};

pub use jobs::{JobMetrics, JOB_BUCKETS};
pub use requests::{RequestMetrics, REQUEST_BUCKETS};

/// The media type of the exposition.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// What a scrape reads from the service at that moment.
#[derive(Debug, Default)]
pub struct Scrape<'a> {
    pub sessions_open: usize,
    pub jobs_running: usize,
    pub policies_cached: usize,
    /// `(status, count)` of the jobs in the database (`None` when it could not be read: the
    /// series are left out rather than failing the scrape).
    pub jobs_by_status: Option<&'a [(String, i64)]>,
    /// `(job id, traces per second)` of the jobs training in this process.
    pub training_speeds: &'a [(i64, f64)],
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StatusLabel {
    status: String,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct JobLabel {
    job: i64,
}

/// The values read at scrape time.
#[derive(Debug, Default)]
struct Sampled {
    sessions_open: Gauge,
    jobs_running: Gauge,
    policies_cached: Gauge,
    jobs: Family<StatusLabel, Gauge>,
    training_speed: Family<JobLabel, Gauge<f64, AtomicU64>>,
}

/// The metrics of one service and the registry that exposes them.
#[derive(Debug)]
pub struct Telemetry {
    registry: Registry,
    pub requests: RequestMetrics,
    /// Traces stored by uploads.
    pub traces_uploaded: Counter,
    /// Trace steps stored by uploads.
    pub steps_uploaded: Counter,
    /// Policy steps answered (sessions, act, batch).
    pub rollout_steps: Counter,
    /// Sessions closed for being idle.
    pub sessions_expired: Counter,
    sampled: Sampled,
    /// One scrape at a time: a scrape sets the sampled values, then encodes them.
    scrape: Mutex<()>,
}

impl Telemetry {
    /// A registry with every metric of the service, the jobs' included.
    pub fn new(jobs: &JobMetrics) -> Telemetry {
        let requests = RequestMetrics::default();
        let (traces_uploaded, steps_uploaded) = (Counter::default(), Counter::default());
        let (rollout_steps, sessions_expired) = (Counter::default(), Counter::default());
        let sampled = Sampled::default();
        let mut r = Registry::default();
        r.register(
            "hilt_http_requests",
            "HTTP requests answered, by route, method and status",
            requests.requests.clone(),
        );
        r.register_with_unit(
            "hilt_http_request_duration",
            "Time to answer a request, by route and method",
            Unit::Seconds,
            requests.latency.clone(),
        );
        let counters = [
            (
                "hilt_traces_uploaded",
                "Traces stored by uploads",
                &traces_uploaded,
            ),
            (
                "hilt_steps_uploaded",
                "Trace steps stored by uploads",
                &steps_uploaded,
            ),
            (
                "hilt_rollout_steps",
                "Policy steps answered (sessions, act, batch)",
                &rollout_steps,
            ),
            (
                "hilt_sessions_expired",
                "Sessions closed for being idle",
                &sessions_expired,
            ),
            (
                "hilt_jobs_claimed",
                "Job attempts started by this process",
                &jobs.claimed,
            ),
            (
                "hilt_jobs_succeeded",
                "Jobs that made a policy",
                &jobs.succeeded,
            ),
            ("hilt_jobs_failed", "Jobs that failed", &jobs.failed),
            (
                "hilt_jobs_cancelled",
                "Jobs cancelled while running here",
                &jobs.cancelled,
            ),
            (
                "hilt_jobs_lease_lost",
                "Attempts whose result was dropped because the lease was lost",
                &jobs.lease_lost,
            ),
            (
                "hilt_checkpoints",
                "Training checkpoints saved",
                &jobs.checkpoints,
            ),
        ];
        for (name, help, counter) in counters {
            r.register(name, help, counter.clone());
        }
        let gauges = [
            (
                "hilt_sessions_open",
                "Rollout sessions open",
                &sampled.sessions_open,
            ),
            (
                "hilt_jobs_running",
                "Jobs training in this process",
                &sampled.jobs_running,
            ),
            (
                "hilt_policies_cached",
                "Policies loaded in memory",
                &sampled.policies_cached,
            ),
        ];
        for (name, help, gauge) in gauges {
            r.register(name, help, gauge.clone());
        }
        r.register(
            "hilt_jobs",
            "Jobs in the database, by status",
            sampled.jobs.clone(),
        );
        r.register_with_unit(
            "hilt_job_duration",
            "Wall time of the attempt that ended a job, by how it ended",
            Unit::Seconds,
            jobs.durations.clone(),
        );
        r.register(
            "hilt_job_training_traces_per_second",
            "Training speed of each job running here, from its last progress report",
            sampled.training_speed.clone(),
        );
        Telemetry {
            registry: r,
            requests,
            traces_uploaded,
            steps_uploaded,
            rollout_steps,
            sessions_expired,
            sampled,
            scrape: Mutex::new(()),
        }
    }

    /// The exposition text, with the values of `scrape`.
    pub fn render(&self, scrape: &Scrape) -> String {
        let _one = self.scrape.lock().unwrap();
        let s = &self.sampled;
        s.sessions_open.set(scrape.sessions_open as i64);
        s.jobs_running.set(scrape.jobs_running as i64);
        s.policies_cached.set(scrape.policies_cached as i64);
        s.jobs.clear();
        if let Some(rows) = scrape.jobs_by_status {
            // Every status is listed, at 0 when no job has it, so a series never vanishes.
            for status in crate::store::jobs::JobStatus::ALL {
                let n = rows
                    .iter()
                    .find(|(s, _)| s == status.as_str())
                    .map_or(0, |(_, n)| *n);
                let label = StatusLabel {
                    status: status.as_str().to_owned(),
                };
                s.jobs.get_or_create(&label).set(n);
            }
        }
        // Only the jobs training now: an ended job's series goes.
        s.training_speed.clear();
        for &(job, tps) in scrape.training_speeds {
            s.training_speed.get_or_create(&JobLabel { job }).set(tps);
        }
        let mut out = String::new();
        prometheus_client::encoding::text::encode(&mut out, &self.registry)
            .expect("writing to a String does not fail");
        out
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    /// The value of the series `series` (name and labels exactly as exposed), if present.
    fn value(text: &str, series: &str) -> Option<f64> {
        text.lines().find_map(|l| {
            l.strip_prefix(series)
                .and_then(|rest| rest.strip_prefix(' '))
                .map(|v| v.parse().unwrap())
        })
    }

    #[test]
    fn every_series_keeps_its_name_and_labels() {
        let jobs = JobMetrics::default();
        let t = Telemetry::new(&jobs);
        t.requests.observe("/v1/jobs/{id}", "GET", 200, 0.003);
        t.requests.observe("/v1/jobs/{id}", "GET", 404, 7.0);
        t.rollout_steps.inc_by(3);
        jobs.claimed.inc();
        jobs.observe_end("succeeded", Duration::from_secs(2));
        let rows = [("queued".to_string(), 2)];
        let text = t.render(&Scrape {
            sessions_open: 1,
            jobs_by_status: Some(&rows),
            training_speeds: &[(4, 12.5)],
            ..Scrape::default()
        });
        let route = r#"route="/v1/jobs/{id}",method="GET""#;
        for (series, v) in [
            (
                format!("hilt_http_requests_total{{{route},status=\"200\"}}"),
                1.0,
            ),
            (
                format!("hilt_http_requests_total{{{route},status=\"404\"}}"),
                1.0,
            ),
            (
                format!("hilt_http_request_duration_seconds_count{{{route}}}"),
                2.0,
            ),
            (
                format!("hilt_http_request_duration_seconds_sum{{{route}}}"),
                7.003,
            ),
            (
                format!("hilt_http_request_duration_seconds_bucket{{le=\"0.005\",{route}}}"),
                1.0,
            ),
            (
                format!("hilt_http_request_duration_seconds_bucket{{le=\"+Inf\",{route}}}"),
                2.0,
            ),
            ("hilt_rollout_steps_total".into(), 3.0),
            ("hilt_traces_uploaded_total".into(), 0.0),
            ("hilt_steps_uploaded_total".into(), 0.0),
            ("hilt_sessions_expired_total".into(), 0.0),
            ("hilt_jobs_claimed_total".into(), 1.0),
            ("hilt_jobs_succeeded_total".into(), 0.0),
            ("hilt_jobs_failed_total".into(), 0.0),
            ("hilt_jobs_cancelled_total".into(), 0.0),
            ("hilt_jobs_lease_lost_total".into(), 0.0),
            ("hilt_checkpoints_total".into(), 0.0),
            ("hilt_sessions_open".into(), 1.0),
            ("hilt_jobs_running".into(), 0.0),
            ("hilt_policies_cached".into(), 0.0),
            ("hilt_jobs{status=\"queued\"}".into(), 2.0),
            ("hilt_jobs{status=\"cancelled\"}".into(), 0.0),
            (
                "hilt_job_duration_seconds_count{status=\"succeeded\"}".into(),
                1.0,
            ),
            (
                "hilt_job_duration_seconds_bucket{le=\"5.0\",status=\"succeeded\"}".into(),
                1.0,
            ),
            (
                "hilt_job_training_traces_per_second{job=\"4\"}".into(),
                12.5,
            ),
        ] {
            assert_eq!(value(&text, &series), Some(v), "{series}:\n{text}");
        }
        assert!(
            text.contains("# TYPE hilt_http_requests counter\n"),
            "{text}"
        );
        assert!(
            text.contains("# UNIT hilt_job_duration_seconds seconds\n"),
            "{text}"
        );
        assert!(text.ends_with("# EOF\n"), "{text}");
    }

    #[test]
    fn sampled_series_follow_each_scrape() {
        let t = Telemetry::new(&JobMetrics::default());
        let rows = [("running".to_string(), 1)];
        let first = t.render(&Scrape {
            jobs_by_status: Some(&rows),
            training_speeds: &[(9, 1.0)],
            ..Scrape::default()
        });
        assert!(first.contains("hilt_job_training_traces_per_second{job=\"9\"}"));
        let second = t.render(&Scrape::default());
        assert!(
            !second.contains("job=\"9\""),
            "an ended job has no speed: {second}"
        );
        assert!(
            !second.contains("hilt_jobs{"),
            "no database, no jobs-by-status series: {second}"
        );
    }

    #[test]
    fn two_services_in_one_process_count_apart() {
        let (a, b) = (
            Telemetry::new(&JobMetrics::default()),
            Telemetry::new(&JobMetrics::default()),
        );
        a.rollout_steps.inc();
        let text = b.render(&Scrape::default());
        assert_eq!(value(&text, "hilt_rollout_steps_total"), Some(0.0));
        let text = a.render(&Scrape::default());
        assert_eq!(value(&text, "hilt_rollout_steps_total"), Some(1.0));
    }
}
