//! Local conditioning: per query, where it lies relative to the measured crown (height-aligned
//! features) and where it falls in the orthophoto (bilinear taps into a feature map). Computed
//! outside the network's graph from the tree's height patch, its DSM cube and the crop's
//! footprint, the same way for training samples and served trees.

use crate::{HeightPatch, UnitCube};

/// Height-aligned features per query: the crown surface's height at the query's (x, y) in
/// the unit cube, the query's depth below it, the crown mask there and the signed distance to
/// the crown outline (cube units, positive inside).
pub const HEIGHT_FEATURES: usize = 4;

/// The crown surface's shape around a query (a network's `height_context`): for rings of
/// [`CONTEXT_RINGS_M`] the mean of the surface at the four points north, east, south and
/// west minus the surface under the query, and half their range (max − min), both over the
/// ring's radius (slopes, metres per metre: O(1) whatever the tree's size, as the zero
/// weights a grown network starts from need), and the horizontal distance to the apex in
/// cube units; all unchanged by the eight turns of the square.
pub const CONTEXT_FEATURES: usize = 2 * CONTEXT_RINGS_M.len() + 1;

/// Radii of the context rings, ground metres: a 1 m height model's neighbours and the
/// scale of branch layers and whorls.
pub const CONTEXT_RINGS_M: [f32; 3] = [1.0, 2.0, 4.0];

/// The context's slopes are clamped to ±this (76°).
const SLOPE_MAX: f32 = 4.0;

/// Height features per query: [`HEIGHT_FEATURES`], plus [`CONTEXT_FEATURES`] with context.
pub fn height_dims(context: bool) -> usize {
    HEIGHT_FEATURES + usize::from(context) * CONTEXT_FEATURES
}

/// Bilinear taps per query into a feature map.
pub const TAPS: usize = 4;

/// Where an orthophoto crop lies in the tree's frame: its north-west corner and side, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageFrame {
    pub west: f32,
    pub north: f32,
    pub side_m: f32,
}

impl ImageFrame {
    /// A square crop centred on the origin with half side `half_extent_m` (a [`crate::TreeInput`]'s).
    pub fn centred(half_extent_m: f32) -> Self {
        Self {
            west: -half_extent_m,
            north: half_extent_m,
            side_m: 2.0 * half_extent_m,
        }
    }
}

/// One tree's geometry for the local features: the crown's surface, mask and signed distance
/// to the outline on the height patch's grid, the DSM cube the queries live in, and the crop.
#[derive(Debug, Clone)]
pub struct LocalGeometry {
    cell_m: f32,
    width: usize,
    height: usize,
    origin: [f32; 2],
    /// Canopy height over crown cells, 0 elsewhere (metres).
    surface: Vec<f32>,
    mask: Vec<f32>,
    /// Signed distance from each cell centre to the crown outline, metres (+ inside).
    sdf: Vec<f32>,
    /// Local (x, y) of the apex: the centroid of the highest crown cells.
    apex: [f32; 2],
    cube: UnitCube,
    image: ImageFrame,
}

impl LocalGeometry {
    pub fn new(patch: &HeightPatch, cube: UnitCube, image: ImageFrame) -> Self {
        let n = patch.width * patch.height;
        let surface = (0..n)
            .map(|i| {
                if patch.crown[i] {
                    patch.heights[i]
                } else {
                    0.0
                }
            })
            .collect();
        let mask = patch
            .crown
            .iter()
            .map(|&c| f32::from(u8::from(c)))
            .collect();
        Self {
            cell_m: patch.cell_m,
            width: patch.width,
            height: patch.height,
            origin: patch.origin,
            surface,
            mask,
            sdf: signed_distance(patch),
            apex: apex(patch),
            cube,
            image,
        }
    }

    /// The DSM cube queries are expressed in.
    pub fn cube(&self) -> &UnitCube {
        &self.cube
    }

    /// `grid` at local (x, y), bilinear between cell centres, clamped at the patch edge (as
    /// [`HeightPatch::sample`]).
    fn bilinear(&self, grid: &[f32], x: f32, y: f32) -> f32 {
        let fc = ((x - self.origin[0]) / self.cell_m - 0.5).clamp(0.0, (self.width - 1) as f32);
        let fr = ((self.origin[1] - y) / self.cell_m - 0.5).clamp(0.0, (self.height - 1) as f32);
        let (c0, r0) = (fc.floor() as usize, fr.floor() as usize);
        let (c1, r1) = ((c0 + 1).min(self.width - 1), (r0 + 1).min(self.height - 1));
        let (tx, ty) = (fc - c0 as f32, fr - r0 as f32);
        let g = |c: usize, r: usize| grid[r * self.width + c];
        let top = g(c0, r0) * (1.0 - tx) + g(c1, r0) * tx;
        let bottom = g(c0, r1) * (1.0 - tx) + g(c1, r1) * tx;
        top * (1.0 - ty) + bottom * ty
    }

    /// The query's local (x, y) in metres.
    fn ground(&self, q: [f32; 3]) -> [f32; 2] {
        let m = self.cube.invert(q.map(f64::from));
        [m[0] as f32, m[1] as f32]
    }

    /// The query's column: its local (x, y) in metres and the crown surface's height there,
    /// which every feature of the query starts from.
    fn column(&self, q: [f32; 3]) -> Column {
        let [x, y] = self.ground(q);
        Column {
            x,
            y,
            surface: self.bilinear(&self.surface, x, y),
        }
    }

    /// The [`HEIGHT_FEATURES`] of a query in the unit cube.
    pub fn height_features(&self, q: [f32; 3]) -> [f32; HEIGHT_FEATURES] {
        self.height_features_in(q, &self.column(q))
    }

    fn height_features_in(&self, q: [f32; 3], c: &Column) -> [f32; HEIGHT_FEATURES] {
        let (x, y) = (c.x, c.y);
        let s = c.surface as f64;
        let scale = self.cube.scale;
        let s_unit = ((s - self.cube.centre[2]) / scale + 0.5) as f32;
        let sdf = (self.bilinear(&self.sdf, x, y) as f64 / scale) as f32;
        [
            s_unit,
            s_unit - q[2],
            self.bilinear(&self.mask, x, y),
            sdf.clamp(-1.0, 1.0),
        ]
    }

    /// The [`CONTEXT_FEATURES`] of a query in the unit cube.
    pub fn context_features(&self, q: [f32; 3]) -> [f32; CONTEXT_FEATURES] {
        self.context_features_in(&self.column(q))
    }

    fn context_features_in(&self, c: &Column) -> [f32; CONTEXT_FEATURES] {
        let (x, y, centre) = (c.x, c.y, c.surface);
        let mut f = [0.0; CONTEXT_FEATURES];
        for (k, &r) in CONTEXT_RINGS_M.iter().enumerate() {
            let ring = [[r, 0.0], [0.0, r], [-r, 0.0], [0.0, -r]]
                .map(|[dx, dy]| self.bilinear(&self.surface, x + dx, y + dy));
            let (lo, hi) = ring
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                    (lo.min(v), hi.max(v))
                });
            // Clamped: the surface drops to 0 at the outline, tens of metres in one ring.
            f[2 * k] = ((ring.iter().sum::<f32>() / 4.0 - centre) / r).clamp(-SLOPE_MAX, SLOPE_MAX);
            f[2 * k + 1] = (0.5 * (hi - lo) / r).min(SLOPE_MAX);
        }
        let apex_m = (x - self.apex[0]).hypot(y - self.apex[1]);
        f[CONTEXT_FEATURES - 1] = (f64::from(apex_m) / self.cube.scale) as f32;
        f
    }

    /// Bilinear taps of a query's ground position into a `side` × `side` map over the crop
    /// (pixel centres at (i + 0.5) / side, clamped at the edge): flat indices and weights.
    pub fn taps(&self, q: [f32; 3], side: usize) -> ([i64; TAPS], [f32; TAPS]) {
        let [x, y] = self.ground(q);
        self.taps_at(x, y, side)
    }

    fn taps_at(&self, x: f32, y: f32, side: usize) -> ([i64; TAPS], [f32; TAPS]) {
        let f = self.image;
        let s = side as f32;
        let max = (side - 1) as f32;
        let u = ((x - f.west) / f.side_m * s - 0.5).clamp(0.0, max);
        let v = ((f.north - y) / f.side_m * s - 0.5).clamp(0.0, max);
        let (c0, r0) = (u.floor() as usize, v.floor() as usize);
        let (c1, r1) = ((c0 + 1).min(side - 1), (r0 + 1).min(side - 1));
        let (tx, ty) = (u - c0 as f32, v - r0 as f32);
        let idx = |c: usize, r: usize| (r * side + c) as i64;
        (
            [idx(c0, r0), idx(c1, r0), idx(c0, r1), idx(c1, r1)],
            [
                (1.0 - tx) * (1.0 - ty),
                tx * (1.0 - ty),
                (1.0 - tx) * ty,
                tx * ty,
            ],
        )
    }
}

/// A query's ground position (local metres) and the crown surface's height over it.
struct Column {
    x: f32,
    y: f32,
    surface: f32,
}

/// The local inputs of a batch of trees × queries, flat in the network's tensor order.
#[derive(Debug, Clone, Default)]
pub struct LocalBatch {
    /// `[B, N, height_dims(context)]`.
    pub heights: Vec<f32>,
    /// `[B, N · TAPS]` flat indices into the `side²` feature map.
    pub taps: Vec<i64>,
    /// `[B, N, TAPS]` bilinear weights.
    pub weights: Vec<f32>,
}

impl LocalBatch {
    /// Appends one tree's queries; `side` is the feature map's side (0: no pixel taps);
    /// `context` adds the [`CONTEXT_FEATURES`] after each query's height features.
    pub fn push(&mut self, g: &LocalGeometry, queries: &[[f32; 3]], side: usize, context: bool) {
        for &q in queries {
            // One column per query: its ground position and surface, shared by every feature.
            let c = g.column(q);
            self.heights.extend(g.height_features_in(q, &c));
            if context {
                self.heights.extend(g.context_features_in(&c));
            }
            if side > 0 {
                let (i, w) = g.taps_at(c.x, c.y, side);
                self.taps.extend(i);
                self.weights.extend(w);
            }
        }
    }
}

/// The centroid of the crown cells within a millimetre of the highest (the patch's centre
/// without crown cells): the same point however the patch is turned.
fn apex(p: &HeightPatch) -> [f32; 2] {
    let top = (0..p.heights.len())
        .filter(|&i| p.crown[i])
        .map(|i| p.heights[i])
        .fold(f32::NEG_INFINITY, f32::max);
    let (mut sum, mut n) = ([0.0f32; 2], 0.0f32);
    for i in (0..p.heights.len()).filter(|&i| p.crown[i] && p.heights[i] >= top - 1e-3) {
        let c = p.cell_centre(i % p.width, i / p.width);
        sum = [sum[0] + c[0], sum[1] + c[1]];
        n += 1.0;
    }
    if n > 0.0 {
        sum.map(|v| v / n)
    } else {
        let half = [p.width, p.height].map(|k| 0.5 * k as f32 * p.cell_m);
        [p.origin[0] + half[0], p.origin[1] - half[1]]
    }
}

/// Signed distance from each cell centre of the patch to the crown's outline, metres:
/// half a cell plus the distance to the nearest centre of the other kind (inside cells
/// positive, outside negative); ± the patch's diagonal when there is no other kind.
fn signed_distance(p: &HeightPatch) -> Vec<f32> {
    let (w, h) = (p.width, p.height);
    // Only cells with a neighbour of the other kind can be another cell's nearest of that kind.
    let boundary = |inside: bool| -> Vec<[f32; 2]> {
        (0..w * h)
            .filter(|&i| p.crown[i] == inside)
            .filter(|&i| {
                let (c, r) = ((i % w) as i64, (i / w) as i64);
                [(-1, 0), (1, 0), (0, -1), (0, 1)].iter().any(|(dc, dr)| {
                    let (cc, rr) = (c + dc, r + dr);
                    cc >= 0
                        && rr >= 0
                        && (cc as usize) < w
                        && (rr as usize) < h
                        && p.crown[rr as usize * w + cc as usize] != inside
                })
            })
            .map(|i| p.cell_centre(i % w, i / w))
            .collect()
    };
    let (edge_in, edge_out) = (boundary(true), boundary(false));
    let far = p.cell_m * ((w * w + h * h) as f32).sqrt();
    (0..w * h)
        .map(|i| {
            let inside = p.crown[i];
            let others = if inside { &edge_out } else { &edge_in };
            let [x, y] = p.cell_centre(i % w, i / w);
            let d = others
                .iter()
                .map(|o| ((o[0] - x).powi(2) + (o[1] - y).powi(2)).sqrt())
                .fold(f32::INFINITY, f32::min);
            let d = if d.is_finite() {
                d - 0.5 * p.cell_m
            } else {
                far
            };
            if inside { d } else { -d }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 5 × 5 patch of 1 m cells centred on the origin; the middle 3 × 3 are crown, 6 m
    /// in the middle and 3 m around it.
    fn patch() -> HeightPatch {
        let mut heights = vec![0.0; 25];
        let mut crown = vec![false; 25];
        for r in 1..4 {
            for c in 1..4 {
                heights[r * 5 + c] = if (r, c) == (2, 2) { 6.0 } else { 3.0 };
                crown[r * 5 + c] = true;
            }
        }
        // A neighbour's cell: tall but not this crown.
        heights[0] = 9.0;
        HeightPatch {
            cell_m: 1.0,
            width: 5,
            height: 5,
            origin: [-2.5, 2.5],
            heights,
            crown,
        }
    }

    fn cube() -> UnitCube {
        // Metres → cube: z = 0 … 10 m maps to 0 … 1.
        UnitCube {
            centre: [0.0, 0.0, 5.0],
            scale: 10.0,
        }
    }

    #[test]
    fn height_features_follow_the_crown() {
        let g = LocalGeometry::new(&patch(), cube(), ImageFrame::centred(2.5));
        // Over the apex cell's centre, 2 m up: surface 6 m = 0.6, depth 0.4, inside.
        let q = cube().apply([0.0, 0.0, 2.0]).map(|v| v as f32);
        let f = g.height_features(q);
        assert!((f[0] - 0.6).abs() < 1e-6, "{f:?}");
        assert!((f[1] - 0.4).abs() < 1e-6, "{f:?}");
        assert_eq!(f[2], 1.0);
        // The apex cell's centre is 1.5 cells from the outline.
        assert!((f[3] - 0.15).abs() < 1e-6, "{f:?}");
        // Over the neighbour's cell (not crown): no surface, outside, negative distance.
        let q = cube().apply([-2.0, 2.0, 1.0]).map(|v| v as f32);
        let f = g.height_features(q);
        assert!((f[0] - 0.0).abs() < 1e-6, "{f:?}");
        assert!(f[1] < 0.0 && f[2].abs() < 1e-6 && f[3] < 0.0, "{f:?}");
        // Half way between a crown edge centre and the cell outside it: on the outline.
        let q = cube().apply([1.5, 0.0, 1.0]).map(|v| v as f32);
        let f = g.height_features(q);
        assert!(f[3].abs() < 1e-6 && (f[2] - 0.5).abs() < 1e-6, "{f:?}");
    }

    #[test]
    fn context_features_see_the_apex_and_the_slope_around_it() {
        let g = LocalGeometry::new(&patch(), cube(), ImageFrame::centred(2.5));
        // Over the apex: every 1 m neighbour is 3 m lower (a slope of −3), all alike.
        let f = g.context_features(cube().apply([0.0, 0.0, 2.0]).map(|v| v as f32));
        assert!((f[0] + 3.0).abs() < 1e-5 && f[1].abs() < 1e-6, "{f:?}");
        assert!(f[CONTEXT_FEATURES - 1].abs() < 1e-6, "{f:?}");
        // 1 m east of the apex: west is the apex (6 m), east is outside (0 m), half the
        // range over 1 m is 3; the apex lies 1 m = 0.1 of the cube away.
        let f = g.context_features(cube().apply([1.0, 0.0, 2.0]).map(|v| v as f32));
        assert!((f[1] - 3.0).abs() < 1e-5, "{f:?}");
        assert!((f[CONTEXT_FEATURES - 1] - 0.1).abs() < 1e-6, "{f:?}");
        // The depth under the surface does not enter: the same at another height.
        let g2 = g.context_features(cube().apply([1.0, 0.0, 7.0]).map(|v| v as f32));
        assert_eq!(f, g2);
        // Ten times taller: the 60 m drop to the outline in one ring clamps at the bound.
        let mut tall = patch();
        tall.heights.iter_mut().for_each(|h| *h *= 10.0);
        let g = LocalGeometry::new(&tall, cube(), ImageFrame::centred(2.5));
        let f = g.context_features(cube().apply([1.0, 0.0, 2.0]).map(|v| v as f32));
        assert_eq!(f[1], SLOPE_MAX, "{f:?}");
        assert!(f.iter().all(|v| v.abs() <= SLOPE_MAX), "{f:?}");
    }

    #[test]
    fn taps_are_bilinear_and_stay_on_the_map() {
        let g = LocalGeometry::new(&patch(), cube(), ImageFrame::centred(2.5));
        // A 5 × 5 map over the 5 m crop: the origin is the centre of pixel (2, 2).
        let q = cube().apply([0.0, 0.0, 1.0]).map(|v| v as f32);
        let (i, w) = g.taps(q, 5);
        assert_eq!(i[0], 12);
        assert!((w[0] - 1.0).abs() < 1e-6 && w[1..].iter().all(|v| v.abs() < 1e-6));
        // Half a pixel east: two taps, half each.
        let q = cube().apply([0.5, 0.0, 1.0]).map(|v| v as f32);
        let (i, w) = g.taps(q, 5);
        assert_eq!(&i[..2], &[12, 13]);
        assert!(
            (w[0] - 0.5).abs() < 1e-6 && (w[1] - 0.5).abs() < 1e-6,
            "{w:?}"
        );
        // Far outside: clamped to the north-west corner pixel, all the weight on it.
        let q = cube().apply([-50.0, 50.0, 1.0]).map(|v| v as f32);
        let (i, w) = g.taps(q, 5);
        assert_eq!(i[0], 0);
        assert!((w[0] - 1.0).abs() < 1e-6 && (w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        let mut b = LocalBatch::default();
        b.push(&g, &[q, q], 5, false);
        assert_eq!((b.heights.len(), b.taps.len(), b.weights.len()), (8, 8, 8));
        let mut b = LocalBatch::default();
        b.push(&g, &[q, q], 0, true);
        assert_eq!((b.heights.len(), b.taps.len()), (2 * height_dims(true), 0));
    }

    #[test]
    fn signed_distance_without_an_outline_is_the_patch_size() {
        let mut p = patch();
        p.crown = vec![true; 25];
        let sdf = signed_distance(&p);
        assert!(sdf.iter().all(|&d| d > 5.0));
        p.crown = vec![false; 25];
        assert!(signed_distance(&p).iter().all(|&d| d < -5.0));
    }
}
