//! What the routes take from a request: the dataset, the tile path's numbers and
//! extension, the query pairs, and the checks every tile route makes of them.

use std::sync::Arc;

use axum::extract::rejection::{PathRejection, QueryRejection};
use axum::extract::{Path, Query};
use treeon_tiles::Dataset;

use crate::error::{ApiError, ErrorCode};
use crate::state::{AppState, SharedState};

/// Path segments that are not valid UTF-8 (or otherwise unparseable) are client errors too.
pub(crate) fn path_error(e: PathRejection) -> ApiError {
    ApiError::bad_request(ErrorCode::InvalidPath, e.body_text())
}

/// Query strings that are not `name=value` pairs.
pub(crate) fn query_error(e: QueryRejection) -> ApiError {
    ApiError::bad_request(ErrorCode::InvalidQuery, e.body_text())
}

pub(crate) type QueryPairs = Result<Query<Vec<(String, String)>>, QueryRejection>;

/// The query's `name=value` pairs.
pub(crate) fn pairs(query: QueryPairs) -> Result<Vec<(String, String)>, ApiError> {
    let Query(pairs) = query.map_err(query_error)?;
    Ok(pairs)
}

/// The dataset of the short routes: the first configured.
pub(crate) fn default_dataset(state: &AppState) -> Result<Arc<Dataset>, ApiError> {
    state
        .datasets
        .first()
        .cloned()
        .ok_or_else(|| ApiError::not_found(ErrorCode::NoDataset, "no dataset is configured"))
}

pub(crate) fn named_dataset(state: &AppState, name: &str) -> Result<Arc<Dataset>, ApiError> {
    state
        .datasets
        .iter()
        .find(|d| d.name() == name)
        .cloned()
        .ok_or_else(|| {
            ApiError::not_found(
                ErrorCode::UnknownDataset,
                format!("no dataset named {name:?}; see /datasets"),
            )
        })
}

/// 404 `zoom_out_of_range` unless the dataset serves zoom `z`.
pub(crate) fn check_zoom(ds: &Dataset, z: u8) -> Result<(), ApiError> {
    let (min, max) = (ds.config.min_zoom, ds.config.max_zoom);
    if z < min || z > max {
        return Err(ApiError::not_found(
            ErrorCode::ZoomOutOfRange,
            format!(
                "dataset {:?} serves zoom {min} to {max}, not {z}",
                ds.name()
            ),
        ));
    }
    Ok(())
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
                ErrorCode::InvalidTile,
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
            ErrorCode::MissingFormat,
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
                ErrorCode::InvalidTile,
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
