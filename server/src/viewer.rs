//! The map viewer and the raster tiles it draws on.
//!
//! - `GET /` and `GET /viewer/{*path}`: the CesiumJS viewer built from `viewer/` (`npm ci`
//!   and `node build.mjs` at build time: Cesium's `Build/Cesium` plus the page, with `.br` /
//!   `.gz` siblings of the text files), served from disk (`viewer_dir`). Entity tags come
//!   from each file's path, size and modification time; the page revalidates on every
//!   load (`no-cache`), the assets follow `cache_max_age`.
//! - `GET /ortho/{z}/{x}/{y}.{png|jpg}` (and `/datasets/{name}/ortho/…`): the orthophoto
//!   reprojected into the XYZ tile through GDAL ([`treeon_tiles::warp`]).
//! - `GET /heights/{z}/{x}/{y}.f32?surface=dsm|dtm` (and `/datasets/{name}/heights/…`): a
//!   65 × 65 heightmap of the DSM or the DTM over the tile, little-endian float32, NaN
//!   where there is no data: the viewer's terrain (the DSM for the 2.5D view, the DTM under
//!   the 3D trees).
//!
//! The raster tiles go through the tile cache and its single flight like the tree tiles
//! (format `png`, `jpg` or `f32`, no model version: they reconstruct nothing), and a cold
//! one takes a compute slot of the load control.

use std::path::{Path as FsPath, PathBuf};
use std::sync::Arc;

use axum::body::Body;
use axum::extract::{Query, Request, State};
use axum::http::{HeaderName, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodRouter, get};
use sha2::{Digest, Sha256};
use tower::ServiceExt;
use tower_http::services::ServeDir;
use treeon_cache::{CacheKey, Entry, FlightError};
use treeon_tiles::warp::{self, ImageFormat, Surface};
use treeon_tiles::{Dataset, TileId, TilesError};

use crate::app::{QueryPairs, SharedState, TileTarget, query_error, tile_parts};
use crate::error::ApiError;
use crate::http;

/// The routes of this module (added to [`crate::app::routes`]).
pub fn routes() -> Vec<(&'static str, MethodRouter<SharedState>)> {
    vec![
        ("/", get(index)),
        ("/viewer/{*path}", get(asset)),
        ("/ortho/{z}/{x}/{file}", get(ortho)),
        ("/datasets/{name}/ortho/{z}/{x}/{file}", get(ortho)),
        ("/heights/{z}/{x}/{file}", get(heights)),
        ("/datasets/{name}/heights/{z}/{x}/{file}", get(heights)),
    ]
}

/// Where the built viewer is looked for when `viewer_dir` is not set: beside the working
/// directory (a checkout), beside the binary (`target/{debug,release}/treeon` of a
/// checkout), and where the container image installs it.
pub fn default_viewer_dir() -> Option<PathBuf> {
    let mut candidates = vec![PathBuf::from("viewer/dist")];
    if let Ok(exe) = std::env::current_exe()
        && let Some(bin) = exe.parent()
    {
        candidates.push(bin.join("../../viewer/dist"));
        candidates.push(bin.join("../share/treeon/viewer"));
    }
    candidates.push(PathBuf::from("/usr/share/treeon/viewer"));
    candidates
        .into_iter()
        .find(|d| is_viewer_dir(d))
        .map(|d| d.canonicalize().unwrap_or(d))
}

/// A built viewer: `index.html` and Cesium beside it.
pub fn is_viewer_dir(dir: &FsPath) -> bool {
    dir.join("index.html").is_file() && dir.join("cesium/Cesium.js").is_file()
}

/// What a raster tile request asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RasterTile {
    Ortho(ImageFormat),
    Heights(Surface),
}

impl RasterTile {
    /// The cache key's format.
    fn format(self) -> &'static str {
        match self {
            RasterTile::Ortho(f) => f.extension(),
            RasterTile::Heights(_) => "f32",
        }
    }

    fn content_type(self) -> &'static str {
        match self {
            RasterTile::Ortho(f) => f.content_type(),
            RasterTile::Heights(_) => "application/octet-stream",
        }
    }

    /// The cache key's variant.
    fn variant(self) -> String {
        match self {
            RasterTile::Ortho(_) => String::new(),
            RasterTile::Heights(s) => format!("surface={}", s.name()),
        }
    }
}

/// Which route family a request came in on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Family {
    Ortho,
    Heights,
}

/// Parses `z`, `x`, `y.ext` and the query of an ortho or heights tile.
fn parse_raster_tile(
    family: Family,
    z: &str,
    x: &str,
    file: &str,
    pairs: &[(String, String)],
) -> Result<(TileId, RasterTile), ApiError> {
    let formats = match family {
        Family::Ortho => "png, jpg",
        Family::Heights => "f32",
    };
    let ((z, x, y), ext) = tile_parts(z, x, file, formats)?;
    let unknown = || {
        ApiError::bad_request(
            "unknown_format",
            format!("unknown format {ext:?}; supported: {formats}"),
        )
    };
    let bad = |m: String| ApiError::bad_request("invalid_query", m);
    let mut seen = Vec::new();
    let mut surface = Surface::default();
    for (k, v) in pairs {
        if seen.contains(&k.as_str()) {
            return Err(bad(format!("query parameter {k:?} given twice")));
        }
        seen.push(k);
        match (family, k.as_str()) {
            (Family::Heights, "surface") => {
                surface = Surface::parse(v)
                    .ok_or_else(|| bad(format!("surface must be dsm or dtm, got {v:?}")))?;
            }
            (Family::Heights, _) => {
                return Err(bad(format!(
                    "unknown query parameter {k:?}; known: surface"
                )));
            }
            (Family::Ortho, _) => {
                return Err(bad(format!(
                    "unknown query parameter {k:?}; orthophoto tiles take none"
                )));
            }
        }
    }
    let raster = match family {
        Family::Ortho => RasterTile::Ortho(
            // One URL per tile: `jpg`, not `jpeg`.
            ImageFormat::parse(ext)
                .filter(|f| f.extension() == ext)
                .ok_or_else(unknown)?,
        ),
        Family::Heights if ext == "f32" => RasterTile::Heights(surface),
        Family::Heights => return Err(unknown()),
    };
    let tile =
        TileId::new(z, x, y).map_err(|e| ApiError::bad_request("invalid_tile", e.to_string()))?;
    Ok((tile, raster))
}

async fn ortho(
    State(state): State<SharedState>,
    target: TileTarget,
    query: QueryPairs,
) -> Result<Response, ApiError> {
    let TileTarget { ds, z, x, file } = target;
    raster_tile(state, ds, Family::Ortho, &z, &x, &file, query).await
}

async fn heights(
    State(state): State<SharedState>,
    target: TileTarget,
    query: QueryPairs,
) -> Result<Response, ApiError> {
    let TileTarget { ds, z, x, file } = target;
    raster_tile(state, ds, Family::Heights, &z, &x, &file, query).await
}

/// Computes one raster tile (blocking): its bytes, or `None` outside the data.
pub fn encode_raster_tile(
    ds: &Dataset,
    tile: TileId,
    raster: RasterTile,
) -> Result<Option<Vec<u8>>, TilesError> {
    match raster {
        RasterTile::Ortho(f) => warp::ortho_tile(ds, tile, f),
        RasterTile::Heights(s) => {
            Ok(warp::height_tile(ds, tile, s)?.map(|h| warp::heights_to_bytes(&h)))
        }
    }
}

async fn raster_tile(
    state: SharedState,
    ds: Arc<Dataset>,
    family: Family,
    z: &str,
    x: &str,
    file: &str,
    query: QueryPairs,
) -> Result<Response, ApiError> {
    let Query(pairs) = query.map_err(query_error)?;
    let (tile, raster) = parse_raster_tile(family, z, x, file, &pairs)?;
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
    let key = CacheKey {
        dataset: ds.name().to_owned(),
        data_version: ds.data_version.clone(),
        // The rasters alone: a new model keeps these tiles.
        model_version: String::new(),
        z: tile.z,
        x: tile.x,
        y: tile.y,
        format: raster.format().to_owned(),
        variant: raster.variant(),
    };
    let st = state.clone();
    let dataset = ds.clone();
    let fetched = state
        .flights
        .fetch(key, move || compute(st, dataset, tile, raster))
        .await
        .map_err(|e| match e {
            FlightError::Compute(e) => e,
            FlightError::Aborted => {
                state.metrics.errors.with_label_values(&["panic"]).inc();
                ApiError::internal("internal", "the tile computation failed unexpectedly")
            }
        })?;
    let m = &state.metrics;
    m.cache_requests
        .with_label_values(&[raster.format(), fetched.source.name()])
        .inc();
    let entry = &fetched.entry;
    let etag = HeaderValue::from_str(&entry.etag()).expect("hex in quotes");
    Ok((
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static(raster.content_type()),
            ),
            (header::ETAG, etag),
            (
                header::CACHE_CONTROL,
                http::cache_control(state.http.max_age),
            ),
            (
                HeaderName::from_static("x-treeon-cache"),
                HeaderValue::from_static(fetched.source.name()),
            ),
        ],
        Body::from(entry.bytes.clone()),
    )
        .into_response())
}

/// A cold raster tile: a compute slot, then GDAL on a blocking thread.
async fn compute(
    state: SharedState,
    ds: Arc<Dataset>,
    tile: TileId,
    raster: RasterTile,
) -> Result<Entry, ApiError> {
    let slot = state.load.admit()?.start().await?;
    let dataset = ds.clone();
    let result = tokio::task::spawn_blocking(move || {
        let _slot = slot;
        encode_raster_tile(&dataset, tile, raster).map(|b| b.map(|b| Entry::new(b, 0)))
    })
    .await
    .map_err(|e| {
        state.metrics.errors.with_label_values(&["panic"]).inc();
        tracing::error!(error = %e, %tile, "raster tile task failed");
        ApiError::internal("internal", "the tile computation failed unexpectedly")
    })?;
    let what = match raster {
        RasterTile::Ortho(_) => "orthophoto",
        RasterTile::Heights(s) => s.name(),
    };
    match result {
        Ok(Some(entry)) => {
            state
                .metrics
                .tiles
                .with_label_values(&[ds.name(), raster.format()])
                .inc();
            Ok(entry)
        }
        Ok(None) => Err(ApiError::not_found(
            "outside_data",
            format!(
                "tile {tile} does not overlap the {what} nor the bounds of dataset {:?}",
                ds.name()
            ),
        )),
        Err(e @ TilesError::TileTooLarge { .. }) => {
            Err(ApiError::bad_request("tile_too_large", e.to_string()))
        }
        Err(e @ TilesError::Unavailable { .. }) => {
            Err(ApiError::not_found("no_dtm", e.to_string()))
        }
        Err(e) => {
            state.metrics.errors.with_label_values(&["tile"]).inc();
            tracing::error!(error = %e, %tile, dataset = ds.name(), "raster tile failed");
            let code = match raster {
                RasterTile::Ortho(_) => "ortho_failed",
                RasterTile::Heights(_) => "heights_failed",
            };
            Err(ApiError::internal(code, format!("tile {tile}: {e}")))
        }
    }
}

async fn index(State(state): State<SharedState>, req: Request) -> Response {
    serve_file(&state, "/index.html", req).await
}

async fn asset(State(state): State<SharedState>, req: Request) -> Response {
    let path = req
        .uri()
        .path()
        .strip_prefix("/viewer")
        .unwrap_or("/")
        .to_owned();
    serve_file(&state, &path, req).await
}

/// A file of the built viewer, through `ServeDir` (precompressed `.br` / `.gz` siblings,
/// ranges, `If-Modified-Since`), with an entity tag and `Cache-Control`.
async fn serve_file(state: &SharedState, path: &str, mut req: Request) -> Response {
    let Some(dir) = state.viewer_dir.as_ref() else {
        return ApiError::not_found(
            "viewer_not_installed",
            "the map viewer is not built: run `make viewer` (npm ci and node build.mjs in viewer/) or set viewer_dir",
        )
        .into_response();
    };
    let Ok(uri) = path.parse() else {
        return ApiError::bad_request("invalid_path", format!("{path:?} is not a valid path"))
            .into_response();
    };
    let (root, wanted) = (dir.clone(), path.to_owned());
    let inside = tokio::task::spawn_blocking(move || confined(&root, &wanted))
        .await
        .unwrap_or(false);
    if !inside {
        // A link that leads out of the folder (or to something other than a file) is
        // answered as if absent: nothing says what it points at.
        return ApiError::not_found("file_not_found", format!("no viewer file {path}"))
            .into_response();
    }
    *req.uri_mut() = uri;
    let served = ServeDir::new(dir)
        .precompressed_br()
        .precompressed_gzip()
        .append_index_html_on_directories(false)
        .oneshot(req)
        .await;
    let resp = match served {
        Ok(r) => r.map(Body::new),
        Err(never) => match never {},
    };
    match resp.status() {
        StatusCode::NOT_FOUND => {
            return ApiError::not_found("file_not_found", format!("no viewer file {path}"))
                .into_response();
        }
        StatusCode::RANGE_NOT_SATISFIABLE => {
            let mut err = ApiError::new(
                StatusCode::RANGE_NOT_SATISFIABLE,
                "range_not_satisfiable",
                format!("the requested range is outside viewer file {path}"),
            )
            .into_response();
            if let Some(range) = resp.headers().get(header::CONTENT_RANGE) {
                err.headers_mut()
                    .insert(header::CONTENT_RANGE, range.clone());
            }
            return err;
        }
        s if s != StatusCode::OK && s != StatusCode::PARTIAL_CONTENT => return resp,
        _ => {}
    }
    let mut resp = resp;
    let h = resp.headers();
    let stamp = [header::LAST_MODIFIED, header::CONTENT_LENGTH].map(|n| {
        h.get(n)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_owned()
    });
    let mut hash = Sha256::new();
    for part in [path, &stamp[0], &stamp[1]] {
        hash.update((part.len() as u64).to_le_bytes());
        hash.update(part.as_bytes());
    }
    let tag = format!("\"{}\"", &format!("{:x}", hash.finalize())[..32]);
    let h = resp.headers_mut();
    if let Ok(v) = HeaderValue::from_str(&tag) {
        h.insert(header::ETAG, v);
    }
    let cache = if path == "/index.html" {
        // The page names the assets: always revalidated, so a new build shows at once.
        HeaderValue::from_static("no-cache")
    } else {
        http::cache_control(state.http.max_age)
    };
    h.insert(header::CACHE_CONTROL, cache);
    // The body depends on Accept-Encoding whenever a precompressed sibling exists.
    h.append(header::VARY, HeaderValue::from_static("accept-encoding"));
    resp
}

/// Whether the file `path` (a URL path, percent-encoded) names under the canonical folder
/// `dir`, and the precompressed siblings `ServeDir` may send instead, are regular files
/// inside `dir` once every link is resolved. Absent siblings are fine; an absent file is
/// left to `ServeDir` (404).
fn confined(dir: &FsPath, path: &str) -> bool {
    let Ok(decoded) = percent_encoding::percent_decode_str(path).decode_utf8() else {
        return false;
    };
    let rel = FsPath::new(decoded.trim_start_matches('/'));
    if !rel
        .components()
        .all(|c| matches!(c, std::path::Component::Normal(_)))
    {
        return false;
    }
    let file = dir.join(rel);
    let sibling = |ext: &str| {
        let mut name = file.clone().into_os_string();
        name.push(ext);
        PathBuf::from(name)
    };
    [file.clone(), sibling(".br"), sibling(".gz")]
        .iter()
        .all(|p| match p.symlink_metadata() {
            Err(_) => true,
            Ok(_) => p
                .canonicalize()
                .is_ok_and(|real| real.starts_with(dir) && real.is_file()),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn q(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    }

    #[test]
    fn raster_tile_paths() {
        let ok = |f, file: &str, pairs: &[(&str, &str)]| {
            parse_raster_tile(f, "18", "143137", file, &q(pairs)).unwrap()
        };
        let t = TileId::new(18, 143_137, 90_501).unwrap();
        assert_eq!(
            ok(Family::Ortho, "90501.png", &[]),
            (t, RasterTile::Ortho(ImageFormat::Png))
        );
        assert_eq!(
            ok(Family::Ortho, "90501.jpg", &[]).1,
            RasterTile::Ortho(ImageFormat::Jpeg)
        );
        assert_eq!(
            ok(Family::Heights, "90501.f32", &[]).1,
            RasterTile::Heights(Surface::Dsm)
        );
        assert_eq!(
            ok(Family::Heights, "90501.f32", &[("surface", "dtm")]).1,
            RasterTile::Heights(Surface::Dtm)
        );
        for (f, z, file, pairs, code) in [
            (Family::Ortho, "18", "90501.jpeg", vec![], "unknown_format"),
            (Family::Ortho, "18", "90501.tif", vec![], "unknown_format"),
            (Family::Ortho, "18", "90501.f32", vec![], "unknown_format"),
            (Family::Heights, "18", "90501.png", vec![], "unknown_format"),
            (Family::Ortho, "18", "90501", vec![], "missing_format"),
            (Family::Ortho, "018", "90501.png", vec![], "invalid_tile"),
            (Family::Ortho, "18", "-1.png", vec![], "invalid_tile"),
            (Family::Ortho, "2", "0.png", vec![], "invalid_tile"),
            (Family::Ortho, "31", "0.png", vec![], "invalid_tile"),
            (
                Family::Ortho,
                "18",
                "90501.png",
                vec![("crs", "4978")],
                "invalid_query",
            ),
            (
                Family::Heights,
                "18",
                "90501.f32",
                vec![("surface", "chm")],
                "invalid_query",
            ),
            (
                Family::Heights,
                "18",
                "90501.f32",
                vec![("surface", "dsm"), ("surface", "dtm")],
                "invalid_query",
            ),
        ] {
            let x = if z == "2" { "9" } else { "143137" };
            let e = parse_raster_tile(f, z, x, file, &q(&pairs)).unwrap_err();
            assert_eq!(e.code, code, "{f:?} {z}/{file} {pairs:?}");
            assert_eq!(e.status, StatusCode::BAD_REQUEST);
        }
    }

    #[test]
    fn cache_keys_tell_the_rasters_apart() {
        let all = [
            RasterTile::Ortho(ImageFormat::Png),
            RasterTile::Ortho(ImageFormat::Jpeg),
            RasterTile::Heights(Surface::Dsm),
            RasterTile::Heights(Surface::Dtm),
        ];
        let keys: std::collections::BTreeSet<_> =
            all.iter().map(|r| (r.format(), r.variant())).collect();
        assert_eq!(keys.len(), all.len());
        // None of them collides with a tree tile format.
        for r in all {
            assert!(!["las", "laz", "glb", "json"].contains(&r.format()));
        }
    }

    #[test]
    fn viewer_dirs_need_the_page_and_cesium() {
        let tmp = tempfile::tempdir().unwrap();
        assert!(!is_viewer_dir(tmp.path()));
        std::fs::write(tmp.path().join("index.html"), "<html>").unwrap();
        assert!(!is_viewer_dir(tmp.path()));
        std::fs::create_dir(tmp.path().join("cesium")).unwrap();
        std::fs::write(tmp.path().join("cesium/Cesium.js"), "").unwrap();
        assert!(is_viewer_dir(tmp.path()));
    }

    /// Links are followed only where they stay inside the folder and end at a file; the
    /// precompressed siblings are held to the same rule.
    #[test]
    fn viewer_files_are_confined_to_their_folder() {
        use std::os::unix::fs::symlink;
        let outside = tempfile::tempdir().unwrap();
        std::fs::write(outside.path().join("secret.txt"), "secret").unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().canonicalize().unwrap();
        std::fs::create_dir(dir.join("cesium")).unwrap();
        std::fs::write(dir.join("app.js"), "js").unwrap();
        std::fs::write(dir.join("a b.js"), "js").unwrap();
        std::fs::write(dir.join("style.css"), "css").unwrap();
        symlink(dir.join("app.js"), dir.join("alias.js")).unwrap();
        symlink(outside.path().join("secret.txt"), dir.join("secret.txt")).unwrap();
        symlink(outside.path(), dir.join("elsewhere")).unwrap();
        symlink(outside.path().join("secret.txt"), dir.join("style.css.gz")).unwrap();
        assert!(confined(&dir, "/app.js"));
        assert!(confined(&dir, "/a%20b.js"));
        assert!(confined(&dir, "/alias.js"), "a link inside the folder");
        assert!(confined(&dir, "/missing.js"), "absent: ServeDir's 404");
        assert!(!confined(&dir, "/secret.txt"));
        assert!(!confined(&dir, "/elsewhere/secret.txt"));
        assert!(!confined(&dir, "/style.css"), "its .gz sibling leads out");
        assert!(!confined(&dir, "/cesium"), "a folder is not a file");
        assert!(!confined(&dir, "/../secret.txt"));
        assert!(!confined(&dir, "/%2e%2e/secret.txt"));
        assert!(!confined(&dir, "/%ff.js"), "not UTF-8");
    }
}
