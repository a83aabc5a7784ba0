//! The `treeon-train` subcommands: their arguments beside their `run`, one module per
//! family.

pub mod eval;
pub mod fit;
pub mod network;
pub mod synth;
