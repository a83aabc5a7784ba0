//! The training losses (paper §3.3 and the authors' code): occupancy BCE, colour L2, and the
//! differentiable projection losses — silhouettes from five views and the shadow under the
//! sample's sun — made by soft Gaussian splatting of the top-K predicted points weighted by
//! their probabilities, compared with the same rendering of the ground truth through an
//! image distance that stands in for LPIPS.
//!
//! LPIPS needs pretrained VGG/AlexNet weights that cannot be downloaded here. The stand-in
//! [`image_distance`] is ½ (1 − SSIM averaged over three scales) + ¼ L1 + ¼ L1 of the
//! image gradients (edges): SSIM compares local structure the way LPIPS' early layers do,
//! the gradient term the contours. It is documented in docs/evaluation.md.

use burn::nn::PaddingConfig2d;
use burn::nn::pool::AvgPool2dConfig;
use burn::prelude::*;
use burn::tensor::activation::sigmoid;
use serde::{Deserialize, Serialize};

use crate::lpips::{Lpips, LpipsError, LpipsFile};

/// Which image distance the silhouette and shadow losses use, as a run records it.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PerceptualChoice {
    /// [`image_distance`], the documented stand-in.
    #[default]
    Substitute,
    /// LPIPS from the user's weights file.
    Lpips(LpipsFile),
}

impl PerceptualChoice {
    /// The distance itself, weights loaded onto `device` (as constants).
    pub fn load(&self, device: &Device) -> Result<Perceptual, LpipsError> {
        Ok(match self {
            PerceptualChoice::Substitute => Perceptual::Substitute,
            PerceptualChoice::Lpips(f) => Perceptual::Lpips(std::sync::Arc::new(f.load(device)?)),
        })
    }
}

/// The image distance of the projection losses.
#[derive(Debug, Clone, Default)]
pub enum Perceptual {
    /// [`image_distance`].
    #[default]
    Substitute,
    /// [`Lpips::distance`].
    Lpips(std::sync::Arc<Lpips>),
}

impl Perceptual {
    /// The distance between `[B, H, W]` images in [0, 1] (0 for identical images).
    pub fn distance(&self, pred: Tensor<3>, target: Tensor<3>) -> Tensor<1> {
        match self {
            Perceptual::Substitute => image_distance(pred, target),
            Perceptual::Lpips(l) => l.distance(pred, target),
        }
    }
}

/// The paper's loss weights λ = (occupancy, colour, shadow, silhouette).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LossWeights {
    pub occupancy: f64,
    pub colour: f64,
    pub shadow: f64,
    pub silhouette: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            occupancy: 0.14,
            colour: 0.71,
            shadow: 0.07,
            silhouette: 0.08,
        }
    }
}

/// Mean binary cross-entropy of `logits` against 0/1 `labels`, in the stable form
/// max(x, 0) − x·y + log(1 + e^(−|x|)).
pub fn bce_with_logits<const D: usize>(logits: Tensor<D>, labels: Tensor<D>) -> Tensor<1> {
    let pos = logits.clone().clamp_min(0.0);
    let soft = (logits.clone().abs().neg().exp() + 1.0).log();
    (pos - logits * labels + soft).mean()
}

/// Squared colour error (`[B, N, 3]`) summed with per-point `weights` (`[B, N]`) over
/// 3 × the sum of `mask`: with `weights` = `mask` (0/1), the mean over the masked points;
/// heavier weights make some of them count more without changing the others' weight.
pub fn weighted_colour_l2(
    pred: Tensor<3>,
    target: Tensor<3>,
    weights: Tensor<2>,
    mask: Tensor<2>,
) -> Tensor<1> {
    let d = (pred - target)
        .powf_scalar(2.0)
        .sum_dim(2)
        .squeeze_dim::<2>(2);
    let n = mask.sum().clamp_min(1.0);
    (d * weights).sum() / (n * 3.0)
}

/// Soft splats of points at image coordinates `u`, `v` ∈ [0, 1] (`[B, K]`; v up) with
/// weights `w` (`[B, K]`) onto `size × size` images with an isotropic Gaussian of `sigma_px`,
/// saturated as s / (s + 1) — the generator's `silhouette` rendering, differentiably.
/// Separable: image = (G_v ⊙ w)ᵀ · G_u, one batched matrix product.
pub fn splat(u: Tensor<2>, v: Tensor<2>, w: Tensor<2>, size: usize, sigma_px: f64) -> Tensor<3> {
    let device = u.device();
    let grid = Tensor::<1, Int>::arange(0..size as i64, &device)
        .float()
        .reshape([1, 1, size]);
    let inv = 1.0 / (2.0 * sigma_px * sigma_px);
    let px: Tensor<3> = (u * size as f64 - 0.5).unsqueeze_dim(2);
    let py: Tensor<3> = ((v.neg() + 1.0) * size as f64 - 0.5).unsqueeze_dim(2);
    let gu = (grid.clone() - px).powf_scalar(2.0).mul_scalar(-inv).exp(); // [B, K, S]
    let gv = (grid - py).powf_scalar(2.0).mul_scalar(-inv).exp();
    let gv = gv * w.unsqueeze_dim::<3>(2);
    let s = gv.swap_dims(1, 2).matmul(gu); // [B, S(rows = v), S(cols = u)]
    s.clone() / (s + 1.0)
}

/// The five training views' image coordinates of points `p` (`[B, K, 3]`, ground-truth unit
/// cube): side views rotated 0°, 45°, 90°, 135° about the vertical, then the top view — as
/// `treeon_synth::views::View::project`.
pub fn view_coordinates(p: &Tensor<3>) -> Vec<(Tensor<2>, Tensor<2>)> {
    let x: Tensor<2> = p.clone().narrow(2, 0, 1).squeeze_dim(2);
    let y: Tensor<2> = p.clone().narrow(2, 1, 1).squeeze_dim(2);
    let z: Tensor<2> = p.clone().narrow(2, 2, 1).squeeze_dim(2);
    let mut out: Vec<(Tensor<2>, Tensor<2>)> = [0.0f64, 45.0, 90.0, 135.0]
        .iter()
        .map(|deg| {
            let (s, c) = deg.to_radians().sin_cos();
            let u = (x.clone() - 0.5) * c + (y.clone() - 0.5) * s + 0.5;
            (u, z.clone())
        })
        .collect();
    out.push((x, y));
    out
}

fn avg_pool(x: Tensor<4>, k: usize) -> Tensor<4> {
    AvgPool2dConfig::new([k, k])
        .with_strides([1, 1])
        .with_padding(PaddingConfig2d::Explicit(k / 2, k / 2, k / 2, k / 2))
        .with_count_include_pad(false)
        .init()
        .forward(x)
}

/// Mean SSIM of `[B, 1, H, W]` images in [0, 1] (7 × 7 box windows).
fn ssim(a: Tensor<4>, b: Tensor<4>) -> Tensor<1> {
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let ma = avg_pool(a.clone(), 7);
    let mb = avg_pool(b.clone(), 7);
    let va = avg_pool(a.clone() * a.clone(), 7) - ma.clone() * ma.clone();
    let vb = avg_pool(b.clone() * b.clone(), 7) - mb.clone() * mb.clone();
    let cov = avg_pool(a * b, 7) - ma.clone() * mb.clone();
    let num = (ma.clone() * mb.clone() * 2.0 + c1) * (cov * 2.0 + c2);
    let den = (ma.clone() * ma + mb.clone() * mb + c1) * (va + vb + c2);
    (num / den).mean()
}

fn gradients(x: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
    let [_, _, h, w] = x.dims();
    let dx = x.clone().narrow(3, 1, w - 1) - x.clone().narrow(3, 0, w - 1);
    let dy = x.clone().narrow(2, 1, h - 1) - x.narrow(2, 0, h - 1);
    (dx, dy)
}

/// The LPIPS stand-in between images `[B, H, W]` in [0, 1] (0 for identical images):
/// ½ (1 − SSIM over scales 1, ½, ¼) + ¼ L1 + ¼ L1 of the gradients.
pub fn image_distance(pred: Tensor<3>, target: Tensor<3>) -> Tensor<1> {
    let mut a: Tensor<4> = pred.unsqueeze_dim(1);
    let mut b: Tensor<4> = target.unsqueeze_dim(1);
    let l1 = (a.clone() - b.clone()).abs().mean();
    let (ax, ay) = gradients(a.clone());
    let (bx, by) = gradients(b.clone());
    let edge = ((ax - bx).abs().mean() + (ay - by).abs().mean()) * 0.5;
    let mut s = ssim(a.clone(), b.clone());
    for _ in 0..2 {
        let down = |x: Tensor<4>| {
            AvgPool2dConfig::new([2, 2])
                .with_strides([2, 2])
                .init()
                .forward(x)
        };
        a = down(a);
        b = down(b);
        s = s + ssim(a.clone(), b.clone());
    }
    (s.div_scalar(3.0).neg() + 1.0) * 0.5 + l1 * 0.25 + edge * 0.25
}

/// The top-K queries by probability: positions `[B, K, 3]` (constants) and their
/// probabilities `[B, K]` (carrying the gradient).
pub fn top_k(queries: &Tensor<3>, logits: &Tensor<2>, k: usize) -> (Tensor<3>, Tensor<2>) {
    let probs = sigmoid(logits.clone());
    let idx = probs.clone().detach().argtopk(k, 1); // [B, K]
    let w = probs.gather(1, idx.clone());
    let idx3 = idx.unsqueeze_dim::<3>(2).repeat_dim(2, 3);
    (queries.clone().gather(1, idx3), w)
}

/// Silhouette loss over the five views: predicted points `p` (`[B, K, 3]`) with weights `w`
/// and ground-truth points `g` (`[B, M, 3]`, weight 1), both in the ground-truth unit cube;
/// images compared by `perceptual` ([`image_distance`] for the substitute).
pub fn silhouette_loss(
    p: &Tensor<3>,
    w: &Tensor<2>,
    g: &Tensor<3>,
    size: usize,
    sigma_px: f64,
    perceptual: &Perceptual,
) -> Tensor<1> {
    let gw = Tensor::<2>::ones([g.dims()[0], g.dims()[1]], &g.device());
    let pv = view_coordinates(p);
    let gv = view_coordinates(g);
    let mut total: Option<Tensor<1>> = None;
    for ((pu, pvv), (gu, gvv)) in pv.into_iter().zip(gv) {
        let a = splat(pu, pvv, w.clone(), size, sigma_px);
        let b = splat(gu, gvv, gw.clone(), size, sigma_px).detach();
        let d = perceptual.distance(a, b);
        total = Some(match total {
            Some(t) => t + d,
            None => d,
        });
    }
    total.expect("five views") / 5.0
}

/// Shadow coordinates: points `p` (`[B, K, 3]`, metres, z above the trunk's foot) projected
/// to the ground along the sun `sun` (`[B, 3]`, towards the sun), turned so that the shadow
/// falls along +u, centred on the weighted centroid, scaled by `extent_m` (`[B]`) into the
/// unit square. Centring and turning make only the shadow's shape count, as in the
/// authors' code (which PCA-aligns; here the sun's azimuth gives the axis directly).
pub fn shadow_coordinates(
    p: &Tensor<3>,
    w: &Tensor<2>,
    sun: &Tensor<2>,
    extent_m: &Tensor<1>,
) -> (Tensor<2>, Tensor<2>) {
    let x: Tensor<2> = p.clone().narrow(2, 0, 1).squeeze_dim(2);
    let y: Tensor<2> = p.clone().narrow(2, 1, 1).squeeze_dim(2);
    let z: Tensor<2> = p.clone().narrow(2, 2, 1).squeeze_dim(2).clamp_min(0.0);
    let sx = sun.clone().narrow(1, 0, 1);
    let sy = sun.clone().narrow(1, 1, 1);
    let sz = sun.clone().narrow(1, 2, 1).clamp_min(0.05);
    let gx = x - z.clone() * (sx.clone() / sz.clone());
    let gy = y - z * (sy.clone() / sz);
    // The shadow falls away from the sun: d = −(sx, sy) / |(sx, sy)|.
    let len = (sx.clone().powf_scalar(2.0) + sy.clone().powf_scalar(2.0))
        .sqrt()
        .clamp_min(1e-6);
    let (dx, dy) = (sx.neg() / len.clone(), sy.neg() / len);
    let u = gx.clone() * dx.clone() + gy.clone() * dy.clone();
    let v = gy * dx - gx * dy;
    let wsum = w.clone().sum_dim(1).clamp_min(1e-6);
    let cu = (u.clone() * w.clone()).sum_dim(1) / wsum.clone();
    let cv = (v.clone() * w.clone()).sum_dim(1) / wsum;
    let e: Tensor<2> = extent_m.clone().unsqueeze_dim(1);
    ((u - cu) / e.clone() + 0.5, (v - cv) / e + 0.5)
}

/// Shadow loss: the predicted points' shadow against the ground truth's under the same sun
/// (`p`, `g` in metres); images compared by `perceptual` ([`image_distance`] for the
/// substitute).
#[allow(clippy::too_many_arguments)]
pub fn shadow_loss(
    p: &Tensor<3>,
    w: &Tensor<2>,
    g: &Tensor<3>,
    sun: &Tensor<2>,
    extent_m: &Tensor<1>,
    size: usize,
    sigma_px: f64,
    perceptual: &Perceptual,
) -> Tensor<1> {
    let gw = Tensor::<2>::ones([g.dims()[0], g.dims()[1]], &g.device());
    let (pu, pv) = shadow_coordinates(p, w, sun, extent_m);
    let (gu, gv) = shadow_coordinates(g, &gw, sun, extent_m);
    let a = splat(pu, pv, w.clone(), size, sigma_px);
    let b = splat(gu, gv, gw, size, sigma_px).detach();
    perceptual.distance(a, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t2(v: Vec<f32>, s: [usize; 2], d: &Device) -> Tensor<2> {
        Tensor::from_data(TensorData::new(v, s), d)
    }

    #[test]
    fn bce_matches_the_formula() {
        let d = Device::flex();
        let x = t2(vec![-2.0, 0.0, 3.0, 1.0], [2, 2], &d);
        let y = t2(vec![0.0, 1.0, 1.0, 0.0], [2, 2], &d);
        let got: f32 = bce_with_logits(x, y).into_scalar();
        let s = |v: f32| 1.0 / (1.0 + (-v).exp());
        let want = -((1.0 - s(-2.0)).ln() + s(0.0).ln() + s(3.0).ln() + (1.0 - s(1.0)).ln()) / 4.0;
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }

    #[test]
    fn weighted_colour_l2_counts_heavier_points_more_over_the_masked_count() {
        let d = Device::flex();
        let t3 = |v: Vec<f32>| Tensor::<3>::from_data(TensorData::new(v, [1, 3, 3]), &d);
        // Squared errors per point, summed over channels: 0.03, 0.12, 0.27 (the last masked out).
        let pred = t3(vec![0.1; 9]);
        let target = t3(vec![0.2, 0.2, 0.2, 0.3, 0.3, 0.3, 0.4, 0.4, 0.4]);
        let mask = t2(vec![1.0, 1.0, 0.0], [1, 3], &d);
        let l = |w: Vec<f32>| -> f32 {
            weighted_colour_l2(
                pred.clone(),
                target.clone(),
                t2(w, [1, 3], &d),
                mask.clone(),
            )
            .into_scalar()
        };
        let mean = (0.03 + 0.12) / 6.0;
        assert!((l(vec![1.0, 1.0, 0.0]) - mean).abs() < 1e-6);
        // The second point at weight 4: its error counts four times, the first's once.
        assert!((l(vec![1.0, 4.0, 0.0]) - (0.03 + 4.0 * 0.12) / 6.0).abs() < 1e-6);
    }
    #[test]
    fn splat_puts_mass_where_the_point_is() {
        let d = Device::flex();
        // One point at u = 0.25, v = 0.75 (up): column 0.25·S, row 0.25·S.
        let img = splat(
            t2(vec![0.25], [1, 1], &d),
            t2(vec![0.75], [1, 1], &d),
            t2(vec![1.0], [1, 1], &d),
            40,
            1.5,
        );
        let v = img.into_data().try_to_vec::<f32>().unwrap();
        let (i, max) = v
            .iter()
            .enumerate()
            .fold((0, 0.0f32), |a, (i, x)| if *x > a.1 { (i, *x) } else { a });
        let (row, col) = (i / 40, i % 40);
        assert!(
            (row as i32 - 10).abs() <= 1 && (col as i32 - 10).abs() <= 1,
            "{row},{col}"
        );
        // A weight-1 point at a pixel centre saturates to 1/2 there.
        assert!((max - 0.5).abs() < 0.05, "{max}");
    }

    #[test]
    fn image_distance_is_zero_for_equal_images_and_grows_with_difference() {
        let d = Device::flex();
        let a = Tensor::<3>::random(
            [2, 32, 32],
            burn::tensor::Distribution::Uniform(0.0, 1.0),
            &d,
        );
        let same: f32 = image_distance(a.clone(), a.clone()).into_scalar();
        assert!(same.abs() < 1e-5, "{same}");
        let near: f32 = image_distance(a.clone(), (a.clone() * 0.9).clamp(0.0, 1.0)).into_scalar();
        let far: f32 = image_distance(a.clone(), a.neg() + 1.0).into_scalar();
        assert!(near > 0.0 && far > near, "{near} {far}");
    }

    #[test]
    fn projection_losses_have_gradients_towards_the_target() {
        // Raising the weight of a point that lies on the target lowers the silhouette loss.
        let d = Device::flex().autodiff();
        let g = Tensor::<3>::from_data(
            TensorData::new(vec![0.5, 0.5, 0.5, 0.52, 0.5, 0.6], [1, 2, 3]),
            &d,
        );
        let p = Tensor::<3>::from_data(
            TensorData::new(vec![0.5, 0.5, 0.5, 0.1, 0.1, 0.1], [1, 2, 3]),
            &d,
        );
        let w = t2(vec![0.3, 0.3], [1, 2], &d).require_grad();
        let loss = silhouette_loss(&p, &w, &g, 32, 1.5, &Perceptual::Substitute);
        let grads = loss.backward();
        let gw = w
            .grad(&grads)
            .unwrap()
            .to_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(gw[0] < 0.0, "on-target point: {gw:?}");
        assert!(gw[1] > 0.0, "off-target point: {gw:?}");
    }

    #[test]
    fn lpips_in_the_projection_losses_differs_from_the_substitute_and_has_gradients() {
        let d = Device::flex().autodiff();
        let lpips = Perceptual::Lpips(std::sync::Arc::new(crate::lpips::random_for_tests(&d)));
        let g = Tensor::<3>::from_data(
            TensorData::new(vec![0.5, 0.5, 0.5, 0.52, 0.5, 0.6], [1, 2, 3]),
            &d,
        );
        let p = Tensor::<3>::from_data(
            TensorData::new(vec![0.5, 0.5, 0.5, 0.1, 0.1, 0.1], [1, 2, 3]),
            &d,
        );
        let w = t2(vec![0.3, 0.3], [1, 2], &d).require_grad();
        let sub: f32 = silhouette_loss(&p, &w, &g, 32, 1.5, &Perceptual::Substitute).into_scalar();
        let loss = silhouette_loss(&p, &w, &g, 32, 1.5, &lpips);
        let grads = loss.backward();
        let v: f32 = loss.into_scalar();
        assert!(v.is_finite() && v > 0.0 && v != sub, "{v} {sub}");
        let gw = w
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(
            gw.iter().all(|x| x.is_finite()) && gw.iter().any(|x| *x != 0.0),
            "{gw:?}"
        );
        // The shadow loss takes the same choice.
        let sun = t2(vec![0.6, 0.0, 0.8], [1, 3], &d);
        let ext = Tensor::<1>::from_data(TensorData::new(vec![2.0f32], [1]), &d);
        let a: f32 =
            shadow_loss(&p, &w, &g, &sun, &ext, 32, 2.0, &Perceptual::Substitute).into_scalar();
        let b: f32 = shadow_loss(&p, &w, &g, &sun, &ext, 32, 2.0, &lpips).into_scalar();
        assert!(b.is_finite() && a != b, "{a} {b}");
    }

    #[test]
    fn the_choice_is_recorded_and_older_records_read_as_the_substitute() {
        let s = serde_json::to_string(&PerceptualChoice::Substitute).unwrap();
        assert_eq!(s, "\"substitute\"");
        let l = PerceptualChoice::Lpips(LpipsFile {
            path: "w.safetensors".into(),
            sha256: "ab".into(),
        });
        let s = serde_json::to_string(&l).unwrap();
        assert_eq!(s, r#"{"lpips":{"path":"w.safetensors","sha256":"ab"}}"#);
        assert_eq!(serde_json::from_str::<PerceptualChoice>(&s).unwrap(), l);
        // A checkpoint's options.json from before the option: the substitute.
        let mut o = serde_json::to_value(crate::fit::FitOptions::default()).unwrap();
        o.as_object_mut().unwrap().remove("perceptual");
        let back: crate::fit::FitOptions = serde_json::from_value(o).unwrap();
        assert_eq!(back.perceptual, PerceptualChoice::Substitute);
        assert_eq!(back, crate::fit::FitOptions::default());
    }

    #[test]
    fn shadows_fall_away_from_the_sun() {
        let d = Device::flex();
        // A 10 m pole under a sun in the east at 45°: the shadow is 10 m long, to the west;
        // turned, it lies along +u around the centroid.
        let p = Tensor::<3>::from_data(
            TensorData::new(vec![0.0, 0.0, 0.0, 0.0, 0.0, 10.0], [1, 2, 3]),
            &d,
        );
        let w = t2(vec![1.0, 1.0], [1, 2], &d);
        let s = std::f32::consts::FRAC_1_SQRT_2;
        let sun = t2(vec![s, 0.0, s], [1, 3], &d);
        let ext = Tensor::<1>::from_data(TensorData::new(vec![20.0f32], [1]), &d);
        let (u, v) = shadow_coordinates(&p, &w, &sun, &ext);
        let u = u.into_data().try_to_vec::<f32>().unwrap();
        let v = v.into_data().try_to_vec::<f32>().unwrap();
        assert!((u[1] - u[0] - 0.5).abs() < 1e-4, "{u:?}");
        assert!(v.iter().all(|x| (x - 0.5).abs() < 1e-5), "{v:?}");
    }
}
