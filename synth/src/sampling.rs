//! Ground-truth point clouds: dense area-weighted samples over bark and foliage, thinned to
//! a Poisson-disk set by greedy elimination on a hash grid (every kept point at least `r`
//! from every other), with `r` found by bisection so that about the requested count remains.
//! Written here: the generator needs it deterministic and fast on ~40k candidates, which is
//! a few dozen lines.

use std::collections::HashMap;

use glam::DVec3;
use rand::Rng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::growth::TreeModel;

/// A coloured point with its surface normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColouredPoint {
    pub p: DVec3,
    pub n: DVec3,
    pub colour: [u8; 3],
    /// `true` for bark, `false` for foliage.
    pub wood: bool,
}

fn unit_sphere(rng: &mut ChaCha8Rng) -> DVec3 {
    let z: f64 = rng.random_range(-1.0..1.0);
    let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let s = (1.0 - z * z).sqrt();
    DVec3::new(s * a.cos(), s * a.sin(), z)
}

/// `n` dense samples over the tree's surfaces, proportional to area.
pub fn dense_samples(tree: &TreeModel, n: usize, rng: &mut ChaCha8Rng) -> Vec<ColouredPoint> {
    // Areas: foliage clusters as ellipsoids (approximate), wood as cylinder mantles.
    let blob_area: Vec<f64> = tree
        .foliage
        .iter()
        .map(|b| 4.0 * std::f64::consts::PI * (b.rh * b.rh * 2.0 + b.rh * b.rv) / 3.0)
        .collect();
    let wood_area: Vec<f64> = tree
        .wood
        .iter()
        .map(|c| std::f64::consts::PI * (c.ra + c.rb) * (c.b - c.a).length())
        .collect();
    let total: f64 = blob_area.iter().sum::<f64>() + wood_area.iter().sum::<f64>();
    let mut out = Vec::with_capacity(n + tree.foliage.len() + tree.wood.len());
    let per_area = n as f64 / total.max(1e-9);
    let apex = tree.height.max(1.0);
    for (b, a) in tree.foliage.iter().zip(&blob_area) {
        let k = a * per_area;
        let count = k.floor() as usize + usize::from(rng.random::<f64>() < k.fract());
        // Inner foliage is darker: light falls off towards the crown's core.
        for _ in 0..count {
            let d = unit_sphere(rng);
            let depth = rng.random_range(0.7..1.0);
            let p = b.c + DVec3::new(d.x * b.rh, d.y * b.rh, d.z * b.rv) * depth;
            let outer = (p.truncate().length() / tree.crown_radius.max(0.5)).min(1.0) * 0.6
                + (p.z / apex).min(1.0) * 0.4;
            let shade = (0.7 + 0.35 * outer) * rng.random_range(0.92..1.08);
            let colour = b.colour.map(|c| (c as f64 * shade).clamp(0.0, 255.0) as u8);
            out.push(ColouredPoint {
                p,
                n: d,
                colour,
                wood: false,
            });
        }
    }
    for (c, a) in tree.wood.iter().zip(&wood_area) {
        let k = a * per_area;
        let count = k.floor() as usize + usize::from(rng.random::<f64>() < k.fract());
        let axis = c.b - c.a;
        if axis.length() < 1e-9 {
            continue;
        }
        let dir = axis.normalize();
        let helper = if dir.z.abs() < 0.9 {
            DVec3::Z
        } else {
            DVec3::X
        };
        let u = dir.cross(helper).normalize();
        let v = dir.cross(u);
        for _ in 0..count {
            let t: f64 = rng.random();
            let ang: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let r = c.ra + (c.rb - c.ra) * t;
            let n = u * ang.cos() + v * ang.sin();
            let p = c.a + axis * t + n * r;
            let shade = rng.random_range(0.85..1.1);
            let colour = tree
                .bark
                .map(|ch| (ch as f64 * shade).clamp(0.0, 255.0) as u8);
            out.push(ColouredPoint {
                p,
                n,
                colour,
                wood: true,
            });
        }
    }
    out
}

/// A multiplicative hash for packed cell keys (the std SipHash is several times slower
/// here and needs no DoS resistance).
#[derive(Default, Clone, Copy)]
struct CellHasher(u64);

impl std::hash::Hasher for CellHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 = (self.0 ^ *b as u64).wrapping_mul(0x100_0000_01B3);
        }
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (v ^ (v >> 29)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
}

/// Kept points per grid cell: a cube of side r holds at most 8 points that are pairwise at
/// least r apart (its corners), so a fixed array suffices and nothing is allocated per cell.
type CellMap = HashMap<u64, ([u32; 8], u8), std::hash::BuildHasherDefault<CellHasher>>;

fn key(p: DVec3, cell: f64) -> [i64; 3] {
    [
        (p.x / cell).floor() as i64,
        (p.y / cell).floor() as i64,
        (p.z / cell).floor() as i64,
    ]
}

fn pack(k: [i64; 3]) -> u64 {
    let f = |v: i64| (v + (1 << 20)) as u64 & 0x1F_FFFF;
    f(k[0]) | f(k[1]) << 21 | f(k[2]) << 42
}

/// The 27 cells around a cell, itself first.
const NEIGHBOURS: [[i64; 3]; 27] = {
    let mut out = [[0; 3]; 27];
    let mut k = 1;
    let mut i = 0;
    while i < 27 {
        let d = [i as i64 / 9 - 1, (i as i64 / 3) % 3 - 1, i as i64 % 3 - 1];
        if d[0] != 0 || d[1] != 0 || d[2] != 0 {
            out[k] = d;
            k += 1;
        }
        i += 1;
    }
    out
};

/// Greedy Poisson-disk elimination in the given (shuffled) order.
fn thin(points: &[ColouredPoint], r: f64) -> Vec<usize> {
    let mut grid = CellMap::with_capacity_and_hasher(points.len() / 2, Default::default());
    let mut kept = Vec::new();
    let r2 = r * r;
    let cell = r.max(1e-6);
    for (i, pt) in points.iter().enumerate() {
        let k = key(pt.p, cell);
        // The point's own cell first: most rejections are found there.
        let ok = NEIGHBOURS.iter().all(|[dx, dy, dz]| {
            grid.get(&pack([k[0] + dx, k[1] + dy, k[2] + dz]))
                .is_none_or(|(list, n)| {
                    list[..*n as usize]
                        .iter()
                        .all(|&j| points[j as usize].p.distance_squared(pt.p) >= r2)
                })
        });
        if ok {
            let (list, n) = grid.entry(pack(k)).or_insert(([0; 8], 0));
            if (*n as usize) < list.len() {
                list[*n as usize] = i as u32;
                *n += 1;
            }
            kept.push(i);
        }
    }
    kept
}

/// About `target` Poisson-disk samples over the tree (from 3 × as many candidates).
pub fn poisson_cloud(tree: &TreeModel, target: usize, rng: &mut ChaCha8Rng) -> Vec<ColouredPoint> {
    let mut cand = dense_samples(tree, target * 3, rng);
    cand.shuffle(rng);
    if cand.len() <= target {
        return cand;
    }
    // The kept count falls roughly as r^-k on surfaces (k ≈ 2, then estimated from the
    // tries): start from the spacing of `target` points over the tree's extent, correct, and
    // keep the first radius that leaves between `target` and 1.25 × `target` points.
    let (lo_b, hi_b) = tree.bounds();
    let ext = (hi_b - lo_b).max_element().max(1e-3);
    let mut r = ext / (target as f64).sqrt();
    let mut best: Option<Vec<usize>> = None;
    let mut prev: Option<(f64, usize)> = None;
    for _ in 0..8 {
        let kept = thin(&cand, r);
        let n = kept.len();
        // The local exponent of n(r) from the last two tries (2 for a surface at first).
        let k = match prev {
            Some((pr, pn)) if pn != n && (pr - r).abs() > 1e-12 && n > 0 && pn > 0 => {
                ((pn as f64 / n as f64).ln() / (r / pr).ln()).clamp(0.5, 4.0)
            }
            _ => 2.0,
        };
        prev = Some((r, n));
        let step = ((n.max(1) as f64) / target as f64).powf(1.0 / k);
        if n >= target {
            // Any subset of a Poisson-disk set keeps its minimum distance, so an overshoot
            // of up to a quarter is thinned at random rather than paid for with more passes.
            let close = n <= target + target / 4;
            best = Some(kept);
            if close {
                break;
            }
            r *= step.min(1.6) * 0.995;
        } else {
            r *= step.max(0.6) * 0.95;
        }
    }
    let mut best = best.unwrap_or_else(|| (0..cand.len()).collect());
    best.truncate(target.max(1));
    best.into_iter().map(|i| cand[i]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::growth::grow;
    use rand::SeedableRng;

    #[test]
    fn about_six_thousand_well_spread_points_of_bark_and_foliage() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let tree = grow(0, &mut rng);
        let cloud = poisson_cloud(&tree, 6000, &mut rng);
        assert!((5800..=6000).contains(&cloud.len()), "{}", cloud.len());
        let wood = cloud.iter().filter(|p| p.wood).count();
        assert!(wood > 50 && wood < cloud.len() / 2, "{wood} bark points");
        // Poisson property: the closest pair is not much closer than the typical spacing.
        let sample: Vec<_> = cloud.iter().take(400).collect();
        let mut min = f64::INFINITY;
        for (i, a) in sample.iter().enumerate() {
            for b in &cloud[i + 1..] {
                min = min.min(a.p.distance(b.p));
            }
        }
        assert!(min > 0.02, "points closer than 2 cm: {min}");
    }
}
