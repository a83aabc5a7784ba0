//! # treeon-train — treeon's offline tools
//!
//! Pipeline stage: offline, before any tile is served. It writes the synthetic training set
//! (`treeon-train synth`, `contact-sheet`) and synthetic regions (`treeon-train region`),
//! the data the demo, the segmentation checks and the end-to-end tests run on; it trains the
//! network, evaluates it (and the baselines), runs the ablations and exports ONNX.
//!
//! Depends on: `treeon-synth` (the generator) and `treeon-model` (the network, once trained
//! here). Never on the server or HTTP.

mod cli;

use clap::{Parser, Subcommand};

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

#[derive(Subcommand)]
enum Command {
    /// Writes a synthetic training set: per tree a ground-truth cloud, orthophotos under ten
    /// suns with shadow masks, the DSM, DSM points and silhouettes. Resumable.
    Synth(cli::synth::SynthArgs),
    /// Trains the network on a synthetic dataset (checkpoints every epoch; --resume
    /// continues). The best weights by validation loss go to OUT/best.
    Fit(cli::fit::FitArgs),
    /// Continues a run from its checkpoint with the options it was started with (read from
    /// OUT/checkpoint/options.json), optionally for more epochs or on another backend.
    Resume(cli::fit::ResumeArgs),
    /// The ablation study (paper Table 1): DSM only / orthophoto only / both × BCE /
    /// +shadow / +silhouettes / all, each trained with the fit options into OUT/<run>
    /// (--resume continues every run) and evaluated on the test trees; writes
    /// OUT/ablations.md. --inputs and --without are set per run.
    Ablations(cli::fit::AblationsArgs),
    /// Draws the training curves of a fit log (log.csv) as a PNG (fit does it every epoch).
    Plot(cli::network::PlotArgs),
    /// Evaluates trained weights, or a baseline, on the dataset's held-out test trees: CD,
    /// NCD, F1 (unit cube and metres), COV and ΔE00; a per-tree CSV and a summary row.
    Eval(cli::eval::EvalArgs),
    /// Writes the network in WEIGHTS (config.json + model.safetensors) as an ONNX file
    /// (opset 17; inputs image, dsm, queries; outputs coarse, logits, colours).
    ExportOnnx(cli::network::ExportOnnxArgs),
    /// Writes a freshly initialised network (the training run's starting point; also what the
    /// serving tests load).
    InitModel(cli::network::InitModelArgs),
    /// Renders one tree per species (orthophoto, DSM, side view) into one PNG.
    ContactSheet(cli::synth::ContactSheetArgs),
    /// Writes the ground truth of a twin of every test tree (the same species, size, crown
    /// base, tints and leaf clusters' size; other branches) as clouds for `eval --clouds`.
    Twins(cli::synth::TwinsArgs),
    /// Writes a synthetic landscape as GeoTIFF orthophoto, DSM and DTM with its ground-truth trees.
    Region(cli::synth::RegionArgs),
    /// Prints the LPIPS distance (AlexNet, v0.1) between two images of one size, from a
    /// weights file written by trainer/scripts/lpips_weights.py. RGB images go in as they
    /// are, grey ones replicated to three channels.
    Lpips(cli::network::LpipsArgs),
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Synth(args) => cli::synth::synth(args),
        Command::InitModel(args) => cli::network::init_model(args),
        Command::Fit(args) => cli::fit::run_fit(args),
        Command::Resume(args) => cli::fit::resume(args),
        Command::Plot(args) => cli::network::plot(args),
        Command::Ablations(args) => cli::fit::ablations(args),
        Command::Eval(args) => cli::eval::run(args),
        Command::ExportOnnx(args) => cli::network::export_onnx(args),
        Command::ContactSheet(args) => cli::synth::contact_sheet_png(args),
        Command::Region(args) => cli::synth::region(args),
        Command::Twins(args) => cli::synth::twins(args),
        Command::Lpips(args) => cli::network::lpips(args),
    }
}
