//! The `treeon` binary: `treeon serve` runs the tile service; the other subcommands seed,
//! export, purge, evaluate and benchmark. Each lives in [`cli`], its arguments beside its
//! `run`; this is the dispatch.

mod cli;

use clap::{Parser, Subcommand};

/// mimalloc, not glibc's malloc: the network's activations are allocated and freed on
/// every forward pass, and glibc maps and unmaps large blocks each time (docs/benchmarks.md;
/// `treeon-train` stays on glibc, which trains faster).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;
use treeon_server::ServeOptions;

#[derive(Parser)]
#[command(
    name = "treeon",
    version,
    about = "3D trees from orthophotos and surface models, served as map tiles"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serves tiles over HTTP (the demo region when no dataset is configured).
    Serve(ServeOptions),
    /// Measures tree detection on synthetic regions and real data, and its speed.
    SegmentationEval(cli::eval::segmentation::SegmentationArgs),
    /// Reconstructs every tree of an orthophoto + CHM and checks each against its own
    /// inputs (top-view IoU, points above the surface, colour); a contact sheet to look at.
    QualityEval(cli::eval::quality::QualityArgs),
    /// Removes tile cache entries: all, a dataset's, or those overlapping a bbox in a zoom
    /// range; on the configured cache, or through a running server (--server).
    Purge(cli::purge::PurgeArgs),
    /// Computes every tile of an area into the cache (resumable; `--shard i/n` or
    /// `--queue postgres://…` for many machines).
    Seed(cli::seed::SeedArgs),
    /// Writes an area's tiles as a static folder (`tileset.json`, `trees/{z}/{x}/{y}.glb`,
    /// `.laz`, …) for any web server or CDN, through the cache when there is one.
    Export(cli::export::ExportArgs),
    /// Benchmarks (speed and memory targets are checked by these, not by tests).
    #[command(subcommand)]
    Bench(cli::bench::Bench),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Serve(options) => cli::serve::run(options),
        Command::SegmentationEval(args) => cli::eval::segmentation::run(args),
        Command::QualityEval(args) => cli::eval::quality::run(&args),
        Command::Purge(args) => cli::purge::run(args),
        Command::Seed(args) => cli::seed::run(args),
        Command::Export(args) => cli::export::run(args),
        Command::Bench(bench) => cli::bench::run(bench),
    }
}
