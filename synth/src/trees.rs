//! Tree placement for synthetic regions: grown trees as isolated specimens, rows and small
//! groups with touching crowns.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::growth::{TreeModel, grow};
use crate::species::SPECIES;

/// How a tree stands in the landscape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// Alone in the open, with a gap all round.
    Isolated,
    /// Part of a row (alley, hedgerow), crowns may touch their neighbours in the row.
    Row,
    /// Part of a small group with touching crowns.
    Group,
}

/// Ground truth for one tree of a region.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TreeTruth {
    pub id: u32,
    pub species: String,
    pub conifer: bool,
    /// Trunk position in the region's CRS (easting, northing), metres.
    pub x: f64,
    pub y: f64,
    /// Terrain height at the trunk, metres.
    pub ground_z: f64,
    /// The treetop (highest point of the ground-truth cloud) in the region's CRS; z is
    /// absolute. Tree detections are matched against it.
    pub apex: [f64; 3],
    /// Top of the crown above ground, metres.
    pub height_m: f64,
    /// Largest horizontal distance of the crown from the trunk, metres.
    pub crown_radius_m: f64,
    /// Crown base height above ground, metres.
    pub crown_base_m: f64,
    pub layout: Layout,
    /// The ground-truth point cloud (LAS, region CRS), relative to the region folder.
    pub cloud: String,
}

/// A grown tree placed in region-local metres (x east from the west edge, y north from
/// the south edge).
#[derive(Debug, Clone)]
pub(crate) struct Placed {
    pub x: f64,
    pub y: f64,
    pub layout: Layout,
    pub model: TreeModel,
    pub radius: f64,
}

/// Region trees stay below these (rural trees; and a tile pipeline's crown cap).
const MAX_RADIUS_M: f64 = 9.0;
const MAX_HEIGHT_M: f64 = 32.0;

fn random_tree(rng: &mut ChaCha8Rng, layout: Layout, like: Option<&Placed>) -> Placed {
    let species = match like {
        Some(t) => t.model.species,
        None => {
            // A rural mix: as many conifers as broadleaves.
            let conifer = rng.random_bool(0.45);
            let pool: Vec<usize> = (0..SPECIES.len())
                .filter(|&i| SPECIES[i].conifer == conifer)
                .collect();
            pool[rng.random_range(0..pool.len())]
        }
    };
    let mut model = grow(species, rng);
    let (r, h) = model.reach();
    let f = (MAX_RADIUS_M / r).min(MAX_HEIGHT_M / h).min(1.0);
    if f < 1.0 {
        model = model.scaled(f);
    }
    let (radius, _) = model.reach();
    Placed {
        x: 0.0,
        y: 0.0,
        layout,
        model,
        radius,
    }
}

fn fits(trees: &[Placed], t: &Placed, gap: f64, size: f64, margin: f64) -> bool {
    let inside = t.x > margin && t.y > margin && t.x < size - margin && t.y < size - margin;
    inside
        && trees.iter().all(|o| {
            let d = ((o.x - t.x).powi(2) + (o.y - t.y).powi(2)).sqrt();
            d >= o.radius + t.radius + gap
        })
}

/// Places `n` trees in a square region of `size` metres: about 55 % isolated, 30 % in rows,
/// 15 % in small groups. Fewer trees come back when the region is too full to fit them.
pub(crate) fn place(rng: &mut ChaCha8Rng, n: usize, size: f64) -> Vec<Placed> {
    let margin = 12.0;
    let n_row = (n as f64 * 0.30).round() as usize;
    let n_group = (n as f64 * 0.15).round() as usize;
    let n_iso = n.saturating_sub(n_row + n_group);
    let mut trees: Vec<Placed> = Vec::with_capacity(n);

    // Rows: straight lines of trees of one species, 4–9 of them, crowns touching or a little apart.
    let mut placed = 0;
    let mut attempts = 0;
    while placed < n_row && attempts < 200 {
        attempts += 1;
        let len = rng.random_range(4..=9).min(n_row - placed);
        let (x0, y0) = (rng.random_range(0.0..size), rng.random_range(0.0..size));
        let dir: f64 = rng.random_range(0.0..std::f64::consts::PI);
        let mut first = random_tree(rng, Layout::Row, None);
        first.x = x0;
        first.y = y0;
        let spacing = 2.0 * first.radius * rng.random_range(0.85..1.25);
        let mut row = vec![first];
        for i in 1..len {
            let mut t = random_tree(rng, Layout::Row, Some(&row[0]));
            t.x = x0 + dir.cos() * spacing * i as f64;
            t.y = y0 + dir.sin() * spacing * i as f64;
            row.push(t);
        }
        // Row members may touch each other, but keep clear of everything else.
        if row.iter().all(|t| fits(&trees, t, 3.0, size, margin)) {
            placed += row.len();
            trees.extend(row);
        }
    }

    // Groups: 2–5 trees around a centre with crowns overlapping a little.
    let mut placed = 0;
    attempts = 0;
    while placed < n_group && attempts < 200 {
        attempts += 1;
        let k = rng.random_range(2..=5).min(n_group - placed).max(1);
        let mut first = random_tree(rng, Layout::Group, None);
        first.x = rng.random_range(0.0..size);
        first.y = rng.random_range(0.0..size);
        let mut group = vec![first];
        while group.len() < k {
            let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let base = group[rng.random_range(0..group.len())].clone();
            let mut t = random_tree(rng, Layout::Group, None);
            let d = (base.radius + t.radius) * rng.random_range(0.7..0.95);
            t.x = base.x + a.cos() * d;
            t.y = base.y + a.sin() * d;
            // Group members must not swallow each other's apex.
            let ok = group.iter().all(|o| {
                ((o.x - t.x).powi(2) + (o.y - t.y).powi(2)).sqrt() >= 0.7 * (o.radius + t.radius)
            });
            if ok {
                group.push(t);
            } else {
                break;
            }
        }
        if group.len() >= 2 && group.iter().all(|t| fits(&trees, t, 3.0, size, margin)) {
            placed += group.len();
            trees.extend(group);
        }
    }

    // Isolated trees: a clear gap of at least 4 m to any other crown.
    let mut placed = 0;
    attempts = 0;
    while placed < n_iso && attempts < 20 * n.max(10) {
        attempts += 1;
        let mut t = random_tree(rng, Layout::Isolated, None);
        t.x = rng.random_range(0.0..size);
        t.y = rng.random_range(0.0..size);
        if fits(&trees, &t, 4.0, size, margin) {
            trees.push(t);
            placed += 1;
        }
    }
    trees
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn placement_keeps_isolated_trees_apart() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let trees = place(&mut rng, 60, 500.0);
        assert!(trees.len() >= 55, "{} trees", trees.len());
        for (i, a) in trees.iter().enumerate() {
            assert!(a.x > 0.0 && a.y > 0.0 && a.x < 500.0 && a.y < 500.0);
            assert!(a.radius <= MAX_RADIUS_M + 1e-9 && a.model.reach().1 <= MAX_HEIGHT_M + 1e-9);
            if a.layout != Layout::Isolated {
                continue;
            }
            for (j, b) in trees.iter().enumerate() {
                if i != j {
                    let d = ((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt();
                    assert!(d >= a.radius + b.radius + 3.0 - 1e-9);
                }
            }
        }
        for layout in [Layout::Isolated, Layout::Row, Layout::Group] {
            assert!(
                trees.iter().any(|t| t.layout == layout),
                "{layout:?} missing"
            );
        }
        // Rows are of one species.
        let rows: Vec<_> = trees.iter().filter(|t| t.layout == Layout::Row).collect();
        assert!(
            rows.windows(2)
                .any(|w| w[0].model.species == w[1].model.species)
        );
    }
}
