//! # treeon-server — the HTTP tile service and the `treeon` command line
//!
//! Pipeline stage: the front door. Parses requests, applies configuration, runs each tile
//! through `treeon-tiles` (rasters → trees → clouds → bytes) with a `treeon-model`
//! reconstructor, and reports health, readiness and metrics.
//!
//! Depends on: `treeon-tiles`, `treeon-model`, `treeon-cache` (the tile cache), and `treeon-synth` for the embedded demo
//! region. Nothing depends on it.

pub mod admin;
pub mod app;
pub mod bench;
pub mod bench_cold;
pub mod bench_formats;
pub mod demo;
pub mod error;
pub mod evaluate;
pub mod fast;
pub mod hot;
pub mod http;
pub mod listen;
pub mod load;
pub mod metrics;
pub mod openapi;
pub mod options;
pub mod quality_eval;
pub mod seed;
pub mod viewer;

pub use app::{AppState, SharedState, router};
pub use options::{CacheLocation, Config, HttpConfig, LoadConfig, LogFormat, ServeOptions};
