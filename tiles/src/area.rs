//! The area an operator seeds or exports: a WGS84 box, or the polygons of a GeoJSON file,
//! and the XYZ tiles that cover it at a zoom.
//!
//! A tile is in the area when its rectangle overlaps the area with positive area or
//! touches it: tile edges are meridians and parallels, straight lines in longitude and
//! latitude, and GeoJSON edges are straight lines in longitude and latitude too (RFC 7946
//! §3.1.1), so the test is exact in degrees.

use std::path::Path;

use geo::{Coord, Intersects, LineString, MultiPolygon, Polygon, Rect};

use crate::tile::lonlat_to_mercator;
use crate::{Bounds, TileId, TilesError};

/// An area in WGS84 longitude/latitude degrees.
#[derive(Debug, Clone)]
pub struct Area {
    /// Its bounding box.
    pub bbox: Bounds,
    /// The polygons of a GeoJSON area (none: the box itself).
    polygons: Option<MultiPolygon<f64>>,
    /// Where it came from, for messages (`--bbox` or the file).
    pub source: String,
}

fn area_err(source: &str, problem: impl Into<String>) -> TilesError {
    TilesError::Area {
        origin: source.to_owned(),
        problem: problem.into(),
    }
}

impl Area {
    /// A `W,S,E,N` box in degrees (west ≤ east: boxes across the antimeridian are two
    /// boxes).
    pub fn bbox(w: f64, s: f64, e: f64, n: f64) -> Result<Area, TilesError> {
        let src = "--bbox";
        if ![w, s, e, n].iter().all(|v| v.is_finite()) {
            return Err(area_err(src, "coordinates must be finite numbers"));
        }
        if !(-180.0..=180.0).contains(&w) || !(-180.0..=180.0).contains(&e) {
            return Err(area_err(src, "longitudes must lie in -180..180"));
        }
        if !(-90.0..=90.0).contains(&s) || !(-90.0..=90.0).contains(&n) {
            return Err(area_err(src, "latitudes must lie in -90..90"));
        }
        if w > e || s > n {
            return Err(area_err(
                src,
                format!("W,S,E,N needs west ≤ east and south ≤ north, got {w},{s},{e},{n}"),
            ));
        }
        Ok(Area {
            bbox: Bounds::new(w, s, e, n),
            polygons: None,
            source: src.into(),
        })
    }

    /// The Polygon and MultiPolygon geometries of a GeoJSON file (a FeatureCollection, a
    /// Feature or a bare geometry, WGS84 as RFC 7946 has it). Other geometry types are
    /// refused: an area needs an inside.
    pub fn from_geojson_file(path: &Path) -> Result<Area, TilesError> {
        let src = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| TilesError::AreaFile {
            origin: src.clone(),
            what: "cannot be read",
            source: e.into(),
        })?;
        Self::from_geojson_str(&text, &src)
    }

    /// [`Area::from_geojson_file`] of a string; `source` names it in messages.
    pub fn from_geojson_str(text: &str, source: &str) -> Result<Area, TilesError> {
        let gj = text
            .parse::<::geojson::GeoJson>()
            .map_err(|e| TilesError::AreaFile {
                origin: source.to_owned(),
                what: "not GeoJSON",
                source: e.into(),
            })?;
        let mut geometries = Vec::new();
        match gj {
            ::geojson::GeoJson::Geometry(g) => geometries.push(g),
            ::geojson::GeoJson::Feature(f) => geometries.extend(f.geometry),
            ::geojson::GeoJson::FeatureCollection(fc) => {
                geometries.extend(fc.features.into_iter().filter_map(|f| f.geometry))
            }
        }
        let mut polygons = Vec::new();
        while let Some(g) = geometries.pop() {
            use ::geojson::GeometryValue as V;
            match g.value {
                V::Polygon { coordinates } => polygons.push(polygon(&coordinates, source)?),
                V::MultiPolygon { coordinates } => {
                    for p in &coordinates {
                        polygons.push(polygon(p, source)?);
                    }
                }
                V::GeometryCollection { geometries: inner } => geometries.extend(inner),
                other => {
                    return Err(area_err(
                        source,
                        format!(
                            "a {} has no inside: give Polygon or MultiPolygon geometries",
                            other.type_name()
                        ),
                    ));
                }
            }
        }
        if polygons.is_empty() {
            return Err(area_err(source, "no Polygon or MultiPolygon geometry"));
        }
        let polygons = MultiPolygon(polygons);
        let (mut w, mut s, mut e, mut n) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for p in &polygons {
            for c in p.exterior().coords() {
                w = w.min(c.x);
                e = e.max(c.x);
                s = s.min(c.y);
                n = n.max(c.y);
            }
        }
        Ok(Area {
            bbox: Bounds::new(w, s, e, n),
            polygons: Some(polygons),
            source: source.to_owned(),
        })
    }

    /// `true` when the lon/lat rectangle touches the area.
    pub fn touches(&self, b: &Bounds) -> bool {
        if !b.touches(&self.bbox) {
            return false;
        }
        match &self.polygons {
            None => true,
            Some(mp) => {
                let rect = Rect::new(
                    Coord {
                        x: b.min_x,
                        y: b.min_y,
                    },
                    Coord {
                        x: b.max_x,
                        y: b.max_y,
                    },
                );
                mp.intersects(&rect)
            }
        }
    }

    /// The tiles at zoom `z` that touch the area, in row order (y, then x). A box tile
    /// range is walked once; each tile of a GeoJSON area is tested against its polygons.
    pub fn tiles(&self, z: u8) -> Vec<TileId> {
        let b = self.bbox;
        let (w, s) = lonlat_to_mercator(b.min_x, b.min_y);
        let (e, n) = lonlat_to_mercator(b.max_x, b.max_y);
        let Some([x0, x1, y0, y1]) = TileId::covering(z, &Bounds::new(w, s, e, n)) else {
            return Vec::new();
        };
        let mut out = Vec::new();
        for y in y0..=y1 {
            for x in x0..=x1 {
                let t = TileId { z, x, y };
                if self.polygons.is_none() || self.touches(&t.lonlat_bounds()) {
                    out.push(t);
                }
            }
        }
        out
    }
}

fn polygon(rings: &[Vec<::geojson::Position>], source: &str) -> Result<Polygon<f64>, TilesError> {
    let ring = |r: &Vec<::geojson::Position>| -> Result<LineString<f64>, TilesError> {
        let mut cs = Vec::with_capacity(r.len());
        for p in r {
            let (x, y) = match p.as_slice() {
                [x, y, ..] => (*x, *y),
                _ => return Err(area_err(source, "a position with fewer than 2 numbers")),
            };
            // The ranges hold no NaN or infinity.
            let wgs84 = (-180.0..=180.0).contains(&x) && (-90.0..=90.0).contains(&y);
            if !wgs84 {
                return Err(area_err(
                    source,
                    format!("position ({x}, {y}) is not WGS84 longitude, latitude"),
                ));
            }
            cs.push(Coord { x, y });
        }
        if cs.len() < 4 {
            return Err(area_err(
                source,
                "a polygon ring needs at least 4 positions",
            ));
        }
        Ok(LineString(cs))
    };
    let mut it = rings.iter();
    let outer = it
        .next()
        .ok_or_else(|| area_err(source, "a polygon without rings"))?;
    let holes = it.map(ring).collect::<Result<Vec<_>, _>>()?;
    Ok(Polygon::new(ring(outer)?, holes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_box_covers_the_tiles_of_its_corners() {
        let a = Area::bbox(16.55, 48.55, 16.56, 48.56).unwrap();
        let tiles = a.tiles(18);
        let corner = |lon: f64, lat: f64| {
            let (x, y) = lonlat_to_mercator(lon, lat);
            TileId::containing(18, x, y).unwrap()
        };
        for t in [corner(16.5501, 48.5599), corner(16.5599, 48.5501)] {
            assert!(tiles.contains(&t), "{t}");
        }
        // Rows of x: contiguous, no duplicates.
        let mut sorted = tiles.clone();
        sorted.dedup();
        assert_eq!(sorted.len(), tiles.len());
        let xs: std::collections::BTreeSet<u32> = tiles.iter().map(|t| t.x).collect();
        let ys: std::collections::BTreeSet<u32> = tiles.iter().map(|t| t.y).collect();
        assert_eq!(tiles.len(), xs.len() * ys.len());
        // Each tile overlaps the box.
        for t in &tiles {
            assert!(t.lonlat_bounds().touches(&a.bbox), "{t}");
        }
    }

    #[test]
    fn bad_boxes_are_refused_with_the_reason() {
        for (b, word) in [
            ([1.0, 1.0, 0.0, 2.0], "west"),
            ([0.0, 0.0, 1.0, f64::NAN], "finite"),
            ([0.0, 0.0, 200.0, 1.0], "longitudes"),
            ([0.0, -95.0, 1.0, 1.0], "latitudes"),
        ] {
            let e = Area::bbox(b[0], b[1], b[2], b[3]).unwrap_err().to_string();
            assert!(e.contains("--bbox") && e.contains(word), "{e}");
        }
    }

    /// A triangle over a 4×4 block of tiles takes the tiles on or below its diagonal, not
    /// the whole bounding box.
    #[test]
    fn a_polygon_takes_only_the_tiles_it_touches() {
        let z = 16;
        let t0 = TileId {
            z,
            x: 35_800,
            y: 22_600,
        };
        let nw = t0.lonlat_bounds();
        let se = TileId {
            z,
            x: t0.x + 3,
            y: t0.y + 3,
        }
        .lonlat_bounds();
        // Inset so that the triangle is strictly inside the 4×4 block.
        let eps = 1e-7;
        let (w, n, e, s) = (
            nw.min_x + eps,
            nw.max_y - eps,
            se.max_x - eps,
            se.min_y + eps,
        );
        let gj = format!(
            r#"{{"type":"FeatureCollection","features":[{{"type":"Feature","properties":{{}},
               "geometry":{{"type":"Polygon","coordinates":[[[{w},{n}],[{w},{s}],[{e},{s}],[{w},{n}]]]}}}}]}}"#
        );
        let a = Area::from_geojson_str(&gj, "tri.geojson").unwrap();
        let tiles = a.tiles(z);
        let bbox_tiles = Area::bbox(w, s, e, n).unwrap().tiles(z);
        assert_eq!(bbox_tiles.len(), 16);
        // Lower-left triangle with the diagonal from NW to SE: tile (i, j) (column i, row j
        // from the top) is touched when i ≤ j (the diagonal tiles themselves are cut).
        let want: Vec<TileId> = (0..4)
            .flat_map(|j| {
                (0..=j).map(move |i| TileId {
                    z,
                    x: t0.x + i,
                    y: t0.y + j,
                })
            })
            .collect();
        assert_eq!(tiles, want);
    }

    #[test]
    fn geojson_that_is_no_area_is_refused() {
        for (gj, word) in [
            (r#"{"type":"Point","coordinates":[16.5,48.5]}"#, "Point"),
            (
                r#"{"type":"FeatureCollection","features":[]}"#,
                "no Polygon",
            ),
            ("{not json", "not GeoJSON"),
            (
                r#"{"type":"Polygon","coordinates":[[[500,48],[501,48],[501,49],[500,48]]]}"#,
                "WGS84",
            ),
            (
                r#"{"type":"Polygon","coordinates":[[[16,48],[17,48],[16,48]]]}"#,
                "4 positions",
            ),
        ] {
            let e = Area::from_geojson_str(gj, "area.geojson")
                .unwrap_err()
                .to_string();
            assert!(e.contains("area.geojson") && e.contains(word), "{e}");
        }
    }

    #[test]
    fn the_tiles_between_two_polygons_are_left_out() {
        // Two squares far apart: the tiles between them are not in the area.
        let gj = r#"{"type":"MultiPolygon","coordinates":[
            [[[16.50,48.50],[16.501,48.50],[16.501,48.501],[16.50,48.501],[16.50,48.50]]],
            [[[16.60,48.50],[16.601,48.50],[16.601,48.501],[16.60,48.501],[16.60,48.50]]]]}"#;
        let a = Area::from_geojson_str(gj, "two.geojson").unwrap();
        let n = a.tiles(18).len();
        let full = Area::bbox(16.50, 48.50, 16.601, 48.501)
            .unwrap()
            .tiles(18)
            .len();
        assert!(n > 0 && n * 10 < full, "{n} of {full}");
    }
}
