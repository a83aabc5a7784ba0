//! `treeon-train init-model`, `export-onnx`, `plot` and `lpips`: the network's files,
//! its training curves and the perceptual distance.

use std::path::PathBuf;

use anyhow::Context;

use super::fit::{Preset, preset_config};

#[derive(clap::Args)]
pub struct InitModelArgs {
    #[arg(long, value_enum, default_value_t = Preset::Small)]
    pub preset: Preset,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long)]
    pub out: PathBuf,
}

/// Writes a freshly initialised network.
pub fn init_model(args: InitModelArgs) -> anyhow::Result<()> {
    let InitModelArgs { preset, seed, out } = args;
    use treeon_model::network::{Network, save_weights};
    let config = preset_config(preset);
    let device = burn::prelude::Device::flex();
    let network = Network::new_seeded(&config, &device, seed);
    let version = save_weights(&network, &config, &out)
        .with_context(|| format!("writing {}", out.display()))?;
    println!("initialised network {version} in {}", out.display());
    Ok(())
}

#[derive(clap::Args)]
pub struct ExportOnnxArgs {
    #[arg(long)]
    pub weights: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
}

pub fn export_onnx(args: ExportOnnxArgs) -> anyhow::Result<()> {
    let ExportOnnxArgs { weights, out } = args;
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
    Ok(())
}

#[derive(clap::Args)]
pub struct PlotArgs {
    #[arg(long)]
    pub log: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
}

pub fn plot(args: PlotArgs) -> anyhow::Result<()> {
    let PlotArgs { log, out } = args;
    treeon_trainer::plot::plot_log(&log, &out).map_err(anyhow::Error::msg)?;
    println!("wrote {}", out.display());
    Ok(())
}

#[derive(clap::Args)]
pub struct LpipsArgs {
    /// The LPIPS weights (safetensors).
    #[arg(long, value_name = "FILE")]
    pub weights: PathBuf,
    pub a: PathBuf,
    pub b: PathBuf,
}

pub fn lpips(args: LpipsArgs) -> anyhow::Result<()> {
    let LpipsArgs { weights, a, b } = args;
    use treeon_trainer::lpips::{Lpips, LpipsError, check_size, image_tensor};
    let device = burn::prelude::Device::flex();
    let open =
        |p: &PathBuf| image_tensor(p, &device).with_context(|| format!("reading {}", p.display()));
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
    Ok(())
}
