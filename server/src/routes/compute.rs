//! Cold tiles (trees and rasters alike): admitted by load control, computed on a blocking
//! thread that holds a compute slot until it ends, through the single flight; a panic is
//! logged and counted, and answered 500 `internal`.

use treeon_cache::{CacheKey, Entry, Fetched, FlightError};
use treeon_tiles::TileId;

use crate::error::ApiError;
use crate::state::{AppState, SharedState};

/// Runs `work` on a blocking thread holding a compute slot (503 `overloaded` when the
/// queue is full).
pub(crate) async fn run_admitted<T: Send + 'static>(
    state: &AppState,
    tile: TileId,
    work: impl FnOnce() -> T + Send + 'static,
) -> Result<T, ApiError> {
    let slot = state.load.admit()?.start().await?;
    let done = tokio::task::spawn_blocking(move || {
        let _slot = slot;
        work()
    })
    .await
    .inspect_err(|e| {
        state.metrics.errors.with_label_values(&["panic"]).inc();
        tracing::error!(error = %e, %tile, "tile task failed");
    })?;
    Ok(done)
}

/// The entry of `key`: from the cache, from a computation in flight, or computed by
/// `compute` (counted as a cache request of `format`).
pub(crate) async fn fetch<F>(
    state: &SharedState,
    key: CacheKey,
    format: &'static str,
    compute: impl FnOnce() -> F + Send + 'static,
) -> Result<Fetched, ApiError>
where
    F: Future<Output = Result<Entry, ApiError>> + Send + 'static,
{
    let tile = TileId {
        z: key.z,
        x: key.x,
        y: key.y,
    };
    let fetched = state.flights.fetch(key, compute).await.inspect_err(|e| {
        if let FlightError::Aborted = e {
            state.metrics.errors.with_label_values(&["panic"]).inc();
            tracing::error!(%tile, "tile task panicked");
        }
    })?;
    let m = &state.metrics;
    m.cache_requests
        .with_label_values(&[format, fetched.source.name()])
        .inc();
    Ok(fetched)
}
