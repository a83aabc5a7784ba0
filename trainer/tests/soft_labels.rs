//! The occupancy labels of a training batch: 1 within τ of the nearest ground-truth point
//! and 0 beyond it, or with `soft_labels` 2^−(d/τ)² of that distance d.

use burn::prelude::*;
use treeon_model::network::ModelConfig;
use treeon_synth::dataset::generate_dataset;
use treeon_synth::sample::SampleSpec;
use treeon_trainer::data::{Part, load_part};
use treeon_trainer::fit::{FitOptions, make_batch};

#[test]
fn labels_follow_the_distance_to_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let spec = SampleSpec {
        points: 800,
        dsm_points: 200,
        suns: 1,
        ..SampleSpec::default()
    };
    generate_dataset(&spec, 3, dir.path(), &|| {}).unwrap();
    let config = ModelConfig::tiny();
    let trees = load_part(
        dir.path(),
        Part::Test,
        2,
        config.image_px,
        config.dsm_points,
        None,
        None,
    )
    .unwrap();
    let refs: Vec<_> = trees.iter().collect();
    let device = Device::flex();
    let labels = |soft_labels| {
        let o = FitOptions {
            config: config.clone(),
            queries: 512,
            splat_points: 16,
            soft_labels,
            ..FitOptions::default()
        };
        let b = make_batch(&refs, &o, 0, &device);
        let q = b.queries.into_data().try_to_vec::<f32>().unwrap();
        let l = b.labels.into_data().try_to_vec::<f32>().unwrap();
        (q, l, o.tau as f32)
    };
    let (q, hard, tau) = labels(false);
    let (q_soft, soft, _) = labels(true);
    // The same queries either way: only the labels differ.
    assert_eq!(q, q_soft);
    let per_tree = hard.len() / trees.len();
    let (mut inside, mut outside) = (0, 0);
    for (i, point) in q.chunks_exact(3).enumerate() {
        let t = &trees[i / per_tree];
        let d = t.nearest(&[point[0], point[1], point[2]]).0.sqrt();
        let want_soft = 2f32.powf(-(d / tau).powi(2));
        assert!((soft[i] - want_soft).abs() < 1e-5, "{d}: {}", soft[i]);
        assert_eq!(hard[i], if d < tau { 1.0 } else { 0.0 }, "{d}");
        if d < tau {
            inside += 1;
            assert!(soft[i] > 0.5);
        } else {
            outside += 1;
            assert!(soft[i] <= 0.5);
        }
    }
    assert!(
        inside > 20 && outside > 20,
        "{inside} inside, {outside} outside"
    );
}
