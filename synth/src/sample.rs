//! One training sample: a procedural tree on a terrain patch (sometimes with neighbours),
//! its ground-truth cloud, ten orthophotos under random suns with the target's shadow masks,
//! the DSM (Float32 and normalised 8-bit), the DSM point cloud and the silhouettes.

use std::path::Path;

use glam::DVec3;
use image::{GrayImage, Luma, Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::SynthError;
use crate::growth::{TreeGlobals, TreeModel, grow, grow_with};
use crate::sampling::{ColouredPoint, poisson_cloud};
use crate::scene::{Grid, ShadowMap, Sun, Terrain, TerrainKind, shade, spin, splats, top_down};
use crate::species::SPECIES;
use crate::views::{UnitCube, View, silhouette, unit_cube_of};

/// How large the orthophoto and DSM window around a tree is.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Footprint {
    /// A fixed square of `side_m` metres.
    Fixed { side_m: f64 },
    /// `factor` × the crown diameter, at least `min_m` (the reference code: 4.75). The tile
    /// pipeline cuts its crops with the same rule (treeon-model's `InputSpec`).
    Scaled { factor: f64, min_m: f64 },
}

impl Footprint {
    pub fn side_m(&self, crown_radius_m: f64) -> f64 {
        match *self {
            Footprint::Fixed { side_m } => side_m,
            Footprint::Scaled { factor, min_m } => (factor * 2.0 * crown_radius_m).max(min_m),
        }
    }
}

/// Everything that decides a dataset's content. Same spec → same bytes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleSpec {
    pub seed: u64,
    /// Ground-truth points per tree.
    pub points: usize,
    /// DSM points per tree.
    pub dsm_points: usize,
    /// Sun directions (orthophotos) per tree.
    pub suns: usize,
    pub ortho_res_m: f64,
    pub dsm_res_m: f64,
    pub footprint: Footprint,
    /// Side of the silhouette images, pixels.
    pub silhouette_px: usize,
    /// Largest orthophoto side, pixels: big crowns get a coarser resolution (recorded per
    /// sample) instead of ever larger images; the network sees 224 px anyway.
    pub max_ortho_px: usize,
    /// Share of conifers.
    pub conifer_share: f64,
    /// Share of samples with surrounding trees.
    pub neighbour_share: f64,
}

impl Default for SampleSpec {
    fn default() -> Self {
        Self {
            seed: 1,
            points: 6000,
            dsm_points: 6000,
            suns: 10,
            ortho_res_m: 0.3,
            dsm_res_m: 1.0,
            footprint: Footprint::Scaled {
                factor: 4.75,
                min_m: 10.0,
            },
            silhouette_px: 90,
            max_ortho_px: 448,
            conifer_share: 0.6,
            neighbour_share: 0.3,
        }
    }
}

impl SampleSpec {
    pub fn validate(&self) -> Result<(), SynthError> {
        let bad = |m: &str| Err(SynthError::InvalidSpec(m.into()));
        if !(100..=200_000).contains(&self.points) || !(100..=200_000).contains(&self.dsm_points) {
            return bad("points and dsm_points must be 100–200000");
        }
        if !(1..=64).contains(&self.suns) {
            return bad("suns must be 1–64");
        }
        if !(0.05..=2.0).contains(&self.ortho_res_m) || !(0.1..=5.0).contains(&self.dsm_res_m) {
            return bad("ortho_res_m must be 0.05–2, dsm_res_m 0.1–5");
        }
        if !(0.0..=1.0).contains(&self.conifer_share)
            || !(0.0..=1.0).contains(&self.neighbour_share)
        {
            return bad("shares must be in [0, 1]");
        }
        if !(32..=4096).contains(&self.max_ortho_px) {
            return bad("max_ortho_px must be 32–4096");
        }
        if !(16..=1024).contains(&self.silhouette_px) {
            return bad("silhouette_px must be 16–1024");
        }
        match self.footprint {
            Footprint::Fixed { side_m } if !(5.0..=300.0).contains(&side_m) => {
                bad("fixed footprint must be 5–300 m")
            }
            Footprint::Scaled { factor, min_m }
                if !(1.0..=20.0).contains(&factor) || !(1.0..=300.0).contains(&min_m) =>
            {
                bad("scaled footprint factor must be 1–20, min 1–300 m")
            }
            _ => Ok(()),
        }
    }

    /// The seed of sample `index` (independent streams, so samples can be made in any order).
    pub fn sample_seed(&self, index: usize) -> u64 {
        let mut z = self.seed
            ^ (index as u64)
                .wrapping_add(1)
                .wrapping_mul(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

/// The sun of one orthophoto and what it made.
#[derive(Debug, Clone, Serialize)]
pub struct SunRecord {
    #[serde(flatten)]
    pub sun: Sun,
    /// Unit vector towards the sun (x east, y north, z up).
    pub vector: [f64; 3],
    pub noise_sigma: f64,
    pub channel_gain: [f64; 3],
    pub ortho: String,
    pub shadow: String,
}

/// The JSON record of a sample (`tree.json`). Coordinates: local metres, x east, y north,
/// z up; the trunk's foot at the origin, z = 0 the ground there.
#[derive(Debug, Clone, Serialize)]
pub struct SampleRecord {
    pub index: usize,
    pub seed: u64,
    pub species: &'static str,
    pub conifer: bool,
    pub habit: crate::species::Habit,
    pub height_m: f64,
    pub crown_diameter_m: f64,
    /// Largest horizontal distance of a tree point from the apex.
    pub crown_radius_from_apex_m: f64,
    pub crown_base_m: f64,
    pub apex: [f64; 3],
    pub bbox_min: [f64; 3],
    pub bbox_max: [f64; 3],
    pub terrain: TerrainKind,
    pub neighbours: usize,
    /// The orthophoto/DSM window: centred on the apex.
    pub window_centre: [f64; 2],
    pub footprint_m: f64,
    pub ortho_res_m: f64,
    pub ortho_px: usize,
    pub dsm_res_m: f64,
    pub dsm_px: usize,
    /// `dsm.png` value 255 is this height above ground.
    pub dsm_png_max_m: f64,
    pub gt_points: usize,
    pub dsm_points: usize,
    pub gt_unit_cube: UnitCube,
    pub dsm_unit_cube: UnitCube,
    pub suns: Vec<SunRecord>,
    pub silhouettes: Vec<String>,
    pub silhouette_sigma_px: f64,
}

impl SampleRecord {
    /// The north-up grid of the sample's DSM, centred on the window.
    fn dsm_grid(&self) -> Grid {
        Grid {
            cx: self.window_centre[0],
            cy: self.window_centre[1],
            n: self.dsm_px,
            res: self.dsm_res_m,
        }
    }
}

/// A rendered sample, in memory.
pub struct Sample {
    pub record: SampleRecord,
    pub gt: Vec<ColouredPoint>,
    pub orthos: Vec<RgbImage>,
    pub shadows: Vec<GrayImage>,
    /// Heights above ground, row-major north-up, `dsm_px²` cells.
    pub dsm: Vec<f32>,
    pub dsm_image: GrayImage,
    pub dsm_cloud: Vec<DVec3>,
    pub silhouettes: Vec<GrayImage>,
}

fn pick_species(rng: &mut ChaCha8Rng, conifer_share: f64) -> usize {
    let conifer = rng.random_bool(conifer_share);
    let pool: Vec<usize> = (0..SPECIES.len())
        .filter(|&i| SPECIES[i].conifer == conifer)
        .collect();
    pool[rng.random_range(0..pool.len())]
}

/// Per-pixel sensor noise: xorshift64* (seeded from the sample's stream, so still
/// deterministic) drawing approximately standard normal values (Irwin–Hall: three 21-bit
/// uniforms from one 64-bit draw). ChaCha per pixel and channel cost a third of the render.
pub(crate) struct PixelNoise(pub(crate) u64);

impl PixelNoise {
    pub(crate) fn normal(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let v = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D);
        let m = (1u64 << 21) as f64;
        let u = ((v & 0x1F_FFFF) + ((v >> 21) & 0x1F_FFFF) + ((v >> 42) & 0x1F_FFFF)) as f64 / m;
        (u - 1.5) * 2.0
    }
}

/// The ground-truth cloud of a twin of sample `index`: the same species, size, crown base,
/// tints and leaf-cluster size (drawn from the sample's own stream, as [`build_sample`]
/// does), its branches and foliage grown from stream `twin` instead. How far a tree lies
/// from its twins is what its global parameters leave open (docs/evaluation.md).
pub fn twin_truth(spec: &SampleSpec, index: usize, twin: u64) -> Vec<ColouredPoint> {
    let (seed, mut rng, sp) = sample_stream(spec, index, None);
    let globals = TreeGlobals::draw(sp, &mut rng);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ twin.wrapping_mul(0xD6E8_FEB8_6659_FD93));
    let tree = grow_with(sp, globals, &mut rng);
    poisson_cloud(&tree, spec.points, &mut rng)
}

/// Writes ground-truth points as `gt.las` holds them.
pub fn write_truth_las(path: &Path, points: &[ColouredPoint]) -> Result<(), SynthError> {
    let pts: Vec<_> = points
        .iter()
        .map(|p| (p.p, Some(p.colour), p.wood))
        .collect();
    write_las(path, &pts)
}

/// Sample `index`'s seed, its stream and its species (drawn from the stream unless
/// `species` is given): what [`build_sample`] and [`twin_truth`] both start from.
fn sample_stream(
    spec: &SampleSpec,
    index: usize,
    species: Option<usize>,
) -> (u64, ChaCha8Rng, usize) {
    let seed = spec.sample_seed(index);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let sp = species.unwrap_or_else(|| pick_species(&mut rng, spec.conifer_share));
    (seed, rng, sp)
}

/// Builds sample `index` of `spec` (species drawn from the seed unless `species` is given).
pub fn build_sample(spec: &SampleSpec, index: usize, species: Option<usize>) -> Sample {
    let (seed, mut rng, sp) = sample_stream(spec, index, species);
    let tree = grow(sp, &mut rng);
    let gt = poisson_cloud(&tree, spec.points, &mut rng);
    let apex = gt
        .iter()
        .map(|p| p.p)
        .fold(DVec3::splat(f64::NEG_INFINITY), |a, p| {
            if p.z > a.z { p } else { a }
        });
    let crown_r = gt
        .iter()
        .map(|p| (p.p.truncate() - apex.truncate()).length())
        .fold(0.0, f64::max);
    let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
    for p in &gt {
        lo = lo.min(p.p);
        hi = hi.max(p.p);
    }

    let terrain = Terrain::random(&mut rng);
    let mut all = splats(&tree, DVec3::ZERO, 1);
    let target_splats = all.len();
    let neighbours = add_neighbours(&mut all, spec, &terrain, apex, crown_r, &mut rng);

    let side = spec.footprint.side_m(crown_r);
    let ortho_res = spec.ortho_res_m.max(side / spec.max_ortho_px as f64);
    let ortho_n = (side / ortho_res).round().max(8.0) as usize;
    let dsm_n = (side / spec.dsm_res_m).round().max(4.0) as usize;
    let (cx, cy) = (apex.x, apex.y);
    // Orthophoto: 2 × 2 supersampling.
    let fine = top_down(
        &all,
        &terrain,
        Grid {
            cx,
            cy,
            n: ortho_n * 2,
            res: ortho_res / 2.0,
        },
        true,
    );
    let plain = Grid {
        cx,
        cy,
        n: ortho_n,
        res: ortho_res,
    };

    let target = (neighbours > 0).then_some(target_splats);
    let (orthos, shadows, suns) = orthophotos(spec, &all, target, &fine, plain, &mut rng);

    let (dsm, dsm_owner) = dsm_of(&all, &terrain, cx, cy, dsm_n, spec.dsm_res_m);
    let dsm_max = dsm.iter().cloned().fold(0.0f32, f32::max).max(1e-3) as f64;
    let dsm_image = GrayImage::from_fn(dsm_n as u32, dsm_n as u32, |c, r| {
        Luma([((dsm[r as usize * dsm_n + c as usize] as f64 / dsm_max) * 255.0).round() as u8])
    });

    // The DSM volume of the target (between ground and surface), sampled uniformly by the
    // same function the tile pipeline's inputs go through.
    let dgrid = Grid {
        cx,
        cy,
        n: dsm_n,
        res: spec.dsm_res_m,
    };
    let patch = treeon_model::HeightPatch {
        cell_m: spec.dsm_res_m as f32,
        width: dsm_n,
        height: dsm_n,
        origin: [dgrid.west() as f32, dgrid.north() as f32],
        heights: dsm.clone(),
        crown: crown_cells(&dsm, &dsm_owner),
    };
    let dsm_cloud: Vec<DVec3> = patch
        .volume_points(spec.dsm_points, &mut rng)
        .into_iter()
        .map(|p| DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect();

    let gt_unit = unit_cube_of(&gt);
    let unit_pts: Vec<DVec3> = gt
        .iter()
        .map(|p| DVec3::from_array(gt_unit.apply(p.p.to_array())))
        .collect();
    let sigma_px = 1.5;
    let silhouettes: Vec<GrayImage> = View::TRAINING
        .iter()
        .map(|v| silhouette(&unit_pts, *v, spec.silhouette_px, sigma_px))
        .collect();
    let dsm_unit = UnitCube::of(dsm_cloud.iter().map(|p| p.to_array()));

    let record = SampleRecord {
        index,
        seed,
        species: SPECIES[sp].name,
        conifer: SPECIES[sp].conifer,
        habit: SPECIES[sp].habit,
        height_m: apex.z,
        crown_diameter_m: (hi.x - lo.x).max(hi.y - lo.y),
        crown_radius_from_apex_m: crown_r,
        crown_base_m: tree.crown_base,
        apex: apex.to_array(),
        bbox_min: lo.to_array(),
        bbox_max: hi.to_array(),
        terrain: terrain.kind,
        neighbours,
        window_centre: [cx, cy],
        footprint_m: side,
        ortho_res_m: ortho_res,
        ortho_px: ortho_n,
        dsm_res_m: spec.dsm_res_m,
        dsm_px: dsm_n,
        dsm_png_max_m: dsm_max,
        gt_points: gt.len(),
        dsm_points: dsm_cloud.len(),
        gt_unit_cube: gt_unit,
        dsm_unit_cube: dsm_unit,
        suns,
        silhouettes: View::TRAINING
            .iter()
            .map(|v| v.file_stem() + ".png")
            .collect(),
        silhouette_sigma_px: sigma_px,
    };
    Sample {
        record,
        gt,
        orthos,
        shadows,
        dsm,
        dsm_image,
        dsm_cloud,
        silhouettes,
    }
}

/// Up to three neighbouring trees around the target, for `spec.neighbour_share` of the
/// samples, their splats added to `all` (owners 2, 3, 4); returns how many.
fn add_neighbours(
    all: &mut Vec<crate::scene::Splat>,
    spec: &SampleSpec,
    terrain: &Terrain,
    apex: DVec3,
    crown_r: f64,
    rng: &mut ChaCha8Rng,
) -> usize {
    let mut neighbours = 0;
    if rng.random_bool(spec.neighbour_share) {
        let k = rng.random_range(1..=3);
        for n in 0..k {
            let other: TreeModel = grow(pick_species(rng, spec.conifer_share), rng);
            let (olo, ohi) = other.bounds();
            let r = 0.5 * (ohi.x - olo.x).max(ohi.y - olo.y);
            let d = crown_r + r + rng.random_range(1.0..8.0);
            let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let (x, y) = (apex.x + d * a.cos(), apex.y + d * a.sin());
            all.extend(splats(
                &other,
                DVec3::new(x, y, terrain.height(x, y)),
                2 + n as u16,
            ));
            neighbours += 1;
        }
    }
    neighbours
}

/// One orthophoto per sun (shaded from the 2 × 2 supersampled `fine` view, with soft
/// shadows, sensor gain, exposure and noise) and the target's cast-shadow mask;
/// `target`: the target's splats are the first N of `all` (neighbours follow).
fn orthophotos(
    spec: &SampleSpec,
    all: &[crate::scene::Splat],
    target: Option<usize>,
    fine: &crate::scene::TopDown,
    plain: Grid,
    rng: &mut ChaCha8Rng,
) -> (Vec<RgbImage>, Vec<GrayImage>, Vec<SunRecord>) {
    let ortho_n = plain.n;
    let spins: Vec<(f64, f64)> = (0..ortho_n * ortho_n)
        .map(|i| spin(i % ortho_n, i / ortho_n))
        .collect();
    let mut orthos = Vec::new();
    let mut shadows = Vec::new();
    let mut suns = Vec::new();
    for k in 0..spec.suns {
        let sun = Sun::random(rng);
        let v = sun.vector();
        let map = ShadowMap::new(all, v, 0.15);
        let target_map = target.map(|n| ShadowMap::new(&all[..n], v, 0.15));
        let sigma = rng.random_range(1.5..5.0);
        let gain = [0, 1, 2].map(|_| rng.random_range(0.93..1.07));
        let exposure = rng.random_range(0.9..1.1);
        let mut noise = PixelNoise(rng.random::<u64>() | 1);
        let tan_half = sun.tan_half();
        let mut img = RgbImage::new(ortho_n as u32, ortho_n as u32);
        let mut shadow = GrayImage::new(ortho_n as u32, ortho_n as u32);
        for row in 0..ortho_n {
            for col in 0..ortho_n {
                // Shading per sub-sample, the shadow once per pixel at the mean surface point.
                let subs = [(0, 0), (0, 1), (1, 0), (1, 1)]
                    .map(|(dr, dc)| (row * 2 + dr) * fine.grid.n + col * 2 + dc);
                let (x, y) = plain.centre(col, row);
                let z = subs.iter().map(|&i| fine.z[i]).sum::<f64>() * 0.25;
                let twirl = spins[row * ortho_n + col];
                let lit = map.lit(DVec3::new(x, y, z), tan_half, 0.3, twirl);
                let mut acc = [0.0; 3];
                for &i in &subs {
                    let c = shade(fine.albedo[i], fine.normal[i].dot(v), lit);
                    for ch in 0..3 {
                        acc[ch] += c[ch] * 0.25;
                    }
                }
                // (+0.5 and truncation: rounding for the non-negative values that survive the clamp)
                let px = [0, 1, 2].map(|ch| {
                    (acc[ch] * gain[ch] * exposure + noise.normal() * sigma + 0.5).clamp(0.0, 255.0)
                        as u8
                });
                img.put_pixel(col as u32, row as u32, Rgb(px));
                // The target's cast shadow on the ground (0 = full shadow, 255 = lit): the
                // pixel's own value where the ground is visible and nothing else casts.
                let ground_visible = subs.iter().all(|&i| fine.owner[i] == 0);
                let ground = DVec3::new(
                    x,
                    y,
                    subs.iter().map(|&i| fine.ground[i]).sum::<f64>() * 0.25,
                );
                let ground_lit = match &target_map {
                    None if ground_visible => lit,
                    Some(m) => m.lit(ground, tan_half, 0.3, twirl),
                    None => map.lit(ground, tan_half, 0.3, twirl),
                };
                shadow.put_pixel(
                    col as u32,
                    row as u32,
                    Luma([(ground_lit * 255.0 + 0.5) as u8]),
                );
            }
        }
        suns.push(SunRecord {
            sun,
            vector: v.to_array(),
            noise_sigma: sigma,
            channel_gain: gain,
            ortho: format!("ortho_{k:02}.png"),
            shadow: format!("shadow_{k:02}.png"),
        });
        orthos.push(img);
        shadows.push(shadow);
    }

    (orthos, shadows, suns)
}

/// The DSM: 4 × 4 samples per cell, the highest kept (first return), heights above
/// ground; and the owner of each cell's highest sample (1: the target).
/// Cells lower than this are ground, not crown: the tile pipeline's segmentation default
/// (`treeon_tiles::segment::SegmentationParams::min_height_m`; a tiles test checks both).
pub const CROWN_MIN_HEIGHT_M: f32 = 2.0;
/// A cell joins the crown only above this fraction of its apex height (the segmentation's
/// `crown_height_fraction` default).
pub const CROWN_HEIGHT_FRACTION: f32 = 0.3;

/// The target tree's crown cells as the served segmentation would take them: its own cells
/// (owner 1) at least `CROWN_MIN_HEIGHT_M` high and `CROWN_HEIGHT_FRACTION` of its highest.
/// Its low cells (branch tips over the ground, the trunk's foot) are left out, as served;
/// a tree with none that high keeps all its cells.
pub fn crown_cells(dsm: &[f32], owner: &[u16]) -> Vec<bool> {
    let apex = dsm
        .iter()
        .zip(owner)
        .filter(|&(_, &o)| o == 1)
        .map(|(&h, _)| h)
        .fold(0.0f32, f32::max);
    let floor = CROWN_MIN_HEIGHT_M.max(CROWN_HEIGHT_FRACTION * apex);
    let crown: Vec<bool> = dsm
        .iter()
        .zip(owner)
        .map(|(&h, &o)| o == 1 && h >= floor)
        .collect();
    if crown.contains(&true) {
        crown
    } else {
        owner.iter().map(|&o| o == 1).collect()
    }
}

fn dsm_of(
    all: &[crate::scene::Splat],
    terrain: &Terrain,
    cx: f64,
    cy: f64,
    dsm_n: usize,
    dsm_res_m: f64,
) -> (Vec<f32>, Vec<u16>) {
    let sub = 4;
    let dfine = top_down(
        all,
        terrain,
        Grid {
            cx,
            cy,
            n: dsm_n * sub,
            res: dsm_res_m / sub as f64,
        },
        false,
    );
    let mut dsm = vec![0.0f32; dsm_n * dsm_n];
    let mut dsm_owner = vec![0u16; dsm_n * dsm_n];
    for row in 0..dsm_n {
        for col in 0..dsm_n {
            let (mut best, mut owner) = (f64::NEG_INFINITY, 0);
            for r in 0..sub {
                for c in 0..sub {
                    let (fr, fc) = (row * sub + r, col * sub + c);
                    let i = fr * dfine.grid.n + fc;
                    let h = dfine.z[i] - dfine.ground[i];
                    if h > best {
                        best = h;
                        owner = dfine.owner[i];
                    }
                }
            }
            dsm[row * dsm_n + col] = best.max(0.0) as f32;
            dsm_owner[row * dsm_n + col] = owner;
        }
    }
    (dsm, dsm_owner)
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io {
        path: path.to_owned(),
        source,
    }
}

fn save_png<P, C>(img: &image::ImageBuffer<P, C>, path: &Path) -> Result<(), SynthError>
where
    P: image::Pixel<Subpixel = u8> + image::PixelWithColorType,
    C: std::ops::Deref<Target = [u8]>,
{
    use image::ImageEncoder;
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let file = std::fs::File::create(path).map_err(io_err(path))?;
    let enc = PngEncoder::new_with_quality(
        std::io::BufWriter::new(file),
        CompressionType::Fast,
        FilterType::Sub,
    );
    enc.write_image(img.as_raw(), img.width(), img.height(), P::COLOR_TYPE)
        .map_err(|e| SynthError::Io {
            path: path.to_owned(),
            source: std::io::Error::other(e),
        })
}

/// Writes a coloured cloud (`positions[i]` in metres with `colours[i]`) as [`write_las`]
/// does: a reconstruction's output, for any LAS reader.
pub fn write_coloured_las(
    path: &Path,
    positions: &[[f32; 3]],
    colours: &[[u8; 3]],
) -> Result<(), SynthError> {
    let points: Vec<_> = positions
        .iter()
        .zip(colours)
        .map(|(p, c)| (DVec3::from(p.map(f64::from)), Some(*c), false))
        .collect();
    write_las(path, &points)
}

/// Writes a LAS 1.4 cloud (point format 7 with RGB where colours are given, else 6).
pub fn write_las(path: &Path, points: &[(DVec3, Option<[u8; 3]>, bool)]) -> Result<(), SynthError> {
    use las::point::{Classification, Format};
    let err = |e: las::Error| SynthError::Io {
        path: path.to_owned(),
        source: std::io::Error::other(e.to_string()),
    };
    let coloured = points.first().is_some_and(|p| p.1.is_some());
    let mut builder = las::Builder::from(las::Version::new(1, 4));
    builder.point_format = Format::new(if coloured { 7 } else { 6 }).map_err(err)?;
    builder.generating_software = "treeon-synth".into();
    let t = las::Transform {
        scale: 0.001,
        offset: 0.0,
    };
    builder.transforms = las::Vector { x: t, y: t, z: t };
    let header = builder.into_header().map_err(err)?;
    let file = std::fs::File::create(path).map_err(io_err(path))?;
    let mut w = las::Writer::new(std::io::BufWriter::new(file), header).map_err(err)?;
    for (p, c, wood) in points {
        w.write_point(las::Point {
            x: p.x,
            y: p.y,
            z: p.z,
            return_number: 1,
            number_of_returns: 1,
            classification: Classification::HighVegetation,
            user_data: u8::from(*wood),
            gps_time: Some(0.0),
            color: c
                .map(|c| las::Color::new(c[0] as u16 * 257, c[1] as u16 * 257, c[2] as u16 * 257)),
            ..Default::default()
        })
        .map_err(err)?;
    }
    w.close().map_err(err)
}

fn write_dsm_tif(path: &Path, grid: Grid, data: &[f32]) -> Result<(), SynthError> {
    use gdal::DriverManager;
    use gdal::raster::Buffer;
    let err = |source| SynthError::Gdal {
        path: path.to_owned(),
        source,
    };
    let driver = DriverManager::get_driver_by_name("GTiff").map_err(err)?;
    let mut ds = driver
        .create_with_band_type::<f32, _>(path, grid.n, grid.n, 1)
        .map_err(err)?;
    // A local engineering frame in metres: the tree's foot at (0, 0); no geodetic CRS.
    ds.set_geo_transform(&[grid.west(), grid.res, 0.0, grid.north(), 0.0, -grid.res])
        .map_err(err)?;
    let mut band = ds.rasterband(1).map_err(err)?;
    let mut buf = Buffer::new((grid.n, grid.n), data.to_vec());
    band.write((0, 0), (grid.n, grid.n), &mut buf)
        .map_err(err)?;
    drop(buf);
    ds.close().map_err(err)
}

/// The `n × n` heights of a sample's `dsm.tif` (band 1, row-major north-up), as
/// [`Sample::write`] writes them: the trainer's crown heights.
pub fn read_dsm_tif(path: &Path, n: usize) -> Result<Vec<f32>, SynthError> {
    let err = |source| SynthError::Gdal {
        path: path.to_owned(),
        source,
    };
    let bad = |problem: String| SynthError::BadRaster {
        path: path.to_owned(),
        problem,
    };
    let ds = gdal::Dataset::open(path).map_err(err)?;
    let (w, h) = ds.raster_size();
    if (w, h) != (n, n) {
        return Err(bad(format!("{w}x{h} cells, tree.json says {n}x{n}")));
    }
    let band = ds.rasterband(1).map_err(err)?;
    let buf = band
        .read_as::<f32>((0, 0), (n, n), (n, n), None)
        .map_err(err)?;
    let (_, heights) = buf.into_shape_and_vec();
    if let Some(v) = heights.iter().find(|v| !v.is_finite()) {
        return Err(bad(format!("a height of {v}")));
    }
    Ok(heights)
}

impl Sample {
    /// Writes every file of the sample into `dir` (which must exist); `tree.json` last.
    pub fn write(&self, dir: &Path) -> Result<(), SynthError> {
        write_truth_las(&dir.join("gt.las"), &self.gt)?;
        let dsm_pts: Vec<_> = self.dsm_cloud.iter().map(|p| (*p, None, false)).collect();
        write_las(&dir.join("dsm_points.las"), &dsm_pts)?;
        for (img, rec) in self.orthos.iter().zip(&self.record.suns) {
            save_png(img, &dir.join(&rec.ortho))?;
        }
        for (img, rec) in self.shadows.iter().zip(&self.record.suns) {
            save_png(img, &dir.join(&rec.shadow))?;
        }
        for (img, name) in self.silhouettes.iter().zip(&self.record.silhouettes) {
            save_png(img, &dir.join(name))?;
        }
        save_png(&self.dsm_image, &dir.join("dsm.png"))?;
        write_dsm_tif(&dir.join("dsm.tif"), self.record.dsm_grid(), &self.dsm)?;
        let path = dir.join("tree.json");
        let text =
            serde_json::to_string_pretty(&self.record).map_err(|source| SynthError::Json {
                path: path.clone(),
                source,
            })?;
        std::fs::write(&path, text + "\n").map_err(io_err(&path))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crown_cells_leave_out_the_low_cells_as_the_segmentation_does() {
        // Apex 10 m: the floor is 3 m (0.3 × 10 m); a neighbour's cell (owner 2) never joins.
        let dsm = [10.0, 3.5, 2.9, 0.4, 8.0, 12.0];
        let owner = [1, 1, 1, 1, 0, 2];
        assert_eq!(
            crown_cells(&dsm, &owner),
            [true, true, false, false, false, false]
        );
        // A small tree (apex 4 m): the 2 m floor rules.
        assert_eq!(
            crown_cells(&[4.0, 2.1, 1.9], &[1, 1, 1]),
            [true, true, false]
        );
        // None as high as 2 m: all its own cells, so that the tree still has a crown.
        assert_eq!(
            crown_cells(&[1.5, 0.5, 1.0], &[1, 1, 0]),
            [true, true, false]
        );
    }

    #[test]
    fn dsm_tif_reads_back_what_was_written_and_names_a_bad_raster() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("dsm.tif");
        let grid = Grid {
            cx: 0.5,
            cy: -0.5,
            n: 3,
            res: 1.0,
        };
        let heights = [0.0, 1.5, 2.25, 3.0, 12.5, 4.0, 0.125, 7.0, 9.75];
        write_dsm_tif(&path, grid, &heights).unwrap();
        assert_eq!(read_dsm_tif(&path, 3).unwrap(), heights);
        let e = read_dsm_tif(&path, 4).unwrap_err();
        assert!(matches!(e, SynthError::BadRaster { .. }), "{e}");
        assert!(
            e.to_string()
                .contains("dsm.tif: 3x3 cells, tree.json says 4x4"),
            "{e}"
        );
        let mut holed = heights;
        holed[4] = f32::NAN;
        write_dsm_tif(&path, grid, &holed).unwrap();
        let e = read_dsm_tif(&path, 3).unwrap_err();
        assert!(e.to_string().contains("a height of NaN"), "{e}");
        let e = read_dsm_tif(&dir.path().join("missing.tif"), 3).unwrap_err();
        assert!(matches!(e, SynthError::Gdal { .. }), "{e}");
    }

    #[test]
    fn a_samples_dsm_points_lie_in_its_crown_cells_only() {
        let s = build_sample(&small(), 2, None);
        let r = &s.record;
        let g = r.dsm_grid();
        for p in &s.dsm_cloud {
            let c = ((p.x - g.west()) / r.dsm_res_m).floor() as usize;
            let row = ((g.north() - p.y) / r.dsm_res_m).floor() as usize;
            let h = s.dsm[row * r.dsm_px + c];
            // Generated trees are at least 5 m tall, so the floor is at least 2 m.
            assert!(h >= CROWN_MIN_HEIGHT_M, "a DSM point over a {h} m cell");
        }
    }

    fn small() -> SampleSpec {
        SampleSpec {
            points: 1500,
            dsm_points: 1500,
            suns: 3,
            ..SampleSpec::default()
        }
    }

    #[test]
    fn a_sample_is_consistent() {
        let s = build_sample(&small(), 3, None);
        let r = &s.record;
        assert_eq!(s.gt.len(), r.gt_points);
        assert!((1400..=1500).contains(&r.gt_points));
        assert_eq!(s.dsm_cloud.len(), 1500);
        assert_eq!(s.orthos.len(), 3);
        assert_eq!(s.orthos[0].width() as usize, r.ortho_px);
        assert!((r.footprint_m - (4.75 * 2.0 * r.crown_radius_from_apex_m).max(10.0)).abs() < 1e-9);
        assert!(
            r.ortho_px <= 448
                && (r.ortho_px as f64 * r.ortho_res_m - r.footprint_m).abs() < r.ortho_res_m
        );
        // The DSM's highest cell is about the tree's height; its points stay under it.
        let top = s.dsm.iter().cloned().fold(0.0f32, f32::max) as f64;
        assert!(
            (top - r.height_m).abs() < 1.5,
            "dsm {top} vs tree {}",
            r.height_m
        );
        assert!(s.dsm_cloud.iter().all(|p| p.z >= 0.0 && p.z <= top + 1e-6));
        // The target's shadow darkens part of the ground, away from the sun.
        let dark = s.shadows[0].pixels().filter(|p| p.0[0] < 128).count();
        assert!(dark > 20, "{dark} shadowed pixels");
        let v = DVec3::from_array(r.suns[0].vector);
        let (mut sx, mut sy, mut n) = (0.0, 0.0, 0.0);
        for (c, rr, p) in s.shadows[0].enumerate_pixels() {
            if p.0[0] < 128 {
                let (x, y) = Grid {
                    cx: r.window_centre[0],
                    cy: r.window_centre[1],
                    n: r.ortho_px,
                    res: r.ortho_res_m,
                }
                .centre(c as usize, rr as usize);
                sx += x - r.apex[0];
                sy += y - r.apex[1];
                n += 1.0;
            }
        }
        assert!(
            sx / n * v.x + sy / n * v.y < 0.0,
            "shadow centroid lies towards the sun"
        );
    }

    #[test]
    fn same_seed_same_sample() {
        let a = build_sample(&small(), 5, None);
        let b = build_sample(&small(), 5, None);
        assert_eq!(a.orthos[1].as_raw(), b.orthos[1].as_raw());
        assert_eq!(a.dsm, b.dsm);
        let c = build_sample(&small(), 6, None);
        assert_ne!(a.dsm, c.dsm);
    }

    /// A twin shares the sample's species and size but not its branches; twins differ.
    #[test]
    fn a_twin_is_another_tree_of_the_same_size() {
        let spec = small();
        let s = build_sample(&spec, 5, None);
        let top = |pts: &[ColouredPoint]| pts.iter().map(|p| p.p.z).fold(0.0, f64::max);
        let (a, b) = (twin_truth(&spec, 5, 1), twin_truth(&spec, 5, 2));
        assert_eq!(a.len(), s.gt.len());
        for t in [&a, &b] {
            // The same target height: the tops agree within a leaf cluster.
            assert!(
                (top(t) - top(&s.gt)).abs() < 0.1 * top(&s.gt),
                "{} {}",
                top(t),
                top(&s.gt)
            );
            assert_ne!(t[0].p, s.gt[0].p);
        }
        assert_ne!(a[0].p, b[0].p);
        assert_eq!(twin_truth(&spec, 5, 1)[7].p, a[7].p);
    }

    /// The height-model profile of a lone crown of `species` (median of a few trees).
    fn dsm_profile(species: &str) -> Vec<f32> {
        let sp = SPECIES.iter().position(|s| s.name == species).unwrap();
        let spec = SampleSpec {
            neighbour_share: 0.0,
            ..small()
        };
        let profiles: Vec<_> = (0..5)
            .map(|i| {
                let s = build_sample(&spec, i, Some(sp));
                let r = &s.record;
                let g = r.dsm_grid();
                let patch = treeon_model::HeightPatch {
                    cell_m: r.dsm_res_m as f32,
                    width: r.dsm_px,
                    height: r.dsm_px,
                    origin: [g.west() as f32, g.north() as f32],
                    crown: s.dsm.iter().map(|&h| h > 0.5).collect(),
                    heights: s.dsm,
                };
                treeon_model::quality::surface_profile(&patch, [r.apex[0] as f32, r.apex[1] as f32])
            })
            .collect();
        treeon_model::quality::median_profile(profiles.iter()).to_vec()
    }

    #[test]
    fn spruce_keeps_its_width_low_and_tapers_high_in_its_height_model() {
        // Kootenay's real conifers: full width to ~55 % of the height, then tapering
        // (docs/evaluation.md); the fir tapers from a quarter of its height.
        let (spruce, fir) = (dsm_profile("Spruce"), dsm_profile("Fir"));
        assert!(spruce[3] >= 0.95 && spruce[4] >= 0.9, "spruce {spruce:?}");
        assert!(spruce[8] <= 0.65 && spruce[9] <= 0.5, "spruce {spruce:?}");
        assert!(spruce[4] > fir[4] + 0.05, "spruce {spruce:?} fir {fir:?}");
    }
}
