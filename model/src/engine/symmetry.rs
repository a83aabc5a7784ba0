//! Views of a tree under the symmetries of the square: quarter turns and mirrors about the
//! vertical through the crop's centre. The generator's trees, and the suns of its training
//! samples, have no preferred direction, so the network's answer at a point should not
//! depend on how the tree is turned; averaging its answers over several turned views of the
//! same inputs (test-time augmentation) removes the part that does. (A region's or a real
//! survey's sun has one direction: weights trained on those would see its shadows turned.)

use std::borrow::Cow;

use crate::local::ImageFrame;
use crate::{HeightPatch, UnitCube};

use super::PreparedTree;

/// A linear map of the ground plane, (x, y) ↦ (a·x + b·y, c·x + d·y) about a pivot, with
/// entries in {−1, 0, 1}: one of the eight symmetries of the square.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Symmetry([i32; 4]);

/// The eight, in the order views are added: the identity, the half turn, the two quarter
/// turns, then the four mirrors (x east, y north).
pub const SYMMETRIES: [Symmetry; 8] = [
    Symmetry([1, 0, 0, 1]),
    Symmetry([-1, 0, 0, -1]),
    Symmetry([0, -1, 1, 0]),
    Symmetry([0, 1, -1, 0]),
    Symmetry([-1, 0, 0, 1]),
    Symmetry([1, 0, 0, -1]),
    Symmetry([0, 1, 1, 0]),
    Symmetry([0, -1, -1, 0]),
];

impl Symmetry {
    pub fn is_identity(self) -> bool {
        self == SYMMETRIES[0]
    }

    fn apply<T>(self, x: T, y: T) -> [T; 2]
    where
        T: Copy + std::ops::Mul<Output = T> + std::ops::Add<Output = T> + From<i8>,
    {
        let [a, b, c, d] = self.0.map(|v| T::from(v as i8));
        [a * x + b * y, c * x + d * y]
    }

    /// The inverse map (the matrices are orthogonal: the transpose).
    fn inverse(self) -> Self {
        let [a, b, c, d] = self.0;
        Self([a, c, b, d])
    }

    /// A point of the unit cube turned about the cube's vertical axis.
    pub fn unit(self, q: [f32; 3]) -> [f32; 3] {
        let [x, y] = self.apply(q[0] - 0.5, q[1] - 0.5);
        [x + 0.5, y + 0.5, q[2]]
    }

    /// `[3, px, px]` image data (row 0 north) turned about the crop's centre: pixel
    /// centres map onto pixel centres, so this only moves values.
    fn image(self, data: &[f32], px: usize) -> Vec<f32> {
        let mut out = vec![0.0; data.len()];
        let n = px as i32;
        for row in 0..n {
            for col in 0..n {
                // Doubled coordinates about the centre, east and north.
                let [u, v] = self.apply(2 * col + 1 - n, n - 2 * row - 1);
                let (c2, r2) = ((u + n - 1) / 2, (n - 1 - v) / 2);
                let (from, to) = ((row * n + col) as usize, (r2 * n + c2) as usize);
                for ch in 0..3 {
                    out[ch * px * px + to] = data[ch * px * px + from];
                }
            }
        }
        out
    }

    /// The height patch turned about `pivot` (local metres): a quarter-turned grid is again
    /// a grid of the same cells.
    fn patch(self, p: &HeightPatch, pivot: [f32; 2]) -> HeightPatch {
        let swap = self.0[1] != 0;
        let (width, height) = if swap {
            (p.height, p.width)
        } else {
            (p.width, p.height)
        };
        let (w, h) = (p.width as f32 * p.cell_m, p.height as f32 * p.cell_m);
        let corners = [[0.0, 0.0], [w, 0.0], [0.0, -h], [w, -h]].map(|[dx, dy]| {
            let [x, y] = self.apply(p.origin[0] + dx - pivot[0], p.origin[1] + dy - pivot[1]);
            [x + pivot[0], y + pivot[1]]
        });
        let west = corners.iter().map(|c| c[0]).fold(f32::INFINITY, f32::min);
        let north = corners
            .iter()
            .map(|c| c[1])
            .fold(f32::NEG_INFINITY, f32::max);
        let mut out = HeightPatch {
            cell_m: p.cell_m,
            width,
            height,
            origin: [west, north],
            heights: vec![0.0; width * height],
            crown: vec![false; width * height],
        };
        // Cell centres map onto cell centres: in doubled cell units about the patch's
        // centre the map is exact in integers, whatever the pivot (it only moves the origin).
        let back = self.inverse();
        let (w0, h0) = (p.width as i64, p.height as i64);
        let (w1, h1) = (width as i64, height as i64);
        for row in 0..h1 {
            for col in 0..w1 {
                let [u, v] = back.apply(2 * col + 1 - w1, h1 - 2 * row - 1);
                let (oc, or) = ((u + w0 - 1) / 2, (h0 - 1 - v) / 2);
                let from = (or * w0 + oc) as usize;
                let to = (row * w1 + col) as usize;
                out.heights[to] = p.heights[from];
                out.crown[to] = p.crown[from];
            }
        }
        out
    }

    /// The cube of the turned tree: the same size, its centre turned about `pivot`.
    fn cube(self, cube: &UnitCube, pivot: [f32; 2]) -> UnitCube {
        let pv = pivot.map(f64::from);
        let [x, y] = self.apply(cube.centre[0] - pv[0], cube.centre[1] - pv[1]);
        UnitCube {
            centre: [x + pv[0], y + pv[1], cube.centre[2]],
            scale: cube.scale,
        }
    }

    /// The network's inputs of tree `t` turned about its crop's centre: image, DSM points,
    /// cube and height patch, so that the turned view's unit point `self.unit(q)` is the
    /// tree's point `q` turned (the identity borrows them). The crop's frame maps onto
    /// itself.
    pub fn turn(self, t: &PreparedTree, px: usize) -> Turned<'_> {
        if self.is_identity() {
            return Turned {
                image: Cow::Borrowed(&t.image),
                dsm: Cow::Borrowed(&t.dsm),
                cube: t.cube,
                chm: Cow::Borrowed(&t.chm),
            };
        }
        let ImageFrame {
            west,
            north,
            side_m,
        } = t.image_frame;
        let pivot = [west + side_m / 2.0, north - side_m / 2.0];
        Turned {
            image: Cow::Owned(self.image(&t.image, px)),
            dsm: Cow::Owned(t.dsm.iter().map(|q| self.unit(*q)).collect()),
            cube: self.cube(&t.cube, pivot),
            chm: Cow::Owned(self.patch(&t.chm, pivot)),
        }
    }
}

/// A tree's network inputs under a symmetry (see [`Symmetry::turn`]).
pub struct Turned<'a> {
    pub image: Cow<'a, [f32]>,
    pub dsm: Cow<'a, [[f32; 3]]>,
    pub cube: UnitCube,
    pub chm: Cow<'a, HeightPatch>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::local::LocalGeometry;

    fn patch() -> HeightPatch {
        // 3 × 2 cells, not centred on the pivot, heights all different.
        HeightPatch {
            cell_m: 1.5,
            width: 3,
            height: 2,
            origin: [-2.0, 1.0],
            heights: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            crown: vec![true, true, false, true, false, false],
        }
    }

    #[test]
    fn every_symmetry_undoes_with_its_inverse_and_the_group_is_closed() {
        for s in SYMMETRIES {
            let q = [0.2, 0.7, 0.4];
            let back = s.inverse().unit(s.unit(q));
            assert!((0..3).all(|i| (back[i] - q[i]).abs() < 1e-6));
            for t in SYMMETRIES {
                let [a, b, c, d] = s.0;
                let [e, f, g, h] = t.0;
                let m = Symmetry([a * e + b * g, a * f + b * h, c * e + d * g, c * f + d * h]);
                assert!(SYMMETRIES.contains(&m));
            }
        }
        let distinct: std::collections::HashSet<_> = SYMMETRIES.iter().map(|s| s.0).collect();
        assert_eq!(distinct.len(), 8);
    }

    #[test]
    fn a_quarter_turn_moves_the_image_north_east_corner_to_the_north_west() {
        let px = 4;
        let mut img = vec![0.0; 3 * px * px];
        img[px - 1] = 1.0; // row 0, last column: north-east, red
        let turned = SYMMETRIES[2].image(&img, px); // anticlockwise
        assert_eq!(
            turned[0], 1.0,
            "north-west after a quarter turn anticlockwise"
        );
        assert_eq!(turned.iter().sum::<f32>(), 1.0);
        let back = SYMMETRIES[3].image(&turned, px);
        assert_eq!(back, img);
    }

    /// The turned view's local features at the turned query are the tree's at the query:
    /// the height and context features equal, the taps those of the turned image.
    #[test]
    fn the_turned_view_sees_the_turned_tree() {
        let p = patch();
        let cube = UnitCube {
            centre: [0.3, -0.4, 2.0],
            scale: 6.0,
        };
        // A crop not centred on the patch's frame: the pivot is (1, 1).
        let frame = ImageFrame {
            west: -3.0,
            north: 5.0,
            side_m: 8.0,
        };
        let px = 7;
        let image: Vec<f32> = (0..3 * px * px).map(|i| i as f32).collect();
        let tree = PreparedTree::new(7, image, vec![[0.1, 0.9, 0.3]], cube, p, frame).unwrap();
        let g = LocalGeometry::new(&tree.chm, tree.cube, tree.image_frame);
        for s in SYMMETRIES {
            let v = s.turn(&tree, px);
            let gv = LocalGeometry::new(&v.chm, v.cube, tree.image_frame);
            for q in [[0.5, 0.5, 0.5], [0.41, 0.63, 0.2], [0.7, 0.3, 0.9]] {
                let (mut a, mut b) = (
                    g.height_features(q).to_vec(),
                    gv.height_features(s.unit(q)).to_vec(),
                );
                a.extend(g.context_features(q));
                b.extend(gv.context_features(s.unit(q)));
                for i in 0..a.len() {
                    assert!(
                        (a[i] - b[i]).abs() < 1e-4,
                        "{s:?} {q:?}: {a:?} against {b:?}"
                    );
                }
                // The bilinear value of the image under the query, in both views.
                let (ia, wa) = g.taps(q, px);
                let (ib, wb) = gv.taps(s.unit(q), px);
                let val = |img: &[f32], i: [i64; 4], w: [f32; 4]| -> f32 {
                    (0..4).map(|k| img[i[k] as usize] * w[k]).sum()
                };
                let (va, vb) = (val(&tree.image, ia, wa), val(&v.image, ib, wb));
                assert!((va - vb).abs() < 1e-3, "{s:?} {q:?}: {va} against {vb}");
            }
            // The identity borrows the points; the others turn them.
            let want = s.unit([0.1, 0.9, 0.3]);
            assert_eq!(v.dsm.len(), 1);
            assert!(
                (0..3).all(|i| (v.dsm[0][i] - want[i]).abs() < 1e-6),
                "{s:?}"
            );
        }
    }
}
