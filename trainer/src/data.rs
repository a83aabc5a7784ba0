//! The synthetic dataset as the trainer sees it: per tree the network's inputs (the
//! orthophoto under each sun, resized to the network's crop; the DSM points in their unit
//! cube) and the supervision (the ground-truth cloud with colours, in metres and in the DSM's
//! unit cube, the sun vectors). Loaded once into memory; a split into train, validation and
//! test that never changes with the run.

use std::path::{Path, PathBuf};

use kiddo::{KdTree, SquaredEuclidean};
use rayon::prelude::*;
use serde::Deserialize;
use thiserror::Error;
use treeon_model::local::ImageFrame;
use treeon_model::{HeightPatch, UnitCube};

/// Why a dataset could not be read.
#[derive(Debug, Error)]
pub enum DataError {
    #[error("{path}: {problem}")]
    File { path: PathBuf, problem: String },
    #[error("{0}: not a treeon-train synth dataset (no manifest.json)")]
    NotADataset(PathBuf),
    #[error("dataset split: {0}")]
    Split(String),
    #[error(transparent)]
    Sample(#[from] treeon_synth::SynthError),
}

fn file_err(path: &Path, problem: impl ToString) -> DataError {
    DataError::File {
        path: path.to_owned(),
        problem: problem.to_string(),
    }
}

/// The parts of `tree.json` the trainer reads.
#[derive(Debug, Clone, Deserialize)]
pub struct TreeRecord {
    pub index: usize,
    pub species: String,
    pub height_m: f64,
    pub crown_diameter_m: f64,
    pub apex: [f64; 3],
    pub gt_unit_cube: UnitCube,
    pub dsm_unit_cube: UnitCube,
    pub suns: Vec<SunEntry>,
    /// The orthophoto/DSM window's centre (sample frame) and side. The rasters cover
    /// whole cells: `ortho_px × ortho_res_m` and `dsm_px × dsm_res_m` about the centre,
    /// which differ from the side by up to half a cell.
    pub window_centre: [f64; 2],
    pub footprint_m: f64,
    pub ortho_res_m: f64,
    pub ortho_px: usize,
    pub dsm_res_m: f64,
    pub dsm_px: usize,
}

impl TreeRecord {
    /// The orthophoto's north-west corner (sample frame, metres) and its pixel size.
    pub fn ortho_window(&self) -> ([f64; 2], f64) {
        self.raster_window(self.ortho_px, self.ortho_res_m)
    }

    /// The DSM's north-west corner (sample frame, metres) and its cell size.
    pub fn dsm_window(&self) -> ([f64; 2], f64) {
        self.raster_window(self.dsm_px, self.dsm_res_m)
    }

    fn raster_window(&self, px: usize, res: f64) -> ([f64; 2], f64) {
        let half = px as f64 * res / 2.0;
        let [x, y] = self.window_centre;
        ([x - half, y + half], res)
    }
}

#[derive(Debug, Clone, Deserialize)]
pub struct SunEntry {
    /// Unit vector towards the sun (x east, y north, z up).
    pub vector: [f64; 3],
    pub ortho: String,
}

/// One tree in memory.
pub struct Tree {
    pub record: TreeRecord,
    /// The sample's folder.
    pub dir: PathBuf,
    /// Per sun: the orthophoto as `[3, px, px]` floats in [0, 1].
    pub images: Vec<Vec<f32>>,
    /// DSM points in the DSM's unit cube (as many as the config's `dsm_points`).
    pub dsm: Vec<[f32; 3]>,
    /// Ground truth in metres (the sample's frame: the trunk's foot at the origin).
    pub gt_m: Vec<[f32; 3]>,
    /// Ground truth in the DSM's unit cube (the frame the network predicts in).
    pub gt_dsm: Vec<[f32; 3]>,
    /// Ground-truth colours in [0, 1].
    pub gt_rgb: Vec<[f32; 3]>,
    /// Per ground-truth point: bark (`true`) or foliage, the generator's flag in `gt.las`'s
    /// user data (1 for bark).
    pub gt_wood: Vec<bool>,
    /// Per ground-truth point: bark under the crown with bark all around, its
    /// [`BARE_NEIGHBOURS`] nearest points bark too — the bare trunk a side view shows, not
    /// the wood among the leaves.
    pub gt_bare_wood: Vec<bool>,
    /// Nearest-neighbour index over `gt_dsm`.
    pub kd: KdTree<f32, 3>,
    /// The crown's canopy heights as the server's engine gets them from its CHM
    /// ([`crown_patch`]).
    pub chm: HeightPatch,
}

impl Tree {
    /// Where the orthophoto lies in the sample's frame.
    pub fn image_frame(&self) -> ImageFrame {
        let ([west, north], res) = self.record.ortho_window();
        ImageFrame {
            west: west as f32,
            north: north as f32,
            side_m: (self.record.ortho_px as f64 * res) as f32,
        }
    }
}

/// The crown's canopy height patch of a sample: `dsm.tif`'s heights over the window (float,
/// as served CHMs are; `dsm.png` rounds them to 1/255 of its top), the crown the cells that
/// hold DSM volume points (`dsm_m`, metres).
pub fn crown_patch(
    dir: &Path,
    r: &TreeRecord,
    dsm_m: &[[f32; 3]],
) -> Result<HeightPatch, DataError> {
    let n = r.dsm_px;
    let heights = treeon_synth::sample::read_dsm_tif(&dir.join("dsm.tif"), n)?;
    let ([west, north], res) = r.dsm_window();
    let mut crown = vec![false; n * n];
    for q in dsm_m {
        let c = ((q[0] as f64 - west) / res).floor();
        let row = ((north - q[1] as f64) / res).floor();
        if c >= 0.0 && row >= 0.0 && (c as usize) < n && (row as usize) < n {
            crown[row as usize * n + c as usize] = true;
        }
    }
    Ok(HeightPatch {
        cell_m: res as f32,
        width: n,
        height: n,
        origin: [west as f32, north as f32],
        heights,
        crown,
    })
}

impl Tree {
    /// (squared distance, index) of the ground-truth point nearest to `q` (DSM cube).
    pub fn nearest(&self, q: &[f32; 3]) -> (f32, usize) {
        let n = self.kd.nearest_one::<SquaredEuclidean>(q);
        (n.distance, n.item as usize)
    }
}

/// How many nearest ground-truth points must be bark for a bark point to count as bare
/// ([`Tree::gt_bare_wood`]).
pub const BARE_NEIGHBOURS: usize = 8;

/// Per point of `points` (indexed by `kd`): bark under the lowest foliage whose
/// [`BARE_NEIGHBOURS`] nearest other points are bark too.
fn bare_wood(kd: &KdTree<f32, 3>, points: &[[f32; 3]], wood: &[bool]) -> Vec<bool> {
    let crown_base = points
        .iter()
        .zip(wood)
        .filter(|(_, w)| !**w)
        .map(|(p, _)| p[2])
        .fold(f32::INFINITY, f32::min);
    points
        .iter()
        .zip(wood)
        .map(|(p, &w)| {
            w && p[2] < crown_base
                && kd
                    .nearest_n::<SquaredEuclidean>(p, BARE_NEIGHBOURS + 1)
                    .iter()
                    .all(|n| wood[n.item as usize])
        })
        .collect()
}

/// SplitMix64's output mix: a well-mixed 64-bit hash (the split; seeds per tree and epoch).
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Which part of the dataset a tree belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Part {
    Train,
    Validation,
    Test,
}

/// The split: the last `test` samples are the held-out test set (never trained on); of the
/// rest, a fixed 15 % chosen by a hash of the index is validation.
pub fn part_of(index: usize, total: usize, test: usize) -> Part {
    if index >= total.saturating_sub(test) {
        return Part::Test;
    }
    // A hash of the index: the same split for every run and every dataset size.
    if mix64((index as u64).wrapping_add(0x9E37_79B9_7F4A_7C15)) % 100 < 15 {
        Part::Validation
    } else {
        Part::Train
    }
}

/// A number from the dataset's manifest, at `pointer` (JSON pointer, e.g. `/trees`).
fn manifest_count(dir: &Path, pointer: &str) -> Result<usize, DataError> {
    let path = dir.join("manifest.json");
    let text =
        std::fs::read_to_string(&path).map_err(|_| DataError::NotADataset(dir.to_owned()))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| file_err(&path, e))?;
    v.pointer(pointer)
        .and_then(|n| n.as_u64())
        .map(|n| n as usize)
        .ok_or_else(|| file_err(&path, format!("no count at {pointer}")))
}

/// The number of samples in a dataset.
pub fn dataset_size(dir: &Path) -> Result<usize, DataError> {
    manifest_count(dir, "/trees")
}

/// DSM points per sample in a dataset.
pub fn dataset_dsm_points(dir: &Path) -> Result<usize, DataError> {
    manifest_count(dir, "/spec/dsm_points")
}

/// Points with their colours in [0, 1], if the file has colours.
/// Points, their colours in [0, 1] where the file has colour, and their user data byte.
type LasPoints = Vec<([f32; 3], Option<[f32; 3]>, u8)>;

pub(crate) fn read_las(path: &Path) -> Result<LasPoints, DataError> {
    use las::Reader;
    let mut r = Reader::from_path(path).map_err(|e| file_err(path, e))?;
    let data = r.read_all().map_err(|e| file_err(path, e))?;
    let mut out = Vec::with_capacity(data.len());
    for p in data.points() {
        let p = p.map_err(|e| file_err(path, e))?;
        out.push((
            [p.x as f32, p.y as f32, p.z as f32],
            p.color.map(|c| {
                [
                    c.red as f32 / 65535.0,
                    c.green as f32 / 65535.0,
                    c.blue as f32 / 65535.0,
                ]
            }),
            p.user_data,
        ));
    }
    Ok(out)
}

/// The orthophoto resized to `px` as `[3, px, px]` in [0, 1] — the inference engine's own
/// function, so training and serving see the same input.
pub use treeon_model::image_data as image_tensor_data;

/// Loads sample `index` of the dataset in `dir` for a network with `image_px` crops and
/// `dsm_points` DSM points, with the orthophotos of the first `suns` suns (all: `None`).
pub fn load_tree(
    dir: &Path,
    index: usize,
    image_px: usize,
    dsm_points: usize,
    suns: Option<usize>,
) -> Result<Tree, DataError> {
    let sdir = dir.join("samples").join(format!("{index:05}"));
    let path = sdir.join("tree.json");
    let text = std::fs::read_to_string(&path).map_err(|e| file_err(&path, e))?;
    let record: TreeRecord = serde_json::from_str(&text).map_err(|e| file_err(&path, e))?;
    let mut images = Vec::with_capacity(record.suns.len());
    for s in record.suns.iter().take(suns.unwrap_or(usize::MAX)) {
        let p = sdir.join(&s.ortho);
        let img = image::open(&p).map_err(|e| file_err(&p, e))?.to_rgb8();
        images.push(image_tensor_data(&img, image_px));
    }
    let dsm_path = sdir.join("dsm_points.las");
    let dsm_m = read_las(&dsm_path)?;
    if dsm_m.len() < dsm_points {
        return Err(file_err(
            &dsm_path,
            format!("{} DSM points, the network needs {dsm_points}", dsm_m.len()),
        ));
    }
    // The generator's points are uniform samples, so the first n are a uniform subset; they
    // are normalised by their own cube, as the inference engine normalises its input.
    let dsm_sub: Vec<[f64; 3]> = dsm_m[..dsm_points]
        .iter()
        .map(|(p, _, _)| p.map(|v| v as f64))
        .collect();
    let cube = UnitCube::of(dsm_sub.iter().copied());
    let dsm = dsm_sub
        .iter()
        .map(|p| cube.apply(*p).map(|v| v as f32))
        .collect();
    let gt_path = sdir.join("gt.las");
    let gt = read_las(&gt_path)?;
    if gt.is_empty() {
        return Err(file_err(&gt_path, "no ground-truth points"));
    }
    let gt_m: Vec<[f32; 3]> = gt.iter().map(|(p, _, _)| *p).collect();
    let gt_rgb: Vec<[f32; 3]> = gt.iter().map(|(_, c, _)| c.unwrap_or([0.5; 3])).collect();
    let gt_wood: Vec<bool> = gt.iter().map(|(_, _, u)| *u == 1).collect();
    let gt_dsm: Vec<[f32; 3]> = gt_m
        .iter()
        .map(|p| cube.apply(p.map(|v| v as f64)).map(|v| v as f32))
        .collect();
    let mut kd: KdTree<f32, 3> = KdTree::with_capacity(gt_dsm.len());
    for (i, p) in gt_dsm.iter().enumerate() {
        kd.add(p, i as u64);
    }
    let gt_bare_wood = bare_wood(&kd, &gt_dsm, &gt_wood);
    let all_dsm: Vec<[f32; 3]> = dsm_m.iter().map(|(p, _, _)| *p).collect();
    let chm = crown_patch(&sdir, &record, &all_dsm)?;
    let record = TreeRecord {
        dsm_unit_cube: cube,
        ..record
    };
    Ok(Tree {
        record,
        dir: sdir,
        images,
        dsm,
        gt_m,
        gt_dsm,
        gt_rgb,
        gt_wood,
        gt_bare_wood,
        kd,
        chm,
    })
}

/// Loads every sample of `part` (in parallel); `suns` as in [`load_tree`].
pub fn load_part(
    dir: &Path,
    part: Part,
    test: usize,
    image_px: usize,
    dsm_points: usize,
    limit: Option<usize>,
    suns: Option<usize>,
) -> Result<Vec<Tree>, DataError> {
    let total = dataset_size(dir)?;
    // A held-out set is evaluated whole: asking for more test trees than it holds takes
    // them all. Only training needs trees left over.
    if test >= total && part != Part::Test {
        return Err(DataError::Split(format!(
            "{test} test trees leave none of the {total} for training"
        )));
    }
    let mut indices: Vec<usize> = (0..total)
        .filter(|&i| part_of(i, total, test) == part)
        .collect();
    if let Some(n) = limit {
        indices.truncate(n);
    }
    indices
        .par_iter()
        .map(|&i| load_tree(dir, i, image_px, dsm_points, suns))
        .collect()
}

/// `n` generated samples of 800 truth points and `dsm_points` DSM points, one sun, in a
/// temporary dataset, loaded for 32 px crops: for tests.
#[cfg(test)]
pub(crate) fn generated_trees(n: usize, dsm_points: usize) -> (tempfile::TempDir, Vec<Tree>) {
    let tmp = tempfile::tempdir().unwrap();
    let spec = treeon_synth::sample::SampleSpec {
        points: 800,
        dsm_points,
        suns: 1,
        ..Default::default()
    };
    treeon_synth::dataset::generate_dataset(&spec, n, tmp.path(), &|| {}).unwrap();
    let trees = (0..n)
        .map(|i| load_tree(tmp.path(), i, 32, dsm_points, Some(1)).unwrap())
        .collect();
    (tmp, trees)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_is_85_15_and_test_is_the_tail() {
        let (total, test) = (3000, 500);
        let parts: Vec<Part> = (0..total).map(|i| part_of(i, total, test)).collect();
        assert!(parts[2500..].iter().all(|p| *p == Part::Test));
        assert!(parts[..2500].iter().all(|p| *p != Part::Test));
        let val = parts.iter().filter(|p| **p == Part::Validation).count();
        assert!((330..=420).contains(&val), "{val} of 2500 in validation");
        // Growing the dataset does not move a tree between train and validation.
        assert!((0..2500).all(|i| part_of(i, 6000, 500) == parts[i]));
    }

    #[test]
    fn the_crown_patch_and_the_image_frame_lie_where_the_rasters_do() {
        // The rasters cover whole cells, not the footprint: every DSM point must fall in a
        // crown cell at least as high as itself (dsm.tif's heights are the DSM's own).
        let (tmp, trees) = generated_trees(3, 800);
        for (i, t) in trees.iter().enumerate() {
            // The generator's bark flag is read: bark is a small part, the trunk's foot bark.
            let bark = t.gt_wood.iter().filter(|w| **w).count();
            assert!(bark > 0 && bark < t.gt_wood.len() / 2, "{bark} bark points");
            let lowest = (0..t.gt_m.len())
                .min_by(|&a, &b| t.gt_m[a][2].total_cmp(&t.gt_m[b][2]))
                .unwrap();
            assert!(
                t.gt_wood[lowest],
                "sample {i}: the lowest point is not bark"
            );
            let r = &t.record;
            let frame = t.image_frame();
            assert!((frame.side_m as f64 - r.ortho_px as f64 * r.ortho_res_m).abs() < 1e-3);
            let patch = &t.chm;
            assert!((patch.cell_m as f64 - r.dsm_res_m).abs() < 1e-6);
            let step = 2e-3; // the LAS coordinates' millimetres
            let dsm = read_las(&tmp.path().join(format!("samples/{i:05}/dsm_points.las"))).unwrap();
            for (q, _, _) in dsm {
                let col = ((q[0] - patch.origin[0]) / patch.cell_m).floor() as usize;
                let row = ((patch.origin[1] - q[1]) / patch.cell_m).floor() as usize;
                let cell = row * patch.width + col;
                assert!(patch.crown[cell], "sample {i}: {q:?} outside the crown");
                assert!(
                    patch.heights[cell] + step >= q[2],
                    "sample {i}: {q:?} above its cell"
                );
            }
        }
    }
}
