//! `treeon seed`: every tile of an area computed into the cache (resumable; sharded or
//! through a PostgreSQL queue for many machines).

use anyhow::Context;
use treeon_cache::{SeedQueue, redact};
use treeon_server::seed::{self, Feed, QueueFeed, Shard, parse_formats};
use treeon_server::{Config, ServeOptions};

use super::area::{AreaArgs, prepare, print_report};
use super::setup::{init_logging, runtime};

#[derive(clap::Args)]
pub struct SeedArgs {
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

pub fn run(args: SeedArgs) -> anyhow::Result<()> {
    let config = args.serve.clone().resolve()?;
    init_logging(config.log_format);
    runtime()?.block_on(seed(args, config))
}

/// The worker's name in the queue: host and process.
fn worker_name() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_owned())
        .unwrap_or_else(|_| "unknown-host".into());
    format!("{host}:{}", std::process::id())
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
