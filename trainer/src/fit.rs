//! `treeon-train fit`: the training run. burn autodiff on the CPU backend (flex) or wgpu;
//! Adam (lr 1e-2, weight decay 1e-3); ReduceLROnPlateau by hand (halve after `patience`
//! epochs without a better validation loss); batch 16; per epoch one of the ten sun renders
//! per tree; a checkpoint every epoch (network, optimiser moments, scheduler state) that
//! `--resume` continues from; a CSV log; the best weights by validation loss in `best/`,
//! in the format `treeon serve --model` loads.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::decay::WeightDecayConfig;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;
use treeon_model::local::LocalGeometry;
use treeon_model::network::{LocalInputs, ModelConfig, Network, save_weights};
use treeon_model::{HeightEnvelope, local_inputs};

use crate::data::{DataError, Part, Tree, load_part};
use crate::losses::{
    LossWeights, Perceptual, PerceptualChoice, bce_with_logits, shadow_loss, silhouette_loss,
    top_k, weighted_colour_l2,
};
use crate::lpips::LpipsError;

#[derive(Debug, Error)]
pub enum FitError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error("{path}: {problem}")]
    File { path: PathBuf, problem: String },
    #[error("{0}")]
    Options(String),
    #[error(transparent)]
    Weights(#[from] treeon_model::network::WeightsError),
    #[error(transparent)]
    Lpips(#[from] LpipsError),
}

fn file_err(path: &Path, problem: impl ToString) -> FitError {
    FitError::File {
        path: path.to_owned(),
        problem: problem.to_string(),
    }
}

/// Which inputs the network sees (the ablations' modalities; the other is blanked).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Inputs {
    Both,
    Dsm,
    Ortho,
}

/// Which loss terms are on (the ablations' supervision regimes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Terms {
    pub occupancy: bool,
    pub colour: bool,
    pub shadow: bool,
    pub silhouette: bool,
}

impl Terms {
    pub const ALL: Terms = Terms {
        occupancy: true,
        colour: true,
        shadow: true,
        silhouette: true,
    };
}

/// Everything a run depends on; saved with the checkpoint, and a resumed run must match.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitOptions {
    pub config: ModelConfig,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub patience: usize,
    pub lr_factor: f64,
    /// Query points per tree per step.
    pub queries: usize,
    /// Share of the queries drawn near ground-truth points (the rest: scrambled Sobol).
    pub near_surface_share: f64,
    /// Share of the queries drawn uniformly from the height envelope (the crown's volume
    /// under its measured surface, where the engine asks and keeps points), in place of as
    /// many Sobol points. Checkpoints from before this option read as 0.
    #[serde(default)]
    pub envelope_share: f64,
    /// Occupancy threshold τ on the distance to the nearest ground-truth point (DSM cube).
    pub tau: f64,
    /// Points splatted per tree in the projection losses (top-K predicted; as many
    /// ground-truth points).
    pub splat_points: usize,
    pub image_size: usize,
    pub silhouette_sigma_px: f64,
    pub shadow_sigma_px: f64,
    pub weights: LossWeights,
    pub terms: Terms,
    pub inputs: Inputs,
    /// Test trees at the end of the dataset, never trained on.
    pub test_trees: usize,
    pub train_limit: Option<usize>,
    pub val_limit: Option<usize>,
    pub seed: u64,
    /// Start from these weights (a folder with config.json + model.safetensors, e.g. an
    /// earlier run's `best/`) instead of a seeded initialisation, with a fresh optimiser:
    /// fine-tuning, or a new schedule for a run that has plateaued.
    #[serde(default)]
    pub init: Option<PathBuf>,
    /// The image distance of the shadow and silhouette losses: the LPIPS substitute, or real
    /// LPIPS from a weights file (recorded with its SHA-256). Checkpoints from before this
    /// option read as the substitute.
    #[serde(default)]
    pub perceptual: PerceptualChoice,
    /// Orthophoto augmentations that span real imagery (`crate::augment`). Checkpoints from
    /// before this option read as off.
    #[serde(default)]
    pub augment: bool,
    /// Soft occupancy labels 2^−(d/τ)² of the distance d to the nearest ground-truth point
    /// (1 on it, ½ at τ) in place of 1 within τ, so that the probabilities rank queries by
    /// how near the truth they lie. The colour loss, masked by the labels, then weights each
    /// query by its label; validation losses are not comparable with binary labels' (BCE
    /// against soft targets cannot reach 0). Checkpoints from before this option read as off.
    #[serde(default)]
    pub soft_labels: bool,
    /// The colour loss's weight on queries whose nearest ground-truth point is the bare
    /// trunk under the crown ([`Tree::gt_bare_wood`]; 1: every occupied query alike). Bark
    /// is a twentieth of the truth's points, the bare trunk a few hundredths of that, and
    /// the network coloured it as foliage (docs/evaluation.md, "Trunks the colour of
    /// bark"). The wood among the leaves keeps weight 1: weighted too, it made the crowns
    /// browner. The loss keeps its normaliser, the occupied queries' count, so foliage
    /// keeps its weight. Checkpoints from before this option read as 1.
    #[serde(default = "one")]
    pub bark_colour_weight: f64,
    /// Train the colour head alone, on the colour loss alone: the rest of the network is
    /// frozen (its occupancy stays bit for bit). Checkpoints from before this option read
    /// as off.
    #[serde(default)]
    pub colour_only: bool,
}

fn one() -> f64 {
    1.0
}

impl FitOptions {
    /// The loss terms a run optimises: the colour alone with [`Self::colour_only`].
    pub fn active_terms(&self) -> Terms {
        if self.colour_only {
            Terms {
                occupancy: false,
                colour: true,
                shadow: false,
                silhouette: false,
            }
        } else {
            self.terms
        }
    }
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            config: ModelConfig::small(),
            epochs: 700,
            batch: 16,
            lr: 1e-2,
            weight_decay: 1e-3,
            patience: 20,
            lr_factor: 0.5,
            queries: 4096,
            near_surface_share: 0.25,
            envelope_share: 0.0,
            tau: 0.026,
            splat_points: 1024,
            image_size: 90,
            silhouette_sigma_px: 1.5,
            shadow_sigma_px: 2.0,
            weights: LossWeights::default(),
            terms: Terms::ALL,
            inputs: Inputs::Both,
            test_trees: 500,
            train_limit: None,
            val_limit: Some(128),
            seed: 1,
            init: None,
            perceptual: PerceptualChoice::Substitute,
            augment: false,
            soft_labels: false,
            bark_colour_weight: 1.0,
            colour_only: false,
        }
    }
}

/// The scheduler and progress state saved with each checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Epochs finished.
    pub epoch: usize,
    pub lr: f64,
    pub best_val: f64,
    pub epochs_without_improvement: usize,
    pub seconds: f64,
}

impl RunState {
    /// ReduceLROnPlateau after an epoch's validation loss `val`: true when it is the best
    /// so far; after `patience` epochs without one the learning rate is multiplied by
    /// `lr_factor`.
    pub fn after_validation(&mut self, val: f64, o: &FitOptions) -> bool {
        if val < self.best_val {
            self.best_val = val;
            self.epochs_without_improvement = 0;
            return true;
        }
        self.epochs_without_improvement += 1;
        if self.epochs_without_improvement >= o.patience {
            self.lr *= o.lr_factor;
            self.epochs_without_improvement = 0;
        }
        false
    }
}

/// One batch on the device.
pub struct Batch {
    pub image: Tensor<4>,
    pub dsm: Tensor<3>,
    pub queries: Tensor<3>,
    pub labels: Tensor<2>,
    pub colours: Tensor<3>,
    /// Per query: the colour loss's weight (its label, times
    /// [`FitOptions::bark_colour_weight`] where its nearest truth point is bare bark).
    pub colour_weights: Tensor<2>,
    /// Per tree: DSM cube → metres (scale `[B, 1, 1]`, centre `[B, 1, 3]`).
    pub dsm_scale: Tensor<3>,
    pub dsm_centre: Tensor<3>,
    /// Per tree: metres → ground-truth cube.
    pub gt_scale: Tensor<3>,
    pub gt_centre: Tensor<3>,
    /// Ground-truth points for the projections: metres `[B, M, 3]`.
    pub gt_m: Tensor<3>,
    pub sun: Tensor<2>,
    pub shadow_extent_m: Tensor<1>,
    /// The queries' local inputs, for a locally conditioned network.
    pub local: Option<LocalInputs>,
}

fn mix(a: u64, b: u64) -> u64 {
    crate::data::mix64(
        a.wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(b)
            .wrapping_add(0x632B_E59B_D9B4_E019),
    )
}

/// Builds the batch of `trees` for `epoch` (queries, labels and sun choice depend only on
/// the seed, the epoch and the tree).
pub fn make_batch(trees: &[&Tree], o: &FitOptions, epoch: u64, device: &Device) -> Batch {
    let b = trees.len();
    let px = o.config.image_px;
    let p = o.config.dsm_points;
    let (q, m) = (o.queries, o.splat_points);
    let mut image = Vec::with_capacity(b * 3 * px * px);
    let mut dsm = Vec::with_capacity(b * p * 3);
    let mut queries = Vec::with_capacity(b * q * 3);
    let mut labels = Vec::with_capacity(b * q);
    let mut colours = Vec::with_capacity(b * q * 3);
    let mut colour_weights = Vec::with_capacity(b * q);
    let (mut ds, mut dc, mut gs, mut gc) = (vec![], vec![], vec![], vec![]);
    let mut gt_m = Vec::with_capacity(b * m * 3);
    let (mut sun, mut extent) = (vec![], vec![]);
    let tau2 = (o.tau * o.tau) as f32;
    for t in trees {
        let r = &t.record;
        let key = mix(mix(o.seed, epoch), r.index as u64);
        let mut rng = ChaCha8Rng::seed_from_u64(key);
        let s = rng.random_range(0..t.images.len());
        match o.inputs {
            Inputs::Dsm => image.extend(std::iter::repeat_n(0.0, 3 * px * px)),
            _ if o.augment => image.extend(crate::augment::augment(&t.images[s], px, &mut rng)),
            _ => image.extend_from_slice(&t.images[s]),
        }
        match o.inputs {
            Inputs::Ortho => dsm.extend(std::iter::repeat_n(0.5, 3 * p)),
            _ => dsm.extend(t.dsm.iter().flatten()),
        }
        let near = ((q as f64) * o.near_surface_share) as usize;
        let cube = r.dsm_unit_cube;
        let inside: Vec<[f32; 3]> = match ((q as f64) * o.envelope_share) as usize {
            0 => Vec::new(),
            n => HeightEnvelope::new(&t.chm)
                .uniform_points(n, &mut ChaCha8Rng::seed_from_u64(mix(key, 0xe4e1)))
                .into_iter()
                .map(|m| {
                    cube.apply(m.map(f64::from))
                        .map(|v| (v as f32).clamp(0.0, 1.0))
                })
                .collect(),
        };
        let sobol_seed = key as u32;
        for k in 0..q {
            let pt: [f32; 3] = if k < near {
                let g = t.gt_dsm[rng.random_range(0..t.gt_dsm.len())];
                let sd = 2.0 * o.tau as f32;
                g.map(|v| (v + sd * normal(&mut rng)).clamp(0.0, 1.0))
            } else if k - near < inside.len() {
                inside[k - near]
            } else {
                let i = (k - near - inside.len()) as u32;
                [0, 1, 2].map(|d| sobol_burley::sample(i, d, sobol_seed))
            };
            let (d2, i) = t.nearest(&pt);
            queries.extend(pt);
            let label = if o.soft_labels {
                (-(d2 / tau2) * std::f32::consts::LN_2).exp()
            } else if d2 < tau2 {
                1.0
            } else {
                0.0
            };
            labels.push(label);
            let bark = if t.gt_bare_wood[i] {
                o.bark_colour_weight as f32
            } else {
                1.0
            };
            colour_weights.push(label * bark);
            colours.extend(t.gt_rgb[i]);
        }
        ds.push(cube.scale as f32);
        dc.extend(cube.centre.map(|v| v as f32));
        gs.push(r.gt_unit_cube.scale as f32);
        gc.extend(r.gt_unit_cube.centre.map(|v| v as f32));
        for _ in 0..m {
            gt_m.extend(t.gt_m[rng.random_range(0..t.gt_m.len())]);
        }
        sun.extend(r.suns[s].vector.map(|v| v as f32));
        extent.push((2.5 * r.height_m).max(5.0) as f32);
    }
    let local = (o.config.height_features || o.config.pixel_features).then(|| {
        let geometry: Vec<LocalGeometry> = trees
            .iter()
            .map(|t| LocalGeometry::new(&t.chm, t.record.dsm_unit_cube, t.image_frame()))
            .collect();
        let per_tree: Vec<&[[f32; 3]]> = queries.chunks_exact(q * 3).map(unflatten).collect();
        local_inputs(&o.config, &geometry, &per_tree, device)
    });
    let t3 = |v: Vec<f32>, s: [usize; 3]| Tensor::<3>::from_data(TensorData::new(v, s), device);
    Batch {
        image: Tensor::from_data(TensorData::new(image, [b, 3, px, px]), device),
        dsm: t3(dsm, [b, p, 3]),
        queries: t3(queries, [b, q, 3]),
        labels: Tensor::from_data(TensorData::new(labels, [b, q]), device),
        colours: t3(colours, [b, q, 3]),
        colour_weights: Tensor::from_data(TensorData::new(colour_weights, [b, q]), device),
        dsm_scale: t3(ds, [b, 1, 1]),
        dsm_centre: t3(dc, [b, 1, 3]),
        gt_scale: t3(gs, [b, 1, 1]),
        gt_centre: t3(gc, [b, 1, 3]),
        gt_m: t3(gt_m, [b, m, 3]),
        sun: Tensor::from_data(TensorData::new(sun, [b, 3]), device),
        shadow_extent_m: Tensor::from_data(TensorData::new(extent, [b]), device),
        local,
    }
}

/// A flat `[x, y, z, x, y, z, …]` slice as points.
fn unflatten(flat: &[f32]) -> &[[f32; 3]] {
    let (points, rest) = flat.as_chunks::<3>();
    debug_assert!(rest.is_empty());
    points
}

/// A standard normal variate (Box–Muller).
fn normal(rng: &mut ChaCha8Rng) -> f32 {
    let u1: f32 = rng.random::<f32>().max(1e-7);
    let u2: f32 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f32::consts::PI * u2).cos()
}

/// The loss terms of one batch (each already weighted; `total` is their sum).
pub struct Losses {
    pub total: Tensor<1>,
    pub parts: [Tensor<1>; 4],
}

pub const PART_NAMES: [&str; 4] = ["occupancy", "colour", "shadow", "silhouette"];

/// The losses of `batch`; `perceptual` is `o.perceptual` loaded
/// ([`PerceptualChoice::load`]).
pub fn losses(net: &Network, batch: &Batch, o: &FitOptions, perceptual: &Perceptual) -> Losses {
    let out = net.forward_local(
        batch.image.clone(),
        batch.dsm.clone(),
        batch.queries.clone(),
        batch.local.as_ref(),
    );
    let terms = o.active_terms();
    let device = batch.labels.device();
    let zero = || Tensor::<1>::zeros([1], &device);
    let occ = if terms.occupancy {
        (bce_with_logits(out.logits.clone(), batch.labels.clone())
            + bce_with_logits(out.coarse.clone(), batch.labels.clone()))
            * (0.5 * o.weights.occupancy)
    } else {
        zero()
    };
    let col = if terms.colour {
        weighted_colour_l2(
            out.colours.clone(),
            batch.colours.clone(),
            batch.colour_weights.clone(),
            batch.labels.clone(),
        ) * o.weights.colour
    } else {
        zero()
    };
    let (sh, sil) = if terms.shadow || terms.silhouette {
        let k = o.splat_points.min(o.queries);
        let (pts, w) = top_k(&batch.queries, &out.logits, k);
        let metres = (pts - 0.5) * batch.dsm_scale.clone() + batch.dsm_centre.clone();
        let sh = if terms.shadow {
            shadow_loss(
                &metres,
                &w,
                &batch.gt_m,
                &batch.sun,
                &batch.shadow_extent_m,
                o.image_size,
                o.shadow_sigma_px,
                perceptual,
            ) * o.weights.shadow
        } else {
            zero()
        };
        let sil = if terms.silhouette {
            let to_gt = |m: Tensor<3>| (m - batch.gt_centre.clone()) / batch.gt_scale.clone() + 0.5;
            silhouette_loss(
                &to_gt(metres),
                &w,
                &to_gt(batch.gt_m.clone()),
                o.image_size,
                o.silhouette_sigma_px,
                perceptual,
            ) * o.weights.silhouette
        } else {
            zero()
        };
        (sh, sil)
    } else {
        (zero(), zero())
    };
    Losses {
        total: occ.clone() + col.clone() + sh.clone() + sil.clone(),
        parts: [occ, col, sh, sil],
    }
}

fn scalar(t: Tensor<1>) -> f64 {
    t.into_data()
        .try_to_vec::<f32>()
        .ok()
        .and_then(|v| v.first().copied())
        .unwrap_or(f32::NAN) as f64
}

/// Mean losses over `trees` (no autodiff), with the epoch-independent batch seeds.
pub fn validate(
    net: &Network,
    trees: &[Tree],
    o: &FitOptions,
    perceptual: &Perceptual,
    device: &Device,
) -> [f64; 5] {
    let mut sums = [0.0f64; 5];
    let mut n = 0.0;
    let refs: Vec<&Tree> = trees.iter().collect();
    for chunk in refs.chunks(o.batch.max(1)) {
        let batch = make_batch(chunk, o, u64::MAX, device);
        let l = losses(net, &batch, o, perceptual);
        let w = chunk.len() as f64;
        sums[0] += scalar(l.total) * w;
        for (s, p) in sums[1..].iter_mut().zip(l.parts) {
            *s += scalar(p) * w;
        }
        n += w;
    }
    sums.map(|s| s / n.max(1.0))
}

const CHECKPOINT: &str = "checkpoint";

/// The parameters' ids in visiting order. The optimiser keys its moments by parameter id,
/// and loading a network from a file gives it new ids, so a checkpoint stores them and
/// [`restore_ids`] puts them back.
fn param_ids(net: &Network) -> Vec<u64> {
    struct Ids(Vec<u64>);
    impl ModuleVisitor for Ids {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.push(param.id.val());
        }
    }
    let mut v = Ids(Vec::new());
    net.visit(&mut v);
    v.0
}

fn restore_ids(net: Network, ids: &[u64]) -> Result<Network, String> {
    struct Restore<'a>(&'a [u64], usize);
    impl ModuleMapper for Restore<'_> {
        fn map_float<const D: usize>(&mut self, mut param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            if let Some(id) = self.0.get(self.1) {
                param.id = ParamId::from(*id);
            }
            self.1 += 1;
            param
        }
    }
    let mut m = Restore(ids, 0);
    let net = net.map(&mut m);
    if m.1 != ids.len() {
        return Err(format!(
            "the checkpoint has {} parameter ids, the network {}",
            ids.len(),
            m.1
        ));
    }
    Ok(net)
}

fn write_json(path: &Path, v: &impl Serialize) -> Result<(), FitError> {
    let text = serde_json::to_string_pretty(v).map_err(|e| file_err(path, e))?;
    std::fs::write(path, text + "\n").map_err(|e| file_err(path, e))
}

/// Saves network, optimiser and state into `out/checkpoint` atomically (a fresh folder
/// renamed over the old one).
fn save_checkpoint(
    out: &Path,
    net: &Network,
    optim: &ModuleOptimizer,
    options: &FitOptions,
    state: &RunState,
) -> Result<(), FitError> {
    let tmp = out.join("checkpoint.tmp");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| file_err(&tmp, e))?;
    let p = tmp.join("network.safetensors");
    // Saved from the validation view: a training network's BatchNorm running statistics are
    // only synchronised there (saving the training network itself stores stale ones).
    net.valid()
        .save_into(&mut SafetensorsStore::from_file(&p).overwrite(true))
        .map_err(|e| file_err(&p, e))?;
    let p = tmp.join("optimizer.bpk");
    optim.save(&p).map_err(|e| file_err(&p, e))?;
    write_json(&tmp.join("param_ids.json"), &param_ids(net))?;
    write_json(&tmp.join("options.json"), options)?;
    write_json(&tmp.join("state.json"), state)?;
    let dst = out.join(CHECKPOINT);
    let old = out.join("checkpoint.old");
    let _ = std::fs::remove_dir_all(&old);
    if dst.exists() {
        std::fs::rename(&dst, &old).map_err(|e| file_err(&dst, e))?;
    }
    std::fs::rename(&tmp, &dst).map_err(|e| file_err(&dst, e))?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, FitError> {
    let text = std::fs::read_to_string(path).map_err(|e| file_err(path, e))?;
    serde_json::from_str(&text).map_err(|e| file_err(path, e))
}

fn adam(o: &FitOptions) -> ModuleOptimizer {
    AdamConfig::new()
        .with_epsilon(1e-8)
        .with_weight_decay(Some(WeightDecayConfig::new(o.weight_decay as f32)))
        .init()
}

/// The options the run in `out` was started with, from its checkpoint: what `resume`
/// continues it with, so no flag has to be typed again.
pub fn saved_options(out: &Path) -> Result<FitOptions, FitError> {
    let ck = out.join(CHECKPOINT);
    if !ck.join("options.json").exists() {
        return Err(FitError::Options(format!(
            "{}: no checkpoint to continue (a run's folder holds checkpoint/options.json \
             after its first epoch)",
            out.display()
        )));
    }
    read_json(&ck.join("options.json"))
}

/// A run's network, optimiser and state: fresh, or from `out/checkpoint`.
pub fn start_or_resume(
    out: &Path,
    o: &FitOptions,
    resume: bool,
    device: &Device,
) -> Result<(Network, ModuleOptimizer, RunState), FitError> {
    let ck = out.join(CHECKPOINT);
    if resume && ck.exists() {
        let saved = saved_options(out)?;
        // Only the number of epochs may change (to extend a run).
        if saved
            != (FitOptions {
                epochs: saved.epochs,
                ..o.clone()
            })
        {
            return Err(FitError::Options(format!(
                "{}: the checkpoint was made with other options; resume with the same \
                 options or start a new --out",
                ck.display()
            )));
        }
        let p = ck.join("network.safetensors");
        let mut net = Network::new(&o.config, device);
        net.load_from(&mut SafetensorsStore::from_file(&p))
            .map_err(|e| file_err(&p, e))?;
        let ids: Vec<u64> = read_json(&ck.join("param_ids.json"))?;
        let net = restore_ids(net, &ids).map_err(|e| file_err(&ck, e))?;
        let p = ck.join("optimizer.bpk");
        let optim = adam(o).load(&p).map_err(|e| file_err(&p, e))?;
        let state: RunState = read_json(&ck.join("state.json"))?;
        return Ok((net, optim, state));
    }
    if !resume && ck.exists() {
        return Err(FitError::Options(format!(
            "{} holds a run: pass --resume to continue it, or choose another --out",
            out.display()
        )));
    }
    let net = match &o.init {
        None => Network::new_seeded(&o.config, device, o.seed),
        Some(dir) => {
            let loaded = treeon_model::network::load_weights(dir, device)?;
            // The crop's side shapes no weight: only the rest must match. Weights without
            // the height context grow it (its inputs start at zero weight); weights with it
            // do not shed it.
            // Likewise a hidden colour layer (its output starts at zero).
            // So does the dropout rate (`--dropout` sets it on the loaded layers).
            let same_shapes = treeon_model::network::ModelConfig {
                image_px: o.config.image_px,
                dropout: o.config.dropout,
                height_context: loaded.config.height_context || o.config.height_context,
                colour_hidden: match loaded.config.colour_hidden {
                    0 => o.config.colour_hidden,
                    n => n,
                },
                ..loaded.config.clone()
            };
            if same_shapes != o.config {
                return Err(FitError::Options(format!(
                    "--init {}: its config.json is not the --preset's configuration",
                    dir.display()
                )));
            }
            let grown = |e: treeon_model::network::GrowError| {
                FitError::Options(format!("--init {}: {e}", dir.display()))
            };
            let mut net = loaded.network.with_dropout(o.config.dropout);
            if o.config.height_context && !loaded.config.height_context {
                net = net.grow_height_context(&o.config).map_err(grown)?;
            }
            if o.config.colour_hidden > 0 && loaded.config.colour_hidden == 0 {
                net = net.grow_colour_mlp(&o.config, o.seed).map_err(grown)?;
            }
            net
        }
    };
    Ok((
        net,
        adam(o),
        RunState {
            epoch: 0,
            lr: o.lr,
            best_val: f64::INFINITY,
            epochs_without_improvement: 0,
            seconds: 0.0,
        },
    ))
}

/// One optimisation step; returns the losses (total, parts).
pub fn step(
    net: Network,
    optim: &mut ModuleOptimizer,
    lr: f64,
    batch: &Batch,
    o: &FitOptions,
    perceptual: &Perceptual,
) -> (Network, [f64; 5]) {
    let l = losses(&net, batch, o, perceptual);
    let mut vals = [0.0; 5];
    for (v, p) in vals[1..].iter_mut().zip(&l.parts) {
        *v = scalar(p.clone());
    }
    vals[0] = scalar(l.total.clone());
    let grads = GradientsParams::from_grads(l.total.backward(), &net);
    (optim.step(lr, net, grads), vals)
}

/// What [`fit`] reports per epoch.
pub struct EpochReport<'a> {
    /// The epoch's weights, as validated (what `best/` would hold).
    pub network: &'a Network,
    pub state: RunState,
    pub train: [f64; 5],
    pub val: [f64; 5],
    pub samples_per_s: f64,
}

/// Trains per `o` into `out`; `on_step(done, total, losses)` reports progress within an
/// epoch and `on_epoch` after each.
pub fn fit(
    data: &Path,
    out: &Path,
    o: &FitOptions,
    resume: bool,
    device: &Device,
    on_step: &mut dyn FnMut(usize, usize, &[f64; 5]),
    on_epoch: &mut dyn FnMut(&EpochReport) -> Result<(), FitError>,
) -> Result<RunState, FitError> {
    std::fs::create_dir_all(out).map_err(|e| file_err(out, e))?;
    if matches!(o.perceptual, PerceptualChoice::Lpips(_)) {
        crate::lpips::check_size(o.image_size, o.image_size)?;
    }
    let (mut net, mut optim, mut state) = start_or_resume(out, o, resume, device)?;
    if o.colour_only {
        net = net.colour_head_only();
    }
    // Constants on the device's non-autodiff side: used by the training and the validation
    // passes alike, never optimised, never in a checkpoint.
    let perceptual = o.perceptual.load(&device.clone().without_autodiff())?;
    let (px, pts) = (o.config.image_px, o.config.dsm_points);
    let train = load_part(
        data,
        Part::Train,
        o.test_trees,
        px,
        pts,
        o.train_limit,
        None,
    )?;
    let val = load_part(
        data,
        Part::Validation,
        o.test_trees,
        px,
        pts,
        o.val_limit,
        None,
    )?;
    if train.is_empty() || val.is_empty() {
        return Err(FitError::Options(format!(
            "{} training and {} validation trees: the dataset is too small",
            train.len(),
            val.len()
        )));
    }
    let log = CsvLog::open(out.join("log.csv"), state.epoch)?;
    let eval_device = device.clone().without_autodiff();
    while state.epoch < o.epochs {
        let started = Instant::now();
        let train_means;
        (net, train_means) = train_epoch(
            net,
            &mut optim,
            &state,
            &train,
            o,
            &perceptual,
            device,
            on_step,
        );
        let secs = started.elapsed().as_secs_f64();
        let eval_net = net.clone().valid().to_device(&eval_device);
        let val_losses = validate(&eval_net, &val, o, &perceptual, &eval_device);
        if state.after_validation(val_losses[0], o) {
            let best = out.join("best");
            save_weights(&eval_net, &o.config, &best).map_err(|e| file_err(&best, e))?;
        }
        state.epoch += 1;
        state.seconds += started.elapsed().as_secs_f64();
        let samples_per_s = train.len() as f64 / secs.max(1e-9);
        log.append(&state, samples_per_s, &train_means, &val_losses)?;
        // Before the checkpoint: an epoch whose report fails (its kept weights not written)
        // is trained again on resume.
        on_epoch(&EpochReport {
            network: &eval_net,
            state: state.clone(),
            train: train_means,
            val: val_losses,
            samples_per_s,
        })?;
        save_checkpoint(out, &net, &optim, o, &state)?;
        // The curves so far; a missing font costs the picture, not the run.
        if let Err(e) = crate::plot::plot_log(&log.path, &out.join("log.png")) {
            tracing::warn!("training curves not drawn: {e}");
        }
    }
    Ok(state)
}

/// One pass over the training trees in the epoch's order; returns the network and the
/// mean losses (total, parts).
#[allow(clippy::too_many_arguments)]
fn train_epoch(
    mut net: Network,
    optim: &mut ModuleOptimizer,
    state: &RunState,
    train: &[Tree],
    o: &FitOptions,
    perceptual: &Perceptual,
    device: &Device,
    on_step: &mut dyn FnMut(usize, usize, &[f64; 5]),
) -> (Network, [f64; 5]) {
    let epoch = state.epoch as u64;
    let mut order: Vec<usize> = (0..train.len()).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(mix(o.seed, epoch ^ 0x5EED)));
    let steps = order.len().div_ceil(o.batch);
    let mut sums = [0.0f64; 5];
    for (k, chunk) in order.chunks(o.batch).enumerate() {
        // BatchNorm needs two or more samples per batch in training mode.
        if chunk.len() < 2 {
            continue;
        }
        let trees: Vec<&Tree> = chunk.iter().map(|&i| &train[i]).collect();
        let batch = make_batch(&trees, o, epoch, device);
        let vals;
        (net, vals) = step(net, optim, state.lr, &batch, o, perceptual);
        for (s, v) in sums.iter_mut().zip(vals) {
            *s += v * chunk.len() as f64;
        }
        on_step(k + 1, steps, &vals);
    }
    (net, sums.map(|s| s / train.len() as f64))
}

/// A run's `log.csv`: a header, then one row per epoch (appended, so a resumed run goes on
/// where it stopped).
struct CsvLog {
    path: PathBuf,
}

impl CsvLog {
    const HEADER: &str = "epoch,lr,seconds,samples_per_s,train_total,train_occupancy,train_colour,train_shadow,train_silhouette,val_total,val_occupancy,val_colour,val_shadow,val_silhouette\n";

    /// The log at `path`: a fresh one (its header alone) before the first epoch; on resume
    /// after `done` checkpointed epochs, without the rows of later epochs (trained, logged,
    /// but stopped before their checkpoint: they are trained and logged again).
    fn open(path: PathBuf, done: usize) -> Result<CsvLog, FitError> {
        let err = |e| file_err(&path, e);
        if done == 0 || !path.exists() {
            std::fs::write(&path, Self::HEADER).map_err(err)?;
            return Ok(CsvLog { path });
        }
        let text = std::fs::read_to_string(&path).map_err(err)?;
        let later = |line: &str| {
            line.split(',')
                .next()
                .and_then(|e| e.parse::<usize>().ok())
                .is_some_and(|epoch| epoch > done)
        };
        if text.lines().any(later) {
            let kept: String = text
                .lines()
                .filter(|l| !later(l))
                .flat_map(|l| [l, "\n"])
                .collect();
            std::fs::write(&path, kept).map_err(err)?;
        }
        Ok(CsvLog { path })
    }

    fn append(
        &self,
        state: &RunState,
        samples_per_s: f64,
        train: &[f64; 5],
        val: &[f64; 5],
    ) -> Result<(), FitError> {
        let err = |e| file_err(&self.path, e);
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(&self.path)
            .map_err(err)?;
        let row: Vec<String> = train.iter().chain(val).map(|v| format!("{v:.6}")).collect();
        writeln!(
            f,
            "{},{},{:.1},{:.2},{}",
            state.epoch,
            state.lr,
            state.seconds,
            samples_per_s,
            row.join(",")
        )
        .map_err(err)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_learning_rate_halves_after_patience_epochs_without_a_better_validation() {
        let o = FitOptions {
            lr: 1e-3,
            patience: 2,
            ..FitOptions::default()
        };
        let mut s = RunState {
            epoch: 0,
            lr: o.lr,
            best_val: f64::INFINITY,
            epochs_without_improvement: 0,
            seconds: 0.0,
        };
        let improved: Vec<bool> = [0.5, 0.4, 0.45, 0.41, 0.42, 0.3]
            .iter()
            .map(|&v| s.after_validation(v, &o))
            .collect();
        assert_eq!(improved, [true, true, false, false, false, true]);
        assert_eq!(s.best_val, 0.3);
        assert_eq!(s.lr, 1e-3 * o.lr_factor, "halved once, after 0.45 and 0.41");
        assert_eq!(s.epochs_without_improvement, 0);
    }

    /// Options for a batch of the small generated trees: `q` queries, small inputs.
    fn small_batch_options(q: usize) -> FitOptions {
        FitOptions {
            config: ModelConfig {
                image_px: 32,
                dsm_points: 256,
                ..ModelConfig::small()
            },
            queries: q,
            ..FitOptions::default()
        }
    }

    #[test]
    fn bark_queries_weigh_more_in_the_colour_loss_and_nothing_else_changes() {
        let (_tmp, trees) = crate::data::generated_trees(2, 256);
        let refs: Vec<&Tree> = trees.iter().collect();
        let device = Device::flex();
        let q = 4096;
        let batch = |w: f64| {
            let o = FitOptions {
                near_surface_share: 1.0,
                bark_colour_weight: w,
                ..small_batch_options(q)
            };
            make_batch(&refs, &o, 0, &device)
        };
        let v2 = |t: &Tensor<2>| t.to_data().try_to_vec::<f32>().unwrap();
        let (plain, heavy) = (batch(1.0), batch(10.0));
        assert_eq!(v2(&plain.labels), v2(&heavy.labels));
        assert_eq!(v2(&plain.colour_weights), v2(&plain.labels));
        let (labels, weights) = (v2(&heavy.labels), v2(&heavy.colour_weights));
        let queries = heavy.queries.to_data().try_to_vec::<f32>().unwrap();
        let mut bare = 0;
        for (k, p) in queries.chunks_exact(3).enumerate() {
            let (_, i) = trees[k / q].nearest(&[p[0], p[1], p[2]]);
            let is_bare = trees[k / q].gt_bare_wood[i];
            let want = labels[k] * if is_bare { 10.0 } else { 1.0 };
            assert_eq!(weights[k], want, "query {k}");
            bare += usize::from(is_bare && labels[k] > 0.0);
        }
        let occupied = labels.iter().filter(|l| **l > 0.0).count();
        assert!(
            bare > 0 && bare < occupied / 10,
            "{bare} bare bark of {occupied}"
        );
    }

    #[test]
    fn envelope_queries_lie_in_the_crown_under_its_surface_and_the_rest_stay_as_they_were() {
        let (_tmp, trees) = crate::data::generated_trees(2, 256);
        let refs: Vec<&Tree> = trees.iter().collect();
        let device = Device::flex();
        let q = 1024;
        let batch = |share: f64| {
            let o = FitOptions {
                envelope_share: share,
                ..small_batch_options(q)
            };
            let b = make_batch(&refs, &o, 0, &device);
            b.queries.to_data().try_to_vec::<f32>().unwrap()
        };
        let (plain, inside) = (batch(0.0), batch(0.5));
        let (near, n) = (q / 4, q / 2);
        let envelopes: Vec<HeightEnvelope> =
            trees.iter().map(|t| HeightEnvelope::new(&t.chm)).collect();
        let admitted = |k: usize, qs: &[f32]| {
            let cube = trees[k / q].record.dsm_unit_cube;
            let p = cube.invert([0, 1, 2].map(|d| f64::from(qs[3 * k + d])));
            envelopes[k / q].admits(p.map(|v| v as f32))
        };
        for tree in 0..2 {
            let at = |k: usize| tree * q + k;
            // The queries near the truth are drawn first from the same stream: the same.
            assert_eq!(
                plain[3 * at(0)..3 * at(near)],
                inside[3 * at(0)..3 * at(near)]
            );
            let share = |qs: &[f32], ks: std::ops::Range<usize>| {
                let len = ks.len() as f64;
                ks.filter(|&k| admitted(at(k), qs)).count() as f64 / len
            };
            // Clamped into the cube, a few envelope points can leave it; the Sobol points
            // fall in the envelope as its share of the cube.
            assert!(share(&inside, near..near + n) > 0.97, "tree {tree}");
            assert!(share(&plain, near..near + n) < 0.6, "tree {tree}");
        }
    }

    #[test]
    fn saved_options_are_the_checkpoints_and_a_folder_without_one_is_named() {
        let tmp = tempfile::tempdir().unwrap();
        let err = saved_options(tmp.path()).unwrap_err().to_string();
        assert!(err.contains("no checkpoint to continue"), "{err}");
        assert!(err.contains(&tmp.path().display().to_string()), "{err}");
        let o = FitOptions {
            tau: 0.018,
            weight_decay: 0.0,
            ..FitOptions::default()
        };
        std::fs::create_dir_all(tmp.path().join(CHECKPOINT)).unwrap();
        write_json(&tmp.path().join(CHECKPOINT).join("options.json"), &o).unwrap();
        assert_eq!(saved_options(tmp.path()).unwrap(), o);
    }

    #[test]
    fn the_csv_log_keeps_its_header_and_appends_rows() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("log.csv");
        let state = RunState {
            epoch: 3,
            lr: 5e-4,
            best_val: 0.1,
            epochs_without_improvement: 0,
            seconds: 12.34,
        };
        CsvLog::open(path.clone(), 0)
            .unwrap()
            .append(&state, 7.5, &[0.1; 5], &[0.2; 5])
            .unwrap();
        // Opened again (a resumed run): the header is not written twice.
        CsvLog::open(path.clone(), 3)
            .unwrap()
            .append(
                &RunState {
                    epoch: 4,
                    ..state.clone()
                },
                7.5,
                &[0.1; 5],
                &[0.2; 5],
            )
            .unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3);
        assert_eq!(lines[0].split(',').count(), 14);
        assert_eq!(
            lines[1],
            "3,0.0005,12.3,7.50,0.100000,0.100000,0.100000,0.100000,0.100000,0.200000,0.200000,0.200000,0.200000,0.200000"
        );
        assert!(lines[2].starts_with("4,"));
        // Resumed from the checkpoint of epoch 3 (epoch 4 was logged, not checkpointed):
        // epoch 4's row goes, and its retraining logs it once.
        CsvLog::open(path.clone(), 3)
            .unwrap()
            .append(&RunState { epoch: 4, ..state }, 7.5, &[0.1; 5], &[0.2; 5])
            .unwrap();
        let again = std::fs::read_to_string(&path).unwrap();
        assert_eq!(again, text);
        // A fresh run into the folder (no checkpoint): the header alone.
        CsvLog::open(path.clone(), 0).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), CsvLog::HEADER);
    }
}
