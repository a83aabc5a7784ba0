use thiserror::Error;

/// Errors of the reconstruction stage.
#[derive(Debug, Error)]
pub enum ModelError {
    /// An input that the model cannot use (wrong sizes, non-finite values, …).
    #[error("tree {tree}: invalid model input: {reason}")]
    InvalidInput { tree: u64, reason: String },
    /// The compute backend could not be set up.
    #[error("backend: {0}")]
    Backend(String),
}
