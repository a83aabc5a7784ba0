//! Bulk seeding and static export for GIS operators: `treeon seed` computes every tile of
//! an area into the cache, `treeon export` writes them as a static folder.
//!
//! - Resumable: a tile's formats already in the cache (same dataset, data and model
//!   versions) are skipped, and the cache writes each entry atomically, so a run killed with
//!   `kill -9` loses at most the tiles in hand; run it again to finish.
//! - Many machines: `--shard i/n` keeps the tiles whose stable hash falls in shard `i` (any
//!   scheduler can start `n` workers with the same area), or `--queue postgres://…` lets any
//!   number of workers claim tiles from a PostgreSQL table ([`treeon_cache::SeedQueue`]).
//! - A tile is computed once for all its missing formats (one reconstruction, several
//!   encodings).

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::ops::RangeInclusive;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tokio::task::JoinSet;
use treeon_cache::{Cache, CacheError, Entry, QueuedTile, SeedQueue};
use treeon_model::Reconstructor;
use treeon_tiles::{Area, Dataset, TileId, TilesError};

use crate::error::chain;
use crate::tile::{TileFormat, TileOptions, TileRequest, compute_lod, compute_output};
use treeon_tiles::Tiling;
use treeon_tiles::lod::{LodSpec, LodTile};

/// Errors of seeding and exporting.
#[derive(Debug, thiserror::Error)]
pub enum SeedError {
    #[error(transparent)]
    Tiles(#[from] TilesError),
    #[error(transparent)]
    Cache(#[from] CacheError),
    /// An option that cannot work, with what to do instead.
    #[error("{0}")]
    Usage(String),
    #[error("export folder {}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("export folder {}: {problem}", path.display())]
    Export { path: PathBuf, problem: String },
    #[error("a tile task failed: {0}")]
    Task(#[from] tokio::task::JoinError),
    /// Some tiles failed (each was logged); the others are stored.
    #[error("{failed} tiles failed (see the log); run again to retry them")]
    Failed { failed: u64 },
}

/// `--shard i/n`: the tiles whose stable hash modulo `n` is `i` (0-based).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: u64,
    pub count: u64,
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Shard, String> {
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| format!("--shard takes I/N (e.g. 0/4), got {s:?}"))?;
        let (index, count): (u64, u64) = (
            i.trim()
                .parse()
                .map_err(|_| format!("--shard {s:?}: I is not a number"))?,
            n.trim()
                .parse()
                .map_err(|_| format!("--shard {s:?}: N is not a number"))?,
        );
        if count == 0 || index >= count {
            return Err(format!("--shard {s:?}: needs 0 ≤ I < N"));
        }
        Ok(Shard { index, count })
    }
}

impl Shard {
    /// Whether the tile is this shard's: a fixed 64-bit mix of (z, x, y) (splitmix64), the
    /// same on every machine and for every area, so overlapping runs agree.
    pub fn keeps(&self, t: TileId) -> bool {
        let mut v = ((t.z as u64) << 58) ^ ((t.x as u64) << 29) ^ t.y as u64;
        v = v.wrapping_add(0x9E37_79B9_7F4A_7C15);
        v = (v ^ (v >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        v = (v ^ (v >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        v ^= v >> 31;
        v % self.count == self.index
    }
}

/// Parses `--zoom`: `Z` or `MIN..MAX` (inclusive).
pub fn parse_zooms(s: &str) -> Result<RangeInclusive<u8>, String> {
    let (lo, hi) = s.split_once("..").unwrap_or((s, s));
    let num = |v: &str| {
        v.trim()
            .parse::<u8>()
            .map_err(|_| format!("--zoom takes Z or MIN..MAX, got {s:?}"))
    };
    let (lo, hi) = (num(lo)?, num(hi)?);
    if lo > hi {
        return Err(format!("--zoom {s:?}: MIN is above MAX"));
    }
    Ok(lo..=hi)
}

/// Parses `--formats` (extensions, comma separated) without repeats, in the given order.
pub fn parse_formats(names: &[String]) -> Result<Vec<TileFormat>, String> {
    let mut out = Vec::new();
    for n in names {
        let f = TileFormat::parse(n.trim())
            .ok_or_else(|| format!("--formats: unknown format {n:?}; use las, laz, glb, json"))?;
        if !out.contains(&f) {
            out.push(f);
        }
    }
    if out.is_empty() {
        return Err("--formats: name at least one of las, laz, glb, json".into());
    }
    Ok(out)
}

/// The tiles of `area` at each zoom of `zooms` that touch the dataset, in zoom then row
/// order. Zooms outside the dataset's served range are refused (the server would answer
/// 404 for them).
pub fn plan(
    ds: &Dataset,
    area: &Area,
    zooms: RangeInclusive<u8>,
) -> Result<Vec<TileId>, SeedError> {
    let (min, max) = (ds.config.min_zoom, ds.config.max_zoom);
    if *zooms.start() < min || *zooms.end() > max {
        return Err(SeedError::Usage(format!(
            "dataset {:?} serves zoom {min} to {max}; --zoom {}..{} is outside it",
            ds.name(),
            zooms.start(),
            zooms.end()
        )));
    }
    let data = ds.bounds_lonlat;
    let mut tiles = Vec::new();
    for z in zooms {
        tiles.extend(
            area.tiles(z)
                .into_iter()
                .filter(|t| t.lonlat_bounds().touches(&data)),
        );
    }
    Ok(tiles)
}

/// A stable id for a job: the same dataset, versions, formats and tiles give the same id
/// on every worker, so they all join one queue job without being told its name.
pub fn job_id(seeder: &Seeder, work: &[(TileId, Vec<TileFormat>)]) -> String {
    let mut h = Sha256::new();
    let info = seeder.model.info();
    for part in [
        seeder.dataset.name(),
        &seeder.dataset.data_version,
        &info.name,
        &info.version,
    ] {
        h.update(part.as_bytes());
        h.update([0]);
    }
    for (t, formats) in work {
        h.update(t.z.to_le_bytes());
        h.update(t.x.to_le_bytes());
        h.update(t.y.to_le_bytes());
        for f in formats {
            h.update(f.name().as_bytes());
        }
        h.update([0]);
    }
    let hex: String = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
    format!("seed-{}-{}", seeder.dataset.name(), &hex[..16])
}

/// What one tile took.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TileDone {
    /// Formats encoded by this run (0: every format was already there).
    pub computed: usize,
    /// Trees in the tile (0 when nothing was computed: a skipped tile is not opened).
    pub trees: u64,
    /// Bytes stored or written by this run.
    pub bytes: u64,
}

/// Computes tiles into the cache and/or an export folder.
pub struct Seeder {
    pub dataset: Arc<Dataset>,
    pub model: Arc<dyn Reconstructor>,
    pub cache: Option<Arc<Cache>>,
    pub export: Option<ExportDir>,
    /// The leaves a glb above them takes its trees from (None: all): an export's tileset
    /// holds the area's leaves only, and its inner tiles must hold their trees only.
    pub leaves: Option<LeafFilter>,
}

/// Which leaves a run's glbs above the leaves are made of.
pub type LeafFilter = Arc<dyn Fn(TileId) -> bool + Send + Sync>;

impl Seeder {
    /// A leaf's level-of-detail tile: from the cache, or computed (and stored there).
    async fn lod(&self, leaf: TileId) -> Result<LodTile, SeedError> {
        let request = TileRequest {
            dataset: self.dataset.clone(),
            tile: leaf,
            format: TileFormat::Glb,
            options: TileOptions::default(),
            tiling: Tiling::Mercator,
        };
        let key = request.lod_key(leaf, self.model.info());
        if let Some(c) = &self.cache
            && let Some(e) = c.get(&key).await?
        {
            return Ok(LodTile::from_bytes(&e.bytes)?);
        }
        let model = self.model.clone();
        let ds = self.dataset.clone();
        let (out, lod) =
            tokio::task::spawn_blocking(move || compute_lod(&ds, model.as_ref(), leaf)).await??;
        if let Some(c) = &self.cache {
            c.put(&key, &Entry::new(lod.to_bytes(), out.trees.len() as u64))
                .await?;
        }
        Ok(lod)
    }

    /// Makes sure every format of `formats` of the tile is stored: formats present (in the
    /// cache when seeding, in the folder when exporting) are skipped; an export takes the
    /// bytes from the cache when they are there; the rest are computed together, stored in
    /// the cache (if any) and written to the folder (if any).
    pub async fn tile(&self, tile: TileId, formats: &[TileFormat]) -> Result<TileDone, SeedError> {
        let info = self.model.info();
        let request = |format| TileRequest {
            dataset: self.dataset.clone(),
            tile,
            format,
            options: TileOptions::default(),
            tiling: Tiling::Mercator,
        };
        let mut done = TileDone::default();
        let mut missing = Vec::new();
        for &f in formats {
            let key = request(f).cache_key(info);
            match (&self.cache, &self.export) {
                (_, Some(x)) if x.exists(tile, f) => {}
                (Some(c), Some(x)) => match c.get(&key).await? {
                    Some(e) => {
                        x.write(tile, f, &e.bytes)?;
                        done.bytes += e.bytes.len() as u64;
                    }
                    None => missing.push(f),
                },
                (Some(c), None) => {
                    if !c.contains(&key).await? {
                        missing.push(f)
                    }
                }
                (None, _) => missing.push(f),
            }
        }
        if missing.is_empty() {
            return Ok(done);
        }
        let leaves = request(TileFormat::Glb).lod_leaves();
        let is_leaf = tile.z == self.dataset.tileset_zoom();
        let mut trees = 0;
        let mut encoded = Vec::new();
        if missing.contains(&TileFormat::Glb)
            && request(TileFormat::Glb).uses_lod_tiles()
            && !is_leaf
        {
            // A glb above the leaves: made of their level-of-detail tiles.
            let mut lods = Vec::with_capacity(leaves.len());
            for leaf in leaves {
                if self.leaves.as_ref().is_none_or(|keep| keep(leaf)) {
                    lods.push(self.lod(leaf).await?);
                }
            }
            let req = request(TileFormat::Glb);
            let (out, bytes) = tokio::task::spawn_blocking(move || req.glb(&lods)).await??;
            trees = out.trees.len() as u64;
            encoded.push((TileFormat::Glb, bytes));
            missing.retain(|&f| f != TileFormat::Glb);
        }
        if !missing.is_empty() {
            let clouds = missing.iter().any(|f| f.needs_clouds());
            let model = self.model.clone();
            let todo: Vec<TileRequest> = missing.iter().map(|&f| request(f)).collect();
            let lod_key = request(TileFormat::Glb).lod_key(tile, info);
            let (n, bytes, lod) = tokio::task::spawn_blocking(move || {
                let out = compute_output(&todo[0].dataset, model.as_ref(), tile, clouds)?;
                // The leaf's level-of-detail tile, for the glbs above it (and its own glb:
                // the trees are thinned once).
                let lod = (clouds && is_leaf)
                    .then(|| LodTile::from_output(&out, &LodSpec::of(&todo[0].dataset)));
                let bytes = todo
                    .iter()
                    .map(|r| match (&lod, r.format) {
                        (Some(lod), TileFormat::Glb) => Ok(r.glb(std::slice::from_ref(lod))?.1),
                        _ => r.encode(&out),
                    })
                    .collect::<Result<Vec<_>, TilesError>>()?;
                Ok::<_, TilesError>((out.trees.len() as u64, bytes, lod))
            })
            .await??;
            if let (Some(c), Some(lod)) = (&self.cache, lod) {
                c.put(&lod_key, &Entry::new(lod.to_bytes(), n)).await?;
            }
            trees = n;
            encoded.extend(missing.iter().copied().zip(bytes));
        }
        for (f, bytes) in encoded {
            done.bytes += bytes.len() as u64;
            let entry = Entry::new(bytes, trees);
            if let Some(c) = &self.cache {
                c.put(&request(f).cache_key(info), &entry).await?;
            }
            if let Some(x) = &self.export {
                x.write(tile, f, &entry.bytes)?;
            }
            done.computed += 1;
        }
        done.trees = trees;
        Ok(done)
    }
}

/// Where the tiles come from.
pub enum Feed {
    /// This process's list (after `--shard`).
    List(Vec<(TileId, Vec<TileFormat>)>),
    /// A shared PostgreSQL queue; the list is enqueued, then claimed tile by tile.
    Queue(QueueFeed),
}

pub struct QueueFeed {
    pub queue: SeedQueue,
    pub job: String,
    pub worker: String,
    pub lease: Duration,
    pub max_attempts: u32,
    /// Every worker's list (the same on each): enqueued, and the formats of a tile.
    pub work: Vec<(TileId, Vec<TileFormat>)>,
}

/// Totals of a run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct SeedReport {
    /// Tiles this process handled.
    pub tiles: u64,
    /// Of those, tiles with at least one format computed.
    pub computed: u64,
    /// Of those, tiles whose every format was already stored.
    pub skipped: u64,
    pub failed: u64,
    pub trees: u64,
    pub bytes: u64,
    pub seconds: f64,
}

/// The progress bar (tiles, trees, ETA) on a terminal; a log line every 10 s otherwise.
struct Progress {
    bar: Option<indicatif::ProgressBar>,
    total: u64,
    start: Instant,
    last_line: Instant,
}

impl Progress {
    fn new(total: u64) -> Progress {
        let bar = std::io::stderr().is_terminal().then(|| {
            let b = indicatif::ProgressBar::new(total);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "{elapsed_precise} [{wide_bar}] {pos}/{len} tiles · {msg} · ETA {eta}",
                )
                .expect("valid template"),
            );
            b
        });
        Progress {
            bar,
            total,
            start: Instant::now(),
            last_line: Instant::now(),
        }
    }

    fn update(&mut self, position: u64, r: &SeedReport) {
        let msg = format!(
            "{} trees · {} computed · {} skipped · {} failed",
            r.trees, r.computed, r.skipped, r.failed
        );
        match &self.bar {
            Some(b) => {
                b.set_position(position);
                b.set_message(msg);
            }
            None if self.last_line.elapsed() >= Duration::from_secs(10) => {
                self.last_line = Instant::now();
                let el = self.start.elapsed().as_secs_f64();
                let eta = if position > 0 {
                    el / position as f64 * (self.total - position.min(self.total)) as f64
                } else {
                    f64::NAN
                };
                eprintln!(
                    "seed: {position}/{} tiles · {msg} · {el:.0} s elapsed · ETA {eta:.0} s",
                    self.total
                );
            }
            None => {}
        }
    }

    fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish();
        }
    }
}

/// Runs the feed with up to `jobs` tiles in flight. A failed tile is logged and counted
/// (and released to the queue for a retry); the run goes on and ends with
/// [`SeedError::Failed`] if any failed.
pub async fn run(seeder: Arc<Seeder>, feed: Feed, jobs: usize) -> Result<SeedReport, SeedError> {
    let jobs = jobs.max(1);
    let start = Instant::now();
    let mut report = SeedReport::default();
    let tiles = Tiles {
        seeder,
        set: JoinSet::new(),
    };
    match feed {
        Feed::List(work) => run_list(tiles, work, jobs, &mut report).await?,
        Feed::Queue(q) => run_queue(tiles, q, jobs, &mut report).await?,
    }
    report.seconds = start.elapsed().as_secs_f64();
    if report.failed > 0 {
        return Err(SeedError::Failed {
            failed: report.failed,
        });
    }
    Ok(report)
}

/// The tiles in flight.
struct Tiles {
    seeder: Arc<Seeder>,
    set: JoinSet<(TileId, Result<TileDone, SeedError>)>,
}

impl Tiles {
    fn spawn(&mut self, t: TileId, formats: Vec<TileFormat>) {
        let s = self.seeder.clone();
        self.set
            .spawn(async move { (t, s.tile(t, &formats).await) });
    }
}

/// Runs a list of tiles, `jobs` at a time.
async fn run_list(
    mut tiles: Tiles,
    work: Vec<(TileId, Vec<TileFormat>)>,
    jobs: usize,
    report: &mut SeedReport,
) -> Result<(), SeedError> {
    let mut progress = Progress::new(work.len() as u64);
    let mut pending = work.into_iter();
    loop {
        while tiles.set.len() < jobs {
            let Some((t, f)) = pending.next() else { break };
            tiles.spawn(t, f);
        }
        let Some(joined) = tiles.set.join_next().await else {
            break;
        };
        let (t, r) = joined?;
        account(report, t, &r);
        progress.update(report.tiles, report);
    }
    progress.finish();
    Ok(())
}

/// Claims tiles from the queue, `jobs` at a time, until the job has no open tile.
async fn run_queue(
    mut tiles: Tiles,
    q: QueueFeed,
    jobs: usize,
    report: &mut SeedReport,
) -> Result<(), SeedError> {
    let formats: BTreeMap<QueuedTile, Vec<TileFormat>> = q
        .work
        .iter()
        .map(|(t, f)| (queued(*t), f.clone()))
        .collect();
    let list: Vec<QueuedTile> = formats.keys().copied().collect();
    let added = q.queue.enqueue(&q.job, &list).await?;
    tracing::info!(job = %q.job, tiles = list.len(), added, worker = %q.worker, "joined the seed queue");
    let mut progress = Progress::new(list.len() as u64);
    // Polling for claims that expire (another worker died) or end (it finishes).
    let poll = (q.lease / 4).clamp(Duration::from_millis(200), Duration::from_secs(5));
    let mut counted = Instant::now();
    loop {
        if tiles.set.len() < jobs {
            let n = jobs - tiles.set.len();
            let claimed = q
                .queue
                .claim(&q.job, &q.worker, n, q.lease, q.max_attempts)
                .await?;
            for c in claimed {
                let t = TileId {
                    z: c.z,
                    x: c.x,
                    y: c.y,
                };
                // A tile of the job this worker did not plan (another version of
                // the binary planned the job): every format it plans itself.
                let f = formats
                    .get(&c)
                    .cloned()
                    .unwrap_or_else(|| q.work.first().map(|w| w.1.clone()).unwrap_or_default());
                tiles.spawn(t, f);
            }
        }
        if tiles.set.is_empty() {
            let p = q.queue.progress(&q.job, q.lease, q.max_attempts).await?;
            progress.update(p.done, report);
            if p.open() == 0 {
                // A tile that failed here may have been retried and stored since:
                // what counts is the job's tiles out of attempts.
                report.failed = p.failed;
                for (t, e) in q.queue.failures(&q.job, 20).await? {
                    tracing::error!(tile = %format!("{}/{}/{}", t.z, t.x, t.y), error = %e, "tile failed for good");
                }
                break;
            }
            tokio::time::sleep(poll).await;
            continue;
        }
        let Some(joined) = tiles.set.join_next().await else {
            continue;
        };
        let (t, r) = joined?;
        account(report, t, &r);
        match &r {
            Ok(_) => q.queue.done(&q.job, queued(t)).await?,
            Err(e) => q.queue.failed(&q.job, queued(t), &chain(e)).await?,
        }
        // The job's counts are a query over its rows: for the display only, so at
        // most once a second, not after every tile.
        if counted.elapsed() >= Duration::from_secs(1) {
            counted = Instant::now();
            let p = q.queue.progress(&q.job, q.lease, q.max_attempts).await?;
            progress.update(p.done, report);
        }
    }
    progress.finish();
    Ok(())
}

/// Adds one tile's outcome to the totals (a failure is logged).
fn account(report: &mut SeedReport, t: TileId, r: &Result<TileDone, SeedError>) {
    report.tiles += 1;
    match r {
        Ok(d) if d.computed > 0 => {
            report.computed += 1;
            report.trees += d.trees;
            report.bytes += d.bytes;
        }
        Ok(d) => {
            report.skipped += 1;
            report.bytes += d.bytes;
        }
        Err(e) => {
            report.failed += 1;
            tracing::error!(tile = %t, error = %chain(e), "tile failed");
        }
    }
}

fn queued(t: TileId) -> QueuedTile {
    QueuedTile {
        z: t.z,
        x: t.x,
        y: t.y,
    }
}

/// What an export folder holds, in its `treeon-export.json`: a folder is only ever added
/// to with the same dataset, data and model versions.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExportManifest {
    pub dataset: String,
    pub data_version: String,
    pub model: String,
}

/// The name of the manifest in an export folder.
pub const MANIFEST: &str = "treeon-export.json";

/// A static export folder: `tileset.json` and `trees/{z}/{x}/{y}.{ext}`, the paths of the
/// server's short routes, so any web server or CDN serving the folder answers the same
/// URLs (the tileset's content URIs are relative: `trees/{z}/{x}/{y}.glb`).
#[derive(Debug, Clone)]
pub struct ExportDir {
    root: PathBuf,
}

impl ExportDir {
    /// Opens (creating) the folder for `manifest`; a folder holding another dataset's or
    /// other versions' export is refused (mixing them would serve a blend).
    pub fn open(root: &Path, manifest: &ExportManifest) -> Result<ExportDir, SeedError> {
        let io = |source| SeedError::Io {
            path: root.to_owned(),
            source,
        };
        std::fs::create_dir_all(root).map_err(io)?;
        let x = ExportDir {
            root: root.to_owned(),
        };
        let path = root.join(MANIFEST);
        match std::fs::read(&path) {
            Ok(bytes) => {
                let old: ExportManifest =
                    serde_json::from_slice(&bytes).map_err(|e| SeedError::Export {
                        path: path.clone(),
                        problem: format!("unreadable manifest: {e}"),
                    })?;
                if &old != manifest {
                    return Err(SeedError::Export {
                        path: root.to_owned(),
                        problem: format!(
                            "holds an export of dataset {:?}, data {}, model {} — not of {:?}, data {}, model {}; use an empty folder",
                            old.dataset,
                            old.data_version,
                            old.model,
                            manifest.dataset,
                            manifest.data_version,
                            manifest.model
                        ),
                    });
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                let nonempty = std::fs::read_dir(root).map_err(io)?.next().is_some();
                if nonempty {
                    return Err(SeedError::Export {
                        path: root.to_owned(),
                        problem: format!("is not empty and has no {MANIFEST}: use an empty folder"),
                    });
                }
                let json = serde_json::to_vec_pretty(manifest).expect("serialisable");
                x.write_file(&path, &json)?;
            }
            Err(e) => return Err(io(e)),
        }
        Ok(x)
    }

    /// `trees/{z}/{x}/{y}.{ext}` under the folder.
    pub fn tile_path(&self, t: TileId, f: TileFormat) -> PathBuf {
        self.root
            .join("trees")
            .join(t.z.to_string())
            .join(t.x.to_string())
            .join(format!("{}.{}", t.y, f.name()))
    }

    pub fn exists(&self, t: TileId, f: TileFormat) -> bool {
        self.tile_path(t, f).is_file()
    }

    pub fn write(&self, t: TileId, f: TileFormat, bytes: &[u8]) -> Result<(), SeedError> {
        self.write_file(&self.tile_path(t, f), bytes)
    }

    /// Writes `tileset.json`.
    pub fn write_tileset(&self, tileset: &serde_json::Value) -> Result<(), SeedError> {
        self.write_file(
            &self.root.join("tileset.json"),
            tileset.to_string().as_bytes(),
        )
    }

    /// Atomically ([`treeon_cache::write_atomic`]): a killed export never leaves a
    /// truncated file under a final name, so a rerun skips only complete files.
    fn write_file(&self, path: &Path, bytes: &[u8]) -> Result<(), SeedError> {
        Ok(treeon_cache::write_atomic(path, bytes)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_split_every_tile_exactly_once() {
        let n = 5;
        let shards: Vec<Shard> = (0..n)
            .map(|i| format!("{i}/{n}").parse().unwrap())
            .collect();
        let mut counts = [0usize; 5];
        for x in 0..40 {
            for y in 0..40 {
                let t = TileId { z: 18, x, y };
                let owners: Vec<usize> = (0..n as usize).filter(|&i| shards[i].keeps(t)).collect();
                assert_eq!(owners.len(), 1, "{t}");
                counts[owners[0]] += 1;
            }
        }
        // Balanced within 25 % of the mean (1600 / 5 = 320).
        for c in counts {
            assert!((240..=400).contains(&c), "{counts:?}");
        }
    }

    #[test]
    fn shard_and_zoom_syntax() {
        assert_eq!(
            "1/4".parse::<Shard>().unwrap(),
            Shard { index: 1, count: 4 }
        );
        for bad in ["4/4", "1", "a/2", "0/0", "-1/2"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
        assert_eq!(parse_zooms("17..19").unwrap(), 17..=19);
        assert_eq!(parse_zooms("18").unwrap(), 18..=18);
        assert!(parse_zooms("19..17").is_err());
        assert!(parse_zooms("x").is_err());
        let f = parse_formats(&["glb".into(), "laz".into(), "glb".into()]).unwrap();
        assert_eq!(f, vec![TileFormat::Glb, TileFormat::Laz]);
        assert!(parse_formats(&["tif".into()]).is_err());
    }

    #[test]
    fn an_export_folder_refuses_other_versions_and_foreign_files() {
        let dir = tempfile::tempdir().unwrap();
        let m = ExportManifest {
            dataset: "demo".into(),
            data_version: "d1".into(),
            model: "m/1".into(),
        };
        let x = ExportDir::open(dir.path(), &m).unwrap();
        let t = TileId { z: 18, x: 1, y: 2 };
        x.write(t, TileFormat::Glb, b"glTF").unwrap();
        assert!(x.exists(t, TileFormat::Glb));
        assert_eq!(
            std::fs::read(dir.path().join("trees/18/1/2.glb")).unwrap(),
            b"glTF"
        );
        // No temporary file is left beside it.
        let names: Vec<_> = std::fs::read_dir(dir.path().join("trees/18/1"))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("2.glb")]);
        // The same versions reopen; others are refused.
        ExportDir::open(dir.path(), &m).unwrap();
        let other = ExportManifest {
            model: "m/2".into(),
            ..m.clone()
        };
        let e = ExportDir::open(dir.path(), &other)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("m/1") && e.contains("m/2"), "{e}");
        // A non-empty folder without a manifest is not ours.
        let foreign = tempfile::tempdir().unwrap();
        std::fs::write(foreign.path().join("index.html"), "x").unwrap();
        let e = ExportDir::open(foreign.path(), &m)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("not empty"), "{e}");
    }
}
