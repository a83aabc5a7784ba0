//! Inference with the TreeON network (paper §3.4): per tile, all trees in batches; query
//! points in the unit cube, coarse to fine (a jittered grid, then the most probable cells
//! split into eight, level by level, so the queries go to the crown and not to the empty
//! space around it); top-K by occupancy probability with K scaled by the DSM's convex-hull volume;
//! back to metres through the DSM's unit cube; densification by voxel resampling; colours
//! from the nearest selected point; normals by local PCA.

use rustc_hash::FxHashMap;
use std::time::Instant;

use burn::prelude::*;
use glam::{DMat3, DVec3, Vec3};
use kiddo::{KdTree, SquaredEuclidean};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::network::{LoadedWeights, ModelConfig, Network};
use crate::{InputSpec, ModelError, ModelInfo, Reconstructor, TreeCloud, TreeInput, UnitCube};

/// How inference samples and keeps points.
#[derive(Debug, Clone, PartialEq)]
pub struct InferenceParams {
    /// Trees per forward pass.
    pub batch: usize,
    /// First-pass queries per tree: a grid of side ⌈∛coarse_queries⌉, one jittered query
    /// per cell.
    pub coarse_queries: usize,
    /// Refinement passes, queries per tree in each: a pass splits the ⌈n / 8⌉ most probable
    /// cells of the previous pass into 2 × 2 × 2 children, one jittered query per child (so
    /// a pass asks 8 × ⌈n / 8⌉ queries at twice the previous resolution).
    pub fine_queries: Vec<usize>,
    /// K = clamp(k_per_volume × hull volume in unit-cube units, k_min, k_max).
    pub k_per_volume: f64,
    pub k_min: usize,
    pub k_max: usize,
    /// Points per cubic metre of crown hull after densification (0: no densification).
    pub density_per_m3: f64,
    /// Neighbours for the PCA normals.
    pub normal_neighbours: usize,
    /// Rows (trees × queries) per decoder pass.
    pub decode_rows: usize,
    /// Keep only query points under the DSM's upper envelope (see [`DsmEnvelope`]), at most
    /// this far above it in unit-cube units; None keeps every query (the paper's top-K).
    pub dsm_envelope_margin: Option<f32>,
    /// Observed crown surface added to each cloud: this many points per selected (top-K)
    /// point, sampled over the DSM's crown cells at their measured heights (coloured like
    /// the densified points, from the nearest selected point). The DSM measures the crown's
    /// top and outline; the network supplies what it cannot see. 0: the network's points
    /// only (the paper's method). Default 0.6 within 5 m, chosen on a selection set
    /// (docs/evaluation.md).
    pub surface_fraction: f32,
    /// With the observed surface: keep only its points within this many metres of a
    /// selected network point (None: all of them). Drops the crown cells far from the crown
    /// the network draws, which cost Chamfer distance (CD 1.7 m² without a gap, 1.0 within
    /// 5 m, on the selection set), and keeps the measured outline the network's crowns fall
    /// short of (their median radius is 18 % under the ground truth's).
    pub surface_gap_m: Option<f32>,
}

impl Default for InferenceParams {
    fn default() -> Self {
        Self {
            batch: 8,
            coarse_queries: COARSE_DEFAULT,
            fine_queries: FINE_DEFAULT.to_vec(),
            k_per_volume: 50_000.0,
            k_min: 5_000,
            k_max: 12_000,
            density_per_m3: 30.0,
            normal_neighbours: 12,
            decode_rows: 16_384,
            dsm_envelope_margin: None,
            surface_fraction: 0.6,
            surface_gap_m: Some(5.0),
        }
    }
}

/// One tree's network inputs (see [`NetworkReconstructor::prepare`]).
#[derive(Debug, Clone)]
pub struct PreparedTree {
    pub id: u64,
    /// `[3, image_px, image_px]` in [0, 1].
    pub image: Vec<f32>,
    /// DSM points in their unit cube.
    pub dsm: Vec<[f32; 3]>,
    /// The DSM points' cube: outputs go back to metres through it.
    pub cube: UnitCube,
    /// The crown's canopy heights in metres, in the frame the cube maps back to (see
    /// [`InferenceParams::surface_fraction`]); None: no surface is added.
    pub surface: Option<crate::HeightPatch>,
}

/// The orthophoto crop resized to `px` as `[3, px, px]` in [0, 1] (the network's input; the
/// trainer feeds its samples through the same function).
pub fn image_data(img: &image::RgbImage, px: usize) -> Vec<f32> {
    let img = image::imageops::resize(
        img,
        px as u32,
        px as u32,
        image::imageops::FilterType::Triangle,
    );
    let mut data = Vec::with_capacity(3 * px * px);
    for ch in 0..3 {
        data.extend(img.pixels().map(|p| p.0[ch] as f32 / 255.0));
    }
    data
}

/// Where one reconstruction's time went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct InferenceTimings {
    /// Input tensors, the encoders and every decoder pass, reading the outputs back.
    pub network_s: f64,
    /// Hull, top-K, back to metres, densification, colours and normals.
    pub post_s: f64,
    pub trees: usize,
}

impl InferenceParams {
    /// Queries per tree over all passes (the first pass is a full grid of side
    /// ⌈∛coarse_queries⌉, each refinement a multiple of 8).
    pub fn query_count(&self) -> usize {
        self.coarse_side().pow(3)
            + self
                .fine_queries
                .iter()
                .map(|n| 8 * n.div_ceil(8))
                .sum::<usize>()
    }

    fn coarse_side(&self) -> usize {
        (self.coarse_queries as f64).cbrt().ceil() as usize
    }

    /// The version of the outputs of weights `weights_version` under these settings:
    /// `<weights>-<settings>`, 8 hex digits of SHA-256 over every setting that changes the
    /// points (all but `batch` and `decode_rows`, which only change how the work is cut),
    /// so that a cache keyed by it never serves a tile made under other settings.
    pub fn version_of(&self, weights_version: &str) -> String {
        use sha2::{Digest, Sha256};
        let outputs = Self {
            batch: 0,
            decode_rows: 0,
            ..self.clone()
        };
        let digest = Sha256::digest(format!("{outputs:?}").as_bytes());
        let hex: String = digest.iter().take(4).map(|b| format!("{b:02x}")).collect();
        format!("{weights_version}-{hex}")
    }
}

/// Which compute backend serves the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum BackendChoice {
    /// wgpu when the adapter is a real GPU, else the CPU.
    #[default]
    Auto,
    Wgpu,
    Cpu,
}

/// The chosen device and how it was chosen (for `/readyz` and `/metrics`).
pub fn choose_device(choice: BackendChoice) -> Result<(Device, String), ModelError> {
    match choice {
        BackendChoice::Cpu => Ok((Device::flex(), "cpu (burn flex)".into())),
        BackendChoice::Wgpu | BackendChoice::Auto => wgpu_device(choice),
    }
}

#[cfg(feature = "wgpu")]
fn wgpu_device(choice: BackendChoice) -> Result<(Device, String), ModelError> {
    use burn::tensor::wgpu::wgpu::DeviceType;
    match Device::wgpu_options()
        .device_kind(DeviceKind::DefaultDevice)
        .init_with_setup()
    {
        Ok((device, setup)) => {
            let info = setup.adapter.get_info();
            let software = info.device_type == DeviceType::Cpu;
            let label = format!(
                "wgpu ({}, {:?}, {:?})",
                info.name, info.device_type, info.backend
            );
            if software && choice == BackendChoice::Auto {
                // A software adapter (Mesa lavapipe) runs 10–60× slower than flex here.
                return Ok((
                    Device::flex(),
                    format!("cpu (burn flex; {label} is a software adapter)"),
                ));
            }
            Ok((device, label))
        }
        Err(e) if choice == BackendChoice::Auto => Ok((
            Device::flex(),
            format!("cpu (burn flex; no wgpu adapter: {e})"),
        )),
        Err(e) => Err(ModelError::Backend(format!("wgpu: {e}"))),
    }
}

#[cfg(not(feature = "wgpu"))]
fn wgpu_device(choice: BackendChoice) -> Result<(Device, String), ModelError> {
    match choice {
        BackendChoice::Wgpu => Err(ModelError::Backend(
            "this build has no wgpu backend (feature `wgpu`)".into(),
        )),
        _ => Ok((Device::flex(), "cpu (burn flex; built without wgpu)".into())),
    }
}

/// The trained network as the reconstruction stage.
pub struct NetworkReconstructor {
    network: Network,
    config: ModelConfig,
    device: Device,
    info: ModelInfo,
    /// The weights' content hash ([`LoadedWeights::version`]).
    weights_version: String,
    params: InferenceParams,
}

impl std::fmt::Debug for NetworkReconstructor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NetworkReconstructor")
            .field("info", &self.info)
            .finish()
    }
}

impl NetworkReconstructor {
    /// Wraps loaded weights; `backend` names the device for reports.
    pub fn new(weights: LoadedWeights, device: Device, backend: String) -> Self {
        let params = InferenceParams::default();
        Self {
            info: ModelInfo {
                name: "treeon-network".into(),
                version: params.version_of(&weights.version),
                is_network: true,
                backend,
            },
            weights_version: weights.version,
            network: weights.network,
            config: weights.config,
            device,
            params,
        }
    }

    /// How it samples and keeps points.
    pub fn params(&self) -> &InferenceParams {
        &self.params
    }

    /// Other inference settings; the model's version follows them.
    pub fn set_params(&mut self, params: InferenceParams) {
        self.info.version = params.version_of(&self.weights_version);
        self.params = params;
    }

    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// [`Reconstructor::reconstruct`], also saying where the time went.
    pub fn reconstruct_timed(
        &self,
        batch: &[TreeInput],
    ) -> Result<(Vec<TreeCloud>, InferenceTimings), ModelError> {
        let mut out = Vec::with_capacity(batch.len());
        for t in batch {
            t.validate()?;
        }
        let mut timings = InferenceTimings::default();
        for chunk in batch.chunks(self.params.batch.max(1)) {
            out.extend(self.chunk(chunk, &mut timings)?);
        }
        Ok((out, timings))
    }

    /// The network's inputs for one tree: the crop resized to `image_px` as `[3, px, px]`
    /// in [0, 1], and `dsm_points` DSM points in their unit cube.
    pub fn prepare(&self, t: &TreeInput) -> Result<PreparedTree, ModelError> {
        let (dsm, cube) = t.dsm_points(self.config.dsm_points);
        if dsm.is_empty() {
            return Err(ModelError::InvalidInput {
                tree: t.id,
                reason: "the crown has no height above ground".into(),
            });
        }
        Ok(PreparedTree {
            id: t.id,
            image: image_data(&t.ortho, self.config.image_px),
            dsm,
            cube,
            surface: (self.params.surface_fraction > 0.0).then(|| t.chm.clone()),
        })
    }

    /// Probabilities and colours of `queries` for trees whose fused latents are `latent`.
    fn decode(
        &self,
        latent: Tensor<2>,
        queries: &[Vec<[f32; 3]>],
    ) -> (Vec<Vec<f32>>, Vec<Vec<[f32; 3]>>) {
        let (b, n) = (queries.len(), queries[0].len());
        // Queries go through the decoder in slices of about `decode_rows` rows (trees ×
        // queries): activations stay in cache instead of streaming [B, N, width] tensors
        // through memory, and the peak memory no longer grows with the query count.
        let per_pass = (self.params.decode_rows / b.max(1)).clamp(1, n.max(1));
        let mut probs: Vec<Vec<f32>> = vec![Vec::with_capacity(n); b];
        let mut cols: Vec<Vec<[f32; 3]>> = vec![Vec::with_capacity(n); b];
        let mut start = 0;
        while start < n {
            let m = per_pass.min(n - start);
            let flat: Vec<f32> = queries
                .iter()
                .flat_map(|q| q[start..start + m].iter().flatten().copied())
                .collect();
            let q = Tensor::<3>::from_data(TensorData::new(flat, [b, m, 3]), &self.device);
            let out = self.network.decode(latent.clone(), q);
            let logits = out
                .logits
                .into_data()
                .try_to_vec::<f32>()
                .unwrap_or_default();
            let rgb = out
                .colours
                .into_data()
                .try_to_vec::<f32>()
                .unwrap_or_default();
            for i in 0..b {
                probs[i].extend(
                    logits[i * m..(i + 1) * m]
                        .iter()
                        .map(|l| 1.0 / (1.0 + (-l).exp())),
                );
                cols[i].extend(
                    rgb[i * m * 3..(i + 1) * m * 3]
                        .chunks_exact(3)
                        .map(|c| [c[0], c[1], c[2]]),
                );
            }
            start += m;
        }
        (probs, cols)
    }

    fn chunk(
        &self,
        trees: &[TreeInput],
        timings: &mut InferenceTimings,
    ) -> Result<Vec<TreeCloud>, ModelError> {
        let start = Instant::now();
        let prepared = trees
            .iter()
            .map(|t| self.prepare(t))
            .collect::<Result<Vec<_>, _>>()?;
        // Preparing the inputs counts as the network's time.
        timings.network_s += start.elapsed().as_secs_f64();
        self.reconstruct_prepared(&prepared, timings)
    }

    /// Reconstructs prepared trees (the trainer's evaluation feeds its samples here).
    pub fn reconstruct_prepared(
        &self,
        trees: &[PreparedTree],
        timings: &mut InferenceTimings,
    ) -> Result<Vec<TreeCloud>, ModelError> {
        let p = &self.params;
        let start = Instant::now();
        let px = self.config.image_px;
        let n = self.config.dsm_points;
        for t in trees {
            if t.dsm.len() != n || t.image.len() != 3 * px * px {
                return Err(ModelError::InvalidInput {
                    tree: t.id,
                    reason: format!(
                        "{} DSM points and {} image values; the network takes {n} and {}",
                        t.dsm.len(),
                        t.image.len(),
                        3 * px * px
                    ),
                });
            }
        }
        let flat: Vec<f32> = trees
            .iter()
            .flat_map(|d| d.dsm.iter().flatten().copied())
            .collect();
        let dsm_t =
            Tensor::<3>::from_data(TensorData::new(flat, [trees.len(), n, 3]), &self.device);
        let data: Vec<f32> = trees.iter().flat_map(|t| t.image.iter().copied()).collect();
        let image = Tensor::<4>::from_data(
            TensorData::new(data, [trees.len(), 3, px, px]),
            &self.device,
        );
        let dsm: Vec<(&Vec<[f32; 3]>, UnitCube)> = trees.iter().map(|t| (&t.dsm, t.cube)).collect();
        let mut rngs: Vec<ChaCha8Rng> = trees
            .iter()
            .map(|t| ChaCha8Rng::seed_from_u64(t.id ^ 0x0071_7565_7279))
            .collect();
        // The encoders run once per tree; every decoder pass shares the latent.
        let latent = self.network.encode(image, dsm_t);
        // Pass 1: the whole grid; then each refinement splits the most probable cells.
        let mut level = CellLevel::grid(p.coarse_side());
        let mut cells: Vec<Vec<[u32; 3]>> = vec![level.all_cells(); trees.len()];
        let mut pools: Vec<Vec<Scored>> = vec![Vec::with_capacity(p.query_count()); trees.len()];
        for pass in 0..=p.fine_queries.len() {
            if pass > 0 {
                let n = p.fine_queries[pass - 1];
                // The previous pass's queries are the last cells.len() of each pool.
                cells = cells
                    .iter()
                    .zip(&pools)
                    .map(|(c, pool)| level.split_best(c, &pool[pool.len() - c.len()..], n))
                    .collect();
                level = level.finer();
            }
            let queries: Vec<Vec<[f32; 3]>> = cells
                .iter()
                .zip(rngs.iter_mut())
                .map(|(c, rng)| level.jittered(c, rng))
                .collect();
            let (prob, col) = self.decode(latent.clone(), &queries);
            for (((pool, q), pr), c) in pools.iter_mut().zip(queries).zip(prob).zip(col) {
                pool.extend(q.into_iter().zip(pr).zip(c).map(|((q, pr), c)| (pr, q, c)));
            }
        }
        let network_done = Instant::now();
        timings.network_s += (network_done - start).as_secs_f64();
        // Post-processing, one tree per task.
        let jobs: Vec<(usize, ChaCha8Rng, Vec<_>)> = rngs
            .into_iter()
            .zip(pools)
            .enumerate()
            .map(|(i, (rng, pool))| (i, rng, pool))
            .collect();
        let out = jobs.into_par_iter().map(|(i, mut rng, mut pool)| {
            let t = &trees[i];
            if let Some(margin) = p.dsm_envelope_margin {
                let envelope = DsmEnvelope::of(dsm[i].0);
                pool.retain(|(_, q, _)| envelope.admits(q, margin));
            }
            let hull = hull_volume(dsm[i].0);
            let k = ((p.k_per_volume * hull) as usize)
                .clamp(p.k_min, p.k_max)
                .min(pool.len());
            pool.select_nth_unstable_by(k.saturating_sub(1), |a, b| b.0.total_cmp(&a.0));
            pool.truncate(k);
            pool.sort_by(|a, b| {
                b.0.total_cmp(&a.0)
                    .then(a.1.partial_cmp(&b.1).unwrap_or(std::cmp::Ordering::Equal))
            });
            let cube = dsm[i].1;
            let metres: Vec<([f32; 3], [f32; 3])> = pool
                .iter()
                .map(|(_, q, c)| (cube.invert(q.map(|v| v as f64)).map(|v| v as f32), *c))
                .collect();
            let hull_m3 = hull * cube.scale.powi(3);
            finish(t.id, &metres, hull_m3, t.surface.as_ref(), p, &mut rng)
        });
        let out: Vec<TreeCloud> = out.collect();
        timings.post_s += network_done.elapsed().as_secs_f64();
        timings.trees += trees.len();
        Ok(out)
    }
}

/// The DSM's upper envelope in the unit cube: a tree lies under its surface model and
/// inside its footprint. From the DSM volume points on a grid of
/// [`DsmEnvelope::CELLS`]² columns: a column's top is the highest DSM point in it and its 8
/// neighbours (the dilation makes up for the volume points' sparse tops and for crown edges
/// that fall between columns); a column with no DSM point within one column is outside.
#[derive(Debug, Clone)]
pub struct DsmEnvelope {
    top: Vec<f32>,
}

impl DsmEnvelope {
    /// Columns per side: about one 1 m DSM cell of a 24 m tree.
    pub const CELLS: usize = 24;

    fn cell(v: f32) -> usize {
        ((v * Self::CELLS as f32).floor().max(0.0) as usize).min(Self::CELLS - 1)
    }

    pub fn of(dsm: &[[f32; 3]]) -> Self {
        let n = Self::CELLS;
        let mut highest = vec![f32::NEG_INFINITY; n * n];
        for q in dsm {
            let c = Self::cell(q[1]) * n + Self::cell(q[0]);
            highest[c] = highest[c].max(q[2]);
        }
        let mut top = vec![f32::NEG_INFINITY; n * n];
        for row in 0..n {
            for col in 0..n {
                for r in row.saturating_sub(1)..(row + 2).min(n) {
                    for c in col.saturating_sub(1)..(col + 2).min(n) {
                        top[row * n + col] = top[row * n + col].max(highest[r * n + c]);
                    }
                }
            }
        }
        Self { top }
    }

    /// Whether `q` is inside the footprint and at most `margin` above the envelope.
    pub fn admits(&self, q: &[f32; 3], margin: f32) -> bool {
        q[2] <= self.top[Self::cell(q[1]) * Self::CELLS + Self::cell(q[0])] + margin
    }
}

/// `side³` points, one uniformly placed in each cell of a grid over the unit cube.
/// A query with its occupancy probability and colour.
type Scored = (f32, [f32; 3], [f32; 3]);

/// The engine's default first pass: a 16³ grid.
pub const COARSE_DEFAULT: usize = 4_096;
/// The engine's default refinements: the best 768 cells of the 16³ grid split (32³
/// resolution where the crown is), then the best 768 of those (64³): 16 384 queries per
/// tree in all. Chosen on the tuning set (`target/tune-data`, seed 3), see
/// docs/benchmarks.md: a third of the 49 152 queries of the scheme before (a 32³ grid plus
/// 16 384 around its best points), and better on every metric there.
pub const FINE_DEFAULT: [usize; 2] = [6_144, 6_144];

/// One resolution of the coarse-to-fine query scheme: cells of side 1 / `res` of the unit
/// cube, addressed by integer coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct CellLevel {
    res: u32,
}

impl CellLevel {
    fn grid(side: usize) -> Self {
        Self {
            res: side.max(1) as u32,
        }
    }

    fn finer(self) -> Self {
        Self { res: self.res * 2 }
    }

    /// Every cell of the level, x fastest.
    fn all_cells(&self) -> Vec<[u32; 3]> {
        let r = self.res;
        (0..r)
            .flat_map(|z| (0..r).flat_map(move |y| (0..r).map(move |x| [x, y, z])))
            .collect()
    }

    /// One uniformly jittered query in each cell.
    fn jittered(&self, cells: &[[u32; 3]], rng: &mut ChaCha8Rng) -> Vec<[f32; 3]> {
        let s = self.res as f32;
        cells
            .iter()
            .map(|c| c.map(|v| (v as f32 + rng.random::<f32>()) / s))
            .collect()
    }

    /// The children (next level) of the ⌈n / 8⌉ cells whose queries `scored` (probability
    /// first, in the order of `cells`) are the most probable; ties keep the lower index.
    fn split_best(&self, cells: &[[u32; 3]], scored: &[Scored], n: usize) -> Vec<[u32; 3]> {
        let keep = n.div_ceil(8).clamp(1, cells.len());
        let mut order: Vec<usize> = (0..cells.len()).collect();
        order.select_nth_unstable_by(keep - 1, |a, b| {
            scored[*b].0.total_cmp(&scored[*a].0).then(a.cmp(b))
        });
        order.truncate(keep);
        order.sort_unstable();
        order
            .into_iter()
            .flat_map(|i| {
                let [x, y, z] = cells[i];
                (0..8u32).map(move |k| [2 * x + (k & 1), 2 * y + (k >> 1 & 1), 2 * z + (k >> 2)])
            })
            .collect()
    }
}

/// Volume of the convex hull of the points (in their units cubed); 0 when degenerate.
pub fn hull_volume(pts: &[[f32; 3]]) -> f64 {
    let v: Vec<Vec<f64>> = pts
        .iter()
        .map(|p| p.iter().map(|c| *c as f64).collect())
        .collect();
    chull::ConvexHull::try_new(&v, 1e-9, None)
        .map(|h| h.volume())
        .unwrap_or(0.0)
        .abs()
}

/// Densifies the selected points to `density_per_m3` over the hull (voxel resampling),
/// adds the observed surface ([`InferenceParams::surface_fraction`]), inherits colours
/// from the nearest selected point and estimates normals by PCA.
fn finish(
    id: u64,
    pts: &[([f32; 3], [f32; 3])],
    hull_m3: f64,
    surface: Option<&crate::HeightPatch>,
    p: &InferenceParams,
    rng: &mut ChaCha8Rng,
) -> TreeCloud {
    let mut tree: KdTree<f32, 3> = KdTree::with_capacity(pts.len().max(1));
    for (i, (q, _)) in pts.iter().enumerate() {
        tree.add(q, i as u64);
    }
    let mut positions: Vec<[f32; 3]> = pts.iter().map(|p| p.0).collect();
    // The nearest selected point of each point added by densification.
    let mut dense_sources: Vec<usize> = Vec::new();
    // Voxels of the size that gives one point per voxel over the hull at the selected
    // density, and the selected points in each.
    let voxel = (hull_m3.max(1e-6) / pts.len().max(1) as f64).cbrt() as f32;
    let mut occupied: FxHashMap<[i32; 3], Vec<u32>> = FxHashMap::default();
    for (i, q) in positions.iter().enumerate() {
        occupied
            .entry(q.map(|v| (v / voxel).floor() as i32))
            .or_default()
            .push(i as u32);
    }
    let target = (p.density_per_m3 * hull_m3) as usize;
    if p.density_per_m3 > 0.0 && target > positions.len() && !positions.is_empty() {
        // Each occupied voxel gets extra points uniformly inside it (as many each, the
        // first voxels in key order one more); each takes its nearest selected point's
        // colour and normal (below).
        let mut keys: Vec<[i32; 3]> = occupied.keys().copied().collect();
        keys.sort_unstable();
        let extra = target - positions.len();
        let (each, rest) = (extra / keys.len(), extra % keys.len());
        let mut spans = Vec::with_capacity(keys.len());
        for (j, cell) in keys.iter().enumerate() {
            let n = each + usize::from(j < rest);
            spans.push((*cell, positions.len(), n));
            for _ in 0..n {
                positions.push([0, 1, 2].map(|a| (cell[a] as f32 + rng.random::<f32>()) * voxel));
            }
        }
        let positions = &positions;
        let per_voxel: Vec<Vec<usize>> = spans
            .par_iter()
            .map(|&(cell, start, n)| {
                let near = VoxelCandidates::around(cell, &occupied);
                positions[start..start + n]
                    .iter()
                    .map(|q| {
                        near.nearest(q, pts, voxel).unwrap_or_else(|| {
                            tree.nearest_one::<SquaredEuclidean>(q).item as usize
                        })
                    })
                    .collect()
            })
            .collect();
        dense_sources = per_voxel.into_iter().flatten().collect();
    }
    // The observed surface (the 2.5D surface over the crown cells), as many points per
    // selected point as asked (so served and evaluated clouds hold the same share whatever
    // the densification), each with its nearest selected point for colour and normal; with
    // a gap, only those within it of a selected point.
    let mut surface_sources: Vec<usize> = Vec::new();
    if let Some(patch) = surface.filter(|_| p.surface_fraction > 0.0 && !pts.is_empty()) {
        let n = (p.surface_fraction * pts.len() as f32).round() as usize;
        let g2 = p.surface_gap_m.map_or(f32::INFINITY, |g| g * g);
        let kept: Vec<([f32; 3], usize)> = patch
            .surface_points(n, rng)
            .into_par_iter()
            .filter_map(|q| {
                let near = tree.nearest_one::<SquaredEuclidean>(&q);
                (near.distance <= g2).then_some((q, near.item as usize))
            })
            .collect();
        for (q, src) in kept {
            positions.push(q);
            surface_sources.push(src);
        }
    }
    // Normals by PCA over each selected point's neighbourhood — the selected points within
    // one voxel side, or its `normal_neighbours` nearest where fewer than half that many lie
    // so close
    // — and every point, selected or added by densification, takes the colour and normal of
    // its nearest selected point (for a selected point: its own), which is the PCA of
    // nearly the same neighbourhood at a fraction of the cost of one PCA per output point.
    // The radius neighbourhoods come exactly from the 27 voxels around a point's voxel, at
    // a fraction of a k-d tree k-nearest query's cost. The loops run in parallel: a tile
    // often holds one or two trees, and the trees' own parallelism would leave a core idle.
    let k = p.normal_neighbours.max(3);
    let per_voxel: Vec<Vec<(u32, Vec3)>> = occupied
        .par_iter()
        .map(|(cell, members)| {
            let near = VoxelCandidates::around(*cell, &occupied);
            members
                .iter()
                .map(|&i| {
                    let q = pts[i as usize].0;
                    let close = near.within(&q, pts, voxel).map(|j| pts[j].0);
                    let n = pca_normal_of_at_least(close, Vec3::from_array(q), k / 2)
                        .unwrap_or_else(|| {
                            let nn = tree.nearest_n::<SquaredEuclidean>(&q, k);
                            pca_normal(
                                nn.iter().map(|n| pts[n.item as usize].0),
                                Vec3::from_array(q),
                            )
                        });
                    (i, n)
                })
                .collect()
        })
        .collect();
    let mut normals = vec![Vec3::Z; pts.len()];
    for (i, n) in per_voxel.into_iter().flatten() {
        normals[i as usize] = n;
    }
    let mut cloud = TreeCloud {
        id,
        ..Default::default()
    };
    let sources = dense_sources.iter().chain(&surface_sources);
    for (q, src) in positions.iter().zip((0..pts.len()).chain(sources.copied())) {
        let colour = pts[src]
            .1
            .map(|c| (c * 255.0 + 0.5).clamp(0.0, 255.0) as u8);
        cloud.push_point(Vec3::from_array(*q), colour, normals[src]);
    }
    cloud
}

/// The selected points of the 27 voxels around one voxel: for a query inside that voxel,
/// one of them within a voxel's side is the nearest of all selected points (any point
/// outside those voxels is farther than that along some axis). Gathered once per voxel,
/// for the ~10–20 points densification adds to it: a few dozen distance tests each instead
/// of a k-d tree query from the root (kiddo: ~320 ns each, 80 000 per tree; measured 2.5×
/// slower than this on the cold tiles of `make bench-cold`).
struct VoxelCandidates(Vec<u32>);

impl VoxelCandidates {
    fn around(cell: [i32; 3], occupied: &FxHashMap<[i32; 3], Vec<u32>>) -> Self {
        let mut out = Vec::new();
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    if let Some(list) = occupied.get(&[cell[0] + dx, cell[1] + dy, cell[2] + dz]) {
                        out.extend_from_slice(list);
                    }
                }
            }
        }
        Self(out)
    }

    /// The candidates within `radius` (at most a voxel's side) of `q`: all selected points
    /// that close.
    fn within<'a>(
        &'a self,
        q: &'a [f32; 3],
        pts: &'a [([f32; 3], [f32; 3])],
        radius: f32,
    ) -> impl Iterator<Item = usize> + Clone + 'a {
        self.0.iter().map(|&i| i as usize).filter(move |&i| {
            let p = pts[i].0;
            (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2) <= radius * radius
        })
    }

    /// The nearest candidate to `q` (the lower index on a tie) if it lies within `voxel`;
    /// None: the answer may lie farther out.
    fn nearest(&self, q: &[f32; 3], pts: &[([f32; 3], [f32; 3])], voxel: f32) -> Option<usize> {
        let mut best = (f32::INFINITY, usize::MAX);
        for &i in &self.0 {
            let p = pts[i as usize].0;
            let d = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
            if d < best.0 || (d == best.0 && (i as usize) < best.1) {
                best = (d, i as usize);
            }
        }
        (best.0 <= voxel * voxel).then_some(best.1)
    }
}

/// The normal of a neighbourhood: the eigenvector of the smallest eigenvalue of its
/// covariance, turned to point away from the crown's axis (outwards) and upwards.
fn pca_normal(neighbours: impl Iterator<Item = [f32; 3]>, at: Vec3) -> Vec3 {
    pca_normal_of_at_least(neighbours, at, 0).unwrap_or(Vec3::Z)
}

/// [`pca_normal`] when the neighbourhood has at least `min` points; None otherwise.
fn pca_normal_of_at_least(
    neighbours: impl Iterator<Item = [f32; 3]>,
    at: Vec3,
    min: usize,
) -> Option<Vec3> {
    // One pass, no allocation: the covariance from the sums of the offsets from `at` (small
    // numbers in f64, so subtracting the mean's outer product loses nothing that matters).
    let origin = at.as_dvec3();
    let (mut n, mut sum, mut outer) = (0usize, DVec3::ZERO, DMat3::ZERO);
    for p in neighbours {
        let d = DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64) - origin;
        n += 1;
        sum += d;
        outer += DMat3::from_cols(d * d.x, d * d.y, d * d.z);
    }
    let mean = sum / n.max(1) as f64;
    let cov = outer - DMat3::from_cols(mean * mean.x, mean * mean.y, mean * mean.z) * n as f64;
    if n < min {
        return None;
    }
    let v = smallest_eigenvector(cov);
    let outward = DVec3::new(at.x as f64, at.y as f64, 0.5).normalize_or(DVec3::Z);
    Some(if v.dot(outward) < 0.0 { -v } else { v }.as_vec3())
}

/// The eigenvector of a symmetric 3 × 3 matrix's smallest eigenvalue: the eigenvalue in
/// closed form (the trigonometric solution of the characteristic cubic), the vector as the
/// longest cross product of two rows of A − λI; power iteration where that is degenerate
/// (two equal small eigenvalues). Written here because glam has no eigen-solver and a full
/// linear-algebra crate is a heavy dependency for one 3 × 3 problem.
fn smallest_eigenvector(a: DMat3) -> DVec3 {
    let (a11, a22, a33) = (a.x_axis.x, a.y_axis.y, a.z_axis.z);
    let (a12, a13, a23) = (a.y_axis.x, a.z_axis.x, a.z_axis.y);
    let off = a12 * a12 + a13 * a13 + a23 * a23;
    let q = (a11 + a22 + a33) / 3.0;
    let p = (((a11 - q).powi(2) + (a22 - q).powi(2) + (a33 - q).powi(2) + 2.0 * off) / 6.0).sqrt();
    if p > 1e-300 {
        let b = (a - DMat3::from_diagonal(DVec3::splat(q))) * (1.0 / p);
        let r = (b.determinant() / 2.0).clamp(-1.0, 1.0);
        let phi = r.acos() / 3.0;
        let smallest = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
        let m = a - DMat3::from_diagonal(DVec3::splat(smallest));
        // Rows of the symmetric m are its columns.
        let (r0, r1, r2) = (m.x_axis, m.y_axis, m.z_axis);
        let candidates = [r0.cross(r1), r0.cross(r2), r1.cross(r2)];
        let best = candidates
            .into_iter()
            .max_by(|u, v| u.length_squared().total_cmp(&v.length_squared()))
            .unwrap_or(DVec3::ZERO);
        let scale = (a11.abs() + a22.abs() + a33.abs()).max(1e-300);
        if best.length_squared() > 1e-18 * scale.powi(4) {
            return best.normalize();
        }
    }
    power_smallest_eigenvector(a)
}

/// [`smallest_eigenvector`] by power iteration on (tr(A)·I − A).
fn power_smallest_eigenvector(a: DMat3) -> DVec3 {
    let shift = a.x_axis.x + a.y_axis.y + a.z_axis.z + 1e-12;
    let b = DMat3::from_diagonal(DVec3::splat(shift)) - a;
    let mut v = DVec3::new(0.577, 0.577, 0.578);
    for _ in 0..32 {
        let w = b * v;
        let len = w.length();
        if len < 1e-18 {
            return DVec3::Z;
        }
        v = w / len;
    }
    v
}

impl Reconstructor for NetworkReconstructor {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn input_spec(&self) -> InputSpec {
        InputSpec::default()
    }

    fn reconstruct(&self, batch: &[TreeInput]) -> Result<Vec<TreeCloud>, ModelError> {
        Ok(self.reconstruct_timed(batch)?.0)
    }

    fn reconstruct_split(
        &self,
        batch: &[TreeInput],
    ) -> Result<(Vec<TreeCloud>, std::time::Duration), ModelError> {
        let (clouds, t) = self.reconstruct_timed(batch)?;
        Ok((
            clouds,
            std::time::Duration::from_secs_f64(t.post_s.max(0.0)),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::Network;

    fn tiny() -> ModelConfig {
        ModelConfig {
            dsm_points: 200,
            decoder: vec![16, 8],
            ..ModelConfig::tiny()
        }
    }

    fn tree(id: u64) -> TreeInput {
        crate::fixtures::crown(
            id,
            3.5,
            9.0,
            crate::fixtures::CrownShape::Cone,
            [50, 110, 40],
        )
    }

    fn engine() -> NetworkReconstructor {
        let device = Device::flex();
        let c = tiny();
        let network = Network::new(&c, &device);
        let weights = LoadedWeights {
            network,
            config: c,
            version: "test".into(),
        };
        let mut e = NetworkReconstructor::new(weights, device, "cpu".into());
        e.set_params(InferenceParams {
            coarse_queries: 4096,
            fine_queries: vec![2048],
            k_min: 500,
            k_max: 1500,
            density_per_m3: 10.0,
            surface_fraction: 0.0,
            ..InferenceParams::default()
        });
        e
    }

    #[test]
    fn clouds_stay_in_the_dsm_cube_with_unit_normals() {
        let e = engine();
        let out = e.reconstruct(&[tree(1), tree(2), tree(3)]).unwrap();
        assert_eq!(out.len(), 3);
        for c in &out {
            assert!(c.len() >= 500, "{}", c.len());
            assert_eq!(c.colours.len(), c.len());
            for (p, n) in c.positions.iter().zip(&c.normals) {
                // The DSM cube: x, y within the crown (3.5 m) plus a voxel, z within 0–9 m.
                assert!(
                    p[0].abs() <= 5.5 && p[1].abs() <= 5.5 && p[2] >= -1.0 && p[2] <= 10.5,
                    "{p:?}"
                );
                assert!((Vec3::from_array(*n).length() - 1.0).abs() < 1e-3);
            }
        }
        assert_eq!(out[0].id, 1);
    }

    #[test]
    fn the_surface_fraction_adds_points_on_the_measured_crown_top() {
        let mut e = engine();
        // Without densification the plain cloud is the K selected points.
        e.params.density_per_m3 = 0.0;
        e.params.surface_gap_m = None;
        let plain = e.reconstruct(&[tree(1)]).unwrap().remove(0);
        e.params.surface_fraction = 0.5;
        let fused = e.reconstruct(&[tree(1)]).unwrap().remove(0);
        let n = plain.len();
        assert_eq!(fused.len(), n + (0.5 * n as f32).round() as usize);
        // The network's part is unchanged; every added point lies over a crown cell of the
        // CHM, at that cell's height.
        assert_eq!(&fused.positions[..n], &plain.positions[..]);
        let t = tree(1);
        let chm = &t.chm;
        for q in &fused.positions[n..] {
            let col = ((q[0] - chm.origin[0]) / chm.cell_m).floor() as usize;
            let row = ((chm.origin[1] - q[1]) / chm.cell_m).floor() as usize;
            let i = row * chm.width + col;
            assert!(chm.crown[i], "{q:?} outside the crown");
            let h = chm.heights[i];
            assert!((q[2] - h).abs() < 1e-6 && h > 0.0, "{q:?} vs {h}");
        }
    }

    #[test]
    fn the_surface_gap_keeps_only_observed_points_near_the_network_cloud() {
        let mut e = engine();
        e.params.surface_fraction = 0.5;
        e.params.surface_gap_m = None;
        let all = e.reconstruct(&[tree(1)]).unwrap().remove(0);
        e.params.surface_gap_m = Some(0.2);
        let near = e.reconstruct(&[tree(1)]).unwrap().remove(0);
        e.params.surface_fraction = 0.0;
        let plain = e.reconstruct(&[tree(1)]).unwrap().remove(0);
        let n = plain.len();
        assert_eq!(&near.positions[..n], &plain.positions[..]);
        assert!(near.len() < all.len(), "{} of {}", near.len(), all.len());
        // Every observed point kept lies within the gap of the network's cloud.
        for q in &near.positions[n..] {
            let d2 = plain
                .positions
                .iter()
                .map(|p| (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f32>())
                .fold(f32::INFINITY, f32::min);
            assert!(d2 <= 0.2 * 0.2 + 1e-6, "{q:?} at {} m", d2.sqrt());
        }
    }

    #[test]
    fn the_version_follows_the_settings_that_change_the_points() {
        let mut e = engine();
        let v = e.info().version.clone();
        assert!(
            v.starts_with("test-") && v.len() == "test-".len() + 8,
            "{v}"
        );
        // How the work is cut changes nothing.
        e.set_params(InferenceParams {
            batch: 3,
            decode_rows: 1000,
            ..e.params().clone()
        });
        assert_eq!(e.info().version, v);
        // Any setting that changes the points changes the version.
        e.set_params(InferenceParams {
            k_max: 1499,
            ..e.params().clone()
        });
        assert_ne!(e.info().version, v);
        e.set_params(InferenceParams {
            k_max: 1500,
            surface_gap_m: Some(1.0),
            ..e.params().clone()
        });
        assert_ne!(e.info().version, v);
    }

    #[test]
    fn top_k_follows_the_hull_volume() {
        // Without densification a tree keeps exactly K = clamp(k_per_volume × hull, k_min,
        // k_max) points, K growing with the DSM hull's volume (unit-cube units).
        let mut e = engine();
        e.params.density_per_m3 = 0.0;
        e.params.k_per_volume = 5_000.0;
        e.params.k_min = 100;
        e.params.k_max = 5_000;
        let t = tree(4);
        let prepared = e.prepare(&t).unwrap();
        let hull = hull_volume(&prepared.dsm);
        assert!(hull > 0.01, "{hull}");
        let want = ((5_000.0 * hull) as usize).clamp(100, 5_000);
        let out = e.reconstruct(&[t]).unwrap();
        assert_eq!(out[0].len(), want);
        e.params.k_max = 150;
        assert_eq!(e.reconstruct(&[tree(4)]).unwrap()[0].len(), 150);
    }

    #[test]
    fn deterministic_and_independent_of_batching() {
        let mut e = engine();
        let a = e.reconstruct(&[tree(7)]).unwrap();
        e.params.batch = 2;
        let b = e.reconstruct(&[tree(8), tree(7)]).unwrap();
        assert_eq!(a[0].positions, b[1].positions);
    }

    #[test]
    fn the_dsm_envelope_keeps_the_crown_and_drops_what_floats_or_strays() {
        // A column of DSM points up to 0.5 at x, y ∈ [0.4, 0.6).
        let mut dsm: Vec<[f32; 3]> = vec![];
        for x in 0..20 {
            for y in 0..20 {
                for z in [0.0, 0.25, 0.5] {
                    dsm.push([0.4 + 0.01 * x as f32, 0.4 + 0.01 * y as f32, z]);
                }
            }
        }
        let e = DsmEnvelope::of(&dsm);
        assert!(e.admits(&[0.5, 0.5, 0.3], 0.0));
        assert!(e.admits(&[0.5, 0.5, 0.51], 0.02));
        assert!(!e.admits(&[0.5, 0.5, 0.6], 0.02), "above the surface");
        assert!(!e.admits(&[0.1, 0.9, 0.1], 0.02), "outside the footprint");
        // The footprint covers columns 9..=14: column 15 is still in (dilation), 16 not.
        let centre = |c: f32| (c + 0.5) / DsmEnvelope::CELLS as f32;
        assert!(e.admits(&[centre(14.0), 0.5, 0.2], 0.0));
        assert!(e.admits(&[centre(15.0), 0.5, 0.2], 0.0));
        assert!(!e.admits(&[centre(16.0), 0.5, 0.2], 0.0));
        // Every DSM point is under the envelope it makes.
        assert!(dsm.iter().all(|q| e.admits(q, 0.0)));
    }

    #[test]
    fn refinement_splits_the_most_probable_cells_into_their_children() {
        let level = CellLevel::grid(4);
        let cells = level.all_cells();
        assert_eq!(cells.len(), 64);
        assert_eq!(cells[1], [1, 0, 0]);
        assert_eq!(cells[4], [0, 1, 0]);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let q = level.jittered(&cells, &mut rng);
        for (c, q) in cells.iter().zip(&q) {
            for a in 0..3 {
                assert!(q[a] >= c[a] as f32 / 4.0 && q[a] < (c[a] + 1) as f32 / 4.0);
            }
        }
        // Probable: the cells with z = 3 (the crown's top), most of all x = 0 there.
        let scored: Vec<(f32, [f32; 3], [f32; 3])> = cells
            .iter()
            .zip(&q)
            .map(|(c, q)| {
                let p = if c[2] == 3 {
                    0.5 + 0.1 * (c[0] == 0) as u8 as f32
                } else {
                    0.01
                };
                (p, *q, [0.0; 3])
            })
            .collect();
        // 30 queries → the 4 best cells (x = 0, z = 3) → 32 children at resolution 8.
        let children = level.split_best(&cells, &scored, 30);
        assert_eq!(children.len(), 32);
        let finer = level.finer();
        assert_eq!(finer.res, 8);
        for ch in &children {
            assert!(ch[0] <= 1 && ch[2] >= 6, "{ch:?}");
        }
        let mut uniq = children.clone();
        uniq.sort();
        uniq.dedup();
        assert_eq!(uniq.len(), 32, "every child once");
        // Asking for more than there are: every cell, each split.
        assert_eq!(level.split_best(&cells, &scored, 10_000).len(), 64 * 8);
        // The engine's query count adds the refinements as multiples of 8.
        let p = InferenceParams {
            coarse_queries: 4096,
            fine_queries: vec![30, 16],
            ..InferenceParams::default()
        };
        assert_eq!(p.query_count(), 4096 + 32 + 16);
    }

    #[test]
    fn closed_form_eigenvectors_match_power_iteration() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..500 {
            // Covariances of random anisotropic point sets.
            let axes = DMat3::from_cols(
                DVec3::new(rng.random(), rng.random(), rng.random()),
                DVec3::new(rng.random(), rng.random(), rng.random()),
                DVec3::new(rng.random(), rng.random(), rng.random()),
            );
            let scale = DMat3::from_diagonal(DVec3::new(4.0, 1.0, 0.05));
            let l = axes * scale;
            let a = l * l.transpose();
            let fast = smallest_eigenvector(a);
            let slow = power_smallest_eigenvector(a);
            assert!((fast.length() - 1.0).abs() < 1e-9);
            // The same axis (up to sign), and A v = λ v with λ the smallest Rayleigh quotient.
            let lambda = fast.dot(a * fast);
            assert!((a * fast - fast * lambda).length() < 1e-6 * a.x_axis.length().max(1.0));
            assert!(
                lambda <= slow.dot(a * slow) + 1e-9,
                "{lambda} vs {}",
                slow.dot(a * slow)
            );
        }
        // Degenerate: a diagonal matrix, and two equal small eigenvalues.
        let d = smallest_eigenvector(DMat3::from_diagonal(DVec3::new(3.0, 1.0, 2.0)));
        assert!(d.y.abs() > 0.999, "{d:?}");
        let e = smallest_eigenvector(DMat3::from_diagonal(DVec3::new(1.0, 1.0, 5.0)));
        assert!(e.z.abs() < 1e-6 && (e.length() - 1.0).abs() < 1e-9, "{e:?}");
    }

    #[test]
    fn voxel_candidates_give_the_nearest_selected_point() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let pts: Vec<([f32; 3], [f32; 3])> = (0..600)
            .map(|_| {
                (
                    [rng.random(), rng.random(), rng.random::<f32>() * 0.5],
                    [0.0; 3],
                )
            })
            .collect();
        let voxel = 0.08f32;
        let mut occupied: FxHashMap<[i32; 3], Vec<u32>> = FxHashMap::default();
        for (i, (q, _)) in pts.iter().enumerate() {
            occupied
                .entry(q.map(|v| (v / voxel).floor() as i32))
                .or_default()
                .push(i as u32);
        }
        let brute = |q: &[f32; 3]| {
            let d = |i: usize| {
                let p = pts[i].0;
                (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)
            };
            (0..pts.len())
                .min_by(|a, b| d(*a).total_cmp(&d(*b)))
                .unwrap()
        };
        let (mut answered, mut tested) = (0, 0);
        for (cell, _) in occupied.iter() {
            let near = VoxelCandidates::around(*cell, &occupied);
            for _ in 0..5 {
                let q = [0, 1, 2].map(|a| (cell[a] as f32 + rng.random::<f32>()) * voxel);
                tested += 1;
                if let Some(i) = near.nearest(&q, &pts, voxel) {
                    answered += 1;
                    assert_eq!(i, brute(&q), "{q:?}");
                }
                // Within: exactly the points that close.
                let r = voxel * 0.9;
                let mut got: Vec<usize> = near.within(&q, &pts, r).collect();
                got.sort_unstable();
                let want: Vec<usize> = (0..pts.len())
                    .filter(|&i| {
                        let p = pts[i].0;
                        (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)
                            <= r * r
                    })
                    .collect();
                assert_eq!(got, want);
            }
        }
        // Most queries are answered without the k-d tree.
        assert!(answered * 10 > tested * 7, "{answered} of {tested}");
    }

    #[test]
    fn eigenvector_of_a_plane() {
        // Points on z = 0: the normal is ±z.
        let pts = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.5, 0.2, 0.0],
        ];
        let n = pca_normal(pts.into_iter(), Vec3::new(0.0, 0.0, 1.0));
        assert!(n.z > 0.999, "{n:?}");
    }
}
