//! Rendering a scene to rasters: DTM and DSM by sampling the terrain and crown surfaces,
//! the orthophoto by a top-down orthographic view with Lambert shading and cast shadows
//! marched through the canopy height field towards the sun.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::noise::Noise;
use crate::trees::LocalTree;

/// Everything needed to render one region, in region-local metres.
pub(crate) struct Scene {
    pub size: f64,
    pub trees: Vec<LocalTree>,
    pub terrain: Noise,
    pub base_elevation: f64,
    pub relief_m: f64,
    /// Terrain tilt, metres per metre east and north.
    pub tilt: [f64; 2],
    pub fields: Noise,
    pub texture: Noise,
    /// Sun azimuth (clockwise from north) and elevation, degrees.
    pub sun_azimuth_deg: f64,
    pub sun_elevation_deg: f64,
    buckets: Buckets,
}

/// Trees by 16 m grid cell, so a surface query looks at a handful of crowns.
struct Buckets {
    cell: f64,
    n: usize,
    lists: Vec<Vec<u32>>,
}

impl Buckets {
    fn new(trees: &[LocalTree], size: f64) -> Self {
        let cell = 16.0;
        let n = (size / cell).ceil() as usize + 1;
        let mut lists = vec![Vec::new(); n * n];
        let clamp = |v: f64| (v / cell).floor().clamp(0.0, (n - 1) as f64) as usize;
        for (i, t) in trees.iter().enumerate() {
            for by in clamp(t.y - t.radius)..=clamp(t.y + t.radius) {
                for bx in clamp(t.x - t.radius)..=clamp(t.x + t.radius) {
                    lists[by * n + bx].push(i as u32);
                }
            }
        }
        Self { cell, n, lists }
    }

    fn at(&self, x: f64, y: f64) -> &[u32] {
        if x < 0.0 || y < 0.0 {
            return &[];
        }
        let (bx, by) = ((x / self.cell) as usize, (y / self.cell) as usize);
        if bx >= self.n || by >= self.n {
            return &[];
        }
        &self.lists[by * self.n + bx]
    }
}

const FIELD_PALETTE: [[f64; 3]; 6] = [
    [96.0, 124.0, 62.0],   // meadow
    [168.0, 158.0, 96.0],  // ripe crop
    [124.0, 101.0, 76.0],  // ploughed
    [110.0, 134.0, 70.0],  // pasture
    [182.0, 170.0, 122.0], // stubble
    [136.0, 146.0, 82.0],  // young crop
];

impl Scene {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        size: f64,
        trees: Vec<LocalTree>,
        terrain: Noise,
        base_elevation: f64,
        relief_m: f64,
        tilt: [f64; 2],
        fields: Noise,
        texture: Noise,
        sun_azimuth_deg: f64,
        sun_elevation_deg: f64,
    ) -> Self {
        let buckets = Buckets::new(&trees, size);
        Self {
            size,
            trees,
            terrain,
            base_elevation,
            relief_m,
            tilt,
            fields,
            texture,
            sun_azimuth_deg,
            sun_elevation_deg,
            buckets,
        }
    }

    /// Terrain height at local (x, y).
    pub fn ground(&self, x: f64, y: f64) -> f64 {
        self.base_elevation
            + self.relief_m * self.terrain.at(x, y)
            + self.tilt[0] * x
            + self.tilt[1] * y
    }

    /// Highest crown surface above ground at (x, y), and whose it is.
    pub fn canopy(&self, x: f64, y: f64) -> (f64, Option<u32>) {
        let mut best = (0.0, None);
        for &i in self.buckets.at(x, y) {
            let t = &self.trees[i as usize];
            if let Some(h) = t.surface(x - t.x, y - t.y)
                && h > best.0
            {
                best = (h, Some(i));
            }
        }
        best
    }

    /// Unit vector towards the sun (x east, y north, z up).
    fn sun(&self) -> [f64; 3] {
        let (az, el) = (
            self.sun_azimuth_deg.to_radians(),
            self.sun_elevation_deg.to_radians(),
        );
        [az.sin() * el.cos(), az.cos() * el.cos(), el.sin()]
    }
}

/// A north-up raster of `n × n` cells of `res` metres whose north-west corner is the region's.
pub(crate) fn cells(size: f64, res: f64) -> usize {
    (size / res).round() as usize
}

/// Evaluates `f(x, y)` at every cell centre of the north-up `n × n` raster, row by row.
fn per_cell<T>(size: f64, res: f64, mut f: impl FnMut(f64, f64) -> T) -> Vec<T> {
    let n = cells(size, res);
    let mut out = Vec::with_capacity(n * n);
    for r in 0..n {
        let y = size - (r as f64 + 0.5) * res;
        for c in 0..n {
            out.push(f((c as f64 + 0.5) * res, y));
        }
    }
    out
}

/// DTM: terrain height at each cell centre.
pub(crate) fn dtm(scene: &Scene, res: f64) -> Vec<f32> {
    per_cell(scene.size, res, |x, y| scene.ground(x, y) as f32)
}

/// DSM: terrain plus the highest crown surface over 3 × 3 samples in each cell (a first-return
/// surface model keeps the highest point per cell).
pub(crate) fn dsm(scene: &Scene, res: f64) -> Vec<f32> {
    per_cell(scene.size, res, |x0, y0| {
        let mut h: f64 = 0.0;
        for sy in [-1.0, 0.0, 1.0] {
            for sx in [-1.0, 0.0, 1.0] {
                h = h.max(scene.canopy(x0 + sx * res / 3.0, y0 + sy * res / 3.0).0);
            }
        }
        (scene.ground(x0, y0) + h) as f32
    })
}

/// The orthophoto as three band-sequential channels.
pub(crate) fn ortho(scene: &Scene, res: f64, rng: &mut ChaCha8Rng) -> [Vec<u8>; 3] {
    let n = cells(scene.size, res);
    // Canopy height field at pixel resolution.
    let field = per_cell(scene.size, res, |x, y| scene.canopy(x, y));
    let height: Vec<f32> = field.iter().map(|(h, _)| *h as f32).collect();
    let owner: Vec<u32> = field.iter().map(|(_, t)| t.unwrap_or(u32::MAX)).collect();
    let max_h = height.iter().cloned().fold(0.0f32, f32::max) as f64;

    // Cast shadows: march from each pixel's surface towards the sun through the height field.
    let sun = scene.sun();
    let horiz = (sun[0] * sun[0] + sun[1] * sun[1]).sqrt().max(1e-9);
    let rise_per_m = sun[2] / horiz;
    let (step_c, step_r) = (sun[0] / horiz, -sun[1] / horiz); // pixels per pixel step
    let mut lit = vec![1.0f32; n * n];
    for r in 0..n {
        for c in 0..n {
            let h0 = height[r * n + c] as f64 + 0.25;
            let (mut fc, mut fr, mut z) = (c as f64 + 0.5, r as f64 + 0.5, h0);
            while z < max_h {
                fc += step_c;
                fr += step_r;
                z += rise_per_m * res;
                if fc < 0.0 || fr < 0.0 || fc >= n as f64 || fr >= n as f64 {
                    break;
                }
                if height[fr as usize * n + fc as usize] as f64 > z {
                    lit[r * n + c] = 0.0;
                    break;
                }
            }
        }
    }
    // Soft penumbra: a 5 × 5 box blur of the shadow mask.
    let lit = box_blur(&lit, n, 2);

    let mut bands = [vec![0u8; n * n], vec![0u8; n * n], vec![0u8; n * n]];
    for r in 0..n {
        let y = scene.size - (r as f64 + 0.5) * res;
        for c in 0..n {
            let x = (c as f64 + 0.5) * res;
            let i = r * n + c;
            let light = lit[i] as f64;
            let fine = scene.texture.at(x, y);
            let colour = if owner[i] != u32::MAX {
                let t = &scene.trees[owner[i] as usize];
                // Surface normal from the height field.
                let at = |cc: usize, rr: usize| height[rr * n + cc] as f64;
                let (cl, cr) = (c.saturating_sub(1), (c + 1).min(n - 1));
                let (ru, rd) = (r.saturating_sub(1), (r + 1).min(n - 1));
                let dzdx = (at(cr, r) - at(cl, r)) / ((cr - cl).max(1) as f64 * res);
                let dzdy = (at(c, ru) - at(c, rd)) / ((rd - ru).max(1) as f64 * res);
                let norm = (dzdx * dzdx + dzdy * dzdy + 1.0).sqrt();
                let lambert = ((-dzdx * sun[0] - dzdy * sun[1] + sun[2]) / norm).max(0.0);
                let shade = (0.3 + 0.8 * lambert * (0.45 + 0.55 * light)) * (1.0 + 0.22 * fine);
                t.colour.map(|v| v as f64 * shade)
            } else {
                let warp = 18.0 * scene.fields.at(x * 0.7, y * 0.7);
                let (fx, fy) = (((x + warp) / 110.0).floor(), ((y - warp) / 90.0).floor());
                let pick = ((scene.fields.at(fx * 37.1, fy * 53.7) + 1.0) * 0.5 * 5.999) as usize;
                let base = FIELD_PALETTE[pick.min(FIELD_PALETTE.len() - 1)];
                let shade = (0.42 + 0.58 * light) * (1.0 + 0.1 * fine);
                // Shadows on the ground are a little bluish (sky light).
                [
                    base[0] * shade,
                    base[1] * shade,
                    base[2] * shade + 10.0 * (1.0 - light),
                ]
            };
            for (band, v) in bands.iter_mut().zip(colour) {
                band[i] = (v + gaussian(rng) * 3.0).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    bands
}

fn box_blur(v: &[f32], n: usize, radius: usize) -> Vec<f32> {
    let pass = |src: &[f32], horizontal: bool| {
        let mut out = vec![0.0f32; n * n];
        for a in 0..n {
            for b in 0..n {
                let (lo, hi) = (b.saturating_sub(radius), (b + radius).min(n - 1));
                let mut s = 0.0;
                for k in lo..=hi {
                    s += if horizontal {
                        src[a * n + k]
                    } else {
                        src[k * n + a]
                    };
                }
                let idx = if horizontal { a * n + b } else { b * n + a };
                out[idx] = s / (hi - lo + 1) as f32;
            }
        }
        out
    };
    pass(&pass(v, true), false)
}

/// A standard normal sample (Box–Muller).
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trees::{CrownShape, Layout};

    fn one_tree_scene(sun_az: f64) -> Scene {
        let tree = LocalTree {
            x: 30.0,
            y: 30.0,
            height: 15.0,
            radius: 4.0,
            base: 5.0,
            shape: CrownShape::Ellipsoid,
            layout: Layout::Isolated,
            colour: [60, 110, 40],
            lumps: Noise::new(1, 2.0, 2),
        };
        Scene::new(
            60.0,
            vec![tree],
            Noise::new(2, 200.0, 3),
            300.0,
            0.0,
            [0.0, 0.0],
            Noise::new(3, 100.0, 2),
            Noise::new(4, 2.0, 2),
            sun_az,
            45.0,
        )
    }

    #[test]
    fn dsm_minus_dtm_is_the_tree() {
        let s = one_tree_scene(180.0);
        let (dsm, dtm) = (dsm(&s, 1.0), dtm(&s, 1.0));
        let n = cells(60.0, 1.0);
        let chm: Vec<f32> = dsm.iter().zip(&dtm).map(|(a, b)| a - b).collect();
        let max = chm.iter().cloned().fold(0.0, f32::max);
        assert!((max - 15.0).abs() < 0.6, "max {max}");
        // The apex cell is at (30, 30): row 29/30, column 29/30.
        let (mut best, mut at) = (0.0, 0);
        for (i, &v) in chm.iter().enumerate() {
            if v > best {
                best = v;
                at = i;
            }
        }
        let (r, c) = (at / n, at % n);
        assert!((29..=30).contains(&r) && (29..=30).contains(&c), "{r} {c}");
        // Far from the tree the DSM is the ground.
        assert_eq!(chm[5 * n + 5], 0.0);
    }

    #[test]
    fn shadow_falls_away_from_the_sun() {
        // Sun in the south: the shadow lies north of the tree.
        let s = one_tree_scene(180.0);
        let mut rng = rand::SeedableRng::seed_from_u64(1);
        let bands = ortho(&s, 0.5, &mut rng);
        let n = cells(60.0, 0.5);
        let lum = |x: f64, y: f64| {
            let (c, r) = ((x / 0.5) as usize, ((60.0 - y) / 0.5) as usize);
            bands.iter().map(|b| b[r * n + c] as f64).sum::<f64>()
        };
        let north = lum(30.0, 30.0 + 4.0 + 6.0);
        let south = lum(30.0, 30.0 - 4.0 - 6.0);
        assert!(north < 0.7 * south, "north {north} south {south}");
    }
}
