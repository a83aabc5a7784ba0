//! `treeon export`: an area's tiles as a static folder for any web server or CDN.

use std::collections::{BTreeMap, HashSet};
use std::sync::Arc;

use treeon_server::seed::{self, Feed, parse_formats};
use treeon_server::tile::{TileFormat, tileset_version};
use treeon_server::{Config, ServeOptions};
use treeon_tiles::{TileId, tileset};

use super::area::{AreaArgs, prepare, print_report};
use super::setup::{init_logging, runtime};

#[derive(clap::Args)]
pub struct ExportArgs {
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

pub fn run(args: ExportArgs) -> anyhow::Result<()> {
    let config = args.serve.clone().resolve()?;
    init_logging(config.log_format);
    runtime()?.block_on(export(args, config))
}

/// `treeon export`.
async fn export(args: ExportArgs, config: Config) -> anyhow::Result<()> {
    let formats = parse_formats(&args.formats).map_err(anyhow::Error::msg)?;
    let (mut seeder, area, zooms) = prepare(&args.area, &config, Some(&args.out)).await?;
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
        let content = tileset::content_tiles(&ts);
        // The tiles above the leaves hold the trees of the tileset's leaves only (their
        // regions are those leaves').
        let leaves: HashSet<TileId> = content
            .iter()
            .copied()
            .filter(|t| t.z == ds.tileset_zoom())
            .collect();
        Arc::get_mut(&mut seeder)
            .expect("the seeder is not shared yet")
            .leaves = Some(Arc::new(move |t| leaves.contains(&t)));
        for t in content {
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
