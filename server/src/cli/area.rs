//! The area, zooms and seeder of `treeon seed` and `treeon export`, and their report.

use std::ops::RangeInclusive;
use std::sync::Arc;

use anyhow::Context;
use treeon_server::Config;
use treeon_server::seed::{ExportDir, ExportManifest, SeedReport, Seeder, parse_zooms};
use treeon_tiles::Area;

use super::setup::{configured_cache, load_model, open_datasets};

/// The area of `seed` and `export`.
#[derive(clap::Args)]
pub struct AreaArgs {
    /// The dataset [default: the first configured; the demo region when none is].
    #[arg(long)]
    pub dataset: Option<String>,
    /// A WGS84 box [default: the dataset's bounds].
    #[arg(
        long,
        value_name = "W,S,E,N",
        value_delimiter = ',',
        allow_hyphen_values = true,
        conflicts_with = "geojson"
    )]
    pub bbox: Option<Vec<f64>>,
    /// The Polygon and MultiPolygon geometries of a GeoJSON file (WGS84) instead of a box.
    #[arg(long, value_name = "FILE")]
    pub geojson: Option<std::path::PathBuf>,
    /// Zoom levels, `Z` or `MIN..MAX` [default: the dataset's tileset zoom].
    #[arg(long, value_name = "MIN..MAX")]
    pub zoom: Option<String>,
    /// Tiles computed at once (each uses the backend's own threads too).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
}

/// The dataset, area and zooms of `seed` / `export`, and the seeder over them.
pub async fn prepare(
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
        leaves: None,
    });
    Ok((seeder, shape, zooms))
}

/// Prints the run's totals: a line for people on stderr, JSON on stdout for scripts.
pub fn print_report(what: &str, dataset: &str, r: &SeedReport) -> anyhow::Result<()> {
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
