//! 3D Tiles 1.1 implicit tiling of a dataset: a constant `tileset.json` and subtree files
//! computed on demand, so a tileset of any size costs nothing at startup.
//!
//! - The implicit root is the whole globe as one region (longitude −180 to 180°, latitude
//!   −90 to 90°); quadtree, [`SUBTREE_LEVELS`] levels per subtree, down to the leaves at
//!   level [`Dataset::tileset_zoom`]. Its tiles are the geographic quadtree's
//!   ([`Tiling::Geographic`], `y` from the south), not the XYZ web-mercator tiles: a client
//!   derives every tile's region by halving longitude and latitude, and web-mercator tiles
//!   do not halve in latitude (CesiumJS culls the roots of subtrees by those derived
//!   regions). Their content (`content/{level}/{x}/{y}.glb`) is the trees whose apex lies
//!   in the geographic tile, cut from the XYZ leaves' level-of-detail tiles (the server's
//!   `TileRequest`); the subtrees are `subtrees/{level}/{x}/{y}.subtree`.
//! - A tree's points reach past its apex's tile, and the heights are the rasters', so every
//!   tile carries its own region and geometric error as tile metadata
//!   (`TILE_BOUNDING_REGION`, `TILE_GEOMETRIC_ERROR`), computed as the explicit tileset's
//!   are ([`crate::tileset`]).
//! - A tile is available where its footprint (widened by a tree's reach) holds height data:
//!   at the zooms with content ([`LodSpec`]) by the rasters themselves (one windowed read of
//!   the subtree root's footprint), above them by the dataset's bounds alone, with heights
//!   from the rasters' statistics when GDAL has them and a range no terrain leaves
//!   otherwise (a looser box only makes a client refine sooner).

use serde_json::{Value, json};

use std::f64::consts::{FRAC_PI_2, PI};

use crate::crs::{self, WGS84};
use crate::dataset::Heights;
use crate::lod::LodSpec;
use crate::tile::Tiling;
use crate::tileset::{HeightWindow, Region, geometric_error};
use crate::{Bounds, Dataset, TileId, TilesError};

/// Levels per subtree file: 1 + 4 tiles. Two, not more: a subtree with content reads the
/// height rasters over its root's footprint, and a deeper root's is 4× smaller (through a
/// VRT mosaic, 33–50 ms cold with three levels, within 20 ms with two;
/// docs/benchmarks.md).
pub const SUBTREE_LEVELS: u8 = 2;

/// Heights no tile leaves (the Dead Sea's shore to above Everest), metres: the boxes of
/// the tiles above the content zooms when the rasters have no statistics.
const ANY_HEIGHT: (f64, f64) = (-450.0, 9_000.0);

/// The implicit `tileset.json` of a dataset (no raster is read).
pub fn tileset(ds: &Dataset, version: &str) -> Value {
    let spec = LodSpec::of(ds);
    let lat = ds.bounds_lonlat.centre()[1];
    let (lo, hi) = coarse_heights(ds);
    let root_error = geometric_error(&spec, 0, lat);
    let region = |semantic: &str, description: &str| {
        json!({"type": "SCALAR", "componentType": "FLOAT64", "array": true, "count": 6,
               "semantic": semantic, "description": description})
    };
    json!({
        "asset": {"version": "1.1", "tilesetVersion": version,
                  "generator": format!("treeon {}", env!("CARGO_PKG_VERSION"))},
        "schema": {"id": "treeon_tiles", "classes": {"tile": {
            "description": "The box and error of a tile",
            "properties": {
                "region": region("TILE_BOUNDING_REGION", "The tile's region: its footprint widened by a tree's reach"),
                "geometricError": {"type": "SCALAR", "componentType": "FLOAT64",
                                   "semantic": "TILE_GEOMETRIC_ERROR",
                                   "description": "The point spacing of its content, metres"},
            }
        }}},
        "geometricError": 2.0 * root_error,
        "root": {
            "boundingVolume": {"region": [-PI, -FRAC_PI_2, PI, FRAC_PI_2,
                                          lo - ds.config.max_crown_radius_m, hi + ds.config.max_crown_radius_m]},
            "geometricError": root_error,
            "refine": "REPLACE",
            "content": {"uri": "content/{level}/{x}/{y}.glb"},
            "implicitTiling": {
                "subdivisionScheme": "QUADTREE",
                "subtreeLevels": SUBTREE_LEVELS,
                "availableLevels": spec.leaf_zoom + 1,
                "subtrees": {"uri": "subtrees/{level}/{x}/{y}.subtree"},
            },
        },
    })
}

/// The height range of the tiles above the content zooms: the rasters' statistics where
/// GDAL holds them (no read), else [`ANY_HEIGHT`] (0 to 150 m for a CHM).
fn coarse_heights(ds: &Dataset) -> (f64, f64) {
    *ds.coarse_heights
        .get_or_init(|| coarse_heights_uncached(ds))
}

fn coarse_heights_uncached(ds: &Dataset) -> (f64, f64) {
    let stats = |r: &crate::raster::RasterSource| r.cached_min_max();
    match &ds.heights {
        Heights::SurfaceAndTerrain { dsm, dtm } => match (stats(dsm), stats(dtm)) {
            (Some(s), Some(t)) => (s.0.min(t.0), s.1.max(t.1)),
            _ => ANY_HEIGHT,
        },
        Heights::Surface { dsm } => stats(dsm).unwrap_or(ANY_HEIGHT),
        Heights::Canopy { chm } => stats(chm).map_or((0.0, 150.0), |(_, hi)| (0.0, hi)),
    }
}

/// A tile of the subtree: its availability, region and error.
struct Node {
    region: Region,
    error: f64,
    content: bool,
}

/// What a subtree needs of the dataset: the thinning, the reach, the coarse heights and
/// the raster window (for subtrees with content).
struct Context<'a> {
    ds: &'a Dataset,
    spec: LodSpec,
    lat: f64,
    coarse: (f64, f64),
    window: Option<HeightWindow>,
    /// CRS units per ground metre at the subtree's root (it varies by parts per million
    /// over a subtree's kilometre or two).
    scale: f64,
}

impl Context<'_> {
    /// A tile's node, `None` where it is not available.
    fn node(&self, t: TileId) -> Result<Option<Node>, TilesError> {
        let ds = self.ds;
        let reach = 2.0 * ds.config.max_crown_radius_m;
        let vertical = ds.config.max_crown_radius_m;
        let error = geometric_error(&self.spec, t.z, self.lat);
        let content = self.spec.has_content(t.z);
        let degrees = t.bounds_deg(Tiling::Geographic);
        if !degrees.intersects(&ds.bounds_lonlat) {
            return Ok(None);
        }
        if let (true, Some(window)) = (content, &self.window) {
            let b = crs::transform_bounds(WGS84, &ds.wkt, degrees)?;
            if !b.intersects(&ds.bounds) {
                return Ok(None);
            }
            let footprint = b.expand(reach * self.scale);
            let Some((lo, hi)) = window.range(ds, footprint)? else {
                return Ok(None);
            };
            return Ok(Some(Node {
                region: widened(degrees, reach, lo - vertical, hi + vertical),
                error,
                content,
            }));
        }
        // Above the content (or a window too large to read): the bounds alone.
        Ok(Some(self.coarse_node(t, content)))
    }

    /// A tile available by the dataset's bounds alone, with the coarse heights.
    fn coarse_node(&self, t: TileId, content: bool) -> Node {
        let reach = 2.0 * self.ds.config.max_crown_radius_m;
        let vertical = self.ds.config.max_crown_radius_m;
        Node {
            region: widened(
                t.bounds_deg(Tiling::Geographic),
                reach,
                self.coarse.0 - vertical,
                self.coarse.1 + vertical,
            ),
            error: geometric_error(&self.spec, t.z, self.lat),
            content,
        }
    }
}

/// The region of `b` (degrees) widened by `reach_m` ground metres on every side (at its
/// poleward edge, where a degree of longitude is shortest), from `min_h` to `max_h`.
fn widened(b: Bounds, reach_m: f64, min_h: f64, max_h: f64) -> Region {
    let r = 6_378_137.0;
    let poleward = b.min_y.abs().max(b.max_y.abs()).min(89.0).to_radians();
    let dlat = (reach_m / r).to_degrees();
    let dlon = dlat / poleward.cos();
    let w = Bounds::new(
        (b.min_x - dlon).max(-180.0),
        (b.min_y - dlat).max(-90.0),
        (b.max_x + dlon).min(180.0),
        (b.max_y + dlat).min(90.0),
    );
    Region::of_degrees(w, min_h, max_h)
}

/// Interleaves the bits of x (even) and y (odd): the Morton index of a tile in its level.
fn morton(x: u32, y: u32) -> u64 {
    fn spread(v: u32) -> u64 {
        let mut v = v as u64;
        v = (v | (v << 16)) & 0x0000_ffff_0000_ffff;
        v = (v | (v << 8)) & 0x00ff_00ff_00ff_00ff;
        v = (v | (v << 4)) & 0x0f0f_0f0f_0f0f_0f0f;
        v = (v | (v << 2)) & 0x3333_3333_3333_3333;
        (v | (v << 1)) & 0x5555_5555_5555_5555
    }
    spread(x) | (spread(y) << 1)
}

/// A bitstream of `bits` bits (bit i: byte i / 8, bit i % 8).
struct Bits {
    bytes: Vec<u8>,
    count: usize,
}

impl Bits {
    fn new(bits: usize) -> Bits {
        Bits {
            bytes: vec![0; bits.div_ceil(8)],
            count: 0,
        }
    }

    fn set(&mut self, i: usize) {
        self.bytes[i / 8] |= 1 << (i % 8);
        self.count += 1;
    }
}

/// The tiles of the subtree rooted at `root` (geographic tiles: `y` from the south),
/// level by level in Morton order: `(index, tile)`.
fn subtree_tiles(root: TileId) -> Vec<(usize, TileId)> {
    let mut out = Vec::new();
    let mut offset = 0usize;
    for l in 0..SUBTREE_LEVELS {
        let n = 1u32 << l;
        for yl in 0..n {
            for xl in 0..n {
                let z = root.z + l;
                let (x, y) = ((root.x << l) + xl, (root.y << l) + yl);
                let index = offset + morton(xl, yl) as usize;
                out.push((index, TileId { z, x, y }));
            }
        }
        offset += (n * n) as usize;
    }
    out.sort_by_key(|(i, _)| *i);
    out
}

/// The subtree file (binary `.subtree`) of the subtree whose root is the geographic tile
/// `root`; `None` where the root tile is not available.
pub fn subtree(ds: &Dataset, root: TileId) -> Result<Option<Vec<u8>>, TilesError> {
    let spec = LodSpec::of(ds);
    if !root.z.is_multiple_of(SUBTREE_LEVELS) || root.z > spec.leaf_zoom {
        return Ok(None);
    }
    // A subtree with content levels reads the rasters once, over the root's footprint.
    // One without (above the levels of detail) reads nothing, and judges its child
    // subtrees by the bounds alone: reading a coarse root's footprint only for its
    // children's bits took 30–45 ms (docs/benchmarks.md); a child over nodata answers
    // with its root and no content.
    let deepest = (root.z + SUBTREE_LEVELS - 1).min(spec.leaf_zoom);
    let reads = (root.z..=deepest).any(|z| spec.level(z).is_some());
    let mut ctx = Context {
        ds,
        spec,
        lat: ds.bounds_lonlat.centre()[1],
        coarse: coarse_heights(ds),
        window: None,
        scale: ds.centre_scale,
    };
    if reads {
        let b = crs::transform_bounds(WGS84, &ds.wkt, root.bounds_deg(Tiling::Geographic))?;
        let b = b.intersection(&ds.bounds.expand(1.0)).unwrap_or(b);
        let (footprint, scale) = ds.expand_m(b, 2.0 * ds.config.max_crown_radius_m)?;
        ctx.scale = scale;
        let cells = (footprint.width() / ds.heights.primary().pixel_size().0)
            * (footprint.height() / ds.heights.primary().pixel_size().1);
        if cells <= ds.config.max_window_cells as f64 {
            ctx.window = Some(HeightWindow::read(ds, footprint)?);
        }
    }

    let tiles = subtree_tiles(root);
    let mut available = Bits::new(tiles.len());
    let mut content = Bits::new(tiles.len());
    let (mut regions, mut errors) = (Vec::new(), Vec::new());
    for &(i, t) in &tiles {
        if t.z > spec.leaf_zoom {
            continue;
        }
        // A subtree's root is available wherever the dataset's bounds reach, with or
        // without data (the parent may have judged it by the bounds alone: its window was
        // too large to read); without data it has no content.
        let node = match ctx.node(t)? {
            None if i == 0
                && t.bounds_deg(Tiling::Geographic)
                    .intersects(&ds.bounds_lonlat) =>
            {
                Some(ctx.coarse_node(t, false))
            }
            n => n,
        };
        let Some(node) = node else {
            continue;
        };
        available.set(i);
        if node.content {
            content.set(i);
        }
        let r = node.region;
        regions.extend([r.west, r.south, r.east, r.north, r.min_h, r.max_h]);
        errors.push(node.error);
    }
    if available.bytes[0] & 1 == 0 {
        return Ok(None);
    }
    let level = root.z + SUBTREE_LEVELS;
    let children = 1usize << (2 * SUBTREE_LEVELS);
    let mut child = Bits::new(children);
    if level <= spec.leaf_zoom {
        let n = 1u32 << SUBTREE_LEVELS;
        for yl in 0..n {
            for xl in 0..n {
                let t = TileId {
                    z: level,
                    x: (root.x << SUBTREE_LEVELS) + xl,
                    y: (root.y << SUBTREE_LEVELS) + yl,
                };
                if ctx.node(t)?.is_some() {
                    child.set(morton(xl, yl) as usize);
                }
            }
        }
    }
    Ok(Some(encode_subtree(
        &available, &content, &child, &regions, &errors,
    )))
}

/// The binary subtree layout: a 24-byte header (`subt`, version 1, JSON and binary
/// lengths), the JSON padded with spaces and the binary chunk with zeros, to 8 bytes.
fn encode_subtree(
    available: &Bits,
    content: &Bits,
    child: &Bits,
    regions: &[f64],
    errors: &[f64],
) -> Vec<u8> {
    let mut bin: Vec<u8> = Vec::new();
    let mut views: Vec<Value> = Vec::new();
    let mut view = |bytes: &[u8]| -> usize {
        bin.resize(bin.len().next_multiple_of(8), 0);
        views.push(json!({"buffer": 0, "byteOffset": bin.len(), "byteLength": bytes.len()}));
        bin.extend_from_slice(bytes);
        views.len() - 1
    };
    let mut bitstream = |b: &Bits| -> Value {
        if b.count == 0 {
            json!({"constant": 0})
        } else {
            json!({"bitstream": view(&b.bytes), "availableCount": b.count})
        }
    };
    let tiles = bitstream(available);
    let contents = bitstream(content);
    let children = bitstream(child);
    let f64s = |v: &[f64]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    let region_view = view(&f64s(regions));
    let error_view = view(&f64s(errors));
    bin.resize(bin.len().next_multiple_of(8), 0);
    let doc = json!({
        "buffers": [{"byteLength": bin.len()}],
        "bufferViews": views,
        "propertyTables": [{"class": "tile", "count": errors.len(), "properties": {
            "region": {"values": region_view},
            "geometricError": {"values": error_view},
        }}],
        "tileMetadata": 0,
        "tileAvailability": tiles,
        "contentAvailability": [contents],
        "childSubtreeAvailability": children,
    });
    let mut json = serde_json::to_vec(&doc).expect("a JSON value serialises");
    json.resize(json.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(24 + json.len() + bin.len());
    out.extend_from_slice(b"subt");
    out.extend_from_slice(&1u32.to_le_bytes());
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&(bin.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(&bin);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn morton_and_subtree_order() {
        assert_eq!(morton(0, 0), 0);
        assert_eq!(morton(1, 0), 1);
        assert_eq!(morton(0, 1), 2);
        assert_eq!(morton(3, 3), 15);
        assert_eq!(morton(2, 1), 0b0110);
        let tiles = subtree_tiles(TileId {
            z: 15,
            x: 100,
            y: 200,
        });
        assert_eq!(tiles.len(), 5);
        assert!(tiles.iter().enumerate().all(|(k, (i, _))| k == *i));
        assert_eq!(
            tiles[0].1,
            TileId {
                z: 15,
                x: 100,
                y: 200
            }
        );
        // Level 1 in Morton order: (0,0), (1,0), (0,1), (1,1).
        let l1: Vec<_> = tiles[1..5].iter().map(|(_, t)| (t.x, t.y)).collect();
        assert_eq!(l1, [(200, 400), (201, 400), (200, 401), (201, 401)]);
    }

    #[test]
    fn subtree_layout() {
        let mut a = Bits::new(21);
        for i in [0, 1, 3, 7] {
            a.set(i);
        }
        let c = Bits::new(21);
        let mut k = Bits::new(64);
        k.set(63);
        let regions: Vec<f64> = (0..24).map(|i| i as f64).collect();
        let b = encode_subtree(&a, &c, &k, &regions, &[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(&b[..4], b"subt");
        assert_eq!(u32::from_le_bytes(b[4..8].try_into().unwrap()), 1);
        let jl = u64::from_le_bytes(b[8..16].try_into().unwrap()) as usize;
        let bl = u64::from_le_bytes(b[16..24].try_into().unwrap()) as usize;
        assert_eq!((jl % 8, bl % 8, b.len()), (0, 0, 24 + jl + bl));
        let doc: Value = serde_json::from_slice(&b[24..24 + jl]).unwrap();
        let bin = &b[24 + jl..];
        let view = |i: &Value| {
            let v = &doc["bufferViews"][i.as_u64().unwrap() as usize];
            let o = v["byteOffset"].as_u64().unwrap() as usize;
            assert_eq!(o % 8, 0);
            &bin[o..o + v["byteLength"].as_u64().unwrap() as usize]
        };
        assert_eq!(doc["tileAvailability"]["availableCount"], 4);
        assert_eq!(
            view(&doc["tileAvailability"]["bitstream"]),
            &[0b1000_1011, 0, 0]
        );
        assert_eq!(doc["contentAvailability"][0], json!({"constant": 0}));
        assert_eq!(view(&doc["childSubtreeAvailability"]["bitstream"])[7], 0x80);
        let table = &doc["propertyTables"][0];
        assert_eq!(table["count"], 4);
        let r = view(&table["properties"]["region"]["values"]);
        assert_eq!(f64::from_le_bytes(r[8 * 23..].try_into().unwrap()), 23.0);
        assert_eq!(doc["buffers"][0]["byteLength"], bl);
    }
}
