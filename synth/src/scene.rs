//! The renderer of per-tree samples: trees as splats (ellipsoids for foliage clusters,
//! spheres along the thicker wood) over a terrain patch, seen by a top-down orthographic
//! camera. The visible surface is the union of the splats' top halves, so a z-buffer is
//! exact and cheap; cast shadows come from a shadow map along the sun direction with
//! percentage-closer soft shadows whose penumbra grows with the sun's angular diameter and
//! the occluder's height above the receiver.

use glam::DVec3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::growth::TreeModel;
use crate::noise::Noise;

/// A rendering primitive: an axis-aligned ellipsoid (horizontal radius `rh`, vertical `rv`).
#[derive(Debug, Clone, Copy)]
pub struct Splat {
    pub c: DVec3,
    pub rh: f64,
    pub rv: f64,
    pub colour: [u8; 3],
    /// 1 = the sample's target tree, 2.. = surrounding trees.
    pub owner: u16,
}

/// Splats of a tree placed with its foot at `at`.
pub fn splats(tree: &TreeModel, at: DVec3, owner: u16) -> Vec<Splat> {
    let mut out: Vec<Splat> = tree
        .foliage
        .iter()
        .map(|b| Splat {
            c: b.c + at,
            rh: b.rh,
            rv: b.rv,
            colour: b.colour,
            owner,
        })
        .collect();
    for c in &tree.wood {
        let r = 0.5 * (c.ra + c.rb);
        if r < 0.05 {
            continue; // twigs vanish at orthophoto resolutions
        }
        let len = (c.b - c.a).length();
        let n = ((len / r.max(0.15)).ceil() as usize).max(1);
        for k in 0..=n {
            let t = k as f64 / n as f64;
            let rr = c.ra + (c.rb - c.ra) * t;
            out.push(Splat {
                c: c.a.lerp(c.b, t) + at,
                rh: rr,
                rv: rr,
                colour: tree.bark,
                owner,
            });
        }
    }
    out
}

/// What the top-down renderer needs of the ground.
pub trait Ground {
    /// Absolute height at local (x, y).
    fn height(&self, x: f64, y: f64) -> f64;
    /// sRGB albedo (0–255 scale) at local (x, y).
    fn albedo(&self, x: f64, y: f64) -> [f64; 3];
}

impl Ground for Terrain {
    fn height(&self, x: f64, y: f64) -> f64 {
        Terrain::height(self, x, y)
    }
    fn albedo(&self, x: f64, y: f64) -> [f64; 3] {
        Terrain::albedo(self, x, y)
    }
}

/// Terrain kinds of the per-tree patches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TerrainKind {
    Flat,
    Hilly,
    Sloped,
}

/// A terrain patch: height and colour as functions of local (x, y).
#[derive(Debug, Clone)]
pub struct Terrain {
    pub kind: TerrainKind,
    relief: Noise,
    relief_m: f64,
    /// `relief` at the origin, so the patch is at height 0 there.
    relief_origin: f64,
    tilt: [f64; 2],
    texture: Noise,
    fine: Noise,
    palette: [[f64; 3]; 2],
}

const GROUND_PALETTES: [[[f64; 3]; 2]; 5] = [
    [[98.0, 128.0, 64.0], [122.0, 140.0, 74.0]],   // meadow
    [[110.0, 134.0, 70.0], [92.0, 112.0, 58.0]],   // pasture
    [[168.0, 158.0, 100.0], [150.0, 140.0, 88.0]], // ripe crop
    [[126.0, 104.0, 80.0], [108.0, 92.0, 72.0]],   // ploughed
    [[140.0, 146.0, 90.0], [120.0, 132.0, 76.0]],  // dry grass
];

impl Terrain {
    pub fn random(rng: &mut ChaCha8Rng) -> Self {
        let kind = match rng.random_range(0..3) {
            0 => TerrainKind::Flat,
            1 => TerrainKind::Hilly,
            _ => TerrainKind::Sloped,
        };
        let (relief_m, tilt) = match kind {
            TerrainKind::Flat => (0.3, [0.0, 0.0]),
            TerrainKind::Hilly => (rng.random_range(1.5..4.0), [0.0, 0.0]),
            TerrainKind::Sloped => {
                let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                let g = rng.random_range(0.04..0.2);
                (0.5, [a.cos() * g, a.sin() * g])
            }
        };
        let relief = Noise::new(rng.random(), 35.0, 3);
        Self {
            kind,
            relief_origin: relief.at(0.0, 0.0),
            relief,
            relief_m,
            tilt,
            texture: Noise::new(rng.random(), 6.0, 2),
            fine: Noise::new(rng.random(), 0.6, 1),
            palette: GROUND_PALETTES[rng.random_range(0..GROUND_PALETTES.len())],
        }
    }

    /// Height relative to the patch centre (0 at the origin).
    pub fn height(&self, x: f64, y: f64) -> f64 {
        self.relief_m * (self.relief.at(x, y) - self.relief_origin)
            + self.tilt[0] * x
            + self.tilt[1] * y
    }

    pub fn albedo(&self, x: f64, y: f64) -> [f64; 3] {
        let t = (self.texture.at(x, y) * 0.5 + 0.5).clamp(0.0, 1.0);
        let f = 1.0 + 0.12 * self.fine.at(x, y);
        let [a, b] = self.palette;
        [0, 1, 2].map(|i| (a[i] * (1.0 - t) + b[i] * t) * f)
    }
}

/// A north-up square grid of `n × n` cells of `res` m centred on (cx, cy).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    pub cx: f64,
    pub cy: f64,
    pub n: usize,
    pub res: f64,
}

impl Grid {
    pub fn west(&self) -> f64 {
        self.cx - self.n as f64 * self.res * 0.5
    }
    pub fn north(&self) -> f64 {
        self.cy + self.n as f64 * self.res * 0.5
    }
    pub fn centre(&self, col: usize, row: usize) -> (f64, f64) {
        (
            self.west() + (col as f64 + 0.5) * self.res,
            self.north() - (row as f64 + 0.5) * self.res,
        )
    }
}

/// The visible surface seen from above.
pub struct TopDown {
    pub grid: Grid,
    /// Absolute surface height.
    pub z: Vec<f64>,
    /// Terrain height under each cell.
    pub ground: Vec<f64>,
    pub normal: Vec<DVec3>,
    /// Empty unless asked for.
    pub albedo: Vec<[f64; 3]>,
    /// 0 where the ground is visible.
    pub owner: Vec<u16>,
}

/// Rasterises the splats' top surfaces over the terrain (colours only `with_albedo`).
pub fn top_down(splats: &[Splat], terrain: &impl Ground, grid: Grid, with_albedo: bool) -> TopDown {
    let n = grid.n;
    // Terrain heights vary over tens of metres: evaluate them on a 1 m lattice and
    // interpolate; the ground texture (sub-metre detail) is evaluated per cell.
    let lattice = 1.0;
    let (west, north) = (grid.west(), grid.north());
    let m = ((n as f64 * grid.res) / lattice).ceil() as usize + 2;
    let mut coarse = Vec::with_capacity(m * m);
    for j in 0..m {
        for i in 0..m {
            coarse.push(terrain.height(west + i as f64 * lattice, north - j as f64 * lattice));
        }
    }
    let mut z = Vec::with_capacity(n * n);
    let mut albedo = Vec::with_capacity(if with_albedo { n * n } else { 0 });
    for row in 0..n {
        for col in 0..n {
            let (x, y) = grid.centre(col, row);
            let (fi, fj) = ((x - west) / lattice, (north - y) / lattice);
            let (i, j) = ((fi as usize).min(m - 2), (fj as usize).min(m - 2));
            let (tx, ty) = (fi - i as f64, fj - j as f64);
            let h = |a: usize, b: usize| coarse[b * m + a];
            let top = h(i, j) * (1.0 - tx) + h(i + 1, j) * tx;
            let bottom = h(i, j + 1) * (1.0 - tx) + h(i + 1, j + 1) * tx;
            z.push(top * (1.0 - ty) + bottom * ty);
            if with_albedo {
                // The ground texture at the resolution of the output pixel (2 × 2 cells):
                // its sub-pixel detail would be averaged away anyway.
                if row % 2 == 0 && col % 2 == 0 {
                    albedo.push(terrain.albedo(x + 0.5 * grid.res, y - 0.5 * grid.res));
                } else {
                    let src = (row - row % 2) * n + (col - col % 2);
                    albedo.push(albedo[src]);
                }
            }
        }
    }
    // Ground normals from the grid's own heights (central differences).
    let mut normal = Vec::with_capacity(n * n);
    for row in 0..n {
        for col in 0..n {
            let (cl, cr) = (col.saturating_sub(1), (col + 1).min(n - 1));
            let (ru, rd) = (row.saturating_sub(1), (row + 1).min(n - 1));
            let dx = (z[row * n + cr] - z[row * n + cl]) / ((cr - cl).max(1) as f64 * grid.res);
            let dy = (z[ru * n + col] - z[rd * n + col]) / ((rd - ru).max(1) as f64 * grid.res);
            normal.push(DVec3::new(-dx, -dy, 1.0).normalize());
        }
    }
    let ground = z.clone();
    // The winning splat per cell; normals, colours and owners are filled in once at the end
    // (a cell is overwritten many times while the splats are drawn in arbitrary order).
    let mut winner = vec![u32::MAX; n * n];
    for (k, s) in splats.iter().enumerate() {
        // (`as usize` truncates and saturates at 0: the floor of the non-negative values)
        let c0 = ((s.c.x - s.rh - west) / grid.res) as usize;
        let c1 = (((s.c.x + s.rh - west) / grid.res).ceil().min(n as f64)) as usize;
        let r0 = ((north - s.c.y - s.rh) / grid.res) as usize;
        let r1 = (((north - s.c.y + s.rh) / grid.res).ceil().min(n as f64)) as usize;
        let inv = 1.0 / (s.rh * s.rh);
        for row in r0..r1 {
            for col in c0..c1 {
                let (x, y) = grid.centre(col, row);
                let (dx, dy) = (x - s.c.x, y - s.c.y);
                let d2 = (dx * dx + dy * dy) * inv;
                if d2 >= 1.0 {
                    continue;
                }
                let top = s.c.z + s.rv * (1.0 - d2).sqrt();
                let i = row * n + col;
                if top > z[i] {
                    z[i] = top;
                    winner[i] = k as u32;
                }
            }
        }
    }
    let mut owner = vec![0u16; n * n];
    for (i, &k) in winner.iter().enumerate() {
        let Some(s) = splats.get(k as usize) else {
            continue;
        };
        let (x, y) = grid.centre(i % n, i / n);
        let (dx, dy) = (x - s.c.x, y - s.c.y);
        let inv = 1.0 / (s.rh * s.rh);
        let h = s.rv * (1.0 - (dx * dx + dy * dy) * inv).sqrt();
        normal[i] = DVec3::new(dx * inv, dy * inv, h / (s.rv * s.rv)).normalize();
        if with_albedo {
            albedo[i] = s.colour.map(|c| c as f64);
        }
        owner[i] = s.owner;
    }
    TopDown {
        grid,
        z,
        ground,
        normal,
        albedo,
        owner,
    }
}

/// A depth map seen from the sun (larger depth = nearer the sun).
pub struct ShadowMap {
    sun: DVec3,
    e1: DVec3,
    e2: DVec3,
    a0: f64,
    b0: f64,
    res: f64,
    /// 1 / `res`: the filters' taps multiply rather than divide.
    inv_res: f64,
    w: usize,
    h: usize,
    depth: Vec<f32>,
    /// Maximum depth per block of `BLOCK × BLOCK` cells: most receivers see no occluder
    /// within their search radius, which a few block look-ups tell.
    blocks: Vec<f32>,
    bw: usize,
}

const BLOCK: usize = 16;

impl ShadowMap {
    pub fn new(splats: &[Splat], sun: DVec3, res: f64) -> Self {
        let sun = sun.normalize();
        let e1 = DVec3::Z.cross(sun).try_normalize().unwrap_or(DVec3::X);
        let e2 = sun.cross(e1);
        let (mut a0, mut b0, mut a1, mut b1) = (
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        );
        for s in splats {
            let r = s.rh.max(s.rv);
            let (a, b) = (s.c.dot(e1), s.c.dot(e2));
            a0 = a0.min(a - r);
            b0 = b0.min(b - r);
            a1 = a1.max(a + r);
            b1 = b1.max(b + r);
        }
        if splats.is_empty() {
            (a0, b0, a1, b1) = (0.0, 0.0, res, res);
        }
        // At most 4096 cells a side: large scenes get coarser cells, never less coverage.
        let res = res.max((a1 - a0).max(b1 - b0) / 4094.0);
        let w = ((a1 - a0) / res).ceil() as usize + 2;
        let h = ((b1 - b0) / res).ceil() as usize + 2;
        let mut depth = vec![f32::NEG_INFINITY; w * h];
        for s in splats {
            // The ellipsoid seen along the sun: approximated by a sphere of the mean radius.
            let r = (2.0 * s.rh + s.rv) / 3.0;
            let (a, b, t) = (s.c.dot(e1), s.c.dot(e2), s.c.dot(sun));
            let c0 = ((a - r - a0) / res) as usize;
            let c1 = (((a + r - a0) / res).ceil() as usize).min(w);
            let r0 = ((b - r - b0) / res) as usize;
            let r1 = (((b + r - b0) / res).ceil() as usize).min(h);
            for row in r0..r1 {
                for col in c0..c1 {
                    let (pa, pb) = (a0 + (col as f64 + 0.5) * res, b0 + (row as f64 + 0.5) * res);
                    let d2 = (pa - a).powi(2) + (pb - b).powi(2);
                    if d2 < r * r {
                        let top = (t + (r * r - d2).sqrt()) as f32;
                        let i = row * w + col;
                        if top > depth[i] {
                            depth[i] = top;
                        }
                    }
                }
            }
        }
        let (bw, bh) = (w.div_ceil(BLOCK), h.div_ceil(BLOCK));
        let mut blocks = vec![f32::NEG_INFINITY; bw * bh];
        for row in 0..h {
            for col in 0..w {
                let b = &mut blocks[(row / BLOCK) * bw + col / BLOCK];
                *b = b.max(depth[row * w + col]);
            }
        }
        Self {
            sun,
            e1,
            e2,
            a0,
            b0,
            res,
            inv_res: 1.0 / res,
            w,
            h,
            depth,
            blocks,
            bw,
        }
    }

    /// The largest depth within `radius` (light-space metres) of (a, b), by blocks.
    fn max_near(&self, a: f64, b: f64, radius: f64) -> f32 {
        let (fa0, fa1) = (
            (a - radius - self.a0) / self.res,
            (a + radius - self.a0) / self.res,
        );
        let (fb0, fb1) = (
            (b - radius - self.b0) / self.res,
            (b + radius - self.b0) / self.res,
        );
        if fa1 < 0.0 || fb1 < 0.0 || fa0 >= self.w as f64 || fb0 >= self.h as f64 {
            return f32::NEG_INFINITY;
        }
        // (`as usize` saturates negatives at 0 and truncates: the clipped floor)
        let (c0, c1) = (fa0 as usize / BLOCK, (fa1 as usize).min(self.w - 1) / BLOCK);
        let (r0, r1) = (fb0 as usize / BLOCK, (fb1 as usize).min(self.h - 1) / BLOCK);
        let mut m = f32::NEG_INFINITY;
        for br in r0..=r1 {
            for bc in c0..=c1 {
                m = m.max(self.blocks[br * self.bw + bc]);
            }
        }
        m
    }

    fn at(&self, a: f64, b: f64) -> f32 {
        let (c, r) = ((a - self.a0) * self.inv_res, (b - self.b0) * self.inv_res);
        if c < 0.0 || r < 0.0 || c >= self.w as f64 || r >= self.h as f64 {
            return f32::NEG_INFINITY;
        }
        self.depth[r as usize * self.w + c as usize]
    }

    /// Fraction of the sun's disc (angular diameter `alpha_deg`) visible from `p`:
    /// percentage-closer soft shadows (a blocker search, then a filter whose radius is the
    /// penumbra width) over Vogel discs rotated per receiver.
    ///
    /// `tan_half` is tan(α / 2) of the sun's angular diameter α; `spin` the (sin, cos) of the
    /// receiver's tap rotation.
    pub fn lit(&self, p: DVec3, tan_half: f64, bias: f64, spin: (f64, f64)) -> f64 {
        let (a, b, t) = (p.dot(self.e1), p.dot(self.e2), p.dot(self.sun) + bias);
        let (s, c) = spin;
        let tap = |o: &[f64; 2], radius: f64| {
            let (x, y) = (o[0] * c - o[1] * s, o[0] * s + o[1] * c);
            self.at(a + radius * x, b + radius * y)
        };
        // Blocker search over a generous radius, plus the occluder straight towards the sun.
        let search = (30.0 * tan_half).max(self.res);
        if self.max_near(a, b, search) as f64 <= t {
            return 1.0;
        }
        let (mut sum, mut count) = (0.0, 0usize);
        let centre = self.at(a, b) as f64;
        if centre > t {
            sum += centre - t;
            count += 1;
        }
        for o in &VOGEL_8 {
            let d = tap(o, search) as f64;
            if d > t {
                sum += d - t;
                count += 1;
            }
        }
        if count == 0 {
            return 1.0;
        }
        let penumbra = (sum / count as f64 * tan_half).max(0.5 * self.res);
        let mut blocked = 0;
        for o in &VOGEL_12 {
            if tap(o, penumbra) as f64 > t {
                blocked += 1;
            }
        }
        1.0 - blocked as f64 / VOGEL_12.len() as f64
    }
}

/// Vogel (golden-angle) discs of unit radius: evenly spread taps for the shadow filters.
const fn vogel<const N: usize>() -> [[f64; 2]; N] {
    // Evaluated at compile time (const fn has no libm, hence the series below).
    let mut out = [[0.0; 2]; N];
    let mut k = 0;
    while k < N {
        let r = sqrt_const((k as f64 + 0.5) / N as f64);
        let ang = k as f64 * 2.399_963_229_728_653;
        out[k] = [r * cos_const(ang), r * sin_const(ang)];
        k += 1;
    }
    out
}

const fn sqrt_const(v: f64) -> f64 {
    let mut x = if v > 1.0 { v } else { 1.0 };
    let mut i = 0;
    while i < 40 {
        x = 0.5 * (x + v / x);
        i += 1;
    }
    x
}

const fn sin_const(x: f64) -> f64 {
    // Reduce to [-π, π], then a Taylor series (ample for tap positions).
    let tau = std::f64::consts::TAU;
    let mut y = x - ((x / tau) as i64 as f64) * tau;
    if y > std::f64::consts::PI {
        y -= tau;
    }
    let (mut term, mut sum, mut n) = (y, y, 1);
    while n < 15 {
        term = -term * y * y / ((2 * n) as f64 * (2 * n + 1) as f64);
        sum += term;
        n += 1;
    }
    sum
}

const fn cos_const(x: f64) -> f64 {
    sin_const(x + std::f64::consts::FRAC_PI_2)
}

const VOGEL_8: [[f64; 2]; 8] = vogel::<8>();
const VOGEL_12: [[f64; 2]; 12] = vogel::<12>();

/// A sun: azimuth clockwise from north and elevation (degrees), angular diameter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Sun {
    pub azimuth_deg: f64,
    pub elevation_deg: f64,
    pub angular_diameter_deg: f64,
}

impl Sun {
    pub fn random(rng: &mut ChaCha8Rng) -> Self {
        Self {
            azimuth_deg: rng.random_range(0.0..360.0),
            elevation_deg: rng.random_range(40.0..=70.0),
            angular_diameter_deg: rng.random_range(0.5..10.0),
        }
    }

    /// Unit vector towards the sun (x east, y north, z up).
    pub fn vector(&self) -> DVec3 {
        let (az, el) = (
            self.azimuth_deg.to_radians(),
            self.elevation_deg.to_radians(),
        );
        DVec3::new(az.sin() * el.cos(), az.cos() * el.cos(), el.sin())
    }
}

/// Lambert shading with sky light: the colour of a surface of `albedo` whose normal makes
/// `cos_sun` with the sun, `lit` of which reaches it.
pub fn shade(albedo: [f64; 3], cos_sun: f64, lit: f64) -> [f64; 3] {
    const SKY: [f64; 3] = [0.34, 0.37, 0.44];
    let diffuse = cos_sun.max(0.0) * lit;
    [0, 1, 2].map(|ch| albedo[ch] * (SKY[ch] + 0.78 * diffuse))
}

/// The (sin, cos) of the shadow-tap rotation of a pixel (a hash, so banding becomes fine
/// noise).
pub fn spin(col: usize, row: usize) -> (f64, f64) {
    let h = (col as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (row as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    ((h >> 40) as f64 / (1u64 << 24) as f64 * std::f64::consts::TAU).sin_cos()
}

impl Sun {
    /// tan of half the angular diameter, as [`ShadowMap::lit`] takes it.
    pub fn tan_half(&self) -> f64 {
        (self.angular_diameter_deg.to_radians() * 0.5).tan()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ball(at: DVec3, r: f64) -> Splat {
        Splat {
            c: at,
            rh: r,
            rv: r,
            colour: [50, 100, 40],
            owner: 1,
        }
    }

    #[test]
    fn top_down_sees_the_highest_surface() {
        let mut rng = rand::SeedableRng::seed_from_u64(1);
        let mut terrain = Terrain::random(&mut rng);
        terrain.relief_m = 0.0;
        terrain.tilt = [0.0, 0.0];
        let s = [
            ball(DVec3::new(0.0, 0.0, 10.0), 2.0),
            ball(DVec3::new(1.0, 0.0, 5.0), 2.0),
        ];
        let td = top_down(
            &s,
            &terrain,
            Grid {
                cx: 0.0,
                cy: 0.0,
                n: 40,
                res: 0.25,
            },
            true,
        );
        let i = 20 * 40 + 20; // cell centred at (0.125, -0.125)
        assert!((td.z[i] - 12.0).abs() < 0.02, "{}", td.z[i]);
        assert_eq!(td.owner[i], 1);
        assert_eq!(td.owner[0], 0);
        assert!(td.normal[i].z > 0.99);
    }

    #[test]
    fn shadows_fall_away_from_the_sun_and_soften() {
        let s = [ball(DVec3::new(0.0, 0.0, 10.0), 2.0)];
        let sun = Sun {
            azimuth_deg: 180.0,
            elevation_deg: 45.0,
            angular_diameter_deg: 0.5,
        };
        let map = ShadowMap::new(&s, sun.vector(), 0.1);
        // Sun in the south at 45°: the shadow of a ball 10 m up lies 10 m north.
        assert!(map.lit(DVec3::new(0.0, 10.0, 0.0), sun.tan_half(), 0.2, (0.0, 1.0)) < 0.01);
        assert_eq!(
            map.lit(DVec3::new(0.0, -10.0, 0.0), sun.tan_half(), 0.2, (0.0, 1.0)),
            1.0
        );
        assert_eq!(
            map.lit(DVec3::new(5.0, 10.0, 0.0), sun.tan_half(), 0.2, (0.0, 1.0)),
            1.0
        );
        // At the shadow's edge a wide sun gives a partial shadow, a narrow one a hard edge.
        let edge = DVec3::new(2.0, 10.0, 0.0);
        let wide = Sun {
            angular_diameter_deg: 10.0,
            ..sun
        };
        let soft = map.lit(edge, wide.tan_half(), 0.2, 0.3f64.sin_cos());
        assert!(soft > 0.1 && soft < 0.9, "{soft}");
        // The top of the ball is lit.
        assert_eq!(
            map.lit(DVec3::new(0.0, 0.0, 12.0), sun.tan_half(), 0.2, (0.0, 1.0)),
            1.0
        );
    }

    #[test]
    fn vogel_tables_match_libm() {
        for (k, o) in VOGEL_12.iter().enumerate() {
            let r = ((k as f64 + 0.5) / 12.0).sqrt();
            let a = k as f64 * 2.399_963_229_728_653;
            assert!((o[0] - r * a.cos()).abs() < 1e-9 && (o[1] - r * a.sin()).abs() < 1e-9);
        }
    }

    #[test]
    fn sun_vector_points_at_the_sun() {
        let v = Sun {
            azimuth_deg: 90.0,
            elevation_deg: 60.0,
            angular_diameter_deg: 1.0,
        }
        .vector();
        assert!(v.x > 0.49 && v.y.abs() < 1e-12 && (v.z - 0.866).abs() < 1e-3);
    }
}
