//! Prometheus metrics: requests by route and status, latency histograms, tiles computed,
//! trees reconstructed, per-stage times, errors, and which model serves.

use prometheus::{
    Encoder, HistogramOpts, HistogramVec, IntCounterVec, IntGaugeVec, Opts, Registry, TextEncoder,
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
}

impl Metrics {
    pub fn new(model: &ModelInfo) -> Self {
        let registry = Registry::new_custom(Some("treeon".into()), None).expect("static prefix");
        let requests = IntCounterVec::new(
            Opts::new(
                "http_requests_total",
                "HTTP requests by route template and status code",
            ),
            &["route", "status"],
        )
        .expect("static metric");
        let latency = HistogramVec::new(
            HistogramOpts::new(
                "http_request_duration_seconds",
                "HTTP request latency by route template",
            )
            .buckets(vec![
                0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0,
                10.0, 30.0,
            ]),
            &["route"],
        )
        .expect("static metric");
        let tiles = IntCounterVec::new(
            Opts::new(
                "tiles_computed_total",
                "Tiles computed by dataset and format",
            ),
            &["dataset", "format"],
        )
        .expect("static metric");
        let trees = IntCounterVec::new(
            Opts::new(
                "trees_reconstructed_total",
                "Trees reconstructed by dataset",
            ),
            &["dataset"],
        )
        .expect("static metric");
        let points = IntCounterVec::new(
            Opts::new(
                "points_generated_total",
                "Points written into tiles by dataset",
            ),
            &["dataset"],
        )
        .expect("static metric");
        let stages = HistogramVec::new(
            HistogramOpts::new(
                "tile_stage_duration_seconds",
                "Time per tile in each pipeline stage",
            )
            .buckets(vec![
                0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
            ]),
            &["stage"],
        )
        .expect("static metric");
        let errors = IntCounterVec::new(Opts::new("errors_total", "Errors by kind"), &["kind"])
            .expect("static metric");
        let model_info = IntGaugeVec::new(
            Opts::new(
                "model_info",
                "The reconstruction model in service (always 1)",
            ),
            &["name", "version", "backend", "is_network"],
        )
        .expect("static metric");
        model_info
            .with_label_values(&[
                &model.name,
                &model.version,
                &model.backend,
                &model.is_network.to_string(),
            ])
            .set(1);
        let build = IntGaugeVec::new(
            Opts::new("build_info", "treeon build (always 1)"),
            &["version"],
        )
        .expect("static metric");
        build.with_label_values(&[env!("CARGO_PKG_VERSION")]).set(1);
        for c in [&requests, &tiles, &trees, &points, &errors] {
            registry
                .register(Box::new(c.clone()))
                .expect("unique metric");
        }
        for h in [&latency, &stages] {
            registry
                .register(Box::new(h.clone()))
                .expect("unique metric");
        }
        registry
            .register(Box::new(model_info))
            .expect("unique metric");
        registry.register(Box::new(build)).expect("unique metric");
        Self {
            registry,
            requests,
            latency,
            tiles,
            trees,
            points,
            stages,
            errors,
        }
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
