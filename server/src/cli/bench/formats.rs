//! `treeon bench formats`: bytes per tree and per point, and encoding time, of every tile
//! format over every leaf of the demo region's `tileset.json` (the geometric stand-in makes
//! the points, as `treeon serve` does without `--model`; or the network of `--model`), and
//! the tileset's glb content level by level (the leaves' trees thinned, `tiles::lod`).

use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use std::collections::BTreeMap;

use treeon_model::{
    BackendChoice, GeometricStandIn, NetworkReconstructor, Reconstructor, choose_device,
};
use treeon_tiles::crs::PointCrs;
use treeon_tiles::geojson::FeatureGeometry;
use treeon_tiles::lod::{LodSpec, LodTile};
use treeon_tiles::{Dataset, TileId, TileOutput, TilesError, compute_tile, tileset};

/// What to measure.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchFormatsArgs {
    /// Data dir holding (or to hold) the demo region, as for `treeon serve`.
    #[arg(long, default_value = "treeon-data")]
    pub data_dir: PathBuf,
    /// The network's weights folder (default: the geometric stand-in).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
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
    ("glb (every point)", treeon_tiles::glb::encode),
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
    let spec = LodSpec::of(&ds);
    let tiles: Vec<TileId> = tileset::content_tiles(&ts)
        .into_iter()
        .filter(|t| t.z == spec.leaf_zoom)
        .collect();
    let model: Box<dyn Reconstructor> = match &args.model {
        Some(dir) => {
            let (device, label) = choose_device(BackendChoice::Cpu)?;
            Box::new(
                NetworkReconstructor::load(dir, device, label)
                    .with_context(|| format!("loading {}", dir.display()))?,
            )
        }
        None => Box::new(GeometricStandIn::default()),
    };
    let mut lods = BTreeMap::new();
    // The served glb of the leaves: bytes, time, points.
    let mut served = (0usize, Duration::ZERO, 0usize);
    let (mut trees, mut points) = (0usize, 0usize);
    let mut bytes = [0usize; FORMATS.len()];
    let mut time = [Duration::ZERO; FORMATS.len()];
    let mut compute = Duration::ZERO;
    for &tile in &tiles {
        let t = Instant::now();
        let out = compute_tile(&ds, tile, model.as_ref())?;
        compute += t.elapsed();
        // As served: thinned to the leaf level (timed with the thinning).
        let t = Instant::now();
        let lod = LodTile::from_output(&out, &spec);
        served.0 += treeon_tiles::glb::encode(
            &LodTile::output(std::slice::from_ref(&lod), 0, Some(tile)),
            &ds.wkt,
        )?
        .len();
        served.1 += t.elapsed();
        served.2 += lod.trees.iter().map(|t| t.positions.len()).sum::<usize>();
        lods.insert(tile, lod);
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
         tileset.json built in {:.0} ms ({} bytes); tiles computed in {:.1} s (read, segment, {})\n",
        ds.tileset_zoom(),
        tiles.len(),
        points as f64 / trees.max(1) as f64,
        tileset_time.as_secs_f64() * 1e3,
        ts.to_string().len(),
        compute.as_secs_f64(),
        model.info().name,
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
    writeln!(
        r,
        "| glb (as served: the leaves thinned to {} m) | {} | {:.0} | {:.2} | {:.2} |",
        spec.spacing_m,
        served.0,
        served.0 as f64 / trees.max(1) as f64,
        served.0 as f64 / served.2.max(1) as f64,
        served.1.as_secs_f64() * 1e3 / tiles.len().max(1) as f64,
    )?;
    levels(&mut r, &ds, &spec, &lods)?;
    Ok(r)
}

/// The tileset's glb content per level: the leaves, and the tiles above them made of the
/// leaves' thinned trees.
fn levels(
    r: &mut String,
    ds: &Dataset,
    spec: &LodSpec,
    lods: &BTreeMap<TileId, LodTile>,
) -> anyhow::Result<()> {
    writeln!(
        r,
        "\n| zoom | point spacing (m) | tiles | trees | points per tree | glb bytes per tree | most per tree in a tile |"
    )?;
    writeln!(r, "|---|---|---|---|---|---|---|")?;
    for level in 0..=spec.levels {
        let mut groups: BTreeMap<TileId, Vec<LodTile>> = BTreeMap::new();
        for (&leaf, lod) in lods {
            let k = level;
            let parent = TileId {
                z: leaf.z - k,
                x: leaf.x >> k,
                y: leaf.y >> k,
            };
            groups.entry(parent).or_default().push(lod.clone());
        }
        let (mut trees, mut points, mut bytes, mut most) = (0usize, 0usize, 0usize, 0f64);
        for (&tile, parts) in &groups {
            let out = LodTile::output(parts, level, Some(tile));
            let glb = treeon_tiles::glb::encode(&out, &ds.wkt)?;
            trees += out.trees.len();
            points += out.point_count();
            bytes += glb.len();
            if !out.trees.is_empty() {
                most = most.max(glb.len() as f64 / out.trees.len() as f64);
            }
        }
        writeln!(
            r,
            "| {} | {} | {} | {trees} | {:.0} | {:.0} | {most:.0} |",
            spec.leaf_zoom - level,
            spec.spacing(level),
            groups.len(),
            points as f64 / trees.max(1) as f64,
            bytes as f64 / trees.max(1) as f64,
        )?;
    }
    Ok(())
}
