//! The `treeon` subcommands, one module each, with what they share in [`setup`] (logging,
//! the runtime, datasets, model and cache as `treeon serve` opens them) and [`area`]
//! (the area, zooms and seeder of `seed` and `export`).

mod area;
pub mod bench;
pub mod eval;
pub mod export;
pub mod purge;
pub mod seed;
pub mod serve;
mod setup;
