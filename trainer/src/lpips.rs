//! LPIPS (Zhang et al. 2018, "The Unreasonable Effectiveness of Deep Features as a
//! Perceptual Metric"), as the `lpips` PyPI package v0.1 computes it with `net='alex'`,
//! version 0.1 — from weights the user supplies (they cannot be downloaded here).
//!
//! d(a, b) = Σ_l mean_hw ( w_l · (â_l − b̂_l)² ), over the five ReLU taps l of torchvision's
//! AlexNet `features` (conv 64 k11 s4 p2, ReLU, maxpool 3/2, conv 192 k5 p2, ReLU, maxpool
//! 3/2, conv 384 k3 p1, ReLU, conv 256 k3 p1, ReLU, conv 256 k3 p1, ReLU), applied to
//! (x − shift) / scale of images in [−1, 1]; â = a / (√(Σ_c a²) + 1e-10) is the channel-unit
//! normalisation, w_l the learned non-negative 1 × 1 `lin` layer (no bias; its dropout is the
//! identity at evaluation).
//!
//! The weights are frozen constants: plain tensors without autodiff, outside every
//! [`burn::module::Module`], so the optimiser never sees them and no checkpoint stores them;
//! gradients flow through them to the images.
//!
//! The file: one safetensors file of f32 tensors named as torchvision / lpips name them,
//! `features.{0,3,6,8,10}.{weight,bias}` and `lin{0..4}.model.1.weight` (lpips' own
//! `net.slice{1..5}.K.*` names are accepted too). `trainer/scripts/lpips_weights.py` writes
//! it from `lpips.LPIPS(net='alex')`.

use std::path::{Path, PathBuf};

use burn::prelude::*;
use burn::tensor::activation::relu;
use burn::tensor::module::{conv2d, max_pool2d};
use burn::tensor::ops::{ConvOptions, MaxPoolOptions};
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use thiserror::Error;

/// The smallest image side AlexNet's two 3/2 max-pools accept (conv1 must give ≥ 7 px).
pub const MIN_SIDE: usize = 31;

/// lpips' ScalingLayer: (x − shift) / scale per RGB channel.
const SHIFT: [f32; 3] = [-0.030, -0.088, -0.188];
const SCALE: [f32; 3] = [0.458, 0.448, 0.450];

/// One AlexNet convolution: torchvision index in `features`, output and input channels,
/// kernel, stride, padding, and whether a 3/2 max-pool comes before it.
struct Layer {
    index: usize,
    out: usize,
    inp: usize,
    kernel: usize,
    stride: usize,
    padding: usize,
    pool_before: bool,
}

const LAYERS: [Layer; 5] = [
    Layer {
        index: 0,
        out: 64,
        inp: 3,
        kernel: 11,
        stride: 4,
        padding: 2,
        pool_before: false,
    },
    Layer {
        index: 3,
        out: 192,
        inp: 64,
        kernel: 5,
        stride: 1,
        padding: 2,
        pool_before: true,
    },
    Layer {
        index: 6,
        out: 384,
        inp: 192,
        kernel: 3,
        stride: 1,
        padding: 1,
        pool_before: true,
    },
    Layer {
        index: 8,
        out: 256,
        inp: 384,
        kernel: 3,
        stride: 1,
        padding: 1,
        pool_before: false,
    },
    Layer {
        index: 10,
        out: 256,
        inp: 256,
        kernel: 3,
        stride: 1,
        padding: 1,
        pool_before: false,
    },
];

/// lpips' own name of `features.{index}.…`: its AlexNet wrapper's slices 1–5.
fn slice_of(index: usize) -> usize {
    match index {
        0 => 1,
        3 => 2,
        6 => 3,
        8 => 4,
        _ => 5,
    }
}

#[derive(Debug, Error)]
pub enum LpipsError {
    #[error("LPIPS weights {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("LPIPS weights {path}: not a safetensors file ({problem})")]
    Format { path: PathBuf, problem: String },
    #[error(
        "LPIPS weights {path}: tensor `{key}` is missing (expected f32 of shape {expected:?}; \
         trainer/scripts/lpips_weights.py writes a complete file)"
    )]
    Missing {
        path: PathBuf,
        key: String,
        expected: Vec<usize>,
    },
    #[error("LPIPS weights {path}: tensor `{key}` has shape {found:?}, expected {expected:?}")]
    Shape {
        path: PathBuf,
        key: String,
        found: Vec<usize>,
        expected: Vec<usize>,
    },
    #[error("LPIPS weights {path}: tensor `{key}` is {found}, expected F32")]
    Dtype {
        path: PathBuf,
        key: String,
        found: String,
    },
    #[error(
        "LPIPS weights {path}: the file changed since the run's options were recorded \
         (sha256 {found}, recorded {recorded})"
    )]
    Changed {
        path: PathBuf,
        found: String,
        recorded: String,
    },
    #[error("LPIPS compares images of one size: {a:?} and {b:?}")]
    SizeMismatch { a: [usize; 2], b: [usize; 2] },
    #[error("images of {h} × {w} px: LPIPS' AlexNet needs at least {MIN_SIDE} px a side")]
    TooSmall { h: usize, w: usize },
}

/// A user's LPIPS weights file as a run records it: where, and its content's SHA-256 (so a
/// resumed run notices another file under the same name).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LpipsFile {
    pub path: PathBuf,
    pub sha256: String,
}

fn read(path: &Path) -> Result<Vec<u8>, LpipsError> {
    std::fs::read(path).map_err(|source| LpipsError::Read {
        path: path.to_owned(),
        source,
    })
}

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

impl LpipsFile {
    /// Records `path` as an absolute path (so a resumed run started elsewhere finds the
    /// same file), read, hashed and checked to load.
    pub fn new(path: &Path) -> Result<Self, LpipsError> {
        let path = std::fs::canonicalize(path).map_err(|source| LpipsError::Read {
            path: path.to_owned(),
            source,
        })?;
        let bytes = read(&path)?;
        Lpips::from_bytes(&bytes, &path, &Device::flex())?;
        Ok(Self {
            sha256: sha256_hex(&bytes),
            path,
        })
    }

    /// Loads the weights onto `device`, refusing a file whose content is not the recorded one.
    pub fn load(&self, device: &Device) -> Result<Lpips, LpipsError> {
        let bytes = read(&self.path)?;
        let found = sha256_hex(&bytes);
        if found != self.sha256 {
            return Err(LpipsError::Changed {
                path: self.path.clone(),
                found,
                recorded: self.sha256.clone(),
            });
        }
        Lpips::from_bytes(&bytes, &self.path, device)
    }
}

struct Conv {
    weight: Tensor<4>,
    bias: Tensor<1>,
    stride: usize,
    padding: usize,
    pool_before: bool,
}

/// LPIPS (AlexNet, v0.1) with frozen weights.
pub struct Lpips {
    convs: Vec<Conv>,
    /// The `lin` layers as `[1, C, 1, 1]` channel weights.
    lins: Vec<Tensor<4>>,
    shift: Tensor<4>,
    scale: Tensor<4>,
}

impl std::fmt::Debug for Lpips {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Lpips(alex, v0.1)")
    }
}

impl Lpips {
    /// Reads the weights file at `path` onto `device` (its non-autodiff part: the weights
    /// are constants).
    pub fn load(path: &Path, device: &Device) -> Result<Self, LpipsError> {
        Self::from_bytes(&read(path)?, path, device)
    }

    /// Parses a safetensors file's bytes (`path` names it in errors).
    pub fn from_bytes(bytes: &[u8], path: &Path, device: &Device) -> Result<Self, LpipsError> {
        let device = device.clone().without_autodiff();
        let st = SafeTensors::deserialize(bytes).map_err(|e| LpipsError::Format {
            path: path.to_owned(),
            problem: e.to_string(),
        })?;
        let get = |keys: &[String], expected: &[usize]| -> Result<Vec<f32>, LpipsError> {
            let Some((key, view)) = keys
                .iter()
                .find_map(|k| st.tensor(k).ok().map(|v| (k.clone(), v)))
            else {
                return Err(LpipsError::Missing {
                    path: path.to_owned(),
                    key: keys[0].clone(),
                    expected: expected.to_vec(),
                });
            };
            if view.dtype() != Dtype::F32 {
                return Err(LpipsError::Dtype {
                    path: path.to_owned(),
                    key,
                    found: format!("{:?}", view.dtype()),
                });
            }
            if view.shape() != expected {
                return Err(LpipsError::Shape {
                    path: path.to_owned(),
                    key,
                    found: view.shape().to_vec(),
                    expected: expected.to_vec(),
                });
            }
            Ok(view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect())
        };
        let names = |l: &Layer, what: &str| {
            vec![
                format!("features.{}.{what}", l.index),
                format!("net.slice{}.{}.{what}", slice_of(l.index), l.index),
            ]
        };
        let mut convs = Vec::with_capacity(5);
        let mut lins = Vec::with_capacity(5);
        for (i, l) in LAYERS.iter().enumerate() {
            let ws = [l.out, l.inp, l.kernel, l.kernel];
            let w = get(&names(l, "weight"), &ws)?;
            let b = get(&names(l, "bias"), &[l.out])?;
            convs.push(Conv {
                weight: Tensor::from_data(TensorData::new(w, ws), &device),
                bias: Tensor::from_data(TensorData::new(b, [l.out]), &device),
                stride: l.stride,
                padding: l.padding,
                pool_before: l.pool_before,
            });
            let ls = [1, l.out, 1, 1];
            let lin = get(&[format!("lin{i}.model.1.weight")], &ls)?;
            lins.push(Tensor::from_data(TensorData::new(lin, ls), &device));
        }
        let c = |v: [f32; 3]| {
            Tensor::<4>::from_data(TensorData::new(v.to_vec(), [1, 3, 1, 1]), &device)
        };
        Ok(Self {
            convs,
            lins,
            shift: c(SHIFT),
            scale: c(SCALE),
        })
    }

    /// The five ReLU taps of `x` (`[B, 3, H, W]` in [−1, 1]).
    fn taps(&self, x: Tensor<4>) -> Vec<Tensor<4>> {
        let mut h = (x - self.shift.clone()) / self.scale.clone();
        let mut taps = Vec::with_capacity(5);
        for c in &self.convs {
            if c.pool_before {
                h = max_pool2d(h, MaxPoolOptions::new([3, 3]).with_stride([2, 2]));
            }
            h = relu(conv2d(
                h,
                c.weight.clone(),
                Some(c.bias.clone()),
                ConvOptions::new([c.stride; 2], [c.padding; 2], [1, 1], 1),
            ));
            taps.push(h.clone());
        }
        taps
    }

    /// LPIPS of each pair of `[B, 3, H, W]` images in [−1, 1] (the `lpips` package's input
    /// convention): `[B]`. A side that carries no gradient (the losses' detached targets)
    /// runs through AlexNet outside autodiff, so the backward pass skips it. Panics on
    /// images of other shapes or under [`MIN_SIDE`] pixels (check with [`check_size`] first).
    pub fn forward(&self, a: Tensor<4>, b: Tensor<4>) -> Tensor<1> {
        let [n, ..] = a.dims();
        assert_eq!(a.dims(), b.dims(), "LPIPS compares images of one shape");
        let side = |x: Tensor<4>| {
            if x.is_tracked() {
                self.taps(x)
            } else {
                self.taps(x.without_autodiff())
            }
        };
        let (ta, tb) = (side(a), side(b));
        let mut total: Option<Tensor<4>> = None;
        for ((ta, tb), lin) in ta.into_iter().zip(tb).zip(&self.lins) {
            let d = (normalise(ta) - normalise(tb)).powf_scalar(2.0);
            let v = (d * lin.clone()).sum_dim(1).mean_dim(2).mean_dim(3); // [B, 1, 1, 1]
            total = Some(match total {
                Some(s) => s + v,
                None => v,
            });
        }
        total.expect("five taps").reshape([n])
    }

    /// The loss form: mean LPIPS over a batch of grey `[B, H, W]` images in [0, 1],
    /// replicated to three channels and mapped to [−1, 1].
    pub fn distance(&self, a: Tensor<3>, b: Tensor<3>) -> Tensor<1> {
        let rgb =
            |x: Tensor<3>| -> Tensor<4> { x.unsqueeze_dim::<4>(1).repeat_dim(1, 3) * 2.0 - 1.0 };
        self.forward(rgb(a), rgb(b)).mean()
    }
}

/// Refuses images AlexNet cannot take: under [`MIN_SIDE`] pixels a side.
pub fn check_size(h: usize, w: usize) -> Result<(), LpipsError> {
    if h < MIN_SIDE || w < MIN_SIDE {
        return Err(LpipsError::TooSmall { h, w });
    }
    Ok(())
}

/// x / (√(Σ_c x²) + 1e-10) over the channel dimension. The square root is of Σ_c x² + 1e-20,
/// so that its gradient stays finite where every channel is 0 (ReLU); elsewhere the two agree
/// to f32 precision.
fn normalise(x: Tensor<4>) -> Tensor<4> {
    let norm = (x.clone().powf_scalar(2.0).sum_dim(1) + 1e-20).sqrt();
    x / (norm + 1e-10)
}

/// An RGB image for [`Lpips::forward`] from a PNG (or any format `image` reads): grey images
/// are replicated to three channels, alpha is dropped; values scaled to [−1, 1]. Returns the
/// `[1, 3, H, W]` tensor.
pub fn image_tensor(path: &Path, device: &Device) -> Result<Tensor<4>, image::ImageError> {
    let img = image::open(path)?.to_rgb32f();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut chw = vec![0.0f32; 3 * h * w];
    for (x, y, p) in img.enumerate_pixels() {
        for c in 0..3 {
            chw[c * h * w + y as usize * w + x as usize] = p.0[c] * 2.0 - 1.0;
        }
    }
    Ok(Tensor::from_data(
        TensorData::new(chw, [1, 3, h, w]),
        device,
    ))
}

/// LPIPS with random weights (lin non-negative), for tests elsewhere in the crate.
#[cfg(test)]
pub(crate) fn random_for_tests(device: &Device) -> Lpips {
    tests::model(device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;
    use std::collections::HashMap;

    /// The tensors of a complete file with random weights (lin weights non-negative), by
    /// name, with their shapes.
    fn random_tensors(seed: u64) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        let mut next = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32
        };
        let mut out = vec![];
        for (i, l) in LAYERS.iter().enumerate() {
            let fan = (l.inp * l.kernel * l.kernel) as f32;
            let ws = vec![l.out, l.inp, l.kernel, l.kernel];
            let n: usize = ws.iter().product();
            let bound = (3.0 / fan).sqrt();
            out.push((
                format!("features.{}.weight", l.index),
                ws,
                (0..n).map(|_| (next() * 2.0 - 1.0) * bound).collect(),
            ));
            out.push((
                format!("features.{}.bias", l.index),
                vec![l.out],
                (0..l.out).map(|_| (next() * 2.0 - 1.0) * 0.1).collect(),
            ));
            out.push((
                format!("lin{i}.model.1.weight"),
                vec![1, l.out, 1, 1],
                (0..l.out).map(|_| next() * 0.1).collect(),
            ));
        }
        out
    }

    fn file_bytes(tensors: &[(String, Vec<usize>, Vec<f32>)]) -> Vec<u8> {
        let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
            .iter()
            .map(|(k, s, v)| {
                (
                    k.clone(),
                    s.clone(),
                    v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                )
            })
            .collect();
        let views: HashMap<String, safetensors::tensor::TensorView<'_>> = bytes
            .iter()
            .map(|(k, s, b)| {
                (
                    k.clone(),
                    safetensors::tensor::TensorView::new(Dtype::F32, s.clone(), b).unwrap(),
                )
            })
            .collect();
        safetensors::serialize(views, None).unwrap()
    }

    pub(super) fn model(device: &Device) -> Lpips {
        Lpips::from_bytes(
            &file_bytes(&random_tensors(3)),
            Path::new("random.safetensors"),
            device,
        )
        .unwrap()
    }

    fn images(n: usize, side: usize, d: &Device) -> Tensor<3> {
        Tensor::random([n, side, side], Distribution::Uniform(0.0, 1.0), d)
    }

    fn scalar(t: Tensor<1>) -> f32 {
        t.into_data().try_to_vec::<f32>().unwrap()[0]
    }

    #[test]
    fn zero_for_equal_images_symmetric_and_growing_with_the_difference() {
        let d = Device::flex();
        let m = model(&d);
        let a = images(2, 64, &d);
        let b = images(2, 64, &d);
        assert_eq!(scalar(m.distance(a.clone(), a.clone())), 0.0);
        let ab = scalar(m.distance(a.clone(), b.clone()));
        let ba = scalar(m.distance(b.clone(), a.clone()));
        assert!(ab > 0.0 && ((ab - ba) / ab).abs() < 1e-5, "{ab} {ba}");
        let mut last = 0.0;
        for t in [0.1, 0.3, 0.6, 1.0] {
            let mixed = a.clone() * (1.0 - t) + b.clone() * t;
            let v = scalar(m.distance(a.clone(), mixed));
            assert!(v > last, "t {t}: {v} after {last}");
            last = v;
        }
        // Per pair in the RGB form; the batch mean is the loss.
        let rgb = |x: Tensor<3>| x.unsqueeze_dim::<4>(1).repeat_dim(1, 3) * 2.0 - 1.0;
        let per = m.forward(rgb(a.clone()), rgb(b.clone()));
        assert_eq!(per.dims(), [2]);
        assert!((scalar(per.mean()) - ab).abs() < 1e-6 * ab.max(1.0));
    }

    #[test]
    fn works_at_the_training_image_sizes_and_refuses_smaller_ones() {
        let d = Device::flex();
        let m = model(&d);
        for side in [MIN_SIDE, 32, 64, 90] {
            let v = scalar(m.distance(images(1, side, &d), images(1, side, &d)));
            assert!(v.is_finite() && v > 0.0, "{side}: {v}");
        }
        assert!(check_size(64, 64).is_ok() && check_size(90, 31).is_ok());
        let e = check_size(30, 64).unwrap_err().to_string();
        assert!(e.contains("30 × 64") && e.contains("31"), "{e}");
    }

    #[test]
    fn gradients_reach_the_images_not_the_frozen_weights() {
        let d = Device::flex().autodiff();
        let m = model(&d);
        // A blank target and a sparse prediction: taps that are all zero somewhere too.
        let mut v = vec![0.0f32; 2 * 48 * 48];
        for i in (0..v.len()).step_by(37) {
            v[i] = 0.8;
        }
        let a = Tensor::<3>::from_data(TensorData::new(v, [2, 48, 48]), &d).require_grad();
        let b = Tensor::<3>::zeros([2, 48, 48], &d);
        let loss = m.distance(a.clone(), b);
        let grads = loss.backward();
        let g = a.grad(&grads).expect("a gradient for the image");
        let g = g.into_data().try_to_vec::<f32>().unwrap();
        assert!(g.iter().all(|x| x.is_finite()), "non-finite gradient");
        assert!(g.iter().any(|x| *x != 0.0), "zero gradient");
        for c in &m.convs {
            assert!(!c.weight.is_require_grad() && !c.weight.is_autodiff());
            assert!(c.weight.grad(&grads).is_none() && c.bias.grad(&grads).is_none());
        }
        for l in &m.lins {
            assert!(l.grad(&grads).is_none() && !l.is_require_grad());
        }
        // A tracked second side gets its gradient too, and the value does not depend on
        // which sides are tracked.
        let b = images(2, 48, &d).require_grad();
        let a2 = a.clone().detach();
        let tracked = m.distance(a2.clone(), b.clone());
        let grads = tracked.backward();
        assert!(b.grad(&grads).is_some());
        let both = scalar(tracked);
        let untracked = scalar(m.distance(a2, b.detach()));
        assert!(
            (both - untracked).abs() <= 1e-6 * both.abs().max(1.0),
            "{both} {untracked}"
        );
    }

    #[test]
    fn loading_errors_name_the_file_and_the_tensor() {
        let d = Device::flex();
        let path = Path::new("/some/lpips.safetensors");
        let mut t = random_tensors(1);
        t.retain(|(k, ..)| k != "features.6.bias");
        let e = Lpips::from_bytes(&file_bytes(&t), path, &d).unwrap_err();
        assert!(matches!(e, LpipsError::Missing { ref key, .. } if key == "features.6.bias"));
        let msg = e.to_string();
        assert!(msg.contains("/some/lpips.safetensors") && msg.contains("`features.6.bias`"));
        assert!(msg.contains("[384]"), "{msg}");

        let mut t = random_tensors(1);
        for (k, s, v) in t.iter_mut() {
            if k == "lin2.model.1.weight" {
                *s = vec![1, 192, 1, 1];
                v.truncate(192);
            }
        }
        let msg = Lpips::from_bytes(&file_bytes(&t), path, &d)
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("`lin2.model.1.weight` has shape [1, 192, 1, 1], expected [1, 384, 1, 1]"),
            "{msg}"
        );

        let e = Lpips::from_bytes(b"not a file", path, &d).unwrap_err();
        assert!(matches!(e, LpipsError::Format { .. }), "{e}");
        let e = Lpips::load(Path::new("/nonexistent/lpips.safetensors"), &d).unwrap_err();
        assert!(
            e.to_string().contains("/nonexistent/lpips.safetensors"),
            "{e}"
        );
    }

    #[test]
    fn lpips_own_names_load_the_same_weights_and_a_changed_file_is_refused() {
        let d = Device::flex();
        let t = random_tensors(5);
        let renamed: Vec<_> = t
            .iter()
            .map(|(k, s, v)| {
                let k = match k.strip_prefix("features.") {
                    Some(rest) => {
                        let idx: usize = rest.split('.').next().unwrap().parse().unwrap();
                        format!("net.slice{}.{rest}", slice_of(idx))
                    }
                    None => k.clone(),
                };
                (k, s.clone(), v.clone())
            })
            .collect();
        let p = Path::new("x");
        let a = Lpips::from_bytes(&file_bytes(&t), p, &d).unwrap();
        let b = Lpips::from_bytes(&file_bytes(&renamed), p, &d).unwrap();
        let (x, y) = (images(1, 40, &d), images(1, 40, &d));
        assert_eq!(
            scalar(a.distance(x.clone(), y.clone())),
            scalar(b.distance(x, y))
        );

        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("w.safetensors");
        std::fs::write(&f, file_bytes(&t)).unwrap();
        let rec = LpipsFile::new(&f).unwrap();
        assert_eq!(rec.sha256.len(), 64);
        assert!(rec.path.is_absolute());
        rec.load(&d).unwrap();
        std::fs::write(&f, file_bytes(&random_tensors(6))).unwrap();
        let e = rec.load(&d).unwrap_err();
        assert!(matches!(e, LpipsError::Changed { .. }), "{e}");
    }
}
