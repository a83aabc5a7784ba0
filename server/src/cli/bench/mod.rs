//! `treeon bench`: speed and memory measurements (targets are checked by these, not by
//! tests), each printing a Markdown report.

pub mod cold;
pub mod formats;
pub mod model;

use clap::Subcommand;
use treeon_server::LogFormat;

use super::setup::init_logging;

#[derive(Subcommand)]
pub enum Bench {
    /// The network's latency per tree (with post-processing), trees/s, FLOPs, the fraction
    /// of the measured matmul rate and peak memory, per configuration, backend and batch.
    Model(model::BenchModelArgs),
    /// Bytes per tree and per point, and encoding time, of every tile format over the demo
    /// region's tileset content tiles.
    Formats(formats::BenchFormatsArgs),
    /// Every content tile of the demo region computed cold (no cache), the time split per
    /// stage (read, segment, prepare, infer, densify, encode) and the share outside inference.
    Cold(cold::BenchColdArgs),
}

pub fn run(bench: Bench) -> anyhow::Result<()> {
    init_logging(LogFormat::Text);
    let report = match bench {
        Bench::Model(args) => model::run(&args)?,
        Bench::Formats(args) => formats::run(&args)?,
        Bench::Cold(args) => cold::run(&args)?,
    };
    print!("{report}");
    Ok(())
}
