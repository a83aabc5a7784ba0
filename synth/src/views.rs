//! Views of a ground-truth cloud: coloured side views (for contact sheets) and the soft
//! silhouettes the trainer's projection losses compare against (reference implementation:
//! Gaussian splats, σ = 1.5 px, summed and saturated as s / (s + 1)).

use glam::DVec3;
use image::{GrayImage, Luma, Rgb, RgbImage};

use crate::sampling::ColouredPoint;

pub use treeon_model::UnitCube;

/// The unit cube of a ground-truth cloud.
pub fn unit_cube_of(points: &[ColouredPoint]) -> UnitCube {
    UnitCube::of(points.iter().map(|p| p.p.to_array()))
}

/// A view direction: rotation about the vertical axis (side views) or the top view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum View {
    Side { degrees: f64 },
    Top,
}

impl View {
    /// The five views the trainer uses.
    pub const TRAINING: [View; 5] = [
        View::Side { degrees: 0.0 },
        View::Side { degrees: 45.0 },
        View::Side { degrees: 90.0 },
        View::Side { degrees: 135.0 },
        View::Top,
    ];

    pub fn file_stem(&self) -> String {
        match self {
            View::Side { degrees } => format!("sil_{:03}", degrees.round() as i32),
            View::Top => "sil_top".into(),
        }
    }

    /// Image coordinates (u right, v up, both in [0, 1]) and depth towards the viewer.
    pub fn project(&self, q: DVec3) -> (f64, f64, f64) {
        match *self {
            View::Side { degrees } => {
                let (s, c) = degrees.to_radians().sin_cos();
                // Looking along +y rotated by `degrees` about z.
                let x = (q.x - 0.5) * c + (q.y - 0.5) * s + 0.5;
                let depth = -(q.x - 0.5) * s + (q.y - 0.5) * c;
                (x, q.z, -depth)
            }
            View::Top => (q.x, q.y, q.z),
        }
    }
}

/// Soft silhouette of `points` (already in the unit cube) in a `size × size` image.
pub fn silhouette(points: &[DVec3], view: View, size: usize, sigma_px: f64) -> GrayImage {
    let mut acc = vec![0.0f64; size * size];
    let r = (3.0 * sigma_px).ceil() as i64;
    let inv = 1.0 / (2.0 * sigma_px * sigma_px);
    let taps = (2 * r + 1) as usize;
    let mut wx = vec![0.0; taps];
    let mut wy = vec![0.0; taps];
    // The Gaussian is separable, and with f the offset from the nearest pixel,
    // exp(−(d − f)² c) = exp(−d² c) · exp(2fc)^d · exp(−f² c): per point and axis two
    // exponentials and a table, not 2r + 1 exponentials.
    let table: Vec<f64> = (-r..=r).map(|d| (-((d * d) as f64) * inv).exp()).collect();
    let weights = |w: &mut [f64], f: f64| {
        let step = (2.0 * f * inv).exp();
        let mut pow = (-(r as f64) * 2.0 * f * inv - f * f * inv).exp();
        for (wk, g) in w.iter_mut().zip(&table) {
            *wk = g * pow;
            pow *= step;
        }
    };
    for q in points {
        let (u, v, _) = view.project(*q);
        let (px, py) = (u * size as f64 - 0.5, (1.0 - v) * size as f64 - 0.5);
        let (cx, cy) = (px.round() as i64, py.round() as i64);
        weights(&mut wx, px - cx as f64);
        weights(&mut wy, py - cy as f64);
        for (ky, wyk) in wy.iter().enumerate() {
            let y = cy + ky as i64 - r;
            if y < 0 || y >= size as i64 {
                continue;
            }
            for (kx, wxk) in wx.iter().enumerate() {
                let x = cx + kx as i64 - r;
                if x < 0 || x >= size as i64 {
                    continue;
                }
                acc[y as usize * size + x as usize] += wxk * wyk;
            }
        }
    }
    GrayImage::from_fn(size as u32, size as u32, |x, y| {
        let s = acc[y as usize * size + x as usize];
        Luma([((s / (s + 1.0)) * 255.0).round() as u8])
    })
}

/// A coloured orthographic side view (x right, z up), nearest point wins, splats of
/// `radius_px`, on a white background; the tree fills `size` with a margin.
pub fn side_view(points: &[ColouredPoint], unit: &UnitCube, size: u32, radius_px: i64) -> RgbImage {
    let mut img = RgbImage::from_pixel(size, size, Rgb([255, 255, 255]));
    let mut depth = vec![f64::NEG_INFINITY; (size * size) as usize];
    let view = View::Side { degrees: 0.0 };
    for p in points {
        let (u, v, d) = view.project(DVec3::from_array(unit.apply(p.p.to_array())));
        let (cx, cy) = (
            (u * 0.9 + 0.05) * size as f64,
            ((1.0 - v) * 0.9 + 0.05) * size as f64,
        );
        for dy in -radius_px..=radius_px {
            for dx in -radius_px..=radius_px {
                let (x, y) = (cx as i64 + dx, cy as i64 + dy);
                if x < 0 || y < 0 || x >= size as i64 || y >= size as i64 {
                    continue;
                }
                let i = (y as u32 * size + x as u32) as usize;
                if d > depth[i] {
                    depth[i] = d;
                    img.put_pixel(x as u32, y as u32, Rgb(p.colour));
                }
            }
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn silhouette_of_a_column_is_a_vertical_bar() {
        let pts: Vec<DVec3> = (0..200)
            .map(|i| DVec3::new(0.5, 0.5, i as f64 / 200.0))
            .collect();
        let img = silhouette(&pts, View::Side { degrees: 45.0 }, 90, 1.5);
        assert!(img.get_pixel(45, 45).0[0] > 200);
        assert_eq!(img.get_pixel(10, 45).0[0], 0);
        let top = silhouette(&pts, View::Top, 90, 1.5);
        assert!(top.get_pixel(45, 45).0[0] > 250);
        assert_eq!(top.get_pixel(45, 10).0[0], 0);
    }

    #[test]
    fn a_point_splats_the_gaussian_it_names() {
        let q = DVec3::new(0.537, 0.5, 0.4213);
        let (size, sigma) = (64usize, 1.5);
        let img = silhouette(&[q], View::Top, size, sigma);
        let (px, py) = (q.x * size as f64 - 0.5, (1.0 - q.y) * size as f64 - 0.5);
        for (x, y, p) in img.enumerate_pixels() {
            let d2 = (x as f64 - px).powi(2) + (y as f64 - py).powi(2);
            let near = (x as f64 - px.round()).abs() <= 5.0 && (y as f64 - py.round()).abs() <= 5.0;
            let s = if near {
                (-d2 / (2.0 * sigma * sigma)).exp()
            } else {
                0.0
            };
            let want = (s / (s + 1.0) * 255.0).round();
            assert!(
                (p.0[0] as f64 - want).abs() <= 1.0,
                "({x}, {y}): {} vs {want}",
                p.0[0]
            );
        }
    }

    #[test]
    fn side_views_rotate_about_the_vertical() {
        let q = DVec3::new(1.0, 0.5, 0.2);
        let (u0, v0, _) = View::Side { degrees: 0.0 }.project(q);
        let (u90, _, _) = View::Side { degrees: 90.0 }.project(q);
        assert!((u0 - 1.0).abs() < 1e-12 && (v0 - 0.2).abs() < 1e-12);
        assert!((u90 - 0.5).abs() < 1e-12);
    }
}
