//! Levels of detail of the 3D Tiles content: every reconstructed tree thinned once into
//! nested point sets, so a tree is reconstructed once and every level shows the same points.
//!
//! - Level 0 is what the leaves (the content zoom, [`Dataset::tileset_zoom`]) carry: the
//!   tree's points thinned to one per voxel of `spacing_m` ground metres. Level ℓ keeps one
//!   per voxel of `spacing_m · 2^ℓ`, the content of the tiles ℓ zooms above the leaves.
//! - The voxels are aligned to one grid for the whole dataset (the voxels of level ℓ + 1
//!   are unions of 2 × 2 × 2 voxels of level ℓ), and each voxel keeps its point of the
//!   smallest priority (a hash of the tree id and the point's index). So level ℓ + 1 is a
//!   subset of level ℓ: the same points, fewer of them. Trees are thinned each on its own,
//!   so a tree's levels do not depend on which tile asks.
//! - A [`LodTile`] holds the trees of one tile with their points sorted by level, coarsest
//!   first, so a level is a prefix of every tree's points. It is what the content of the
//!   inner tiles is built from (the union of the leaves below, each tree cut to the level's
//!   prefix), stored in the cache in the compact binary layout of [`LodTile::to_bytes`].

use rayon::prelude::*;

use crate::{Dataset, TileId, TileOutput, TileTree, TilesError};
use treeon_model::TreeCloud;

/// How a dataset's content is thinned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LodSpec {
    /// The zoom of the leaves (level 0).
    pub leaf_zoom: u8,
    /// Levels above the leaves that carry content: zooms `leaf_zoom - levels ..= leaf_zoom`.
    pub levels: u8,
    /// Point spacing of level 0, ground metres.
    pub spacing_m: f64,
    /// CRS units per ground metre, dataset-wide (the voxel grid is one grid in CRS units).
    pub map_per_metre: f64,
}

impl LodSpec {
    pub fn of(ds: &Dataset) -> LodSpec {
        LodSpec {
            leaf_zoom: ds.tileset_zoom(),
            levels: ds.lod_levels(),
            spacing_m: ds.config.point_spacing_m,
            map_per_metre: ds.centre_scale,
        }
    }

    /// The level of a tile at zoom `z`: 0 at and below the leaves, `leaf_zoom - z` above;
    /// `None` above the shallowest level with content.
    pub fn level(&self, z: u8) -> Option<u8> {
        let up = self.leaf_zoom.saturating_sub(z);
        (up <= self.levels).then_some(up)
    }

    /// Whether tiles at zoom `z` hold thinned trees: the leaves and the levels above them.
    pub fn has_content(&self, z: u8) -> bool {
        self.level(z).is_some() && z <= self.leaf_zoom
    }

    /// The point spacing of `level`, ground metres: its geometric error.
    pub fn spacing(&self, level: u8) -> f64 {
        self.spacing_m * f64::from(1u32 << level)
    }

    /// The leaf tiles under `tile` (the tile itself at or below the leaf zoom).
    pub fn leaves_under(&self, tile: TileId) -> Vec<TileId> {
        if tile.z >= self.leaf_zoom {
            return vec![tile];
        }
        let k = self.leaf_zoom - tile.z;
        let n = 1u32 << k;
        let mut out = Vec::with_capacity((n * n) as usize);
        for dx in 0..n {
            for dy in 0..n {
                out.push(TileId {
                    z: self.leaf_zoom,
                    x: (tile.x << k) + dx,
                    y: (tile.y << k) + dy,
                });
            }
        }
        out
    }
}

/// One tree with its points sorted by level, coarsest first.
#[derive(Debug, Clone, PartialEq)]
pub struct LodTree {
    pub tree: TileTree,
    /// Offsets from the apex and ground, metres (as in [`TreeCloud`]).
    pub positions: Vec<[f32; 3]>,
    pub colours: Vec<[u8; 3]>,
    /// `at_least[ℓ]`: how many of the points (a prefix) belong to level ℓ.
    pub at_least: Vec<u32>,
}

/// The trees of one tile at every level.
#[derive(Debug, Clone, PartialEq)]
pub struct LodTile {
    pub levels: u8,
    pub trees: Vec<LodTree>,
}

/// A 64-bit mix (splitmix64's finaliser): the points' priorities.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Interleaves the low 21 bits of three integers (a Morton code): points in this order are
/// near their predecessors, which the vertex codec compresses best.
fn morton(v: [i64; 3]) -> u64 {
    fn spread(x: i64) -> u64 {
        let mut x = (x as u64) & 0x1f_ffff;
        x = (x | (x << 32)) & 0x1f_0000_0000_ffff;
        x = (x | (x << 16)) & 0x1f_0000_ff00_00ff;
        x = (x | (x << 8)) & 0x100f_00f0_0f00_f00f;
        x = (x | (x << 4)) & 0x10c3_0c30_c30c_30c3;
        (x | (x << 2)) & 0x1249_2492_4924_9249
    }
    spread(v[0]) | (spread(v[1]) << 1) | (spread(v[2]) << 2)
}

/// The level of every point of one tree (−1: in no level), thinned as the module says, and
/// the level-0 survivors in the Morton order of their level-0 voxels.
///
/// Without a map per level: the voxel of level ℓ is the level-0 voxel shifted right by ℓ
/// (exact: the spacings are powers of two apart), so in the Morton order of the level-0
/// voxels (relative to a corner aligned to the coarsest level) every voxel of every level
/// is one run. One sort by code, the least priority of each run kept, then per level one
/// pass over the survivors of the level below keeps the least priority of each run.
fn point_levels(tree: &TileTree, cloud: &TreeCloud, spec: &LodSpec) -> (Vec<i8>, Vec<usize>) {
    let n = cloud.len();
    // Ground metres on the dataset-wide grid: CRS units over the dataset's scale.
    let base: Vec<[i64; 3]> = cloud
        .positions
        .iter()
        .map(|p| {
            [
                (tree.x + p[0] as f64 * tree.scale) / spec.map_per_metre,
                (tree.y + p[1] as f64 * tree.scale) / spec.map_per_metre,
                tree.ground_z + p[2] as f64,
            ]
            .map(|v| (v / spec.spacing_m).floor() as i64)
        })
        .collect();
    let priority = |i: usize| mix(tree.id.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ i as u64);
    let top = u32::from(spec.levels);
    let corner = [0, 1, 2].map(|a| {
        let least = base.iter().map(|b| b[a]).min().unwrap_or(0);
        (least >> top) << top
    });
    // A tree spans far fewer than 2²¹ voxels; the clamp only keeps a corrupt cloud in range.
    let code = |b: &[i64; 3]| morton([0, 1, 2].map(|a| (b[a] - corner[a]).clamp(0, (1 << 21) - 1)));
    let codes: Vec<u64> = base.iter().map(code).collect();
    let mut survivors = thinned(by_code(&codes, priority), 0);
    let mut level = vec![-1i8; n];
    for &(_, _, i) in &survivors {
        level[i] = 0;
    }
    let in_order: Vec<usize> = survivors.iter().map(|&(_, _, i)| i).collect();
    for l in 1..=spec.levels {
        survivors = thinned(survivors, 3 * u32::from(l));
        for &(_, _, i) in &survivors {
            level[i] = l as i8;
        }
    }
    (level, in_order)
}

/// The least priority of each run of codes equal after a right `shift`; on a tie the first
/// (the points come in index order within a run, so the lower index).
fn thinned(points: Vec<(u64, u64, usize)>, shift: u32) -> Vec<(u64, u64, usize)> {
    let mut kept: Vec<(u64, u64, usize)> = Vec::with_capacity(points.len());
    for s in points {
        match kept.last_mut() {
            Some(k) if k.0 >> shift == s.0 >> shift => {
                if s.1 < k.1 {
                    *k = s;
                }
            }
            _ => kept.push(s),
        }
    }
    kept
}

/// Bits of a point's index beside its code in one sort key ([`by_code`]).
const INDEX_BITS: u32 = 24;

/// Every point as (code, priority, index), sorted by code, then index. A tree's codes span
/// a few dozen bits, so code and index share one `u64` sort key (a third of the bytes
/// triples would move); a cloud beyond that sorts (code, index) pairs.
fn by_code(codes: &[u64], priority: impl Fn(usize) -> u64) -> Vec<(u64, u64, usize)> {
    let fits = codes.len() < 1 << INDEX_BITS && codes.iter().all(|&c| c < 1 << (64 - INDEX_BITS));
    let order: Vec<usize> = if fits {
        let mut keys: Vec<u64> = codes
            .iter()
            .enumerate()
            .map(|(i, &c)| (c << INDEX_BITS) | i as u64)
            .collect();
        keys.sort_unstable();
        keys.iter()
            .map(|k| (k & ((1 << INDEX_BITS) - 1)) as usize)
            .collect()
    } else {
        let mut keys: Vec<(u64, usize)> = codes.iter().copied().zip(0..).collect();
        keys.sort_unstable();
        keys.into_iter().map(|(_, i)| i).collect()
    };
    order
        .into_iter()
        .map(|i| (codes[i], priority(i), i))
        .collect()
}

impl LodTree {
    /// The points of `cloud` in level 0, sorted by level (coarsest first), each level in
    /// Morton order of its voxels.
    pub fn new(tree: &TileTree, cloud: &TreeCloud, spec: &LodSpec) -> LodTree {
        let (level, order) = point_levels(tree, cloud, spec);
        let levels = usize::from(spec.levels);
        // Coarsest level first, each in Morton order: counted by level, then placed.
        let mut count = vec![0u32; levels + 1];
        for &i in &order {
            count[level[i] as usize] += 1;
        }
        let mut at_least = vec![0u32; levels + 1];
        let mut above = 0;
        for l in (0..=levels).rev() {
            above += count[l];
            at_least[l] = above;
        }
        // Level l's first slot: the points of the levels above it.
        let mut next: Vec<usize> = (0..=levels)
            .map(|l| (at_least[l] - count[l]) as usize)
            .collect();
        let mut kept = vec![0usize; order.len()];
        for &i in &order {
            let at = &mut next[level[i] as usize];
            kept[*at] = i;
            *at += 1;
        }
        LodTree {
            tree: tree.clone(),
            positions: kept.iter().map(|&i| cloud.positions[i]).collect(),
            colours: kept.iter().map(|&i| cloud.colours[i]).collect(),
            at_least,
        }
    }
}

/// Layout version of [`LodTile::to_bytes`].
const MAGIC: &[u8; 8] = b"TREELOD1";

impl LodTile {
    /// Every tree of a computed tile, thinned (the trees in parallel).
    pub fn from_output(out: &TileOutput, spec: &LodSpec) -> LodTile {
        LodTile {
            levels: spec.levels,
            trees: out
                .trees
                .par_iter()
                .zip(&out.clouds)
                .map(|(t, c)| LodTree::new(t, c, spec))
                .collect(),
        }
    }

    /// The trees of `parts` (the leaves under one tile) at `level`, as a tile the encoders
    /// take (trees without a point at that level are left out).
    pub fn output(parts: &[LodTile], level: u8, tile: Option<TileId>) -> TileOutput {
        let mut out = TileOutput {
            tile,
            bounds: None,
            trees: Vec::new(),
            clouds: Vec::new(),
            timings: Default::default(),
        };
        for t in parts.iter().flat_map(|p| &p.trees) {
            let n = t.at_least.get(level as usize).copied().unwrap_or(0) as usize;
            if n == 0 {
                continue;
            }
            out.trees.push(t.tree.clone());
            out.clouds.push(TreeCloud {
                id: t.tree.id,
                positions: t.positions[..n].to_vec(),
                colours: t.colours[..n].to_vec(),
                normals: Vec::new(),
            });
        }
        out
    }

    /// The compact binary layout (little endian): magic, levels, tree count; per tree its
    /// fields, point count, `at_least`, positions (3 × f32) and colours (3 × u8).
    pub fn to_bytes(&self) -> Vec<u8> {
        let points: usize = self.trees.iter().map(|t| t.positions.len()).sum();
        let mut b = Vec::with_capacity(16 + self.trees.len() * 96 + points * 15);
        b.extend_from_slice(MAGIC);
        b.push(self.levels);
        b.extend_from_slice(&(self.trees.len() as u32).to_le_bytes());
        for t in &self.trees {
            let r = &t.tree;
            b.extend_from_slice(&r.id.to_le_bytes());
            for v in [
                r.x,
                r.y,
                r.ground_z,
                r.height_m,
                r.crown_area_m2,
                r.crown_diameter_m,
                r.crown_radius_m,
                r.scale,
            ] {
                b.extend_from_slice(&v.to_le_bytes());
            }
            b.push(r.isolated as u8);
            b.extend_from_slice(&r.confidence.to_le_bytes());
            b.extend_from_slice(&(t.positions.len() as u32).to_le_bytes());
            for n in &t.at_least {
                b.extend_from_slice(&n.to_le_bytes());
            }
            for p in &t.positions {
                for v in p {
                    b.extend_from_slice(&v.to_le_bytes());
                }
            }
            for c in &t.colours {
                b.extend_from_slice(c);
            }
        }
        b
    }

    /// Reads [`Self::to_bytes`]'s layout (crowns are not stored: empty outlines).
    pub fn from_bytes(bytes: &[u8]) -> Result<LodTile, TilesError> {
        let mut r = Reader { bytes, at: 0 };
        if r.take(8)? != MAGIC {
            return Err(TilesError::LodTile("not a level-of-detail tile".into()));
        }
        let levels = r.take(1)?[0];
        let count = r.u32()? as usize;
        let mut trees = Vec::with_capacity(count.min(1 << 16));
        for _ in 0..count {
            let id = r.u64()?;
            let mut f = [0f64; 8];
            for v in &mut f {
                *v = r.f64()?;
            }
            let isolated = r.take(1)?[0] != 0;
            let confidence = r.f32()?;
            let n = r.u32()? as usize;
            let at_least = (0..=levels)
                .map(|_| r.u32())
                .collect::<Result<Vec<_>, _>>()?;
            if at_least.iter().any(|&a| a as usize > n) {
                return Err(TilesError::LodTile(format!(
                    "tree {id}: level counts past its {n} points"
                )));
            }
            let raw = r.take(n.checked_mul(12).ok_or_else(|| r.short())?)?;
            let positions = raw
                .chunks_exact(12)
                .map(|c| {
                    [0, 4, 8].map(|o| f32::from_le_bytes(c[o..o + 4].try_into().expect("4 bytes")))
                })
                .collect();
            let colours = r
                .take(n * 3)?
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect();
            trees.push(LodTree {
                tree: TileTree {
                    id,
                    x: f[0],
                    y: f[1],
                    ground_z: f[2],
                    height_m: f[3],
                    crown_area_m2: f[4],
                    crown_diameter_m: f[5],
                    crown_radius_m: f[6],
                    isolated,
                    confidence,
                    crown: geo::Polygon::new(geo::LineString::new(Vec::new()), Vec::new()),
                    scale: f[7],
                },
                positions,
                colours,
                at_least,
            });
        }
        if r.at != bytes.len() {
            return Err(TilesError::LodTile("bytes left after the last tree".into()));
        }
        Ok(LodTile { levels, trees })
    }
}

/// A cursor over [`LodTile::to_bytes`]'s layout.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn short(&self) -> TilesError {
        TilesError::LodTile(format!("cut short at byte {}", self.at))
    }

    fn take(&mut self, n: usize) -> Result<&[u8], TilesError> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len());
        let end = end.ok_or_else(|| self.short())?;
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], TilesError> {
        Ok(self.take(N)?.try_into().expect("N bytes"))
    }

    fn u32(&mut self) -> Result<u32, TilesError> {
        Ok(u32::from_le_bytes(self.array()?))
    }
    fn u64(&mut self) -> Result<u64, TilesError> {
        Ok(u64::from_le_bytes(self.array()?))
    }
    fn f32(&mut self) -> Result<f32, TilesError> {
        Ok(f32::from_le_bytes(self.array()?))
    }
    fn f64(&mut self) -> Result<f64, TilesError> {
        Ok(f64::from_le_bytes(self.array()?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(levels: u8) -> LodSpec {
        LodSpec {
            leaf_zoom: 18,
            levels,
            spacing_m: 0.5,
            map_per_metre: 1.0,
        }
    }

    /// A crown: `n` points filling a 6 m ball over a 2 m trunk, at (x, y).
    fn tree_and_cloud(id: u64, x: f64, n: usize) -> (TileTree, TreeCloud) {
        let mut positions = Vec::with_capacity(n);
        let mut s = id;
        while positions.len() < n {
            let r = [0, 1, 2].map(|_| {
                s = mix(s.wrapping_add(1));
                (s >> 11) as f32 / (1u64 << 53) as f32 * 12.0 - 6.0
            });
            if r.iter().map(|v| v * v).sum::<f32>() <= 36.0 {
                positions.push([r[0], r[1], r[2] + 8.0]);
            }
        }
        let colours = (0..n).map(|i| [(i % 256) as u8, 100, 50]).collect();
        let tree = TileTree {
            id,
            x,
            y: 5_000.0,
            ground_z: 300.0,
            height_m: 14.0,
            crown_area_m2: 113.0,
            crown_diameter_m: 12.0,
            crown_radius_m: 6.0,
            isolated: true,
            confidence: 0.9,
            crown: geo::Polygon::new(geo::LineString::new(Vec::new()), Vec::new()),
            scale: 1.0,
        };
        let cloud = TreeCloud {
            id,
            positions,
            colours,
            normals: vec![[0.0, 0.0, 1.0]; n],
        };
        (tree, cloud)
    }

    #[test]
    fn levels_are_nested_prefixes_one_point_per_voxel() {
        let (tree, cloud) = tree_and_cloud(7, 1_000.3, 20_000);
        let s = spec(3);
        let t = LodTree::new(&tree, &cloud, &s);
        // Fewer points per level, each level a prefix of the one below.
        assert_eq!(t.at_least.len(), 4);
        assert!(
            t.at_least.windows(2).all(|w| w[0] > w[1] && w[1] > 0),
            "{:?}",
            t.at_least
        );
        assert!((t.at_least[0] as usize) < cloud.len());
        // At every level, at most one point per voxel of that level's spacing, and every
        // voxel the full cloud touches holds one (nothing is lost but density).
        for l in 0..=3u8 {
            let size = s.spacing(l);
            let key = |p: &[f32; 3]| {
                [
                    ((tree.x + p[0] as f64) / size).floor() as i64,
                    ((tree.y + p[1] as f64) / size).floor() as i64,
                    ((tree.ground_z + p[2] as f64) / size).floor() as i64,
                ]
            };
            let n = t.at_least[l as usize] as usize;
            let mut seen = std::collections::HashSet::new();
            assert!(
                t.positions[..n].iter().all(|p| seen.insert(key(p))),
                "level {l}"
            );
            let all: std::collections::HashSet<_> = cloud.positions.iter().map(key).collect();
            assert_eq!(seen, all, "level {l}");
        }
        // Every kept point is one of the cloud's, with its colour.
        for (p, c) in t.positions.iter().zip(&t.colours) {
            let i = cloud.positions.iter().position(|q| q == p).unwrap();
            assert_eq!(cloud.colours[i], *c);
        }
    }

    #[test]
    fn level_zero_keeps_each_codes_least_priority_by_either_key() {
        let level_zero = |codes: &[u64], priority| thinned(by_code(codes, priority), 0);
        // The triples sorted and the first of each code kept: what level 0 is.
        let reference = |codes: &[u64], priority: &dyn Fn(usize) -> u64| {
            let mut all: Vec<(u64, u64, usize)> = codes
                .iter()
                .enumerate()
                .map(|(i, &c)| (c, priority(i), i))
                .collect();
            all.sort_unstable();
            all.dedup_by_key(|t| t.0);
            all
        };
        // Few distinct priorities, so that ties fall to the lower index.
        let priority = |i: usize| mix(i as u64) % 5;
        let small: Vec<u64> = (0..5_000u64).map(|i| mix(i) % 700).collect();
        // Codes past the packed key's 40 bits take the triples' sort.
        let large: Vec<u64> = small.iter().map(|c| c << 45 | 3).collect();
        for codes in [&small, &large] {
            assert_eq!(level_zero(codes, priority), reference(codes, &priority));
        }
        assert!(level_zero(&[], priority).is_empty());
    }

    #[test]
    fn a_tree_thins_the_same_whichever_tile_asks_and_levels_never_grow() {
        let (tree, cloud) = tree_and_cloud(11, 2_000.0, 8_000);
        let a = LodTree::new(&tree, &cloud, &spec(2));
        let b = LodTree::new(&tree, &cloud, &spec(2));
        assert_eq!(a, b);
        // More levels keep the same points at the levels both have.
        let c = LodTree::new(&tree, &cloud, &spec(3));
        assert_eq!(&c.at_least[..3], &a.at_least[..]);
        let set = |t: &LodTree, n: u32| -> Vec<[u32; 3]> {
            let mut v: Vec<_> = t.positions[..n as usize]
                .iter()
                .map(|p| p.map(f32::to_bits))
                .collect();
            v.sort();
            v
        };
        for l in 0..3 {
            assert_eq!(set(&a, a.at_least[l]), set(&c, c.at_least[l]), "level {l}");
        }
    }

    #[test]
    fn bytes_round_trip_and_bad_bytes_are_errors() {
        let s = spec(2);
        let trees: Vec<_> = [(1, 100.0), (2, 140.0)]
            .into_iter()
            .map(|(id, x)| tree_and_cloud(id, x, 3_000))
            .collect();
        let out = TileOutput {
            tile: None,
            bounds: None,
            trees: trees.iter().map(|t| t.0.clone()).collect(),
            clouds: trees.iter().map(|t| t.1.clone()).collect(),
            timings: Default::default(),
        };
        let lod = LodTile::from_output(&out, &s);
        let bytes = lod.to_bytes();
        assert_eq!(LodTile::from_bytes(&bytes).unwrap(), lod);
        for cut in [0, 7, 8, 20, bytes.len() - 1] {
            assert!(LodTile::from_bytes(&bytes[..cut]).is_err(), "cut at {cut}");
        }
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(LodTile::from_bytes(&longer).is_err());

        // A level's output: the prefix of every tree, trees in order.
        let top = LodTile::output(std::slice::from_ref(&lod), 2, None);
        assert_eq!(top.trees.len(), 2);
        for (c, t) in top.clouds.iter().zip(&lod.trees) {
            assert_eq!(c.len(), t.at_least[2] as usize);
            assert_eq!(c.positions[..], t.positions[..c.len()]);
        }
        assert!(LodTile::output(&[lod], 3, None).trees.is_empty());
    }

    #[test]
    fn levels_and_leaves_of_tiles() {
        let s = spec(2);
        assert_eq!(s.level(18), Some(0));
        assert_eq!(s.level(20), Some(0));
        assert_eq!(s.level(16), Some(2));
        assert_eq!(s.level(15), None);
        assert_eq!(s.spacing(2), 2.0);
        let t = TileId {
            z: 16,
            x: 10,
            y: 20,
        };
        let leaves = s.leaves_under(t);
        assert_eq!(leaves.len(), 16);
        assert!(
            leaves
                .iter()
                .all(|l| l.z == 18 && l.x / 4 == 10 && l.y / 4 == 20)
        );
        assert_eq!(
            s.leaves_under(TileId { z: 19, x: 1, y: 2 }),
            vec![TileId { z: 19, x: 1, y: 2 }]
        );
    }
}
