//! CRS transformations through PROJ.
//!
//! `proj::Proj` objects are neither `Send` nor cheap to build (a database lookup picks the
//! operation), so each thread keeps its own, built once per (source, target) pair.
//! Coordinates are always in the traditional GIS order: easting/longitude first.

use std::cell::RefCell;
use std::collections::HashMap;
use std::rc::Rc;

use proj::Proj;

use crate::{Bounds, TilesError};

/// Web mercator, the CRS of XYZ tiles.
pub const WEB_MERCATOR: &str = "EPSG:3857";
/// WGS84 longitude/latitude.
pub const WGS84: &str = "EPSG:4326";
/// WGS84 earth-centred, earth-fixed cartesian metres (the CRS of 3D Tiles).
pub const ECEF: &str = "EPSG:4978";

/// WGS84 semi-major axis, metres.
const WGS84_A: f64 = 6_378_137.0;
/// WGS84 flattening.
const WGS84_F: f64 = 1.0 / 298.257_223_563;

thread_local! {
    static CACHE: RefCell<HashMap<(String, String), Rc<Proj>>> = RefCell::new(HashMap::new());
}

fn crs_err(from: &str, to: &str, problem: impl ToString) -> TilesError {
    TilesError::Crs {
        from: short(from),
        to: short(to),
        problem: problem.to_string(),
    }
}

/// PROJ's (or GDAL's) error `source` on the transformation `from` -> `to`, kept as the source.
fn proj_err(
    from: &str,
    to: &str,
    source: impl Into<Box<dyn std::error::Error + Send + Sync>>,
) -> TilesError {
    TilesError::Proj {
        from: short(from),
        to: short(to),
        source: source.into(),
    }
}

/// A CRS definition cut to 60 characters for messages (a WKT runs to kilobytes).
fn short(s: &str) -> String {
    s.chars().take(60).collect()
}

fn with_proj<T>(
    from: &str,
    to: &str,
    f: impl FnOnce(&Proj) -> Result<T, TilesError>,
) -> Result<T, TilesError> {
    let key = (from.to_owned(), to.to_owned());
    let proj = CACHE.with(|c| c.borrow().get(&key).cloned());
    let proj = match proj {
        Some(p) => p,
        None => {
            let p =
                Rc::new(Proj::new_known_crs(from, to, None).map_err(|e| proj_err(from, to, e))?);
            CACHE.with(|c| c.borrow_mut().insert(key, p.clone()));
            p
        }
    };
    f(&proj)
}

/// Builds this thread's transformers between `crs` and WGS84 and web mercator, both ways
/// (the ones tiles and subtrees use). Each is cached per thread and costs tens of
/// milliseconds to build (PROJ's search for the operation): a thread warmed here answers
/// its first request without that.
pub fn warm(crs: &str) -> Result<(), TilesError> {
    for other in [WGS84, WEB_MERCATOR] {
        if crs != other {
            with_proj(crs, other, |_| Ok(()))?;
            with_proj(other, crs, |_| Ok(()))?;
        }
    }
    Ok(())
}

/// Transforms points in place from `from` to `to` (any CRS definition PROJ accepts: EPSG
/// codes, WKT, PROJJSON).
pub fn transform_points(from: &str, to: &str, points: &mut [(f64, f64)]) -> Result<(), TilesError> {
    if from == to {
        return Ok(());
    }
    with_proj(from, to, |p| {
        p.convert_array(points).map_err(|e| proj_err(from, to, e))?;
        if points
            .iter()
            .any(|(x, y)| !(x.is_finite() && y.is_finite()))
        {
            return Err(crs_err(from, to, "a point fell outside the target CRS"));
        }
        Ok(())
    })
}

/// The bounds in `to` of a rectangle in `from`, its edges densified by 21 points each so
/// curved edges are enclosed.
pub fn transform_bounds(from: &str, to: &str, b: Bounds) -> Result<Bounds, TilesError> {
    if from == to {
        return Ok(b);
    }
    with_proj(from, to, |p| {
        let [w, s, e, n] = p
            .transform_bounds(b.min_x, b.min_y, b.max_x, b.max_y, 21)
            .map_err(|e| proj_err(from, to, e))?;
        Ok(Bounds::new(w, s, e, n))
    })
}

/// The scale factor of the projected CRS `crs` at (`x`, `y`) in it: how many metres of
/// its plane one metre on the ground becomes there (web mercator at 48.6° N: 1.51, UTM on
/// its central meridian: 0.9996) — the quantity PROJ's `proj_factors` reports, the
/// geometric mean of its meridional scale h and parallel scale k (equal in the conformal
/// CRSs maps use; an equal-area CRS's anisotropy is ignored). Computed as `proj_factors`
/// computes it for most projections, by central differences of the projection (here
/// PROJ's own transform from WGS84 longitude/latitude), over the WGS84 ellipsoid's radii of
/// curvature: h = |∂(x, y)/∂φ| / M, k = |∂(x, y)/∂λ| / (N cos φ). (`proj_factors` itself is
/// not in the `proj` crate, and its raw binding would need `unsafe`, which this workspace
/// forbids.) Multiply by the CRS's units per metre for map units.
pub fn scale_factor(crs: &str, x: f64, y: f64) -> Result<f64, TilesError> {
    let mut centre = [(x, y)];
    transform_points(crs, WGS84, &mut centre)?;
    let (lon, lat) = centre[0];
    // 1e-5° (about a metre): well inside the projection's smooth part, far above rounding.
    let d = 1e-5;
    let mut p = [
        (lon - d, lat),
        (lon + d, lat),
        (lon, lat - d),
        (lon, lat + d),
    ];
    transform_points(WGS84, crs, &mut p)?;
    let rad = d.to_radians() * 2.0;
    let along =
        |a: (f64, f64), b: (f64, f64)| ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt() / rad;
    let (d_lambda, d_phi) = (along(p[0], p[1]), along(p[2], p[3]));
    let phi = lat.to_radians();
    let e2 = WGS84_F * (2.0 - WGS84_F);
    let w = (1.0 - e2 * phi.sin().powi(2)).sqrt();
    let n = WGS84_A / w;
    let m = WGS84_A * (1.0 - e2) / w.powi(3);
    let (h, k) = (d_phi / m, d_lambda / (n * phi.cos()));
    let scale = (h * k).sqrt();
    if scale.is_finite() && scale > 0.0 {
        Ok(scale)
    } else {
        Err(crs_err(
            crs,
            "its scale factor",
            format!("no finite scale at ({x}, {y})"),
        ))
    }
}

/// WGS84 geodetic (longitude and latitude in degrees, height above the ellipsoid in metres)
/// to ECEF (EPSG:4978) metres.
///
/// Written out rather than asked of PROJ: `proj::Proj::convert` carries only two
/// coordinates, and the 3D `proj_trans` of proj-sys would need `unsafe`, which this
/// workspace forbids. The closed form is exact (no iteration): with the prime-vertical
/// radius of curvature N = a / √(1 − e² sin² φ),
/// X = (N + h) cos φ cos λ, Y = (N + h) cos φ sin λ, Z = (N (1 − e²) + h) sin φ.
pub fn geodetic_to_ecef(lon_deg: f64, lat_deg: f64, h: f64) -> [f64; 3] {
    let e2 = WGS84_F * (2.0 - WGS84_F);
    let (sin_lat, cos_lat) = lat_deg.to_radians().sin_cos();
    let (sin_lon, cos_lon) = lon_deg.to_radians().sin_cos();
    let n = WGS84_A / (1.0 - e2 * sin_lat * sin_lat).sqrt();
    [
        (n + h) * cos_lat * cos_lon,
        (n + h) * cos_lat * sin_lon,
        (n * (1.0 - e2) + h) * sin_lat,
    ]
}

/// Points (x, y in `from`, z a height in metres) to ECEF: x, y through PROJ to WGS84
/// longitude/latitude, then [`geodetic_to_ecef`] with z taken as the height above the
/// ellipsoid. No vertical datum shift is applied: a raster's orthometric heights land off
/// the ellipsoid by the local geoid undulation (about 45–50 m in Austria).
pub fn to_ecef(from: &str, points: &[[f64; 3]]) -> Result<Vec<[f64; 3]>, TilesError> {
    let mut ll: Vec<(f64, f64)> = points.iter().map(|p| (p[0], p[1])).collect();
    transform_points(from, WGS84, &mut ll)?;
    Ok(ll
        .iter()
        .zip(points)
        .map(|(&(lon, lat), p)| geodetic_to_ecef(lon, lat, p[2]))
        .collect())
}

/// Side of the cells of [`to_ecef_local`], metres of the source CRS.
pub const LOCAL_CELL_M: f64 = 16.0;

/// [`to_ecef`] by local maps: ECEF is `G(x, y) + z · n(x, y)` exactly (the ellipsoid
/// point under (x, y) plus the height along the normal there); the points are grouped in
/// cells of [`LOCAL_CELL_M`] (source CRS), and in each cell `G` and `n` are taken exactly
/// (PROJ + the closed form) at the cell centre, with their derivatives by central
/// differences (±half a cell in x and y), and extended linearly. PROJ sees 5 points per
/// cell instead of every point. The error, from the curvature of `G` and `n` over at most
/// ~11 m, stays under 0.05 mm (checked against [`to_ecef`] by a test), far below the glb's
/// quantization step. For clouds: many points close together.
pub fn to_ecef_local(from: &str, points: &[[f64; 3]]) -> Result<Vec<[f64; 3]>, TilesError> {
    let h = LOCAL_CELL_M / 2.0;
    let mut cells: std::collections::HashMap<(i64, i64), usize> = Default::default();
    let mut centres: Vec<(f64, f64)> = Vec::new();
    let mut which = Vec::with_capacity(points.len());
    // Successive points mostly share a cell (a tree spans a few): the last one's index
    // saves most of the map lookups.
    let mut last: Option<((i64, i64), usize)> = None;
    for p in points {
        let c = (
            (p[0] / LOCAL_CELL_M).floor() as i64,
            (p[1] / LOCAL_CELL_M).floor() as i64,
        );
        let i = match last {
            Some((k, i)) if k == c => i,
            _ => {
                let i = *cells.entry(c).or_insert_with(|| {
                    centres.push((
                        (c.0 as f64 + 0.5) * LOCAL_CELL_M,
                        (c.1 as f64 + 0.5) * LOCAL_CELL_M,
                    ));
                    centres.len() - 1
                });
                last = Some((c, i));
                i
            }
        };
        which.push(i);
    }
    // Each centre and its four neighbours, to lon/lat.
    let mut probes = Vec::with_capacity(centres.len() * 5);
    for &(x, y) in &centres {
        probes.extend([(x, y), (x + h, y), (x - h, y), (x, y + h), (x, y - h)]);
    }
    transform_points(from, WGS84, &mut probes)?;
    type Map = [[f64; 3]; 6]; // G, dG/dx, dG/dy, n, dn/dx, dn/dy
    let maps: Vec<Map> = probes
        .chunks_exact(5)
        .map(|ll| {
            let g: Vec<[f64; 3]> = ll
                .iter()
                .map(|&(lon, lat)| geodetic_to_ecef(lon, lat, 0.0))
                .collect();
            let n: Vec<[f64; 3]> = ll
                .iter()
                .zip(&g)
                .map(|(&(lon, lat), g)| {
                    let up = geodetic_to_ecef(lon, lat, 1.0);
                    [0, 1, 2].map(|k| up[k] - g[k])
                })
                .collect();
            let d = |v: &[[f64; 3]], a: usize, b: usize| {
                [0, 1, 2].map(|k| (v[a][k] - v[b][k]) / (2.0 * h))
            };
            [
                g[0],
                d(&g, 1, 2),
                d(&g, 3, 4),
                n[0],
                d(&n, 1, 2),
                d(&n, 3, 4),
            ]
        })
        .collect();
    Ok(points
        .iter()
        .zip(&which)
        .map(|(p, &i)| {
            let [g, gx, gy, n, nx, ny] = &maps[i];
            let (u, v, z) = (p[0] - centres[i].0, p[1] - centres[i].1, p[2]);
            [0, 1, 2].map(|k| g[k] + gx[k] * u + gy[k] * v + z * (n[k] + nx[k] * u + ny[k] * v))
        })
        .collect())
}

/// The CRS that point coordinates are written in.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum PointCrs {
    /// The dataset's own CRS (x, y as in its rasters, z the raster heights).
    #[default]
    Dataset,
    /// EPSG:4978, WGS84 earth-centred earth-fixed (see [`to_ecef`] for the heights).
    Ecef,
    /// EPSG:3857, web mercator x, y; z the raster heights.
    WebMercator,
}

impl PointCrs {
    /// `dataset`, `4978` or `3857` (also with an `EPSG:` prefix).
    pub fn parse(s: &str) -> Option<Self> {
        match s.strip_prefix("EPSG:").unwrap_or(s) {
            "dataset" => Some(Self::Dataset),
            "4978" => Some(Self::Ecef),
            "3857" => Some(Self::WebMercator),
            _ => None,
        }
    }

    /// The points (dataset CRS) in this CRS.
    pub fn transform(
        self,
        dataset_wkt: &str,
        points: Vec<[f64; 3]>,
    ) -> Result<Vec<[f64; 3]>, TilesError> {
        match self {
            Self::Dataset => Ok(points),
            Self::Ecef => to_ecef(dataset_wkt, &points),
            Self::WebMercator => {
                let mut xy: Vec<(f64, f64)> = points.iter().map(|p| (p[0], p[1])).collect();
                transform_points(dataset_wkt, WEB_MERCATOR, &mut xy)?;
                Ok(xy
                    .iter()
                    .zip(&points)
                    .map(|(&(x, y), p)| [x, y, p[2]])
                    .collect())
            }
        }
    }

    /// The WKT of this CRS.
    pub fn wkt(self, dataset_wkt: &str) -> Result<String, TilesError> {
        match self {
            Self::Dataset => Ok(dataset_wkt.to_owned()),
            Self::Ecef => epsg_wkt(4978),
            Self::WebMercator => epsg_wkt(3857),
        }
    }
}

/// The WKT of an EPSG CRS, as GDAL writes it (for LAS WKT records).
pub fn epsg_wkt(code: u32) -> Result<String, TilesError> {
    let name = format!("EPSG:{code}");
    gdal::spatial_ref::SpatialRef::from_epsg(code)
        .and_then(|s| s.to_wkt())
        .map_err(|e| proj_err(&name, "WKT", e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warm_builds_a_threads_transformers() {
        std::thread::spawn(|| {
            warm("EPSG:31287").unwrap();
            assert_eq!(CACHE.with(|c| c.borrow().len()), 4);
            // WGS84 itself: only to and from web mercator.
            warm(WGS84).unwrap();
            assert_eq!(CACHE.with(|c| c.borrow().len()), 6);
            assert!(warm("EPSG:999999").is_err());
        })
        .join()
        .unwrap();
    }

    /// What a thread's first transformations cost (docs/benchmarks.md, "Threads warmed at
    /// startup"): `cargo test -p treeon-tiles --lib proj_set_up_cost -- --ignored
    /// --nocapture`. A measurement, not a check: it asserts nothing about time.
    #[test]
    #[ignore]
    fn proj_set_up_cost() {
        let wkt = epsg_wkt(31287).unwrap();
        for _ in 0..3 {
            let wkt = wkt.clone();
            std::thread::spawn(move || {
                let b = Bounds::new(16.5, 48.5, 16.6, 48.6);
                let timed = |f: &dyn Fn()| {
                    let t = std::time::Instant::now();
                    f();
                    t.elapsed()
                };
                let bounds = || {
                    transform_bounds(WGS84, &wkt, b).unwrap();
                };
                let scale = || {
                    scale_factor(&wkt, 600_000.0, 400_000.0).unwrap();
                };
                let (b1, b2) = (timed(&bounds), timed(&bounds));
                let (s1, s2) = (timed(&scale), timed(&scale));
                eprintln!("fresh thread: transform_bounds {b1:?} then {b2:?}; scale_factor {s1:?} then {s2:?}");
            })
            .join()
            .unwrap();
        }
    }

    #[test]
    fn identity_and_round_trip() {
        let mut pts = vec![(638_750.0, 523_950.0)];
        transform_points("EPSG:31287", "EPSG:31287", &mut pts).unwrap();
        assert_eq!(pts[0], (638_750.0, 523_950.0));
        transform_points("EPSG:31287", WEB_MERCATOR, &mut pts).unwrap();
        // gdaltransform -s_srs EPSG:31287 -t_srs EPSG:3857 -output_xy: 1844462.66805525 6202196.08489367
        assert!(
            (pts[0].0 - 1_844_462.668_055).abs() < 1e-4
                && (pts[0].1 - 6_202_196.084_894).abs() < 1e-4,
            "{pts:?}"
        );
        transform_points(WEB_MERCATOR, "EPSG:31287", &mut pts).unwrap();
        // The inverse Helmert is not an exact inverse: millimetres.
        assert!(
            (pts[0].0 - 638_750.0).abs() < 1e-3 && (pts[0].1 - 523_950.0).abs() < 1e-3,
            "{pts:?}"
        );
    }

    #[test]
    fn bounds_enclose_transformed_corners() {
        let b = Bounds::new(638_500.0, 523_700.0, 639_000.0, 524_200.0);
        let m = transform_bounds("EPSG:31287", WEB_MERCATOR, b).unwrap();
        let mut corners = vec![
            (b.min_x, b.min_y),
            (b.max_x, b.min_y),
            (b.min_x, b.max_y),
            (b.max_x, b.max_y),
        ];
        transform_points("EPSG:31287", WEB_MERCATOR, &mut corners).unwrap();
        for (x, y) in corners {
            assert!(m.expand(1e-6).contains(x, y));
        }
    }

    #[test]
    fn local_ecef_matches_the_exact_transform() {
        // A tree's worth of points: 30 m across, 0–40 m up, at 200–400 m heights, in the
        // demo's CRS (Austria Lambert) and in UTM; cells cut across by the points.
        for (crs, x0, y0) in [
            ("EPSG:31287", 600_123.4, 400_987.6),
            ("EPSG:32633", 612_345.6, 5_380_123.4),
        ] {
            let mut pts = Vec::new();
            for i in 0..4000 {
                // Four trees side by side, each of its own ground height.
                let f = i as f64;
                pts.push([
                    x0 + (f * 7.31) % 30.0 - 15.0 + (i % 4) as f64 * 40.0,
                    y0 + (f * 3.17) % 30.0 - 15.0,
                    // Ground 180–400 m by tree, crowns up to 45 m above it.
                    180.0 + (i % 4) as f64 * 70.0 + (f * 11.3) % 45.0,
                ]);
            }
            let exact = to_ecef(crs, &pts).unwrap();
            let local = to_ecef_local(crs, &pts).unwrap();
            let worst = exact
                .iter()
                .zip(&local)
                .map(|(a, b)| (0..3).map(|k| (a[k] - b[k]).abs()).fold(0.0, f64::max))
                .fold(0.0, f64::max);
            assert!(worst < 5e-5, "{crs}: {worst} m");
        }
        assert!(to_ecef_local("EPSG:31287", &[]).unwrap().is_empty());
    }

    #[test]
    fn ecef_matches_proj() {
        // pyproj 3.7, Transformer.from_crs(4979, 4978, always_xy=True).transform(lon, lat, h).
        for (ll, want) in [
            (
                [16.57, 48.57, 200.0],
                [4_052_935.610_558, 1_205_922.234_575, 4_759_201.884_980],
            ),
            ([0.0, 0.0, 0.0], [6_378_137.0, 0.0, 0.0]),
            (
                [-122.4194, 37.7749, 15.0],
                [-2_706_181.202_951, -4_261_069.497_794, 3_885_734.678_436],
            ),
            (
                [151.2093, -33.8688, 58.0],
                [-4_646_093.477_288, 2_553_229.535_817, -3_534_404.710_910],
            ),
            ([0.0, 90.0, 0.0], [0.0, 0.0, 6_356_752.314_245]),
        ] {
            let got = geodetic_to_ecef(ll[0], ll[1], ll[2]);
            for i in 0..3 {
                assert!(
                    (got[i] - want[i]).abs() < 1e-5,
                    "{ll:?}: {got:?} vs {want:?}"
                );
            }
        }
    }

    #[test]
    fn dataset_points_to_ecef() {
        // The demo region's CRS: through PROJ to lon/lat, then the closed form.
        let mut ll = vec![(638_750.0, 523_950.0)];
        transform_points("EPSG:31287", WGS84, &mut ll).unwrap();
        let want = geodetic_to_ecef(ll[0].0, ll[0].1, 250.0);
        let got = to_ecef("EPSG:31287", &[[638_750.0, 523_950.0, 250.0]]).unwrap();
        assert_eq!(got[0], want);
        let r = (want[0].powi(2) + want[1].powi(2) + want[2].powi(2)).sqrt();
        assert!((6_360_000.0..6_370_000.0).contains(&r), "{r}");
    }

    #[test]
    fn epsg_wkts() {
        assert!(epsg_wkt(4978).unwrap().contains("WGS 84"));
        assert!(epsg_wkt(3857).unwrap().contains("Pseudo-Mercator"));
        assert!(epsg_wkt(999_999).is_err());
    }

    /// Web mercator is about 1/cos φ too large; UTM is 0.9996 on its central meridian and
    /// grows away from it; a national Lambert is close to 1. Reference values from
    /// `proj_factors` (pyproj 3.7, `Proj(crs).get_factors(lon, lat)`, h = k for all three):
    /// EPSG:3857 at 16.5° E 48.6° N 1.512146 (PROJ takes web mercator's factors on its
    /// sphere; against the WGS84 ellipsoid, what ground metres are, h and k differ by
    /// 0.3 % and their mean is 0.03 % smaller), EPSG:32633 at 15° E 0.999600 and at 18° E
    /// 1.000201, EPSG:31287 at 16.566° E 48.572° N 0.999832.
    #[test]
    fn scale_factors_are_projs() {
        let at = |crs: &str, lon: f64, lat: f64| {
            let mut p = [(lon, lat)];
            transform_points(WGS84, crs, &mut p).unwrap();
            scale_factor(crs, p[0].0, p[0].1).unwrap()
        };
        let k = at(WEB_MERCATOR, 16.5, 48.6);
        let (s2, c) = (
            48.6f64.to_radians().sin().powi(2),
            48.6f64.to_radians().cos(),
        );
        let e2 = WGS84_F * (2.0 - WGS84_F);
        let exact =
            ((1.0 - e2 * s2).sqrt() / c * (1.0 - e2 * s2).powf(1.5) / ((1.0 - e2) * c)).sqrt();
        assert!((k - exact).abs() < 1e-6, "{k} against {exact}");
        assert!((k / 1.512146 - 1.0).abs() < 5e-4, "{k}");
        assert!((at("EPSG:32633", 15.0, 48.6) - 0.999600).abs() < 2e-6);
        assert!((at("EPSG:32633", 18.0, 48.6) - 1.000201).abs() < 2e-6);
        assert!((at("EPSG:31287", 16.566, 48.572) - 0.999832).abs() < 2e-5);
    }

    #[test]
    fn unknown_crs_is_an_error() {
        let err = transform_points("EPSG:999999", WEB_MERCATOR, &mut [(0.0, 0.0)]).unwrap_err();
        assert!(err.to_string().contains("EPSG:999999"), "{err}");
    }
}
