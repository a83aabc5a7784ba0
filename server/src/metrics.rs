//! Prometheus metrics: requests by route and status, latency histograms, tiles computed,
//! trees reconstructed, per-stage times, errors, and which model serves.

use prometheus::core::Collector;
use prometheus::{
    Encoder, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, IntGaugeVec, Opts,
    Registry, TextEncoder,
};
use treeon_model::ModelInfo;

#[derive(Clone)]
pub struct Metrics {
    registry: Registry,
    pub requests: IntCounterVec,
    pub latency: HistogramVec,
    pub tiles: IntCounterVec,
    pub trees: IntCounterVec,
    pub points: IntCounterVec,
    pub stages: HistogramVec,
    pub errors: IntCounterVec,
    /// Tile responses by where they came from: `hit`, `miss` (computed), `joined`
    /// (waited for a concurrent computation of the same tile).
    pub cache_requests: IntCounterVec,
    /// Bytes read from (`read`) and written to (`written`) the cache.
    pub cache_bytes: IntCounterVec,
    pub cache_errors: IntCounterVec,
    pub cache_purged: IntCounterVec,
    /// 1 while the cache is off because its index failed the integrity check at start.
    pub cache_degraded: IntGauge,
    /// Tile computations running now / admitted and waiting for a slot.
    pub tiles_in_flight: IntGauge,
    pub tiles_queued: IntGauge,
    /// Requests refused by load control, by reason: `queue_full`, `timeout`.
    pub rejected: IntCounterVec,
    /// Tile requests by what the in-memory hot cache had: `hit`, `miss`, `stale` (held,
    /// but the index no longer names those bytes: dropped).
    pub hot_requests: IntCounterVec,
    /// Entries and bytes (bodies and compressed variants) in the hot cache, and the
    /// entries it evicted to stay within its budget (set from the cache when rendered).
    pub hot_entries: IntGauge,
    pub hot_bytes: IntGauge,
    pub hot_evictions: IntCounter,
    /// Compressed variants made, by encoding (once per response held in memory).
    pub compressed: IntCounterVec,
    /// 304 tile answers by what the tag was checked against: `memory` (the hot cache)
    /// or `index` (the cache index row; the bytes are not read).
    pub not_modified: IntCounterVec,
    /// Client connections open now, and the accepts that waited because the connection
    /// limit was reached ([`crate::listen`]).
    pub connections_open: IntGauge,
    pub connections_limited: IntCounter,
}

/// Registers a collector built from static names; a failure is a programming error.
fn register<C: Collector + Clone + 'static>(
    registry: &Registry,
    c: Result<C, prometheus::Error>,
) -> C {
    let c = c.expect("static metric definition");
    registry
        .register(Box::new(c.clone()))
        .expect("metric names are unique");
    c
}

const LATENCY_BUCKETS: [f64; 15] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
];

impl Metrics {
    pub fn new(model: &ModelInfo) -> Self {
        let registry = Registry::new_custom(Some("treeon".into()), None).expect("static prefix");
        let r = &registry;
        let counter = |name: &str, help: &str, labels: &[&str]| {
            register(r, IntCounterVec::new(Opts::new(name, help), labels))
        };
        let histogram = |name: &str, help: &str, labels: &[&str]| {
            let opts = HistogramOpts::new(name, help).buckets(LATENCY_BUCKETS.to_vec());
            register(r, HistogramVec::new(opts, labels))
        };
        let gauge = |name: &str, help: &str, labels: &[&str]| {
            register(r, IntGaugeVec::new(Opts::new(name, help), labels))
        };
        let requests = counter(
            "http_requests_total",
            "HTTP requests by route template and status code",
            &["route", "status"],
        );
        let latency = histogram(
            "http_request_duration_seconds",
            "HTTP request latency by route template",
            &["route"],
        );
        let tiles = counter(
            "tiles_computed_total",
            "Tiles computed by dataset and format",
            &["dataset", "format"],
        );
        let trees = counter(
            "trees_reconstructed_total",
            "Trees reconstructed by dataset",
            &["dataset"],
        );
        let points = counter(
            "points_generated_total",
            "Points written into tiles by dataset",
            &["dataset"],
        );
        let stages = histogram(
            "tile_stage_duration_seconds",
            "Time per tile in each pipeline stage",
            &["stage"],
        );
        let errors = counter("errors_total", "Errors by kind", &["kind"]);
        let cache_requests = counter(
            "cache_requests_total",
            "Tile responses by format and cache result (hit, miss, joined)",
            &["format", "result"],
        );
        let cache_bytes = counter(
            "cache_bytes_total",
            "Bytes read from and written to the tile cache",
            &["direction"],
        );
        let cache_errors = counter(
            "cache_errors_total",
            "Failed cache operations (the tile is still served) by operation",
            &["op"],
        );
        let cache_purged = counter(
            "cache_purged_total",
            "Cache entries removed by purges, by origin (http, cli)",
            &["origin"],
        );
        let plain_gauge =
            |name: &str, help: &str| register(r, IntGauge::with_opts(Opts::new(name, help)));
        let cache_degraded = plain_gauge(
            "cache_degraded",
            "1 when the cache index failed its integrity check at start and tiles are served uncached",
        );
        let tiles_in_flight = plain_gauge("tiles_in_flight", "Tile computations running now");
        let tiles_queued = plain_gauge(
            "tiles_queued",
            "Tile computations admitted and waiting for a compute slot",
        );
        let rejected = counter(
            "rejected_total",
            "Requests refused by load control, by reason (queue_full, timeout)",
            &["reason"],
        );
        let hot_requests = counter(
            "hot_cache_requests_total",
            "Tile requests by what the in-memory hot cache held (hit, miss, stale)",
            &["result"],
        );
        let hot_entries = plain_gauge("hot_cache_entries", "Responses held in the hot cache");
        let hot_bytes = plain_gauge(
            "hot_cache_bytes",
            "Bytes held in the hot cache (bodies and compressed variants)",
        );
        let hot_evictions = register(
            r,
            IntCounter::with_opts(Opts::new(
                "hot_cache_evictions_total",
                "Responses evicted from the hot cache to stay within its budget",
            )),
        );
        let connections_open = plain_gauge("http_connections", "Client connections open now");
        let connections_limited = register(
            r,
            IntCounter::with_opts(Opts::new(
                "http_connections_limited_total",
                "Accepts that waited for a connection to close (max_connections reached)",
            )),
        );
        let compressed = counter(
            "compressed_variants_total",
            "Compressed response variants made (once per response held), by encoding",
            &["encoding"],
        );
        let not_modified = counter(
            "not_modified_total",
            "304 tile answers by what the tag was checked against (memory, index); no bytes read",
            &["source"],
        );
        gauge(
            "model_info",
            "The reconstruction model in service (always 1)",
            &["name", "version", "backend", "is_network"],
        )
        .with_label_values(&[
            &model.name,
            &model.version,
            &model.backend,
            &model.is_network.to_string(),
        ])
        .set(1);
        gauge("build_info", "treeon build (always 1)", &["version"])
            .with_label_values(&[env!("CARGO_PKG_VERSION")])
            .set(1);
        Self {
            registry,
            requests,
            latency,
            tiles,
            trees,
            points,
            stages,
            errors,
            cache_requests,
            cache_bytes,
            cache_errors,
            cache_purged,
            cache_degraded,
            tiles_in_flight,
            tiles_queued,
            rejected,
            hot_requests,
            hot_entries,
            hot_bytes,
            hot_evictions,
            compressed,
            not_modified,
            connections_open,
            connections_limited,
        }
    }

    /// Sets the hot cache's gauges and eviction count from its statistics.
    pub fn observe_hot(&self, stats: crate::hot::HotStats) {
        self.hot_entries.set(stats.entries as i64);
        self.hot_bytes.set(stats.bytes as i64);
        let counted = self.hot_evictions.get();
        self.hot_evictions
            .inc_by(stats.evicted.saturating_sub(counted));
    }

    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        TextEncoder::new()
            .encode(&self.registry.gather(), &mut buf)
            .expect("text encoding into memory");
        String::from_utf8(buf).expect("prometheus text is UTF-8")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_model_info_and_counters() {
        let info = ModelInfo {
            name: "m".into(),
            version: "7".into(),
            is_network: false,
            backend: "cpu".into(),
        };
        let m = Metrics::new(&info);
        m.requests.with_label_values(&["/healthz", "200"]).inc();
        let text = m.render();
        assert!(
            text.contains(
                r#"treeon_model_info{backend="cpu",is_network="false",name="m",version="7"} 1"#
            ),
            "{text}"
        );
        assert!(text.contains(r#"treeon_http_requests_total{route="/healthz",status="200"} 1"#));
    }
}
