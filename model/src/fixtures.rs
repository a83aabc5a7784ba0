//! Hand-made tree inputs: crowns of a known shape on a 1 m grid, for benchmarks, smoke runs
//! and the tests of every stage that takes a [`TreeInput`].

use image::{Rgb, RgbImage};

use crate::{HeightPatch, InputSpec, TreeInput};

/// The profile of a hand-made crown.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CrownShape {
    /// Falls linearly from the apex to 40 % of the height at the crown's edge.
    Cone,
    /// A half-ellipsoid on a base at 35 % of the height.
    Dome,
}

/// A round crown of `radius_m` and `height_m`, centred on the apex, on a 1 m grid one cell
/// wider than the crown on each side, with a uniformly `colour`ed 224 px orthophoto.
pub fn crown(
    id: u64,
    radius_m: f32,
    height_m: f32,
    shape: CrownShape,
    colour: [u8; 3],
) -> TreeInput {
    let n = (2.0 * radius_m).ceil() as usize + 3;
    let half = n as f32 * 0.5;
    let (mut heights, mut crown) = (vec![0.0; n * n], vec![false; n * n]);
    for row in 0..n {
        for col in 0..n {
            let (x, y) = (col as f32 + 0.5 - half, half - row as f32 - 0.5);
            let d = (x * x + y * y).sqrt() / radius_m;
            if d <= 1.0 {
                heights[row * n + col] = height_m
                    * match shape {
                        CrownShape::Cone => 1.0 - 0.6 * d,
                        CrownShape::Dome => 0.35 + 0.65 * (1.0 - d * d).sqrt(),
                    };
                crown[row * n + col] = true;
            }
        }
    }
    TreeInput {
        id,
        height_m,
        crown_radius_m: radius_m,
        ortho: RgbImage::from_pixel(224, 224, Rgb(colour)),
        ortho_half_extent_m: InputSpec::default().half_extent_m(radius_m),
        chm: HeightPatch {
            cell_m: 1.0,
            width: n,
            height: n,
            origin: [-half, half],
            heights,
            crown,
        },
    }
}

/// The benchmark crown: a green dome 2.5 × its radius tall.
pub fn dome_tree(id: u64, radius_m: f32) -> TreeInput {
    crown(
        id,
        radius_m,
        2.5 * radius_m,
        CrownShape::Dome,
        [60, 110, 45],
    )
}
