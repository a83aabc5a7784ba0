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
    /// GDAL refused to write a raster.
    #[error("{path}: GDAL: {source}")]
    Gdal {
        path: PathBuf,
        source: gdal::errors::GdalError,
    },
    /// A JSON file could not be written or read.
    #[error("{path}: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
}
