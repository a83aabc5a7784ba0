//! `treeon-train synth`, `contact-sheet` and `region`: the synthetic training set, its
//! contact sheet and synthetic landscapes.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::ValueEnum;
use indicatif::{ProgressBar, ProgressStyle};
use treeon_synth::dataset::{contact_sheet, generate_dataset};
use treeon_synth::sample::{Footprint, SampleSpec};
use treeon_synth::{RegionSpec, generate_region};

#[derive(Clone, Copy, ValueEnum)]
enum FootprintKind {
    /// FACTOR × the crown diameter (at least 10 m), as the reference implementation.
    Scaled,
    /// A fixed square of SIDE metres.
    Fixed,
}

/// Options shared by `synth` and `contact-sheet`.
#[derive(clap::Args)]
pub struct SampleArgs {
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Ground-truth points per tree.
    #[arg(long, default_value_t = 6000)]
    points: usize,
    /// DSM points per tree.
    #[arg(long, default_value_t = 6000)]
    dsm_points: usize,
    /// Orthophotos (sun directions) per tree.
    #[arg(long, default_value_t = 10)]
    suns: usize,
    #[arg(long, default_value_t = 0.3)]
    ortho_res_m: f64,
    #[arg(long, default_value_t = 1.0)]
    dsm_res_m: f64,
    #[arg(long, value_enum, default_value_t = FootprintKind::Scaled)]
    footprint: FootprintKind,
    /// Crown diameters per footprint side (scaled footprints).
    #[arg(long, default_value_t = 4.75)]
    footprint_factor: f64,
    /// Side of a fixed footprint, metres.
    #[arg(long, default_value_t = 30.0)]
    footprint_side_m: f64,
}

impl SampleArgs {
    pub fn spec(&self) -> SampleSpec {
        SampleSpec {
            seed: self.seed,
            points: self.points,
            dsm_points: self.dsm_points,
            suns: self.suns,
            ortho_res_m: self.ortho_res_m,
            dsm_res_m: self.dsm_res_m,
            footprint: match self.footprint {
                FootprintKind::Scaled => Footprint::Scaled {
                    factor: self.footprint_factor,
                    min_m: 10.0,
                },
                FootprintKind::Fixed => Footprint::Fixed {
                    side_m: self.footprint_side_m,
                },
            },
            ..SampleSpec::default()
        }
    }
}

#[derive(clap::Args)]
pub struct SynthArgs {
    /// Number of trees.
    #[arg(long)]
    pub trees: usize,
    #[command(flatten)]
    pub sample: SampleArgs,
    /// Output folder (new, or a dataset made with the same settings to resume/extend).
    #[arg(long)]
    pub out: PathBuf,
}

/// `treeon-train synth`: writes (or completes) the dataset and reports its speed and size.
pub fn synth(args: SynthArgs) -> anyhow::Result<()> {
    let SynthArgs { trees, sample, out } = args;
    let spec = sample.spec();
    let bar = ProgressBar::new(trees as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} trees {per_sec} eta {eta}",
        )
        .expect("static template"),
    );
    let start = Instant::now();
    let run = generate_dataset(&spec, trees, &out, &|| bar.inc(1))
        .with_context(|| format!("writing the dataset to {}", out.display()))?;
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    let bytes = dir_size(&out.join("samples"));
    println!(
        "{} samples made, {} already there, in {secs:.1} s ({:.1} made/s); {:.0} KiB per sample; {}",
        run.made,
        run.skipped,
        run.made as f64 / secs.max(1e-9),
        bytes as f64 / trees as f64 / 1024.0,
        out.display()
    );
    Ok(())
}

#[derive(clap::Args)]
pub struct ContactSheetArgs {
    #[command(flatten)]
    pub sample: SampleArgs,
    #[arg(long)]
    pub out: PathBuf,
}

pub fn contact_sheet_png(args: ContactSheetArgs) -> anyhow::Result<()> {
    let ContactSheetArgs { sample, out } = args;
    contact_sheet(&sample.spec(), &out).with_context(|| format!("writing {}", out.display()))?;
    println!("wrote {}", out.display());
    Ok(())
}

#[derive(clap::Args)]
pub struct RegionArgs {
    /// Side of the square region in metres.
    #[arg(long, default_value_t = 500.0)]
    pub size_m: f64,
    /// Number of trees to place.
    #[arg(long, default_value_t = 90)]
    pub trees: usize,
    #[arg(long, default_value_t = 2026)]
    pub seed: u64,
    /// EPSG code of a projected CRS.
    #[arg(long, default_value_t = 31287)]
    pub epsg: u32,
    /// Easting,northing of the south-west corner (default: the demo region's).
    #[arg(long, value_parser = parse_pair)]
    pub origin: Option<[f64; 2]>,
    /// Orthophoto resolution in metres.
    #[arg(long, default_value_t = 0.3)]
    pub ortho_res_m: f64,
    /// DSM/DTM resolution in metres.
    #[arg(long, default_value_t = 1.0)]
    pub dsm_res_m: f64,
    /// Output folder (created; must be new or empty).
    #[arg(long)]
    pub out: PathBuf,
}

pub fn region(args: RegionArgs) -> anyhow::Result<()> {
    let RegionArgs {
        size_m,
        trees,
        seed,
        epsg,
        origin,
        ortho_res_m,
        dsm_res_m,
        out,
    } = args;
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
    Ok(())
}

/// Bytes under `dir`, recursively.
fn dir_size(dir: &std::path::Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|e| match e.metadata() {
            Ok(m) if m.is_dir() => dir_size(&e.path()),
            Ok(m) => m.len(),
            Err(_) => 0,
        })
        .sum()
}

fn parse_pair(s: &str) -> Result<[f64; 2], String> {
    let (a, b) = s.split_once(',').ok_or("expected EASTING,NORTHING")?;
    let p = |v: &str| v.trim().parse::<f64>().map_err(|e| format!("{v}: {e}"));
    Ok([p(a)?, p(b)?])
}

#[derive(clap::Args)]
pub struct TwinsArgs {
    /// The dataset (from `treeon-train synth`, this generator version).
    #[arg(long)]
    pub data: PathBuf,
    /// Output folder: one `<sample>.las` per test tree, what `eval --clouds` reads.
    #[arg(long)]
    pub out: PathBuf,
    /// The dataset's last this many trees (`eval`'s test trees).
    #[arg(long, default_value_t = 500)]
    pub test_trees: usize,
    /// Which twin (another stream for the branches per number, from 1).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub twin: u64,
}

/// `treeon-train twins`: the ground truth of a twin of every test tree — the same species,
/// size, crown base, tints and leaf-cluster size, other branches and foliage.
pub fn twins(args: TwinsArgs) -> anyhow::Result<()> {
    use rayon::prelude::*;
    use treeon_synth::dataset::DatasetManifest;
    use treeon_synth::sample::{twin_truth, write_truth_las};
    let path = args.data.join("manifest.json");
    let manifest = DatasetManifest::read(&args.data)
        .with_context(|| format!("{}: no readable manifest", path.display()))??;
    anyhow::ensure!(
        manifest.generator_version == treeon_synth::GENERATOR_VERSION,
        "{}: generator version {}, this binary makes version {}: its twins would be of other trees",
        path.display(),
        manifest.generator_version,
        treeon_synth::GENERATOR_VERSION
    );
    let n = manifest.trees;
    let first = n.saturating_sub(args.test_trees);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    (first..n).into_par_iter().try_for_each(|i| {
        let file = args.out.join(format!("{i:05}.las"));
        write_truth_las(&file, &twin_truth(&manifest.spec, i, args.twin))
            .with_context(|| format!("writing {}", file.display()))
    })?;
    println!(
        "{} twins (twin {}) in {}",
        n - first,
        args.twin,
        args.out.display()
    );
    Ok(())
}
