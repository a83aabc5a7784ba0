//! The reference check: the network exported to ONNX and run by onnxruntime gives the
//! logits and colours that our CPU (burn flex) and wgpu paths give, within 1e-3, on fixed
//! random inputs. onnxruntime is the PyPI wheel's `libonnxruntime.so`, loaded at run time
//! (`ORT_DYLIB_PATH`, else the workspace's `.venv` that `make deps-test` fills).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use treeon_model::network::{
    LocalInputs, ModelConfig, Network, export_onnx, load_weights, save_weights,
};

const BATCH: usize = 2;
const QUERIES: usize = 600;

fn onnxruntime_library() -> PathBuf {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH") {
        return PathBuf::from(p);
    }
    let venv_lib = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/lib");
    let found = std::fs::read_dir(&venv_lib).ok().and_then(|pythons| {
        pythons.flatten().find_map(|py| {
            let capi = py.path().join("site-packages/onnxruntime/capi");
            std::fs::read_dir(capi).ok()?.flatten().find_map(|f| {
                let name = f.file_name().to_string_lossy().into_owned();
                name.starts_with("libonnxruntime.so.").then(|| f.path())
            })
        })
    });
    found.unwrap_or_else(|| {
        panic!(
            "no libonnxruntime.so: set ORT_DYLIB_PATH, or run `make deps-test`, which installs \
             the onnxruntime wheel into {}",
            venv_lib.display()
        )
    })
}

/// Fixed uniform [0, 1) values.
fn uniform(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random::<f32>()).collect()
}

/// Values with their shape.
type Shaped<T, const D: usize> = (Vec<T>, [usize; D]);

struct Inputs {
    image: (Vec<f32>, [usize; 4]),
    dsm: (Vec<f32>, [usize; 3]),
    queries: (Vec<f32>, [usize; 3]),
    /// A locally conditioned network's inputs: height features, and pixel taps with their
    /// weights (random indices into the pixel map, weights summing to 1 per query).
    heights: Option<(Vec<f32>, [usize; 3])>,
    taps: Option<(Shaped<i64, 2>, Shaped<f32, 3>)>,
}

impl Inputs {
    fn new(c: &ModelConfig, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let img = [BATCH, 3, c.image_px, c.image_px];
        let dsm = [BATCH, c.dsm_points, 3];
        let q = [BATCH, QUERIES, 3];
        let heights = c.height_features.then(|| {
            let s = [BATCH, QUERIES, c.height_dims()];
            (uniform(&mut rng, s.iter().product()), s)
        });
        let taps = c.pixel_features.then(|| {
            let cells = c.pixel_map_side().pow(2) as i64;
            let idx = (0..BATCH * QUERIES * 4)
                .map(|_| rng.random_range(0..cells))
                .collect();
            let mut w = uniform(&mut rng, BATCH * QUERIES * 4);
            for q in w.chunks_exact_mut(4) {
                let sum: f32 = q.iter().sum();
                q.iter_mut().for_each(|v| *v /= sum);
            }
            ((idx, [BATCH, QUERIES * 4]), (w, [BATCH, QUERIES, 4]))
        });
        Self {
            image: (uniform(&mut rng, img.iter().product()), img),
            dsm: (uniform(&mut rng, dsm.iter().product()), dsm),
            queries: (uniform(&mut rng, q.iter().product()), q),
            heights,
            taps,
        }
    }

    /// The local inputs as tensors on `device`.
    fn local(&self, device: &Device) -> LocalInputs {
        LocalInputs {
            heights: self
                .heights
                .as_ref()
                .map(|(v, s)| Tensor::from_data(TensorData::new(v.clone(), *s), device)),
            taps: self.taps.as_ref().map(|((i, si), (w, sw))| {
                (
                    Tensor::<2, Int>::from_data(TensorData::new(i.clone(), *si), device),
                    Tensor::from_data(TensorData::new(w.clone(), *sw), device),
                )
            }),
        }
    }
}

/// (logits, colours) of our network on `device`.
fn ours(net: &Network, x: &Inputs, device: &Device) -> (Vec<f32>, Vec<f32>) {
    let out = net.forward_local(
        Tensor::from_data(TensorData::new(x.image.0.clone(), x.image.1), device),
        Tensor::from_data(TensorData::new(x.dsm.0.clone(), x.dsm.1), device),
        Tensor::from_data(TensorData::new(x.queries.0.clone(), x.queries.1), device),
        Some(&x.local(device)),
    );
    (
        out.logits.into_data().try_into_vec::<f32>().unwrap(),
        out.colours.into_data().try_into_vec::<f32>().unwrap(),
    )
}

/// (logits, colours) of onnxruntime on the exported graph.
fn onnxruntime(onnx: &[u8], x: &Inputs) -> (Vec<f32>, Vec<f32>) {
    use ort::value::Tensor as OrtTensor;
    // One environment per process, shared by the tests.
    static ENV: OnceLock<ort::environment::Environment> = OnceLock::new();
    let env = ENV.get_or_init(|| {
        ort::init_from(onnxruntime_library())
            .expect("loading libonnxruntime")
            .build()
            .expect("an onnxruntime environment")
    });
    let mut session = ort::session::Session::builder(env)
        .unwrap()
        .commit_from_memory(onnx)
        .expect("onnxruntime accepts the exported graph");
    let mut inputs = ort::inputs![
        "image" => OrtTensor::from_array((x.image.1, x.image.0.clone())).unwrap(),
        "dsm" => OrtTensor::from_array((x.dsm.1, x.dsm.0.clone())).unwrap(),
        "queries" => OrtTensor::from_array((x.queries.1, x.queries.0.clone())).unwrap(),
    ];
    if let Some((v, s)) = &x.heights {
        let t = OrtTensor::from_array((*s, v.clone())).unwrap();
        inputs.push(("heights".into(), t.into()));
    }
    if let Some(((i, si), (w, sw))) = &x.taps {
        let t = OrtTensor::from_array((*si, i.clone())).unwrap();
        inputs.push(("taps".into(), t.into()));
        let t = OrtTensor::from_array((*sw, w.clone())).unwrap();
        inputs.push(("tap_weights".into(), t.into()));
    }
    let outputs = session.run(inputs).expect("onnxruntime runs the graph");
    let get = |name: &str, shape: &[i64]| {
        let (s, v) = outputs[name].try_extract_tensor::<f32>().unwrap();
        assert_eq!(&s[..], shape, "shape of {name}");
        v.to_vec()
    };
    let (b, n) = (BATCH as i64, QUERIES as i64);
    (get("logits", &[b, n]), get("colours", &[b, n, 3]))
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
}

/// A network whose BatchNorm running statistics are not the identity (mean 0, var 1): a few
/// training-mode passes on an autodiff device move them, as training does.
fn warmed_network(c: &ModelConfig) -> Network {
    let train = Device::flex().autodiff();
    let net = Network::new(c, &train);
    for seed in 0..3 {
        let x = Inputs::new(c, 100 + seed);
        let scale = 1.0 + seed as f32;
        let _ = net.forward_local(
            Tensor::from_data(TensorData::new(x.image.0.clone(), x.image.1), &train) * scale,
            Tensor::from_data(TensorData::new(x.dsm.0.clone(), x.dsm.1), &train),
            Tensor::from_data(TensorData::new(x.queries.0.clone(), x.queries.1), &train),
            Some(&x.local(&train)),
        );
    }
    net.valid()
}

/// Compares our CPU (and, with the `wgpu` feature, wgpu) outputs for `c` with
/// onnxruntime's; returns the largest differences seen.
fn check(c: &ModelConfig, with_wgpu: bool) {
    let net = warmed_network(c);
    let x = Inputs::new(c, 7);
    let onnx = export_onnx(&net, c).unwrap();
    let (ref_logits, ref_colours) = onnxruntime(&onnx, &x);
    // The logits are not trivially equal (a spread), so agreement means something.
    let spread = ref_logits.iter().fold(f32::MIN, |m, v| m.max(*v))
        - ref_logits.iter().fold(f32::MAX, |m, v| m.min(*v));
    assert!(spread > 1e-2, "logit spread {spread}");

    let tmp = tempfile::tempdir().unwrap();
    save_weights(&net, c, tmp.path()).unwrap();
    let cpu = Device::flex();
    let on_cpu = load_weights(tmp.path(), &cpu).unwrap().network;
    let agree = |what: &str, (l, c): (&[f32], &[f32]), (rl, rc): (&[f32], &[f32])| {
        let (dl, dc) = (max_abs_diff(l, rl), max_abs_diff(c, rc));
        eprintln!("{what}: max |Δ logit| {dl:.2e}, max |Δ colour| {dc:.2e}");
        assert!(dl <= 1e-3, "{what}: max |Δ logit| = {dl}");
        assert!(dc <= 1e-3, "{what}: max |Δ colour| = {dc}");
    };
    let (l, col) = ours(&on_cpu, &x, &cpu);
    agree(
        "cpu vs onnxruntime",
        (&l, &col),
        (&ref_logits, &ref_colours),
    );

    #[cfg(feature = "wgpu")]
    if with_wgpu {
        let (gpu, label) = treeon_model::choose_device(treeon_model::BackendChoice::Wgpu)
            .expect("a wgpu adapter (lavapipe: apt mesa-vulkan-drivers)");
        let on_gpu = load_weights(tmp.path(), &gpu).unwrap().network;
        let (lg, cg) = ours(&on_gpu, &x, &gpu);
        agree(
            &format!("wgpu ({label}) vs onnxruntime"),
            (&lg, &cg),
            (&ref_logits, &ref_colours),
        );
        agree("wgpu vs cpu", (&lg, &cg), (&l, &col));
    }
    #[cfg(not(feature = "wgpu"))]
    let _ = with_wgpu;
}

/// The default (`small`) network on the CPU; on wgpu a narrower input (32 px crops, 256 DSM
/// points) of the same widths, because the software adapter here (lavapipe) needs minutes
/// for the full one.
#[test]
fn onnxruntime_matches_our_backends() {
    check(&ModelConfig::small(), false);
    check(
        &ModelConfig {
            image_px: 32,
            dsm_points: 256,
            ..ModelConfig::small()
        },
        true,
    );
}

/// The locally conditioned network (height- and pixel-aligned features) on the CPU, and a
/// narrower input of it on wgpu.
#[test]
fn onnxruntime_matches_the_local_network() {
    check(&ModelConfig::local(), false);
    check(
        &ModelConfig {
            image_px: 32,
            dsm_points: 256,
            ..ModelConfig::local()
        },
        true,
    );
}

/// The network with the height context (wider height features) on the CPU.
#[test]
fn onnxruntime_matches_the_local_context_network() {
    check(&ModelConfig::local_context(), false);
}

/// The paper's network (224 px ResNet-18, 1024-d latents, 25 Fourier bands) on the CPU.
#[test]
fn onnxruntime_matches_the_paper_network() {
    check(&ModelConfig::paper(), false);
}

#[test]
fn a_wrong_export_is_caught() {
    // The check can fail: a graph from other weights disagrees far beyond the tolerance.
    let c = ModelConfig::tiny();
    let a = warmed_network(&c);
    let b = warmed_network(&c);
    let x = Inputs::new(&c, 9);
    let (la, _) = ours(&a, &x, &Device::flex());
    let (lb, _) = onnxruntime(&export_onnx(&b, &c).unwrap(), &x);
    assert!(max_abs_diff(&la, &lb) > 1e-2);
}

/// The network with a hidden colour layer beside the colour head's linear map.
#[test]
fn onnxruntime_matches_the_local_colour_network() {
    check(&ModelConfig::local_colour(), false);
}
