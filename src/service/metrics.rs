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
    unauthenticated: Counter,
    sim_steps: Counter,
    model_reloads: Counter,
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
        let unauthenticated = Counter::default();
        registry.register(
            "unauthenticated_requests",
            "Requests refused for a missing or wrong bearer token (not counted in covplan_requests)",
            unauthenticated.clone(),
        );
        let sim_steps = Counter::default();
        registry.register("simulation_steps", "Steps of simulated missions started", sim_steps.clone());
        let model_reloads = Counter::default();
        registry.register(
            "model_reloads",
            "Reloads of the model set (SIGHUP or ReloadModels)",
            model_reloads.clone(),
        );
        Self {
            registry,
            requests,
            latency,
            inference,
            queue_depth,
            active_jobs,
            missions,
            unauthenticated,
            sim_steps,
            model_reloads,
        }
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

    /// Counts one simulated mission step.
    pub fn observe_sim_step(&self) {
        self.sim_steps.inc();
    }

    /// Counts one reload of the model set.
    pub fn observe_model_reload(&self) {
        self.model_reloads.inc();
    }

    /// Counts one request refused by authentication.
    pub fn observe_unauthenticated(&self) {
        self.unauthenticated.inc();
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

/// The content type of [`Metrics::encode`]'s output (OpenMetrics 1.0).
pub const OPENMETRICS_CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// The content type of [`prometheus_text`]'s output (the Prometheus text format 0.0.4).
pub const PROMETHEUS_CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

/// An OpenMetrics exposition in the older Prometheus text format, for scrapers and tools that do not ask
/// for OpenMetrics (`promtool check metrics`, curl): counter families are named by their `_total`
/// samples, and the `# UNIT` and `# EOF` lines go.
pub fn prometheus_text(openmetrics: &str) -> String {
    let counters: std::collections::HashSet<&str> =
        openmetrics.lines().filter_map(|l| l.strip_prefix("# TYPE ")?.strip_suffix(" counter")).collect();
    let mut out = String::with_capacity(openmetrics.len());
    for line in openmetrics.lines() {
        if line == "# EOF" || line.starts_with("# UNIT ") {
            continue;
        }
        let renamed = ["# HELP ", "# TYPE "].iter().find_map(|prefix| {
            let rest = line.strip_prefix(prefix)?;
            let (name, tail) = rest.split_once(' ')?;
            counters.contains(name).then(|| format!("{prefix}{name}_total {tail}"))
        });
        match renamed {
            Some(l) => out.push_str(&l),
            None => out.push_str(line),
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_are_named_by_their_samples_in_the_prometheus_format() {
        let m = Metrics::default();
        m.observe_request("NextActions", "grpc", "Ok", Duration::from_millis(2));
        let om = m.encode(1, 0, 0);
        assert!(om.ends_with("# EOF\n"));
        let text = prometheus_text(&om);
        assert!(text.contains("# TYPE covplan_requests_total counter"), "{text}");
        assert!(text.contains("# HELP covplan_requests_total "), "{text}");
        assert!(!text.contains("# EOF") && !text.contains("# UNIT"));
        assert!(text.contains("covplan_queue_depth 1"));
    }
}
