//! # treeon-synth — synthetic landscapes
//!
//! Pipeline stage: the source of data nobody had to survey. A deterministic generator of
//! rural regions — terrain, fields, scattered isolated trees, tree rows and small groups with
//! touching crowns — rendered the way national mapping agencies publish them: an RGB
//! orthophoto (0.3 m) with cast shadows under a directional sun, a DSM and a DTM (Float32,
//! 1 m), all GeoTIFFs in a real projected CRS, with the ground-truth tree list beside them.
//! The demo region of `treeon serve` and the end-to-end tests use it.
//!
//! Depends on: GDAL (for writing GeoTIFFs); `treeon-model` for the types the network and
//! the generator share (the DSM volume sampler's `HeightPatch`, `UnitCube`).
//!
//! Same spec → same bytes: every random choice comes from a ChaCha8 stream seeded from the
//! spec, and rendering is plain sequential arithmetic.

pub mod dataset;
mod error;
pub mod growth;
mod noise;
mod region;
mod render;
pub mod sample;
pub mod sampling;
pub mod scene;
pub mod species;
mod trees;
pub mod views;

pub use error::SynthError;
pub use region::{GENERATOR_VERSION, GeneratedRegion, RegionSpec, TREES_FILE, generate_region};
pub use trees::{Layout, TreeTruth};
