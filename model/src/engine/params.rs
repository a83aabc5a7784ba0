//! Inference settings and the compute device: how many queries, how many points are kept,
//! the densification and the observed surface; which backend serves the network.

use burn::prelude::*;

#[cfg(doc)]
use super::queries;
use crate::ModelError;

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
    /// Queries under the measured surface: `(n, depth_m)` asks the network, per tree, `n`
    /// more queries spread over the crown's cells in turn, each at a random point of its
    /// cell, up to `depth_m` metres under the cell's measured height. The coarse-to-fine
    /// passes refine where the network is surest, the crown's core; the crown's top, which
    /// the height model measures, got only the coarse grid's and the first refinement's
    /// queries. The network still decides which are occupied. Default (4096, 0.5): 2 048
    /// taken from the first refinement (chosen on the tuning set and kootenay), 2 048 more
    /// in place of the coarse queries [`Self::envelope_queries`] no longer asks (chosen on
    /// the selection set; docs/evaluation.md, "Queries under the measured surface" and
    /// "Queries where the envelope admits points"); None: the passes only.
    pub surface_queries: Option<(usize, f32)>,
    /// Queries along the stem, and a tree that stands on the ground: `(n, radius_m)` asks
    /// the network, per tree, `n` more queries in a vertical cylinder of `radius_m` about
    /// the crown's centre (`queries::crown_centre`), from the ground to the crown's top.
    /// They compete for the top-K like the rest; under the cloud's lowest point, each slice of
    /// [`queries::STEM_SLICE_M`] keeps its [`queries::STEM_PER_SLICE`] most probable ones
    /// inside the envelope. The coarse grid's cells are wider than a trunk, and the
    /// network is less sure of a trunk's foot than of its crown: without them 41 of the
    /// tuning set's 150 clouds ended over 0.5 m above the truth's lowest point, 31 over
    /// 1 m, and 141 of the test set's 500 (docs/evaluation.md, "Trees that stand on the
    /// ground"). Default (512, 0.6), chosen on the tuning set and kootenay. None: neither.
    pub stem_queries: Option<(usize, f32)>,
    /// K = clamp(k_per_volume × hull volume in unit-cube units, k_min, k_max).
    pub k_per_volume: f64,
    pub k_min: usize,
    pub k_max: usize,
    /// Spatially spread top-K: `(cells, min_probability)` keeps, of the queries at least
    /// that probable (at least the `k_min` most probable), the most probable one in each of
    /// `cells`³ cells of the unit cube first, then the second of each, and so on, up to K
    /// (None: the K most probable, the paper's selection).
    pub spread: Option<(u32, f32)>,
    /// Spread top-K fitted to the measured crown: `(target, lowest)` lowers the spread's
    /// minimum probability in steps of 0.1, down to `lowest`, while the cloud seen from
    /// above covers under `target` of the crown's cells ([`crate::quality::crown_cover`]).
    /// The network is less sure of a real tree than of a synthetic one; the crown it can
    /// see in the height model says how much of it the cloud must fill. None: the spread's
    /// own minimum for every tree. Default (0.95, 0.1), chosen on the tuning set and
    /// kootenay (docs/evaluation.md, "Fitted to the crown" and "The crown fit's floor").
    pub crown_cover: Option<(f32, f32)>,
    /// Points per cubic metre of crown hull after densification (0: no densification).
    pub density_per_m3: f64,
    /// Neighbours for the PCA normals (at least 3); 0: no normals, the default. No served
    /// format carries them (the glb content is unlit, the LAS tiles have no normal field),
    /// and they were over a third of the post-processing's time (docs/benchmarks.md, "Cold
    /// tiles").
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
    /// only (the paper's method), the default since the `local` network (issue 15: on the
    /// tuning set the surface no longer helps it); `small` was served with 0.6 within 5 m
    /// (docs/evaluation.md).
    pub surface_fraction: f32,
    /// With the observed surface: keep only its points within this many metres of a
    /// selected network point (None: all of them). Drops the crown cells far from the crown
    /// the network draws, which cost Chamfer distance (CD 1.7 m² without a gap, 1.0 within
    /// 5 m, on the selection set), and keeps the measured outline the network's crowns fall
    /// short of (their median radius is 18 % under the ground truth's).
    pub surface_gap_m: Option<f32>,
    /// The observed surface's points on the crown surface interpolated between crown cells
    /// (bilinear, a cell's outside neighbours taking its own height) instead of flat at each
    /// cell's height (terraces: "planks" in side views).
    pub surface_interpolated: bool,
    /// Keep only points under the measured surface and within one cell of the crown
    /// ([`crate::HeightEnvelope`]): queries before top-K, and every added point.
    pub height_envelope: bool,
    /// With the height envelope: ask the network only in query cells that can hold a
    /// point the envelope admits (the coarse grid's cells and each refinement's children;
    /// the next most probable cells' children take the place of those skipped). On the
    /// tuning set, 77 % of the coarse grid's queries and 21 % of the first refinement's
    /// fell outside the envelope (docs/evaluation.md, "Queries where the envelope admits
    /// points").
    pub envelope_queries: bool,
    /// Apply the envelope to the top-K points (fewer points where the network strays; the
    /// default, better on every metric of the tuning set) instead of to the queries before
    /// top-K (K points from inside it).
    pub envelope_after_top_k: bool,
    /// Views of each tree the network's answers are averaged over (1, 2, 4 or 8: groups
    /// of views, so that the average does not depend on how the tree is turned): the tree
    /// as it is, then turned a half and a quarter turn each way, then mirrored about the
    /// vertical through its crop's centre (test-time augmentation). Each view costs one
    /// more pass of the encoders and of every decoder query. Default 1 (docs/model.md).
    pub symmetries: usize,
    /// Match the cloud's top-view colour to the orthophoto's crown pixels (per-channel
    /// gains, see `post::match_colours`).
    pub colour_match: bool,
    /// Draw the bare trunk under the crown as a straight trunk of the stem diameter field
    /// allometry gives the tree's height and crown diameter (`trunk::shape`): the
    /// network's occupancy is τ-dilated, wider than a trunk, so its trunks came out twice
    /// the truth's width and ragged (docs/evaluation.md, "Trunks as trunks"). A slice is
    /// trunk within the stem's radius and a densification voxel: without
    /// [`Self::stem_queries`], one voxel, and the step seldom finds one.
    pub trunk: bool,
}

impl Default for InferenceParams {
    fn default() -> Self {
        Self {
            batch: 8,
            coarse_queries: COARSE_DEFAULT,
            fine_queries: FINE_DEFAULT.to_vec(),
            surface_queries: Some((4_096, 0.5)),
            stem_queries: Some((512, 0.6)),
            k_per_volume: 50_000.0,
            k_min: 5_000,
            k_max: 12_000,
            spread: Some((48, 0.5)),
            crown_cover: Some((0.95, 0.1)),
            density_per_m3: 30.0,
            normal_neighbours: 0,
            decode_rows: 16_384,
            dsm_envelope_margin: None,
            surface_fraction: 0.0,
            surface_gap_m: Some(5.0),
            surface_interpolated: true,
            height_envelope: true,
            envelope_queries: true,
            envelope_after_top_k: true,
            symmetries: 1,
            colour_match: true,
            trunk: true,
        }
    }
}

impl InferenceParams {
    /// Queries per tree over all passes (the first pass is a full grid of side
    /// ⌈∛coarse_queries⌉, each refinement a multiple of 8) and under the surface: the most
    /// the network is asked (with [`Self::envelope_queries`], the cells outside the
    /// envelope are not).
    pub fn query_count(&self) -> usize {
        self.coarse_side().pow(3)
            + self
                .fine_queries
                .iter()
                .map(|n| 8 * n.div_ceil(8))
                .sum::<usize>()
            + self.surface_queries.map_or(0, |(n, _)| n)
            + self.stem_queries.map_or(0, |(n, _)| n)
    }

    pub(crate) fn coarse_side(&self) -> usize {
        (self.coarse_queries as f64).cbrt().ceil() as usize
    }

    /// The version of the outputs of weights `weights_version` under these settings:
    /// `<weights>-<settings>`, 8 hex digits of SHA-256 over [`ENGINE_REVISION`] and every
    /// setting that changes the points (all but `batch` and `decode_rows`, which only change
    /// how the work is cut),
    /// so that a cache keyed by it never serves a tile made under other settings.
    pub fn version_of(&self, weights_version: &str) -> String {
        use sha2::{Digest, Sha256};
        let outputs = Self {
            batch: 0,
            decode_rows: 0,
            ..self.clone()
        };
        let digest = Sha256::digest(format!("{ENGINE_REVISION} {outputs:?}").as_bytes());
        let hex: String = digest.iter().take(4).map(|b| format!("{b:02x}")).collect();
        format!("{weights_version}-{hex}")
    }
}

/// Part of every output version: raised when the engine's code changes the points or
/// colours it makes under the same settings (2: the colour match's offset, 2026-12-21; 3:
/// the stem's queries about the crown's centre, 2026-12-24), so that no cache serves what
/// the code before made.
const ENGINE_REVISION: u32 = 3;

/// The engine's default first pass: a 16³ grid.
pub(crate) const COARSE_DEFAULT: usize = 4_096;
/// The engine's default refinements: the best 512 cells of the 16³ grid split (32³
/// resolution where the crown is), then the best 768 of those (64³); with the 4 096
/// queries under the measured surface, 18 432 queries per tree at most (and the stem's 512),
/// about 15 000 asked where the height envelope can admit points (`envelope_queries`). The two passes
/// (768 and 768 cells until 2026-12-21, without the surface queries) were chosen on the
/// tuning set (`target/tune-data`, seed 3), see docs/benchmarks.md: a third of the 49 152
/// queries of the scheme before them, and better on every metric there; the first pass
/// gave 2 048 of its queries to the surface (docs/evaluation.md, "Queries under the
/// measured surface").
pub(crate) const FINE_DEFAULT: [usize; 2] = [4_096, 6_144];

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

/// The default wgpu adapter, set up once per process: burn registers its runtime only once,
/// so a second `init_with_setup` fails ("Service already initialized"). Holds the device,
/// its label and whether it is a software adapter, or the setup error.
#[cfg(feature = "wgpu")]
fn default_wgpu() -> &'static Result<(Device, String, bool), String> {
    use burn::tensor::wgpu::wgpu::DeviceType;
    static ADAPTER: std::sync::OnceLock<Result<(Device, String, bool), String>> =
        std::sync::OnceLock::new();
    ADAPTER.get_or_init(|| {
        let (device, setup) = Device::wgpu_options()
            .device_kind(DeviceKind::DefaultDevice)
            .init_with_setup()
            .map_err(|e| e.to_string())?;
        let info = setup.adapter.get_info();
        let label = format!(
            "wgpu ({}, {:?}, {:?})",
            info.name, info.device_type, info.backend
        );
        Ok((device, label, info.device_type == DeviceType::Cpu))
    })
}

#[cfg(feature = "wgpu")]
fn wgpu_device(choice: BackendChoice) -> Result<(Device, String), ModelError> {
    match default_wgpu() {
        // A software adapter (Mesa lavapipe) runs 10–60× slower than flex here.
        Ok((_, label, true)) if choice == BackendChoice::Auto => Ok((
            Device::flex(),
            format!("cpu (burn flex; {label} is a software adapter)"),
        )),
        Ok((device, label, _)) => Ok((device.clone(), label.clone())),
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The adapter is set up once per process: asking again, from any thread, gives the same
    /// answer instead of burn's "Service already initialized".
    #[test]
    fn the_backend_can_be_chosen_twice() {
        let first = choose_device(BackendChoice::Auto).unwrap().1;
        let again = std::thread::spawn(|| choose_device(BackendChoice::Auto).unwrap().1)
            .join()
            .unwrap();
        assert_eq!(first, again);
        assert_eq!(
            choose_device(BackendChoice::Cpu).unwrap().1,
            "cpu (burn flex)"
        );
    }
}
