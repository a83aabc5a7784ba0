//! # treeon-model — the reconstruction stage
//!
//! Pipeline stage: one tree's inputs (an orthophoto crop and its canopy-height patch, both in
//! a local metric frame centred on the tree's apex) in, a coloured 3D point cloud with normals
//! out. Trees are handed over in batches, one batch per map tile, so an implementation can
//! share work across the trees of a tile.
//!
//! Depends on: no other treeon crate. It knows nothing of HTTP, GDAL, CRSs or tiles: the
//! `tiles` crate cuts the inputs out of the rasters and places the outputs back in the map.
//!
//! Implementations of [`Reconstructor`]:
//! - [`GeometricStandIn`]: a plain geometric stand-in (crown points lifted from the canopy
//!   height model, a trunk below) that serves until the trained TreeON network lands. It says
//!   so in its [`ModelInfo`].

mod error;
mod input;
mod output;
mod standin;

pub use error::ModelError;
pub use input::{HeightPatch, TreeInput};
pub use output::TreeCloud;
pub use standin::GeometricStandIn;

use serde::Serialize;

/// What a reconstructor is, for headers, `/readyz`, `/metrics` and cache keys.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ModelInfo {
    /// Short name, e.g. `standin-geometric`.
    pub name: String,
    /// Version string that changes whenever the outputs can change: part of every cache key.
    pub version: String,
    /// `true` for the trained TreeON network, `false` for a stand-in.
    pub is_network: bool,
    /// Where it runs: `cpu`, `wgpu (<adapter>)`, …
    pub backend: String,
}

impl ModelInfo {
    /// The value of the `X-Treeon-Model` header: `name/version; backend` plus a warning for stand-ins.
    pub fn header_value(&self) -> String {
        let mut s = format!("{}/{}; backend={}", self.name, self.version, self.backend);
        if !self.is_network {
            s.push_str("; stand-in (not the trained network)");
        }
        s
    }
}

/// The reconstruction stage: the trained network and any stand-in implement this.
pub trait Reconstructor: Send + Sync {
    /// Identity and version of the model.
    fn info(&self) -> &ModelInfo;

    /// Reconstructs every tree of one batch (one tile). The output has one cloud per input,
    /// in the same order, in the same local frame as the input.
    fn reconstruct(&self, batch: &[TreeInput]) -> Result<Vec<TreeCloud>, ModelError>;
}
