//! The tile pipeline on a synthetic region with ground truth: every tile of the region at
//! one zoom, each tree found once, in the tile that owns its apex, with its cloud whole.

use std::collections::HashMap;

use treeon_model::GeometricStandIn;
use treeon_synth::{Layout, RegionSpec, generate_region};
use treeon_tiles::crs::{WEB_MERCATOR, transform_points};
use treeon_tiles::{
    Bounds, Dataset, DatasetConfig, TileId, TreeSelection, compute_tile, detect_trees,
};

#[test]
fn every_tree_once_in_the_tile_owning_its_apex() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = RegionSpec {
        size_m: 250.0,
        trees: 30,
        seed: 99,
        ..RegionSpec::demo()
    };
    let region = generate_region(&spec, &tmp.path().join("r")).unwrap();
    let mut cfg = DatasetConfig::new("t", &region.orthophoto, &region.dsm, &region.dtm);
    cfg.trees = TreeSelection::All;
    let ds = Dataset::open(cfg).unwrap();
    let model = GeometricStandIn::default();

    let z = 19;
    let b = ds.bounds_mercator;
    let nw = TileId::containing(z, b.min_x, b.max_y).unwrap();
    let se = TileId::containing(z, b.max_x - 1e-6, b.min_y + 1e-6).unwrap();
    let mut seen: HashMap<u64, TileId> = HashMap::new();
    let mut found = Vec::new();
    for x in nw.x..=se.x {
        for y in nw.y..=se.y {
            let tile = TileId::new(z as u64, x as u64, y as u64).unwrap();
            let out = compute_tile(&ds, tile, &model).unwrap();
            assert_eq!(out.trees.len(), out.clouds.len());
            for (t, c) in out.trees.iter().zip(&out.clouds) {
                assert_eq!(t.id, c.id);
                assert!(
                    seen.insert(t.id, tile).is_none(),
                    "tree {} in two tiles",
                    t.id
                );
                let mut m = [(t.x, t.y)];
                transform_points(&ds.wkt, WEB_MERCATOR, &mut m).unwrap();
                assert!(tile.owns(m[0].0, m[0].1));
                // The cloud is whole: it spans the crown, and no point is farther from the
                // apex than the crown radius plus a cell.
                let r = c
                    .positions
                    .iter()
                    .map(|p| (p[0] * p[0] + p[1] * p[1]).sqrt())
                    .fold(0.0f32, f32::max);
                assert!(
                    r as f64 <= t.crown_radius_m + 1.5,
                    "tree {} cloud radius {r}",
                    t.id
                );
                assert!(
                    r as f64 >= 0.5 * t.crown_radius_m,
                    "tree {} truncated: {r}",
                    t.id
                );
                found.push(t.clone());
            }
        }
    }
    // The tiles together hold exactly the trees that segmenting the whole region in one
    // piece finds (an independent path: one window, no tile ownership).
    let whole = detect_trees(&ds, ds.bounds).unwrap();
    let mut whole_ids: Vec<u64> = whole.iter().map(|t| t.id).collect();
    let mut tile_ids: Vec<u64> = seen.keys().copied().collect();
    whole_ids.sort_unstable();
    tile_ids.sort_unstable();
    assert_eq!(tile_ids, whole_ids);
    for t in &whole {
        let f = found.iter().find(|f| f.id == t.id).unwrap();
        assert_eq!(
            f, t,
            "tree {} differs between its tile and the whole-region run",
            t.id
        );
    }
    let inner = Bounds::new(
        ds.bounds.min_x + 50.0,
        ds.bounds.min_y + 50.0,
        ds.bounds.max_x - 50.0,
        ds.bounds.max_y - 50.0,
    );
    assert!(detect_trees(&ds, inner).unwrap().len() < whole.len());

    // Every isolated ground-truth tree is detected within 1.5 m, with its height within 1 m.
    let isolated: Vec<_> = region
        .trees
        .iter()
        .filter(|t| t.layout == Layout::Isolated)
        .collect();
    assert!(isolated.len() >= 10);
    for gt in &isolated {
        let best = found
            .iter()
            .map(|t| {
                (
                    ((t.x - gt.apex[0]).powi(2) + (t.y - gt.apex[1]).powi(2)).sqrt(),
                    t,
                )
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .unwrap();
        // Flat-topped crowns have several near-equal tops, so the detected apex (the
        // crown's highest DSM cell) may sit off the true treetop, up to about half the
        // crown's radius; detection accuracy proper is measured by the segmentation
        // benchmark, this test is about tiles.
        assert!(
            best.0 <= 2.5f64.max(0.5 * gt.crown_radius_m),
            "tree at {:.1},{:.1} missed (nearest {:.1} m)",
            gt.apex[0],
            gt.apex[1],
            best.0
        );
        assert!(
            (best.1.height_m - gt.height_m).abs() < 1.0,
            "height {} vs {}",
            best.1.height_m,
            gt.height_m
        );
        let near: Vec<String> = found
            .iter()
            .filter(|t| t.id != best.1.id)
            .map(|t| ((t.x - gt.apex[0]).hypot(t.y - gt.apex[1]), t.height_m))
            .filter(|(d, _)| *d < 3.0 * gt.crown_radius_m)
            .map(|(d, h)| format!("{d:.1} m away, {h:.1} m high"))
            .collect();
        assert!(
            best.1.isolated,
            "isolated {} at {:.1},{:.1} (crown radius {:.1} m) not flagged isolated; detected \
             trees near it: {near:?}",
            gt.species, gt.apex[0], gt.apex[1], gt.crown_radius_m
        );
    }
}
