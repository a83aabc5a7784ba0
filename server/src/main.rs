//! The `treeon` binary: `treeon serve` runs the tile service.

use std::sync::Arc;

use anyhow::Context;
use clap::{Parser, Subcommand};
use tokio::signal;
use treeon_cache::{Cache, redact};
use treeon_model::network::load_weights;
use treeon_model::{GeometricStandIn, NetworkReconstructor, Reconstructor, choose_device};
use treeon_server::admin::PurgeRequest;
use treeon_server::{AppState, CacheLocation, Config, LogFormat, ServeOptions, demo, router};
use treeon_tiles::Dataset;

#[derive(Parser)]
#[command(
    name = "treeon",
    version,
    about = "3D trees from orthophotos and surface models, served as map tiles"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serves tiles over HTTP (the demo region when no dataset is configured).
    Serve(ServeOptions),
    /// Measures tree detection on synthetic regions and real data, and its speed.
    SegmentationEval {
        /// Folder for the generated regions (reused between runs).
        #[arg(long, default_value = "target/segmentation-eval")]
        work: std::path::PathBuf,
        /// Number of synthetic regions (seeds 1..=N).
        #[arg(long, default_value_t = 3)]
        regions: u64,
        /// The real datasets [default: $TREEON_REAL_DATA].
        #[arg(long)]
        real_data: Option<std::path::PathBuf>,
    },
    /// Removes tile cache entries: all, a dataset's, or those overlapping a bbox in a zoom
    /// range; on the configured cache, or through a running server (--server).
    Purge(PurgeArgs),
    /// Benchmarks (speed and memory targets are checked by these, not by tests).
    #[command(subcommand)]
    Bench(Bench),
}

#[derive(clap::Args)]
struct PurgeArgs {
    /// Every entry.
    #[arg(long, conflicts_with_all = ["dataset", "bbox", "zoom"])]
    all: bool,
    /// Only this dataset's entries (every data and model version).
    #[arg(long)]
    dataset: Option<String>,
    /// Only tiles overlapping this WGS84 box.
    #[arg(
        long,
        value_name = "W,S,E,N",
        value_delimiter = ',',
        allow_hyphen_values = true
    )]
    bbox: Option<Vec<f64>>,
    /// Zoom range of --bbox, `MIN..MAX` or `Z` [default: 0..30].
    #[arg(long, value_name = "MIN..MAX", requires = "bbox")]
    zoom: Option<String>,
    /// A running server's URL: purge through its POST /admin/purge with the admin token,
    /// instead of opening the cache here.
    #[arg(long, value_name = "URL")]
    server: Option<String>,
    /// The same options as `treeon serve` (the cache location, the admin token, …).
    #[command(flatten)]
    serve: ServeOptions,
}

#[derive(Subcommand)]
enum Bench {
    /// The network's latency per tree (with post-processing), trees/s, FLOPs, the fraction
    /// of the measured matmul rate and peak memory, per configuration, backend and batch.
    Model(treeon_server::bench::BenchModelArgs),
    /// Bytes per tree and per point, and encoding time, of every tile format over the demo
    /// region's tileset content tiles.
    Formats(treeon_server::bench_formats::BenchFormatsArgs),
    /// Every content tile of the demo region computed cold (no cache), the time split per
    /// stage (read, segment, prepare, infer, densify, encode) and the share outside inference.
    Cold(treeon_server::bench_cold::BenchColdArgs),
}

/// How long a stopping server waits for computations no request waits for.
const SHUTDOWN_GRACE: std::time::Duration = std::time::Duration::from_secs(5);

fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_env("TREEON_LOG")
        .unwrap_or_else(|_| "info,tower_http=info".into());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

/// Waits for SIGTERM or SIGINT. The handlers are registered by the caller before the
/// server announces itself, so a signal right after the URL line is never the default
/// (killing) action.
async fn shutdown_signal(mut term: signal::unix::Signal, mut int: signal::unix::Signal) {
    tokio::select! { _ = term.recv() => {}, _ = int.recv() => {} }
    tracing::info!("shutdown signal received: finishing in-flight requests");
}

async fn serve(config: Config) -> anyhow::Result<()> {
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
            "no dataset configured: serving the demo region"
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

    let model: Arc<dyn Reconstructor> = match &config.model {
        Some(dir) => {
            let (device, label) =
                choose_device(config.backend.into()).context("choosing the compute backend")?;
            let weights = load_weights(dir, &device)
                .with_context(|| format!("loading the network from {}", dir.display()))?;
            tracing::info!(dir = %dir.display(), version = %weights.version, backend = %label, "network loaded");
            Arc::new(NetworkReconstructor::new(weights, device, label))
        }
        None => {
            let m = Arc::new(GeometricStandIn::default());
            tracing::warn!(model = %m.info().header_value(), "no --model given: serving the geometric stand-in");
            m
        }
    };
    let cache = match &config.cache {
        None => {
            tracing::warn!("cache_index = off: every tile is computed on request");
            None
        }
        Some(loc) => {
            let cache = open_cache(loc).await?;
            let swept = cache.sweep().await.context("sweeping the cache folder")?;
            tracing::info!(
                cache = cache.describe(),
                swept_temp_files = swept,
                "tile cache ready"
            );
            Some(Arc::new(cache))
        }
    };
    if config.admin_token.is_none() {
        tracing::info!("no admin_token: admin endpoints answer 403");
    }
    let state = Arc::new(AppState::new(
        datasets,
        model,
        config.data_dir.clone(),
        cache,
        config.http.clone(),
        config.load,
        config.admin_token.clone(),
    ));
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
    if let Some(ds) = state.datasets.first() {
        let c = ds.bounds_mercator.centre();
        if let Some(t) = treeon_tiles::TileId::containing(18, c[0], c[1]) {
            println!(
                "  try: curl -o tile.las http://{addr}/trees/{}/{}/{}.las",
                t.z, t.x, t.y
            );
        }
    }
    axum::serve(listener, router(state))
        .with_graceful_shutdown(shutdown_signal(term, int))
        .await
        .context("serving")?;
    tracing::info!("stopped");
    Ok(())
}

async fn open_cache(loc: &CacheLocation) -> anyhow::Result<Cache> {
    Cache::open(&loc.index, &loc.store).await.with_context(|| {
        format!(
            "opening the tile cache (index {}, store {})",
            redact(&loc.index),
            loc.store
        )
    })
}

/// `treeon purge`: directly on the configured cache, or through a running server's
/// `POST /admin/purge` with the admin token.
async fn purge(args: PurgeArgs) -> anyhow::Result<()> {
    let mut request = PurgeRequest {
        all: args.all,
        dataset: args.dataset.clone(),
        bbox: None,
        min_zoom: None,
        max_zoom: None,
    };
    if let Some(b) = &args.bbox {
        anyhow::ensure!(b.len() == 4, "--bbox takes W,S,E,N");
        request.bbox = Some([b[0], b[1], b[2], b[3]]);
    }
    if let Some(z) = &args.zoom {
        let (lo, hi) = z.split_once("..").unwrap_or((z, z));
        request.min_zoom = Some(lo.trim().parse().context("--zoom: MIN..MAX or Z")?);
        request.max_zoom = Some(hi.trim().parse().context("--zoom: MIN..MAX or Z")?);
    }
    let purge = request.to_purge().map_err(anyhow::Error::msg)?;
    let config = args.serve.resolve()?;
    let n = match &args.server {
        Some(url) => {
            let token = config.admin_token.context(
                "--server needs the admin token (--admin-token, TREEON_ADMIN_TOKEN or admin_token)",
            )?;
            let url = format!("{}/admin/purge", url.trim_end_matches('/'));
            let resp = reqwest::Client::new()
                .post(&url)
                .bearer_auth(token)
                .json(&serde_json::to_value(&request)?)
                .send()
                .await
                .with_context(|| format!("POST {url}"))?;
            let status = resp.status();
            let body: serde_json::Value = resp
                .json()
                .await
                .with_context(|| format!("POST {url}: reading the answer"))?;
            anyhow::ensure!(status.is_success(), "POST {url}: {status}: {body}");
            body["purged"].as_u64().context("answer without purged")?
        }
        None => {
            let loc = config
                .cache
                .context("cache_index = off: there is no cache to purge")?;
            open_cache(&loc).await?.purge(&purge).await?
        }
    };
    println!("purged {n} cache entries");
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Bench(Bench::Model(args)) => {
            init_logging(LogFormat::Text);
            print!("{}", treeon_server::bench::run(&args)?);
            Ok(())
        }
        Command::Bench(Bench::Formats(args)) => {
            init_logging(LogFormat::Text);
            print!("{}", treeon_server::bench_formats::run(&args)?);
            Ok(())
        }
        Command::Bench(Bench::Cold(args)) => {
            init_logging(LogFormat::Text);
            print!("{}", treeon_server::bench_cold::run(&args)?);
            Ok(())
        }
        Command::SegmentationEval {
            work,
            regions,
            real_data,
        } => {
            init_logging(LogFormat::Text);
            let real = treeon_server::evaluate::real_data_dir(real_data);
            print!(
                "{}",
                treeon_server::evaluate::run(&work, regions, real.as_deref())?
            );
            Ok(())
        }
        Command::Purge(args) => {
            init_logging(LogFormat::Text);
            tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()?
                .block_on(purge(args))
        }
        Command::Serve(opts) => {
            let config = opts.resolve()?;
            init_logging(config.log_format);
            let rt = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()?;
            let result = rt.block_on(serve(config));
            // Every request has been answered. A tile computation whose clients have gone
            // (timed out) may still run on a blocking thread: give it a moment to land in
            // the cache, then exit without it (the cache never holds a partial entry).
            rt.shutdown_timeout(SHUTDOWN_GRACE);
            result
        }
    }
}
