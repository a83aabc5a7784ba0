//! # treeon-server — the HTTP tile service behind the `treeon` command line
//!
//! Pipeline stage: the front door. Parses requests, applies configuration, runs each tile
//! through `treeon-tiles` (rasters → trees → clouds → bytes) with a `treeon-model`
//! reconstructor, and reports health, readiness and metrics.
//!
//! - [`tile`]: a tree tile apart from HTTP (format, options, cache key, compute, encode),
//!   what the routes, the fast path, seeding and export all run;
//! - [`state`]: what every request shares; [`routes`]: the router and one module per route
//!   family; `fast`: cached tiles answered in front of the router; `http`, `hot`, `load`,
//!   `metrics`, `request_id`: the behaviours the routes share;
//! - [`seed`]: bulk seeding and static export; [`listen`]: the accept loop; [`options`]:
//!   the configuration; [`demo`]: the embedded demo region.
//!
//! The binary (`src/main.rs`, `src/cli/`) holds the subcommands, benchmarks and
//! evaluations.
//!
//! Depends on: `treeon-tiles`, `treeon-model`, `treeon-cache` (the tile cache), and
//! `treeon-synth` for the embedded demo region. Nothing depends on it.

pub mod demo;
mod error;
mod fast;
mod hot;
mod http;
pub mod listen;
mod load;
mod metrics;
mod openapi;
pub mod options;
mod request_id;
pub mod routes;
pub mod seed;
pub mod state;
pub mod tile;

pub use error::{ApiError, ErrorCode};
pub use fast::Front;
pub use options::{CacheLocation, Config, HttpConfig, LoadConfig, LogFormat, ServeOptions};
pub use routes::router;
pub use state::{AppState, SharedState};
