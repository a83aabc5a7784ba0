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
pub mod las;
pub mod pipeline;
pub mod raster;
pub mod segment;
pub mod tile;
pub mod tileset;
pub mod warp;

pub use area::Area;
pub use dataset::{Dataset, DatasetConfig, TreeSelection};
pub use error::TilesError;
pub use pipeline::{
    StageTimings, TileOutput, TileTree, area_inputs, compute_tile, detect_trees, tile_trees,
};
pub use tile::{Bounds, TileId};
