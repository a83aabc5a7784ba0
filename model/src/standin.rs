//! The geometric stand-in for the TreeON network: crown points lifted from the canopy height
//! model and coloured from the orthophoto, a flatter shaded underside, and a trunk.

use glam::Vec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{ModelError, ModelInfo, Reconstructor, TreeCloud, TreeInput};

/// A plain geometric reconstruction, deterministic per tree id.
#[derive(Debug, Clone)]
pub struct GeometricStandIn {
    info: ModelInfo,
    /// Crown-surface samples per square metre of crown (each gives a top and an underside point).
    pub points_per_m2: f32,
    /// Height of the crown base as a fraction of the tree height.
    pub crown_base_fraction: f32,
    /// Trunk samples per square metre of trunk surface.
    pub trunk_points_per_m2: f32,
}

const BARK: [u8; 3] = [92, 74, 58];

impl Default for GeometricStandIn {
    fn default() -> Self {
        Self {
            info: ModelInfo {
                name: "standin-geometric".into(),
                version: "1".into(),
                is_network: false,
                backend: "cpu".into(),
            },
            points_per_m2: 24.0,
            crown_base_fraction: 0.35,
            trunk_points_per_m2: 40.0,
        }
    }
}

impl GeometricStandIn {
    fn one(&self, t: &TreeInput) -> Result<TreeCloud, ModelError> {
        t.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(t.id ^ 0x7472_6565_6f6e);
        let mut cloud = TreeCloud {
            id: t.id,
            ..Default::default()
        };
        let p = &t.chm;
        let base = self.crown_base_fraction * t.height_m;
        // Samples per cell from the density; fine grids get a fraction of a sample per cell.
        let per_cell_f = self.points_per_m2 * p.cell_m * p.cell_m;
        let g = 0.5 * p.cell_m;
        for row in 0..p.height {
            for col in 0..p.width {
                if !p.crown[row * p.width + col] {
                    continue;
                }
                let [cx, cy] = p.cell_centre(col, row);
                let n = per_cell_f.floor() as usize
                    + usize::from(rng.random::<f32>() < per_cell_f.fract());
                for _ in 0..n {
                    let x = cx + rng.random_range(-g..g);
                    let y = cy + rng.random_range(-g..g);
                    let top = p.sample(x, y).min(t.height_m);
                    if top <= base {
                        continue;
                    }
                    // Surface normal from the canopy gradient.
                    let dx = (p.sample(x + g, y) - p.sample(x - g, y)) / p.cell_m;
                    let dy = (p.sample(x, y + g) - p.sample(x, y - g)) / p.cell_m;
                    let colour = t.ortho_colour(x, y);
                    cloud.push_point(Vec3::new(x, y, top), colour, Vec3::new(-dx, -dy, 1.0));
                    // The underside: a flatter mirror of the top, darker (in the crown's shade).
                    let under = base + (t.height_m - top) * 0.25 * rng.random::<f32>();
                    let shade = colour.map(|c| (c as f32 * 0.55) as u8);
                    cloud.push_point(
                        Vec3::new(x, y, under.min(top)),
                        shade,
                        Vec3::new(dx, dy, -1.0),
                    );
                }
            }
        }
        // Trunk: a cylinder from the ground to the crown base.
        let radius = (0.1 + 0.04 * t.crown_radius_m).min(0.8);
        let area = std::f32::consts::TAU * radius * base;
        let n = (area * self.trunk_points_per_m2).round() as usize;
        for _ in 0..n {
            let a = rng.random_range(0.0..std::f32::consts::TAU);
            let z = rng.random_range(0.0..base.max(1e-3));
            let (s, c) = a.sin_cos();
            cloud.push_point(
                Vec3::new(radius * c, radius * s, z),
                BARK,
                Vec3::new(c, s, 0.0),
            );
        }
        Ok(cloud)
    }
}

impl Reconstructor for GeometricStandIn {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn reconstruct(&self, batch: &[TreeInput]) -> Result<Vec<TreeCloud>, ModelError> {
        batch.iter().map(|t| self.one(t)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A cone-shaped crown of radius 3 m, 10 m tall, on a 1 m grid.
    fn cone_tree(id: u64) -> TreeInput {
        crate::fixtures::crown(
            id,
            3.0,
            10.0,
            crate::fixtures::CrownShape::Cone,
            [40, 120, 30],
        )
    }

    #[test]
    fn points_lie_inside_the_crown_and_under_the_apex() {
        let model = GeometricStandIn::default();
        let out = model.reconstruct(&[cone_tree(7)]).unwrap();
        assert_eq!(out.len(), 1);
        let c = &out[0];
        assert_eq!(c.id, 7);
        assert!(c.len() > 500, "{} points", c.len());
        assert_eq!(c.colours.len(), c.len());
        assert_eq!(c.normals.len(), c.len());
        for (p, n) in c.positions.iter().zip(&c.normals) {
            let r = (p[0] * p[0] + p[1] * p[1]).sqrt();
            assert!(r <= 3.0 + 0.75, "point {p:?} outside the crown");
            assert!((0.0..=10.0).contains(&p[2]), "point {p:?} above the apex");
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            assert!((len - 1.0).abs() < 1e-4);
        }
        // Crown points take the orthophoto's colour, trunk points bark.
        assert!(c.colours.contains(&[40, 120, 30]));
        assert!(c.colours.contains(&BARK));
    }

    #[test]
    fn deterministic_per_tree_id() {
        let model = GeometricStandIn::default();
        let a = model.reconstruct(&[cone_tree(1)]).unwrap();
        let b = model.reconstruct(&[cone_tree(1)]).unwrap();
        let c = model.reconstruct(&[cone_tree(2)]).unwrap();
        assert_eq!(a, b);
        assert_ne!(a[0].positions, c[0].positions);
    }

    #[test]
    fn dsm_points_fill_the_unit_cube_deterministically() {
        let t = cone_tree(5);
        let (a, cube) = t.dsm_points(800);
        let (b, _) = t.dsm_points(800);
        assert_eq!(a, b);
        assert_eq!(a.len(), 800);
        assert!(
            a.iter()
                .all(|p| p.iter().all(|v| (-1e-6..=1.0 + 1e-6).contains(v)))
        );
        // The longest extent (the heights, up to the 9.x m of the tallest cell) spans the
        // cube; the 6 m-wide crown sits inside it horizontally.
        let (lo, hi) = a
            .iter()
            .fold((1.0f32, 0.0f32), |(l, h), p| (l.min(p[2]), h.max(p[2])));
        assert!(lo < 0.01 && hi > 0.99, "{lo} {hi}");
        assert!(cube.scale > 8.0 && cube.scale < 10.0, "{}", cube.scale);
        assert!(a.iter().all(|p| p[0] > 0.1 && p[0] < 0.9));
    }

    #[test]
    fn invalid_input_is_an_error() {
        let mut t = cone_tree(3);
        t.chm.heights.pop();
        let err = GeometricStandIn::default().reconstruct(&[t]).unwrap_err();
        assert!(err.to_string().contains("tree 3"));
    }
}
