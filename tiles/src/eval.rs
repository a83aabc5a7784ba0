//! Helpers for measuring the segmentation against ground truth: one-to-one matching of
//! detected and true treetops, LAS point reading with named extra dimensions, and canopy
//! height models rasterised from LiDAR points.

use std::path::Path;

use crate::TilesError;
use crate::raster::Grid;

/// Pairs (detection, truth, distance) matched one-to-one, closest pairs first, no farther
/// than `max_dist`.
pub fn match_nearest(
    detected: &[(f64, f64)],
    truth: &[(f64, f64)],
    max_dist: f64,
) -> Vec<(usize, usize, f64)> {
    let mut cand = Vec::new();
    for (i, d) in detected.iter().enumerate() {
        for (j, t) in truth.iter().enumerate() {
            let dist = (d.0 - t.0).hypot(d.1 - t.1);
            if dist <= max_dist {
                cand.push((i, j, dist));
            }
        }
    }
    cand.sort_by(|a, b| a.2.total_cmp(&b.2).then(a.0.cmp(&b.0)).then(a.1.cmp(&b.1)));
    let (mut used_d, mut used_t) = (vec![false; detected.len()], vec![false; truth.len()]);
    let mut out = Vec::new();
    for (i, j, d) in cand {
        if !used_d[i] && !used_t[j] {
            used_d[i] = true;
            used_t[j] = true;
            out.push((i, j, d));
        }
    }
    out
}

/// The points of a LAS/LAZ file, and the values of one extra-bytes dimension if asked for.
pub type LasPoints = (Vec<[f64; 3]>, Option<Vec<f64>>);

/// Points of a LAS/LAZ file and, if asked, the values of one extra-bytes dimension (by name).
pub fn read_las(path: &Path, extra: Option<&str>) -> Result<LasPoints, TilesError> {
    let bad = |problem: String| TilesError::Raster {
        role: "point cloud",
        path: path.to_owned(),
        problem,
    };
    let mut reader = las::Reader::from_path(path).map_err(|e| bad(e.to_string()))?;
    // The Extra Bytes VLR (LAS 1.4 R15 §2.6.2): 192-byte descriptors, in record order.
    let mut field: Option<(usize, u8)> = None;
    if let Some(name) = extra {
        let mut offset = 0usize;
        for vlr in reader.header().all_vlrs() {
            if vlr.user_id.trim_end_matches('\0') != "LASF_Spec" || vlr.record_id != 4 {
                continue;
            }
            for d in vlr.data.chunks_exact(192) {
                let ty = d[2];
                let n = String::from_utf8_lossy(&d[4..36])
                    .trim_end_matches('\0')
                    .to_string();
                let size = match ty {
                    1 | 2 => 1,
                    3 | 4 => 2,
                    5 | 6 | 9 => 4,
                    7 | 8 | 10 => 8,
                    0 => d[3] as usize, // "undocumented extra bytes": options holds the size
                    _ => {
                        return Err(bad(format!(
                            "extra dimension {n}: unsupported data type {ty}"
                        )));
                    }
                };
                if n == name {
                    field = Some((offset, ty));
                }
                offset += size;
            }
        }
        if field.is_none() {
            return Err(bad(format!("no extra dimension named {name}")));
        }
    }
    let data = reader.read_all().map_err(|e| bad(e.to_string()))?;
    let mut pts = Vec::with_capacity(data.len());
    let mut values = field.map(|_| Vec::with_capacity(data.len()));
    for p in data.points() {
        let p = p.map_err(|e| bad(e.to_string()))?;
        pts.push([p.x, p.y, p.z]);
        if let (Some((off, ty)), Some(v)) = (field, values.as_mut()) {
            let b = &p.extra_bytes[off..];
            v.push(match ty {
                1 => b[0] as f64,
                2 => b[0] as i8 as f64,
                3 => u16::from_le_bytes([b[0], b[1]]) as f64,
                4 => i16::from_le_bytes([b[0], b[1]]) as f64,
                5 => u32::from_le_bytes(b[..4].try_into().expect("4 bytes")) as f64,
                6 => i32::from_le_bytes(b[..4].try_into().expect("4 bytes")) as f64,
                7 => u64::from_le_bytes(b[..8].try_into().expect("8 bytes")) as f64,
                8 => i64::from_le_bytes(b[..8].try_into().expect("8 bytes")) as f64,
                9 => f32::from_le_bytes(b[..4].try_into().expect("4 bytes")) as f64,
                _ => f64::from_le_bytes(b[..8].try_into().expect("8 bytes")),
            });
        }
    }
    Ok((pts, values))
}

/// The CRS a LAS/LAZ file names, for PROJ: its WKT (E)VLR, else the EPSG code of its
/// GeoTIFF keys (the projected CRS, else the geodetic one) as `EPSG:code`; None when it names
/// none (or only a user-defined one the keys cannot say).
pub fn las_crs(path: &Path) -> Result<Option<String>, TilesError> {
    let bad = |problem: String| TilesError::Raster {
        role: "point cloud",
        path: path.to_owned(),
        problem,
    };
    let reader = las::Reader::from_path(path).map_err(|e| bad(e.to_string()))?;
    let header = reader.header();
    if let Some(wkt) = header.get_wkt_crs_bytes() {
        let wkt = String::from_utf8_lossy(wkt)
            .trim_end_matches('\0')
            .trim()
            .to_string();
        return Ok((!wkt.is_empty()).then_some(wkt));
    }
    let keys = header
        .get_geotiff_crs()
        .map_err(|e| bad(format!("unreadable GeoTIFF CRS keys: {e}")))?;
    Ok(keys.and_then(|k| {
        k.get_projected_crs_geo_key_value()
            .or_else(|| k.get_geodetic_crs_geo_key_value())
            .filter(|code| (1024..=32766).contains(code))
            .map(|code| format!("EPSG:{code}"))
    }))
}

/// How a LAS/LAZ file's CRS ([`las_crs`]) stands to a dataset's.
#[derive(Debug, Clone, PartialEq)]
pub enum LasCrsMatch {
    /// The same horizontal frame.
    Same,
    /// The file names no CRS.
    Unnamed,
    /// Another one; its name.
    Other(String),
}

/// Whether the LAS/LAZ file at `path` is in the dataset's horizontal CRS: its CRS counts as
/// the same when the dataset's centre, taken from it to the dataset's, moves by under a
/// millimetre (so a compound CRS with the dataset's horizontal part is the same, and two
/// WKT spellings of one CRS are too).
pub fn las_crs_match(path: &Path, dataset: &crate::Dataset) -> Result<LasCrsMatch, TilesError> {
    let Some(crs) = las_crs(path)? else {
        return Ok(LasCrsMatch::Unnamed);
    };
    let b = dataset.bounds;
    let centre = (0.5 * (b.min_x + b.max_x), 0.5 * (b.min_y + b.max_y));
    let mut p = [centre];
    let srs =
        gdal::spatial_ref::SpatialRef::from_definition(&crs).map_err(|e| TilesError::Raster {
            role: "point cloud",
            path: path.to_owned(),
            problem: format!("its CRS cannot be read ({e}): {crs}"),
        })?;
    let name = || srs.name().unwrap_or_else(|| crs.clone());
    if crate::crs::transform_points(&crs, &dataset.wkt, &mut p).is_err() {
        return Ok(LasCrsMatch::Other(name()));
    }
    let moved_m = (p[0].0 - centre.0).hypot(p[0].1 - centre.1) * dataset.unit_m;
    Ok(if moved_m < 1e-3 {
        LasCrsMatch::Same
    } else {
        LasCrsMatch::Other(name())
    })
}

/// A canopy height model from points whose z is height above ground: the highest point per
/// cell of `res` metres (a first-return surface); cells without points are 0 (open ground).
pub fn chm_from_points(points: &[[f64; 3]], res: f64) -> Grid {
    let (mut x0, mut y0, mut x1, mut y1) = (
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    );
    for p in points {
        (x0, y0, x1, y1) = (x0.min(p[0]), y0.min(p[1]), x1.max(p[0]), y1.max(p[1]));
    }
    let (west, north) = ((x0 / res).floor() * res, (y1 / res).ceil() * res);
    let width = (((x1 - west) / res).floor() as usize + 1).max(1);
    let height = (((north - y0) / res).floor() as usize + 1).max(1);
    let mut data = vec![0.0f32; width * height];
    for p in points {
        let c = (((p[0] - west) / res) as usize).min(width - 1);
        let r = (((north - p[1]) / res) as usize).min(height - 1);
        let v = &mut data[r * width + c];
        *v = v.max(p[2] as f32);
    }
    Grid {
        west,
        north,
        res_x: res,
        res_y: res,
        width,
        height,
        data,
        col0: 0,
        row0: 0,
        scale: 1.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matching_is_one_to_one_nearest_first() {
        let det = [(0.0, 0.0), (1.0, 0.0), (10.0, 10.0)];
        let truth = [(0.9, 0.0), (0.2, 0.0)];
        let m = match_nearest(&det, &truth, 1.5);
        assert_eq!(m.len(), 2);
        // (1, 0) is the closest pair (0.1 m); detection 0 then takes the remaining truth.
        assert!(m.iter().any(|p| p.0 == 1 && p.1 == 0));
        assert!(m.iter().any(|p| p.0 == 0 && p.1 == 1));
        assert!(match_nearest(&det, &truth, 0.05).is_empty());
    }

    /// A file's WKT VLR is its CRS; a file that names none has none.
    #[test]
    fn a_las_files_crs_is_its_wkt() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, wkt: Option<&str>| {
            let mut b = las::Builder::from(las::Version::new(1, 4));
            b.point_format = las::point::Format::new(6).unwrap();
            let mut header = b.into_header().unwrap();
            if let Some(w) = wkt {
                header.set_wkt_crs(w.as_bytes().to_vec()).unwrap();
            }
            let path = dir.path().join(name);
            let mut w = las::Writer::from_path(&path, header).unwrap();
            w.write_point(las::Point {
                x: 1.0,
                y: 2.0,
                z: 3.0,
                gps_time: Some(0.0),
                ..Default::default()
            })
            .unwrap();
            w.close().unwrap();
            path
        };
        let wkt = crate::crs::epsg_wkt(2193).unwrap();
        let named = write("named.las", Some(&wkt));
        assert_eq!(las_crs(&named).unwrap().as_deref(), Some(wkt.as_str()));
        let plain = write("plain.las", None);
        assert_eq!(las_crs(&plain).unwrap(), None);
        let e = las_crs(&dir.path().join("none.las"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("none.las"), "{e}");
    }

    #[test]
    fn chm_keeps_the_highest_point_per_cell() {
        let g = chm_from_points(&[[0.2, 0.2, 1.0], [0.4, 0.3, 5.0], [2.5, 1.7, 3.0]], 1.0);
        assert_eq!((g.width, g.height), (3, 2));
        assert_eq!(g.at(0, 1), 5.0);
        assert_eq!(g.at(2, 0), 3.0);
        assert_eq!(g.at(1, 1), 0.0);
    }
}
