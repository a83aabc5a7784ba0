//! `GET /tileset.json` and `/datasets/{name}/tileset.json`: a dataset's 3D Tiles tileset,
//! built on first request and kept (see [`AppState::tilesets`]).

use std::sync::Arc;

use axum::extract::rejection::PathRejection;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, HeaderValue, header};
use axum::response::Response;
use axum::routing::{MethodRouter, get};
use treeon_cache::Entry;
use treeon_tiles::Dataset;

use super::extract::{default_dataset, named_dataset, path_error};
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

/// The dataset's `tileset.json` (built once per dataset).
async fn tileset(
    state: SharedState,
    ds: Arc<Dataset>,
    headers: &HeaderMap,
) -> Result<Response, ApiError> {
    let cell = state.tilesets.get(ds.name()).ok_or_else(|| {
        ApiError::internal(ErrorCode::Internal, "no tileset slot for the dataset")
    })?;
    let entry = cell.get_or_try_init(|| build(&state, ds)).await?;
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

/// Builds the tileset on a blocking thread (it reads the height rasters).
async fn build(state: &AppState, ds: Arc<Dataset>) -> Result<Arc<Variants>, ApiError> {
    let version = tileset_version(&ds, state.model.info());
    let dataset = ds.clone();
    tokio::task::spawn_blocking(move || {
        treeon_tiles::tileset::tileset(&dataset, &version)
            .map(|t| Arc::new(Variants::new(Entry::new(t.to_string().into_bytes(), 0))))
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
