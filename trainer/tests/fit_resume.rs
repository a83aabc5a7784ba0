//! A training run on a tiny synthetic dataset: it logs, checkpoints and writes loadable best
//! weights; a run stopped and resumed ends exactly where an uninterrupted one does (the
//! optimiser's moments and the scheduler come back with the weights).

use std::path::Path;

use burn::prelude::*;
use treeon_model::network::{ModelConfig, load_weights};
use treeon_synth::dataset::generate_dataset;
use treeon_synth::sample::SampleSpec;
use treeon_trainer::fit::{FitOptions, fit};

fn dataset(dir: &Path) {
    let spec = SampleSpec {
        points: 800,
        dsm_points: 200,
        suns: 2,
        ..SampleSpec::default()
    };
    generate_dataset(&spec, 14, dir, &|| {}).unwrap();
}

fn options(epochs: usize) -> FitOptions {
    FitOptions {
        config: ModelConfig {
            dropout: 0.0,
            ..ModelConfig::tiny()
        },
        epochs,
        batch: 4,
        queries: 256,
        splat_points: 64,
        image_size: 32,
        test_trees: 2,
        val_limit: Some(4),
        ..FitOptions::default()
    }
}

fn outputs(weights: &Path) -> Vec<f32> {
    let d = Device::flex();
    let w = load_weights(weights, &d).unwrap();
    let c = &w.config;
    let v = |n: usize| (0..n).map(|i| (i % 97) as f32 / 97.0).collect::<Vec<f32>>();
    let out = w.network.forward(
        Tensor::from_data(
            TensorData::new(
                v(3 * c.image_px * c.image_px),
                [1, 3, c.image_px, c.image_px],
            ),
            &d,
        ),
        Tensor::from_data(
            TensorData::new(v(c.dsm_points * 3), [1, c.dsm_points, 3]),
            &d,
        ),
        Tensor::from_data(TensorData::new(v(300), [1, 100, 3]), &d),
    );
    out.logits.into_data().try_to_vec::<f32>().unwrap()
}

fn rows(csv: &Path) -> usize {
    std::fs::read_to_string(csv).unwrap().lines().count() - 1
}

#[test]
fn fit_logs_checkpoints_and_resumes_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let device = Device::flex().autodiff();
    let quiet = |_: usize, _: usize, _: &[f64; 5]| {};

    // Uninterrupted: 3 epochs.
    let a = tmp.path().join("a");
    let sa = fit(
        &data,
        &a,
        &options(3),
        false,
        &device,
        &mut { quiet },
        &mut |_| Ok(()),
    )
    .unwrap();
    assert_eq!(sa.epoch, 3);
    assert_eq!(rows(&a.join("log.csv")), 3);
    assert!(a.join("checkpoint/network.safetensors").exists());
    assert!(load_weights(&a.join("best"), &Device::flex()).is_ok());

    // Interrupted after 1, then resumed to 3.
    let b = tmp.path().join("b");
    fit(
        &data,
        &b,
        &options(1),
        false,
        &device,
        &mut { quiet },
        &mut |_| Ok(()),
    )
    .unwrap();
    // Starting again without --resume is refused; resuming with other options too.
    let again = fit(
        &data,
        &b,
        &options(3),
        false,
        &device,
        &mut { quiet },
        &mut |_| Ok(()),
    );
    assert!(again.unwrap_err().to_string().contains("--resume"));
    let other = FitOptions {
        lr: 1e-3,
        ..options(3)
    };
    assert!(
        fit(
            &data,
            &b,
            &other,
            true,
            &device,
            &mut { quiet },
            &mut |_| Ok(())
        )
        .is_err()
    );
    let sb = fit(
        &data,
        &b,
        &options(3),
        true,
        &device,
        &mut { quiet },
        &mut |_| Ok(()),
    )
    .unwrap();
    assert_eq!(sb.epoch, 3);
    assert_eq!(rows(&b.join("log.csv")), 3);

    // Same weights either way: compare the last checkpoints' outputs.
    let last = |dir: &Path| {
        let d = Device::flex();
        use burn::store::{ModuleSnapshot, SafetensorsStore};
        let mut net = treeon_model::network::Network::new(&options(3).config, &d);
        net.load_from(&mut SafetensorsStore::from_file(
            dir.join("checkpoint/network.safetensors"),
        ))
        .unwrap();
        let out = tmp.path().join(format!(
            "{}-last",
            dir.file_name().unwrap().to_string_lossy()
        ));
        treeon_model::network::save_weights(&net, &options(3).config, &out).unwrap();
        outputs(&out)
    };
    let (la, lb) = (last(&a), last(&b));
    let diff = la
        .iter()
        .zip(&lb)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(diff < 1e-4, "resumed run differs by {diff}");
}

#[test]
fn evaluation_scores_the_network_and_both_baselines() {
    use treeon_trainer::eval::{EvalOptions, Method, evaluate};
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let weights = tmp.path().join("w");
    let c = options(1).config;
    let net = treeon_model::network::Network::new_seeded(&c, &Device::flex(), 2);
    treeon_model::network::save_weights(&net, &c, &weights).unwrap();
    let mut ellipsoid_cd = 0.0;
    for m in [
        Method::Network(weights),
        Method::Surface25d,
        Method::Ellipsoid,
    ] {
        let (s, rows) = evaluate(
            &data,
            &m,
            &EvalOptions {
                test_trees: 3,
                ..EvalOptions::default()
            },
        )
        .unwrap();
        assert_eq!(s.trees, 3);
        assert_eq!(rows.len(), 3);
        assert!(s.cd_m2.is_finite() && s.cd_m2 > 0.0, "{s:?}");
        assert!(
            (0.0..=1.0).contains(&s.f1_unit) && (0.0..=1.0).contains(&s.cov),
            "{s:?}"
        );
        assert!(rows.iter().all(|r| r.points > 0 && r.delta_e00.is_finite()));
        if m == Method::Ellipsoid {
            ellipsoid_cd = s.cd_m2;
        }
    }
    // A crown fitted to the DSM lies near the tree: metres, not tens of metres.
    assert!(ellipsoid_cd < 25.0, "ellipsoid CD {ellipsoid_cd}");
    // A held-out dataset smaller than the test size is evaluated whole, not refused.
    let (s, _) = evaluate(&data, &Method::Surface25d, &EvalOptions::default()).unwrap();
    assert_eq!(s.trees, 14);
}

#[test]
fn init_starts_from_the_given_weights_and_refuses_another_config() {
    use treeon_trainer::fit::start_or_resume;
    let tmp = tempfile::tempdir().unwrap();
    let c = options(1).config;
    let weights = tmp.path().join("w");
    let net = treeon_model::network::Network::new_seeded(&c, &Device::flex(), 5);
    treeon_model::network::save_weights(&net, &c, &weights).unwrap();
    let o = FitOptions {
        init: Some(weights.clone()),
        ..options(1)
    };
    let device = Device::flex().autodiff();
    let (started, _, state) = start_or_resume(&tmp.path().join("run"), &o, false, &device).unwrap();
    assert_eq!(state.epoch, 0);
    let copy = tmp.path().join("copy");
    treeon_model::network::save_weights(&started.valid(), &c, &copy).unwrap();
    assert_eq!(outputs(&copy), outputs(&weights));
    // A seeded start is a different network.
    let (seeded, _, _) =
        start_or_resume(&tmp.path().join("run2"), &options(1), false, &device).unwrap();
    let other = tmp.path().join("other");
    treeon_model::network::save_weights(&seeded.valid(), &c, &other).unwrap();
    assert_ne!(outputs(&other), outputs(&weights));
    // Another crop side shapes no weight: the same parameters start a run at 64 px.
    let wider = FitOptions {
        config: ModelConfig {
            image_px: 64,
            ..c.clone()
        },
        ..o.clone()
    };
    let (at_64, _, _) = start_or_resume(&tmp.path().join("run64"), &wider, false, &device).unwrap();
    let copy64 = tmp.path().join("copy64");
    treeon_model::network::save_weights(&at_64.valid(), &c, &copy64).unwrap();
    assert_eq!(outputs(&copy64), outputs(&weights));
    let wrong = FitOptions {
        config: ModelConfig {
            dropout: 0.0,
            ..ModelConfig::small()
        },
        ..o
    };
    let Err(err) = start_or_resume(&tmp.path().join("run3"), &wrong, false, &device) else {
        panic!("a small --init for a tiny run was accepted");
    };
    assert!(err.to_string().contains("--init"), "{err}");
}
