//! Inputs as GIS operators have them: VRT mosaics, Cloud-Optimised GeoTIFFs, an orthophoto
//! and a DTM in other CRSs and resolutions, a DSM without DTM — each made from a synthetic
//! region with GDAL's own tools and compared with the plain GeoTIFF result.

use std::path::{Path, PathBuf};
use std::process::Command;

use treeon_model::GeometricStandIn;
use treeon_synth::{GeneratedRegion, Layout, RegionSpec, generate_region};
use treeon_tiles::{Dataset, DatasetConfig, TileTree, TreeSelection, detect_trees};

fn gdal(tool: &str, args: &[&str]) {
    let out = Command::new(tool)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("{tool} (apt gdal-bin) must be installed: {e}"));
    assert!(
        out.status.success(),
        "{tool} {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn region(dir: &Path) -> GeneratedRegion {
    let spec = RegionSpec {
        size_m: 200.0,
        trees: 16,
        seed: 41,
        ..RegionSpec::demo()
    };
    generate_region(&spec, &dir.join("region")).unwrap()
}

fn config(ortho: &Path, dsm: &Path, dtm: Option<&Path>) -> DatasetConfig {
    let mut c = DatasetConfig::new("t", ortho, dsm, dtm.unwrap_or(dsm));
    c.dtm = dtm.map(Path::to_path_buf);
    c.trees = TreeSelection::All;
    c
}

fn trees(c: DatasetConfig) -> (Dataset, Vec<TileTree>) {
    let ds = Dataset::open(c).unwrap();
    let t = detect_trees(&ds, ds.bounds).unwrap();
    (ds, t)
}

/// The same tree found from two inputs: height and ground within `tol` metres.
fn assert_same_tree(a: &TileTree, b: &TileTree, tol: f64) {
    assert!(
        (a.height_m - b.height_m).abs() < tol,
        "tree {}: height {} vs {}",
        a.id,
        a.height_m,
        b.height_m
    );
    assert!(
        (a.ground_z - b.ground_z).abs() < tol,
        "tree {}: ground {} vs {}",
        a.id,
        a.ground_z,
        b.ground_z
    );
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn vrt_mosaic_and_cog_give_the_same_trees() {
    let tmp = tempfile::tempdir().unwrap();
    let r = region(tmp.path());
    let (_, base) = trees(config(&r.orthophoto, &r.dsm, Some(&r.dtm)));
    assert!(base.len() >= 10);

    // The DSM cut in two halves and mosaicked again by a VRT.
    let (west, east) = (tmp.path().join("w.tif"), tmp.path().join("e.tif"));
    gdal(
        "gdal_translate",
        &["-q", "-srcwin", "0", "0", "100", "200", s(&r.dsm), s(&west)],
    );
    gdal(
        "gdal_translate",
        &[
            "-q",
            "-srcwin",
            "100",
            "0",
            "100",
            "200",
            s(&r.dsm),
            s(&east),
        ],
    );
    let vrt = tmp.path().join("dsm.vrt");
    gdal("gdalbuildvrt", &["-q", s(&vrt), s(&west), s(&east)]);
    let (_, mosaic) = trees(config(&r.orthophoto, &vrt, Some(&r.dtm)));
    assert_eq!(mosaic, base);

    // GDAL virtual paths: the DSM inside a zip archive, read through /vsizip/.
    let zip = tmp.path().join("dsm.zip");
    let ok = Command::new("python3")
        .args([
            "-c",
            "import sys, zipfile; zipfile.ZipFile(sys.argv[1], 'w').write(sys.argv[2], 'dsm.tif')",
            s(&zip),
            s(&r.dsm),
        ])
        .status()
        .unwrap()
        .success();
    assert!(ok);
    let virtual_dsm = PathBuf::from(format!("/vsizip/{}/dsm.tif", zip.display()));
    let (_, zipped) = trees(config(&r.orthophoto, &virtual_dsm, Some(&r.dtm)));
    assert_eq!(zipped, base);

    // Cloud-Optimised GeoTIFFs for every raster.
    let cog = |p: &Path, name: &str| {
        let out = tmp.path().join(name);
        gdal("gdal_translate", &["-q", "-of", "COG", s(p), s(&out)]);
        out
    };
    let (o, d, t) = (
        cog(&r.orthophoto, "o.cog.tif"),
        cog(&r.dsm, "d.cog.tif"),
        cog(&r.dtm, "t.cog.tif"),
    );
    let (_, from_cog) = trees(config(&o, &d, Some(&t)));
    assert_eq!(from_cog, base);
}

#[test]
fn orthophoto_and_dtm_in_other_crs_and_resolution() {
    let tmp = tempfile::tempdir().unwrap();
    let r = region(tmp.path());
    let (ds0, base) = trees(config(&r.orthophoto, &r.dsm, Some(&r.dtm)));
    // The orthophoto in UTM 33N at 0.25 m, the DTM in UTM 33N at 2 m.
    let ortho_utm = tmp.path().join("ortho_utm.tif");
    gdal(
        "gdalwarp",
        &[
            "-q",
            "-t_srs",
            "EPSG:32633",
            "-tr",
            "0.25",
            "0.25",
            "-r",
            "bilinear",
            s(&r.orthophoto),
            s(&ortho_utm),
        ],
    );
    let dtm_utm = tmp.path().join("dtm_utm.tif");
    gdal(
        "gdalwarp",
        &[
            "-q",
            "-t_srs",
            "EPSG:32633",
            "-tr",
            "2",
            "2",
            "-r",
            "bilinear",
            s(&r.dtm),
            s(&dtm_utm),
        ],
    );
    let (ds, warped) = trees(config(&ortho_utm, &r.dsm, Some(&dtm_utm)));
    assert!(ds.orthophoto.foreign_crs);
    // The common extent shrinks a little (the warped rasters' edges), the trees stay.
    let inner: Vec<_> = base
        .iter()
        .filter(|t| ds.bounds.expand(-15.0).contains(t.x, t.y))
        .collect();
    assert!(inner.len() >= 8);
    for t in inner {
        let w = warped
            .iter()
            .find(|w| w.id == t.id)
            .unwrap_or_else(|| panic!("tree {} lost", t.id));
        assert_same_tree(w, t, 0.5);
    }
    // Crops of a reprojected orthophoto look like the original's.
    let model = GeometricStandIn::default();
    let tile = {
        let t = base
            .iter()
            .find(|t| ds.bounds.expand(-30.0).contains(t.x, t.y))
            .unwrap();
        let mut m = [(t.x, t.y)];
        treeon_tiles::crs::transform_points(&ds.wkt, treeon_tiles::crs::WEB_MERCATOR, &mut m)
            .unwrap();
        treeon_tiles::TileId::containing(19, m[0].0, m[0].1).unwrap()
    };
    let a = treeon_tiles::compute_tile(&ds0, tile, &model).unwrap();
    let b = treeon_tiles::compute_tile(&ds, tile, &model).unwrap();
    assert_eq!(a.trees.len(), b.trees.len());
    let mean = |o: &treeon_tiles::TileOutput| {
        let c: Vec<f64> = o
            .clouds
            .iter()
            .flat_map(|c| c.colours.iter().map(|p| p[1] as f64))
            .collect();
        c.iter().sum::<f64>() / c.len() as f64
    };
    assert!(
        (mean(&a) - mean(&b)).abs() < 6.0,
        "green {} vs {}",
        mean(&a),
        mean(&b)
    );
}

#[test]
fn dsm_alone_estimates_the_ground() {
    let tmp = tempfile::tempdir().unwrap();
    let r = region(tmp.path());
    let (_, base) = trees(config(&r.orthophoto, &r.dsm, Some(&r.dtm)));
    let (ds, alone) = trees(config(&r.orthophoto, &r.dsm, None));
    assert!(matches!(
        ds.heights,
        treeon_tiles::dataset::Heights::Surface { .. }
    ));
    // Isolated trees are found with about the same height and ground.
    let mut matched = 0;
    for gt in r.trees.iter().filter(|t| t.layout == Layout::Isolated) {
        let near = |list: &[TileTree]| {
            list.iter()
                .min_by(|a, b| {
                    let d = |t: &TileTree| (t.x - gt.apex[0]).hypot(t.y - gt.apex[1]);
                    d(a).total_cmp(&d(b))
                })
                .cloned()
        };
        let (Some(a), Some(b)) = (near(&base), near(&alone)) else {
            continue;
        };
        if a.id == b.id {
            matched += 1;
            assert_same_tree(&a, &b, 1.0);
        }
    }
    assert!(matched >= 5, "{matched} isolated trees matched");
}
