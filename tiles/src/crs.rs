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

thread_local! {
    static CACHE: RefCell<HashMap<(String, String), Rc<Proj>>> = RefCell::new(HashMap::new());
}

fn crs_err(from: &str, to: &str, problem: impl ToString) -> TilesError {
    let short = |s: &str| s.chars().take(60).collect::<String>();
    TilesError::Crs {
        from: short(from),
        to: short(to),
        problem: problem.to_string(),
    }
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
            let p = Rc::new(Proj::new_known_crs(from, to, None).map_err(|e| crs_err(from, to, e))?);
            CACHE.with(|c| c.borrow_mut().insert(key, p.clone()));
            p
        }
    };
    f(&proj)
}

/// Transforms points in place from `from` to `to` (any CRS definition PROJ accepts: EPSG
/// codes, WKT, PROJJSON).
pub fn transform_points(from: &str, to: &str, points: &mut [(f64, f64)]) -> Result<(), TilesError> {
    if from == to {
        return Ok(());
    }
    with_proj(from, to, |p| {
        p.convert_array(points).map_err(|e| crs_err(from, to, e))?;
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
            .map_err(|e| crs_err(from, to, e))?;
        Ok(Bounds::new(w, s, e, n))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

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
    fn unknown_crs_is_an_error() {
        let err = transform_points("EPSG:999999", WEB_MERCATOR, &mut [(0.0, 0.0)]).unwrap_err();
        assert!(err.to_string().contains("EPSG:999999"), "{err}");
    }
}
