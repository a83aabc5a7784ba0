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
    /// A dataset configuration that cannot work.
    #[error("dataset {dataset}: {problem}")]
    Config { dataset: String, problem: String },
    /// An area to seed or export that cannot be used (`origin`: `--bbox` or the file).
    #[error("area {origin}: {problem}")]
    Area { origin: String, problem: String },
    /// PROJ could not build or run a transformation.
    #[error("CRS transformation {from} -> {to}: {problem}")]
    Crs {
        from: String,
        to: String,
        problem: String,
    },
    /// A dataset lacks what was asked of it (e.g. the DTM heightmap of a DSM-only dataset).
    #[error("dataset {dataset} has no {what}")]
    Unavailable { dataset: String, what: String },
    /// The reconstruction stage failed.
    #[error(transparent)]
    Model(#[from] treeon_model::ModelError),
    /// The LAS/LAZ encoder failed.
    #[error("LAS encoding: {0}")]
    Las(String),
    /// Another encoder failed.
    #[error("encoding {0}")]
    Encode(String),
}
