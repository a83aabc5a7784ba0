//! Rendering a region: the DTM from fractal terrain, the DSM and the orthophoto from the
//! same splat renderer as the training samples (top-down z-buffer of the grown trees,
//! shadow map with soft shadows), so regions and samples look alike.

use glam::DVec3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::noise::Noise;
use crate::sample::PixelNoise;
use crate::scene::{Grid, Ground, ShadowMap, Splat, Sun, shade, spin, top_down};

/// A region's ground: gently rolling terrain under a patchwork of fields.
pub(crate) struct RegionGround {
    pub terrain: Noise,
    pub base_elevation: f64,
    pub relief_m: f64,
    /// Terrain tilt, metres per metre east and north.
    pub tilt: [f64; 2],
    pub fields: Noise,
    pub texture: Noise,
}

const FIELD_PALETTE: [[f64; 3]; 6] = [
    [96.0, 124.0, 62.0],   // meadow
    [168.0, 158.0, 96.0],  // ripe crop
    [124.0, 101.0, 76.0],  // ploughed
    [110.0, 134.0, 70.0],  // pasture
    [182.0, 170.0, 122.0], // stubble
    [136.0, 146.0, 82.0],  // young crop
];

impl Ground for RegionGround {
    fn height(&self, x: f64, y: f64) -> f64 {
        self.base_elevation
            + self.relief_m * self.terrain.at(x, y)
            + self.tilt[0] * x
            + self.tilt[1] * y
    }

    fn albedo(&self, x: f64, y: f64) -> [f64; 3] {
        let warp = 18.0 * self.fields.at(x * 0.7, y * 0.7);
        let (fx, fy) = (((x + warp) / 110.0).floor(), ((y - warp) / 90.0).floor());
        let pick = ((self.fields.at(fx * 37.1, fy * 53.7) + 1.0) * 0.5 * 5.999) as usize;
        let base = FIELD_PALETTE[pick.min(FIELD_PALETTE.len() - 1)];
        let f = 1.0 + 0.1 * self.texture.at(x, y);
        base.map(|c| c * f)
    }
}

/// Cells of `res` metres across a region of `size` metres.
pub(crate) fn cells(size: f64, res: f64) -> usize {
    (size / res).round() as usize
}

/// The north-up grid of a region raster: its north-west corner is the region's.
fn grid(size: f64, res: f64) -> Grid {
    let n = cells(size, res);
    let half = n as f64 * res * 0.5;
    Grid {
        cx: half,
        cy: size - half,
        n,
        res,
    }
}

/// DTM: terrain height at each cell centre.
pub(crate) fn dtm(ground: &RegionGround, size: f64, res: f64) -> Vec<f32> {
    let g = grid(size, res);
    let mut out = Vec::with_capacity(g.n * g.n);
    for row in 0..g.n {
        for col in 0..g.n {
            let (x, y) = g.centre(col, row);
            out.push(ground.height(x, y) as f32);
        }
    }
    out
}

/// DSM: the highest surface over 3 × 3 samples in each cell (a first-return model).
pub(crate) fn dsm(splats: &[Splat], ground: &RegionGround, size: f64, res: f64) -> Vec<f32> {
    let g = grid(size, res);
    let sub = 3;
    let fine_grid = Grid {
        n: g.n * sub,
        res: res / sub as f64,
        ..g
    };
    let fine = top_down(splats, ground, fine_grid, false);
    let mut out = vec![f32::NEG_INFINITY; g.n * g.n];
    for row in 0..fine_grid.n {
        for col in 0..fine_grid.n {
            let o = &mut out[(row / sub) * g.n + col / sub];
            *o = o.max(fine.z[row * fine_grid.n + col] as f32);
        }
    }
    out
}

/// The orthophoto (three band-sequential channels) under one sun.
pub(crate) fn ortho(
    splats: &[Splat],
    ground: &RegionGround,
    size: f64,
    res: f64,
    sun: Sun,
    rng: &mut ChaCha8Rng,
) -> [Vec<u8>; 3] {
    let g = grid(size, res);
    // One sample per pixel: a region's orthophoto is millions of pixels, and supersampling
    // would quadruple the renderer's memory (the training samples are supersampled).
    let td = top_down(splats, ground, g, true);
    let map = ShadowMap::new(splats, sun.vector(), 0.15);
    let (v, tan_half) = (sun.vector(), sun.tan_half());
    let mut noise = PixelNoise(rng.random::<u64>() | 1);
    let n = g.n;
    let mut bands = [vec![0u8; n * n], vec![0u8; n * n], vec![0u8; n * n]];
    for row in 0..n {
        for col in 0..n {
            let i = row * n + col;
            let (x, y) = g.centre(col, row);
            let lit = map.lit(DVec3::new(x, y, td.z[i]), tan_half, 0.3, spin(col, row));
            let c = shade(td.albedo[i], td.normal[i].dot(v), lit);
            for (band, a) in bands.iter_mut().zip(c) {
                band[i] = (a + noise.normal() * 3.0 + 0.5).clamp(0.0, 255.0) as u8;
            }
        }
    }
    bands
}
