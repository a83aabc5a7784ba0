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
//!   height model, a trunk below), served when no weights are given (`treeon serve` without
//!   `--model`) and in tests. It says so in its [`ModelInfo`].

mod engine;
mod error;
pub mod fixtures;
mod input;
pub mod local;
pub mod network;
mod output;
pub mod quality;
mod standin;
mod unit;

pub use engine::{
    BackendChoice, DsmEnvelope, HeightEnvelope, InferenceParams, InferenceSettings,
    InferenceTimings, NetworkReconstructor, PreparedTree, SETTINGS_FILE, SettingsError,
    choose_device, hull_volume, image_data, image_from_data, local_inputs,
};
pub use error::ModelError;
pub use input::{HeightPatch, TreeInput};
pub use output::TreeCloud;
pub use standin::GeometricStandIn;
pub use unit::UnitCube;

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
    /// `name/version`: what the cache keys, tilesets and exports name the model by.
    pub fn key(&self) -> String {
        format!("{}/{}", self.name, self.version)
    }

    /// The value of the `X-Treeon-Model` header: `name/version; backend` plus a warning for stand-ins.
    pub fn header_value(&self) -> String {
        let mut s = format!("{}; backend={}", self.key(), self.backend);
        if !self.is_network {
            s.push_str("; stand-in (not the trained network)");
        }
        s
    }
}

/// How per-tree inputs are cut out of the rasters: the network was trained on inputs made
/// this way, so the tile pipeline must make them the same way.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct InputSpec {
    /// Side of the square orthophoto crop, pixels.
    pub image_px: u32,
    /// The crop's side is this many times the crown's largest horizontal extent (diameter),
    /// as the reference implementation does (4.75).
    pub footprint_factor: f32,
    /// Smallest crop side, metres (small crowns still get some context).
    pub min_footprint_m: f32,
}

impl Default for InputSpec {
    fn default() -> Self {
        Self {
            image_px: 224,
            footprint_factor: 4.75,
            min_footprint_m: 10.0,
        }
    }
}

impl InputSpec {
    /// Half the side of the orthophoto crop for a crown of radius `r` metres.
    pub fn half_extent_m(&self, crown_radius_m: f32) -> f32 {
        (self.footprint_factor * 2.0 * crown_radius_m).max(self.min_footprint_m) * 0.5
    }
}

/// The reconstruction stage: the trained network and any stand-in implement this.
pub trait Reconstructor: Send + Sync {
    /// Identity and version of the model.
    fn info(&self) -> &ModelInfo;

    /// How the tile pipeline must cut this model's inputs.
    fn input_spec(&self) -> InputSpec {
        InputSpec::default()
    }

    /// Reconstructs every tree of one batch (one tile). The output has one cloud per input,
    /// in the same order, in the same local frame as the input.
    fn reconstruct(&self, batch: &[TreeInput]) -> Result<Vec<TreeCloud>, ModelError>;

    /// [`Reconstructor::reconstruct`], also saying how much of its time went to the
    /// post-processing (densification, trunk, colours) rather than the model itself.
    /// Models without a separate post-processing step report zero.
    fn reconstruct_split(
        &self,
        batch: &[TreeInput],
    ) -> Result<(Vec<TreeCloud>, std::time::Duration), ModelError> {
        Ok((self.reconstruct(batch)?, std::time::Duration::ZERO))
    }
}
