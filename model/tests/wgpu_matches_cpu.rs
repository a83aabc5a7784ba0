//! The wgpu path computes what the CPU path computes (same weights, same inputs). Here the
//! adapter is Mesa lavapipe (`mesa-vulkan-drivers`), on a GPU machine the GPU.
#![cfg(feature = "wgpu")]

use burn::prelude::*;
use treeon_model::network::{ModelConfig, Network, load_weights, save_weights};
use treeon_model::{BackendChoice, choose_device};

#[test]
fn wgpu_and_cpu_agree() {
    let config = ModelConfig {
        fourier_bands: 4,
        decoder: vec![32, 32, 16],
        ..ModelConfig::tiny()
    };
    let cpu = Device::flex();
    cpu.seed(5);
    let tmp = tempfile::tempdir().unwrap();
    save_weights(&Network::new(&config, &cpu), &config, tmp.path()).unwrap();
    let (gpu, label) = choose_device(BackendChoice::Wgpu)
        .expect("a wgpu adapter (lavapipe: apt mesa-vulkan-drivers)");
    eprintln!("wgpu adapter: {label}");
    let on_cpu = load_weights(tmp.path(), &cpu).unwrap().network;
    let on_gpu = load_weights(tmp.path(), &gpu).unwrap().network;
    // Deterministic inputs, copied to both devices.
    let vals = |n: usize, k: u32| {
        (0..n)
            .map(|i| (((i as u32).wrapping_mul(2_654_435_761) ^ k) % 1000) as f32 / 1000.0)
            .collect::<Vec<f32>>()
    };
    let (img, dsm, q) = (
        vals(2 * 3 * 32 * 32, 1),
        vals(2 * 64 * 3, 2),
        vals(2 * 100 * 3, 3),
    );
    let run = |net: &Network, d: &Device| {
        let out = net.forward(
            Tensor::from_data(TensorData::new(img.clone(), [2, 3, 32, 32]), d),
            Tensor::from_data(TensorData::new(dsm.clone(), [2, 64, 3]), d),
            Tensor::from_data(TensorData::new(q.clone(), [2, 100, 3]), d),
        );
        (
            out.logits.into_data().try_to_vec::<f32>().unwrap(),
            out.colours.into_data().try_to_vec::<f32>().unwrap(),
        )
    };
    let (lc, cc) = run(&on_cpu, &cpu);
    let (lg, cg) = run(&on_gpu, &gpu);
    let max = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    };
    assert!(max(&lc, &lg) <= 1e-3, "max |Δ logit| = {}", max(&lc, &lg));
    assert!(max(&cc, &cg) <= 1e-3, "max |Δ colour| = {}", max(&cc, &cg));
}
