//! Tree placement and crown geometry for synthetic regions.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::noise::Noise;

/// Crown habit: deciduous trees get an ellipsoid, conifers a cone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CrownShape {
    Ellipsoid,
    Cone,
}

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

/// Ground truth for one synthetic tree.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TreeTruth {
    pub id: u32,
    /// Trunk position in the region's CRS (easting, northing), metres.
    pub x: f64,
    pub y: f64,
    /// Terrain height at the trunk, metres.
    pub ground_z: f64,
    /// Apex height above ground, metres.
    pub height_m: f64,
    /// Horizontal crown radius, metres.
    pub crown_radius_m: f64,
    /// Crown base height above ground, metres.
    pub crown_base_m: f64,
    pub shape: CrownShape,
    pub layout: Layout,
    /// Foliage base colour (sRGB).
    pub colour: [u8; 3],
}

/// A tree in region-local metres (x east from the west edge, y north from the south edge).
#[derive(Debug, Clone)]
pub(crate) struct LocalTree {
    pub x: f64,
    pub y: f64,
    pub height: f64,
    pub radius: f64,
    pub base: f64,
    pub shape: CrownShape,
    pub layout: Layout,
    pub colour: [u8; 3],
    /// Crown surface irregularity.
    pub lumps: Noise,
}

impl LocalTree {
    /// Canopy surface height above ground at horizontal offset (dx, dy) from the trunk, if the
    /// crown covers that point.
    pub fn surface(&self, dx: f64, dy: f64) -> Option<f64> {
        let d2 = dx * dx + dy * dy;
        if d2 >= self.radius * self.radius {
            return None;
        }
        let t = d2.sqrt() / self.radius;
        let depth = self.height - self.base;
        let bump = self.lumps.at(dx, dy);
        let h = match self.shape {
            CrownShape::Ellipsoid => {
                let a = depth * 0.5;
                // Lumpy foliage clusters, fading out at the apex so the apex stays the maximum.
                self.height - a + a * (1.0 - t * t).sqrt() + 0.08 * depth * t * bump
            }
            CrownShape::Cone => self.height - depth * t.powf(1.2) + 0.04 * depth * t * bump,
        };
        Some(h.clamp(self.base, self.height))
    }
}

fn random_tree(
    rng: &mut ChaCha8Rng,
    x: f64,
    y: f64,
    layout: Layout,
    like: Option<&LocalTree>,
) -> LocalTree {
    let conifer = match like {
        Some(t) => t.shape == CrownShape::Cone,
        None => rng.random_bool(0.45),
    };
    let (height, ratio) = if conifer {
        (rng.random_range(8.0..28.0), rng.random_range(0.13..0.2))
    } else {
        (rng.random_range(6.0..24.0), rng.random_range(0.22..0.34))
    };
    // Trees in a row or group resemble each other.
    let height: f64 = match like {
        Some(t) => (t.height * rng.random_range(0.85..1.15)).clamp(5.0, 30.0),
        None => height,
    };
    let radius = (height * ratio).clamp(1.5, 8.0);
    let colour = if conifer {
        [
            rng.random_range(28..48),
            rng.random_range(58..80),
            rng.random_range(32..50),
        ]
    } else {
        [
            rng.random_range(55..90),
            rng.random_range(95..130),
            rng.random_range(35..60),
        ]
    };
    LocalTree {
        x,
        y,
        height,
        radius,
        base: height * rng.random_range(0.25..0.45),
        shape: if conifer {
            CrownShape::Cone
        } else {
            CrownShape::Ellipsoid
        },
        layout,
        colour,
        lumps: Noise::new(rng.random(), 1.8, 2),
    }
}

fn fits(trees: &[LocalTree], t: &LocalTree, gap: f64, size: f64, margin: f64) -> bool {
    let inside = t.x > margin && t.y > margin && t.x < size - margin && t.y < size - margin;
    inside
        && trees.iter().all(|o| {
            let d = ((o.x - t.x).powi(2) + (o.y - t.y).powi(2)).sqrt();
            d >= o.radius + t.radius + gap
        })
}

/// Places `n` trees in a square region of `size` metres: about 55 % isolated, 30 % in rows,
/// 15 % in small groups. Fewer trees come back when the region is too full to fit them.
pub(crate) fn place(rng: &mut ChaCha8Rng, n: usize, size: f64) -> Vec<LocalTree> {
    let margin = 12.0;
    let n_row = (n as f64 * 0.30).round() as usize;
    let n_group = (n as f64 * 0.15).round() as usize;
    let n_iso = n.saturating_sub(n_row + n_group);
    let mut trees: Vec<LocalTree> = Vec::with_capacity(n);

    // Rows: straight lines of similar trees, 4–9 of them, crowns just touching or a little apart.
    let mut placed = 0;
    let mut attempts = 0;
    while placed < n_row && attempts < 200 {
        attempts += 1;
        let len = rng.random_range(4..=9).min(n_row - placed);
        let (x0, y0) = (rng.random_range(0.0..size), rng.random_range(0.0..size));
        let dir: f64 = rng.random_range(0.0..std::f64::consts::PI);
        let first = random_tree(rng, x0, y0, Layout::Row, None);
        let spacing = 2.0 * first.radius * rng.random_range(0.85..1.25);
        let mut row = vec![first];
        for i in 1..len {
            let (x, y) = (
                x0 + dir.cos() * spacing * i as f64,
                y0 + dir.sin() * spacing * i as f64,
            );
            let t = random_tree(rng, x, y, Layout::Row, Some(&row[0]));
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
        let (cx, cy) = (rng.random_range(0.0..size), rng.random_range(0.0..size));
        let first = random_tree(rng, cx, cy, Layout::Group, None);
        let mut group = vec![first];
        while group.len() < k {
            let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let base = &group[rng.random_range(0..group.len())];
            let mut t = random_tree(rng, 0.0, 0.0, Layout::Group, None);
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
        let (x, y) = (rng.random_range(0.0..size), rng.random_range(0.0..size));
        let t = random_tree(rng, x, y, Layout::Isolated, None);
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
    fn apex_is_the_crown_maximum() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..50 {
            let t = random_tree(&mut rng, 0.0, 0.0, Layout::Isolated, None);
            let apex = t.surface(0.0, 0.0).unwrap();
            assert!((apex - t.height).abs() < 1e-9);
            for i in 0..40 {
                let a = i as f64 * 0.3;
                let r = t.radius * (i as f64 / 41.0);
                let h = t.surface(r * a.cos(), r * a.sin()).unwrap();
                assert!(h <= t.height + 1e-9 && h >= t.base - 1e-9);
            }
            assert!(t.surface(t.radius, 0.0).is_none());
        }
    }

    #[test]
    fn placement_keeps_isolated_trees_apart() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let trees = place(&mut rng, 60, 500.0);
        assert!(trees.len() >= 55, "{} trees", trees.len());
        for (i, a) in trees.iter().enumerate() {
            assert!(a.x > 0.0 && a.y > 0.0 && a.x < 500.0 && a.y < 500.0);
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
    }
}
