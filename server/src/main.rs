//! The `treeon` binary: `treeon serve` runs the tile service.

use std::sync::Arc;

use anyhow::Context;
use clap::{Parser, Subcommand};
use tokio::signal;
use treeon_model::network::load_weights;
use treeon_model::{GeometricStandIn, NetworkReconstructor, Reconstructor, choose_device};
use treeon_server::metrics::Metrics;
use treeon_server::{AppState, Config, LogFormat, ServeOptions, demo, router};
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
    /// Benchmarks (speed and memory targets are checked by these, not by tests).
    #[command(subcommand)]
    Bench(Bench),
}

#[derive(Subcommand)]
enum Bench {
    /// The network's latency per tree (with post-processing), trees/s, FLOPs, the fraction
    /// of the measured matmul rate and peak memory, per configuration, backend and batch.
    Model(treeon_server::bench::BenchModelArgs),
    /// Bytes per tree and per point, and encoding time, of every tile format over the demo
    /// region's tileset content tiles.
    Formats(treeon_server::bench_formats::BenchFormatsArgs),
}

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
    let state = Arc::new(AppState {
        metrics: Metrics::new(model.info()),
        datasets,
        model,
        data_dir: config.data_dir.clone(),
        compute_slots: tokio::sync::Semaphore::new(
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(2),
        ),
        tilesets: Default::default(),
    });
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
        Command::Serve(opts) => {
            let config = opts.resolve()?;
            init_logging(config.log_format);
            let rt = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()?;
            rt.block_on(serve(config))
        }
    }
}
