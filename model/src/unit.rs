//! The unit-cube normalisation of the reference implementation: each cloud by its own
//! bounding box, centre at the box centre, one isotropic scale = the longest extent,
//! `p' = (p − c) / s + 0.5`. The generator normalises its ground truth and DSM clouds this
//! way, the network's DSM input is normalised this way, and outputs go back to metres
//! through [`UnitCube::invert`] with the DSM's cube.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct UnitCube {
    pub centre: [f64; 3],
    pub scale: f64,
}

impl UnitCube {
    /// The cube of a cloud (a unit cube at the origin for an empty one).
    pub fn of(points: impl IntoIterator<Item = [f64; 3]>) -> Self {
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        let mut any = false;
        for p in points {
            any = true;
            for i in 0..3 {
                lo[i] = lo[i].min(p[i]);
                hi[i] = hi[i].max(p[i]);
            }
        }
        if !any {
            return Self {
                centre: [0.0; 3],
                scale: 1.0,
            };
        }
        let scale = (0..3).map(|i| hi[i] - lo[i]).fold(0.0, f64::max).max(1e-6);
        Self {
            centre: [0, 1, 2].map(|i| (lo[i] + hi[i]) * 0.5),
            scale,
        }
    }

    /// Metres → unit cube.
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|i| (p[i] - self.centre[i]) / self.scale + 0.5)
    }

    /// Unit cube → metres.
    pub fn invert(&self, q: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|i| (q[i] - 0.5) * self.scale + self.centre[i])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn longest_extent_maps_to_the_unit_interval() {
        let pts = [[0.0, 0.0, 0.0], [2.0, 1.0, 10.0]];
        let u = UnitCube::of(pts);
        assert_eq!(u.scale, 10.0);
        assert_eq!(u.apply([1.0, 0.5, 5.0]), [0.5, 0.5, 0.5]);
        assert_eq!(u.apply([0.0, 0.0, 0.0])[2], 0.0);
        assert_eq!(u.apply([0.0, 0.0, 10.0])[2], 1.0);
        let q = u.apply([1.7, 0.2, 3.3]);
        let back = u.invert(q);
        assert!((0..3).all(|i| (back[i] - [1.7, 0.2, 3.3][i]).abs() < 1e-12));
        assert_eq!(UnitCube::of(std::iter::empty()).scale, 1.0);
    }
}
