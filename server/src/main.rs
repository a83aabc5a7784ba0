//! The `treeon` binary: `treeon serve` runs the tile service.

use std::collections::BTreeMap;
use std::ops::RangeInclusive;
use std::sync::Arc;

use anyhow::Context;
use clap::{Parser, Subcommand};
use tokio::signal;
use treeon_cache::{Cache, SeedQueue, redact};
use treeon_model::network::load_weights;
use treeon_model::{
    GeometricStandIn, InferenceParams, NetworkReconstructor, Reconstructor, choose_device,
};
use treeon_server::admin::PurgeRequest;
use treeon_server::app::{TileFormat, tileset_version};
use treeon_server::seed::{
    self, ExportDir, ExportManifest, Feed, QueueFeed, SeedReport, Seeder, Shard, parse_formats,
    parse_zooms,
};
use treeon_server::{AppState, CacheLocation, Config, LogFormat, ServeOptions, demo};
use treeon_tiles::{Area, Dataset, TileId, tileset};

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
    /// Reconstructs every tree of an orthophoto + CHM and checks each against its own
    /// inputs (top-view IoU, points above the surface, colour); a contact sheet to look at.
    QualityEval(treeon_server::quality_eval::QualityArgs),
    /// Removes tile cache entries: all, a dataset's, or those overlapping a bbox in a zoom
    /// range; on the configured cache, or through a running server (--server).
    Purge(PurgeArgs),
    /// Computes every tile of an area into the cache (resumable; `--shard i/n` or
    /// `--queue postgres://…` for many machines).
    Seed(SeedArgs),
    /// Writes an area's tiles as a static folder (`tileset.json`, `trees/{z}/{x}/{y}.glb`,
    /// `.laz`, …) for any web server or CDN, through the cache when there is one.
    Export(ExportArgs),
    /// Benchmarks (speed and memory targets are checked by these, not by tests).
    #[command(subcommand)]
    Bench(Bench),
}

/// The area of `seed` and `export`.
#[derive(clap::Args)]
struct AreaArgs {
    /// The dataset [default: the first configured; the demo region when none is].
    #[arg(long)]
    dataset: Option<String>,
    /// A WGS84 box [default: the dataset's bounds].
    #[arg(
        long,
        value_name = "W,S,E,N",
        value_delimiter = ',',
        allow_hyphen_values = true,
        conflicts_with = "geojson"
    )]
    bbox: Option<Vec<f64>>,
    /// The Polygon and MultiPolygon geometries of a GeoJSON file (WGS84) instead of a box.
    #[arg(long, value_name = "FILE")]
    geojson: Option<std::path::PathBuf>,
    /// Zoom levels, `Z` or `MIN..MAX` [default: the dataset's tileset zoom].
    #[arg(long, value_name = "MIN..MAX")]
    zoom: Option<String>,
    /// Tiles computed at once (each uses the backend's own threads too).
    #[arg(long, default_value_t = 1)]
    jobs: usize,
}

#[derive(clap::Args)]
struct SeedArgs {
    #[command(flatten)]
    area: AreaArgs,
    /// Formats cached per tile (default query options).
    #[arg(long, value_delimiter = ',', default_value = "glb,laz,json")]
    formats: Vec<String>,
    /// Only the tiles of shard I of N (0-based; a stable hash of the tile), so N machines
    /// given the same area and I = 0..N-1 share the work with no coordination.
    #[arg(long, value_name = "I/N", conflicts_with = "queue")]
    shard: Option<Shard>,
    /// Claim tiles from a PostgreSQL work queue shared by any number of workers (the
    /// table is created on first use). Pair it with a shared cache (PostgreSQL + S3).
    #[arg(long, value_name = "postgres://…")]
    queue: Option<String>,
    /// The queue job's name [default: a hash of dataset, versions, formats and tiles, the
    /// same on every worker given the same options].
    #[arg(long, requires = "queue")]
    job: Option<String>,
    /// Seconds a queue claim lasts; a worker that dies frees its tiles after this.
    #[arg(long, default_value_t = 600, requires = "queue")]
    lease: u64,
    /// Claims of one tile before the queue gives up on it.
    #[arg(long, default_value_t = 3, requires = "queue")]
    max_attempts: u32,
    /// Prints the plan (tiles per zoom, the job id) and exits.
    #[arg(long)]
    dry_run: bool,
    /// The same options as `treeon serve` (datasets, model, cache location, …).
    #[command(flatten)]
    serve: ServeOptions,
}

#[derive(clap::Args)]
struct ExportArgs {
    #[command(flatten)]
    area: AreaArgs,
    /// The folder (created; an earlier export of the same versions is completed).
    #[arg(long, value_name = "DIR")]
    out: std::path::PathBuf,
    /// Formats written: glb for the tileset's content tiles (at the tileset zoom), the
    /// others at --zoom.
    #[arg(long, value_delimiter = ',', default_value = "glb,laz")]
    formats: Vec<String>,
    /// The same options as `treeon serve` (datasets, model, cache location, …).
    #[command(flatten)]
    serve: ServeOptions,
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
    treeon_tiles::configure_gdal();
}

/// Waits for SIGTERM or SIGINT. The handlers are registered by the caller before the
/// server announces itself, so a signal right after the URL line is never the default
/// (killing) action.
async fn shutdown_signal(mut term: signal::unix::Signal, mut int: signal::unix::Signal) {
    tokio::select! { _ = term.recv() => {}, _ = int.recv() => {} }
    tracing::info!("shutdown signal received: finishing in-flight requests");
}

/// The configured datasets opened (the demo region, made on first use, when none is).
async fn open_datasets(config: &Config) -> anyhow::Result<Vec<Arc<Dataset>>> {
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
fn load_model(config: &Config) -> anyhow::Result<Arc<dyn Reconstructor>> {
    Ok(match &config.model {
        Some(dir) => {
            let (device, label) =
                choose_device(config.backend.into()).context("choosing the compute backend")?;
            let weights = load_weights(dir, &device)
                .with_context(|| format!("loading the network from {}", dir.display()))?;
            tracing::info!(dir = %dir.display(), version = %weights.version, backend = %label, "network loaded");
            let mut network = NetworkReconstructor::new(weights, device, label);
            network.set_params(InferenceParams {
                surface_fraction: config.observed_surface,
                ..network.params().clone()
            });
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
async fn configured_cache(config: &Config) -> anyhow::Result<Option<Arc<Cache>>> {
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
    let front = treeon_server::fast::Front::new(state);
    treeon_server::listen::serve(listener, front, conn, metrics, shutdown_signal(term, int)).await;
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
        let zooms = parse_zooms(z).map_err(anyhow::Error::msg)?;
        request.min_zoom = Some(*zooms.start());
        request.max_zoom = Some(*zooms.end());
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

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?)
}

/// The dataset, area and zooms of `seed` / `export`, and the seeder over them.
async fn prepare(
    area: &AreaArgs,
    config: &Config,
    export: Option<&std::path::Path>,
) -> anyhow::Result<(Arc<Seeder>, Area, RangeInclusive<u8>)> {
    let datasets = open_datasets(config).await?;
    let dataset = match &area.dataset {
        None => datasets[0].clone(),
        Some(name) => datasets
            .iter()
            .find(|d| d.name() == name)
            .cloned()
            .with_context(|| {
                let names: Vec<&str> = datasets.iter().map(|d| d.name()).collect();
                format!(
                    "no dataset named {name:?}; configured: {}",
                    names.join(", ")
                )
            })?,
    };
    let shape = match (&area.bbox, &area.geojson) {
        (Some(b), _) => {
            anyhow::ensure!(b.len() == 4, "--bbox takes W,S,E,N");
            Area::bbox(b[0], b[1], b[2], b[3])?
        }
        (None, Some(path)) => Area::from_geojson_file(path)?,
        (None, None) => {
            let b = dataset.bounds_lonlat;
            Area::bbox(b.min_x, b.min_y, b.max_x, b.max_y)?
        }
    };
    let zooms = match &area.zoom {
        Some(z) => parse_zooms(z).map_err(anyhow::Error::msg)?,
        None => dataset.tileset_zoom()..=dataset.tileset_zoom(),
    };
    let model = load_model(config)?;
    let cache = configured_cache(config).await?;
    let export = match export {
        Some(dir) => {
            let manifest = ExportManifest {
                dataset: dataset.name().to_owned(),
                data_version: dataset.data_version.clone(),
                model: model.info().key(),
            };
            Some(ExportDir::open(dir, &manifest)?)
        }
        None => None,
    };
    let seeder = Arc::new(Seeder {
        dataset,
        model,
        cache,
        export,
    });
    Ok((seeder, shape, zooms))
}

/// The worker's name in the queue: host and process.
fn worker_name() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_owned())
        .unwrap_or_else(|_| "unknown-host".into());
    format!("{host}:{}", std::process::id())
}

/// Prints the run's totals: a line for people on stderr, JSON on stdout for scripts.
fn print_report(what: &str, dataset: &str, r: &SeedReport) -> anyhow::Result<()> {
    eprintln!(
        "{what} {} tiles of {dataset} in {:.1} s: {} computed, {} already stored, {} failed; {} trees, {:.1} MB",
        r.tiles,
        r.seconds,
        r.computed,
        r.skipped,
        r.failed,
        r.trees,
        r.bytes as f64 / 1e6
    );
    println!("{}", serde_json::to_string(r)?);
    Ok(())
}

/// `treeon seed`.
async fn seed(args: SeedArgs, config: Config) -> anyhow::Result<()> {
    let formats = parse_formats(&args.formats).map_err(anyhow::Error::msg)?;
    anyhow::ensure!(
        config.cache.is_some(),
        "treeon seed fills the tile cache, and cache_index = off: configure a cache"
    );
    let (seeder, area, zooms) = prepare(&args.area, &config, None).await?;
    let mut tiles = seed::plan(&seeder.dataset, &area, zooms.clone())?;
    if let Some(shard) = args.shard {
        tiles.retain(|&t| shard.keeps(t));
    }
    let work: Vec<_> = tiles.into_iter().map(|t| (t, formats.clone())).collect();
    let job = args
        .job
        .clone()
        .unwrap_or_else(|| seed::job_id(&seeder, &work));
    if args.dry_run {
        for z in zooms {
            let n = work.iter().filter(|(t, _)| t.z == z).count();
            println!("zoom {z}: {n} tiles");
        }
        println!("total: {} tiles; job {job}", work.len());
        return Ok(());
    }
    let feed = match &args.queue {
        None => Feed::List(work),
        Some(url) => Feed::Queue(QueueFeed {
            queue: SeedQueue::open(url)
                .await
                .with_context(|| format!("opening the seed queue {}", redact(url)))?,
            job,
            worker: worker_name(),
            lease: std::time::Duration::from_secs(args.lease),
            max_attempts: args.max_attempts.max(1),
            work,
        }),
    };
    let name = seeder.dataset.name().to_owned();
    let report = seed::run(seeder, feed, args.area.jobs).await;
    match report {
        Ok(r) => print_report("seeded", &name, &r),
        Err(e) => Err(e.into()),
    }
}

/// `treeon export`.
async fn export(args: ExportArgs, config: Config) -> anyhow::Result<()> {
    let formats = parse_formats(&args.formats).map_err(anyhow::Error::msg)?;
    let (seeder, area, zooms) = prepare(&args.area, &config, Some(&args.out)).await?;
    let ds = seeder.dataset.clone();
    // glb: the tileset's content tiles in the area; the others at the zooms asked.
    let mut work: BTreeMap<TileId, Vec<TileFormat>> = BTreeMap::new();
    let mut tileset_json = None;
    if formats.contains(&TileFormat::Glb) {
        let version = tileset_version(&ds, seeder.model.info());
        let (a, d) = (area.clone(), ds.clone());
        let folder = seeder.export.clone().expect("an export");
        // The area's leaves, and those of earlier exports into the folder: the tileset
        // covers every glb the folder holds.
        let ts = tokio::task::spawn_blocking(move || {
            tileset::tileset_where(&d, &version, |t| {
                a.touches(&t.lonlat_bounds()) || folder.exists(t, TileFormat::Glb)
            })
        })
        .await??;
        for t in tileset::content_tiles(&ts) {
            work.entry(t).or_default().push(TileFormat::Glb);
        }
        tileset_json = Some(ts);
    }
    let others: Vec<TileFormat> = formats
        .iter()
        .copied()
        .filter(|&f| f != TileFormat::Glb)
        .collect();
    if !others.is_empty() {
        for t in seed::plan(&ds, &area, zooms)? {
            work.entry(t).or_default().extend(&others);
        }
    }
    let folder = seeder.export.clone().expect("an export");
    let report = seed::run(
        seeder,
        Feed::List(work.into_iter().collect()),
        args.area.jobs,
    )
    .await?;
    // Last, so that every content URI it names is already there.
    if let Some(ts) = tileset_json {
        folder.write_tileset(&ts)?;
    }
    print_report("exported", ds.name(), &report)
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
        Command::QualityEval(args) => {
            init_logging(LogFormat::Text);
            print!("{}", treeon_server::quality_eval::run(&args)?);
            Ok(())
        }
        Command::Purge(args) => {
            init_logging(LogFormat::Text);
            tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()?
                .block_on(purge(args))
        }
        Command::Seed(args) => {
            let config = args.serve.clone().resolve()?;
            init_logging(config.log_format);
            runtime()?.block_on(seed(args, config))
        }
        Command::Export(args) => {
            let config = args.serve.clone().resolve()?;
            init_logging(config.log_format);
            runtime()?.block_on(export(args, config))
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
