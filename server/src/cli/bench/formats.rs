//! `treeon bench formats`: bytes per tree and per point, and encoding time, of every tile
//! format over every content tile of the demo region's `tileset.json` (the geometric
//! stand-in makes the points, as `treeon serve` does without `--model`).

use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use treeon_model::GeometricStandIn;
use treeon_tiles::crs::PointCrs;
use treeon_tiles::geojson::FeatureGeometry;
use treeon_tiles::{Dataset, TileOutput, TilesError, compute_tile, tileset};

/// What to measure.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchFormatsArgs {
    /// Data dir holding (or to hold) the demo region, as for `treeon serve`.
    #[arg(long, default_value = "treeon-data")]
    pub data_dir: PathBuf,
}

type Encoder = fn(&TileOutput, &str) -> Result<Vec<u8>, TilesError>;

/// The formats measured, as the routes name them.
const FORMATS: [(&str, Encoder); 7] = [
    ("las", |o, w| {
        treeon_tiles::las::encode(o, w, PointCrs::Dataset, false)
    }),
    ("laz", |o, w| {
        treeon_tiles::las::encode(o, w, PointCrs::Dataset, true)
    }),
    ("las?crs=4978", |o, w| {
        treeon_tiles::las::encode(o, w, PointCrs::Ecef, false)
    }),
    ("laz?crs=4978", |o, w| {
        treeon_tiles::las::encode(o, w, PointCrs::Ecef, true)
    }),
    ("glb", treeon_tiles::glb::encode),
    ("json", |o, w| {
        treeon_tiles::geojson::encode(o, w, FeatureGeometry::Apex)
    }),
    ("json?geometry=crown", |o, w| {
        treeon_tiles::geojson::encode(o, w, FeatureGeometry::Crown)
    }),
];

/// Runs the measurement and returns a Markdown report.
pub fn run(args: &BenchFormatsArgs) -> anyhow::Result<String> {
    std::fs::create_dir_all(&args.data_dir)?;
    let (cfg, _) =
        treeon_server::demo::ensure(&args.data_dir).context("preparing the demo region")?;
    let ds = Dataset::open(cfg)?;
    let t = Instant::now();
    let ts = tileset::tileset(&ds, "bench")?;
    let tileset_time = t.elapsed();
    let tiles = tileset::content_tiles(&ts);
    let model = GeometricStandIn::default();
    let (mut trees, mut points) = (0usize, 0usize);
    let mut bytes = [0usize; FORMATS.len()];
    let mut time = [Duration::ZERO; FORMATS.len()];
    let mut compute = Duration::ZERO;
    for &tile in &tiles {
        let t = Instant::now();
        let out = compute_tile(&ds, tile, &model)?;
        compute += t.elapsed();
        trees += out.trees.len();
        points += out.point_count();
        for (i, (_, encode)) in FORMATS.iter().enumerate() {
            let t = Instant::now();
            bytes[i] += encode(&out, &ds.wkt)?.len();
            time[i] += t.elapsed();
        }
    }
    let mut r = String::new();
    writeln!(
        r,
        "demo region, tileset zoom {}: {} content tiles, {trees} trees, {points} points ({:.0} per tree); \
         tileset.json built in {:.0} ms ({} bytes); tiles computed in {:.1} s (read, segment, stand-in)\n",
        ds.tileset_zoom(),
        tiles.len(),
        points as f64 / trees.max(1) as f64,
        tileset_time.as_secs_f64() * 1e3,
        ts.to_string().len(),
        compute.as_secs_f64(),
    )?;
    writeln!(
        r,
        "| format | bytes (all tiles) | bytes per tree | bytes per point | encode ms per tile |"
    )?;
    writeln!(r, "|---|---|---|---|---|")?;
    for (i, (name, _)) in FORMATS.iter().enumerate() {
        // The inventory holds no points: per point means nothing there.
        let per_point = if name.starts_with("json") {
            "—".to_owned()
        } else {
            format!("{:.2}", bytes[i] as f64 / points.max(1) as f64)
        };
        writeln!(
            r,
            "| {name} | {} | {:.0} | {per_point} | {:.2} |",
            bytes[i],
            bytes[i] as f64 / trees.max(1) as f64,
            time[i].as_secs_f64() * 1e3 / tiles.len().max(1) as f64,
        )?;
    }
    Ok(r)
}
