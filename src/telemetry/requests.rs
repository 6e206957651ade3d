//! What the HTTP layer counts: requests by route template, method and status, and their
//! latency by route and method. The route is the matched template (`/v1/jobs/{id}`), never
//! the path, so ids do not make series.

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::histogram::Histogram;

/// Upper bounds of the request latency buckets, in seconds.
pub const REQUEST_BUCKETS: [f64; 14] = [
    50e-6, 100e-6, 200e-6, 500e-6, 1e-3, 2e-3, 5e-3, 10e-3, 25e-3, 50e-3, 0.1, 0.5, 1.0, 5.0,
];

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RouteLabels {
    pub route: String,
    pub method: String,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct StatusLabel {
    pub status: u16,
}

fn request_histogram() -> Histogram {
    Histogram::new(REQUEST_BUCKETS)
}

#[derive(Debug)]
pub struct RequestMetrics {
    pub(super) requests: Family<(RouteLabels, StatusLabel), Counter>,
    pub(super) latency: Family<RouteLabels, Histogram, fn() -> Histogram>,
}

impl Default for RequestMetrics {
    fn default() -> Self {
        RequestMetrics {
            requests: Family::default(),
            latency: Family::new_with_constructor(request_histogram),
        }
    }
}

impl RequestMetrics {
    /// One request answered with `status` after `secs`.
    pub fn observe(&self, route: &str, method: &str, status: u16, secs: f64) {
        let labels = RouteLabels {
            route: route.to_owned(),
            method: method.to_owned(),
        };
        self.latency.get_or_create(&labels).observe(secs);
        self.requests
            .get_or_create(&(labels, StatusLabel { status }))
            .inc();
    }
}
