//! `treeon serve`: the tile service.

use std::sync::Arc;

use anyhow::Context;
use tokio::signal;
use treeon_cache::Cache;
use treeon_server::{AppState, Config, Front, ServeOptions};

use super::setup::{configured_cache, init_logging, load_model, open_datasets, runtime};

/// How long a stopping server waits for computations no request waits for.
const SHUTDOWN_GRACE: std::time::Duration = std::time::Duration::from_secs(5);

pub fn run(options: ServeOptions) -> anyhow::Result<()> {
    let config = options.resolve()?;
    init_logging(config.log_format);
    let rt = runtime()?;
    let result = rt.block_on(serve(config));
    // Every request has been answered. A tile computation whose clients have gone (timed
    // out) may still run on a blocking thread: give it a moment to land in the cache,
    // then exit without it (the cache never holds a partial entry).
    rt.shutdown_timeout(SHUTDOWN_GRACE);
    result
}

/// Starts `n` blocking threads at once, each doing for every dataset what its first tile
/// or subtree would ([`treeon_tiles::Dataset::warm_thread`]: the thread's PROJ set-up, tens
/// of milliseconds), and waits for them, at most [`WARM_UP_LIMIT`]: tiles and subtrees run
/// on these threads. The barrier keeps the `n` tasks on `n` distinct threads; a panic is
/// caught so that every task reaches it.
async fn warm_blocking_threads(datasets: &[Arc<treeon_tiles::Dataset>], n: usize) {
    let datasets: Arc<Vec<Arc<treeon_tiles::Dataset>>> = Arc::new(datasets.to_vec());
    let all_there = Arc::new(std::sync::Barrier::new(n));
    let tasks: Vec<_> = (0..n)
        .map(|_| {
            let (datasets, all_there) = (datasets.clone(), all_there.clone());
            tokio::task::spawn_blocking(move || {
                for ds in datasets.iter() {
                    let warmed =
                        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| ds.warm_thread()));
                    match warmed {
                        Ok(Ok(())) => {}
                        Ok(Err(e)) => {
                            tracing::warn!(dataset = ds.name(), error = %e, "thread not warmed")
                        }
                        Err(_) => tracing::warn!(dataset = ds.name(), "thread warm-up panicked"),
                    }
                }
                all_there.wait();
            })
        })
        .collect();
    let all = async {
        for t in tasks {
            let _ = t.await;
        }
    };
    // A raster that stalls (a remote one) delays the warm-up, not the service.
    if tokio::time::timeout(WARM_UP_LIMIT, all).await.is_err() {
        tracing::warn!("warming the worker threads took over {WARM_UP_LIMIT:?}: serving anyway");
    }
}

/// How long startup waits for [`warm_blocking_threads`].
const WARM_UP_LIMIT: std::time::Duration = std::time::Duration::from_secs(10);

/// Waits for SIGTERM or SIGINT. The handlers are registered by the caller before the
/// server announces itself, so a signal right after the URL line is never the default
/// (killing) action.
async fn shutdown_signal(mut term: signal::unix::Signal, mut int: signal::unix::Signal) {
    tokio::select! { _ = term.recv() => {}, _ = int.recv() => {} }
    tracing::info!("shutdown signal received: finishing in-flight requests");
}

/// [`configured_cache`] for the server, and why it is off when its index is damaged: then
/// every tile is served uncached and `/readyz` and `/metrics` say so, rather than failing
/// every lookup or refusing to start.
async fn serving_cache(config: &Config) -> anyhow::Result<(Option<Arc<Cache>>, Option<String>)> {
    match configured_cache(config).await {
        Ok(cache) => Ok((cache, None)),
        Err(e) => match e.downcast_ref::<treeon_cache::CacheError>() {
            Some(damaged @ treeon_cache::CacheError::Damaged { .. }) => {
                tracing::error!(error = %damaged, "the tile cache is off: serving every tile uncached (docs/operations.md, \"A damaged cache index\")");
                Ok((None, Some(damaged.to_string())))
            }
            _ => Err(e),
        },
    }
}

async fn serve(config: Config) -> anyhow::Result<()> {
    let datasets = open_datasets(&config).await?;
    let model = load_model(&config)?;
    let (cache, cache_damage) = serving_cache(&config).await?;
    if cache.is_none() && cache_damage.is_none() {
        tracing::warn!("cache_index = off: every tile is computed on request");
    }
    if config.admin_token.is_none() {
        tracing::info!("no admin_token: admin endpoints answer 403");
    }
    let state = Arc::new(
        AppState::new(
            datasets,
            model,
            config.data_dir.clone(),
            cache,
            config.http.clone(),
            config.load,
            config.admin_token.clone(),
        )
        .with_viewer(config.viewer_dir.clone())
        .with_cache_damage(cache_damage),
    );
    // At most 16: the barrier needs that many threads of tokio's blocking pool (512) at once.
    warm_blocking_threads(&state.datasets, (config.load.max_concurrent + 2).min(16)).await;
    let listener = tokio::net::TcpListener::bind(config.listen)
        .await
        .with_context(|| format!("binding {}", config.listen))?;
    let addr = listener.local_addr()?;
    let term = signal::unix::signal(signal::unix::SignalKind::terminate())
        .context("installing the SIGTERM handler")?;
    let int = signal::unix::signal(signal::unix::SignalKind::interrupt())
        .context("installing the SIGINT handler")?;
    // The URL goes to stdout (tests and scripts read it); logs go to stderr.
    println!("treeon listening on http://{addr}/");
    match &state.viewer_dir {
        Some(dir) => {
            tracing::info!(dir = %dir.display(), "map viewer");
            println!("  map viewer: http://{addr}/");
        }
        None => tracing::warn!("no built map viewer found (make viewer): / answers 404"),
    }
    if let Some(ds) = state.datasets.first() {
        let c = ds.bounds_mercator.centre();
        if let Some(t) = treeon_tiles::TileId::containing(18, c[0], c[1]) {
            println!(
                "  try: curl -o tile.las http://{addr}/trees/{}/{}/{}.las",
                t.z, t.x, t.y
            );
        }
    }
    // Cached tiles are answered in front of the router (treeon_server::fast).
    let conn = treeon_server::options::ConnConfig {
        max_connections: treeon_server::listen::fit_open_files(config.conn.max_connections),
        ..config.conn
    };
    tracing::info!(
        max_connections = conn.max_connections,
        header_timeout_s = conn.header_timeout.as_secs_f64(),
        "accepting connections"
    );
    let metrics = treeon_server::listen::ConnMetrics {
        open: state.metrics.connections_open.clone(),
        limited: state.metrics.connections_limited.clone(),
    };
    let front = Front::new(state);
    treeon_server::listen::serve(listener, front, conn, metrics, shutdown_signal(term, int)).await;
    tracing::info!("stopped");
    Ok(())
}
