//! Inference with the TreeON network (paper §3.4): per tile, all trees in batches; query
//! points in the unit cube, coarse to fine (a jittered grid, then the most probable cells
//! split into eight, level by level, so the queries go to the crown and not to the empty
//! space around it); top-K by occupancy probability with K scaled by the DSM's convex-hull volume;
//! back to metres through the DSM's unit cube; densification by voxel resampling; colours
//! from the nearest selected point; normals by local PCA.

mod params;
mod post;
mod queries;
mod settings;
mod symmetry;
mod trunk;

use std::time::Instant;

use burn::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

pub use params::{BackendChoice, InferenceParams, choose_device};
use post::finish;
pub use post::hull_volume;
pub use queries::DsmEnvelope;
pub use queries::HeightEnvelope;
use queries::{CellLevel, Scored, spread_top_k};
pub use settings::{InferenceSettings, SETTINGS_FILE, SettingsError};
use symmetry::{SYMMETRIES, Symmetry, Turned};

use crate::local::{ImageFrame, LocalBatch, LocalGeometry, TAPS};
use crate::network::{Encoded, LoadedWeights, LocalInputs, ModelConfig, Network, WeightsError};
use crate::{
    HeightPatch, InputSpec, ModelError, ModelInfo, Reconstructor, TreeCloud, TreeInput, UnitCube,
};

/// The local inputs of `queries` (one slice per tree, all of one length) for a network of
/// shape `config` (the trainer builds its batches with it too).
pub fn local_inputs(
    config: &ModelConfig,
    geometry: &[LocalGeometry],
    queries: &[&[[f32; 3]]],
    device: &Device,
) -> LocalInputs {
    let (b, n) = (queries.len(), queries.first().map_or(0, |q| q.len()));
    let side = if config.pixel_features {
        config.pixel_map_side()
    } else {
        0
    };
    let mut batch = LocalBatch::default();
    for (g, q) in geometry.iter().zip(queries) {
        batch.push(g, q, side, config.height_context);
    }
    let heights = config.height_features.then(|| {
        Tensor::<3>::from_data(
            TensorData::new(batch.heights, [b, n, config.height_dims()]),
            device,
        )
    });
    let taps = config.pixel_features.then(|| {
        (
            Tensor::<2, Int>::from_data(TensorData::new(batch.taps, [b, n * TAPS]), device),
            Tensor::<3>::from_data(TensorData::new(batch.weights, [b, n, TAPS]), device),
        )
    });
    LocalInputs { heights, taps }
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
    /// Where the orthophoto crop lies in the frame the cube maps back to.
    pub image_frame: ImageFrame,
    /// The crown's canopy heights in metres, in that frame: the local features, the height
    /// envelope and the observed surface come from it. Private (nothing outside the engine
    /// reads it), so the envelope built from it cannot go stale.
    chm: HeightPatch,
    /// The height envelope of `chm`: where the network is asked and what the cloud keeps.
    /// Built here whatever the settings: one pass over the patch's cells.
    envelope: HeightEnvelope,
    /// Where the trunk is taken to stand ([`queries::crown_centre`] of `chm`): the stem's
    /// queries and the trunk step both stand on it.
    stem_centre: [f32; 2],
}

impl PreparedTree {
    /// The inputs of tree `id`; a malformed height patch (see [`HeightPatch::validate`]) is
    /// refused here, so every tree the engine holds has cells to ask under.
    pub fn new(
        id: u64,
        image: Vec<f32>,
        dsm: Vec<[f32; 3]>,
        cube: UnitCube,
        chm: HeightPatch,
        image_frame: ImageFrame,
    ) -> Result<Self, ModelError> {
        chm.validate()
            .map_err(|reason| ModelError::InvalidInput { tree: id, reason })?;
        let envelope = HeightEnvelope::new(&chm);
        let stem_centre = queries::crown_centre(&chm);
        Ok(Self {
            id,
            image,
            dsm,
            cube,
            image_frame,
            chm,
            envelope,
            stem_centre,
        })
    }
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

/// A `[3, px, px]` image in [0, 1] (the network's input) back as 8-bit RGB.
pub fn image_from_data(data: &[f32], px: usize) -> image::RgbImage {
    let n = px * px;
    image::RgbImage::from_fn(px as u32, px as u32, |x, y| {
        let i = y as usize * px + x as usize;
        image::Rgb([0, 1, 2].map(|k| (data[k * n + i] * 255.0).round().clamp(0.0, 255.0) as u8))
    })
}

/// Where one reconstruction's time went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct InferenceTimings {
    /// Input tensors, the encoders and every decoder pass, reading the outputs back.
    pub network_s: f64,
    /// Hull, top-K, back to metres, densification, colours and normals.
    pub post_s: f64,
    pub trees: usize,
    /// Queries the network answered (padding included), over all trees, once per view.
    pub queries: usize,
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

    /// The network of the weights folder `dir` (`config.json`, `model.safetensors`), with
    /// the folder's own inference settings over the engine's defaults where it has them
    /// (`inference.json`, [`InferenceSettings`]).
    pub fn load(
        dir: &std::path::Path,
        device: Device,
        backend: String,
    ) -> Result<Self, WeightsError> {
        // The settings first: a bad file fails before the weights are read.
        let params = InferenceSettings::read_over(dir, &InferenceParams::default())?;
        let weights = crate::network::load_weights(dir, &device)?;
        let mut network = Self::new(weights, device, backend);
        network.set_params(params);
        Ok(network)
    }

    /// The network's FLOPs per tree at its own crop size and DSM point count.
    pub fn flops(&self) -> crate::network::FlopCount {
        self.network
            .flops(self.config.image_px, self.config.dsm_points)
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
    /// `t` must have passed [`TreeInput::validate`] (the DSM points are drawn from its
    /// height patch), as every tree of `reconstruct_timed` has.
    fn prepare(&self, t: &TreeInput) -> Result<PreparedTree, ModelError> {
        let (dsm, cube) = t.dsm_points(self.config.dsm_points);
        if dsm.is_empty() {
            return Err(ModelError::InvalidInput {
                tree: t.id,
                reason: "the crown has no height above ground".into(),
            });
        }
        PreparedTree::new(
            t.id,
            image_data(&t.ortho, self.config.image_px),
            dsm,
            cube,
            t.chm.clone(),
            ImageFrame::centred(t.ortho_half_extent_m),
        )
    }

    /// Probabilities and colours of `queries` for trees encoded as `enc`, with their local
    /// geometry (one per tree) when the network is locally conditioned.
    fn decode(
        &self,
        enc: &Encoded,
        queries: &[Vec<[f32; 3]>],
        local: &[LocalGeometry],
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
            let inputs = (!local.is_empty()).then(|| {
                let slices: Vec<&[[f32; 3]]> =
                    queries.iter().map(|q| &q[start..start + m]).collect();
                local_inputs(&self.config, local, &slices, &self.device)
            });
            let out = self.network.decode_local(enc, q, inputs.as_ref());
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
        let start = Instant::now();
        self.check_prepared(trees)?;
        let mut rngs: Vec<ChaCha8Rng> = trees
            .iter()
            .map(|t| ChaCha8Rng::seed_from_u64(t.id ^ 0x0071_7565_7279))
            .collect();
        let (pools, stems, asked) = self.query_passes(trees, &mut rngs);
        timings.queries += asked;
        let network_done = Instant::now();
        timings.network_s += (network_done - start).as_secs_f64();
        // Post-processing, one tree per task.
        let (p, px) = (&self.params, self.config.image_px);
        let out: Vec<TreeCloud> = trees
            .par_iter()
            .zip(rngs)
            .zip(pools.into_par_iter().zip(stems))
            .map(|((t, mut rng), (pool, stems))| cloud_of(p, px, t, pool, &stems, &mut rng))
            .collect();
        timings.post_s += network_done.elapsed().as_secs_f64();
        timings.trees += trees.len();
        Ok(out)
    }

    /// Every prepared tree has the DSM points and image values the network takes.
    fn check_prepared(&self, trees: &[PreparedTree]) -> Result<(), ModelError> {
        let (px, n) = (self.config.image_px, self.config.dsm_points);
        // Their height patches were checked by `PreparedTree::new`: each has cells, so every
        // tree gets its queries under the surface and a tree's cloud never depends on the
        // batch it came in.
        match trees
            .iter()
            .find(|t| t.dsm.len() != n || t.image.len() != 3 * px * px)
        {
            Some(t) => Err(ModelError::InvalidInput {
                tree: t.id,
                reason: format!(
                    "{} DSM points and {} image values; the network takes {n} and {}",
                    t.dsm.len(),
                    t.image.len(),
                    3 * px * px
                ),
            }),
            None => Ok(()),
        }
    }

    /// The network's answers for every tree: the encoders once per view, then the decoder on the
    /// whole coarse grid, on each refinement, which splits the most probable cells of the
    /// pass before, under the measured surface and along the stem. Returns every query
    /// with its probability and colour, per tree, the stem's queries again on their own,
    /// and how many queries the network answered.
    fn query_passes(
        &self,
        trees: &[PreparedTree],
        rngs: &mut [ChaCha8Rng],
    ) -> (Vec<Vec<Scored>>, Vec<Vec<Scored>>, usize) {
        let p = &self.params;
        // One view per symmetry averaged over: the encoders run once per tree and view;
        // every decoder pass shares the latents.
        let views: Vec<View> = SYMMETRIES[..p.symmetries.clamp(1, SYMMETRIES.len())]
            .iter()
            .map(|s| self.view(trees, *s))
            .collect();
        // Cells the height envelope would empty anyway are not asked.
        let envelopes: Vec<Option<&HeightEnvelope>> = trees
            .iter()
            .map(|t| (p.height_envelope && p.envelope_queries).then_some(&t.envelope))
            .collect();
        let mut level = CellLevel::grid(p.coarse_side());
        let all = level.all_cells();
        let mut cells: Vec<Vec<[u32; 3]>> = trees
            .iter()
            .zip(&envelopes)
            .map(|(t, env)| match env {
                Some(env) => all
                    .iter()
                    .copied()
                    .filter(|c| level.meets(*c, env, &t.cube))
                    .collect(),
                None => all.clone(),
            })
            .collect();
        let mut pools: Vec<Vec<Scored>> = vec![Vec::with_capacity(p.query_count()); trees.len()];
        let mut asked = 0;
        for pass in 0..=p.fine_queries.len() {
            if pass > 0 {
                let n = p.fine_queries[pass - 1];
                // The previous pass's queries are the last cells.len() of each pool.
                cells = cells
                    .iter()
                    .zip(&pools)
                    .zip(trees.iter().zip(&envelopes))
                    .map(|((c, pool), (t, env))| {
                        let keep = env.as_ref().map(|env| {
                            move |l: CellLevel, cell: [u32; 3]| l.meets(cell, env, &t.cube)
                        });
                        let keep = keep
                            .as_ref()
                            .map(|k| k as &dyn Fn(CellLevel, [u32; 3]) -> bool);
                        level.split_best(c, &pool[pool.len() - c.len()..], n, keep)
                    })
                    .collect();
                level = level.finer();
            }
            let queries: Vec<Vec<[f32; 3]>> = cells
                .iter()
                .zip(rngs.iter_mut())
                .map(|(c, rng)| level.jittered(c, rng))
                .collect();
            asked += self.decode_into(&views, queries, &mut pools);
        }
        if let Some((n, depth_m)) = p.surface_queries.filter(|(n, _)| *n > 0) {
            let queries: Vec<Vec<[f32; 3]>> = trees
                .iter()
                .zip(rngs.iter_mut())
                .map(|(t, rng)| queries::under_surface(&t.chm, &t.cube, n, depth_m, rng))
                .collect();
            // check_prepared let only patches with cells through: n queries each.
            debug_assert!(queries.iter().all(|q| q.len() == n));
            asked += self.decode_into(&views, queries, &mut pools);
        }
        let mut stems: Vec<Vec<Scored>> = vec![Vec::new(); trees.len()];
        if let Some((n, radius_m)) = p.stem_queries {
            let queries: Vec<Vec<[f32; 3]>> = trees
                .iter()
                .zip(rngs.iter_mut())
                .map(|(t, rng)| {
                    queries::along_stem(&t.chm, t.stem_centre, &t.cube, n, radius_m, rng)
                })
                .collect();
            asked += self.decode_into(&views, queries, &mut stems);
            for (pool, stem) in pools.iter_mut().zip(&stems) {
                pool.extend_from_slice(stem);
            }
        }
        (pools, stems, asked)
    }

    /// The network's answers to `queries`, appended to each tree's pool. Trees with fewer
    /// queries than the batch's most are padded with copies of their first query (or the
    /// cube's centre), whose answers are dropped. Each query is asked in every view and
    /// its answers averaged. Returns the queries answered, padding included, once per view.
    fn decode_into(
        &self,
        views: &[View],
        queries: Vec<Vec<[f32; 3]>>,
        pools: &mut [Vec<Scored>],
    ) -> usize {
        let most = queries.iter().map(Vec::len).max().unwrap_or(0);
        if most == 0 {
            return 0;
        }
        let padded: Vec<Vec<[f32; 3]>> = queries
            .iter()
            .map(|q| {
                let fill = q.first().copied().unwrap_or([0.5; 3]);
                q.iter()
                    .copied()
                    .chain(std::iter::repeat_n(fill, most - q.len()))
                    .collect()
            })
            .collect();
        let (mut prob, mut col) = (Vec::new(), Vec::new());
        for view in views {
            let turned: Vec<Vec<[f32; 3]>>;
            let in_view: &[Vec<[f32; 3]>] = if view.symmetry.is_identity() {
                &padded
            } else {
                turned = padded
                    .iter()
                    .map(|q| q.iter().map(|q| view.symmetry.unit(*q)).collect())
                    .collect();
                &turned
            };
            let (pr, c) = self.decode(&view.encoded, in_view, &view.local);
            if prob.is_empty() {
                (prob, col) = (pr, c);
                continue;
            }
            for (acc, v) in prob.iter_mut().zip(pr) {
                acc.iter_mut().zip(v).for_each(|(a, v)| *a += v);
            }
            for (acc, v) in col.iter_mut().zip(c) {
                acc.iter_mut()
                    .zip(v)
                    .for_each(|(a, v)| (0..3).for_each(|i| a[i] += v[i]));
            }
        }
        let k = views.len() as f32;
        if k > 1.0 {
            prob.iter_mut().flatten().for_each(|p| *p /= k);
            col.iter_mut().flatten().flatten().for_each(|c| *c /= k);
        }
        let asked = most * pools.len() * views.len();
        // Each tree's own queries come first: zip stops at them.
        for (((pool, q), pr), c) in pools.iter_mut().zip(queries).zip(prob).zip(col) {
            pool.extend(q.into_iter().zip(pr).zip(c).map(|((q, pr), c)| (pr, q, c)));
        }
        asked
    }

    /// The trees turned by `symmetry`, encoded, with their local geometry.
    fn view(&self, trees: &[PreparedTree], symmetry: Symmetry) -> View {
        let (px, n) = (self.config.image_px, self.config.dsm_points);
        let inputs: Vec<Turned> = trees.iter().map(|t| symmetry.turn(t, px)).collect();
        let flat: Vec<f32> = inputs
            .iter()
            .flat_map(|v| v.dsm.iter().flatten().copied())
            .collect();
        let dsm_t =
            Tensor::<3>::from_data(TensorData::new(flat, [trees.len(), n, 3]), &self.device);
        let data: Vec<f32> = inputs
            .iter()
            .flat_map(|v| v.image.iter().copied())
            .collect();
        let image = Tensor::<4>::from_data(
            TensorData::new(data, [trees.len(), 3, px, px]),
            &self.device,
        );
        let local = if self.network.is_local() {
            inputs
                .iter()
                .zip(trees)
                .map(|(v, t)| LocalGeometry::new(&v.chm, v.cube, t.image_frame))
                .collect()
        } else {
            Vec::new()
        };
        View {
            symmetry,
            encoded: self.network.encode_all(image, dsm_t),
            local,
        }
    }
}

/// The trees under one symmetry: the encoders' output and the local geometry the decoder
/// reads, queries turned by `symmetry` before they are asked.
struct View {
    symmetry: Symmetry,
    encoded: Encoded,
    local: Vec<LocalGeometry>,
}

/// One tree's cloud from its scored queries (`image_px`: the crop's side): the envelopes,
/// top-K, grounded on its `stems` ([`queries::ground_stem`]), back to metres, densification
/// ([`finish`]), the bare trunk drawn as one ([`trunk::shape`]) and the colour match to the
/// orthophoto.
fn cloud_of(
    p: &InferenceParams,
    image_px: usize,
    t: &PreparedTree,
    mut pool: Vec<Scored>,
    stems: &[Scored],
    rng: &mut ChaCha8Rng,
) -> TreeCloud {
    // The stem's queries copied only when the DSM envelope filters them (off by default).
    let mut stems = std::borrow::Cow::Borrowed(stems);
    if let Some(margin) = p.dsm_envelope_margin {
        let envelope = DsmEnvelope::of(&t.dsm);
        pool.retain(|(_, q, _)| envelope.admits(q, margin));
        stems
            .to_mut()
            .retain(|(_, q, _)| envelope.admits(q, margin));
    }
    let cube = t.cube;
    let envelope = p.height_envelope.then_some(&t.envelope);
    let inside = |q: &[f32; 3]| {
        envelope.is_none_or(|env| env.admits(cube.invert(q.map(f64::from)).map(|v| v as f32)))
    };
    let hull = hull_volume(&t.dsm);
    let cover = |chosen: &[Scored]| {
        let metres: Vec<[f32; 3]> = chosen
            .iter()
            .map(|(_, q, _)| cube.invert(q.map(f64::from)).map(|v| v as f32))
            .collect();
        crate::quality::crown_cover(&metres, &t.chm)
    };
    let mut pool = select(p, pool, hull, inside, cover);
    queries::ground_stem(&mut pool, &stems, &cube, inside);
    let metres: Vec<([f32; 3], [f32; 3])> = pool
        .iter()
        .map(|(_, q, c)| (cube.invert(q.map(|v| v as f64)).map(|v| v as f32), *c))
        .collect();
    let hull_m3 = hull * cube.scale.powi(3);
    let surface = (p.surface_fraction > 0.0).then_some(&t.chm);
    let mut cloud = finish(t.id, &metres, hull_m3, surface, envelope, p, rng);
    if p.trunk {
        // The stem's cylinder and a densification voxel about it: as wide as a trunk comes.
        let widest =
            p.stem_queries.map_or(0.0, |(_, r)| r) + post::voxel_side(hull_m3, metres.len());
        trunk::shape(&mut cloud, &t.chm, t.stem_centre, envelope, widest, rng);
    }
    if p.colour_match {
        let crop = image_from_data(&t.image, image_px);
        if let Some(target) = crate::quality::ortho_crown_colour(&crop, t.image_frame, &t.chm) {
            post::match_colours(&mut cloud, &t.chm, target);
        }
    }
    cloud
}

/// The queries that become the cloud, most probable first: top-K (K from the DSM's hull
/// volume `hull`, spread or plain) of those `inside` the height envelope; with
/// `crown_cover`, at the highest spread minimum whose choice `cover`s enough of the crown.
fn select(
    p: &InferenceParams,
    mut pool: Vec<Scored>,
    hull: f64,
    inside: impl Fn(&[f32; 3]) -> bool,
    cover: impl Fn(&[Scored]) -> f64,
) -> Vec<Scored> {
    let (Some((cells, mut min_p)), Some((target, lowest))) = (p.spread, p.crown_cover) else {
        return select_at(p, pool, hull, &inside, p.spread);
    };
    // Each step sorts by probability (stably): sorted once here, those sorts find it sorted
    // and keep the same order.
    pool.sort_by(|a, b| b.0.total_cmp(&a.0));
    loop {
        let chosen = select_at(p, pool.clone(), hull, &inside, Some((cells, min_p)));
        // A step below the lowest (with a little room for 0.1's rounding) is not taken.
        if min_p - 0.1 < lowest - 1e-4 || cover(&chosen) >= f64::from(target) {
            return chosen;
        }
        min_p -= 0.1;
    }
}

/// [`select`] at one spread setting.
fn select_at(
    p: &InferenceParams,
    mut pool: Vec<Scored>,
    hull: f64,
    inside: &impl Fn(&[f32; 3]) -> bool,
    spread: Option<(u32, f32)>,
) -> Vec<Scored> {
    let k_of = |n: usize| {
        ((p.k_per_volume * hull) as usize)
            .clamp(p.k_min, p.k_max)
            .min(n)
    };
    let top_k = |pool: &mut Vec<Scored>| match spread {
        Some((cells, min_p)) => spread_top_k(pool, k_of(pool.len()), p.k_min, cells, min_p),
        None => {
            let k = k_of(pool.len());
            pool.select_nth_unstable_by(k.saturating_sub(1), |a, b| b.0.total_cmp(&a.0));
            pool.truncate(k);
        }
    };
    if p.envelope_after_top_k {
        // The network's top-K inside the envelope; where the network strays so far that
        // under half of them are inside (an untrained or lost network), K from inside instead.
        let mut top = pool.clone();
        top_k(&mut top);
        let k = top.len();
        top.retain(|(_, q, _)| inside(q));
        if 2 * top.len() < k {
            pool.retain(|(_, q, _)| inside(q));
            top_k(&mut pool);
        } else {
            pool = top;
        }
    } else {
        pool.retain(|(_, q, _)| inside(q));
        top_k(&mut pool);
    }
    pool.sort_by(queries::most_probable_first);
    pool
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
    use glam::Vec3;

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
    fn a_malformed_height_patch_is_refused_when_the_tree_is_prepared() {
        let e = engine();
        let good = e.prepare(&tree(7)).unwrap();
        let mut chm = good.chm.clone();
        chm.heights.pop();
        let bad = PreparedTree::new(
            7,
            good.image.clone(),
            good.dsm.clone(),
            good.cube,
            chm,
            good.image_frame,
        );
        match bad {
            Err(ModelError::InvalidInput { tree: 7, reason }) => {
                assert!(reason.contains("holds"), "{reason}")
            }
            other => panic!("{other:?}"),
        }
    }

    /// A weights folder's own settings are the engine's defaults for it, and its outputs'
    /// version follows them; a bad settings file fails the load, naming itself.
    #[test]
    fn a_weights_folder_brings_its_inference_settings() {
        let device = Device::flex();
        let dir = tempfile::tempdir().unwrap();
        let c = tiny();
        crate::network::save_weights(&Network::new(&c, &device), &c, dir.path()).unwrap();
        let plain = NetworkReconstructor::load(dir.path(), device.clone(), "cpu".into()).unwrap();
        assert_eq!(plain.params(), &InferenceParams::default());
        std::fs::write(
            dir.path().join(SETTINGS_FILE),
            r#"{"spread": [48, 0.3], "crown_cover": [0]}"#,
        )
        .unwrap();
        let own = NetworkReconstructor::load(dir.path(), device.clone(), "cpu".into()).unwrap();
        assert_eq!(own.params().spread, Some((48, 0.3)));
        assert_eq!(own.params().crown_cover, None);
        assert_eq!(own.weights_version, plain.weights_version);
        assert_ne!(own.info().version, plain.info().version);
        // A flag over the folder's settings: its own setting changes, the file's others stay.
        let flags = InferenceSettings {
            spread: Some(vec![32.0, 0.5]),
            ..Default::default()
        };
        let both = flags.apply(own.params()).unwrap();
        assert_eq!((both.spread, both.crown_cover), (Some((32, 0.5)), None));
        std::fs::write(dir.path().join(SETTINGS_FILE), r#"{"spread": [48]}"#).unwrap();
        let e = NetworkReconstructor::load(dir.path(), device, "cpu".into()).unwrap_err();
        assert!(matches!(e, WeightsError::Settings { .. }), "{e}");
        assert!(e.to_string().contains("inference.json"), "{e}");
    }

    #[test]
    fn clouds_stay_in_the_dsm_cube_with_unit_normals_when_asked() {
        let mut e = engine();
        let plain = e.reconstruct(&[tree(1), tree(2), tree(3)]).unwrap();
        e.params.normal_neighbours = 12;
        let out = e.reconstruct(&[tree(1), tree(2), tree(3)]).unwrap();
        assert_eq!(out.len(), 3);
        for (c, plain) in out.iter().zip(&plain) {
            assert!(c.len() >= 500, "{}", c.len());
            assert_eq!(c.colours.len(), c.len());
            assert_eq!(c.normals.len(), c.len());
            // The normals change nothing else; without them there are none.
            assert_eq!(
                (&c.positions, &c.colours),
                (&plain.positions, &plain.colours)
            );
            assert!(plain.normals.is_empty());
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
        e.params.surface_interpolated = false;
        // The added points would change which slices are the trunk's and its random sides.
        e.params.trunk = false;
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
    fn every_point_lies_under_the_measured_surface_and_within_a_cell_of_the_crown() {
        let mut e = engine();
        e.params.surface_fraction = 0.5;
        let t = tree(3);
        let env = HeightEnvelope::new(&t.chm);
        let out = e.reconstruct(std::slice::from_ref(&t)).unwrap().remove(0);
        assert!(out.len() > 500, "{}", out.len());
        assert!(out.positions.iter().all(|q| env.admits(*q)));
        // Without the envelope, an untrained network's points spread over the whole cube.
        e.params.height_envelope = false;
        let loose = e.reconstruct(&[t]).unwrap().remove(0);
        assert!(loose.positions.iter().any(|q| !env.admits(*q)));
    }

    #[test]
    fn a_locally_conditioned_network_reconstructs_within_the_envelope() {
        let device = Device::flex();
        let c = ModelConfig {
            height_features: true,
            pixel_features: true,
            ..tiny()
        };
        let weights = LoadedWeights {
            network: Network::new(&c, &device),
            config: c,
            version: "local".into(),
        };
        let mut e = NetworkReconstructor::new(weights, device, "cpu".into());
        e.set_params(engine().params().clone());
        let t = tree(5);
        let env = HeightEnvelope::new(&t.chm);
        let cone = e.reconstruct(std::slice::from_ref(&t)).unwrap().remove(0);
        assert!(cone.len() >= 500, "{}", cone.len());
        assert!(cone.positions.iter().all(|q| env.admits(*q)));
        // The same in a batch beside another tree.
        e.params.batch = 2;
        let both = e.reconstruct(&[tree(6), t]).unwrap();
        assert_eq!(both[1].positions, cone.positions);
    }

    #[test]
    fn the_surface_gap_keeps_only_observed_points_near_the_network_cloud() {
        let mut e = engine();
        // The trunk's random sides would differ with the points before them.
        e.params.trunk = false;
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
    fn the_crown_cover_lowers_the_spread_minimum_until_the_crown_is_covered() {
        // 0.6 probable queries over the west half of the cube, 0.35 over the east; the
        // "crown" is both halves, covered in halves.
        let pool: Vec<Scored> = (0..40)
            .map(|i| {
                let x = (i as f32 + 0.5) / 40.0;
                (if x < 0.5 { 0.6 } else { 0.35 }, [x, 0.5, 0.5], [0.0; 3])
            })
            .collect();
        let cover = |chosen: &[Scored]| {
            let west = chosen.iter().any(|s| s.1[0] < 0.5);
            let east = chosen.iter().any(|s| s.1[0] >= 0.5);
            0.5 * (f64::from(u8::from(west)) + f64::from(u8::from(east)))
        };
        let east = |chosen: &[Scored]| chosen.iter().filter(|s| s.1[0] >= 0.5).count();
        let params = |crown_cover| InferenceParams {
            k_per_volume: 1e6,
            k_min: 1,
            k_max: 100,
            spread: Some((8, 0.5)),
            crown_cover,
            ..InferenceParams::default()
        };
        let pick = |p: &InferenceParams| select(p, pool.clone(), 1.0, |_| true, cover);
        // Off, and with a lowest minimum the east never reaches: the west only.
        assert_eq!(east(&pick(&params(None))), 0);
        assert_eq!(east(&pick(&params(Some((0.9, 0.4))))), 0);
        // Down to 0.3: the east half joins (0.5 → 0.4 → 0.3).
        assert_eq!(east(&pick(&params(Some((0.9, 0.3))))), 20);
        // A target the west half meets alone: no step down.
        assert_eq!(east(&pick(&params(Some((0.5, 0.3))))), 0);
        // The default goes down to 0.1: an east half at 0.15 joins (0.5 → … → 0.1).
        let faint: Vec<Scored> = pool
            .iter()
            .map(|s| (if s.1[0] < 0.5 { s.0 } else { 0.15 }, s.1, s.2))
            .collect();
        let pick_faint = |p: &InferenceParams| select(p, faint.clone(), 1.0, |_| true, cover);
        assert_eq!(east(&pick_faint(&params(Some((0.9, 0.3))))), 0);
        let default = InferenceParams::default().crown_cover;
        assert_eq!(east(&pick_faint(&params(default))), 20);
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
        let before = e.info().version.clone();
        e.set_params(InferenceParams {
            crown_cover: Some((0.8, 0.3)),
            ..e.params().clone()
        });
        assert_ne!(e.info().version, before);
    }

    #[test]
    fn top_k_follows_the_hull_volume() {
        // Without densification (nor the stem's points under the lowest) a tree keeps
        // exactly K = clamp(k_per_volume × hull, k_min, k_max) points, K growing with the
        // DSM hull's volume (unit-cube units); the spread selection keeps at most K and at
        // least k_min.
        let mut e = engine();
        e.params.spread = None;
        e.params.density_per_m3 = 0.0;
        e.params.stem_queries = None;
        // The envelope would drop the untrained network's stray top-K points.
        e.params.height_envelope = false;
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
        e.params.spread = Some((48, 0.5));
        let spread = e.reconstruct(&[tree(4)]).unwrap()[0].len();
        assert!((100..=want).contains(&spread), "{spread} of {want}");
        e.params.spread = None;
        e.params.k_max = 150;
        assert_eq!(e.reconstruct(&[tree(4)]).unwrap()[0].len(), 150);
    }

    /// Besides its passes, the network is asked just under the measured surface of every
    /// crown cell, as many times as `surface_queries` says.
    #[test]
    fn the_network_is_asked_under_the_measured_surface() {
        let mut e = engine();
        e.params.surface_queries = Some((300, 0.5));
        // The surface's queries last (the stem's are added below).
        e.params.stem_queries = None;
        // Every pass at its nominal count (the count of cells asked is tested below).
        e.params.envelope_queries = false;
        let t = e.prepare(&tree(5)).unwrap();
        let mut rngs = vec![ChaCha8Rng::seed_from_u64(5)];
        let pool = e
            .query_passes(std::slice::from_ref(&t), &mut rngs)
            .0
            .remove(0);
        assert_eq!(pool.len(), e.params.query_count());
        let crown_cells = t.chm.crown.iter().filter(|c| **c).count();
        assert!(crown_cells > 10, "{crown_cells}");
        for (_, q, _) in &pool[pool.len() - 300..] {
            let m = t.cube.invert(q.map(f64::from)).map(|v| v as f32);
            let col = ((m[0] - t.chm.origin[0]) / t.chm.cell_m).floor() as usize;
            let row = ((t.chm.origin[1] - m[1]) / t.chm.cell_m).floor() as usize;
            let i = row * t.chm.width + col;
            assert!(t.chm.crown[i], "{m:?} outside the crown");
            let depth = t.chm.heights[i] - m[2];
            assert!(
                (-1e-3..=0.5 + 1e-3).contains(&depth),
                "{m:?}: {depth} m under"
            );
        }
        e.params.surface_queries = None;
        let mut rngs = vec![ChaCha8Rng::seed_from_u64(5)];
        let pool = e
            .query_passes(std::slice::from_ref(&t), &mut rngs)
            .0
            .remove(0);
        assert_eq!(pool.len(), e.params.query_count());
        // The stem's queries: at the pool's end and on their own.
        e.params.stem_queries = Some((200, 0.5));
        let mut rngs = vec![ChaCha8Rng::seed_from_u64(5)];
        let (mut pools, stems, _) = e.query_passes(std::slice::from_ref(&t), &mut rngs);
        let pool = pools.remove(0);
        assert_eq!((pool.len(), stems[0].len()), (e.params.query_count(), 200));
        assert_eq!(&pool[pool.len() - 200..], &stems[0][..]);
    }

    /// A cloud whose chosen queries all lie over 2 m up (a network unsure of the trunk's
    /// foot) reaches down to the ground on the stem's queries, and only with them.
    #[test]
    fn a_cloud_floating_over_the_ground_stands_on_its_stem_queries() {
        let mut e = engine();
        e.params.stem_queries = Some((256, 0.5));
        e.params.density_per_m3 = 0.0;
        let t = e.prepare(&tree(5)).unwrap();
        let mut rngs = vec![ChaCha8Rng::seed_from_u64(5)];
        let (mut pools, stems, _) = e.query_passes(std::slice::from_ref(&t), &mut rngs);
        let metres = |q: &[f32; 3]| t.cube.invert(q.map(f64::from));
        let high: Vec<Scored> = pools
            .remove(0)
            .into_iter()
            .filter(|s| metres(&s.1)[2] > 2.0)
            .collect();
        let lowest = |stems: &[Scored]| {
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            let c = cloud_of(
                &e.params,
                e.config.image_px,
                &t,
                high.clone(),
                stems,
                &mut rng,
            );
            c.positions
                .iter()
                .map(|p| p[2])
                .fold(f32::INFINITY, f32::min)
        };
        assert!(lowest(&[]) > 2.0);
        assert!(lowest(&stems[0]) <= queries::STEM_SLICE_M);
    }

    /// The network is asked only in cells the height envelope can admit a point of: far
    /// fewer queries than the passes' nominal count, each coarse one in such a cell; trees
    /// of other sizes in one batch (padded to the most queries) come out as alone.
    #[test]
    fn queries_stay_in_cells_the_envelope_can_admit() {
        let mut e = engine();
        e.params.surface_queries = None;
        let small = crate::fixtures::crown(9, 1.5, 5.0, crate::fixtures::CrownShape::Dome, [60; 3]);
        let (t, s) = (e.prepare(&tree(5)).unwrap(), e.prepare(&small).unwrap());
        let asked = |e: &NetworkReconstructor, trees: &[PreparedTree]| {
            let mut rngs: Vec<_> = (0..trees.len())
                .map(|i| ChaCha8Rng::seed_from_u64(i as u64))
                .collect();
            e.query_passes(trees, &mut rngs)
        };
        let (pools, _, answered) = asked(&e, std::slice::from_ref(&t));
        let coarse = CellLevel::grid(e.params.coarse_side());
        let env = HeightEnvelope::new(&t.chm);
        let first = pools[0].len() - 2048;
        assert!(first < 3 * 4096 / 4, "{first} coarse queries of 4096");
        assert_eq!(answered, pools[0].len());
        for (_, q, _) in &pools[0][..first] {
            let cell = q.map(|v| ((v * 16.0) as u32).min(15));
            assert!(coarse.meets(cell, &env, &t.cube), "{q:?}");
        }
        let (both, _, answered) = asked(&e, &[s.clone(), t.clone()]);
        assert!(both[0].len() < both[1].len());
        assert_eq!(answered, 2 * both[1].len(), "the smaller tree padded");
        e.params.envelope_queries = false;
        let (all, _, answered) = asked(&e, std::slice::from_ref(&t));
        assert_eq!(
            (all[0].len(), answered),
            (e.params.query_count(), e.params.query_count())
        );
        e.params.envelope_queries = true;
        let alone = e.reconstruct(std::slice::from_ref(&small)).unwrap();
        e.params.batch = 2;
        let batched = e.reconstruct(&[tree(5), small]).unwrap();
        assert_eq!(alone[0].positions, batched[1].positions);
    }

    #[test]
    fn deterministic_and_independent_of_batching() {
        let mut e = engine();
        let a = e.reconstruct(&[tree(7)]).unwrap();
        e.params.batch = 2;
        let b = e.reconstruct(&[tree(8), tree(7)]).unwrap();
        assert_eq!(a[0].positions, b[1].positions);
    }

    /// Averaged over views, the network answers every query once per view, and the cloud
    /// is as valid and as deterministic as with one view.
    #[test]
    fn views_turned_and_mirrored_are_averaged() {
        let mut e = engine();
        // Every pass at its nominal count: the coarse grid's queries come first.
        e.params.envelope_queries = false;
        let coarse = e.params.coarse_side().pow(3);
        let t = e.prepare(&tree(3)).unwrap();
        let answered = |e: &NetworkReconstructor| {
            let mut rngs = vec![ChaCha8Rng::seed_from_u64(3)];
            e.query_passes(std::slice::from_ref(&t), &mut rngs)
        };
        let (one, _, asked_one) = answered(&e);
        e.params.symmetries = 4;
        let (four, _, asked_four) = answered(&e);
        assert_eq!(asked_four, 4 * asked_one);
        // The same coarse queries (the same cells and jitter), other answers; the
        // refinements follow the averaged answers.
        assert_eq!(one[0].len(), four[0].len());
        let (a, b) = (&one[0][..coarse], &four[0][..coarse]);
        assert!(a.iter().zip(b).all(|(a, b)| a.1 == b.1));
        assert!(a.iter().zip(b).any(|(a, b)| a.0 != b.0));
        assert!(four[0].iter().all(|(p, _, _)| (0.0..=1.0).contains(p)));
        let a = e.reconstruct(&[tree(3)]).unwrap();
        let b = e.reconstruct(&[tree(3)]).unwrap();
        assert_eq!(a[0].positions, b[0].positions);
        assert!(!a[0].positions.is_empty());
    }
}
