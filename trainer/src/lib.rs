//! # treeon-trainer — training and evaluating the TreeON network
//!
//! Pipeline stage: offline. Reads the synthetic dataset that `treeon-train synth` writes,
//! trains the network of `treeon-model` on it ([`fit`]) with the paper's losses
//! ([`losses`]), and writes weights that `treeon serve --model` loads.
//!
//! Depends on: `treeon-model` (the network) and `treeon-synth` (the generator, for the
//! `synth` and `region` commands). Never on the server or HTTP.

pub mod augment;
pub mod data;
pub mod eval;
pub mod fit;
pub mod losses;
pub mod lpips;
pub mod metrics;
pub mod plot;
