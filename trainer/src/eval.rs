//! `treeon-train eval`: the network or a baseline on the held-out test trees, with the
//! metrics of [`crate::metrics`]; a per-tree CSV and a summary.
//!
//! Baselines (same inputs: the DSM of the target crown and the orthophoto under the first
//! sun):
//! - `2.5d`: the DSM surface as points — each DSM cell under the crown sampled at its
//!   surface height, coloured from the orthophoto — what a 2.5D map shows;
//! - `ellipsoid`: an ellipsoid crown fitted to the DSM (its horizontal extent, its top, a
//!   crown base at the lower decile of the crown's surface heights) on a trunk, coloured
//!   with the crown's mean orthophoto colour and bark.

use std::fmt::Write as _;
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use treeon_model::quality::median;
use treeon_model::{
    InferenceParams, InferenceSettings, InferenceTimings, NetworkReconstructor, PreparedTree,
};

use crate::data::{DataError, Part, Tree, load_part};
use crate::metrics::{
    compare, coverage_of, delta_e00_each, diagnose_coverage, hull_volume, nearest_ground_truths,
};

/// Why an evaluation failed.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Weights(#[from] treeon_model::network::WeightsError),
    #[error(transparent)]
    Model(#[from] treeon_model::ModelError),
    #[error(transparent)]
    Settings(#[from] treeon_model::SettingsError),
    #[error(transparent)]
    Write(#[from] treeon_synth::SynthError),
    #[error("creating {path}: {source}")]
    CreateDir {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
}

/// What is evaluated.
#[derive(Debug, Clone, PartialEq)]
pub enum Method {
    Network(std::path::PathBuf),
    Surface25d,
    Ellipsoid,
    /// Clouds made elsewhere: `DIR/<sample index>.las` per test tree, in the tree's
    /// metres (trunk foot at the origin, as `gt.las`), coloured (grey where not) — what
    /// `--save-clouds` writes, or any other method's output.
    Clouds(std::path::PathBuf),
}

impl Method {
    pub fn name(&self) -> String {
        match self {
            Method::Network(p) => format!("network {}", p.display()),
            Method::Surface25d => "2.5D surface".into(),
            Method::Ellipsoid => "ellipsoid + trunk".into(),
            Method::Clouds(d) => format!("clouds {}", d.display()),
        }
    }
}

/// The metrics of one test tree.
#[derive(Debug, Clone, Serialize)]
pub struct TreeRow {
    pub index: usize,
    pub species: String,
    pub height_m: f64,
    pub points: usize,
    pub cd_m2: f64,
    pub ncd: f64,
    pub f1_unit: f64,
    /// F1 @ ε unit's two parts: the share of the cloud within ε of the ground truth, and
    /// of the ground truth within ε of the cloud.
    pub precision_unit: f64,
    pub recall_unit: f64,
    pub f1_m: f64,
    pub delta_e00: f64,
    /// ΔE00 of the ground truth's bark points against their nearest cloud points' colour
    /// ([`crate::metrics::delta_e00_each`], averaged; NaN for a tree without bark points), and the same
    /// of its bare trunk under the crown ([`Tree::gt_bare_wood`]) and of its foliage
    /// points: whether trunks come out the colour of bark.
    pub delta_e00_bark: f64,
    pub delta_e00_bare: f64,
    pub delta_e00_foliage: f64,
    /// Top-view footprint against the crown cells ([`treeon_model::quality`]).
    pub top_iou: f64,
    /// Share of points more than 0.5 m above the measured surface.
    pub above_share: f64,
    /// ΔE00 between the top view's mean colour and the orthophoto's crown pixels.
    pub delta_e_top: f64,
    /// Correlation of the radius profiles (10 heights) of the cloud and the ground truth.
    pub profile_r: f64,
    /// Crown radius of the cloud over the ground truth's, minus 1.
    pub radius_bias: f64,
    /// How far under the measured surface the cloud's top stays over the crown cells it
    /// covers, metres ([`treeon_model::quality::top_depth`]; `quality-eval`'s on real crowns).
    pub top_depth: f64,
    /// Slopes of the cloud's and the ground truth's radius profiles in the crown's upper
    /// two thirds (m per tenth of the height; negative: narrowing upwards).
    pub profile_slope: f64,
    pub gt_profile_slope: f64,
    /// The crown's shape in the sample's height model
    /// ([`treeon_model::quality::surface_profile`]; the input, whatever the method).
    pub surface_profile: [f32; treeon_model::quality::PROFILE_BINS],
    /// The test tree COV takes this cloud for (its Chamfer-nearest ground truth at COV's
    /// points per cloud) and that distance; None for an empty cloud.
    pub nearest: Option<(usize, f64)>,
}

/// The summary over the test set.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub method: String,
    pub trees: usize,
    pub cd_m2: f64,
    pub ncd: f64,
    pub f1_unit: f64,
    /// Means over the trees of [`TreeRow::precision_unit`] and [`TreeRow::recall_unit`].
    pub precision_unit: f64,
    pub recall_unit: f64,
    pub f1_m: f64,
    pub cov: f64,
    pub delta_e00: f64,
    /// Means of [`TreeRow::delta_e00_bark`], [`TreeRow::delta_e00_bare`] (over the trees
    /// with such points) and of [`TreeRow::delta_e00_foliage`].
    pub delta_e00_bark: f64,
    pub delta_e00_bare: f64,
    pub delta_e00_foliage: f64,
    pub eps_unit: f64,
    pub eps_m: f64,
    /// Medians over the trees of the [`TreeRow`] fields of the same names (the share above
    /// the surface: over all points of all trees).
    pub top_iou: f64,
    pub above_share: f64,
    pub delta_e_top: f64,
    pub profile_r: f64,
    pub radius_bias: f64,
    pub top_depth: f64,
    pub diagnosis: Option<crate::metrics::CoverageDiagnosis>,
    /// Mean queries the network answered per tree (0 for clouds made elsewhere).
    pub queries_per_tree: f64,
}

const BARK: [u8; 3] = [92, 72, 54];

fn ortho(t: &Tree) -> Result<image::RgbImage, DataError> {
    let p = t.dir.join(&t.record.suns[0].ortho);
    image::open(&p)
        .map(|i| i.to_rgb8())
        .map_err(|e| DataError::File {
            path: p,
            problem: e.to_string(),
        })
}

/// The orthophoto colour at (x, y) metres in the sample frame.
fn ortho_colour(img: &image::RgbImage, t: &Tree, x: f64, y: f64) -> [u8; 3] {
    let r = &t.record;
    let ([west, north], res) = r.ortho_window();
    let c = (((x - west) / res) as i64).clamp(0, img.width() as i64 - 1) as u32;
    let row = (((north - y) / res) as i64).clamp(0, img.height() as i64 - 1) as u32;
    img.get_pixel(c, row).0
}

/// The crown cells of a patch: (x, y, surface height) at cell centres.
fn crown_cells(t: &Tree) -> Result<Vec<(f64, f64, f64)>, DataError> {
    let patch = &t.chm;
    Ok((0..patch.width * patch.height)
        .filter(|&i| patch.crown[i])
        .map(|i| {
            let [x, y] = patch.cell_centre(i % patch.width, i / patch.width);
            (x as f64, y as f64, patch.heights[i] as f64)
        })
        .collect())
}

type Cloud = (Vec<[f32; 3]>, Vec<[u8; 3]>);

/// The DSM surface over the crown cells (each cell at its height), coloured from the
/// orthophoto.
fn surface_baseline(t: &Tree, points: usize) -> Result<Cloud, DataError> {
    let patch = &t.chm;
    let img = ortho(t)?;
    let mut rng = ChaCha8Rng::seed_from_u64(t.record.index as u64);
    let p = patch.surface_points(points, &mut rng);
    let c = p
        .iter()
        .map(|q| ortho_colour(&img, t, q[0] as f64, q[1] as f64))
        .collect();
    Ok((p, c))
}

fn ellipsoid_baseline(t: &Tree, points: usize) -> Result<Cloud, DataError> {
    let cells = crown_cells(t)?;
    let img = ortho(t)?;
    if cells.is_empty() {
        return Ok((vec![], vec![]));
    }
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    let mut heights: Vec<f64> = Vec::with_capacity(cells.len());
    let mut rgb = [0.0f64; 3];
    let res = t.record.dsm_res_m;
    for (x, y, h) in &cells {
        lo = [lo[0].min(*x), lo[1].min(*y)];
        hi = [hi[0].max(*x), hi[1].max(*y)];
        heights.push(*h);
        let col = ortho_colour(&img, t, *x, *y);
        for i in 0..3 {
            rgb[i] += col[i] as f64;
        }
    }
    heights.sort_by(f64::total_cmp);
    let top = *heights.last().expect("cells");
    let base = heights[heights.len() / 10].min(0.9 * top).max(0.05 * top);
    let crown = rgb.map(|v| (v / cells.len() as f64).round() as u8);
    let (cx, cy) = ((lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0);
    let (a, b) = ((hi[0] - lo[0] + res) / 2.0, (hi[1] - lo[1] + res) / 2.0);
    let c = ((top - base) / 2.0).max(0.25);
    let cz = base + c;
    let mut rng = ChaCha8Rng::seed_from_u64(t.record.index as u64 ^ 0xE11);
    let trunk = points / 10;
    let (mut p, mut col) = (Vec::with_capacity(points), Vec::with_capacity(points));
    for _ in 0..points - trunk {
        // A uniform direction, scaled to the ellipsoid's surface.
        let z: f64 = rng.random_range(-1.0..1.0);
        let phi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        let r = (1.0 - z * z).sqrt();
        p.push([
            (cx + a * r * phi.cos()) as f32,
            (cy + b * r * phi.sin()) as f32,
            (cz + c * z) as f32,
        ]);
        col.push(crown);
    }
    let radius = (0.04 * top).clamp(0.1, 0.6);
    for _ in 0..trunk {
        let phi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        p.push([
            (cx + radius * phi.cos()) as f32,
            (cy + radius * phi.sin()) as f32,
            rng.random_range(0.0..cz) as f32,
        ]);
        col.push(BARK);
    }
    Ok((p, col))
}

/// How [`evaluate`] measures.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalOptions {
    /// The test trees: the last `test_trees` samples of the dataset.
    pub test_trees: usize,
    /// Evaluate only the first `limit` of them.
    pub limit: Option<usize>,
    /// F1 threshold in the ground truth's unit cube.
    pub eps_unit: f64,
    /// F1 threshold in metres.
    pub eps_m: f64,
    /// The network's queries, top-K, spread and crown fit over those of the weights folder
    /// (its `inference.json`, else the engine's defaults).
    pub settings: InferenceSettings,
    /// Points per cloud in COV's |P| × |Q| Chamfer matrix (0: every point). Fewer points
    /// are cheaper but add sampling noise to every Chamfer distance: at 512 points the
    /// distance between two halves of one ground truth (median 0.73 m² on the test set) is
    /// close to the distance between a tree and its most similar other tree (0.93 m²), and
    /// COV measures mostly that noise.
    pub cov_points: usize,
    /// The engine's DSM envelope filter (margin in unit-cube units; None: off).
    pub dsm_envelope_margin: Option<f32>,
    /// Also compute [`crate::metrics::CoverageDiagnosis`] (about twice the COV time).
    pub diagnose: bool,
    /// The engine's [`InferenceParams::surface_fraction`] (None: the engine's default, as
    /// served; 0: the network's points only, the paper's method).
    pub fuse_surface: Option<f32>,
    /// The engine's [`InferenceParams::surface_gap_m`] (None: the engine's default).
    pub surface_gap_m: Option<f32>,
    /// Write each evaluated cloud (tree metres, with colours) to `DIR/<index>.las`.
    pub save_clouds: Option<std::path::PathBuf>,
    /// The engine's [`InferenceParams::height_envelope`] (None: the engine's default).
    pub height_envelope: Option<bool>,
    /// The engine's [`InferenceParams::surface_interpolated`] (None: the engine's default).
    pub surface_interpolated: Option<bool>,
    /// The engine's [`InferenceParams::colour_match`] (None: the engine's default).
    pub colour_match: Option<bool>,
    /// The engine's [`InferenceParams::envelope_after_top_k`] (None: the engine's default).
    pub envelope_after_top_k: Option<bool>,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            test_trees: 500,
            limit: None,
            eps_unit: 0.02,
            eps_m: 0.25,
            settings: InferenceSettings::default(),
            cov_points: 2048,
            dsm_envelope_margin: None,
            diagnose: false,
            fuse_surface: None,
            surface_gap_m: None,
            save_clouds: None,
            height_envelope: None,
            surface_interpolated: None,
            colour_match: None,
            envelope_after_top_k: None,
        }
    }
}

/// Evaluates `method` on the test trees of `data` per `o`.
pub fn evaluate(
    data: &Path,
    method: &Method,
    o: &EvalOptions,
) -> Result<(Summary, Vec<TreeRow>), EvalError> {
    let (engine, px, pts) = engine_for(data, method, o)?;
    // Only the first sun's orthophoto is evaluated on.
    // The baselines read the full-size orthophoto themselves ([`ortho`]).
    let suns = usize::from(engine.is_some());
    let trees = load_part(data, Part::Test, o.test_trees, px, pts, o.limit, Some(suns))?;
    let mut rows = Vec::with_capacity(trees.len());
    let mut preds: Vec<Vec<[f32; 3]>> = Vec::new();
    let mut gts: Vec<Vec<[f32; 3]>> = Vec::new();
    if let Some(dir) = &o.save_clouds {
        std::fs::create_dir_all(dir).map_err(|source| EvalError::CreateDir {
            path: dir.clone(),
            source,
        })?;
    }
    let (mut above_points, mut all_points) = (0usize, 0usize);
    let mut timings = InferenceTimings::default();
    for t in &trees {
        let (p, c) = cloud_of(method, engine.as_ref(), t, &mut timings)?;
        if let Some(dir) = &o.save_clouds {
            treeon_synth::sample::write_coloured_las(&cloud_file(dir, t), &p, &c)?;
        }
        let row = tree_row(t, &p, &c, o)?;
        above_points += (row.above_share * p.len() as f64).round() as usize;
        rows.push(row);
        all_points += p.len();
        preds.push(p);
        gts.push(t.gt_m.clone());
    }
    let n = rows.len().max(1) as f64;
    let nearest = nearest_ground_truths(&preds, &gts, o.cov_points, false);
    for (row, n) in rows.iter_mut().zip(&nearest) {
        row.nearest = n.map(|(j, cd)| (trees[j].record.index, cd));
    }
    let mean = |f: &dyn Fn(&TreeRow) -> f64| rows.iter().map(f).sum::<f64>() / n;
    let summary = Summary {
        method: method.name(),
        trees: rows.len(),
        cd_m2: mean(&|r| r.cd_m2),
        ncd: mean(&|r| r.ncd),
        f1_unit: mean(&|r| r.f1_unit),
        precision_unit: mean(&|r| r.precision_unit),
        recall_unit: mean(&|r| r.recall_unit),
        f1_m: mean(&|r| r.f1_m),
        cov: coverage_of(&nearest, gts.len()),
        delta_e00: mean(&|r| r.delta_e00),
        delta_e00_bark: mean_of(rows.iter().map(|r| r.delta_e00_bark)),
        delta_e00_bare: mean_of(rows.iter().map(|r| r.delta_e00_bare)),
        delta_e00_foliage: mean_of(rows.iter().map(|r| r.delta_e00_foliage)),
        eps_unit: o.eps_unit,
        eps_m: o.eps_m,
        top_iou: median(rows.iter().map(|r| r.top_iou)),
        above_share: above_points as f64 / all_points.max(1) as f64,
        delta_e_top: median(rows.iter().map(|r| r.delta_e_top)),
        profile_r: median(rows.iter().map(|r| r.profile_r)),
        radius_bias: median(rows.iter().map(|r| r.radius_bias)),
        top_depth: median(rows.iter().map(|r| r.top_depth)),
        diagnosis: o
            .diagnose
            .then(|| diagnose_coverage(&preds, &gts, o.cov_points, &nearest)),
        queries_per_tree: timings.queries as f64 / n,
    };
    Ok((summary, rows))
}

/// The network configured as served (without densification: the paper evaluates the
/// top-K) with the options' overrides, and its input sizes; baselines read the DSM at the
/// default network's size and see every DSM point of the sample.
fn engine_for(
    data: &Path,
    method: &Method,
    o: &EvalOptions,
) -> Result<(Option<NetworkReconstructor>, usize, usize), EvalError> {
    Ok(match method {
        Method::Network(w) => {
            let device = burn::prelude::Device::flex();
            let mut e = NetworkReconstructor::load(w, device, "cpu (burn flex)".into())?;
            let (px, pts) = (e.config().image_px, e.config().dsm_points);
            // Evaluated as served, without densification (the paper evaluates the top-K).
            let d = o.settings.apply(e.params())?;
            let fraction = o.fuse_surface.unwrap_or(d.surface_fraction);
            e.set_params(InferenceParams {
                density_per_m3: 0.0,
                dsm_envelope_margin: o.dsm_envelope_margin,
                surface_fraction: fraction,
                surface_gap_m: o.surface_gap_m.or(d.surface_gap_m),
                height_envelope: o.height_envelope.unwrap_or(d.height_envelope),
                surface_interpolated: o.surface_interpolated.unwrap_or(d.surface_interpolated),
                colour_match: o.colour_match.unwrap_or(d.colour_match),
                envelope_after_top_k: o.envelope_after_top_k.unwrap_or(d.envelope_after_top_k),
                ..d
            });
            (Some(e), px, pts)
        }
        // Baselines see every DSM point of the sample.
        _ => (None, 64, crate::data::dataset_dsm_points(data)?),
    })
}

/// The cloud `method` gives for test tree `t`.
fn cloud_of(
    method: &Method,
    engine: Option<&NetworkReconstructor>,
    t: &Tree,
    timings: &mut InferenceTimings,
) -> Result<Cloud, EvalError> {
    Ok(match (method, engine) {
        (Method::Network(_), Some(e)) => {
            // The crown's DSM, as the server's engine gets it from its CHM.
            let prepared = PreparedTree::new(
                t.record.index as u64,
                t.images[0].clone(),
                t.dsm.clone(),
                t.record.dsm_unit_cube,
                t.chm.clone(),
                t.image_frame(),
            )?;
            let cloud = e.reconstruct_prepared(&[prepared], timings)?.remove(0);
            (cloud.positions, cloud.colours)
        }
        (Method::Surface25d, _) => surface_baseline(t, t.gt_m.len())?,
        (Method::Clouds(dir), _) => {
            let points = crate::data::read_las(&cloud_file(dir, t))?;
            points
                .into_iter()
                .map(|(q, c, _)| (q, c.map_or([128; 3], to_u8)))
                .unzip()
        }
        _ => ellipsoid_baseline(t, t.gt_m.len())?,
    })
}

/// Test tree `t`'s row for its cloud (`p`, `c`).
fn tree_row(
    t: &Tree,
    p: &[[f32; 3]],
    c: &[[u8; 3]],
    o: &EvalOptions,
) -> Result<TreeRow, EvalError> {
    let gt_rgb: Vec<[u8; 3]> = t.gt_rgb.iter().copied().map(to_u8).collect();
    let m = compare(p, Some(c), &t.gt_m, Some(&gt_rgb), o.eps_m);
    let cube = t.record.gt_unit_cube;
    let unit = |v: &[[f32; 3]]| -> Vec<[f32; 3]> {
        v.iter()
            .map(|q| cube.apply(q.map(|x| x as f64)).map(|x| x as f32))
            .collect()
    };
    let mu = compare(&unit(p), None, &unit(&t.gt_m), None, o.eps_unit);
    // Every truth point's ΔE00 once, averaged over each part.
    let each = delta_e00_each(&t.gt_m, &gt_rgb, p, c);
    let part = |which: &dyn Fn(usize) -> bool| {
        mean_of(
            each.iter()
                .enumerate()
                .filter(|(i, _)| which(*i))
                .map(|(_, d)| *d),
        )
    };
    let v = hull_volume(&t.gt_m).max(1e-9);
    let q = tree_quality(t, p, c)?;
    Ok(TreeRow {
        index: t.record.index,
        species: t.record.species.clone(),
        height_m: t.record.height_m,
        points: p.len(),
        cd_m2: m.cd,
        ncd: m.cd / v.powf(2.0 / 3.0),
        f1_unit: mu.f1,
        precision_unit: mu.precision,
        recall_unit: mu.recall,
        f1_m: m.f1,
        delta_e00: m.delta_e00,
        delta_e00_bark: part(&|i| t.gt_wood[i]),
        delta_e00_bare: part(&|i| t.gt_bare_wood[i]),
        delta_e00_foliage: part(&|i| !t.gt_wood[i]),
        top_iou: q.top_iou,
        above_share: q.above_share,
        delta_e_top: q.delta_e_top,
        profile_r: q.profile_r,
        radius_bias: q.radius_bias,
        profile_slope: q.profile_slope,
        gt_profile_slope: q.gt_profile_slope,
        top_depth: q.top_depth,
        surface_profile: treeon_model::quality::surface_profile(
            &t.chm,
            [t.record.apex[0] as f32, t.record.apex[1] as f32],
        ),
        nearest: None,
    })
}

/// A tree's label-free measures and its shape against the ground truth (the [`TreeRow`]
/// fields of the same names).
struct TreeQuality {
    top_iou: f64,
    above_share: f64,
    delta_e_top: f64,
    profile_r: f64,
    radius_bias: f64,
    profile_slope: f64,
    gt_profile_slope: f64,
    top_depth: f64,
}

fn tree_quality(t: &Tree, p: &[[f32; 3]], c: &[[u8; 3]]) -> Result<TreeQuality, DataError> {
    use treeon_model::quality;
    let img = ortho(t)?;
    let delta_e_top = quality::top_view_delta_e(p, c, &img, t.image_frame(), &t.chm);
    let axis = [t.record.apex[0] as f32, t.record.apex[1] as f32];
    let (prof, gt_prof) = (
        quality::radius_profile(p, axis),
        quality::radius_profile(&t.gt_m, axis),
    );
    let gt_r = quality::crown_radius(&t.gt_m, axis).max(1e-3);
    Ok(TreeQuality {
        top_iou: quality::top_view_iou(p, &t.chm),
        above_share: quality::above_surface_share(p, &t.chm, 0.5),
        delta_e_top,
        profile_r: quality::correlation(&prof, &gt_prof),
        radius_bias: (quality::crown_radius(p, axis) / gt_r - 1.0) as f64,
        profile_slope: quality::upper_profile_slope(&prof),
        gt_profile_slope: quality::upper_profile_slope(&gt_prof),
        top_depth: quality::top_depth(p, &t.chm),
    })
}

/// The quality measures of a summary as one Markdown table row ([`QUALITY_HEADER`]).
pub fn quality_row(s: &Summary) -> String {
    format!(
        "| {} | {:.3} | {:.2} % | {:.2} | {:.3} | {:+.1} % | {:+.2} m |",
        s.method,
        s.top_iou,
        100.0 * s.above_share,
        s.delta_e_top,
        s.profile_r,
        100.0 * s.radius_bias,
        s.top_depth
    )
}

pub const QUALITY_HEADER: &str = "| method | top-view IoU (median) | points > 0.5 m above the DSM | ΔE00 top view vs orthophoto (median) | radius-profile r (median) | crown-radius bias (median) | top under the DSM (median) |\n|---|---|---|---|---|---|---|";

/// The rows of each species, species in alphabetical order.
fn by_species(rows: &[TreeRow]) -> Vec<(&str, Vec<&TreeRow>)> {
    let mut species: Vec<&str> = rows.iter().map(|r| r.species.as_str()).collect();
    species.sort_unstable();
    species.dedup();
    species
        .into_iter()
        .map(|sp| (sp, rows.iter().filter(|r| r.species == sp).collect()))
        .collect()
}

/// Per species: trees, mean CD, F1 @ ε unit, and the medians of top-view IoU and
/// radius-profile correlation.
pub fn species_table(rows: &[TreeRow]) -> String {
    let mut s = String::from(
        "| species | trees | CD (m²) | F1 @ ε unit | top-view IoU | radius-profile r | radius bias | upper profile slope: cloud / truth |\n|---|---|---|---|---|---|---|---|\n",
    );
    for (sp, of) in by_species(rows) {
        let n = of.len() as f64;
        let _ = writeln!(
            s,
            "| {sp} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:+.1} % | {:+.2} / {:+.2} |",
            of.len(),
            of.iter().map(|r| r.cd_m2).sum::<f64>() / n,
            of.iter().map(|r| r.f1_unit).sum::<f64>() / n,
            median(of.iter().map(|r| r.top_iou)),
            median(of.iter().map(|r| r.profile_r)),
            100.0 * median(of.iter().map(|r| r.radius_bias)),
            median(of.iter().map(|r| r.profile_slope)),
            median(of.iter().map(|r| r.gt_profile_slope)),
        );
    }
    s
}

/// Per species, the median crown shape of the height models
/// ([`TreeRow::surface_profile`]): to compare the generator's crowns with real ones
/// (`treeon quality-eval` prints the same for a real height model).
pub fn surface_profile_table(rows: &[TreeRow]) -> String {
    use treeon_model::quality::{median_profile, profile_text};
    let mut s = String::from(
        "| species | trees | height-model surface profile (5, 15, …, 95 % of the top) |\n|---|---|---|\n",
    );
    for (sp, of) in by_species(rows) {
        let m = median_profile(of.iter().map(|r| &r.surface_profile));
        let _ = writeln!(s, "| {sp} | {} | {} |", of.len(), profile_text(&m));
    }
    s
}

/// A saved or given cloud of tree `t` in `dir` (`--save-clouds`, `--clouds`).
fn cloud_file(dir: &Path, t: &Tree) -> std::path::PathBuf {
    dir.join(format!("{:05}.las", t.record.index))
}

/// The mean of the finite values (NaN when there is none).
fn mean_of(values: impl IntoIterator<Item = f64>) -> f64 {
    let v: Vec<f64> = values.into_iter().filter(|x| x.is_finite()).collect();
    v.iter().sum::<f64>() / v.len() as f64
}

/// A colour in [0, 1] as 8 bits.
fn to_u8(c: [f32; 3]) -> [u8; 3] {
    c.map(|v| (v * 255.0).round() as u8)
}

/// The per-tree CSV.
pub fn rows_csv(rows: &[TreeRow]) -> String {
    let mut s = String::from(
        "index,species,height_m,points,cd_m2,ncd,f1_unit,precision_unit,recall_unit,f1_m,delta_e00,delta_e00_bark,delta_e00_bare,delta_e00_foliage,top_iou,above_share,delta_e_top,profile_r,radius_bias,nearest_index,nearest_cd_m2\n",
    );
    for r in rows {
        let _ = writeln!(
            s,
            "{},{},{:.2},{},{:.5},{:.5},{:.4},{:.4},{:.4},{:.4},{:.3},{:.3},{:.3},{:.3},{:.4},{:.4},{:.3},{:.4},{:.4},{},{}",
            r.index,
            r.species,
            r.height_m,
            r.points,
            r.cd_m2,
            r.ncd,
            r.f1_unit,
            r.precision_unit,
            r.recall_unit,
            r.f1_m,
            r.delta_e00,
            r.delta_e00_bark,
            r.delta_e00_bare,
            r.delta_e00_foliage,
            r.top_iou,
            r.above_share,
            r.delta_e_top,
            r.profile_r,
            r.radius_bias,
            r.nearest.map_or(String::new(), |(j, _)| j.to_string()),
            r.nearest
                .map_or(String::new(), |(_, cd)| format!("{cd:.5}"))
        );
    }
    s
}

/// One Markdown table row of a summary.
pub fn summary_row(s: &Summary) -> String {
    format!(
        "| {} | {} | {:.3} | {:.4} | {:.3} | {:.3} | {:.1} % | {:.2} |",
        s.method,
        s.trees,
        s.cd_m2,
        s.ncd,
        s.f1_unit,
        s.f1_m,
        100.0 * s.cov,
        s.delta_e00
    )
}

pub const SUMMARY_HEADER: &str = "| method | trees | CD (m²) | NCD | F1 @ ε unit | F1 @ ε m | COV | ΔE00 |\n|---|---|---|---|---|---|---|---|";
