//! `GET /tileset.json` and `/datasets/{name}/tileset.json`: a dataset's 3D Tiles tileset,
//! built on first request and kept (see [`AppState::tilesets`]): implicit (constant, its
//! subtrees on demand: [`super::implicit`]), or with `?tiling=explicit` the whole quadtree.

use std::sync::Arc;

use axum::extract::rejection::PathRejection;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, HeaderValue, header};
use axum::response::Response;
use axum::routing::{MethodRouter, get};
use treeon_cache::Entry;
use treeon_tiles::Dataset;

use super::extract::{QueryPairs, default_dataset, named_dataset, pairs, path_error};
use super::represent::represent;
use crate::error::{ApiError, ErrorCode, chain};
use crate::hot::{Encoding, Variants};
use crate::state::{AppState, SharedState};
use crate::tile::tileset_version;

pub(crate) fn routes() -> Vec<(&'static str, MethodRouter<SharedState>)> {
    vec![
        ("/tileset.json", get(default_tileset)),
        ("/datasets/{name}/tileset.json", get(dataset_tileset)),
    ]
}

async fn default_tileset(
    State(state): State<SharedState>,
    headers: HeaderMap,
    query: QueryPairs,
) -> Result<Response, ApiError> {
    let ds = default_dataset(&state)?;
    tileset(state, ds, &headers, query).await
}

async fn dataset_tileset(
    State(state): State<SharedState>,
    headers: HeaderMap,
    path: Result<Path<String>, PathRejection>,
    query: QueryPairs,
) -> Result<Response, ApiError> {
    let Path(name) = path.map_err(path_error)?;
    let ds = named_dataset(&state, &name)?;
    tileset(state, ds, &headers, query).await
}

/// `?tiling=implicit|explicit` (default implicit).
fn explicit(query: QueryPairs) -> Result<bool, ApiError> {
    let bad = |m: String| ApiError::bad_request(ErrorCode::InvalidQuery, m);
    let mut explicit = None;
    for (k, v) in pairs(query)? {
        match (k.as_str(), v.as_str(), explicit) {
            (_, _, Some(_)) if k == "tiling" => {
                return Err(bad("query parameter \"tiling\" given twice".into()));
            }
            ("tiling", "implicit", None) => explicit = Some(false),
            ("tiling", "explicit", None) => explicit = Some(true),
            ("tiling", _, _) => {
                return Err(bad(format!(
                    "tiling must be implicit or explicit, got {v:?}"
                )));
            }
            _ => return Err(bad(format!("unknown query parameter {k:?}; known: tiling"))),
        }
    }
    Ok(explicit.unwrap_or(false))
}

/// The dataset's `tileset.json` (each kind built once per dataset).
async fn tileset(
    state: SharedState,
    ds: Arc<Dataset>,
    headers: &HeaderMap,
    query: QueryPairs,
) -> Result<Response, ApiError> {
    let explicit = explicit(query)?;
    let cells = state.tilesets.get(ds.name()).ok_or_else(|| {
        ApiError::internal(ErrorCode::Internal, "no tileset slot for the dataset")
    })?;
    let cell = if explicit {
        &cells.explicit
    } else {
        &cells.implicit
    };
    let entry = cell.get_or_try_init(|| build(&state, ds, explicit)).await?;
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

/// Builds a tileset on a blocking thread (the explicit one reads the height rasters).
async fn build(
    state: &AppState,
    ds: Arc<Dataset>,
    explicit: bool,
) -> Result<Arc<Variants>, ApiError> {
    let version = tileset_version(&ds, state.model.info());
    let dataset = ds.clone();
    tokio::task::spawn_blocking(move || {
        let t = if explicit {
            treeon_tiles::tileset::tileset(&dataset, &version)?
        } else {
            treeon_tiles::implicit::tileset(&dataset, &version)
        };
        Ok::<_, treeon_tiles::TilesError>(Arc::new(Variants::new(Entry::new(
            t.to_string().into_bytes(),
            0,
        ))))
    })
    .await
    .map_err(|_| ApiError::internal(ErrorCode::Internal, "the tileset task failed unexpectedly"))?
    .map_err(|e| {
        state.metrics.errors.with_label_values(&["tileset"]).inc();
        let e = chain(&e);
        tracing::error!(error = %e, dataset = ds.name(), "tileset failed");
        ApiError::internal(
            ErrorCode::TilesetFailed,
            format!("tileset of {}: {e}", ds.name()),
        )
    })
}
