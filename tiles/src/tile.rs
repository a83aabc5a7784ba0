//! Web-mercator XYZ tiles (the OSM/Google scheme: y grows southwards) and their bounds.

use serde::Serialize;

use crate::TilesError;

/// Half the circumference of the web-mercator sphere: π · 6 378 137 m.
pub const HALF_WORLD_M: f64 = std::f64::consts::PI * 6_378_137.0;
/// Deepest zoom level accepted.
pub const MAX_ZOOM: u8 = 30;

/// An axis-aligned rectangle (west, south, east, north) in some CRS.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Bounds {
    pub min_x: f64,
    pub min_y: f64,
    pub max_x: f64,
    pub max_y: f64,
}

impl Bounds {
    pub fn new(min_x: f64, min_y: f64, max_x: f64, max_y: f64) -> Self {
        Self {
            min_x,
            min_y,
            max_x,
            max_y,
        }
    }

    pub fn width(&self) -> f64 {
        self.max_x - self.min_x
    }

    pub fn height(&self) -> f64 {
        self.max_y - self.min_y
    }

    /// `true` when the two rectangles share more than an edge.
    pub fn intersects(&self, o: &Bounds) -> bool {
        self.min_x < o.max_x && o.min_x < self.max_x && self.min_y < o.max_y && o.min_y < self.max_y
    }

    /// `true` when the two rectangles overlap or only share an edge or a corner.
    pub fn touches(&self, o: &Bounds) -> bool {
        self.min_x <= o.max_x
            && o.min_x <= self.max_x
            && self.min_y <= o.max_y
            && o.min_y <= self.max_y
    }

    /// The smallest rectangle holding both.
    pub fn union(&self, o: &Bounds) -> Bounds {
        Bounds::new(
            self.min_x.min(o.min_x),
            self.min_y.min(o.min_y),
            self.max_x.max(o.max_x),
            self.max_y.max(o.max_y),
        )
    }

    /// The common part, if any.
    pub fn intersection(&self, o: &Bounds) -> Option<Bounds> {
        self.intersects(o).then(|| {
            Bounds::new(
                self.min_x.max(o.min_x),
                self.min_y.max(o.min_y),
                self.max_x.min(o.max_x),
                self.max_y.min(o.max_y),
            )
        })
    }

    /// Grown by `m` on every side.
    pub fn expand(&self, m: f64) -> Bounds {
        Bounds::new(
            self.min_x - m,
            self.min_y - m,
            self.max_x + m,
            self.max_y + m,
        )
    }

    pub fn contains(&self, x: f64, y: f64) -> bool {
        x >= self.min_x && x <= self.max_x && y >= self.min_y && y <= self.max_y
    }

    pub fn centre(&self) -> [f64; 2] {
        [
            (self.min_x + self.max_x) * 0.5,
            (self.min_y + self.max_y) * 0.5,
        ]
    }
}

/// One XYZ tile.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct TileId {
    pub z: u8,
    pub x: u32,
    pub y: u32,
}

impl std::fmt::Display for TileId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}/{}", self.z, self.x, self.y)
    }
}

impl TileId {
    /// A validated tile: `z ≤ 30` and `x, y < 2^z`.
    pub fn new(z: u64, x: u64, y: u64) -> Result<TileId, TilesError> {
        let bad = |reason: String| TilesError::InvalidTile { z, x, y, reason };
        if z > MAX_ZOOM as u64 {
            return Err(bad(format!("zoom must be at most {MAX_ZOOM}")));
        }
        let n = 1u64 << z;
        if x >= n || y >= n {
            return Err(bad(format!("x and y must be below 2^{z} = {n}")));
        }
        Ok(TileId {
            z: z as u8,
            x: x as u32,
            y: y as u32,
        })
    }

    /// Edge length of a tile at zoom `z`, metres of web mercator.
    pub fn size_m(z: u8) -> f64 {
        2.0 * HALF_WORLD_M / (1u64 << z) as f64
    }

    /// Bounds in EPSG:3857.
    pub fn mercator_bounds(&self) -> Bounds {
        let s = Self::size_m(self.z);
        let west = -HALF_WORLD_M + self.x as f64 * s;
        let north = HALF_WORLD_M - self.y as f64 * s;
        Bounds::new(west, north - s, west + s, north)
    }

    /// Bounds in WGS84 longitude/latitude degrees (spherical mercator inverse).
    pub fn lonlat_bounds(&self) -> Bounds {
        let b = self.mercator_bounds();
        let (w, s) = mercator_to_lonlat(b.min_x, b.min_y);
        let (e, n) = mercator_to_lonlat(b.max_x, b.max_y);
        Bounds::new(w, s, e, n)
    }

    /// The tile at zoom `z` that owns the web-mercator point: west and north edges belong
    /// to a tile, east and south edges to its neighbours, so every point has exactly one.
    pub fn containing(z: u8, mx: f64, my: f64) -> Option<TileId> {
        if !(mx.is_finite() && my.is_finite()) || z > MAX_ZOOM {
            return None;
        }
        let s = Self::size_m(z);
        let fx = ((mx + HALF_WORLD_M) / s).floor();
        let fy = ((HALF_WORLD_M - my) / s).floor();
        let n = (1u64 << z) as f64;
        (fx >= 0.0 && fy >= 0.0 && fx < n && fy < n).then_some(TileId {
            z,
            x: fx as u32,
            y: fy as u32,
        })
    }

    /// The tiles at zoom `z` that overlap the web-mercator box with positive area (a box
    /// of zero width or height: the tiles that own its points), as
    /// `[x_min, x_max, y_min, y_max]`, clamped to the world. `None` for a non-finite box or
    /// `z` past [`MAX_ZOOM`].
    pub fn covering(z: u8, b: &Bounds) -> Option<[u32; 4]> {
        if !coverable(z, b) {
            return None;
        }
        let s = Self::size_m(z);
        let last = ((1u64 << z) - 1) as f64;
        let index = |v: f64| v.clamp(0.0, last) as u32;
        let x0 = ((b.min_x + HALF_WORLD_M) / s).floor();
        let x1 = (((b.max_x + HALF_WORLD_M) / s).ceil() - 1.0).max(x0);
        let y0 = ((HALF_WORLD_M - b.max_y) / s).floor();
        let y1 = (((HALF_WORLD_M - b.min_y) / s).ceil() - 1.0).max(y0);
        Some([index(x0), index(x1), index(y0), index(y1)])
    }

    /// `true` when this tile owns the web-mercator point.
    pub fn owns(&self, mx: f64, my: f64) -> bool {
        Self::containing(self.z, mx, my) == Some(*self)
    }
}

/// A box [`TileId::covering`] and [`TileId::covering_deg`] answer for: finite, not
/// inverted, at a zoom that exists.
fn coverable(z: u8, b: &Bounds) -> bool {
    let finite = [b.min_x, b.min_y, b.max_x, b.max_y]
        .iter()
        .all(|v| v.is_finite());
    finite && z <= MAX_ZOOM && b.min_x <= b.max_x && b.min_y <= b.max_y
}

/// How a tile's (z, x, y) divide the earth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Tiling {
    /// XYZ web mercator (`y` from the north): the tile routes, seeding, the explicit
    /// tileset.
    #[default]
    Mercator,
    /// The quadtree of 3D Tiles implicit tiling over one geographic root (longitude −180 to
    /// 180°, latitude −90 to 90°; `y` from the south): the implicit tileset's tiles, exactly
    /// the regions a client subdivides (their trees come from the XYZ leaves).
    Geographic,
}

impl TileId {
    /// Bounds in WGS84 longitude/latitude degrees in `tiling`.
    pub fn bounds_deg(&self, tiling: Tiling) -> Bounds {
        match tiling {
            Tiling::Mercator => self.lonlat_bounds(),
            Tiling::Geographic => {
                let n = (1u64 << self.z) as f64;
                let (w, s) = (360.0 / n, 180.0 / n);
                Bounds::new(
                    -180.0 + self.x as f64 * w,
                    -90.0 + self.y as f64 * s,
                    -180.0 + (self.x + 1) as f64 * w,
                    -90.0 + (self.y + 1) as f64 * s,
                )
            }
        }
    }

    /// The tiles of the geographic quadtree at zoom `z` that overlap the WGS84 box (degrees)
    /// with positive area, as `[x_min, x_max, y_min, y_max]` (`y` from the south), clamped
    /// to the globe: [`TileId::covering`]'s rule in the implicit tileset's numbering.
    pub fn covering_deg(z: u8, b: &Bounds) -> Option<[u32; 4]> {
        if !coverable(z, b) {
            return None;
        }
        let n = (1u64 << z) as f64;
        let (w, h) = (360.0 / n, 180.0 / n);
        let index = |v: f64| v.clamp(0.0, n - 1.0) as u32;
        let x0 = ((b.min_x + 180.0) / w).floor();
        let x1 = (((b.max_x + 180.0) / w).ceil() - 1.0).max(x0);
        let y0 = ((b.min_y + 90.0) / h).floor();
        let y1 = (((b.max_y + 90.0) / h).ceil() - 1.0).max(y0);
        Some([index(x0), index(x1), index(y0), index(y1)])
    }

    /// `true` when this geographic tile owns the point (degrees): west and south edges
    /// belong to it, so every point has exactly one tile.
    pub fn owns_deg(&self, lon: f64, lat: f64) -> bool {
        let b = self.bounds_deg(Tiling::Geographic);
        let east_end = self.x + 1 == 1 << self.z;
        let north_end = self.y + 1 == 1 << self.z;
        lon >= b.min_x
            && (lon < b.max_x || east_end && lon <= b.max_x)
            && lat >= b.min_y
            && (lat < b.max_y || north_end && lat <= b.max_y)
    }
}

/// WGS84 degrees to spherical web-mercator metres; latitudes past the mercator square
/// (±85.0511°) land on its edge.
pub fn lonlat_to_mercator(lon: f64, lat: f64) -> (f64, f64) {
    let max_lat = mercator_to_lonlat(0.0, HALF_WORLD_M).1;
    let lat = lat.clamp(-max_lat, max_lat).to_radians();
    let mx = lon / 180.0 * HALF_WORLD_M;
    let my = 6_378_137.0 * (std::f64::consts::FRAC_PI_4 + lat / 2.0).tan().ln();
    (mx, my)
}

/// Spherical web-mercator metres to WGS84 degrees.
pub fn mercator_to_lonlat(mx: f64, my: f64) -> (f64, f64) {
    let lon = mx / HALF_WORLD_M * 180.0;
    let lat = (2.0 * (my / 6_378_137.0).exp().atan() - std::f64::consts::FRAC_PI_2).to_degrees();
    (lon, lat)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn geographic_tiles_halve_in_degrees_and_own_each_point_once() {
        let root = TileId { z: 0, x: 0, y: 0 };
        assert_eq!(
            root.bounds_deg(Tiling::Geographic),
            Bounds::new(-180.0, -90.0, 180.0, 90.0)
        );
        let t = TileId { z: 2, x: 2, y: 3 };
        assert_eq!(
            t.bounds_deg(Tiling::Geographic),
            Bounds::new(0.0, 45.0, 90.0, 90.0)
        );
        // Shared edges: the east and north neighbours own them.
        let (a, b) = (TileId { z: 1, x: 0, y: 0 }, TileId { z: 1, x: 1, y: 0 });
        assert!(!a.owns_deg(0.0, -10.0) && b.owns_deg(0.0, -10.0));
        assert!(b.owns_deg(180.0, -10.0) && TileId { z: 1, x: 1, y: 1 }.owns_deg(20.0, 90.0));
        let all: Vec<TileId> = (0..4)
            .flat_map(|x| (0..4).map(move |y| TileId { z: 2, x, y }))
            .collect();
        for (lon, lat) in [(16.57, 48.57), (0.0, 0.0), (-180.0, -90.0), (179.9, 45.0)] {
            assert_eq!(
                all.iter().filter(|t| t.owns_deg(lon, lat)).count(),
                1,
                "{lon},{lat}"
            );
        }
    }

    #[test]
    fn covering_selects_the_overlapped_tiles() {
        let t = TileId::new(18, 143137, 90501).unwrap();
        let b = t.mercator_bounds();
        // A tile's own box: that tile alone (its east and south edges are its neighbours').
        assert_eq!(
            TileId::covering(18, &b),
            Some([143137, 143137, 90501, 90501])
        );
        // A little more: the neighbours it reaches into.
        let wider = Bounds::new(b.min_x - 1.0, b.min_y, b.max_x + 1.0, b.max_y + 1.0);
        assert_eq!(
            TileId::covering(18, &wider),
            Some([143136, 143138, 90500, 90501])
        );
        // One zoom up: the parent.
        assert_eq!(TileId::covering(17, &b), Some([71568, 71568, 45250, 45250]));
        // A point: its owner.
        let c = b.centre();
        let p = Bounds::new(c[0], c[1], c[0], c[1]);
        assert_eq!(
            TileId::covering(18, &p),
            Some([143137, 143137, 90501, 90501])
        );
        // The world at z2, clamped.
        let world = Bounds::new(-1e9, -1e9, 1e9, 1e9);
        assert_eq!(TileId::covering(2, &world), Some([0, 3, 0, 3]));
        assert_eq!(TileId::covering(31, &b), None);
        assert_eq!(
            TileId::covering(18, &Bounds::new(f64::NAN, 0.0, 1.0, 1.0)),
            None
        );
    }

    #[test]
    fn covering_deg_selects_the_overlapped_geographic_tiles() {
        // z1: four tiles of 180° × 90°, y from the south.
        let quarter = |w, s, e, n| TileId::covering_deg(1, &Bounds::new(w, s, e, n));
        assert_eq!(quarter(-10.0, -10.0, 10.0, 10.0), Some([0, 1, 0, 1]));
        assert_eq!(quarter(10.0, 10.0, 20.0, 20.0), Some([1, 1, 1, 1]));
        assert_eq!(quarter(-170.0, -80.0, -160.0, -70.0), Some([0, 0, 0, 0]));
        // Touching a tile's edge is not overlapping it.
        assert_eq!(quarter(0.0, 0.0, 180.0, 90.0), Some([1, 1, 1, 1]));
        // Each tile's own box selects that tile; the globe at z2, clamped.
        let t = TileId::new(17, 71568, 100902).unwrap();
        let b = t.bounds_deg(Tiling::Geographic);
        assert_eq!(
            TileId::covering_deg(17, &b),
            Some([71568, 71568, 100902, 100902])
        );
        let globe = Bounds::new(-400.0, -100.0, 400.0, 100.0);
        assert_eq!(TileId::covering_deg(2, &globe), Some([0, 3, 0, 3]));
        assert_eq!(TileId::covering_deg(31, &b), None);
        assert_eq!(
            TileId::covering_deg(3, &Bounds::new(1.0, 0.0, 0.0, 1.0)),
            None
        );
    }

    #[test]
    fn lonlat_to_mercator_inverts_mercator_to_lonlat() {
        for (lon, lat) in [(16.57, 48.57), (-120.0, -33.3), (0.0, 0.0), (179.9, 85.0)] {
            let (mx, my) = lonlat_to_mercator(lon, lat);
            let (lon2, lat2) = mercator_to_lonlat(mx, my);
            assert!(
                (lon - lon2).abs() < 1e-9 && (lat - lat2).abs() < 1e-9,
                "{lon} {lat}"
            );
        }
        let (_, top) = lonlat_to_mercator(0.0, 90.0);
        assert!((top - HALF_WORLD_M).abs() < 1e-3);
    }

    #[test]
    fn zoom_zero_is_the_world() {
        let b = TileId::new(0, 0, 0).unwrap().mercator_bounds();
        assert_eq!(
            b,
            Bounds::new(-HALF_WORLD_M, -HALF_WORLD_M, HALF_WORLD_M, HALF_WORLD_M)
        );
        let ll = TileId::new(0, 0, 0).unwrap().lonlat_bounds();
        assert!((ll.max_y - 85.051_128_779_806_59).abs() < 1e-9);
        assert!((ll.min_x + 180.0).abs() < 1e-12);
    }

    #[test]
    fn known_tile_bounds() {
        // z18 tile over Mistelbach, Lower Austria; reference values from the XYZ formulas
        // evaluated with gdaltransform (EPSG:3857 -> EPSG:4326).
        // gdaltransform -s_srs EPSG:3857 -t_srs EPSG:4326 of its north-west corner gives
        // 16.5687561035156 48.5702465727671.
        let t = TileId::new(18, 143_137, 90_501).unwrap();
        let b = t.mercator_bounds();
        assert!((b.min_x - 1_844_425.492_521).abs() < 1e-3, "{}", b.min_x);
        assert!((b.max_y - 6_202_253.349_116).abs() < 1e-3, "{}", b.max_y);
        assert!((b.width() - 152.874_057).abs() < 1e-5);
        let ll = t.lonlat_bounds();
        assert!(
            (ll.min_x - 16.568_756_103_515_6).abs() < 1e-9,
            "{}",
            ll.min_x
        );
        assert!(
            (ll.max_y - 48.570_246_572_767_1).abs() < 1e-9,
            "{}",
            ll.max_y
        );
    }

    #[test]
    fn every_point_has_exactly_one_owner() {
        let t = TileId::new(18, 143_137, 90_501).unwrap();
        let b = t.mercator_bounds();
        assert!(t.owns(b.min_x, b.max_y)); // north-west corner
        assert!(!t.owns(b.max_x, b.max_y)); // east edge: the neighbour's
        assert!(!t.owns(b.min_x, b.min_y)); // south edge: the neighbour's
        assert_eq!(TileId::containing(18, b.max_x, b.max_y).unwrap().x, t.x + 1);
        assert_eq!(TileId::containing(18, b.min_x, b.min_y).unwrap().y, t.y + 1);
        let c = b.centre();
        assert!(t.owns(c[0], c[1]));
    }

    #[test]
    fn invalid_tiles_are_refused() {
        assert!(TileId::new(31, 0, 0).is_err());
        assert!(TileId::new(3, 8, 0).is_err());
        assert!(TileId::new(3, 0, 8).is_err());
        assert!(TileId::new(3, 7, 7).is_ok());
        assert_eq!(TileId::containing(2, f64::NAN, 0.0), None);
        assert_eq!(TileId::containing(2, 2.0 * HALF_WORLD_M, 0.0), None);
    }
}
