//! The tree inventory of a tile as GeoJSON (RFC 7946): a FeatureCollection in WGS84
//! longitude/latitude with one feature per tree.
//!
//! - Geometry: the apex as a Point `[lon, lat, apex height]` (the height is ground + tree
//!   height, metres, in the height rasters' vertical datum; 0-based for CHM datasets), or on
//!   request the crown outline as a Polygon (2D) whose exterior ring runs counter-clockwise
//!   and holes clockwise (RFC 7946 §3.1.6, the right-hand rule). Coordinates are rounded to
//!   1e-7° (about 1 cm).
//! - Properties: `id` (also the feature's `id`), `height_m`, `crown_diameter_m`, `isolated`,
//!   `confidence`.
//!
//! A tile without trees is an empty FeatureCollection.

use ::geojson::{Feature, FeatureCollection, Geometry, GeometryValue, JsonObject, feature::Id};
use geo::orient::{Direction, Orient};
use serde_json::json;

use crate::crs::{self, WGS84};
use crate::{TileOutput, TileTree, TilesError};

/// What each feature's geometry is.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum FeatureGeometry {
    /// The apex, with its height.
    #[default]
    Apex,
    /// The crown outline.
    Crown,
}

impl FeatureGeometry {
    /// `apex` or `crown`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "apex" => Some(Self::Apex),
            "crown" => Some(Self::Crown),
            _ => None,
        }
    }
}

/// `v` rounded to `decimals` places, as the double nearest that decimal (dividing by the
/// exact power of ten is correctly rounded, so the JSON prints the short form).
fn round(v: f64, decimals: i32) -> f64 {
    let s = 10f64.powi(decimals);
    (v * s).round() / s
}

fn deg(v: f64) -> f64 {
    round(v, 7)
}

fn properties(t: &TileTree) -> JsonObject {
    let v = json!({
        "id": t.id,
        "height_m": round(t.height_m, 2),
        "crown_diameter_m": round(t.crown_diameter_m, 2),
        "isolated": t.isolated,
        "confidence": round(t.confidence as f64, 3),
    });
    match v {
        serde_json::Value::Object(m) => m,
        _ => unreachable!("json! of an object literal"),
    }
}

/// The crown in lon/lat, rings oriented per RFC 7946 and rounded; `None` for an outline
/// with fewer than three distinct corners.
fn crown_polygon(
    dataset_wkt: &str,
    crown: &geo::Polygon<f64>,
) -> Result<Option<GeometryValue>, TilesError> {
    let mut ll = crown.clone();
    let mut failed = None;
    ll.exterior_mut(|r| failed = failed.take().or(to_lonlat(dataset_wkt, r).err()));
    ll.interiors_mut(|rings| {
        for r in rings {
            failed = failed.take().or(to_lonlat(dataset_wkt, r).err());
        }
    });
    if let Some(e) = failed {
        return Err(e);
    }
    let ll = ll.orient(Direction::Default);
    let ring = |r: &geo::LineString<f64>| -> Vec<::geojson::Position> {
        let mut out: Vec<[f64; 2]> = Vec::with_capacity(r.0.len());
        for c in &r.0 {
            let p = [deg(c.x), deg(c.y)];
            if out.last() != Some(&p) {
                out.push(p);
            }
        }
        out.into_iter().map(Into::into).collect()
    };
    let exterior = ring(ll.exterior());
    if exterior.len() < 4 {
        return Ok(None);
    }
    let mut rings = vec![exterior];
    rings.extend(ll.interiors().iter().map(ring).filter(|r| r.len() >= 4));
    Ok(Some(GeometryValue::Polygon { coordinates: rings }))
}

fn to_lonlat(dataset_wkt: &str, ring: &mut geo::LineString<f64>) -> Result<(), TilesError> {
    let mut pts: Vec<(f64, f64)> = ring.0.iter().map(|c| (c.x, c.y)).collect();
    crs::transform_points(dataset_wkt, WGS84, &mut pts)?;
    for (c, (x, y)) in ring.0.iter_mut().zip(pts) {
        (c.x, c.y) = (x, y);
    }
    Ok(())
}

/// The inventory of the trees of a tile (dataset CRS `dataset_wkt`) as GeoJSON bytes.
/// A crown outline too small to be a polygon falls back to the apex point.
pub fn encode(
    out: &TileOutput,
    dataset_wkt: &str,
    geometry: FeatureGeometry,
) -> Result<Vec<u8>, TilesError> {
    let mut apexes: Vec<(f64, f64)> = out.trees.iter().map(|t| (t.x, t.y)).collect();
    crs::transform_points(dataset_wkt, WGS84, &mut apexes)?;
    let mut features = Vec::with_capacity(out.trees.len());
    for (t, &(lon, lat)) in out.trees.iter().zip(&apexes) {
        let point = || {
            GeometryValue::new_point(vec![deg(lon), deg(lat), round(t.ground_z + t.height_m, 2)])
        };
        let value = match geometry {
            FeatureGeometry::Apex => point(),
            FeatureGeometry::Crown => crown_polygon(dataset_wkt, &t.crown)?.unwrap_or_else(point),
        };
        features.push(Feature {
            bbox: None,
            geometry: Some(Geometry::new(value)),
            id: Some(Id::Number(t.id.into())),
            properties: Some(properties(t)),
            foreign_members: None,
        });
    }
    let fc = FeatureCollection {
        bbox: None,
        features,
        foreign_members: None,
    };
    serde_json::to_vec(&fc).map_err(TilesError::Json)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::Value;

    /// Signed area (shoelace): positive for a counter-clockwise ring.
    fn signed_area(ring: &[Value]) -> f64 {
        let p: Vec<(f64, f64)> = ring
            .iter()
            .map(|c| (c[0].as_f64().unwrap(), c[1].as_f64().unwrap()))
            .collect();
        p.windows(2)
            .map(|w| w[0].0 * w[1].1 - w[1].0 * w[0].1)
            .sum::<f64>()
            / 2.0
    }

    fn square(cx: f64, cy: f64, r: f64, ccw: bool) -> geo::LineString<f64> {
        let mut c = vec![
            (cx - r, cy - r),
            (cx + r, cy - r),
            (cx + r, cy + r),
            (cx - r, cy + r),
            (cx - r, cy - r),
        ];
        if !ccw {
            c.reverse();
        }
        geo::LineString::from(c)
    }

    fn output() -> TileOutput {
        let mut out = TileOutput::default();
        let (x, y) = (638_750.0, 523_950.0);
        out.trees.push(TileTree {
            id: 77,
            x,
            y,
            ground_z: 201.5,
            height_m: 12.345,
            crown_area_m2: 50.0,
            crown_diameter_m: 8.0,
            crown_radius_m: 4.0,
            isolated: true,
            confidence: 0.8,
            // Clockwise exterior and counter-clockwise hole: the wrong way round for GeoJSON.
            crown: geo::Polygon::new(square(x, y, 4.0, false), vec![square(x, y, 1.0, true)]),
            scale: 1.0,
        });
        out
    }

    fn features(bytes: &[u8]) -> Vec<Value> {
        let v: Value = serde_json::from_slice(bytes).unwrap();
        assert_eq!(v["type"], "FeatureCollection");
        v["features"].as_array().unwrap().clone()
    }

    #[test]
    fn apex_points_in_wgs84() {
        let out = output();
        let f = features(&encode(&out, "EPSG:31287", FeatureGeometry::Apex).unwrap());
        assert_eq!(f.len(), 1);
        let mut ll = vec![(638_750.0, 523_950.0)];
        crs::transform_points("EPSG:31287", WGS84, &mut ll).unwrap();
        let c = &f[0]["geometry"]["coordinates"];
        assert_eq!(f[0]["geometry"]["type"], "Point");
        // lon, lat order, rounded to 1e-7 degrees; the height is the apex's.
        assert!((c[0].as_f64().unwrap() - ll[0].0).abs() <= 0.5e-7 + 1e-12);
        // Short decimals: at most 7 places when printed.
        for v in [c[0].to_string(), c[1].to_string()] {
            assert!(v.split('.').nth(1).is_none_or(|d| d.len() <= 7), "{v}");
        }
        assert!((c[1].as_f64().unwrap() - ll[0].1).abs() <= 0.5e-7 + 1e-12);
        assert!((16.0..17.0).contains(&c[0].as_f64().unwrap()));
        assert!((c[2].as_f64().unwrap() - 213.85).abs() < 1e-9);
        let p = &f[0]["properties"];
        assert_eq!(f[0]["id"], 77);
        assert_eq!(p["id"], 77);
        assert_eq!(p["isolated"], true);
        assert!((p["height_m"].as_f64().unwrap() - 12.35).abs() < 1e-9);
        assert!((p["confidence"].as_f64().unwrap() - 0.8).abs() < 1e-9);
        assert!((p["crown_diameter_m"].as_f64().unwrap() - 8.0).abs() < 1e-9);
    }

    #[test]
    fn crown_rings_follow_the_right_hand_rule() {
        let f = features(&encode(&output(), "EPSG:31287", FeatureGeometry::Crown).unwrap());
        let g = &f[0]["geometry"];
        assert_eq!(g["type"], "Polygon");
        let rings = g["coordinates"].as_array().unwrap();
        assert_eq!(rings.len(), 2);
        let outer = rings[0].as_array().unwrap();
        let hole = rings[1].as_array().unwrap();
        assert!(
            signed_area(outer) > 0.0,
            "exterior must be counter-clockwise"
        );
        assert!(signed_area(hole) < 0.0, "holes must be clockwise");
        assert_eq!(outer.first(), outer.last(), "rings are closed");
        assert_eq!(outer.len(), 5);
    }

    #[test]
    fn empty_tile_is_an_empty_collection() {
        let f = features(
            &encode(&TileOutput::default(), "EPSG:31287", FeatureGeometry::Crown).unwrap(),
        );
        assert!(f.is_empty());
    }

    #[test]
    fn degenerate_crown_falls_back_to_the_apex() {
        let mut out = output();
        out.trees[0].crown = geo::Polygon::new(geo::LineString::new(vec![]), vec![]);
        let f = features(&encode(&out, "EPSG:31287", FeatureGeometry::Crown).unwrap());
        assert_eq!(f[0]["geometry"]["type"], "Point");
    }
}
