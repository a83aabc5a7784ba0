//! What the subcommands share: logging, the runtime, and the datasets, model and cache
//! opened from the configuration as `treeon serve` opens them.

use std::sync::Arc;

use anyhow::Context;
use treeon_cache::{Cache, redact};
use treeon_model::{
    GeometricStandIn, InferenceParams, NetworkReconstructor, Reconstructor, choose_device,
};
use treeon_server::demo;
use treeon_server::{CacheLocation, Config, LogFormat};
use treeon_tiles::Dataset;

/// Logs to stderr as text or JSON (filter: `TREEON_LOG`), and GDAL configured.
pub fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_env("TREEON_LOG")
        .unwrap_or_else(|_| "info,tower_http=info".into());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
    treeon_tiles::configure_gdal();
}

/// A multi-threaded runtime with every driver. Its blocking threads (the tile and subtree
/// computations) stay alive an hour idle rather than tokio's 10 s: each holds its own PROJ
/// transformers (not `Send`, so not pooled), which a new thread builds again on its first
/// request (tens of ms; `serve` warms a few threads at startup).
pub fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_keep_alive(std::time::Duration::from_secs(3600))
        .build()?)
}

/// The configured datasets opened (the demo region, made on first use, when none is).
pub async fn open_datasets(config: &Config) -> anyhow::Result<Vec<Arc<Dataset>>> {
    std::fs::create_dir_all(&config.data_dir)
        .with_context(|| format!("creating data dir {}", config.data_dir.display()))?;
    let mut dataset_configs = config.datasets.clone();
    if dataset_configs.is_empty() {
        let dir = config.data_dir.clone();
        let (cfg, region) = tokio::task::spawn_blocking(move || demo::ensure(&dir))
            .await?
            .context("preparing the demo region")?;
        tracing::info!(
            dir = %region.dir.display(),
            trees = region.trees.len(),
            generated = region.generated,
            "no dataset configured: using the demo region"
        );
        dataset_configs.push(cfg);
    }
    let mut datasets = Vec::new();
    for cfg in dataset_configs {
        let name = cfg.name.clone();
        let ds = tokio::task::spawn_blocking(move || Dataset::open(cfg))
            .await?
            .with_context(|| format!("opening dataset {name}"))?;
        tracing::info!(dataset = %name, crs = %ds.crs_name, bounds = ?ds.bounds_lonlat, "dataset ready");
        datasets.push(Arc::new(ds));
    }
    let mut names: Vec<&str> = datasets.iter().map(|d| d.name()).collect();
    names.sort_unstable();
    if let Some(w) = names.windows(2).find(|w| w[0] == w[1]) {
        anyhow::bail!("two datasets are named {:?}", w[0]);
    }
    Ok(datasets)
}

/// The network from `--model`, or the geometric stand-in.
pub fn load_model(config: &Config) -> anyhow::Result<Arc<dyn Reconstructor>> {
    Ok(match &config.model {
        Some(dir) => {
            let (device, label) =
                choose_device(config.backend.into()).context("choosing the compute backend")?;
            let mut network = NetworkReconstructor::load(dir, device, label.clone())
                .with_context(|| format!("loading the network from {}", dir.display()))?;
            network.set_params(InferenceParams {
                surface_fraction: config.observed_surface,
                ..network.params().clone()
            });
            tracing::info!(dir = %dir.display(), version = %network.info().version, backend = %label, "network loaded");
            Arc::new(network)
        }
        None => {
            let m = Arc::new(GeometricStandIn::default());
            tracing::warn!(model = %m.info().header_value(), "no --model given: using the geometric stand-in");
            m
        }
    })
}

/// The configured cache, opened and swept of temporary files (`None`: cache_index = off).
/// A damaged index is an error here ([`treeon_cache::CacheError::Damaged`]); `serve` alone
/// goes on without the cache.
pub async fn configured_cache(config: &Config) -> anyhow::Result<Option<Arc<Cache>>> {
    let Some(loc) = &config.cache else {
        return Ok(None);
    };
    let cache = open_cache(loc).await?;
    let swept = cache.sweep().await.context("sweeping the cache folder")?;
    tracing::info!(
        cache = cache.describe(),
        swept_temp_files = swept,
        "tile cache ready"
    );
    Ok(Some(Arc::new(cache)))
}

/// The cache at `loc`, opened.
pub async fn open_cache(loc: &CacheLocation) -> anyhow::Result<Cache> {
    Cache::open(&loc.index, &loc.store).await.with_context(|| {
        format!(
            "opening the tile cache (index {}, store {})",
            redact(&loc.index),
            loc.store
        )
    })
}
