//! # treeon-train — treeon's offline tools
//!
//! Pipeline stage: offline, before any tile is served. It writes the synthetic training set
//! (`treeon-train synth`, `contact-sheet`) and synthetic regions (`treeon-train region`),
//! the data the demo, the segmentation checks and the end-to-end tests run on; it trains the
//! network, evaluates it (and the baselines), runs the ablations and exports ONNX.
//!
//! Depends on: `treeon-synth` (the generator) and `treeon-model` (the network, once trained
//! here). Never on the server or HTTP.

use std::path::PathBuf;

use anyhow::Context;
use std::time::Instant;

use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use treeon_synth::dataset::{contact_sheet, generate_dataset};
use treeon_synth::sample::{Footprint, SampleSpec};
use treeon_synth::{RegionSpec, generate_region};

#[derive(Parser)]
#[command(
    name = "treeon-train",
    version,
    about = "treeon's offline tools: synthetic data, training, evaluation, ONNX export"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum Preset {
    /// The paper's network.
    Paper,
    /// The authors' code (8 Fourier bands, 2500 DSM points).
    Reference,
    /// Small enough to train on a 2-core CPU.
    Small,
    /// `small` with local conditioning (height- and pixel-aligned features per query).
    Local,
    /// `local` without the pixel-aligned features (ablation).
    LocalHeight,
    /// `local` without the height-aligned features (ablation).
    LocalPixel,
    /// `local` without either: the global latent only, on `local`'s 96 px crops (ablation).
    LocalGlobal,
    /// The smallest network: smoke tests only.
    Tiny,
    /// `tiny` with local conditioning: smoke tests of the local path.
    TinyLocal,
}

#[derive(Clone, Copy, ValueEnum)]
enum FootprintKind {
    /// FACTOR × the crown diameter (at least 10 m), as the reference implementation.
    Scaled,
    /// A fixed square of SIDE metres.
    Fixed,
}

/// Options shared by `synth` and `contact-sheet`.
#[derive(clap::Args)]
struct SampleArgs {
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
    fn spec(&self) -> SampleSpec {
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

#[derive(Subcommand)]
enum Command {
    /// Writes a synthetic training set: per tree a ground-truth cloud, orthophotos under ten
    /// suns with shadow masks, the DSM, DSM points and silhouettes. Resumable.
    Synth {
        /// Number of trees.
        #[arg(long)]
        trees: usize,
        #[command(flatten)]
        sample: SampleArgs,
        /// Output folder (new, or a dataset made with the same settings to resume/extend).
        #[arg(long)]
        out: PathBuf,
    },
    /// Trains the network on a synthetic dataset (checkpoints every epoch; --resume
    /// continues). The best weights by validation loss go to OUT/best.
    Fit(FitArgs),
    /// The ablation study (paper Table 1): DSM only / orthophoto only / both × BCE /
    /// +shadow / +silhouettes / all, each trained with the fit options into OUT/<run>
    /// (--resume continues every run) and evaluated on the test trees; writes
    /// OUT/ablations.md. --inputs and --without are set per run.
    Ablations {
        #[command(flatten)]
        fit: FitArgs,
        /// Evaluate on only the first N test trees.
        #[arg(long)]
        eval_limit: Option<usize>,
    },
    /// Draws the training curves of a fit log (log.csv) as a PNG (fit does it every epoch).
    Plot {
        #[arg(long)]
        log: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Evaluates trained weights, or a baseline, on the dataset's held-out test trees: CD,
    /// NCD, F1 (unit cube and metres), COV and ΔE00; a per-tree CSV and a summary row.
    Eval {
        #[arg(long)]
        data: PathBuf,
        /// Weights to evaluate (a folder with config.json + model.safetensors).
        #[arg(long, required_unless_present_any = ["baseline", "clouds"])]
        weights: Option<PathBuf>,
        /// Clouds made elsewhere instead: DIR/<sample index>.las per test tree, in the
        /// tree's metres like gt.las (what --save-clouds writes).
        #[arg(long, value_name = "DIR")]
        clouds: Option<PathBuf>,
        /// A baseline instead: 2.5d (the DSM surface) or ellipsoid (crown + trunk).
        #[arg(long)]
        baseline: Option<String>,
        #[arg(long, default_value_t = 500)]
        test_trees: usize,
        /// Evaluate only the first N test trees.
        #[arg(long)]
        limit: Option<usize>,
        /// F1 threshold in the ground truth's unit cube.
        #[arg(long, default_value_t = 0.02)]
        eps_unit: f64,
        /// F1 threshold in metres.
        #[arg(long, default_value_t = 0.25)]
        eps_m: f64,
        /// Per-tree CSV.
        #[arg(long)]
        csv: Option<PathBuf>,
        /// The network's queries per tree: the first pass's grid, then each refinement's
        /// (COARSE[,FINE...]) [default: the engine's].
        #[arg(long, value_delimiter = ',')]
        queries: Option<Vec<usize>>,
        /// Top-K: K = clamp(PER_VOLUME × DSM hull volume in unit-cube units, MIN, MAX)
        /// [default: the engine's].
        #[arg(long, value_delimiter = ',')]
        top_k: Option<Vec<f64>>,
        /// Spread the top-K over CELLS³ cells of the unit cube, among the queries at least
        /// MIN_P probable (CELLS,MIN_P; 0: the plain top-K, the paper's) [default: the
        /// engine's].
        #[arg(long, value_delimiter = ',')]
        spread: Option<Vec<f32>>,
        /// Points per cloud in COV's Chamfer matrix (0: all). Fewer are faster but noisier.
        #[arg(long, default_value_t = 2048)]
        cov_points: usize,
        /// Keep only queries under the DSM's upper envelope, at most this far above it
        /// (unit-cube units) [default: off, the paper's plain top-K].
        #[arg(long)]
        dsm_envelope: Option<f32>,
        /// Also print what limits COV: how often a prediction's nearest ground truth is its
        /// own tree, and the medians of its own CD, of a tree's nearest other tree, and of
        /// the sampling noise at --cov-points.
        #[arg(long)]
        diagnose: bool,
        /// The DSM's observed crown surface added to the network's cloud, this many points
        /// per network point [default: the engine's, as served]; 0: the network's points
        /// only (the paper's method).
        #[arg(long)]
        fuse_surface: Option<f32>,
        /// With the observed surface: keep only its points within this many metres of a
        /// network point [default: the engine's].
        #[arg(long, value_name = "METRES")]
        surface_gap: Option<f32>,
        /// Write each evaluated cloud (the tree's metres, trunk foot at the origin, with
        /// colours) to DIR/<sample index>.las, beside the dataset's gt.las.
        #[arg(long, value_name = "DIR")]
        save_clouds: Option<PathBuf>,
        /// Keep the network's points under the measured surface and within a cell of the
        /// crown (true/false) [default: the engine's, true].
        #[arg(long)]
        envelope: Option<bool>,
        /// The observed surface on the interpolated crown surface (true) or flat at each
        /// cell's height (false) [default: the engine's, true].
        #[arg(long)]
        surface_interpolated: Option<bool>,
        /// Match the cloud's top-view colour to the orthophoto's crown (true/false)
        /// [default: the engine's, true].
        #[arg(long)]
        colour_match: Option<bool>,
        /// Apply the envelope to the top-K points instead of the queries (true/false)
        /// [default: the engine's, true].
        #[arg(long)]
        envelope_after_top_k: Option<bool>,
    },
    /// Writes the network in WEIGHTS (config.json + model.safetensors) as an ONNX file
    /// (opset 17; inputs image, dsm, queries; outputs coarse, logits, colours).
    ExportOnnx {
        #[arg(long)]
        weights: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Writes a freshly initialised network (the training run's starting point; also what the
    /// serving tests load).
    InitModel {
        #[arg(long, value_enum, default_value_t = Preset::Small)]
        preset: Preset,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Renders one tree per species (orthophoto, DSM, side view) into one PNG.
    ContactSheet {
        #[command(flatten)]
        sample: SampleArgs,
        #[arg(long)]
        out: PathBuf,
    },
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
    /// Prints the LPIPS distance (AlexNet, v0.1) between two images of one size, from a
    /// weights file written by trainer/scripts/lpips_weights.py. RGB images go in as they
    /// are, grey ones replicated to three channels.
    Lpips {
        /// The LPIPS weights (safetensors).
        #[arg(long, value_name = "FILE")]
        weights: PathBuf,
        a: PathBuf,
        b: PathBuf,
    },
}

fn preset_config(preset: Preset) -> treeon_model::network::ModelConfig {
    use treeon_model::network::ModelConfig;
    match preset {
        Preset::Paper => ModelConfig::paper(),
        Preset::Reference => ModelConfig::reference(),
        Preset::Small => ModelConfig::small(),
        Preset::Local => ModelConfig::local(),
        Preset::LocalHeight => ModelConfig::local_height(),
        Preset::LocalPixel => ModelConfig {
            height_features: false,
            ..ModelConfig::local()
        },
        Preset::LocalGlobal => ModelConfig {
            height_features: false,
            pixel_features: false,
            ..ModelConfig::local()
        },
        Preset::Tiny => ModelConfig::tiny(),
        Preset::TinyLocal => ModelConfig {
            height_features: true,
            pixel_features: true,
            ..ModelConfig::tiny()
        },
    }
}

/// `treeon-train fit` options (defaults: the paper's, at the `small` network's size).
#[derive(clap::Args)]
struct FitArgs {
    /// The dataset (from `treeon-train synth`).
    #[arg(long)]
    data: PathBuf,
    /// The run's folder: log.csv, checkpoint/, best/.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, value_enum, default_value_t = Preset::Small)]
    preset: Preset,
    #[arg(long, default_value_t = 700)]
    epochs: usize,
    #[arg(long, default_value_t = 16)]
    batch: usize,
    #[arg(long, default_value_t = 1e-2)]
    lr: f64,
    /// Epochs without a validation improvement before the learning rate is halved.
    #[arg(long, default_value_t = 20)]
    patience: usize,
    /// Adam's weight decay.
    #[arg(long, default_value_t = 1e-3)]
    weight_decay: f64,
    /// Start from these weights (e.g. an earlier run's best/) with a fresh optimiser.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Query points per tree and step.
    #[arg(long, default_value_t = 4096)]
    queries: usize,
    /// Points splatted per tree in the silhouette and shadow losses.
    #[arg(long, default_value_t = 1024)]
    splat_points: usize,
    /// Side of the silhouette and shadow images, pixels (the authors' code: 90).
    #[arg(long, default_value_t = 90)]
    image_size: usize,
    /// Occupancy threshold τ (DSM unit-cube units).
    #[arg(long, default_value_t = 0.026)]
    tau: f64,
    /// Test trees at the end of the dataset (never trained on).
    #[arg(long, default_value_t = 500)]
    test_trees: usize,
    /// Use only the first N training trees.
    #[arg(long)]
    train_limit: Option<usize>,
    /// Validation trees per epoch.
    #[arg(long, default_value_t = 128)]
    val_limit: usize,
    #[arg(long, value_enum, default_value_t = treeon_trainer::fit::Inputs::Both)]
    inputs: treeon_trainer::fit::Inputs,
    /// Loss terms to leave out (occupancy, colour, shadow, silhouette), for ablations.
    #[arg(long, value_delimiter = ',')]
    without: Vec<String>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Continue the run in OUT from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// cpu (burn flex) or wgpu.
    #[arg(long, default_value = "cpu")]
    backend: String,
    /// Real LPIPS (AlexNet, v0.1) weights for the silhouette and shadow losses, a
    /// safetensors file from trainer/scripts/lpips_weights.py [default: the documented
    /// substitute, SSIM + L1 + edges]. Needs --image-size ≥ 31.
    #[arg(long, value_name = "FILE")]
    lpips: Option<PathBuf>,
    /// Orthophoto augmentations that span real imagery (resolution, blur, JPEG, colour
    /// temperature, saturation, gamma, noise).
    #[arg(long)]
    augment: bool,
}

fn run_ablations(a: FitArgs, eval_limit: Option<usize>) -> anyhow::Result<()> {
    use treeon_trainer::eval::{EvalOptions, Method, SUMMARY_HEADER, evaluate, summary_row};
    use treeon_trainer::fit::Inputs;
    let root = a.out.clone();
    std::fs::create_dir_all(&root).with_context(|| format!("creating {}", root.display()))?;
    let regimes: [(&str, &[&str]); 4] = [
        ("bce", &["shadow", "silhouette"]),
        ("bce+shadow", &["silhouette"]),
        ("bce+silhouette", &["shadow"]),
        ("all", &[]),
    ];
    let mut table = format!(
        "# Ablations\n\n{} epochs, {} queries, seed {}, data {}\n\n| inputs | losses{}\n",
        a.epochs,
        a.queries,
        a.seed,
        a.data.display(),
        SUMMARY_HEADER
            .trim_start_matches("| method")
            .replacen("|---|", "|---|---|", 1)
    );
    for inputs in [Inputs::Dsm, Inputs::Ortho, Inputs::Both] {
        for (name, without) in regimes {
            let label = format!("{inputs:?}-{name}").to_lowercase();
            let run = FitArgs {
                out: root.join(&label),
                inputs,
                without: without.iter().map(|s| s.to_string()).collect(),
                resume: a.resume || root.join(&label).join("checkpoint").exists(),
                data: a.data.clone(),
                backend: a.backend.clone(),
                init: a.init.clone(),
                lpips: a.lpips.clone(),
                ..a
            };
            println!("== {label}");
            run_fit(run)?;
            let (summary, _) = evaluate(
                &a.data,
                &Method::Network(root.join(&label).join("best")),
                &EvalOptions {
                    test_trees: a.test_trees,
                    limit: eval_limit,
                    // The network's own points: the ablation compares inputs and losses.
                    fuse_surface: Some(0.0),
                    ..EvalOptions::default()
                },
            )?;
            let row = summary_row(&summary);
            let row = row.replacen(
                &format!("| {} |", summary.method),
                &format!("| {inputs:?} | {name} |"),
                1,
            );
            table.push_str(&row);
            table.push('\n');
            std::fs::write(root.join("ablations.md"), &table)?;
        }
    }
    print!("{table}");
    Ok(())
}

fn run_fit(a: FitArgs) -> anyhow::Result<()> {
    use treeon_trainer::fit::{FitOptions, PART_NAMES, Terms, fit};
    use treeon_trainer::losses::PerceptualChoice;
    let mut terms = Terms::ALL;
    for w in &a.without {
        match w.as_str() {
            "occupancy" => terms.occupancy = false,
            "colour" => terms.colour = false,
            "shadow" => terms.shadow = false,
            "silhouette" => terms.silhouette = false,
            other => anyhow::bail!("--without {other}: one of {}", PART_NAMES.join(", ")),
        }
    }
    let o = FitOptions {
        config: preset_config(a.preset),
        epochs: a.epochs,
        batch: a.batch,
        lr: a.lr,
        patience: a.patience,
        weight_decay: a.weight_decay,
        init: a.init.clone(),
        queries: a.queries,
        splat_points: a.splat_points,
        image_size: a.image_size,
        tau: a.tau,
        test_trees: a.test_trees,
        train_limit: a.train_limit,
        val_limit: Some(a.val_limit),
        inputs: a.inputs,
        terms,
        seed: a.seed,
        augment: a.augment,
        perceptual: match &a.lpips {
            None => PerceptualChoice::Substitute,
            Some(p) => PerceptualChoice::Lpips(treeon_trainer::lpips::LpipsFile::new(p)?),
        },
        ..FitOptions::default()
    };
    let device = match a.backend.as_str() {
        "cpu" => burn::prelude::Device::flex(),
        "wgpu" => treeon_model::choose_device(treeon_model::BackendChoice::Wgpu)?.0,
        other => anyhow::bail!("--backend {other}: cpu or wgpu"),
    }
    .autodiff();
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} steps {msg}")
            .expect("static template"),
    );
    let state = fit(
        &a.data,
        &a.out,
        &o,
        a.resume,
        &device,
        &mut |done, total, l| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
            bar.set_message(format!(
                "loss {:.4} (occ {:.4} col {:.4} sh {:.4} sil {:.4})",
                l[0], l[1], l[2], l[3], l[4]
            ));
        },
        &mut |r| {
            // Printed plainly (also when stdout is a log file and the bar is hidden).
            bar.suspend(|| println!(
                "epoch {} lr {:.2e}: train {:.4} val {:.4} (occ {:.4} col {:.4} sh {:.4} sil {:.4}); {:.2} samples/s",
                r.state.epoch, r.state.lr, r.train[0], r.val[0], r.val[1], r.val[2], r.val[3], r.val[4], r.samples_per_s
            ))
        },
    )
    .with_context(|| format!("training into {}", a.out.display()))?;
    bar.finish_and_clear();
    println!(
        "finished {} epochs in {:.0} s; best validation loss {:.4}; weights in {}",
        state.epoch,
        state.seconds,
        state.best_val,
        a.out.join("best").display()
    );
    Ok(())
}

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

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Synth { trees, sample, out } => {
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
        }
        Command::InitModel { preset, seed, out } => {
            use treeon_model::network::{Network, save_weights};
            let config = preset_config(preset);
            let device = burn::prelude::Device::flex();
            let network = Network::new_seeded(&config, &device, seed);
            let version = save_weights(&network, &config, &out)
                .with_context(|| format!("writing {}", out.display()))?;
            println!("initialised network {version} in {}", out.display());
        }
        Command::Fit(args) => run_fit(args)?,
        Command::Plot { log, out } => {
            treeon_trainer::plot::plot_log(&log, &out).map_err(anyhow::Error::msg)?;
            println!("wrote {}", out.display());
        }
        Command::Ablations { fit, eval_limit } => run_ablations(fit, eval_limit)?,
        Command::Eval {
            data,
            weights,
            clouds,
            baseline,
            test_trees,
            limit,
            eps_unit,
            eps_m,
            csv,
            queries,
            top_k,
            spread,
            cov_points,
            dsm_envelope,
            diagnose,
            fuse_surface,
            surface_gap,
            save_clouds,
            envelope,
            surface_interpolated,
            colour_match,
            envelope_after_top_k,
        } => {
            use treeon_trainer::eval::{
                EvalOptions, Method, QUALITY_HEADER, SUMMARY_HEADER, evaluate, quality_row,
                rows_csv, species_table, summary_row, surface_profile_table,
            };
            let method = match (weights, clouds, baseline.as_deref()) {
                (Some(w), None, None) => Method::Network(w),
                (None, Some(d), None) => Method::Clouds(d),
                (None, None, Some("2.5d")) => Method::Surface25d,
                (None, None, Some("ellipsoid")) => Method::Ellipsoid,
                (None, None, Some(other)) => {
                    anyhow::bail!("--baseline {other}: 2.5d or ellipsoid")
                }
                _ => anyhow::bail!("give one of --weights, --clouds and --baseline"),
            };
            let queries = match queries.as_deref() {
                None => None,
                Some([coarse, fine @ ..]) => Some((*coarse, fine.to_vec())),
                Some([]) => anyhow::bail!("--queries takes COARSE[,FINE...]"),
            };
            let top_k = match top_k.as_deref() {
                None => None,
                Some([per_volume, min, max]) if min <= max => {
                    Some((*per_volume, *min as usize, *max as usize))
                }
                Some(_) => anyhow::bail!("--top-k takes PER_VOLUME,MIN,MAX with MIN ≤ MAX"),
            };
            let spread = match spread.as_deref() {
                None => None,
                Some([off]) if *off == 0.0 => Some(None),
                Some([cells, min_p]) if *cells >= 1.0 => Some(Some((*cells as u32, *min_p))),
                Some(_) => anyhow::bail!("--spread takes CELLS,MIN_P with CELLS ≥ 1, or 0"),
            };
            let o = EvalOptions {
                test_trees,
                limit,
                eps_unit,
                eps_m,
                queries,
                top_k,
                spread,
                cov_points,
                dsm_envelope_margin: dsm_envelope,
                diagnose,
                fuse_surface,
                surface_gap_m: surface_gap,
                save_clouds,
                height_envelope: envelope,
                surface_interpolated,
                colour_match,
                envelope_after_top_k,
            };
            let (summary, rows) = evaluate(&data, &method, &o)
                .with_context(|| format!("evaluating on {}", data.display()))?;
            if let Some(p) = csv {
                std::fs::write(&p, rows_csv(&rows))
                    .with_context(|| format!("writing {}", p.display()))?;
            }
            println!("{SUMMARY_HEADER}\n{}", summary_row(&summary));
            println!("\n{QUALITY_HEADER}\n{}\n", quality_row(&summary));
            println!("{}", species_table(&rows));
            println!("{}", surface_profile_table(&rows));
            println!(
                "ε = {eps_unit} (unit cube), {eps_m} m; F1 @ ε unit from precision {:.3}, \
                 recall {:.3} (means); COV over {} test trees at {}",
                summary.precision_unit,
                summary.recall_unit,
                summary.trees,
                if cov_points == 0 {
                    "every point".to_string()
                } else {
                    format!("≤ {cov_points} points per cloud")
                }
            );
            if let Some(d) = summary.diagnosis {
                println!(
                    "COV diagnosis: {:.1} % of predictions nearest to their own tree; medians: \
                     own CD {:.3} m², nearest other tree {:.3} m², sampling noise (two \
                     disjoint subsamples of one tree) {:.3} m²",
                    100.0 * d.self_match,
                    d.own_cd,
                    d.nearest_other_cd,
                    d.split_half_cd
                );
            }
        }
        Command::ExportOnnx { weights, out } => {
            let device = burn::prelude::Device::flex();
            let loaded = treeon_model::network::load_weights(&weights, &device)
                .with_context(|| format!("loading {}", weights.display()))?;
            let bytes = treeon_model::network::export_onnx(&loaded.network, &loaded.config)?;
            std::fs::write(&out, &bytes).with_context(|| format!("writing {}", out.display()))?;
            println!(
                "wrote {} ({} bytes, network {})",
                out.display(),
                bytes.len(),
                loaded.version
            );
        }
        Command::ContactSheet { sample, out } => {
            contact_sheet(&sample.spec(), &out)
                .with_context(|| format!("writing {}", out.display()))?;
            println!("wrote {}", out.display());
        }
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
        Command::Lpips { weights, a, b } => {
            use treeon_trainer::lpips::{Lpips, LpipsError, check_size, image_tensor};
            let device = burn::prelude::Device::flex();
            let open = |p: &PathBuf| {
                image_tensor(p, &device).with_context(|| format!("reading {}", p.display()))
            };
            let (ta, tb) = (open(&a)?, open(&b)?);
            let (da, db) = (ta.dims(), tb.dims());
            if da != db {
                return Err(LpipsError::SizeMismatch {
                    a: [da[2], da[3]],
                    b: [db[2], db[3]],
                })
                .with_context(|| format!("{} and {}", a.display(), b.display()));
            }
            check_size(da[2], da[3]).with_context(|| a.display().to_string())?;
            let lpips = Lpips::load(&weights, &device)?;
            let d: f32 = lpips.forward(ta, tb).into_scalar();
            println!("{d}");
        }
    }
    Ok(())
}
