//! `GET /trees/{z}/{x}/{y}.{format}` and `/datasets/{name}/trees/…`: a tile's trees as
//! LAS, LAZ, glb or the GeoJSON inventory, from the hot cache, the cache or computed.

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::State;
use axum::http::{HeaderMap, HeaderName, HeaderValue, header};
use axum::response::Response;
use axum::routing::{MethodRouter, get};
use futures_util::{StreamExt, TryStreamExt};
use treeon_cache::{Cache, CacheOp, Entry, Fetched, Source};
use treeon_tiles::crs::PointCrs;
use treeon_tiles::geojson::FeatureGeometry;
use treeon_tiles::lod::LodTile;
use treeon_tiles::{Dataset, TileId, Tiling};

use super::compute::{fetch, run_admitted};
use super::extract::{QueryPairs, TileTarget, check_zoom, pairs, tile_parts};
use super::represent::{encoded_body, respond};
use crate::error::{ApiError, ErrorCode, chain};
use crate::hot::{Encoding, Variants};
use crate::http;
use crate::state::{AppState, SharedState};
use crate::tile::{TileFormat, TileOptions, TileRequest, compute_lod};

/// The two tile routes, also the labels of their metrics (the fast path counts by them).
pub(crate) const ROUTES: [&str; 2] = [
    "/trees/{z}/{x}/{file}",
    "/datasets/{name}/trees/{z}/{x}/{file}",
];

pub(crate) fn routes() -> Vec<(&'static str, MethodRouter<SharedState>)> {
    ROUTES.iter().map(|&r| (r, get(tree_tile))).collect()
}

static X_TREEON_MODEL: HeaderName = HeaderName::from_static("x-treeon-model");
static X_TREEON_TREES: HeaderName = HeaderName::from_static("x-treeon-trees");
static X_TREEON_CACHE: HeaderName = HeaderName::from_static("x-treeon-cache");

/// The extensions, as error messages list them.
const FORMATS: &str = "las, laz, glb, json";

/// Parses `z`, `x` and `y.ext` into a tile and a format, with errors a client can act on.
pub fn parse_tile(z: &str, x: &str, file: &str) -> Result<(TileId, TileFormat), ApiError> {
    let ((z, x, y), ext) = tile_parts(z, x, file, FORMATS)?;
    let format = TileFormat::parse(ext).ok_or_else(|| {
        ApiError::bad_request(
            ErrorCode::UnknownFormat,
            format!("unknown format {ext:?}; supported: {FORMATS}"),
        )
    })?;
    let tile = TileId::new(z, x, y)
        .map_err(|e| ApiError::bad_request(ErrorCode::InvalidTile, e.to_string()))?;
    Ok((tile, format))
}

impl TileOptions {
    /// Parses the query pairs for `format`: unknown names, repeated names, values out of
    /// range and parameters that the format does not take are `invalid_query` errors.
    pub fn parse(format: TileFormat, pairs: &[(String, String)]) -> Result<Self, ApiError> {
        let bad = |m: String| ApiError::bad_request(ErrorCode::InvalidQuery, m);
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
                // request as `v`, and the tileset URL's own query (`tiling`): no options
                // of the tile.
                "v" | "tiling" => takes(&[TileFormat::Glb])?,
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
                        "unknown query parameter {k:?}; known: crs (las, laz), geometry (json), v and tiling (glb, ignored)"
                    )));
                }
            }
        }
        Ok(opts)
    }
}

/// The tile a request names: its path, query and zoom checked in that order (the router
/// and the fast path both parse with this).
pub(crate) fn tile_request(
    dataset: Arc<Dataset>,
    z: &str,
    x: &str,
    file: &str,
    query: QueryPairs,
) -> Result<TileRequest, ApiError> {
    let (tile, format) = parse_tile(z, x, file)?;
    let options = TileOptions::parse(format, &pairs(query)?)?;
    check_zoom(&dataset, tile.z)?;
    Ok(TileRequest {
        dataset,
        tile,
        format,
        options,
        tiling: Tiling::Mercator,
    })
}

/// The encoding a tile response is sent in (none for LAZ, compressed already).
pub(crate) fn tile_encoding(format: TileFormat, headers: &HeaderMap) -> Option<Encoding> {
    format
        .compressible()
        .then(|| Encoding::negotiate(headers))
        .flatten()
}

async fn tree_tile(
    State(state): State<SharedState>,
    target: TileTarget,
    headers: HeaderMap,
    query: QueryPairs,
) -> Result<Response, ApiError> {
    let TileTarget { ds, z, x, file } = target;
    let request = tile_request(ds, &z, &x, &file, query)?;
    serve_tile(state, request, &headers).await
}

/// A tile's response: from the hot cache or the cache (or a 304), else fetched through the
/// single flight (the tile routes and the implicit tileset's content).
pub(crate) async fn serve_tile(
    state: SharedState,
    request: TileRequest,
    headers: &HeaderMap,
) -> Result<Response, ApiError> {
    let key = request.cache_key(state.model.info());
    let id = key.id();
    let wanted = http::if_none_match(headers);
    let encoding = tile_encoding(request.format, headers);
    if let Some(cache) = state.flights.cache()
        && let Some(resp) = from_cache(&state, cache, &request, &id, &wanted, encoding).await
    {
        return Ok(resp);
    }
    let format = request.format;
    let st = state.clone();
    let fetched = fetch(&state, key, format.name(), move || {
        compute_entry(st, request)
    })
    .await?;
    let v = keep(&state, &id, fetched);
    Ok(tile_response(&state, format, &id, &v.0, encoding, v.1).await)
}

/// What the cache answers without reading a tile's bytes: the hot cache's copy while the
/// index still names it, or a 304 from the index row.
async fn from_cache(
    state: &AppState,
    cache: &Cache,
    request: &TileRequest,
    id: &str,
    wanted: &[String],
    encoding: Option<Encoding>,
) -> Option<Response> {
    let m = &state.metrics;
    let format = request.format;
    let hit = || {
        m.cache_requests
            .with_label_values(&[format.name(), Source::Hit.name()])
            .inc()
    };
    if let Some(v) = held(state, cache, id).await {
        m.hot_requests.with_label_values(&["hit"]).inc();
        hit();
        if let Some(tag) = revalidated(wanted, &v.etag) {
            m.not_modified.with_label_values(&["memory"]).inc();
            return Some(not_modified_tile(state, format, tag));
        }
        let size = v.entry.bytes.len() as u64;
        m.cache_bytes.with_label_values(&["read"]).inc_by(size);
        return Some(tile_response(state, format, id, &v, encoding, Source::Hit).await);
    }
    if wanted.is_empty() {
        return None;
    }
    // A revalidation is answered from the index row: the bytes are not read.
    match cache.meta_id(id).await {
        Ok(Some(meta)) => {
            let etag = HeaderValue::from_str(&meta.etag()).expect("hex in quotes");
            let tag = revalidated(wanted, &etag)?;
            m.not_modified.with_label_values(&["index"]).inc();
            hit();
            Some(not_modified_tile(state, format, tag))
        }
        Ok(None) => None,
        Err(e) => {
            tracing::warn!(error = %e, "cache index lookup failed");
            m.cache_errors.with_label_values(&["read"]).inc();
            None
        }
    }
}

/// The response held in memory, if the index still names its bytes.
async fn held(state: &AppState, cache: &Cache, id: &str) -> Option<Arc<Variants>> {
    let m = &state.metrics;
    let Some(v) = state.hot.get(id) else {
        if state.hot.enabled() {
            m.hot_requests.with_label_values(&["miss"]).inc();
        }
        return None;
    };
    // SQLite: one stat of the purge marker; PostgreSQL: the entry's index row.
    let fresh = match cache.purge_stamp() {
        Some(stamp) => Ok(state.hot.unchanged_since_purge(stamp)),
        None => cache
            .meta_id(id)
            .await
            .map(|meta| meta.is_some_and(|m| m.sha256 == v.entry.sha256)),
    };
    match fresh {
        Ok(true) => Some(v),
        Ok(false) => {
            state.hot.remove(id);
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

/// Counts a fetched entry's bytes and cache errors, and keeps it in memory when the cache
/// holds it (a later hit checks the index for it).
fn keep(state: &AppState, id: &str, fetched: Fetched) -> (Arc<Variants>, Source) {
    let m = &state.metrics;
    let size = fetched.entry.bytes.len() as u64;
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
    if stored {
        state.hot.insert(id.to_owned(), v.clone());
    }
    (v, fetched.source)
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

/// Computes one tile (a cold cache entry) with a compute slot, timed per stage; a glb
/// from its leaves' level-of-detail tiles.
async fn compute_entry(state: SharedState, request: TileRequest) -> Result<Entry, ApiError> {
    if request.uses_lod_tiles() {
        return compute_glb(state, request).await;
    }
    let st = state.clone();
    let req = request.clone();
    // The content hash too, while the slot is held and off the async workers.
    let result = run_admitted(&state, request.tile, move || {
        req.run(st.model.as_ref()).map(|(out, bytes, encode)| {
            let entry = Entry::new(bytes, out.trees.len() as u64);
            (out, entry, encode)
        })
    })
    .await?;
    let (out, entry, encode) = tile_result(&state, &request, request.tile, result)?;
    count_stages(&state, &request, &out, encode);
    let (ds, tile) = (&request.dataset, request.tile);
    tracing::info!(%tile, dataset = ds.name(), trees = out.trees.len(), points = out.point_count(), bytes = entry.bytes.len(), "tile computed");
    Ok(entry)
}

/// A glb: the level-of-detail tiles of the leaves under it (each from the cache, in flight
/// or computed; as many at once as there are compute slots, so one tile does not fill the
/// queue), cut to the tile's level and encoded with a compute slot.
async fn compute_glb(state: SharedState, request: TileRequest) -> Result<Entry, ApiError> {
    let at_once = state.load.config().max_concurrent.max(1);
    let lods: Vec<LodTile> = futures_util::stream::iter(request.lod_leaves())
        .map(|leaf| lod_tile(&state, &request, leaf))
        .buffered(at_once)
        .try_collect()
        .await?;
    let req = request.clone();
    let result = run_admitted(&state, request.tile, move || {
        let t = Instant::now();
        req.glb(&lods).map(|(out, bytes)| {
            let entry = Entry::new(bytes, out.trees.len() as u64);
            (out, entry, t.elapsed())
        })
    })
    .await?;
    let (out, entry, encode) = tile_result(&state, &request, request.tile, result)?;
    let m = &state.metrics;
    m.stages
        .with_label_values(&["encode"])
        .observe(encode.as_secs_f64());
    m.tiles
        .with_label_values(&[request.dataset.name(), TileFormat::Glb.name()])
        .inc();
    let (ds, tile) = (&request.dataset, request.tile);
    tracing::info!(%tile, dataset = ds.name(), trees = out.trees.len(), points = out.point_count(), bytes = entry.bytes.len(), "tile computed");
    Ok(entry)
}

/// A leaf's level-of-detail tile, through the cache and the single flight (format `lod`):
/// the leaf is reconstructed once for every glb above it.
async fn lod_tile(
    state: &SharedState,
    request: &TileRequest,
    leaf: TileId,
) -> Result<LodTile, ApiError> {
    let key = request.lod_key(leaf, state.model.info());
    let (st, req) = (state.clone(), request.clone());
    let fetched = fetch(state, key, "lod", move || async move {
        let model = st.model.clone();
        let ds = req.dataset.clone();
        let result = run_admitted(&st, leaf, move || {
            compute_lod(&ds, model.as_ref(), leaf).map(|(out, lod)| {
                let entry = Entry::new(lod.to_bytes(), out.trees.len() as u64);
                (out, entry, Duration::ZERO)
            })
        })
        .await?;
        let (out, entry, _) = tile_result(&st, &req, leaf, result)?;
        count_stages(&st, &req, &out, None);
        tracing::info!(tile = %leaf, dataset = req.dataset.name(), trees = out.trees.len(), points = out.point_count(), "leaf reconstructed");
        Ok(entry)
    })
    .await?;
    LodTile::from_bytes(&fetched.entry.bytes).map_err(|e| {
        tracing::error!(error = %chain(&e), tile = %leaf, "stored level-of-detail tile unreadable");
        ApiError::from(e).failed(ErrorCode::TileFailed, format!("tile {}", request.tile))
    })
}

/// A computation's result, its failure logged and counted (not a tile too large: the
/// client asked too much) and answered `tile_failed`.
fn tile_result<T>(
    state: &AppState,
    request: &TileRequest,
    tile: TileId,
    result: Result<T, treeon_tiles::TilesError>,
) -> Result<T, ApiError> {
    let ds = &request.dataset;
    result
        .inspect_err(|e| {
            if !matches!(e, treeon_tiles::TilesError::TileTooLarge { .. }) {
                state.metrics.errors.with_label_values(&["tile"]).inc();
                tracing::error!(error = %chain(e), %tile, dataset = ds.name(), "tile failed");
            }
        })
        .map_err(|e| {
            ApiError::from(e).failed(ErrorCode::TileFailed, format!("tile {}", request.tile))
        })
}

/// The stage times, tiles, trees and points of a computed tile.
fn count_stages(
    state: &AppState,
    request: &TileRequest,
    out: &treeon_tiles::TileOutput,
    encode: impl Into<Option<Duration>>,
) {
    let (ds, format) = (&request.dataset, request.format);
    let encode: Option<Duration> = encode.into();
    let m = &state.metrics;
    let t = out.timings;
    let stages = [
        ("read", Some(t.read)),
        ("segment", Some(t.segment)),
        ("prepare", Some(t.prepare)),
        ("infer", Some(t.infer)),
        ("densify", Some(t.densify)),
        ("encode", encode),
    ];
    for (stage, d) in stages {
        let Some(d) = d else { continue };
        if format == TileFormat::Json && matches!(stage, "prepare" | "infer" | "densify") {
            continue; // not run for the inventory
        }
        m.stages
            .with_label_values(&[stage])
            .observe(d.as_secs_f64());
    }
    if encode.is_some() {
        m.tiles.with_label_values(&[ds.name(), format.name()]).inc();
    }
    if format != TileFormat::Json {
        m.trees
            .with_label_values(&[ds.name()])
            .inc_by(out.trees.len() as u64);
    }
    m.points
        .with_label_values(&[ds.name()])
        .inc_by(out.point_count() as u64);
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::StatusCode;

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
