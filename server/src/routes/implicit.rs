//! The implicit tileset's files (`tileset.json` is [`super::tileset`]'s): its content
//! `GET /content/{z}/{x}/{y}.glb` and its subtrees `GET /subtrees/{z}/{x}/{y}.subtree` (and
//! their `/datasets/{name}/…` forms), in the geographic tiles of implicit tiling (`y` from
//! the south; [`treeon_tiles::implicit`]).
//!
//! - content: a glb like the tree tiles' (levels of detail from the leaves' thinned trees,
//!   the same cache, hot cache, ETags and headers), for the trees whose apex lies in the
//!   geographic tile, at the zooms with content;
//! - subtrees: computed on a blocking thread (one windowed read of the height rasters at
//!   the zooms with content, none above them) without a compute slot (a few milliseconds:
//!   a client's traversal should not queue behind reconstructions), through the cache and
//!   its single flight (format `subtree`, no model version: they reconstruct nothing).

use std::sync::Arc;

use axum::extract::State;
use axum::http::HeaderMap;
use axum::response::Response;
use axum::routing::{MethodRouter, get};
use treeon_cache::{CacheKey, Entry, GEOGRAPHIC_VARIANT};
use treeon_tiles::implicit::{self, SUBTREE_LEVELS};
use treeon_tiles::lod::LodSpec;
use treeon_tiles::{Dataset, TileId, Tiling};

use super::compute::fetch;
use super::extract::{QueryPairs, TileTarget, check_zoom, pairs, tile_parts};
use super::represent::fetched_response;
use super::trees::serve_tile;
use crate::error::{ApiError, ErrorCode, chain};
use crate::state::SharedState;
use crate::tile::{TileFormat, TileOptions, TileRequest, lod_variant};

pub(crate) fn routes() -> Vec<(&'static str, MethodRouter<SharedState>)> {
    vec![
        ("/content/{z}/{x}/{file}", get(content)),
        ("/datasets/{name}/content/{z}/{x}/{file}", get(content)),
        ("/subtrees/{z}/{x}/{file}", get(subtree)),
        ("/datasets/{name}/subtrees/{z}/{x}/{file}", get(subtree)),
    ]
}

/// Parses `z`, `x` and `y.ext` of an implicit tile (`ext` the only extension taken) into
/// its tile with `y` from the south.
fn implicit_tile(z: &str, x: &str, file: &str, ext: &str) -> Result<TileId, ApiError> {
    let ((z, x, y), got) = tile_parts(z, x, file, ext)?;
    if got != ext {
        return Err(ApiError::bad_request(
            ErrorCode::UnknownFormat,
            format!("unknown format {got:?}; supported: {ext}"),
        ));
    }
    TileId::new(z, x, y).map_err(|e| ApiError::bad_request(ErrorCode::InvalidTile, e.to_string()))
}

async fn content(
    State(state): State<SharedState>,
    target: TileTarget,
    headers: HeaderMap,
    query: QueryPairs,
) -> Result<Response, ApiError> {
    let tile = implicit_tile(&target.z, &target.x, &target.file, "glb")?;
    let options = TileOptions::parse(TileFormat::Glb, &pairs(query)?)?;
    let ds = target.ds;
    check_zoom(&ds, tile.z)?;
    let spec = LodSpec::of(&ds);
    if !spec.has_content(tile.z) {
        return Err(ApiError::not_found(
            ErrorCode::ZoomOutOfRange,
            format!(
                "dataset {:?} has implicit content from zoom {} to {}, not at {}",
                ds.name(),
                spec.leaf_zoom - spec.levels,
                spec.leaf_zoom,
                tile.z
            ),
        ));
    }
    let request = TileRequest {
        dataset: ds,
        tile,
        format: TileFormat::Glb,
        options,
        tiling: Tiling::Geographic,
    };
    serve_tile(state, request, &headers).await
}

async fn subtree(
    State(state): State<SharedState>,
    target: TileTarget,
) -> Result<Response, ApiError> {
    let TileTarget { ds, z, x, file } = target;
    let root = implicit_tile(&z, &x, &file, "subtree")?;
    let leaf = ds.tileset_zoom();
    if !root.z.is_multiple_of(SUBTREE_LEVELS) || root.z > leaf {
        return Err(ApiError::not_found(
            ErrorCode::ZoomOutOfRange,
            format!(
                "dataset {:?} has subtrees every {SUBTREE_LEVELS} zooms from 0 to {leaf}, not at {}",
                ds.name(),
                root.z
            ),
        ));
    }
    let key = CacheKey {
        dataset: ds.name().to_owned(),
        data_version: ds.data_version.clone(),
        // The rasters and the thinning alone: a new model keeps them.
        model_version: String::new(),
        z: root.z,
        x: root.x,
        y: root.y,
        format: "subtree".to_owned(),
        // The window limit decides which subtrees read the rasters (availability by data
        // or by the bounds); the geographic marker lets a bbox purge find them.
        variant: format!(
            "{}&window={}&{GEOGRAPHIC_VARIANT}",
            lod_variant(&ds),
            ds.config.max_window_cells
        ),
    };
    let st = state.clone();
    let fetched = fetch(&state, key, "subtree", move || compute(st, ds, root)).await?;
    Ok(fetched_response(
        &state,
        "application/octet-stream",
        &fetched,
    ))
}

/// A cold subtree, on a blocking thread.
async fn compute(state: SharedState, ds: Arc<Dataset>, root: TileId) -> Result<Entry, ApiError> {
    let dataset = ds.clone();
    let result = tokio::task::spawn_blocking(move || implicit::subtree(&dataset, root))
        .await
        .map_err(|_| {
            ApiError::internal(ErrorCode::Internal, "the subtree task failed unexpectedly")
        })?;
    let bytes = result
        .inspect_err(|e| {
            state.metrics.errors.with_label_values(&["subtree"]).inc();
            tracing::error!(error = %chain(e), tile = %root, dataset = ds.name(), "subtree failed");
        })
        .map_err(|e| ApiError::from(e).failed(ErrorCode::TilesetFailed, format!("subtree {root}")))?
        .ok_or_else(|| {
            ApiError::not_found(
                ErrorCode::OutsideData,
                format!(
                    "subtree {root} (geographic, y from the south) holds no tile of dataset {:?}",
                    ds.name()
                ),
            )
        })?;
    state
        .metrics
        .tiles
        .with_label_values(&[ds.name(), "subtree"])
        .inc();
    Ok(Entry::new(bytes, 0))
}
