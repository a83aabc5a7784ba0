//! `treeon-train fit` and `ablations`: training runs (checkpointed, resumable) and the
//! paper's ablation study.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::ValueEnum;
use indicatif::{ProgressBar, ProgressStyle};
use treeon_model::network::save_weights;
use treeon_trainer::fit::{FitOptions, PART_NAMES, Terms, fit};
use treeon_trainer::losses::PerceptualChoice;

#[derive(Clone, Copy, ValueEnum)]
pub enum Preset {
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
    /// `local` with a decoder twice as wide (256 … 64) and refinement (64, 32): does the
    /// decoder's capacity bound how sharp the occupancy is (docs/evaluation.md)?
    LocalWide,
    /// `local` with the crown surface's shape around each query (rings of neighbours'
    /// heights, the distance to the apex); `--init` grows it from `local` weights.
    LocalContext,
    /// `local-context` with a hidden layer of 32 in the colour head; `--init` grows it
    /// from `local` weights, `--colour-only` trains it alone.
    LocalColour,
    /// The smallest network: smoke tests only.
    Tiny,
    /// `tiny` with local conditioning: smoke tests of the local path.
    TinyLocal,
    /// `tiny-local` with the height context: smoke tests of growing a network's inputs.
    TinyContext,
    /// `tiny-local` with a hidden colour layer (8): smoke tests of growing and training it.
    TinyColour,
}

pub fn preset_config(preset: Preset) -> treeon_model::network::ModelConfig {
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
        Preset::LocalWide => ModelConfig {
            decoder: vec![256, 256, 192, 192, 128, 64],
            refine: vec![64, 32],
            ..ModelConfig::local()
        },
        Preset::LocalContext => ModelConfig::local_context(),
        Preset::LocalColour => ModelConfig::local_colour(),
        Preset::Tiny => ModelConfig::tiny(),
        Preset::TinyLocal => ModelConfig::tiny_local(),
        Preset::TinyContext => ModelConfig {
            height_context: true,
            ..ModelConfig::tiny_local()
        },
        Preset::TinyColour => ModelConfig {
            colour_hidden: 8,
            ..ModelConfig::tiny_local()
        },
    }
}

/// `treeon-train fit` options (defaults: the paper's, at the `small` network's size).
#[derive(clap::Args)]
pub struct FitArgs {
    /// The dataset (from `treeon-train synth`).
    #[arg(long)]
    data: PathBuf,
    /// The run's folder: log.csv, checkpoint/, best/.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, value_enum, default_value_t = Preset::Small)]
    preset: Preset,
    /// Side of the orthophoto crop the network sees, pixels, in place of the preset's (a
    /// multiple of 8 with pixel features); the weights' shapes do not depend on it, so
    /// --init can start from weights trained at another side.
    #[arg(long)]
    crop_px: Option<usize>,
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
    #[arg(long, default_value_t = FitOptions::default().tau)]
    tau: f64,
    /// Share of the queries drawn near ground-truth points (σ = 2τ); the rest are spread
    /// over the cube.
    #[arg(long, default_value_t = FitOptions::default().near_surface_share)]
    near_surface_share: f64,
    /// Share of the queries drawn uniformly from the crown's volume under its measured
    /// surface (the height envelope, where the engine asks), in place of as many spread
    /// over the cube.
    #[arg(long, default_value_t = FitOptions::default().envelope_share)]
    envelope_share: f64,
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
    /// Soft occupancy labels: 2^−(d/τ)² of the distance to the nearest ground-truth point
    /// (½ at τ) in place of 1 within τ.
    #[arg(long)]
    soft_labels: bool,
    /// The colour loss's weight on queries nearest to the ground truth's bare trunk (bark
    /// under the lowest foliage whose 8 nearest points are bark; 1: all occupied queries
    /// alike).
    #[arg(long, default_value_t = 1.0, value_name = "W")]
    bark_colour_weight: f64,
    /// The colour head's hidden layer width instead of the preset's (0: none).
    #[arg(long, value_name = "N")]
    colour_hidden: Option<usize>,
    /// The decoder's dropout rate instead of the preset's (no weight depends on it, so
    /// --init may start from weights trained at another rate).
    #[arg(long, value_name = "P")]
    dropout: Option<f64>,
    /// Train the colour head alone, on the colour loss alone (the rest frozen: the
    /// occupancy stays as `--init` gives it).
    #[arg(long)]
    colour_only: bool,
    /// Also keep each epoch's weights, in OUT/epochs/NNN (config.json + model.safetensors),
    /// to choose an epoch by another measure than the validation loss (real imagery:
    /// `make real-epochs`).
    #[arg(long)]
    keep_epochs: bool,
}

#[derive(clap::Args)]
pub struct AblationsArgs {
    #[command(flatten)]
    pub fit: FitArgs,
    /// Evaluate on only the first N test trees.
    #[arg(long)]
    pub eval_limit: Option<usize>,
}

/// `treeon-train ablations`.
pub fn ablations(args: AblationsArgs) -> anyhow::Result<()> {
    run_ablations(args.fit, args.eval_limit)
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

/// `treeon-train resume` options: everything else is the run's own, from its checkpoint.
#[derive(clap::Args)]
pub struct ResumeArgs {
    /// The dataset (from `treeon-train synth`; the run's, regenerated from its seed if need be).
    #[arg(long)]
    data: PathBuf,
    /// The run's folder (holding checkpoint/).
    #[arg(long)]
    out: PathBuf,
    /// Train until this many epochs in all [default: the run's own].
    #[arg(long)]
    epochs: Option<usize>,
    /// cpu (burn flex) or wgpu.
    #[arg(long, default_value = "cpu")]
    backend: String,
    /// Keep each epoch's weights in OUT/epochs/NNN (on without the flag when the run
    /// already keeps them).
    #[arg(long)]
    keep_epochs: bool,
}

/// `treeon-train resume`.
pub fn resume(a: ResumeArgs) -> anyhow::Result<()> {
    let mut o = treeon_trainer::fit::saved_options(&a.out)?;
    if let Some(n) = a.epochs {
        o.epochs = n;
    }
    let keep_epochs = a.keep_epochs || a.out.join("epochs").is_dir();
    train(&a.data, &a.out, &o, true, &a.backend, keep_epochs)
}

/// `treeon-train fit`.
pub fn run_fit(a: FitArgs) -> anyhow::Result<()> {
    let o = fit_options(&a)?;
    train(&a.data, &a.out, &o, a.resume, &a.backend, a.keep_epochs)
}

/// Trains into `out` with the progress bar and one printed line per epoch.
fn train(
    data: &Path,
    out: &Path,
    o: &FitOptions,
    resume: bool,
    backend: &str,
    keep_epochs: bool,
) -> anyhow::Result<()> {
    let device = match backend {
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
        data,
        out,
        o,
        resume,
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
            ));
            if keep_epochs {
                let dir = out.join("epochs").join(format!("{:03}", r.state.epoch));
                save_weights(r.network, &o.config, &dir)?;
            }
            Ok(())
        },
    )
    .with_context(|| format!("training into {}", out.display()))?;
    bar.finish_and_clear();
    println!(
        "finished {} epochs in {:.0} s; best validation loss {:.4}; weights in {}",
        state.epoch,
        state.seconds,
        state.best_val,
        out.join("best").display()
    );
    Ok(())
}

/// The training options of the flags (`--without` checked against the loss terms).
fn fit_options(a: &FitArgs) -> anyhow::Result<FitOptions> {
    anyhow::ensure!(
        (0.0..=1.0).contains(&a.near_surface_share),
        "--near-surface-share is a share between 0 and 1, got {}",
        a.near_surface_share
    );
    anyhow::ensure!(
        a.envelope_share >= 0.0 && a.near_surface_share + a.envelope_share <= 1.0,
        "--envelope-share is a share between 0 and 1 − --near-surface-share, got {}",
        a.envelope_share
    );
    anyhow::ensure!(
        a.bark_colour_weight.is_finite() && a.bark_colour_weight > 0.0,
        "--bark-colour-weight is a positive weight, got {}",
        a.bark_colour_weight
    );
    anyhow::ensure!(
        !a.colour_only || a.init.is_some(),
        "--colour-only trains the colour head of trained weights: name them with --init"
    );
    anyhow::ensure!(
        !a.colour_only || a.without.is_empty(),
        "--colour-only optimises the colour term alone: it takes no --without"
    );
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
    // The preset with the flags that override it, checked once; an error names those flags.
    let mut config = preset_config(a.preset);
    let mut overrides = Vec::new();
    if let Some(n) = a.colour_hidden {
        config.colour_hidden = n;
    }
    if let Some(p) = a.dropout {
        config.dropout = p;
        overrides.push(format!("--dropout {p}"));
    }
    if let Some(px) = a.crop_px {
        config.image_px = px;
        overrides.push(format!("--crop-px {px}"));
    }
    config
        .validate()
        .map_err(|e| anyhow::anyhow!("{}: {e}", overrides.join(", ")))?;
    Ok(FitOptions {
        config,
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
        near_surface_share: a.near_surface_share,
        envelope_share: a.envelope_share,
        test_trees: a.test_trees,
        train_limit: a.train_limit,
        val_limit: Some(a.val_limit),
        inputs: a.inputs,
        terms,
        seed: a.seed,
        augment: a.augment,
        soft_labels: a.soft_labels,
        bark_colour_weight: a.bark_colour_weight,
        colour_only: a.colour_only,
        perceptual: match &a.lpips {
            None => PerceptualChoice::Substitute,
            Some(p) => PerceptualChoice::Lpips(treeon_trainer::lpips::LpipsFile::new(p)?),
        },
        ..FitOptions::default()
    })
}
