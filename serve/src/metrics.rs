//! The service's Prometheus metrics (OpenMetrics text at `GET /metrics`): requests by endpoint and
//! status, latency per endpoint and per stage, queue depth, work dropped before it finished, and
//! the connections open and closed by the server.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::Registry;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RequestLabels {
    pub endpoint: String,
    pub status: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct EndpointLabels {
    pub endpoint: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct StageLabels {
    pub stage: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct OutcomeLabels {
    pub outcome: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ReasonLabels {
    pub reason: String,
}

type Histograms<L> = Family<L, Histogram, fn() -> Histogram>;

fn seconds_buckets() -> Histogram {
    // 1 ms .. ~131 s.
    Histogram::new(exponential_buckets(0.001, 2.0, 18))
}

/// Every metric, registered once.
pub struct Metrics {
    registry: Registry,
    pub requests: Family<RequestLabels, Counter>,
    pub latency: Histograms<EndpointLabels>,
    pub stages: Histograms<StageLabels>,
    pub queue_depth: Gauge,
    pub dropped: Family<ReasonLabels, Counter>,
    pub connections: Gauge,
    pub connections_closed: Family<ReasonLabels, Counter>,
    pub prefix_lookups: Family<OutcomeLabels, Counter>,
    pub prefix_cache_bytes: Gauge,
    /// Running mean of the worker's time per job (microseconds), for `Retry-After`.
    service_us: AtomicU64,
}

impl Default for Metrics {
    fn default() -> Self {
        let mut registry = Registry::default();
        let requests = Family::<RequestLabels, Counter>::default();
        registry.register(
            "graspmolmo_requests",
            "HTTP requests answered, by endpoint and status (499: the client went away first)",
            requests.clone(),
        );
        let latency: Histograms<EndpointLabels> = Family::new_with_constructor(seconds_buckets);
        registry.register(
            "graspmolmo_request_duration_seconds",
            "Time from a request's arrival to its answer, by endpoint",
            latency.clone(),
        );
        let stages: Histograms<StageLabels> = Family::new_with_constructor(seconds_buckets);
        registry.register(
            "graspmolmo_stage_duration_seconds",
            "Time per stage of the work: queue, vision and prefix (a frame not in the prefix cache), prefill (each task's own prompt), decode, match, propose",
            stages.clone(),
        );
        let queue_depth = Gauge::default();
        registry.register(
            "graspmolmo_queue_depth",
            "Requests waiting for the model worker",
            queue_depth.clone(),
        );
        let dropped = Family::<ReasonLabels, Counter>::default();
        registry.register(
            "graspmolmo_dropped_work",
            "Queued or running work dropped before it finished, by reason (timeout, disconnect)",
            dropped.clone(),
        );
        let connections = Gauge::default();
        registry.register(
            "graspmolmo_connections",
            "Open client connections (at most --max-connections)",
            connections.clone(),
        );
        let connections_closed = Family::<ReasonLabels, Counter>::default();
        registry.register(
            "graspmolmo_connections_closed",
            "Connections the server closed, by reason: header_timeout (no complete request head within --header-timeout, idle keep-alive included), evicted (the longest idle, to make room), refused (503: no room)",
            connections_closed.clone(),
        );
        let prefix_lookups = Family::<OutcomeLabels, Counter>::default();
        registry.register(
            "graspmolmo_prefix_cache_lookups",
            "Frames of predict requests looked up in the prefix cache (BOS and the image block run through the decoder), by outcome: hit (no vision encoding or prefix run), miss",
            prefix_lookups.clone(),
        );
        let prefix_cache_bytes = Gauge::default();
        registry.register(
            "graspmolmo_prefix_cache_bytes",
            "Bytes of frames' prefixes held (at most --prefix-cache)",
            prefix_cache_bytes.clone(),
        );
        Self {
            registry,
            prefix_lookups,
            prefix_cache_bytes,
            requests,
            latency,
            stages,
            queue_depth,
            dropped,
            connections,
            connections_closed,
            service_us: AtomicU64::new(0),
        }
    }
}

impl Metrics {
    pub fn request(&self, endpoint: &str, status: u16, took: Duration) {
        self.requests
            .get_or_create(&RequestLabels {
                endpoint: endpoint.to_string(),
                status: status.to_string(),
            })
            .inc();
        self.latency
            .get_or_create(&EndpointLabels {
                endpoint: endpoint.to_string(),
            })
            .observe(took.as_secs_f64());
    }

    /// A predict request's frame looked up in the prefix cache, and what the cache holds after.
    pub fn prefix_cache(&self, hit: bool, bytes: usize) {
        self.prefix_lookups
            .get_or_create(&OutcomeLabels {
                outcome: if hit { "hit" } else { "miss" }.to_string(),
            })
            .inc();
        self.prefix_cache_bytes
            .set(i64::try_from(bytes).unwrap_or(i64::MAX));
    }

    pub fn stage(&self, stage: &str, ms: f64) {
        self.stages
            .get_or_create(&StageLabels {
                stage: stage.to_string(),
            })
            .observe(ms / 1e3);
    }

    pub fn dropped(&self, reason: &str) {
        self.dropped
            .get_or_create(&ReasonLabels {
                reason: reason.to_string(),
            })
            .inc();
    }

    pub fn connection_closed(&self, reason: &str) {
        self.connections_closed
            .get_or_create(&ReasonLabels {
                reason: reason.to_string(),
            })
            .inc();
    }

    /// Folds one job's time into the running mean (weight 1/8).
    pub fn served(&self, took: Duration) {
        let us = took.as_micros().min(u64::MAX as u128) as u64;
        let old = self.service_us.load(Ordering::Relaxed);
        let new = if old == 0 { us } else { old - old / 8 + us / 8 };
        self.service_us.store(new, Ordering::Relaxed);
    }

    /// Seconds a client should wait before retrying with `waiting` jobs ahead (at least 1).
    pub fn retry_after(&self, waiting: usize) -> u64 {
        let per_job = self.service_us.load(Ordering::Relaxed) as f64 / 1e6;
        ((per_job * (waiting as f64 + 1.0)).ceil() as u64).max(1)
    }

    /// The OpenMetrics text exposition.
    pub fn encode(&self) -> String {
        let mut out = String::new();
        // Writing into a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut out, &self.registry);
        out
    }
}
