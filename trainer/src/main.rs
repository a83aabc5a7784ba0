//! # treeon-train — treeon's offline tools
//!
//! Pipeline stage: offline, before any tile is served. Today it writes synthetic regions
//! (`treeon-train region`), the data the demo, the segmentation checks and the end-to-end
//! tests run on. Training and evaluation of the network join it here.
//!
//! Depends on: `treeon-synth` (the generator) and `treeon-model` (the network, once trained
//! here). Never on the server or HTTP.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use treeon_synth::{RegionSpec, generate_region};

#[derive(Parser)]
#[command(
    name = "treeon-train",
    version,
    about = "treeon's offline tools: synthetic data (training and evaluation to come)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Writes a synthetic landscape as GeoTIFF orthophoto, DSM and DTM with its ground-truth trees.
    Region {
        /// Side of the square region in metres.
        #[arg(long, default_value_t = 500.0)]
        size_m: f64,
        /// Number of trees to place.
        #[arg(long, default_value_t = 90)]
        trees: usize,
        #[arg(long, default_value_t = 2026)]
        seed: u64,
        /// EPSG code of a projected CRS.
        #[arg(long, default_value_t = 31287)]
        epsg: u32,
        /// Easting,northing of the south-west corner (default: the demo region's).
        #[arg(long, value_parser = parse_pair)]
        origin: Option<[f64; 2]>,
        /// Orthophoto resolution in metres.
        #[arg(long, default_value_t = 0.3)]
        ortho_res_m: f64,
        /// DSM/DTM resolution in metres.
        #[arg(long, default_value_t = 1.0)]
        dsm_res_m: f64,
        /// Output folder (created; must be new or empty).
        #[arg(long)]
        out: PathBuf,
    },
}

fn parse_pair(s: &str) -> Result<[f64; 2], String> {
    let (a, b) = s.split_once(',').ok_or("expected EASTING,NORTHING")?;
    let p = |v: &str| v.trim().parse::<f64>().map_err(|e| format!("{v}: {e}"));
    Ok([p(a)?, p(b)?])
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Region {
            size_m,
            trees,
            seed,
            epsg,
            origin,
            ortho_res_m,
            dsm_res_m,
            out,
        } => {
            let spec = RegionSpec {
                size_m,
                trees,
                seed,
                epsg,
                origin: origin.unwrap_or(RegionSpec::demo().origin),
                ortho_res_m,
                dsm_res_m,
            };
            let region = generate_region(&spec, &out)
                .with_context(|| format!("writing region to {}", out.display()))?;
            println!(
                "{} {} trees in {}",
                if region.generated { "wrote" } else { "reused" },
                region.trees.len(),
                region.dir.display()
            );
        }
    }
    Ok(())
}
