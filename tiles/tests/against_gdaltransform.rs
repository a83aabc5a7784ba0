//! Tile math and CRS transforms checked against GDAL's command-line `gdaltransform`
//! (an independent program over the same PROJ database), for a few tiles over the demo
//! region and a UTM dataset.

use std::io::Write;
use std::process::{Command, Stdio};

use treeon_tiles::TileId;
use treeon_tiles::crs::{WEB_MERCATOR, WGS84, transform_points};

fn gdaltransform(from: &str, to: &str, pts: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let mut child = Command::new("gdaltransform")
        .args(["-s_srs", from, "-t_srs", to, "-output_xy"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("gdaltransform (apt gdal-bin) must be installed: `make test` installs it");
    let mut input = String::new();
    for (x, y) in pts {
        input.push_str(&format!("{x:.9} {y:.9}\n"));
    }
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|s| s.parse().unwrap()).collect();
            (v[0], v[1])
        })
        .collect()
}

fn corners(t: TileId) -> Vec<(f64, f64)> {
    let b = t.mercator_bounds();
    vec![
        (b.min_x, b.min_y),
        (b.max_x, b.min_y),
        (b.min_x, b.max_y),
        (b.max_x, b.max_y),
    ]
}

#[test]
fn tile_corners_to_lonlat_match_gdaltransform() {
    for t in [
        TileId::new(18, 143_137, 90_501).unwrap(),
        TileId::new(15, 17_892, 11_312).unwrap(),
        TileId::new(3, 4, 2).unwrap(),
    ] {
        let reference = gdaltransform(WEB_MERCATOR, WGS84, &corners(t));
        let ll = t.lonlat_bounds();
        let ours = [
            (ll.min_x, ll.min_y),
            (ll.max_x, ll.min_y),
            (ll.min_x, ll.max_y),
            (ll.max_x, ll.max_y),
        ];
        for (a, b) in ours.iter().zip(&reference) {
            assert!(
                (a.0 - b.0).abs() < 1e-9 && (a.1 - b.1).abs() < 1e-9,
                "{t}: ours {a:?}, gdaltransform {b:?}"
            );
        }
    }
}

#[test]
fn tile_corners_to_dataset_crs_match_gdaltransform() {
    for (crs, t) in [
        ("EPSG:31287", TileId::new(18, 143_137, 90_501).unwrap()),
        ("EPSG:31287", TileId::new(16, 35_784, 22_625).unwrap()),
        ("EPSG:32633", TileId::new(17, 71_568, 45_250).unwrap()),
        ("EPSG:2193", TileId::new(17, 129_140, 81_300).unwrap()),
    ] {
        let reference = gdaltransform(WEB_MERCATOR, crs, &corners(t));
        let mut ours = corners(t);
        transform_points(WEB_MERCATOR, crs, &mut ours).unwrap();
        for (a, b) in ours.iter().zip(&reference) {
            // gdaltransform prints 8 decimals of a metre.
            assert!(
                (a.0 - b.0).abs() < 1e-6 && (a.1 - b.1).abs() < 1e-6,
                "{crs} {t}: ours {a:?}, gdaltransform {b:?}"
            );
        }
        // And back.
        let back_ref = gdaltransform(crs, WEB_MERCATOR, &reference);
        let mut back = ours.clone();
        transform_points(crs, WEB_MERCATOR, &mut back).unwrap();
        for (a, b) in back.iter().zip(&back_ref) {
            assert!(
                (a.0 - b.0).abs() < 1e-6 && (a.1 - b.1).abs() < 1e-6,
                "{crs} {t} inverse: ours {a:?}, gdaltransform {b:?}"
            );
        }
    }
}

#[test]
fn tile_ownership_agrees_with_gdaltransform_positions() {
    // Points in the dataset CRS → mercator by gdaltransform → the owning tile by our math;
    // our own transform must give the same tile.
    let pts: Vec<(f64, f64)> = (0..25)
        .map(|i| (638_500.0 + 20.0 * i as f64, 523_700.0 + 19.0 * i as f64))
        .collect();
    let reference = gdaltransform("EPSG:31287", WEB_MERCATOR, &pts);
    let mut ours = pts.clone();
    transform_points("EPSG:31287", WEB_MERCATOR, &mut ours).unwrap();
    for (a, b) in ours.iter().zip(&reference) {
        assert_eq!(
            TileId::containing(19, a.0, a.1),
            TileId::containing(19, b.0, b.1)
        );
    }
}
