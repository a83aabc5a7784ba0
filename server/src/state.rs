//! What every request shares: the datasets, the model, the cache and its flights, the
//! hot cache, load control, metrics and the settings.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

use axum::http::HeaderValue;
use treeon_cache::{Cache, Flights};
use treeon_model::Reconstructor;
use treeon_tiles::Dataset;

use crate::error::ApiError;
use crate::hot::{Hot, Variants};
use crate::http;
use crate::load::Load;
use crate::metrics::Metrics;
use crate::options::{HttpConfig, LoadConfig};

/// A dataset's two tilesets: implicit (constant, the default) and explicit (the whole
/// quadtree; it reads the height rasters over the whole dataset).
#[derive(Default)]
pub struct Tilesets {
    pub implicit: tokio::sync::OnceCell<Arc<Variants>>,
    pub explicit: tokio::sync::OnceCell<Arc<Variants>>,
}

/// Shared by every request.
pub struct AppState {
    /// The first dataset also answers the short routes (`/trees/…`).
    pub datasets: Vec<Arc<Dataset>>,
    pub model: Arc<dyn Reconstructor>,
    pub metrics: Metrics,
    pub data_dir: PathBuf,
    /// Each dataset's `tileset.json`s, built on first request and kept for the life of the
    /// process: they depend only on the rasters, the settings and the model, which a
    /// running server does not change. Cells per dataset name: concurrent first requests
    /// build one once.
    pub tilesets: HashMap<String, Tilesets>,
    /// Cached tile responses in memory with their compressed variants (see [`crate::hot`]);
    /// used only with a cache (every hit is checked against its index).
    pub hot: Hot,
    /// Tile computations: single-flight, through the cache when there is one.
    pub flights: Arc<Flights<ApiError>>,
    /// The built map viewer served at `/` (see [`crate::routes::viewer`]); none: `/` answers 404.
    pub viewer_dir: Option<PathBuf>,
    /// Bounds the tiles computed at once (CPU- and memory-heavy) and those waiting.
    pub load: Load,
    pub http: HttpConfig,
    /// Bearer token of the admin endpoints; none: they are off.
    pub admin_token: Option<String>,
    /// Why the configured cache is off (its index failed the integrity check at start):
    /// `/readyz` says degraded and `treeon_cache_degraded` is 1.
    pub cache_damage: Option<String>,
    /// Header values sent on every tile response, made once.
    pub(crate) model_header: HeaderValue,
    pub(crate) cache_control: HeaderValue,
}

impl AppState {
    pub fn new(
        datasets: Vec<Arc<Dataset>>,
        model: Arc<dyn Reconstructor>,
        data_dir: PathBuf,
        cache: Option<Arc<Cache>>,
        http: HttpConfig,
        load: LoadConfig,
        admin_token: Option<String>,
    ) -> Self {
        let metrics = Metrics::new(model.info());
        let tilesets = datasets
            .iter()
            .map(|d| (d.name().to_owned(), Default::default()))
            .collect();
        let model_header = HeaderValue::from_str(&model.info().header_value())
            .unwrap_or(HeaderValue::from_static("unknown"));
        let hot = Hot::new(if cache.is_some() {
            http.hot_cache_bytes
        } else {
            0
        });
        if let Some(stamp) = cache.as_ref().and_then(|c| c.purge_stamp()) {
            hot.unchanged_since_purge(stamp);
        }
        Self {
            load: Load::new(load, &metrics),
            metrics,
            viewer_dir: None,
            datasets,
            model,
            data_dir,
            tilesets,
            hot,
            flights: Arc::new(Flights::new(cache)),
            cache_control: http::cache_control(http.max_age),
            http,
            admin_token,
            cache_damage: None,
            model_header,
        }
    }

    /// Records that the configured cache could not be used (see [`AppState::cache_damage`]).
    pub fn with_cache_damage(mut self, damage: Option<String>) -> Self {
        self.metrics.cache_degraded.set(i64::from(damage.is_some()));
        self.cache_damage = damage;
        self
    }

    /// Serves the map viewer from `dir` (a built `viewer/dist`).
    pub fn with_viewer(mut self, dir: Option<PathBuf>) -> Self {
        // Canonical, so that files are checked to resolve inside it (links included).
        self.viewer_dir = dir.map(|d| d.canonicalize().unwrap_or(d));
        self
    }
}

pub type SharedState = Arc<AppState>;
