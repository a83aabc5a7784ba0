//! `treeon bench cold`: every content tile of the demo region's `tileset.json` computed
//! cold (no tile cache), as a cache miss in `treeon serve` computes it, with the time split
//! per stage — read, segment, prepare, infer, densify, encode — and the share of the whole
//! that lies outside the model's inference.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use treeon_model::{GeometricStandIn, NetworkReconstructor, Reconstructor, choose_device};
use treeon_tiles::Tiling;
use treeon_tiles::{Dataset, tileset};

use treeon_server::options::Backend;
use treeon_server::tile::{TileFormat, TileOptions, TileRequest};

/// What to measure.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchColdArgs {
    /// Data dir holding (or to hold) the demo region, as for `treeon serve`.
    #[arg(long, default_value = "treeon-data")]
    pub data_dir: PathBuf,
    /// The network's folder (`config.json` + `model.safetensors`), or `stand-in` for the
    /// geometric stand-in (what `treeon serve` runs without `--model`).
    #[arg(long, default_value = "model/weights/local")]
    pub model: String,
    /// Compute backend of the network.
    #[arg(long, value_enum, default_value = "cpu")]
    pub backend: Backend,
    /// The format each tile is encoded in (glb: the tileset's content).
    #[arg(long, default_value = "glb")]
    pub format: String,
    /// Only the first N content tiles (0: all).
    #[arg(long, default_value_t = 0)]
    pub limit: usize,
}

/// Time per stage over all tiles.
#[derive(Debug, Clone, Copy, Default)]
struct Totals {
    read: Duration,
    segment: Duration,
    prepare: Duration,
    infer: Duration,
    densify: Duration,
    encode: Duration,
    /// Wall-clock time of the whole tile (the stages plus what lies between them).
    wall: Duration,
    trees: usize,
    points: usize,
    bytes: usize,
}

impl Totals {
    /// Adds one computed tile.
    fn add(&mut self, out: &treeon_tiles::TileOutput, encoded: usize, encode: Duration) {
        let s = out.timings;
        self.read += s.read;
        self.segment += s.segment;
        self.prepare += s.prepare;
        self.infer += s.infer;
        self.densify += s.densify;
        self.encode += encode;
        self.trees += out.trees.len();
        self.points += out.point_count();
        self.bytes += encoded;
    }

    /// The stages' table rows, with what lies between the stages.
    fn stages(&self) -> [(&'static str, Duration); 7] {
        let staged =
            self.read + self.segment + self.prepare + self.infer + self.densify + self.encode;
        [
            ("read", self.read),
            ("segment", self.segment),
            ("prepare (crops, height patches)", self.prepare),
            ("infer", self.infer),
            (
                "densify (top-K, densification, trunk, colours)",
                self.densify,
            ),
            ("encode", self.encode),
            ("other (between stages)", self.wall.saturating_sub(staged)),
        ]
    }
}

/// Loads the model as `treeon serve --model DIR --backend B` does, or the stand-in.
fn model(args: &BenchColdArgs) -> anyhow::Result<Arc<dyn Reconstructor>> {
    if args.model == "stand-in" {
        return Ok(Arc::new(GeometricStandIn::default()));
    }
    let dir = PathBuf::from(&args.model);
    let (device, label) = choose_device(args.backend.into()).context("choosing the backend")?;
    Ok(Arc::new(
        NetworkReconstructor::load(&dir, device, label)
            .with_context(|| format!("loading {}", dir.display()))?,
    ))
}

/// Runs the measurement and returns a Markdown report.
pub fn run(args: &BenchColdArgs) -> anyhow::Result<String> {
    let format = TileFormat::ALL
        .into_iter()
        .find(|f| f.name() == args.format)
        .with_context(|| format!("unknown format {:?}", args.format))?;
    std::fs::create_dir_all(&args.data_dir)?;
    let (cfg, _) =
        treeon_server::demo::ensure(&args.data_dir).context("preparing the demo region")?;
    let ds = Arc::new(Dataset::open(cfg)?);
    let model = model(args)?;
    let info = model.info().clone();
    let ts = tileset::tileset(&ds, "bench")?;
    let mut tiles = tileset::content_tiles(&ts);
    if args.limit > 0 {
        tiles.truncate(args.limit);
    }
    let mut t = Totals::default();
    for &tile in &tiles {
        let start = Instant::now();
        let request = TileRequest {
            dataset: ds.clone(),
            tile,
            format,
            options: TileOptions::default(),
            tiling: Tiling::Mercator,
        };
        let (out, encoded, encode) = request.run(model.as_ref())?;
        t.wall += start.elapsed();
        t.add(&out, encoded.len(), encode);
    }
    let n = tiles.len().max(1) as f64;
    let wall = t.wall.as_secs_f64().max(1e-12);
    let (trees, points, bytes) = (t.trees, t.points, t.bytes);
    let mut r = String::new();
    writeln!(
        r,
        "demo region, tileset zoom {}: {} content tiles computed cold, {trees} trees, {points} points, \
         {bytes} bytes of .{}; model {}/{} on {} ({}); {:.2} s in all, {:.0} ms per tile, {:.0} ms per tree\n",
        ds.tileset_zoom(),
        tiles.len(),
        format.name(),
        info.name,
        info.version,
        info.backend,
        if info.is_network {
            "the network"
        } else {
            "the geometric stand-in"
        },
        wall,
        wall * 1e3 / n,
        wall * 1e3 / trees.max(1) as f64,
    )?;
    writeln!(r, "| stage | seconds | ms per tile | share |")?;
    writeln!(r, "|---|---|---|---|")?;
    for (name, d) in t.stages() {
        writeln!(
            r,
            "| {name} | {:.3} | {:.1} | {:.1} % |",
            d.as_secs_f64(),
            d.as_secs_f64() * 1e3 / n,
            100.0 * d.as_secs_f64() / wall,
        )?;
    }
    let outside = t.wall.saturating_sub(t.infer).as_secs_f64();
    writeln!(
        r,
        "\noutside inference (everything but `infer`): {:.3} s of {:.3} s = **{:.1} %** (target ≤ 20 %)",
        outside,
        wall,
        100.0 * outside / wall
    )?;
    Ok(r)
}
