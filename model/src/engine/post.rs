//! Post-processing of the selected points (paper §3.4): the hull volume that sizes K,
//! densification by voxel resampling, the observed surface, colours from the nearest
//! selected point and normals by local PCA.

use rustc_hash::FxHashMap;

use glam::{DMat3, DVec3, Vec3, Vec4};
use kiddo::{KdTree, SquaredEuclidean};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::{InferenceParams, TreeCloud};

/// Volume of the convex hull of the points (in their units cubed); 0 when degenerate.
pub fn hull_volume(pts: &[[f32; 3]]) -> f64 {
    let all: Vec<Vec<f64>> = pts
        .iter()
        .map(|p| p.iter().map(|c| *c as f64).collect())
        .collect();
    let volume = |v: &[Vec<f64>]| {
        chull::ConvexHull::try_new(v, 1e-9, None)
            .map(|h| h.volume())
            .unwrap_or(0.0)
            .abs()
    };
    match hull_candidates(&all) {
        Some(kept) => volume(&kept),
        None => volume(&all),
    }
}

/// The points that may be vertices of the hull (Akl and Toussaint's heuristic): the hull of
/// the extreme points in 26 directions, and every point not strictly inside it. The hull
/// of these is the hull of all, at a fraction of chull's cost: a crown's DSM volume points
/// mostly lie inside (1 024 points, ~4 ms a tree through chull alone). None where the
/// extreme points span no volume.
fn hull_candidates(all: &[Vec<f64>]) -> Option<Vec<Vec<f64>>> {
    let dot = |p: &[f64], d: [f64; 3]| p[0] * d[0] + p[1] * d[1] + p[2] * d[2];
    let mut extreme: Vec<usize> = Vec::with_capacity(26);
    for dz in -1..=1 {
        for dy in -1..=1 {
            for dx in -1..=1 {
                if (dx, dy, dz) == (0, 0, 0) {
                    continue;
                }
                let d = [dx as f64, dy as f64, dz as f64];
                let best =
                    (0..all.len()).max_by(|&a, &b| dot(&all[a], d).total_cmp(&dot(&all[b], d)))?;
                if !extreme.contains(&best) {
                    extreme.push(best);
                }
            }
        }
    }
    let corners: Vec<Vec<f64>> = extreme.iter().map(|&i| all[i].clone()).collect();
    let (vertices, triangles) = chull::ConvexHull::try_new(&corners, 1e-9, None)
        .ok()?
        .vertices_indices();
    let v = |i: usize| DVec3::new(vertices[i][0], vertices[i][1], vertices[i][2]);
    let centre = vertices
        .iter()
        .fold(DVec3::ZERO, |s, p| s + DVec3::new(p[0], p[1], p[2]))
        / vertices.len().max(1) as f64;
    // Each facet's plane, facing out: n · (p − a) < 0 strictly inside.
    let planes: Vec<(DVec3, DVec3)> = triangles
        .chunks_exact(3)
        .filter_map(|t| {
            let (a, b, c) = (v(t[0]), v(t[1]), v(t[2]));
            let n = (b - a).cross(c - a);
            let len = n.length();
            (len > 1e-12).then(|| {
                let n = n / len;
                (if n.dot(centre - a) > 0.0 { -n } else { n }, a)
            })
        })
        .collect();
    if planes.len() < 4 {
        return None;
    }
    let size = all
        .iter()
        .fold(0.0f64, |m, p| {
            m.max(p[0].abs()).max(p[1].abs()).max(p[2].abs())
        })
        .max(1e-12);
    let margin = 1e-7 * size;
    let kept: Vec<Vec<f64>> = all
        .iter()
        .filter(|p| {
            let p = DVec3::new(p[0], p[1], p[2]);
            planes.iter().any(|(n, a)| n.dot(p - *a) > -margin)
        })
        .cloned()
        .collect();
    Some(kept)
}

/// A selected point: position (metres) and colour in [0, 1].
type Selected = ([f32; 3], [f32; 3]);

/// A point added to the selected ones, with the selected point it takes colour and normal from.
type Added = ([f32; 3], usize);

/// Densifies the selected points to `density_per_m3` over the hull (voxel resampling),
/// adds the observed surface ([`InferenceParams::surface_fraction`]), drops added points
/// outside the envelope, and gives every point the colour and (when asked for) the PCA
/// normal of its nearest selected point.
#[allow(clippy::too_many_arguments)]
pub(crate) fn finish(
    id: u64,
    pts: &[Selected],
    hull_m3: f64,
    surface: Option<&crate::HeightPatch>,
    envelope: Option<&super::HeightEnvelope>,
    p: &InferenceParams,
    rng: &mut ChaCha8Rng,
) -> TreeCloud {
    let mut tree: KdTree<f32, 3> = KdTree::with_capacity(pts.len().max(1));
    for (i, (q, _)) in pts.iter().enumerate() {
        tree.add(q, i as u64);
    }
    // The voxels' candidates only for what uses them (the evaluation neither densifies nor
    // asks for normals).
    let densifying = extra_points(pts.len(), hull_m3, p) > 0;
    let voxels = (densifying || p.normal_neighbours > 0).then(|| Voxels::of(pts, hull_m3));
    let mut added = match voxels.as_ref().filter(|_| densifying) {
        Some(v) => densify(pts, v, &tree, hull_m3, p, rng),
        None => Vec::new(),
    };
    if let Some(patch) = surface.filter(|_| p.surface_fraction > 0.0 && !pts.is_empty()) {
        added.extend(observed_surface(pts.len(), patch, &tree, p, rng));
    }
    if let Some(env) = envelope {
        added.retain(|(q, _)| env.admits(*q));
    }
    let normals = voxels
        .as_ref()
        .filter(|_| p.normal_neighbours > 0)
        .map(|v| normals(pts, v, &tree, p.normal_neighbours.max(3)));
    let mut cloud = TreeCloud {
        id,
        ..Default::default()
    };
    let own = pts.iter().enumerate().map(|(i, (q, _))| (*q, i));
    for (q, src) in own.chain(added) {
        let colour = pts[src]
            .1
            .map(|c| (c * 255.0 + 0.5).clamp(0.0, 255.0) as u8);
        match &normals {
            Some(n) => cloud.push_point(Vec3::from_array(q), colour, n[src]),
            None => cloud.push_unoriented(q, colour),
        }
    }
    cloud
}

/// Voxels of the size that holds one selected point per voxel over the hull: the occupied
/// ones in key order, the selected points in each, and the candidates around each
/// ([`VoxelCandidates`]), gathered once for densification and normals alike.
struct Voxels {
    side: f32,
    cells: Vec<[i32; 3]>,
    /// The selected points sorted by voxel (then index), by axis, and their indices.
    sorted: Sorted,
    /// Per occupied voxel (as `cells`), its points' range in `sorted`.
    members: Vec<(u32, u32)>,
    near: Vec<VoxelCandidates>,
}

/// The selected points in voxel order, by axis, with their indices: each voxel's points
/// one run, so that gathering a voxel's neighbours copies runs.
struct Sorted {
    axes: [Vec<f32>; 3],
    index: Vec<u32>,
}

/// The side of the voxels that hold one of `n` selected points each over a hull of
/// `hull_m3`: densification fills them.
pub(crate) fn voxel_side(hull_m3: f64, n: usize) -> f32 {
    (hull_m3.max(1e-6) / n.max(1) as f64).cbrt() as f32
}

impl Voxels {
    fn of(pts: &[Selected], hull_m3: f64) -> Self {
        let side = voxel_side(hull_m3, pts.len());
        let (cells, members, sorted) = sorted_voxels(pts, side);
        let runs = Runs::of(&cells, &members);
        let near = cells
            .par_iter()
            .map(|c| VoxelCandidates::around(*c, &runs, &sorted))
            .collect();
        Self {
            side,
            cells,
            sorted,
            members,
            near,
        }
    }
}

/// Each occupied voxel's run in the sorted points, looked up by voxel: a dense grid over
/// the occupied voxels' box (27 array reads per voxel's candidates instead of 27 hash
/// lookups), or a map where that box would be too large (a cloud strewn far apart).
enum Runs {
    Grid {
        least: [i32; 3],
        dims: [usize; 3],
        /// Per grid cell, x fastest: the run, or (0, 0) for an empty voxel.
        runs: Vec<(u32, u32)>,
    },
    Map(FxHashMap<[i32; 3], (u32, u32)>),
}

/// The most cells [`Runs::Grid`] allocates, 8 bytes each: 64 MiB.
const MAX_GRID_CELLS: usize = 1 << 23;

impl Runs {
    fn of(cells: &[[i32; 3]], members: &[(u32, u32)]) -> Self {
        let span = |a: usize| {
            let lo = cells.iter().map(|c| c[a]).min().unwrap_or(0);
            let hi = cells.iter().map(|c| c[a]).max().unwrap_or(0);
            (lo, (i64::from(hi) - i64::from(lo) + 1) as usize)
        };
        let (x, y, z) = (span(0), span(1), span(2));
        let size = x.1.checked_mul(y.1).and_then(|n| n.checked_mul(z.1));
        match size {
            Some(n) if n <= MAX_GRID_CELLS => {
                let (least, dims) = ([x.0, y.0, z.0], [x.1, y.1, z.1]);
                let mut runs = vec![(0, 0); n];
                for (c, m) in cells.iter().zip(members) {
                    let at = [0, 1, 2].map(|a| (c[a] - least[a]) as usize);
                    runs[at[0] + dims[0] * (at[1] + dims[1] * at[2])] = *m;
                }
                Runs::Grid { least, dims, runs }
            }
            _ => Runs::Map(cells.iter().copied().zip(members.iter().copied()).collect()),
        }
    }

    /// The run of the selected points in `cell`, if any lie there.
    fn get(&self, cell: [i32; 3]) -> Option<(u32, u32)> {
        match self {
            Runs::Grid { least, dims, runs } => {
                let mut at = [0usize; 3];
                for a in 0..3 {
                    let d = i64::from(cell[a]) - i64::from(least[a]);
                    if d < 0 || d >= dims[a] as i64 {
                        return None;
                    }
                    at[a] = d as usize;
                }
                let run = runs[at[0] + dims[0] * (at[1] + dims[1] * at[2])];
                (run.1 > run.0).then_some(run)
            }
            Runs::Map(map) => map.get(&cell).copied(),
        }
    }
}

/// The selected points by the voxel of side `side` they lie in: the occupied voxels in key
/// order, each one's run in the points sorted by voxel and then index, and those points.
fn sorted_voxels(pts: &[Selected], side: f32) -> (Vec<[i32; 3]>, Vec<(u32, u32)>, Sorted) {
    let mut order: Vec<([i32; 3], u32)> = pts
        .iter()
        .enumerate()
        .map(|(i, (q, _))| (q.map(|v| (v / side).floor() as i32), i as u32))
        .collect();
    order.sort_unstable();
    let (mut cells, mut members) = (Vec::new(), Vec::new());
    let mut start = 0;
    for j in 1..=order.len() {
        if j == order.len() || order[j].0 != order[start].0 {
            cells.push(order[start].0);
            members.push((start as u32, j as u32));
            start = j;
        }
    }
    let sorted = Sorted {
        axes: [0, 1, 2].map(|a| order.iter().map(|&(_, i)| pts[i as usize].0[a]).collect()),
        index: order.iter().map(|&(_, i)| i).collect(),
    };
    (cells, members, sorted)
}

/// The points densification adds to `selected` ones over a hull of `hull_m3`: up to
/// `density_per_m3` over the hull, none when the selection is that dense already or empty.
fn extra_points(selected: usize, hull_m3: f64, p: &InferenceParams) -> usize {
    let target = (p.density_per_m3 * hull_m3) as usize;
    if p.density_per_m3 <= 0.0 || selected == 0 {
        return 0;
    }
    target.saturating_sub(selected)
}

/// Densification to `density_per_m3` over the hull: each occupied voxel gets extra points
/// uniformly inside it (as many each, the first voxels in key order one more), each with its
/// nearest selected point.
fn densify(
    pts: &[Selected],
    voxels: &Voxels,
    tree: &KdTree<f32, 3>,
    hull_m3: f64,
    p: &InferenceParams,
    rng: &mut ChaCha8Rng,
) -> Vec<Added> {
    let extra = extra_points(pts.len(), hull_m3, p);
    if extra == 0 {
        return Vec::new();
    }
    let voxel = voxels.side;
    let keys = &voxels.cells;
    let (each, rest) = (extra / keys.len(), extra % keys.len());
    let mut positions: Vec<[f32; 3]> = Vec::with_capacity(extra);
    let mut spans = Vec::with_capacity(keys.len());
    for (j, cell) in keys.iter().enumerate() {
        let n = each + usize::from(j < rest);
        spans.push((j, positions.len(), n));
        for _ in 0..n {
            positions.push([0, 1, 2].map(|a| (cell[a] as f32 + rng.random::<f32>()) * voxel));
        }
    }
    let positions = &positions;
    let sources: Vec<Vec<usize>> = spans
        .par_iter()
        .map(|&(j, start, n)| {
            let near = &voxels.near[j];
            positions[start..start + n]
                .iter()
                .map(|q| {
                    near.nearest(q, voxel)
                        .unwrap_or_else(|| tree.nearest_one::<SquaredEuclidean>(q).item as usize)
                })
                .collect()
        })
        .collect();
    positions
        .iter()
        .copied()
        .zip(sources.into_iter().flatten())
        .collect()
}

/// The observed surface over the crown cells, `surface_fraction` points per selected point
/// (so served and evaluated clouds hold the same share whatever the densification), each
/// with its nearest selected point; with a gap, only those within it of a selected point.
fn observed_surface(
    selected: usize,
    patch: &crate::HeightPatch,
    tree: &KdTree<f32, 3>,
    p: &InferenceParams,
    rng: &mut ChaCha8Rng,
) -> Vec<Added> {
    let n = (p.surface_fraction * selected as f32).round() as usize;
    let g2 = p.surface_gap_m.map_or(f32::INFINITY, |g| g * g);
    let points = if p.surface_interpolated {
        patch.interpolated_surface_points(n, rng)
    } else {
        patch.surface_points(n, rng)
    };
    points
        .into_par_iter()
        .filter_map(|q| {
            let near = tree.nearest_one::<SquaredEuclidean>(&q);
            (near.distance <= g2).then_some((q, near.item as usize))
        })
        .collect()
}

/// Normals by PCA over each selected point's neighbourhood: the selected points within one
/// voxel side (exactly, from the 27 voxels around), or its `k` nearest where fewer than
/// k / 2 lie so close. Added points take their nearest selected point's normal: nearly the
/// same neighbourhood at a fraction of the cost of one PCA per output point. In parallel: a
/// tile often holds one or two trees, and the trees' own parallelism would leave a core idle.
fn normals(pts: &[Selected], voxels: &Voxels, tree: &KdTree<f32, 3>, k: usize) -> Vec<Vec3> {
    let voxel = voxels.side;
    let per_voxel: Vec<Vec<(u32, Vec3)>> = voxels
        .members
        .par_iter()
        .zip(&voxels.near)
        .map(|(&(start, end), near)| {
            voxels.sorted.index[start as usize..end as usize]
                .iter()
                .map(|&i| {
                    let q = pts[i as usize].0;
                    let close = near.within(&q, voxel);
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
    normals
}

/// Brings the cloud's colour seen from above to the orthophoto's over the crown: one gain per
/// channel (within ½ … 2) so the mean colour of the top view ([`crate::quality::
/// top_view_colour`]) becomes the mean of the orthophoto's crown pixels, keeping the
/// network's variation between points (shading, trunk against foliage); where the gain
/// alone cannot reach it, an offset makes up the rest (a blue-grey survey against the
/// network's greens: the gain stops at 2, the mean still arrives). The orthophoto is the
/// crown's colour measured from above; the network's colours come from synthetic training
/// data whose palette real imagery does not share.
pub(crate) fn match_colours(cloud: &mut TreeCloud, patch: &crate::HeightPatch, target: [u8; 3]) {
    let Some(top) = crate::quality::top_view_colour(&cloud.positions, &cloud.colours, patch) else {
        return;
    };
    let wanted: [f32; 3] =
        [0, 1, 2].map(|k| (f32::from(target[k]) + 1.0) / (f32::from(top[k]) + 1.0));
    let gain = wanted.map(|g| g.clamp(0.5, 2.0));
    let offset: [f32; 3] = [0, 1, 2].map(|k| {
        if gain[k] == wanted[k] {
            0.0
        } else {
            f32::from(target[k]) - gain[k] * f32::from(top[k])
        }
    });
    for c in &mut cloud.colours {
        *c = [0, 1, 2].map(|k| {
            (f32::from(c[k]) * gain[k] + offset[k])
                .round()
                .clamp(0.0, 255.0) as u8
        });
    }
}

/// The selected points of the 27 voxels around one voxel: for a query inside that voxel,
/// one of them within a voxel's side is the nearest of all selected points (any point
/// outside those voxels is farther than that along some axis). Gathered once per voxel,
/// for the ~10–20 points densification adds to it and the normals of its own points: a few
/// dozen distance tests each instead of a k-d tree query from the root (kiddo: ~320 ns
/// each, 80 000 per tree; measured 2.5× slower than this on the cold tiles of `make
/// bench-cold`). Kept by axis four at a time (glam's `Vec4`, SIMD lanes on x86 and ARM),
/// padded far away, so that [`Self::nearest`] tests four candidates at once.
struct VoxelCandidates {
    /// The candidates' coordinates by axis and their indices among the selected points as
    /// floats (exact below 2²⁴), four at a time.
    lanes: Vec<[Vec4; 4]>,
}

/// Four candidates' x, y, z and index before any is filled in: the padding lies infinitely
/// far, never nearer than a point, never within a radius.
const EMPTY_LANE: [[f32; 4]; 4] = [
    [f32::INFINITY; 4],
    [f32::INFINITY; 4],
    [f32::INFINITY; 4],
    [f32::MAX; 4],
];

impl VoxelCandidates {
    fn around(cell: [i32; 3], runs: &Runs, sorted: &Sorted) -> Self {
        let mut lanes: Vec<[Vec4; 4]> = Vec::new();
        let mut lane = EMPTY_LANE;
        let mut filled = 0;
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let Some((start, end)) = runs.get([cell[0] + dx, cell[1] + dy, cell[2] + dz])
                    else {
                        continue;
                    };
                    for j in start as usize..end as usize {
                        for (axis, values) in lane.iter_mut().zip(&sorted.axes) {
                            axis[filled] = values[j];
                        }
                        lane[3][filled] = sorted.index[j] as f32;
                        filled += 1;
                        if filled == 4 {
                            lanes.push(lane.map(Vec4::from_array));
                            lane = EMPTY_LANE;
                            filled = 0;
                        }
                    }
                }
            }
        }
        if filled > 0 {
            lanes.push(lane.map(Vec4::from_array));
        }
        Self { lanes }
    }

    /// The squared distances from `q` to four candidates.
    fn distances(lane: &[Vec4; 4], q: &[f32; 3]) -> Vec4 {
        let (a, b, c) = (
            lane[0] - Vec4::splat(q[0]),
            lane[1] - Vec4::splat(q[1]),
            lane[2] - Vec4::splat(q[2]),
        );
        a * a + b * b + c * c
    }

    /// The candidates' positions within `radius` (at most a voxel's side) of `q`, in the
    /// candidates' order: all selected points that close.
    fn within<'a>(
        &'a self,
        q: &'a [f32; 3],
        radius: f32,
    ) -> impl Iterator<Item = [f32; 3]> + Clone + 'a {
        let r2 = radius * radius;
        self.lanes.iter().flat_map(move |lane| {
            let d = Self::distances(lane, q).to_array();
            (0..4)
                .filter(move |&k| d[k] <= r2)
                .map(move |k| [lane[0][k], lane[1][k], lane[2][k]])
        })
    }

    /// The nearest candidate to `q` (the lower index on a tie) if it lies within `voxel`;
    /// None: the answer may lie farther out. The least distance, then the lowest index at
    /// it: two passes without branches.
    fn nearest(&self, q: &[f32; 3], voxel: f32) -> Option<usize> {
        let mut least = Vec4::INFINITY;
        for lane in &self.lanes {
            least = least.min(Self::distances(lane, q));
        }
        let best = least.min_element();
        if best > voxel * voxel {
            return None;
        }
        let mut pick = Vec4::splat(f32::MAX);
        for lane in &self.lanes {
            let at = Self::distances(lane, q).cmpeq(Vec4::splat(best));
            pick = pick.min(Vec4::select(at, lane[3], Vec4::splat(f32::MAX)));
        }
        Some(pick.min_element() as usize)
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn matched_colours_take_the_orthophotos_mean_and_keep_their_variation() {
        let patch = crate::HeightPatch {
            cell_m: 1.0,
            width: 2,
            height: 1,
            origin: [0.0, 0.5],
            heights: vec![5.0, 5.0],
            crown: vec![true, true],
        };
        let mut cloud = TreeCloud::default();
        cloud.push_point(Vec3::new(0.5, 0.0, 5.0), [40, 80, 40], Vec3::Z);
        cloud.push_point(Vec3::new(1.5, 0.0, 5.0), [60, 120, 60], Vec3::Z);
        cloud.push_point(Vec3::new(1.5, 0.0, 1.0), [30, 30, 30], Vec3::Z);
        // Matched: the top view's mean within 2 of the target in every channel.
        let matched = |cloud: &mut TreeCloud, target: [u8; 3]| {
            match_colours(cloud, &patch, target);
            let top =
                crate::quality::top_view_colour(&cloud.positions, &cloud.colours, &patch).unwrap();
            (0..3).all(|k| (top[k] as i32 - target[k] as i32).abs() <= 2)
        };
        assert!(matched(&mut cloud, [100, 100, 50]), "{:?}", cloud.colours);
        // The brighter point stays brighter; the hidden one is scaled alike.
        assert!(cloud.colours[1][1] > cloud.colours[0][1]);
        assert!(cloud.colours[2][1] < cloud.colours[0][1]);
        // A target beyond the gains' range (blue 4 × the top view's, red a fifth): the
        // offset brings the mean there all the same, and the variation stays.
        let mut cloud = TreeCloud::default();
        cloud.push_point(Vec3::new(0.5, 0.0, 5.0), [100, 80, 20], Vec3::Z);
        cloud.push_point(Vec3::new(1.5, 0.0, 5.0), [140, 120, 40], Vec3::Z);
        assert!(matched(&mut cloud, [24, 100, 120]), "{:?}", cloud.colours);
        assert!(
            (0..3).all(|k| cloud.colours[1][k] > cloud.colours[0][k]),
            "{:?}",
            cloud.colours
        );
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
    fn runs_are_looked_up_alike_on_the_grid_and_in_the_map() {
        let cells = [[-3, 0, 2], [-3, 1, 2], [4, -2, 0]];
        let members = [(0, 2), (2, 3), (3, 7)];
        // Far apart: the box would be too large for a grid.
        let far = [[0, 0, 0], [1 << 20, 1 << 20, 1 << 20]];
        for (cells, members) in [(&cells[..], &members[..]), (&far[..], &members[..2])] {
            let runs = Runs::of(cells, members);
            assert_eq!(matches!(runs, Runs::Grid { .. }), cells.len() == 3);
            for (c, m) in cells.iter().zip(members) {
                assert_eq!(runs.get(*c), Some(*m));
            }
            for empty in [[-3, 0, 1], [4, -2, 1], [-4, 0, 2], [5, 1, 2], [1, 1, 1]] {
                assert_eq!(runs.get(empty), None, "{empty:?}");
            }
        }
    }

    #[test]
    fn voxel_candidates_give_the_nearest_selected_point() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut pts: Vec<([f32; 3], [f32; 3])> = (0..600)
            .map(|_| {
                (
                    [rng.random(), rng.random(), rng.random::<f32>() * 0.5],
                    [0.0; 3],
                )
            })
            .collect();
        // Duplicates at higher indices: a tie goes to the lower index.
        pts.extend(pts[..100].to_vec());
        let voxel = 0.08f32;
        let (cells, members, sorted) = sorted_voxels(&pts, voxel);
        let runs = Runs::of(&cells, &members);
        assert!(matches!(runs, Runs::Grid { .. }));
        let map = Runs::Map(cells.iter().copied().zip(members.iter().copied()).collect());
        // Each voxel's run holds exactly its points, in index order.
        for (cell, &(start, end)) in cells.iter().zip(&members) {
            let want: Vec<u32> = (0..pts.len() as u32)
                .filter(|&i| pts[i as usize].0.map(|v| (v / voxel).floor() as i32) == *cell)
                .collect();
            assert_eq!(sorted.index[start as usize..end as usize], want[..]);
        }
        assert!(cells.windows(2).all(|w| w[0] < w[1]));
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
        for cell in &cells {
            let near = VoxelCandidates::around(*cell, &runs, &sorted);
            // The grid gathers what the map does, in the same order (the box's edges too).
            assert_eq!(
                near.lanes,
                VoxelCandidates::around(*cell, &map, &sorted).lanes
            );
            for _ in 0..5 {
                let q = [0, 1, 2].map(|a| (cell[a] as f32 + rng.random::<f32>()) * voxel);
                tested += 1;
                if let Some(i) = near.nearest(&q, voxel) {
                    answered += 1;
                    assert_eq!(i, brute(&q), "{q:?}");
                }
                // Within: exactly the points that close.
                let r = voxel * 0.9;
                let mut got: Vec<[f32; 3]> = near.within(&q, r).collect();
                got.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
                let mut want: Vec<[f32; 3]> = pts
                    .iter()
                    .map(|p| p.0)
                    .filter(|p| {
                        (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)
                            <= r * r
                    })
                    .collect();
                want.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
                assert_eq!(got, want);
            }
        }
        // Most queries are answered without the k-d tree.
        assert!(answered * 10 > tested * 7, "{answered} of {tested}");
    }

    #[test]
    fn the_hull_of_the_candidates_is_the_hull_of_all() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let chull_all = |pts: &[[f32; 3]]| {
            let v: Vec<Vec<f64>> = pts.iter().map(|p| p.map(f64::from).to_vec()).collect();
            chull::ConvexHull::try_new(&v, 1e-9, None).map(|h| h.volume().abs())
        };
        for n in [30, 300, 1024] {
            // A crown's DSM volume: columns from the ground up to a dome.
            let pts: Vec<[f32; 3]> = (0..n)
                .map(|_| {
                    let (x, y) = (
                        rng.random::<f32>() * 2.0 - 1.0,
                        rng.random::<f32>() * 2.0 - 1.0,
                    );
                    let top = (1.5 - x * x - y * y).max(0.1);
                    [x, y, top * rng.random::<f32>()]
                })
                .collect();
            let all: Vec<Vec<f64>> = pts.iter().map(|p| p.map(f64::from).to_vec()).collect();
            let kept = hull_candidates(&all).expect("a volume");
            assert!(kept.len() < n, "{} of {n}", kept.len());
            let want = chull_all(&pts).unwrap();
            let got = hull_volume(&pts);
            assert!((got - want).abs() <= 1e-9 * want, "{got} against {want}");
        }
        // Flat: no volume, the same answer as chull's own.
        let flat: Vec<[f32; 3]> = (0..50)
            .map(|i| [i as f32, (i * 7 % 5) as f32, 0.0])
            .collect();
        assert_eq!(hull_volume(&flat), chull_all(&flat).unwrap_or(0.0));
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
