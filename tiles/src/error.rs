use std::path::PathBuf;
use thiserror::Error;

/// Errors of the geo stages. Raster errors name the file and the problem.
#[derive(Debug, Error)]
pub enum TilesError {
    /// A tile address that does not exist.
    #[error("invalid tile {z}/{x}/{y}: {reason}")]
    InvalidTile {
        z: u64,
        x: u64,
        y: u64,
        reason: String,
    },
    /// A raster that cannot be used, with the file and the problem.
    #[error("{role} raster {path}: {problem}")]
    Raster {
        role: &'static str,
        path: PathBuf,
        problem: String,
    },
    /// A tile whose read window would hold more cells than the dataset allows.
    #[error(
        "tile {tile} needs {cells} height cells, more than the limit of {limit}; ask for a deeper zoom"
    )]
    TileTooLarge {
        tile: String,
        cells: u64,
        limit: u64,
    },
    /// GDAL failed on a raster: the file, what was being done, and GDAL's error.
    #[error("{role} raster {path}: {what}")]
    Gdal {
        role: &'static str,
        path: PathBuf,
        what: String,
        #[source]
        source: Box<gdal::errors::GdalError>,
    },
    /// A dataset configuration that cannot work.
    #[error("dataset {dataset}: {problem}")]
    Config { dataset: String, problem: String },
    /// An area to seed or export that cannot be used (`origin`: `--bbox` or the file).
    #[error("area {origin}: {problem}")]
    Area { origin: String, problem: String },
    /// An area file that cannot be read or parsed: the file, what failed, and why.
    #[error("area {origin}: {what}")]
    AreaFile {
        origin: String,
        what: &'static str,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A transformation that gave no usable result.
    #[error("CRS transformation {from} -> {to}: {problem}")]
    Crs {
        from: String,
        to: String,
        problem: String,
    },
    /// PROJ (or GDAL, for a CRS definition) failed: the CRSs and its error.
    #[error("CRS transformation {from} -> {to}")]
    Proj {
        from: String,
        to: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A dataset lacks what was asked of it (e.g. the DTM heightmap of a DSM-only dataset).
    #[error("dataset {dataset} has no {what}")]
    Unavailable { dataset: String, what: String },
    /// The reconstruction stage failed.
    #[error(transparent)]
    Model(#[from] treeon_model::ModelError),
    /// The LAS/LAZ encoder failed.
    #[error("LAS encoding")]
    Las(#[source] Box<las::Error>),
    /// The GeoJSON encoder failed.
    #[error("GeoJSON encoding")]
    Json(#[source] serde_json::Error),
    /// Another encoder failed.
    #[error("encoding {0}")]
    Encode(String),
    /// The meshopt vertex codec failed (glb content).
    #[error("meshopt vertex encoding")]
    Meshopt(#[source] meshopt::Error),
    /// A stored level-of-detail tile ([`crate::lod::LodTile`]) could not be read.
    #[error("level-of-detail tile: {0}")]
    LodTile(String),
}

/// An error's message followed by its sources': `a: b: c` (errors keep the error they come
/// from as their source; a client and a log are told the whole chain).
pub fn chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        text.push_str(": ");
        text.push_str(&s.to_string());
        source = s.source();
    }
    text
}
