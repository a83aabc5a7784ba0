//! The 3D Tiles 1.1 `tileset.json` of a dataset: an explicit quadtree of XYZ tiles.
//!
//! - Leaves are the dataset's tiles at the content zoom ([`Dataset::tileset_zoom`]) that
//!   hold height data; each has content `trees/{z}/{x}/{y}.glb` (relative to the tileset,
//!   so `/tileset.json` and `/datasets/{name}/tileset.json` both resolve to their own tile
//!   routes). A tree belongs to the one tile that holds its apex.
//! - Inner nodes are the XYZ ancestors of the leaves, up to the deepest tile that holds
//!   them all (the root), with children only where some leaf lies below. Those within
//!   [`Dataset::lod_levels`] of the leaves have content too: their leaves' trees thinned
//!   ([`crate::lod`]); `refine: "REPLACE"` everywhere, so a tree is drawn at one level at a
//!   time.
//! - Bounding volumes are `region`s (radians, metres). A leaf's is its tile widened by the
//!   reach of a reconstructed tree past its apex's tile (2 × the dataset's
//!   `max_crown_radius_m`, the same margin the tile pipeline reads; [`Region::of_tile`]),
//!   with the heights of the
//!   height rasters inside that footprint (DSM maximum, minimum of DSM and DTM; 0 to the CHM
//!   maximum for CHM datasets), widened by one `max_crown_radius_m` up and down. Heights
//!   are the rasters' values taken as heights above the WGS84 ellipsoid, as in the glb
//!   content (no geoid model is applied; see [`crate::crs::to_ecef`]). An inner node's
//!   region is the union of its children's, so it contains them.
//! - `geometricError`: a node with content has its point spacing (`point_spacing_m` at the
//!   leaves, doubling per level up). A node without content stands for its subtree thinned
//!   to a 16 × 16 grid of points per tile, so its error is that grid's point spacing: the
//!   tile's ground width / 16, which halves from level to level: strictly decreasing toward
//!   the leaves.

use std::collections::{BTreeMap, BTreeSet};

use serde_json::{Value, json};

use crate::crs::{self, WEB_MERCATOR};
use crate::dataset::Heights;
use crate::lod::LodSpec;
use crate::raster::Grid;
use crate::{Bounds, Dataset, TileId, TilesError};

/// Points per tile edge that an inner node's geometric error assumes.
const INNER_GRID: f64 = 16.0;

/// A `region` bounding volume: west, south, east, north (radians), min and max height (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Region {
    pub west: f64,
    pub south: f64,
    pub east: f64,
    pub north: f64,
    pub min_h: f64,
    pub max_h: f64,
}

impl Region {
    /// The region of XYZ tile `t` widened by `reach_m` ground metres on every side (through
    /// web mercator's scale at the tile's poleward edge, the largest in it), from `min_h` to
    /// `max_h`: the box of every point within `reach_m` of the tile.
    pub fn of_tile(t: TileId, reach_m: f64, min_h: f64, max_h: f64) -> Region {
        let m = t.mercator_bounds();
        let (_, lat_s) = crate::tile::mercator_to_lonlat(0.0, m.min_y);
        let (_, lat_n) = crate::tile::mercator_to_lonlat(0.0, m.max_y);
        let poleward = lat_s.abs().max(lat_n.abs()).min(89.0).to_radians();
        let b = m.expand(reach_m / poleward.cos());
        let (w, s) = crate::tile::mercator_to_lonlat(b.min_x, b.min_y);
        let (e, n) = crate::tile::mercator_to_lonlat(b.max_x, b.max_y);
        Region::of_degrees(Bounds::new(w, s, e, n), min_h, max_h)
    }

    /// The region of `ll` (degrees) from `min_h` to `max_h`.
    pub fn of_degrees(ll: Bounds, min_h: f64, max_h: f64) -> Region {
        Region {
            west: ll.min_x.to_radians(),
            south: ll.min_y.to_radians(),
            east: ll.max_x.to_radians(),
            north: ll.max_y.to_radians(),
            min_h,
            max_h,
        }
    }

    fn union(&self, o: &Region) -> Region {
        Region {
            west: self.west.min(o.west),
            south: self.south.min(o.south),
            east: self.east.max(o.east),
            north: self.north.max(o.north),
            min_h: self.min_h.min(o.min_h),
            max_h: self.max_h.max(o.max_h),
        }
    }

    pub fn contains(&self, o: &Region) -> bool {
        self.west <= o.west
            && self.south <= o.south
            && self.east >= o.east
            && self.north >= o.north
            && self.min_h <= o.min_h
            && self.max_h >= o.max_h
    }

    fn to_json(self) -> Value {
        json!({"region": [self.west, self.south, self.east, self.north, self.min_h, self.max_h]})
    }
}

/// The geometric error of a node without content at zoom `z`, latitude `lat_deg`.
pub fn inner_error(z: u8, lat_deg: f64) -> f64 {
    TileId::size_m(z) * lat_deg.to_radians().cos() / INNER_GRID
}

/// The geometric error of a tile at zoom `z`: its content's point spacing; above the
/// content, [`inner_error`], never below twice the shallowest content's.
pub(crate) fn geometric_error(spec: &LodSpec, z: u8, lat_deg: f64) -> f64 {
    match spec.level(z) {
        Some(level) => spec.spacing(level),
        None => inner_error(z, lat_deg).max(2.0 * spec.spacing(spec.levels)),
    }
}

/// Smallest and largest finite value of some grids (`None` when all are nodata).
#[cfg(test)]
pub(crate) fn min_max<'a>(grids: impl IntoIterator<Item = &'a Grid>) -> Option<(f64, f64)> {
    let mut mm: Option<(f64, f64)> = None;
    for v in grids.into_iter().flat_map(|g| &g.data) {
        if v.is_finite() {
            let v = *v as f64;
            mm = Some(mm.map_or((v, v), |(lo, hi)| (lo.min(v), hi.max(v))));
        }
    }
    mm
}

/// The height range of the rasters over `b` (dataset CRS); `None` where they hold no data.
fn heights_in(ds: &Dataset, b: Bounds) -> Result<Option<(f64, f64)>, TilesError> {
    HeightWindow::read(ds, b)?.range(ds, b)
}

/// The height rasters over an area, read once: a leaf's here, a subtree's footprint in
/// [`crate::implicit`], whose tiles take their ranges from parts of it.
pub(crate) struct HeightWindow {
    surface: Option<Grid>,
    ground: Option<Grid>,
}

impl HeightWindow {
    /// Reads the surface (DSM or CHM) over `b`, and the DTM only where the surface holds
    /// data.
    pub(crate) fn read(ds: &Dataset, b: Bounds) -> Result<HeightWindow, TilesError> {
        let (surface, dtm) = match &ds.heights {
            Heights::SurfaceAndTerrain { dsm, dtm } => (dsm.read_heights(b)?, Some(dtm)),
            Heights::Surface { dsm } => (dsm.read_heights(b)?, None),
            Heights::Canopy { chm } => (chm.read_heights(b)?, None),
        };
        let ground = match dtm {
            Some(dtm)
                if surface
                    .as_ref()
                    .is_some_and(|g| g.data.iter().any(|v| v.is_finite())) =>
            {
                dtm.read_heights(ground_area(ds, dtm, b)?)?
            }
            _ => None,
        };
        Ok(HeightWindow { surface, ground })
    }

    /// The heights inside `b` (within the area read): the surface's maximum and the lower
    /// of the surface's and the terrain's minimum (0 to the maximum for a CHM); `None`
    /// without data.
    pub(crate) fn range(&self, ds: &Dataset, b: Bounds) -> Result<Option<(f64, f64)>, TilesError> {
        let Some((lo, hi)) = self.surface.as_ref().and_then(|g| g.min_max_in(b)) else {
            return Ok(None);
        };
        let (lo, hi) = (lo as f64, hi as f64);
        Ok(Some(match &ds.heights {
            Heights::Canopy { .. } => (0.0, hi.max(0.0)),
            Heights::Surface { .. } => (lo, hi),
            Heights::SurfaceAndTerrain { dtm, .. } => {
                let area = ground_area(ds, dtm, b)?;
                let ground_lo = self.ground.as_ref().and_then(|g| g.min_max_in(area));
                (ground_lo.map_or(lo, |g| (g.0 as f64).min(lo)), hi)
            }
        }))
    }
}

/// `b` in the DTM's CRS.
fn ground_area(
    ds: &Dataset,
    dtm: &crate::raster::RasterSource,
    b: Bounds,
) -> Result<Bounds, TilesError> {
    if dtm.foreign_crs {
        crs::transform_bounds(&ds.wkt, &dtm.wkt, b)
    } else {
        Ok(b)
    }
}

/// The leaf tiles of the dataset at zoom `z`, with their regions.
fn leaves(ds: &Dataset, z: u8) -> Result<BTreeMap<TileId, Region>, TilesError> {
    let Some([x0, x1, y0, y1]) = TileId::covering(z, &ds.bounds_mercator) else {
        return Ok(BTreeMap::new());
    };
    let reach = 2.0 * ds.config.max_crown_radius_m;
    let vertical = ds.config.max_crown_radius_m;
    let mut out = BTreeMap::new();
    for x in x0..=x1 {
        for y in y0..=y1 {
            let tile = TileId { z, x, y };
            let b = crs::transform_bounds(WEB_MERCATOR, &ds.wkt, tile.mercator_bounds())?;
            if !b.intersects(&ds.bounds) {
                continue;
            }
            let (footprint, _) = ds.expand_m(b, reach)?;
            let Some((lo, hi)) = heights_in(ds, footprint)? else {
                continue;
            };
            out.insert(
                tile,
                Region::of_tile(tile, reach, lo - vertical, hi + vertical),
            );
        }
    }
    Ok(out)
}

/// The content URI of a leaf, relative to the tileset.
pub fn content_uri(t: TileId) -> String {
    format!("trees/{}/{}/{}.glb", t.z, t.x, t.y)
}

/// The tile of a content URI written by [`content_uri`].
pub fn parse_content_uri(uri: &str) -> Option<TileId> {
    let rest = uri.strip_prefix("trees/")?.strip_suffix(".glb")?;
    let mut n = rest.split('/').map(|v| v.parse::<u64>().ok());
    let (z, x, y) = (n.next()??, n.next()??, n.next()??);
    if n.next().is_some() {
        return None;
    }
    TileId::new(z, x, y).ok()
}

/// The content tiles (leaves) of a tileset, depth first.
pub fn content_tiles(tileset: &Value) -> Vec<TileId> {
    fn walk(node: &Value, out: &mut Vec<TileId>) {
        if let Some(t) = node["content"]["uri"].as_str().and_then(parse_content_uri) {
            out.push(t);
        }
        for c in node["children"].as_array().into_iter().flatten() {
            walk(c, out);
        }
    }
    let mut out = Vec::new();
    walk(&tileset["root"], &mut out);
    out
}

fn parent(t: TileId) -> TileId {
    TileId {
        z: t.z - 1,
        x: t.x / 2,
        y: t.y / 2,
    }
}

/// Builds the tileset of a dataset. `version` becomes `asset.tilesetVersion` (e.g. the data
/// and model versions, so clients can tell when the content changed).
pub fn tileset(ds: &Dataset, version: &str) -> Result<Value, TilesError> {
    tileset_where(ds, version, |_| true)
}

/// The tileset of the leaves that `keep` keeps (an export of part of a dataset): the same
/// nodes, regions and errors as [`tileset`] over those leaves alone.
pub fn tileset_where(
    ds: &Dataset,
    version: &str,
    keep: impl Fn(TileId) -> bool,
) -> Result<Value, TilesError> {
    let cz = ds.tileset_zoom();
    let mut leaves = leaves(ds, cz)?;
    leaves.retain(|&t, _| keep(t));
    let lat = ds.bounds_lonlat.centre()[1];
    // Every node by zoom, bottom up, with its region: leaves first, then their parents.
    let mut regions: BTreeMap<TileId, Region> = leaves.clone();
    let mut level: BTreeSet<TileId> = leaves.keys().copied().collect();
    while level.len() > 1 {
        let up: BTreeSet<TileId> = level.iter().map(|&t| parent(t)).collect();
        for &t in &level {
            let r = regions[&t];
            let p = parent(t);
            let merged = regions.get(&p).map_or(r, |pr| pr.union(&r));
            regions.insert(p, merged);
        }
        level = up;
    }
    let Some(&root) = level.iter().next() else {
        return Err(TilesError::Config {
            dataset: ds.name().to_owned(),
            problem: "no tile of the dataset (in the area) holds height data".into(),
        });
    };
    let mut children: BTreeMap<TileId, Vec<TileId>> = BTreeMap::new();
    for &t in regions.keys() {
        if t.z > root.z {
            children.entry(parent(t)).or_default().push(t);
        }
    }
    let spec = LodSpec::of(ds);
    fn node(
        t: TileId,
        spec: &LodSpec,
        lat: f64,
        regions: &BTreeMap<TileId, Region>,
        children: &BTreeMap<TileId, Vec<TileId>>,
    ) -> Value {
        let mut n = json!({
            "boundingVolume": regions[&t].to_json(),
            "refine": "REPLACE",
        });
        n["geometricError"] = json!(geometric_error(spec, t.z, lat));
        if spec.level(t.z).is_some() {
            n["content"] = json!({"uri": content_uri(t)});
        }
        if t.z < spec.leaf_zoom {
            n["children"] = children[&t]
                .iter()
                .map(|&c| node(c, spec, lat, regions, children))
                .collect();
        }
        n
    }
    Ok(json!({
        "asset": {"version": "1.1", "tilesetVersion": version,
                  "generator": format!("treeon {}", env!("CARGO_PKG_VERSION"))},
        "geometricError": inner_error(root.z.saturating_sub(1), lat),
        "root": node(root, &spec, lat, &regions, &children),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inner_errors_halve_per_level() {
        for z in 1..24 {
            let (a, b) = (inner_error(z - 1, 48.5), inner_error(z, 48.5));
            assert!((a / b - 2.0).abs() < 1e-12 && b > 0.0);
        }
        // A z17 tile over Lower Austria is about 202 m wide: 12.6 m between points.
        assert!((inner_error(17, 48.57) - 12.64).abs() < 0.01);
    }

    #[test]
    fn content_uris_round_trip() {
        let t = TileId::new(18, 143_137, 90_501).unwrap();
        assert_eq!(content_uri(t), "trees/18/143137/90501.glb");
        assert_eq!(parse_content_uri(&content_uri(t)), Some(t));
        for bad in [
            "trees/18/143137.glb",
            "trees/18/1/2/3.glb",
            "trees/18/1/x.glb",
            "tiles/18/1/2.glb",
            "trees/2/9/0.glb",
        ] {
            assert_eq!(parse_content_uri(bad), None, "{bad}");
        }
    }

    #[test]
    fn regions_union_contains_both() {
        let a = Region {
            west: 0.1,
            south: 0.2,
            east: 0.3,
            north: 0.4,
            min_h: 100.0,
            max_h: 120.0,
        };
        let b = Region {
            west: 0.25,
            south: 0.1,
            east: 0.5,
            north: 0.35,
            min_h: 90.0,
            max_h: 110.0,
        };
        let u = a.union(&b);
        assert!(u.contains(&a) && u.contains(&b));
        assert!(!a.contains(&b) && !b.contains(&a));
    }

    #[test]
    fn min_max_skips_nodata() {
        let g = Grid {
            west: 0.0,
            north: 0.0,
            res_x: 1.0,
            res_y: 1.0,
            width: 3,
            height: 1,
            data: vec![f32::NAN, 5.0, -2.0],
            col0: 0,
            row0: 0,
            scale: 1.0,
        };
        assert_eq!(min_max([&g]), Some((-2.0, 5.0)));
        let empty = Grid {
            data: vec![f32::NAN; 3],
            ..g
        };
        assert_eq!(min_max([&empty]), None);
    }
}
