//! The 3D Tiles tileset (explicit) and content of a synthetic region: the quadtree's
//! invariants, the levels of detail above the leaves, every tree of the region inside
//! exactly one leaf's content, and each leaf's points inside its bounding region.

use std::collections::HashSet;

use serde_json::Value;
use treeon_model::GeometricStandIn;
use treeon_synth::{RegionSpec, generate_region};
use treeon_tiles::crs::{self, WEB_MERCATOR, WGS84};
use treeon_tiles::{Dataset, DatasetConfig, TileId, TreeSelection, compute_tile, glb, tileset};

fn region(z: u8) -> (tempfile::TempDir, Dataset) {
    let tmp = tempfile::tempdir().unwrap();
    let spec = RegionSpec {
        size_m: 200.0,
        trees: 14,
        seed: 5,
        ..RegionSpec::demo()
    };
    let region = generate_region(&spec, &tmp.path().join("r")).unwrap();
    let mut cfg = DatasetConfig::new("t", &region.orthophoto, &region.dsm, &region.dtm);
    cfg.trees = TreeSelection::All;
    cfg.tileset_zoom = Some(z);
    (tmp, Dataset::open(cfg).unwrap())
}

fn region_of(node: &Value) -> [f64; 6] {
    let r = node["boundingVolume"]["region"].as_array().unwrap();
    [0, 1, 2, 3, 4, 5].map(|i| r[i].as_f64().unwrap())
}

/// Walks the tree checking containment and errors; returns the leaves' tiles.
fn walk(node: &Value, z: u8, x: u32, y: u32, leaves: &mut Vec<(TileId, [f64; 6])>) {
    let r = region_of(node);
    assert!(r[0] < r[2] && r[1] < r[3] && r[4] < r[5], "{r:?}");
    assert_eq!(node["refine"], "REPLACE");
    let err = node["geometricError"].as_f64().unwrap();
    // Content at the leaves (zoom 19) and the two levels of detail above them, each its own
    // XYZ tile, with its point spacing as the error.
    if z >= 17 {
        assert_eq!(node["content"]["uri"], format!("trees/{z}/{x}/{y}.glb"));
        assert_eq!(err, 0.4 * f64::from(1u32 << (19 - z)));
    } else {
        assert!(node.get("content").is_none());
        assert!(err > 1.6);
    }
    match node.get("children") {
        None => {
            assert_eq!(z, 19, "the leaves are at the tileset zoom");
            leaves.push((TileId { z, x, y }, r));
        }
        Some(children) => {
            let children = children.as_array().unwrap();
            assert!((1..=4).contains(&children.len()));
            for c in children {
                let cr = region_of(c);
                assert!(
                    r[0] <= cr[0] && r[1] <= cr[1] && r[2] >= cr[2] && r[3] >= cr[3],
                    "child region {cr:?} outside {r:?}"
                );
                assert!(r[4] <= cr[4] && r[5] >= cr[5]);
                assert!(c["geometricError"].as_f64().unwrap() < err);
                // The child is one of the four XYZ children of this tile.
                let uri_tile = first_leaf(c);
                let shift = uri_tile.z - (z + 1);
                let (cx, cy) = (uri_tile.x >> shift, uri_tile.y >> shift);
                assert_eq!((cx / 2, cy / 2), (x, y));
                walk(c, z + 1, cx, cy, leaves);
            }
        }
    }
}

fn first_leaf(node: &Value) -> TileId {
    match node.get("children") {
        Some(c) => first_leaf(&c[0]),
        None => tileset::parse_content_uri(node["content"]["uri"].as_str().unwrap()).unwrap(),
    }
}

#[test]
fn levels_of_detail_nest_and_keep_every_tree() {
    use treeon_tiles::lod::{LodSpec, LodTile};
    let (_tmp, ds) = region(19);
    let spec = LodSpec::of(&ds);
    assert_eq!((spec.leaf_zoom, spec.levels, spec.spacing_m), (19, 2, 0.4));
    let ts = tileset::tileset(&ds, "v1").unwrap();
    let model = GeometricStandIn::default();
    let leaves: Vec<TileId> = tileset::content_tiles(&ts)
        .into_iter()
        .filter(|t| t.z == 19)
        .collect();
    let lods: Vec<LodTile> = leaves
        .iter()
        .map(|&t| LodTile::from_output(&compute_tile(&ds, t, &model).unwrap(), &spec))
        .collect();
    let trees: usize = lods.iter().map(|l| l.trees.len()).sum();
    assert!(trees >= 5, "{trees}");
    // Every level keeps every tree, with fewer points per level up.
    let mut last = usize::MAX;
    for level in 0..=2 {
        let out = LodTile::output(&lods, level, None);
        assert_eq!(out.trees.len(), trees, "level {level}");
        assert!(out.point_count() < last);
        last = out.point_count();
        let bytes = glb::encode(&out, &ds.wkt).unwrap();
        assert_eq!(&bytes[0..4], b"glTF");
    }
    // The level-of-detail tiles survive the cache's bytes.
    for l in &lods {
        assert_eq!(
            &LodTile::from_bytes(&l.to_bytes()).unwrap().trees.len(),
            &l.trees.len()
        );
    }
}

#[test]
fn tileset_quadtree_and_content() {
    let (_tmp, ds) = region(19);
    let ts = tileset::tileset(&ds, "v1").unwrap();
    assert_eq!(ts["asset"]["version"], "1.1");
    assert_eq!(ts["asset"]["tilesetVersion"], "v1");
    let root = &ts["root"];
    assert!(ts["geometricError"].as_f64().unwrap() > root["geometricError"].as_f64().unwrap());
    let top = first_leaf(root);
    // The root is the deepest tile holding every leaf: find its zoom by walking.
    let mut leaves = Vec::new();
    let depth = {
        let mut d = 0;
        let mut n = root;
        while let Some(c) = n.get("children") {
            n = &c[0];
            d += 1;
        }
        d
    };
    let rz = top.z - depth;
    walk(root, rz, top.x >> depth, top.y >> depth, &mut leaves);
    assert!(leaves.iter().all(|(t, _)| t.z == 19));
    let listed: Vec<TileId> = tileset::content_tiles(&ts)
        .into_iter()
        .filter(|t| t.z == 19)
        .collect();
    assert_eq!(listed, leaves.iter().map(|l| l.0).collect::<Vec<_>>());
    let distinct: HashSet<TileId> = leaves.iter().map(|l| l.0).collect();
    assert_eq!(distinct.len(), leaves.len());
    // The root is the deepest common ancestor: its children are not all one tile.
    if let Some(c) = root.get("children") {
        assert!(c.as_array().unwrap().len() > 1);
    }

    // Every tree of the region lies in exactly one leaf, and each leaf's points lie inside
    // its region.
    let all = treeon_tiles::detect_trees(&ds, ds.bounds).unwrap();
    let mut counted = 0;
    let model = GeometricStandIn::default();
    for (tile, r) in &leaves {
        let out = compute_tile(&ds, *tile, &model).unwrap();
        counted += out.trees.len();
        let pts = out.dataset_points();
        let mut ll: Vec<(f64, f64)> = pts.iter().map(|p| (p[0], p[1])).collect();
        crs::transform_points(&ds.wkt, WGS84, &mut ll).unwrap();
        for ((lon, lat), p) in ll.iter().zip(&pts) {
            let (lon, lat) = (lon.to_radians(), lat.to_radians());
            assert!(
                lon >= r[0] && lon <= r[2] && lat >= r[1] && lat <= r[3],
                "{tile}"
            );
            assert!(
                p[2] >= r[4] && p[2] <= r[5],
                "{tile}: height {} not in {r:?}",
                p[2]
            );
        }
        let bytes = glb::encode(&out, &ds.wkt).unwrap();
        assert_eq!(&bytes[0..4], b"glTF");
        if let Ok(dir) = std::env::var("TREEON_GLB_DUMP") {
            std::fs::write(
                format!("{dir}/{}-{}-{}.glb", tile.z, tile.x, tile.y),
                &bytes,
            )
            .unwrap();
        }
    }
    // Trees whose apex lies in a tile left out would be missing: none are.
    let owned: usize = all
        .iter()
        .filter(|t| {
            let mut m = [(t.x, t.y)];
            crs::transform_points(&ds.wkt, WEB_MERCATOR, &mut m).unwrap();
            distinct.contains(&TileId::containing(19, m[0].0, m[0].1).unwrap())
        })
        .count();
    assert_eq!(owned, all.len());
    assert_eq!(counted, all.len());
}

#[test]
fn content_zoom_is_clamped_to_the_served_range() {
    let (_tmp, mut ds) = region(25);
    assert_eq!(ds.tileset_zoom(), ds.config.max_zoom);
    ds.config.tileset_zoom = Some(3);
    assert_eq!(ds.tileset_zoom(), ds.config.min_zoom);
    ds.config.tileset_zoom = None;
    assert_eq!(ds.tileset_zoom(), 18);
}
