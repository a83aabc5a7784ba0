//! # treeon-tiles — the geo stages of the pipeline
//!
//! Pipeline stage: everything between a tile request and the reconstruction, and between the
//! reconstruction and the bytes: XYZ tile math and CRS transforms through PROJ ([`tile`],
//! [`crs`]), windowed raster reads through GDAL ([`raster`]), the validated dataset
//! ([`dataset`]), the canopy height model and individual-tree segmentation ([`segment`]),
//! the per-tile pipeline that cuts each tree's inputs out of the rasters and places the
//! reconstructed clouds back in the map ([`pipeline`]), and the encoders: LAS/LAZ ([`las`]),
//! 3D Tiles 1.1 glb content ([`glb`]) with its [`tileset`], and the GeoJSON tree inventory
//! ([`geojson`]); and the rasters themselves as web-mercator tiles for map clients
//! (orthophoto images, DSM/DTM heightmaps: [`warp`]).
//!
//! Depends on: `treeon-model` for the per-tree input/output types and the
//! [`treeon_model::Reconstructor`] trait; GDAL, PROJ, las, geojson. Knows nothing of HTTP.

pub mod area;
pub mod crs;
pub mod dataset;
mod error;
pub mod eval;
pub mod geojson;
pub mod glb;
pub mod implicit;
pub mod las;
pub mod lod;
pub mod pipeline;
mod pool;
pub mod raster;
pub mod segment;
pub mod tile;
pub mod tileset;
pub mod warp;

pub use area::Area;
pub use dataset::{Dataset, DatasetConfig, TreeSelection};
pub use error::{TilesError, chain as error_chain};
pub use pipeline::{
    StageTimings, TileOutput, TileTree, area_inputs, compute_tile, detect_trees, tile_trees,
};
pub use tile::{Bounds, TileId, Tiling};

/// GDAL set up for a server: its own messages (its `ERROR 1: …` and `Warning 1: …` lines
/// on stderr) go to the log, in the log's format, under target `gdal` — failures that
/// matter also come back as errors naming the file, so they are logged as warnings — and
/// its block cache is capped at [`GDAL_CACHE_MB`] unless `GDAL_CACHEMAX` says otherwise
/// (GDAL's default, 5 % of the RAM, let one huge raster's startup check hold 1.3 GB).
pub fn configure_gdal() {
    use gdal::errors::CplErrType;
    gdal::config::set_error_handler(|class, code, message| match class {
        CplErrType::None | CplErrType::Debug => tracing::debug!(target: "gdal", code, "{message}"),
        _ => tracing::warn!(target: "gdal", code, class = ?class, "{message}"),
    });
    if std::env::var_os("GDAL_CACHEMAX").is_none()
        && let Err(e) = gdal::config::set_config_option("GDAL_CACHEMAX", &GDAL_CACHE_MB.to_string())
    {
        tracing::warn!(error = %e, "GDAL_CACHEMAX not set");
    }
}

/// GDAL's block cache, MB (a tile reads a few MB of rasters).
pub const GDAL_CACHE_MB: u32 = 256;
