//! The HTTP application: state, routes and handlers.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::extract::DefaultBodyLimit;
use axum::extract::rejection::{PathRejection, QueryRejection};
use axum::extract::{MatchedPath, Path, Query, Request, State};
use axum::http::{HeaderMap, HeaderName, HeaderValue, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodRouter, get, post};
use axum::{Json, Router};
use serde_json::json;
use tower_http::request_id::{
    MakeRequestId, PropagateRequestIdLayer, RequestId, SetRequestIdLayer,
};
use tower_http::trace::TraceLayer;
use treeon_cache::{Cache, CacheKey, CacheOp, Entry, FlightError, Flights, Source};
use treeon_model::{ModelInfo, Reconstructor};
use treeon_tiles::crs::PointCrs;
use treeon_tiles::geojson::FeatureGeometry;
use treeon_tiles::{Dataset, TileId, TileOutput, TilesError};

use crate::admin;
use crate::error::ApiError;
use crate::hot::{Encoding, Hot, Variants};
use crate::http;
use crate::load::Load;
use crate::metrics::Metrics;
use crate::options::{HttpConfig, LoadConfig};

/// Shared by every request.
pub struct AppState {
    /// The first dataset also answers the short routes (`/trees/…`).
    pub datasets: Vec<Arc<Dataset>>,
    pub model: Arc<dyn Reconstructor>,
    pub metrics: Metrics,
    pub data_dir: PathBuf,
    /// Each dataset's `tileset.json`, built on first request (it reads the height rasters
    /// over the whole dataset) and kept for the life of the process: it depends only on the
    /// rasters, the settings and the model, which a running server does not change.
    /// One cell per dataset name: concurrent first requests build it once.
    pub tilesets: HashMap<String, tokio::sync::OnceCell<Arc<Variants>>>,
    /// Cached tile responses in memory with their compressed variants (see [`crate::hot`]);
    /// used only with a cache (every hit is checked against its index).
    pub hot: Hot,
    /// Tile computations: single-flight, through the cache when there is one.
    pub flights: Arc<Flights<ApiError>>,
    /// The built map viewer served at `/` (see [`crate::viewer`]); none: `/` answers 404.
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
    model_header: HeaderValue,
    cache_control: HeaderValue,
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

static X_TREEON_MODEL: HeaderName = HeaderName::from_static("x-treeon-model");
static X_TREEON_TREES: HeaderName = HeaderName::from_static("x-treeon-trees");
static X_TREEON_CACHE: HeaderName = HeaderName::from_static("x-treeon-cache");
pub(crate) static X_REQUEST_ID: HeaderName = HeaderName::from_static("x-request-id");

/// Output formats of `/trees/{z}/{x}/{y}.{format}`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TileFormat {
    Las,
    Laz,
    /// 3D Tiles 1.1 content (glTF binary).
    Glb,
    /// The GeoJSON tree inventory.
    Json,
}

/// The extensions, as error messages list them.
const FORMATS: &str = "las, laz, glb, json";

impl TileFormat {
    pub const ALL: [TileFormat; 4] = [Self::Las, Self::Laz, Self::Glb, Self::Json];

    /// The format of an extension (`las`, `laz`, `glb`, `json`).
    pub fn parse(ext: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.name() == ext)
    }

    /// Whether the format holds the reconstructed clouds (the inventory holds trees only).
    pub fn needs_clouds(self) -> bool {
        self != Self::Json
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Las => "las",
            Self::Laz => "laz",
            Self::Glb => "glb",
            Self::Json => "json",
        }
    }

    /// Whether responses are sent compressed when the client accepts it: not LAZ, which
    /// is compressed already (gzip saves 1.2–1.6 % of it).
    pub fn compressible(self) -> bool {
        self != Self::Laz
    }

    pub fn content_type(self) -> &'static str {
        match self {
            Self::Las => "application/vnd.las",
            Self::Laz => "application/vnd.laszip",
            Self::Glb => "model/gltf-binary",
            Self::Json => "application/geo+json",
        }
    }
}

/// The query parameters of a tile request, each valid for some formats only.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TileOptions {
    /// `crs` (las, laz): `dataset` (default), `4978` or `3857`.
    pub crs: PointCrs,
    /// `geometry` (json): `apex` (default) or `crown`.
    pub geometry: FeatureGeometry,
}

impl TileOptions {
    /// Parses the query pairs for `format`: unknown names, repeated names, values out of
    /// range and parameters that the format does not take are `invalid_query` errors.
    pub fn parse(format: TileFormat, pairs: &[(String, String)]) -> Result<Self, ApiError> {
        let bad = |m: String| ApiError::bad_request("invalid_query", m);
        let mut opts = TileOptions::default();
        let mut seen = Vec::new();
        for (k, v) in pairs {
            if seen.contains(&k.as_str()) {
                return Err(bad(format!("query parameter {k:?} given twice")));
            }
            seen.push(k);
            let takes = |formats: &[TileFormat]| {
                if formats.contains(&format) {
                    Ok(())
                } else {
                    Err(bad(format!(
                        "query parameter {k:?} does not apply to .{}",
                        format.name()
                    )))
                }
            };
            match k.as_str() {
                // CesiumJS appends the tileset's `asset.tilesetVersion` to every content
                // request as `v`: a cache buster for the client, no option for the tile.
                "v" => takes(&[TileFormat::Glb])?,
                "crs" => {
                    takes(&[TileFormat::Las, TileFormat::Laz])?;
                    opts.crs = PointCrs::parse(v).ok_or_else(|| {
                        bad(format!("crs must be dataset, 4978 or 3857, got {v:?}"))
                    })?;
                }
                "geometry" => {
                    takes(&[TileFormat::Json])?;
                    opts.geometry = FeatureGeometry::parse(v)
                        .ok_or_else(|| bad(format!("geometry must be apex or crown, got {v:?}")))?;
                }
                _ => {
                    return Err(bad(format!(
                        "unknown query parameter {k:?}; known: crs (las, laz), geometry (json), v (glb)"
                    )));
                }
            }
        }
        Ok(opts)
    }

    /// The options in canonical form for the cache key: empty for the defaults.
    pub fn variant(&self) -> String {
        let mut parts = Vec::new();
        match self.crs {
            PointCrs::Dataset => {}
            PointCrs::Ecef => parts.push("crs=4978"),
            PointCrs::WebMercator => parts.push("crs=3857"),
        }
        match self.geometry {
            FeatureGeometry::Apex => {}
            FeatureGeometry::Crown => parts.push("geometry=crown"),
        }
        parts.join("&")
    }
}

/// One tile coordinate: canonical decimal only, no sign, no leading zeros (one tile, one
/// URL); else `invalid_tile`.
fn tile_number(name: &str, v: &str) -> Result<u64, ApiError> {
    let canonical =
        !v.is_empty() && v.bytes().all(|b| b.is_ascii_digit()) && (v == "0" || !v.starts_with('0'));
    canonical
        .then_some(())
        .and_then(|_| v.parse::<u64>().ok())
        .ok_or_else(|| {
            ApiError::bad_request(
                "invalid_tile",
                format!("{name} must be a non-negative integer, got {v:?}"),
            )
        })
}

/// The numbers of `z`, `x` and `y.ext` and the extension (every tile route's path);
/// `formats` names the accepted extensions when the extension is missing.
pub(crate) fn tile_parts<'a>(
    z: &str,
    x: &str,
    file: &'a str,
    formats: &str,
) -> Result<((u64, u64, u64), &'a str), ApiError> {
    let (y, ext) = file.rsplit_once('.').ok_or_else(|| {
        ApiError::bad_request(
            "missing_format",
            format!("{file:?} has no format extension; use one of {formats}"),
        )
    })?;
    let numbers = (
        tile_number("z", z)?,
        tile_number("x", x)?,
        tile_number("y", y)?,
    );
    Ok((numbers, ext))
}

/// Parses `z`, `x` and `y.ext` into a tile and a format, with errors a client can act on.
pub fn parse_tile(z: &str, x: &str, file: &str) -> Result<(TileId, TileFormat), ApiError> {
    let ((z, x, y), ext) = tile_parts(z, x, file, FORMATS)?;
    let format = TileFormat::parse(ext).ok_or_else(|| {
        ApiError::bad_request(
            "unknown_format",
            format!("unknown format {ext:?}; supported: {FORMATS}"),
        )
    })?;
    let tile =
        TileId::new(z, x, y).map_err(|e| ApiError::bad_request("invalid_tile", e.to_string()))?;
    Ok((tile, format))
}

/// Builds the router with every route, the metrics middleware, request ids and tracing.
pub fn router(state: SharedState) -> Router {
    let request_id = |req: &Request<Body>| {
        let id = req
            .headers()
            .get(&X_REQUEST_ID)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("-")
            .to_owned();
        tracing::info_span!("request", method = %req.method(), uri = %req.uri(), request_id = %id)
    };
    // Inner to outer: 304s, compression, tags of compressed bodies, then one layer for
    // metrics, URI limits and the timeout (so 304s, 414s and 504s are counted), CORS,
    // request ids, tracing. (Each layer costs a boxed service clone per request.)
    let mut app = routes()
        .into_iter()
        .fold(Router::new(), |r, (path, handler)| r.route(path, handler))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn(http::conditional))
        .layer(http::compression())
        .layer(middleware::from_fn(http::tag_encoded))
        .layer(middleware::from_fn_with_state(state.clone(), track));
    if let Some(cors) = http::cors(&state.http) {
        app = app.layer(cors);
    }
    app.layer(PropagateRequestIdLayer::new(X_REQUEST_ID.clone()))
        .layer(TraceLayer::new_for_http().make_span_with(request_id))
        .layer(SetRequestIdLayer::new(X_REQUEST_ID.clone(), FastRequestId))
        .layer(middleware::map_request(http::drop_odd_request_id))
        .with_state(state)
}

/// Request ids in the UUID v4 format, from a per-process random seed and a counter
/// (SplitMix64): unique within a process, unpredictable enough across processes, and
/// without the `getrandom` system call per request that a v4 UUID costs.
#[derive(Clone, Copy)]
struct FastRequestId;

impl MakeRequestId for FastRequestId {
    fn make_request_id<B>(&mut self, _: &Request<B>) -> Option<RequestId> {
        new_request_id().map(RequestId::new)
    }
}

/// A fresh request id (see [`FastRequestId`]).
pub(crate) fn new_request_id() -> Option<HeaderValue> {
    {
        use std::hash::{BuildHasher, Hasher};
        use std::sync::OnceLock;
        use std::sync::atomic::{AtomicU64, Ordering};
        static SEED: OnceLock<u64> = OnceLock::new();
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let seed = *SEED.get_or_init(|| {
            // RandomState is seeded from the OS once per process.
            let mut h = std::collections::hash_map::RandomState::new().build_hasher();
            h.write_u32(std::process::id());
            h.finish()
        });
        let mix = |mut z: u64| {
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^ (z >> 31)
        };
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let a = mix(seed.wrapping_add(n.wrapping_mul(0x9e37_79b9_7f4a_7c15)));
        let b = mix(a ^ seed.rotate_left(17));
        let id = format!(
            "{:08x}-{:04x}-4{:03x}-{:04x}-{:012x}",
            a >> 32,
            (a >> 16) & 0xffff,
            a & 0x0fff,
            0x8000 | ((b >> 48) & 0x3fff),
            b & 0xffff_ffff_ffff
        );
        HeaderValue::from_str(&id).ok()
    }
}

/// Every route with its handler (the OpenAPI document is checked against this list).
pub fn routes() -> Vec<(&'static str, MethodRouter<SharedState>)> {
    vec![
        ("/trees/{z}/{x}/{file}", get(tree_tile)),
        ("/datasets/{name}/trees/{z}/{x}/{file}", get(tree_tile)),
        ("/tileset.json", get(default_tileset)),
        ("/datasets/{name}/tileset.json", get(dataset_tileset)),
        ("/datasets", get(datasets)),
        ("/healthz", get(healthz)),
        ("/readyz", get(readyz)),
        ("/metrics", get(metrics)),
        ("/openapi.json", get(openapi)),
        (
            "/admin/purge",
            post(admin::purge).layer(DefaultBodyLimit::max(admin::MAX_BODY_BYTES)),
        ),
    ]
    .into_iter()
    .chain(crate::viewer::routes())
    .collect()
}

/// Counts and times every request by its route template (bounded label values), refuses
/// request targets that are too long (414) and bounds the rest by the timeout (504).
async fn track(State(state): State<SharedState>, req: Request, next: Next) -> Response {
    // MatchedPath holds an Arc<str>: cloning it allocates nothing.
    let matched = req.extensions().get::<MatchedPath>().cloned();
    let route = matched.as_ref().map_or("unmatched", MatchedPath::as_str);
    let start = Instant::now();
    let resp = match http::uri_too_long(req.uri()) {
        Some(refused) => refused,
        None => http::with_timeout(&state, req, next).await,
    };
    let m = &state.metrics;
    m.latency
        .with_label_values(&[route])
        .observe(start.elapsed().as_secs_f64());
    m.requests
        .with_label_values(&[route, resp.status().as_str()])
        .inc();
    resp
}

async fn method_not_allowed(req: Request) -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        format!(
            "{} is not allowed on {}; use {}",
            req.method(),
            req.uri().path(),
            if req.uri().path().starts_with("/admin/") {
                "POST"
            } else {
                "GET"
            }
        ),
    )
}

/// Path segments that are not valid UTF-8 (or otherwise unparseable) are client errors too.
pub(crate) fn path_error(e: PathRejection) -> ApiError {
    ApiError::bad_request("invalid_path", e.body_text())
}

async fn not_found(req: Request) -> ApiError {
    ApiError::not_found(
        "not_found",
        format!("no route for {} {}", req.method(), req.uri().path()),
    )
}

/// Query strings that are not `name=value` pairs.
pub(crate) fn query_error(e: QueryRejection) -> ApiError {
    ApiError::bad_request("invalid_query", e.body_text())
}

pub(crate) type QueryPairs = Result<Query<Vec<(String, String)>>, QueryRejection>;

/// The dataset of the short routes: the first configured.
pub(crate) fn default_dataset(state: &AppState) -> Result<Arc<Dataset>, ApiError> {
    state
        .datasets
        .first()
        .cloned()
        .ok_or_else(|| ApiError::not_found("no_dataset", "no dataset is configured"))
}

pub(crate) fn named_dataset(state: &AppState, name: &str) -> Result<Arc<Dataset>, ApiError> {
    state
        .datasets
        .iter()
        .find(|d| d.name() == name)
        .cloned()
        .ok_or_else(|| {
            ApiError::not_found(
                "unknown_dataset",
                format!("no dataset named {name:?}; see /datasets"),
            )
        })
}

/// What a tile route names: the dataset (`/datasets/{name}/…`, or the first dataset on
/// the short routes) and the path's `z`, `x` and `y.ext` — one extractor for every tile
/// route of either shape (trees, and the viewer's rasters).
pub(crate) struct TileTarget {
    pub ds: Arc<Dataset>,
    pub z: String,
    pub x: String,
    pub file: String,
}

impl axum::extract::FromRequestParts<SharedState> for TileTarget {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        state: &SharedState,
    ) -> Result<Self, ApiError> {
        let Path(mut params) = Path::<Vec<(String, String)>>::from_request_parts(parts, state)
            .await
            .map_err(path_error)?;
        // Tile numbers and the format are written as they are: `%31%38` is not zoom 18.
        if parts
            .uri
            .path()
            .rsplit('/')
            .take(3)
            .any(|s| s.contains('%'))
        {
            return Err(ApiError::bad_request(
                "invalid_tile",
                "tile numbers and the format are plain digits and letters, not percent-encoded",
            ));
        }
        let mut take = |name: &str| {
            params
                .iter()
                .position(|(k, _)| k == name)
                .map(|i| std::mem::take(&mut params[i].1))
        };
        let ds = match take("name") {
            Some(name) => named_dataset(state, &name)?,
            None => default_dataset(state)?,
        };
        Ok(Self {
            ds,
            z: take("z").unwrap_or_default(),
            x: take("x").unwrap_or_default(),
            file: take("file").unwrap_or_default(),
        })
    }
}

async fn tree_tile(
    State(state): State<SharedState>,
    target: TileTarget,
    headers: HeaderMap,
    query: QueryPairs,
) -> Result<Response, ApiError> {
    let TileTarget { ds, z, x, file } = target;
    tile(state, ds, &z, &x, &file, query, &headers).await
}

async fn tile(
    state: SharedState,
    ds: Arc<Dataset>,
    z: &str,
    x: &str,
    file: &str,
    query: QueryPairs,
    headers: &HeaderMap,
) -> Result<Response, ApiError> {
    let (tile, format) = parse_tile(z, x, file)?;
    let Query(pairs) = query.map_err(query_error)?;
    let opts = TileOptions::parse(format, &pairs)?;
    let (min, max) = (ds.config.min_zoom, ds.config.max_zoom);
    if tile.z < min || tile.z > max {
        return Err(ApiError::not_found(
            "zoom_out_of_range",
            format!(
                "dataset {:?} serves zoom {min} to {max}, not {}",
                ds.name(),
                tile.z
            ),
        ));
    }
    let info = state.model.info();
    let key = cache_key(&ds, info, tile, format, &opts);
    let id = key.id();
    let m = &state.metrics;
    let wanted = http::if_none_match(headers);
    let encoding = format
        .compressible()
        .then(|| Encoding::negotiate(headers))
        .flatten();
    if let Some(cache) = state.flights.cache() {
        // The response in memory, if the index still names its bytes.
        let held = match state.hot.get(&id) {
            None => {
                if state.hot.enabled() {
                    m.hot_requests.with_label_values(&["miss"]).inc();
                }
                None
            }
            Some(v) => {
                // SQLite: one stat of the purge marker; PostgreSQL: the entry's index row.
                let fresh = match cache.purge_stamp() {
                    Some(stamp) => Ok(state.hot.unchanged_since_purge(stamp)),
                    None => cache
                        .meta_id(&id)
                        .await
                        .map(|meta| meta.is_some_and(|m| m.sha256 == v.entry.sha256)),
                };
                match fresh {
                    Ok(true) => Some(v),
                    Ok(false) => {
                        state.hot.remove(&id);
                        m.hot_requests.with_label_values(&["stale"]).inc();
                        None
                    }
                    Err(e) => {
                        // The index is down: serve what is held (nothing can be purged now).
                        tracing::warn!(error = %e, "cache index lookup failed: serving from memory");
                        m.cache_errors.with_label_values(&["read"]).inc();
                        Some(v)
                    }
                }
            }
        };
        if let Some(v) = held {
            m.hot_requests.with_label_values(&["hit"]).inc();
            m.cache_requests
                .with_label_values(&[format.name(), Source::Hit.name()])
                .inc();
            if let Some(tag) = revalidated(&wanted, &v.etag) {
                m.not_modified.with_label_values(&["memory"]).inc();
                return Ok(not_modified_tile(&state, format, tag));
            }
            let size = v.entry.bytes.len() as u64;
            m.cache_bytes.with_label_values(&["read"]).inc_by(size);
            return Ok(tile_response(&state, format, &id, &v, encoding, Source::Hit).await);
        }
        // A revalidation is answered from the index row: the bytes are not read.
        if !wanted.is_empty() {
            match cache.meta_id(&id).await {
                Ok(Some(meta)) => {
                    let etag = HeaderValue::from_str(&meta.etag()).expect("hex in quotes");
                    if let Some(tag) = revalidated(&wanted, &etag) {
                        m.not_modified.with_label_values(&["index"]).inc();
                        m.cache_requests
                            .with_label_values(&[format.name(), Source::Hit.name()])
                            .inc();
                        return Ok(not_modified_tile(&state, format, tag));
                    }
                }
                Ok(None) => {}
                Err(e) => {
                    tracing::warn!(error = %e, "cache index lookup failed");
                    m.cache_errors.with_label_values(&["read"]).inc();
                }
            }
        }
    }
    let st = state.clone();
    let dataset = ds.clone();
    let fetched = state
        .flights
        .fetch(key, move || compute_entry(st, dataset, tile, format, opts))
        .await
        .map_err(|e| match e {
            FlightError::Compute(e) => e,
            FlightError::Aborted => {
                state.metrics.errors.with_label_values(&["panic"]).inc();
                tracing::error!(%tile, "tile task panicked");
                ApiError::internal("internal", "the tile computation failed unexpectedly")
            }
        })?;
    let size = fetched.entry.bytes.len() as u64;
    m.cache_requests
        .with_label_values(&[format.name(), fetched.source.name()])
        .inc();
    for op in &fetched.errors {
        m.cache_errors.with_label_values(&[op.name()]).inc();
    }
    let cached = state.flights.cache().is_some();
    let stored = cached && !fetched.errors.contains(&CacheOp::Write);
    match fetched.source {
        Source::Hit => m.cache_bytes.with_label_values(&["read"]).inc_by(size),
        Source::Miss if stored => m.cache_bytes.with_label_values(&["written"]).inc_by(size),
        _ => {}
    }
    let v = Arc::new(Variants::new(fetched.entry));
    // Kept in memory only what the cache holds (a later hit checks the index for it).
    if stored {
        state.hot.insert(id.clone(), v.clone());
    }
    Ok(tile_response(&state, format, &id, &v, encoding, fetched.source).await)
}

/// The tag to echo when `If-None-Match` (`wanted`) names the entity tagged `etag`.
pub(crate) fn revalidated(wanted: &[String], etag: &HeaderValue) -> Option<HeaderValue> {
    let etag_str = etag.to_str().ok()?;
    let tag = http::matching(wanted, etag_str)?;
    if tag == "*" {
        Some(etag.clone())
    } else {
        HeaderValue::from_str(tag).ok()
    }
}

/// `Vary: Accept-Encoding` for the formats sent compressed.
fn vary(format: TileFormat) -> Option<HeaderValue> {
    format
        .compressible()
        .then(|| HeaderValue::from_static("accept-encoding"))
}

/// A tile's 304: the tag the client holds, `Cache-Control`, `Vary`, and treeon's model
/// header (the same validators and caching headers as the 200 it stands for).
pub(crate) fn not_modified_tile(
    state: &AppState,
    format: TileFormat,
    tag: HeaderValue,
) -> Response {
    let mut resp = http::not_modified(Some(tag), Some(state.cache_control.clone()), vary(format));
    resp.headers_mut()
        .insert(X_TREEON_MODEL.clone(), state.model_header.clone());
    resp
}

/// A tile's 200 from its response in memory: the body in `encoding` when that is
/// smaller (compressed once, then kept; `tag_encoded` appends the encoding to the tag).
async fn tile_response(
    state: &AppState,
    format: TileFormat,
    id: &str,
    v: &Arc<Variants>,
    encoding: Option<Encoding>,
    source: Source,
) -> Response {
    let body = encoded_body(v, encoding, |added, enc| {
        state.metrics.compressed.with_label_values(&[enc]).inc();
        state.hot.account(id, v, added);
    })
    .await;
    tile_response_from(state, format, v, body, source)
}

/// A tile's 200 with `body` (a compressed variant) or the identity bytes: what
/// [`tile_response`] answers (before [`http::tag_encoded`]).
pub(crate) fn tile_response_from(
    state: &AppState,
    format: TileFormat,
    v: &Variants,
    body: Option<(bytes::Bytes, Encoding)>,
    source: Source,
) -> Response {
    let mut resp = respond(state, format.content_type(), v, body);
    let h = resp.headers_mut();
    if let Some(vary) = vary(format) {
        h.insert(header::VARY, vary);
    }
    h.insert(X_TREEON_MODEL.clone(), state.model_header.clone());
    h.insert(X_TREEON_TREES.clone(), HeaderValue::from(v.entry.trees));
    h.insert(
        X_TREEON_CACHE.clone(),
        HeaderValue::from_static(source.name()),
    );
    resp
}

/// A 200 with the response's bytes (or its `encoding` variant, made on first use: then
/// `made` is told its size and the encoding), its `ETag` and the configured `Cache-Control`.
async fn represent(
    state: &AppState,
    content_type: &'static str,
    v: &Variants,
    encoding: Option<Encoding>,
    made: impl FnOnce(usize, &'static str),
) -> Response {
    let body = encoded_body(v, encoding, made).await;
    respond(state, content_type, v, body)
}

/// The response's body in `encoding` if that is smaller (made on first use: then `made`
/// is told its size and the encoding); None: the identity bytes.
async fn encoded_body(
    v: &Variants,
    encoding: Option<Encoding>,
    made: impl FnOnce(usize, &'static str),
) -> Option<(bytes::Bytes, Encoding)> {
    let enc = encoding?;
    let (packed, new) = v.encoded(enc).await;
    let p = packed?;
    if new {
        made(p.len(), enc.name());
    }
    Some((p, enc))
}

/// A 200 with `body` or the identity bytes, its identity `ETag` (the
/// [`http::tag_encoded`] layer appends the encoding) and the configured `Cache-Control`.
fn respond(
    state: &AppState,
    content_type: &'static str,
    v: &Variants,
    body: Option<(bytes::Bytes, Encoding)>,
) -> Response {
    let mut resp = match &body {
        Some((p, _)) => Body::from(p.clone()).into_response(),
        None => Body::from(v.entry.bytes.clone()).into_response(),
    };
    let h = resp.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    h.insert(header::ETAG, v.etag.clone());
    h.insert(header::CACHE_CONTROL, state.cache_control.clone());
    if let Some((_, enc)) = body {
        h.insert(
            header::CONTENT_ENCODING,
            HeaderValue::from_static(enc.name()),
        );
    }
    resp
}

/// The cache key of a tile response (also what `treeon seed` will fill and skip by).
pub fn cache_key(
    ds: &Dataset,
    model: &ModelInfo,
    tile: TileId,
    format: TileFormat,
    opts: &TileOptions,
) -> CacheKey {
    CacheKey {
        dataset: ds.name().to_owned(),
        data_version: ds.data_version.clone(),
        // The inventory reconstructs nothing: a new model keeps it.
        model_version: if format.needs_clouds() {
            model.key()
        } else {
            String::new()
        },
        z: tile.z,
        x: tile.x,
        y: tile.y,
        format: format.name().to_owned(),
        variant: opts.variant(),
    }
}

/// Computes and encodes one tile (blocking): the pipeline's output, the bytes and the
/// encoding time.
pub fn encode_tile(
    dataset: &Dataset,
    model: &dyn Reconstructor,
    tile: TileId,
    format: TileFormat,
    opts: TileOptions,
) -> Result<(TileOutput, Vec<u8>, Duration), TilesError> {
    let out = compute_output(dataset, model, tile, format.needs_clouds())?;
    let t = Instant::now();
    let bytes = encode_output(dataset, &out, format, opts)?;
    Ok((out, bytes, t.elapsed()))
}

/// Runs the pipeline over one tile (blocking): the trees with their clouds, or the trees
/// only when no cloud is needed (the inventory), which skips the reconstruction. Both
/// give the same trees in the same order.
pub fn compute_output(
    dataset: &Dataset,
    model: &dyn Reconstructor,
    tile: TileId,
    clouds: bool,
) -> Result<TileOutput, TilesError> {
    if clouds {
        treeon_tiles::compute_tile(dataset, tile, model)
    } else {
        treeon_tiles::tile_trees(dataset, tile)
    }
}

/// Encodes a computed tile in one format: the bytes a tile route answers with.
pub fn encode_output(
    dataset: &Dataset,
    out: &TileOutput,
    format: TileFormat,
    opts: TileOptions,
) -> Result<Vec<u8>, TilesError> {
    let wkt = &dataset.wkt;
    match format {
        TileFormat::Las | TileFormat::Laz => {
            treeon_tiles::las::encode(out, wkt, opts.crs, format == TileFormat::Laz)
        }
        TileFormat::Glb => treeon_tiles::glb::encode(out, wkt),
        TileFormat::Json => treeon_tiles::geojson::encode(out, wkt, opts.geometry),
    }
}

/// Computes one tile (a cold cache entry): admitted by load control, run on a blocking
/// thread that holds the compute slot until it ends, timed per stage.
async fn compute_entry(
    state: SharedState,
    ds: Arc<Dataset>,
    tile: TileId,
    format: TileFormat,
    opts: TileOptions,
) -> Result<Entry, ApiError> {
    let slot = state.load.admit()?.start().await?;
    let st = state.clone();
    let dataset = ds.clone();
    let result = tokio::task::spawn_blocking(move || {
        let _slot = slot;
        // The content hash too, while the slot is held and off the async workers.
        encode_tile(&dataset, st.model.as_ref(), tile, format, opts).map(|(out, bytes, encode)| {
            let entry = Entry::new(bytes, out.trees.len() as u64);
            (out, entry, encode)
        })
    })
    .await
    .map_err(|e| {
        state.metrics.errors.with_label_values(&["panic"]).inc();
        tracing::error!(error = %e, %tile, "tile task failed");
        ApiError::internal("internal", "the tile computation failed unexpectedly")
    })?;
    let (out, entry, encode) = result.map_err(|e| {
        if let TilesError::TileTooLarge { .. } = e {
            return ApiError::bad_request("tile_too_large", e.to_string());
        }
        state.metrics.errors.with_label_values(&["tile"]).inc();
        tracing::error!(error = %e, %tile, dataset = ds.name(), "tile failed");
        ApiError::internal("tile_failed", format!("tile {tile}: {e}"))
    })?;
    let m = &state.metrics;
    let t = out.timings;
    let stages = [
        ("read", t.read),
        ("segment", t.segment),
        ("prepare", t.prepare),
        ("infer", t.infer),
        ("densify", t.densify),
        ("encode", encode),
    ];
    for (stage, d) in stages {
        if format == TileFormat::Json && matches!(stage, "prepare" | "infer" | "densify") {
            continue; // not run for the inventory
        }
        m.stages
            .with_label_values(&[stage])
            .observe(d.as_secs_f64());
    }
    m.tiles.with_label_values(&[ds.name(), format.name()]).inc();
    if format != TileFormat::Json {
        m.trees
            .with_label_values(&[ds.name()])
            .inc_by(out.trees.len() as u64);
    }
    m.points
        .with_label_values(&[ds.name()])
        .inc_by(out.point_count() as u64);
    tracing::info!(%tile, dataset = ds.name(), trees = out.trees.len(), points = out.point_count(), bytes = entry.bytes.len(), "tile computed");
    Ok(entry)
}

async fn default_tileset(
    State(state): State<SharedState>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let ds = default_dataset(&state)?;
    tileset(state, ds, &headers).await
}

async fn dataset_tileset(
    State(state): State<SharedState>,
    headers: HeaderMap,
    path: Result<Path<String>, PathRejection>,
) -> Result<Response, ApiError> {
    let Path(name) = path.map_err(path_error)?;
    let ds = named_dataset(&state, &name)?;
    tileset(state, ds, &headers).await
}

/// `asset.tilesetVersion` of a dataset's tileset: the data and model versions.
pub fn tileset_version(ds: &Dataset, model: &ModelInfo) -> String {
    format!("{}/{}", ds.data_version, model.key())
}

/// The dataset's 3D Tiles `tileset.json` (built once per dataset, see [`AppState::tilesets`]).
async fn tileset(
    state: SharedState,
    ds: Arc<Dataset>,
    headers: &HeaderMap,
) -> Result<Response, ApiError> {
    let cell = state
        .tilesets
        .get(ds.name())
        .ok_or_else(|| ApiError::internal("internal", "no tileset slot for the dataset"))?;
    let entry = cell
        .get_or_try_init(|| async {
            let version = tileset_version(&ds, state.model.info());
            let dataset = ds.clone();
            let built = tokio::task::spawn_blocking(move || {
                treeon_tiles::tileset::tileset(&dataset, &version)
                    .map(|t| Arc::new(Variants::new(Entry::new(t.to_string().into_bytes(), 0))))
            })
            .await
            .map_err(|_| ApiError::internal("internal", "the tileset task failed unexpectedly"))?
            .map_err(|e| {
                state.metrics.errors.with_label_values(&["tileset"]).inc();
                tracing::error!(error = %e, dataset = ds.name(), "tileset failed");
                ApiError::internal("tileset_failed", format!("tileset of {}: {e}", ds.name()))
            })?;
            Ok::<_, ApiError>(built)
        })
        .await?;
    let mut resp = represent(
        &state,
        "application/json",
        entry,
        Encoding::negotiate(headers),
        |_, enc| {
            state.metrics.compressed.with_label_values(&[enc]).inc();
        },
    )
    .await;
    resp.headers_mut()
        .insert(header::VARY, HeaderValue::from_static("accept-encoding"));
    Ok(resp)
}

async fn openapi() -> Json<serde_json::Value> {
    Json(crate::openapi::document())
}

async fn datasets(State(state): State<SharedState>) -> Json<serde_json::Value> {
    let info = state.model.info();
    let list: Vec<_> = state
        .datasets
        .iter()
        .map(|d| {
            let b = d.bounds_lonlat;
            json!({
                "name": d.name(),
                "crs": {
                    "epsg": d.epsg,
                    "name": d.crs_name,
                    "wkt": d.wkt,
                },
                "bounds": [b.min_x, b.min_y, b.max_x, b.max_y],
                "bounds_crs": [d.bounds.min_x, d.bounds.min_y, d.bounds.max_x, d.bounds.max_y],
                "min_zoom": d.config.min_zoom,
                "max_zoom": d.config.max_zoom,
                "trees": d.config.trees,
                "model_version": info.key(),
                "model_is_network": info.is_network,
                "data_version": d.data_version,
                "tiles": format!("/datasets/{}/trees/{{z}}/{{x}}/{{y}}.las", d.name()),
                "formats": TileFormat::ALL.map(TileFormat::name),
                "tileset": format!("/datasets/{}/tileset.json", d.name()),
                "tileset_zoom": d.tileset_zoom(),
                "ortho": format!("/datasets/{}/ortho/{{z}}/{{x}}/{{y}}.png", d.name()),
                "heights": format!("/datasets/{}/heights/{{z}}/{{x}}/{{y}}.f32", d.name()),
                "height_surfaces": treeon_tiles::warp::surfaces(d).iter().map(|s| s.name()).collect::<Vec<_>>(),
                "ortho_native_zoom": treeon_tiles::warp::ortho_native_zoom(d),
                "heights_native_zoom": treeon_tiles::warp::heights_native_zoom(d),
            })
        })
        .collect();
    Json(json!({ "datasets": list }))
}

async fn healthz() -> Json<serde_json::Value> {
    Json(json!({ "status": "ok" }))
}

/// Ready when every dataset's rasters read, the model is loaded and the data dir is writable.
async fn readyz(State(state): State<SharedState>) -> Response {
    let st = state.clone();
    let checks = tokio::task::spawn_blocking(move || {
        let mut checks = Vec::new();
        for d in &st.datasets {
            let r = d.check_readable().map_err(|e| e.to_string());
            checks.push(("rasters", d.name().to_owned(), r));
        }
        let info = st.model.info();
        checks.push((
            "model",
            format!("{}/{} on {}", info.name, info.version, info.backend),
            Ok(()),
        ));
        static PROBE: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = PROBE.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let probe = st
            .data_dir
            .join(format!(".readyz-probe-{}-{n}", std::process::id()));
        let w = std::fs::write(&probe, b"ok")
            .and_then(|_| std::fs::remove_file(&probe))
            .map_err(|e| format!("{}: {e}", st.data_dir.display()));
        checks.push(("data_dir_writable", st.data_dir.display().to_string(), w));
        checks
    })
    .await
    .unwrap_or_else(|e| vec![("readiness", "probe".into(), Err(e.to_string()))]);
    let failed: Vec<String> = checks
        .iter()
        .filter_map(|(k, what, r)| r.as_ref().err().map(|e| format!("{k} {what}: {e}")))
        .collect();
    let body: Vec<_> = checks
        .iter()
        .map(|(k, what, r)| json!({"check": k, "target": what, "ok": r.is_ok(), "error": r.as_ref().err()}))
        .collect();
    let model = state.model.info();
    let model_json = json!({"name": model.name, "version": model.version, "backend": model.backend, "is_network": model.is_network});
    if failed.is_empty() {
        // A damaged cache index turned the cache off: tiles are still served (computed),
        // so the instance stays ready, but says so.
        let (status, body) = match &state.cache_damage {
            None => ("ready", body),
            Some(damage) => {
                let mut body = body;
                body.push(json!({"check": "cache_index", "target": "the tile cache", "ok": false, "error": damage}));
                ("degraded", body)
            }
        };
        (
            StatusCode::OK,
            Json(json!({"status": status, "model": model_json, "checks": body})),
        )
            .into_response()
    } else {
        state.metrics.errors.with_label_values(&["not_ready"]).inc();
        (
            StatusCode::SERVICE_UNAVAILABLE,
            Json(json!({"error": "not_ready", "message": failed.join("; "), "model": model_json, "checks": body})),
        )
            .into_response()
    }
}

async fn metrics(State(state): State<SharedState>) -> Response {
    state.metrics.observe_hot(state.hot.stats());
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        state.metrics.render(),
    )
        .into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn request_ids_look_like_v4_uuids_and_differ() {
        let req = Request::new(Body::empty());
        let ids: std::collections::HashSet<String> = (0..1000)
            .map(|_| {
                let id = FastRequestId.make_request_id(&req).unwrap();
                id.header_value().to_str().unwrap().to_owned()
            })
            .collect();
        assert_eq!(ids.len(), 1000);
        for id in &ids {
            let parts: Vec<&str> = id.split('-').collect();
            assert_eq!(id.len(), 36, "{id}");
            assert_eq!(
                parts.iter().map(|p| p.len()).collect::<Vec<_>>(),
                [8, 4, 4, 4, 12]
            );
            assert!(parts[2].starts_with('4'), "{id}");
            assert!("89ab".contains(&parts[3][..1]), "{id}");
        }
    }

    #[test]
    fn tile_paths() {
        assert_eq!(
            parse_tile("18", "143137", "90501.las").unwrap().1,
            TileFormat::Las
        );
        for f in TileFormat::ALL {
            let file = format!("90501.{}", f.name());
            assert_eq!(parse_tile("18", "143137", &file).unwrap().1, f);
        }
        for (z, x, f, code) in [
            ("a", "1", "1.las", "invalid_tile"),
            ("1", "-1", "1.las", "invalid_tile"),
            ("1", "1", "x.las", "invalid_tile"),
            ("1", "2", "0.las", "invalid_tile"),
            ("31", "0", "0.las", "invalid_tile"),
            ("99999999999999999999", "0", "0.las", "invalid_tile"),
            ("1", "1", "1.png", "unknown_format"),
            ("1", "1", "1.gltf", "unknown_format"),
            ("1", "1", "1", "missing_format"),
            ("+1", "1", "1.las", "invalid_tile"),
            ("01", "1", "1.las", "invalid_tile"),
            ("1", "1", ".las", "invalid_tile"),
        ] {
            let e = parse_tile(z, x, f).unwrap_err();
            assert_eq!(e.code, code, "{z}/{x}/{f}");
            assert_eq!(e.status, StatusCode::BAD_REQUEST);
        }
    }

    #[test]
    fn tile_query_parameters() {
        let q = |pairs: &[(&str, &str)]| -> Vec<(String, String)> {
            pairs
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect()
        };
        let ok = |f, pairs: &[(&str, &str)]| TileOptions::parse(f, &q(pairs)).unwrap();
        assert_eq!(ok(TileFormat::Las, &[]), TileOptions::default());
        assert_eq!(ok(TileFormat::Laz, &[("crs", "4978")]).crs, PointCrs::Ecef);
        assert_eq!(
            ok(TileFormat::Las, &[("crs", "EPSG:3857")]).crs,
            PointCrs::WebMercator
        );
        assert_eq!(
            ok(TileFormat::Las, &[("crs", "dataset")]).crs,
            PointCrs::Dataset
        );
        assert_eq!(
            ok(TileFormat::Json, &[("geometry", "crown")]).geometry,
            FeatureGeometry::Crown
        );
        // Cache-key variants: empty for the defaults, spelled one way whatever the request.
        assert_eq!(ok(TileFormat::Las, &[("crs", "dataset")]).variant(), "");
        assert_eq!(
            ok(TileFormat::Las, &[("crs", "EPSG:4978")]).variant(),
            "crs=4978"
        );
        assert_eq!(
            ok(TileFormat::Las, &[("crs", "4978")]).variant(),
            "crs=4978"
        );
        assert_eq!(
            ok(TileFormat::Laz, &[("crs", "3857")]).variant(),
            "crs=3857"
        );
        assert_eq!(ok(TileFormat::Json, &[("geometry", "apex")]).variant(), "");
        // CesiumJS's `v=<tilesetVersion>` on glb content: accepted, not a variant.
        assert_eq!(ok(TileFormat::Glb, &[("v", "abc/standin/1")]).variant(), "");
        assert_eq!(
            ok(TileFormat::Json, &[("geometry", "crown")]).variant(),
            "geometry=crown"
        );
        for (f, pairs) in [
            (TileFormat::Las, vec![("crs", "4326")]),
            (TileFormat::Las, vec![("crs", "")]),
            (TileFormat::Glb, vec![("crs", "4978")]),
            (TileFormat::Json, vec![("crs", "3857")]),
            (TileFormat::Las, vec![("geometry", "crown")]),
            (TileFormat::Json, vec![("geometry", "polygon")]),
            (TileFormat::Json, vec![("zoom", "1")]),
            (TileFormat::Las, vec![("crs", "4978"), ("crs", "3857")]),
            (TileFormat::Las, vec![("v", "1")]),
            (TileFormat::Glb, vec![("v", "1"), ("v", "2")]),
        ] {
            let e = TileOptions::parse(f, &q(&pairs)).unwrap_err();
            assert_eq!(e.code, "invalid_query", "{f:?} {pairs:?}");
            assert_eq!(e.status, StatusCode::BAD_REQUEST);
        }
    }
}
