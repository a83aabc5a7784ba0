//! LAS 1.4 / LAZ encoding of a tile: point format 7 (RGB), the CRS as an OGC WKT VLR (the
//! dataset CRS, or EPSG:4978 / EPSG:3857 on request), classification 5 (high vegetation), and the tree id as an extra-bytes dimension
//! `tree_id` (u64) that laspy, PDAL and LAStools read by name.

use std::io::Cursor;

use las::point::{Classification, Format};
use las::{Builder, Color, Point, Transform, Vector, Version, Vlr, Writer};

use crate::crs::PointCrs;
use crate::{TileOutput, TilesError};

/// Bytes of the extra-bytes dimension per point.
const EXTRA_BYTES: u16 = 8;

/// One LAS 1.4 "Extra Bytes" descriptor (192 bytes, LAS 1.4 R15 §2.6.2) for `tree_id`.
/// Written by hand: the las crate reads and writes the per-point extra bytes but has no
/// builder for their descriptor record.
fn tree_id_descriptor() -> Vlr {
    let mut d = vec![0u8; 192];
    d[2] = 7; // data type 7 = unsigned long long (u64); 5 would be u32
    d[3] = 0; // options: no no_data / min / max / scale / offset
    let name = b"tree_id";
    d[4..4 + name.len()].copy_from_slice(name);
    let description = b"treeon tree id";
    d[160..160 + description.len()].copy_from_slice(description);
    Vlr {
        user_id: "LASF_Spec".into(),
        record_id: 4,
        description: "Extra Bytes Record".into(),
        data: d,
    }
}

/// Encodes the trees of a tile as LAS 1.4 (or LAZ when `compress`), coordinates in `crs`
/// (the dataset's, whose WKT is `dataset_wkt`, or another) at millimetre resolution.
pub fn encode(
    out: &TileOutput,
    dataset_wkt: &str,
    crs: PointCrs,
    compress: bool,
) -> Result<Vec<u8>, TilesError> {
    let err = |e: las::Error| TilesError::Las(Box::new(e));
    let points = crs.transform(dataset_wkt, out.dataset_points())?;
    let wkt = crs.wkt(dataset_wkt)?;
    let mut format = Format::new(7).map_err(err)?;
    format.extra_bytes = EXTRA_BYTES;
    format.is_compressed = compress;
    let mut builder = Builder::from(Version::new(1, 4));
    builder.point_format = format;
    builder.generating_software = format!("treeon {}", env!("CARGO_PKG_VERSION"));
    builder.system_identifier = "treeon tile".into();
    // Offset at the centre of the points, scale 1 mm unless the points span more than the
    // ±2^31 mm that i32 coordinates reach (very shallow zooms).
    let (lo, hi) = point_extent(&points);
    let centre = |a: f64, b: f64| {
        if a.is_finite() {
            ((a + b) * 0.5).round()
        } else {
            0.0
        }
    };
    let span = (0..3)
        .map(|i| hi[i] - lo[i])
        .filter(|d| d.is_finite())
        .fold(0.0, f64::max);
    let scale = if span < 4.0e6 * 0.001 { 0.001 } else { 0.01 };
    let t = |offset: f64| Transform { scale, offset };
    builder.transforms = Vector {
        x: t(centre(lo[0], hi[0])),
        y: t(centre(lo[1], hi[1])),
        z: t(centre(lo[2], hi[2])),
    };
    builder.vlrs.push(tree_id_descriptor());
    let mut header = builder.into_header().map_err(err)?;
    header.set_wkt_crs(wkt.as_bytes().to_vec()).map_err(err)?;

    let mut writer = Writer::new(Cursor::new(Vec::new()), header).map_err(err)?;
    let mut world = points.iter();
    for (tree, cloud) in out.trees.iter().zip(&out.clouds) {
        let extra = tree.id.to_le_bytes().to_vec();
        for (c, p) in cloud.colours.iter().zip(world.by_ref()) {
            let point = Point {
                x: p[0],
                y: p[1],
                z: p[2],
                return_number: 1,
                number_of_returns: 1,
                classification: Classification::HighVegetation,
                color: Some(Color::new(
                    c[0] as u16 * 257,
                    c[1] as u16 * 257,
                    c[2] as u16 * 257,
                )),
                gps_time: Some(0.0),
                extra_bytes: extra.clone(),
                ..Default::default()
            };
            writer.write_point(point).map_err(err)?;
        }
    }
    writer.close().map_err(err)?;
    let mut bytes = writer.into_inner().map_err(err)?.into_inner();
    if out.point_count() == 0 {
        // The las crate writes ±infinity bounds for an empty file; LAS readers and
        // validators expect zeros (max/min x, y, z are the f64s at bytes 179..227).
        bytes[179..227].fill(0);
    }
    Ok(bytes)
}

/// Smallest and largest x, y, z of points (±infinity when there are none).
pub(crate) fn point_extent(points: &[[f64; 3]]) -> ([f64; 3], [f64; 3]) {
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for v in points {
        for i in 0..3 {
            lo[i] = lo[i].min(v[i]);
            hi[i] = hi[i].max(v[i]);
        }
    }
    (lo, hi)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Bounds, TileTree};
    use treeon_model::TreeCloud;

    fn output() -> TileOutput {
        TileOutput {
            bounds: Some(Bounds::new(638_500.0, 523_700.0, 638_600.0, 523_800.0)),
            trees: vec![TileTree {
                id: 4242,
                x: 638_550.0,
                y: 523_750.0,
                ground_z: 201.5,
                height_m: 12.0,
                crown_area_m2: 50.0,
                crown_diameter_m: 8.0,
                crown_radius_m: 4.0,
                isolated: true,
                confidence: 0.9,
                crown: geo::Polygon::new(geo::LineString::new(vec![]), vec![]),
                scale: 1.0,
            }],
            clouds: vec![TreeCloud {
                id: 4242,
                positions: vec![[1.0, -2.0, 10.0], [0.0, 0.0, 12.0]],
                colours: vec![[10, 200, 30], [255, 0, 0]],
                normals: vec![[0.0, 0.0, 1.0]; 2],
            }],
            ..Default::default()
        }
    }

    fn read(bytes: Vec<u8>) -> (las::Header, Vec<Point>) {
        let mut r = las::Reader::new(Cursor::new(bytes)).unwrap();
        let pts = r
            .read_all()
            .unwrap()
            .points()
            .collect::<Result<Vec<_>, _>>()
            .unwrap();
        (r.header().clone(), pts)
    }

    #[test]
    fn round_trip_las_and_laz() {
        for compress in [false, true] {
            let bytes = encode(
                &output(),
                "PROJCS[\"MGI / Austria Lambert\"]",
                PointCrs::Dataset,
                compress,
            )
            .unwrap();
            let (header, pts) = read(bytes);
            assert_eq!(header.version(), Version::new(1, 4));
            assert_eq!(header.point_format().to_u8().unwrap(), 7);
            assert_eq!(
                header.get_wkt_crs_bytes().unwrap(),
                b"PROJCS[\"MGI / Austria Lambert\"]"
            );
            assert_eq!(pts.len(), 2);
            assert!((pts[0].x - 638_551.0).abs() < 1e-3 && (pts[0].y - 523_748.0).abs() < 1e-3);
            assert!((pts[0].z - 211.5).abs() < 1e-3);
            assert_eq!(
                pts[0].color,
                Some(Color::new(10 * 257, 200 * 257, 30 * 257))
            );
            assert_eq!(
                u64::from_le_bytes(pts[1].extra_bytes[..8].try_into().unwrap()),
                4242
            );
        }
    }

    #[test]
    fn far_apart_points_stay_exact() {
        // Two trees 30 km apart (a zoom-11 tile): beyond what 1 mm i32 coordinates reach.
        let mut o = output();
        let mut far = o.trees[0].clone();
        far.x += 30_000.0;
        o.trees.push(far);
        o.clouds.push(o.clouds[0].clone());
        let (_, pts) = read(encode(&o, "PROJCS[\"x\"]", PointCrs::Dataset, false).unwrap());
        assert_eq!(pts.len(), 4);
        assert!((pts[2].x - 668_551.0).abs() < 0.01, "{}", pts[2].x);
    }

    #[test]
    fn ecef_and_web_mercator_on_request() {
        let o = output();
        for (crs, epsg) in [(PointCrs::Ecef, 4978), (PointCrs::WebMercator, 3857)] {
            let (header, pts) = read(encode(&o, "EPSG:31287", crs, true).unwrap());
            let wkt = String::from_utf8(header.get_wkt_crs_bytes().unwrap().to_vec()).unwrap();
            let srs = gdal::spatial_ref::SpatialRef::from_wkt(wkt.trim_end_matches('\0')).unwrap();
            assert_eq!(srs.auth_code().unwrap(), epsg);
            let want = crs.transform("EPSG:31287", o.dataset_points()).unwrap();
            assert_eq!(pts.len(), want.len());
            for (p, w) in pts.iter().zip(&want) {
                // Millimetre scale, whatever the magnitude of the coordinates.
                assert!(
                    (p.x - w[0]).abs() < 1e-3
                        && (p.y - w[1]).abs() < 1e-3
                        && (p.z - w[2]).abs() < 1e-3,
                    "{crs:?}: {p:?} vs {w:?}"
                );
            }
        }
        let (_, pts) = read(encode(&o, "EPSG:31287", PointCrs::Ecef, false).unwrap());
        let r = (pts[0].x.powi(2) + pts[0].y.powi(2) + pts[0].z.powi(2)).sqrt();
        assert!((6_360_000.0..6_370_000.0).contains(&r), "{r}");
    }

    #[test]
    fn empty_tile_is_a_valid_file() {
        let empty = TileOutput::default();
        let bytes = encode(&empty, "PROJCS[\"x\"]", PointCrs::Dataset, false).unwrap();
        assert!(bytes[179..227].iter().all(|b| *b == 0), "bounds not zeroed");
        let (header, pts) = read(bytes);
        assert_eq!(header.number_of_points(), 0);
        assert!(pts.is_empty());
        for crs in [PointCrs::Ecef, PointCrs::WebMercator] {
            let bytes = encode(&empty, "EPSG:31287", crs, true).unwrap();
            assert!(bytes[179..227].iter().all(|b| *b == 0), "{crs:?}");
            assert_eq!(read(bytes).0.number_of_points(), 0);
        }
    }
}
