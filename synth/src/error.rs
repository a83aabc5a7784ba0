use std::path::PathBuf;
use thiserror::Error;

/// Errors of the synthetic-data generator.
#[derive(Debug, Error)]
pub enum SynthError {
    /// A spec that cannot be generated.
    #[error("invalid region spec: {0}")]
    InvalidSpec(String),
    /// A file or folder could not be written or read.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// GDAL refused to write or read a raster.
    #[error("{path}: GDAL: {source}")]
    Gdal {
        path: PathBuf,
        source: gdal::errors::GdalError,
    },
    /// A raster that GDAL reads but that is not what the sample says it is.
    #[error("{path}: {problem}")]
    BadRaster { path: PathBuf, problem: String },
    /// A JSON file could not be written or read.
    #[error("{path}: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
}
