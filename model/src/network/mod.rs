//! The TreeON network (paper §3.2) in burn: a ResNet-18 orthophoto encoder and a PointNet
//! DSM encoder, each to an ℓ2-normalised latent, fused; Fourier-encoded query points; an
//! occupancy decoder of fully connected layers with LayerNorm, LeakyReLU, dropout and
//! residual connections, the fused latent injected into every layer; an occupancy head, a
//! colour head fed with the features and the Fourier input, and a refinement module adding
//! a delta to the coarse logits.
//!
//! The latent's contribution to each decoder layer is a per-tree projection broadcast over
//! the tree's query points, so it is computed once per tree, not once per point.

mod config;
mod flops;
mod init;
mod layers;
pub mod onnx;
mod weights;

pub use config::ModelConfig;
pub use flops::{FlopCount, matmul_gflops};
pub use init::GrowError;
pub use layers::{Encoded, LocalInputs, Network, NetworkOutput, fourier_encode, sample_taps};
pub use onnx::{OnnxError, export_onnx};
pub use weights::{LoadedWeights, WeightsError, load_weights, save_weights};
