//! Prometheus metrics: requests and latency per operation, inference time per model, and the gauges
//! (queue depth, active jobs and missions) read when `/metrics` is scraped.

use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RequestLabels {
    /// The RPC name (`NextActions`) or the REST route (`POST /v1/next-actions`).
    operation: String,
    /// `grpc` or `http`.
    transport: String,
    /// The gRPC status code name or the HTTP status.
    code: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct LatencyLabels {
    operation: String,
    transport: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct ModelLabels {
    model: String,
}

type HistogramFamily<L> = Family<L, Histogram, fn() -> Histogram>;

/// 50 us to about 100 s, doubling.
fn latency_histogram() -> Histogram {
    Histogram::new(exponential_buckets(5e-5, 2.0, 22))
}

/// The service's metrics registry.
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    requests: Family<RequestLabels, Counter>,
    latency: HistogramFamily<LatencyLabels>,
    inference: HistogramFamily<ModelLabels>,
    queue_depth: Gauge,
    active_jobs: Gauge,
    missions: Gauge,
}

impl Default for Metrics {
    fn default() -> Self {
        let mut registry = Registry::with_prefix("covplan");
        let requests = Family::<RequestLabels, Counter>::default();
        let latency: HistogramFamily<LatencyLabels> = Family::new_with_constructor(latency_histogram);
        let inference: HistogramFamily<ModelLabels> = Family::new_with_constructor(latency_histogram);
        let (queue_depth, active_jobs, missions) = (Gauge::default(), Gauge::default(), Gauge::default());
        registry.register(
            "requests",
            "Requests answered, by operation, transport and status",
            requests.clone(),
        );
        registry.register(
            "request_duration_seconds",
            "Time to answer a request (to the response headers for streams)",
            latency.clone(),
        );
        registry.register(
            "inference_duration_seconds",
            "Time of one NextActions forward pass and decoding, on a worker",
            inference.clone(),
        );
        registry.register("queue_depth", "Requests computing or waiting for a worker", queue_depth.clone());
        registry.register("plan_jobs_active", "Plan jobs queued or running", active_jobs.clone());
        registry.register("missions", "Missions stored", missions.clone());
        Self { registry, requests, latency, inference, queue_depth, active_jobs, missions }
    }
}

impl Metrics {
    /// Counts one answered request and its latency.
    pub fn observe_request(&self, operation: &str, transport: &'static str, code: &str, elapsed: Duration) {
        let (operation, transport) = (operation.to_string(), transport.to_string());
        self.requests
            .get_or_create(&RequestLabels {
                operation: operation.clone(),
                transport: transport.clone(),
                code: code.to_string(),
            })
            .inc();
        self.latency.get_or_create(&LatencyLabels { operation, transport }).observe(elapsed.as_secs_f64());
    }

    /// Records one forward pass of `model`.
    pub fn observe_inference(&self, model: &str, elapsed: Duration) {
        self.inference
            .get_or_create(&ModelLabels { model: model.to_string() })
            .observe(elapsed.as_secs_f64());
    }

    /// The text exposition format, with the gauges set to the values given.
    pub fn encode(&self, queue_depth: usize, active_jobs: usize, missions: usize) -> String {
        self.queue_depth.set(queue_depth as i64);
        self.active_jobs.set(active_jobs as i64);
        self.missions.set(missions as i64);
        let mut out = String::new();
        // Writing to a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut out, &self.registry);
        out
    }
}
