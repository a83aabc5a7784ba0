//! Segmentation on real airborne data (`TREEON_REAL_DATA`, set by `make test` and CI to
//! `../shared/data/real`): regression guards at the levels `treeon segmentation-eval`
//! measured (docs/segmentation.md).

use std::path::PathBuf;

use treeon_tiles::eval::{chm_from_points, las_crs, match_nearest, read_las};
use treeon_tiles::raster::{RasterKind, RasterSource};
use treeon_tiles::segment::{SegmentationParams, segment};

fn real() -> Option<PathBuf> {
    // Unset and empty alike mean "no real data here" (a clone without ../shared).
    let Some(dir) = std::env::var_os("TREEON_REAL_DATA").filter(|d| !d.is_empty()) else {
        eprintln!(
            "TREEON_REAL_DATA not set: real-data checks skipped (the data: ../shared/data/real, see README)"
        );
        return None;
    };
    let dir = PathBuf::from(dir);
    assert!(
        dir.is_dir(),
        "TREEON_REAL_DATA={} is not a folder",
        dir.display()
    );
    Some(dir)
}

#[test]
fn mixed_conifer_lidar_tree_tops() {
    let Some(dir) = real() else { return };
    let (pts, ids) = read_las(&dir.join("mixedconifer/MixedConifer.laz"), Some("treeID")).unwrap();
    let ids = ids.unwrap();
    assert_eq!(pts.len(), 37_657);
    let mut tops = std::collections::BTreeMap::<u64, [f64; 3]>::new();
    for (p, id) in pts.iter().zip(&ids) {
        if id.is_finite() && *id > 0.0 && *id < 1e9 {
            let e = tops.entry(*id as u64).or_insert(*p);
            if p[2] > e[2] {
                *e = *p;
            }
        }
    }
    assert_eq!(tops.len(), 205);
    let truth: Vec<(f64, f64)> = tops
        .values()
        .filter(|p| p[2] >= 2.0)
        .map(|p| (p[0], p[1]))
        .collect();
    let chm = chm_from_points(&pts, 0.5);
    let det: Vec<(f64, f64)> = segment(&chm, &SegmentationParams::default(), 12.0)
        .iter()
        .map(|s| chm.cell_centre(s.apex.0, s.apex.1))
        .collect();
    let m = match_nearest(&det, &truth, 1.5).len() as f64;
    let (p, r) = (m / det.len() as f64, m / truth.len() as f64);
    let f1 = 2.0 * p * r / (p + r);
    assert!(
        p >= 0.85 && f1 >= 0.74,
        "precision {p:.3}, recall {r:.3}, F1 {f1:.3}"
    );
}

#[test]
fn pycrown_and_kootenay_chm_densities() {
    let Some(dir) = real() else { return };
    for (file, lo, hi) in [
        ("pycrown/CHM.tif", 60.0, 130.0),
        ("kootenay/kootenayCHM.tif", 140.0, 260.0),
    ] {
        let r = RasterSource::open("CHM", &dir.join(file), RasterKind::Heights).unwrap();
        let g = r.read_heights(r.bounds()).unwrap().unwrap();
        let ha = g.data.iter().filter(|v| v.is_finite()).count() as f64 * g.res_x * g.res_y / 1e4;
        let n = segment(&g, &SegmentationParams::default(), 12.0).len() as f64 / ha;
        assert!((lo..=hi).contains(&n), "{file}: {n:.0} detections/ha");
    }
}

#[test]
fn crops_past_the_orthophoto_take_the_colour_beside_them() {
    // kootenay's orthophoto has a nodata (0) corner, and trees near its edges: their crops
    // reach past it. No crop pixel may be nodata black (0, 0, 0) after the fill.
    let Some(dir) = real() else { return };
    let chm = dir.join("kootenay/kootenayCHM.tif");
    let mut config = treeon_tiles::DatasetConfig::new(
        "kootenay",
        &dir.join("kootenay/kootenayOrtho.tif"),
        &chm,
        &chm,
    );
    (config.dsm, config.dtm, config.chm) = (None, None, Some(chm.clone()));
    config.max_crown_radius_m = 6.0;
    let ds = treeon_tiles::Dataset::open(config).unwrap();
    let model = treeon_model::GeometricStandIn::default();
    let inputs = treeon_tiles::area_inputs(&ds, ds.bounds, &model).unwrap();
    let edge = ds.orthophoto.bounds();
    let past = inputs
        .iter()
        .filter(|(t, i)| {
            let e = f64::from(i.ortho_half_extent_m) * t.scale;
            t.x - e < edge.min_x
                || t.x + e > edge.max_x
                || t.y - e < edge.min_y
                || t.y + e > edge.max_y
        })
        .count();
    assert!(past >= 10, "only {past} crops reach past the orthophoto");
    for (t, i) in &inputs {
        let black = i.ortho.pixels().filter(|p| p.0 == [0, 0, 0]).count();
        assert_eq!(black, 0, "tree {}: {black} nodata pixels in its crop", t.id);
    }
}

/// pycrown's survey names its CRS by GeoTIFF keys (no WKT): NZGD2000 / New Zealand
/// Transverse Mercator, the CHM's.
#[test]
fn a_surveys_crs_from_its_geotiff_keys() {
    let Some(dir) = real() else { return };
    assert_eq!(
        las_crs(&dir.join("pycrown/POINTS.laz")).unwrap().as_deref(),
        Some("EPSG:2193")
    );
}
