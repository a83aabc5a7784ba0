//! The modules of the network.

use burn::nn::conv::{Conv1d, Conv1dConfig, Conv2d, Conv2dConfig};
use burn::nn::pool::{AdaptiveAvgPool2d, AdaptiveAvgPool2dConfig, MaxPool2d, MaxPool2dConfig};
use burn::nn::{
    BatchNorm, BatchNormConfig, Dropout, DropoutConfig, LayerNorm, LayerNormConfig, Linear,
    LinearConfig, PaddingConfig2d,
};
use burn::prelude::*;
use burn::tensor::activation::{leaky_relu, relu, sigmoid};

use super::ModelConfig;

/// LayerNorm's ε, stated here because burn keeps it private and the ONNX export needs it.
pub(super) const LAYER_NORM_EPSILON: f64 = 1e-5;

/// The ℓ2 normalisation's floor on the norm.
pub(super) const L2_FLOOR: f64 = 1e-12;

/// Rows scaled to unit ℓ2 norm: x / max(‖x‖, floor), computed as x / √max(Σx², floor²) —
/// the same values, but the gradient stays finite for an all-zero row (√ at 0 has an
/// infinite derivative, and inf × 0 from the clamp is NaN).
fn l2_normalize(x: Tensor<2>) -> Tensor<2> {
    let norm = x
        .clone()
        .powf_scalar(2.0)
        .sum_dim(1)
        .clamp_min(L2_FLOOR * L2_FLOOR)
        .sqrt();
    x / norm
}

/// `[x', sin(2^k π x'), cos(2^k π x')]` for k < bands, with x' = 2(x − 0.5): queries in the
/// unit cube `[B, N, 3]` → `[B, N, 3 + 6 · bands]`.
///
/// The sine and cosine are evaluated every [`FOURIER_ANCHOR`] bands; the bands between
/// double the angle (sin 2a = 2 sin a cos a, cos 2a = 1 − 2 sin² a) with elementwise
/// products, which cost far less than a sine and a cosine per band did. The f32 angle of
/// band k + 1 is exactly twice band k's (powers of two scale exactly), so the doubled values
/// stay within a few 1e-7 of the direct sines of the same angles, whatever the band.
pub fn fourier_encode(q: Tensor<3>, bands: usize) -> Tensor<3> {
    Tensor::cat(fourier_parts(q, bands), 2)
}

/// [`fourier_encode`]'s parts before they are joined: x′, then each band's sine and cosine
/// (so that the decoder's input is joined with the local features in one copy).
fn fourier_parts(q: Tensor<3>, bands: usize) -> Vec<Tensor<3>> {
    let x = (q - 0.5) * 2.0;
    let mut parts = vec![x.clone()];
    let mut wave: Option<(Tensor<3>, Tensor<3>)> = None;
    for k in 0..bands {
        let (sin, cos) = match wave.filter(|_| k % FOURIER_ANCHOR != 0) {
            Some((sin, cos)) => (sin.clone() * cos * 2.0, (sin.clone() * sin) * -2.0 + 1.0),
            None => {
                let a = x.clone() * fourier_factor(k);
                (a.clone().sin(), a.cos())
            }
        };
        parts.push(sin.clone());
        parts.push(cos.clone());
        wave = Some((sin, cos));
    }
    parts
}

/// Every how many Fourier bands the sine and cosine are evaluated ([`fourier_encode`]); the
/// doubling's rounding grows twofold per band, so 4 keeps it within 8 roundings.
pub(super) const FOURIER_ANCHOR: usize = 4;

/// The f32 factor 2^k π of Fourier band k (what the angle is multiplied by).
pub(super) fn fourier_factor(k: usize) -> f64 {
    f64::from(((1u64 << k) as f64 * std::f64::consts::PI) as f32)
}

/// ResNet basic block: two 3 × 3 convolutions with BatchNorm, a shortcut (1 × 1 when the
/// shape changes).
#[derive(Module, Debug)]
pub struct BasicBlock {
    pub(super) conv1: Conv2d,
    pub(super) bn1: BatchNorm,
    pub(super) conv2: Conv2d,
    pub(super) bn2: BatchNorm,
    pub(super) down: Option<(Conv2d, BatchNorm)>,
}

impl BasicBlock {
    fn new(cin: usize, cout: usize, stride: usize, device: &Device) -> Self {
        let conv = |i, o, s| {
            Conv2dConfig::new([i, o], [3, 3])
                .with_stride([s, s])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .with_bias(false)
                .init(device)
        };
        let down = (stride != 1 || cin != cout).then(|| {
            (
                Conv2dConfig::new([cin, cout], [1, 1])
                    .with_stride([stride, stride])
                    .with_bias(false)
                    .init(device),
                BatchNormConfig::new(cout).init(device),
            )
        });
        Self {
            conv1: conv(cin, cout, stride),
            bn1: BatchNormConfig::new(cout).init(device),
            conv2: conv(cout, cout, 1),
            bn2: BatchNormConfig::new(cout).init(device),
            down,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = relu(self.bn1.forward(self.conv1.forward(x.clone())));
        let y = self.bn2.forward(self.conv2.forward(y));
        let s = match &self.down {
            Some((c, b)) => b.forward(c.forward(x)),
            None => x,
        };
        relu(y + s)
    }
}

/// ResNet-18 trunk (conv1 … layer4, global average pool) and a projection head
/// (Linear → BatchNorm → LeakyReLU → Linear), ℓ2-normalised.
#[derive(Module, Debug)]
pub struct ImageEncoder {
    pub(super) stem: Conv2d,
    pub(super) stem_bn: BatchNorm,
    pub(super) pool: MaxPool2d,
    pub(super) blocks: Vec<BasicBlock>,
    pub(super) gap: AdaptiveAvgPool2d,
    pub(super) head1: Linear,
    pub(super) head_bn: BatchNorm,
    pub(super) head2: Linear,
    pub(super) slope: f64,
}

impl ImageEncoder {
    fn new(c: &ModelConfig, device: &Device) -> Self {
        let w = c.resnet_width;
        let mut blocks = Vec::new();
        let mut cin = w;
        for (stage, mult) in [1, 2, 4, 8].into_iter().enumerate() {
            let cout = w * mult;
            blocks.push(BasicBlock::new(
                cin,
                cout,
                if stage == 0 { 1 } else { 2 },
                device,
            ));
            blocks.push(BasicBlock::new(cout, cout, 1, device));
            cin = cout;
        }
        Self {
            stem: Conv2dConfig::new([3, w], [7, 7])
                .with_stride([2, 2])
                .with_padding(PaddingConfig2d::Explicit(3, 3, 3, 3))
                .with_bias(false)
                .init(device),
            stem_bn: BatchNormConfig::new(w).init(device),
            pool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
            blocks,
            gap: AdaptiveAvgPool2dConfig::new([1, 1]).init(),
            head1: LinearConfig::new(8 * w, c.latent).init(device),
            head_bn: BatchNormConfig::new(c.latent).init(device),
            head2: LinearConfig::new(c.latent, c.latent).init(device),
            slope: c.leaky_slope,
        }
    }

    /// `[B, 3, H, W]` in [0, 1] → `[B, latent]`, and with `pixels` the first stage's
    /// feature map (stride 4) with the image averaged to its grid, flattened:
    /// `[B, width + 3, (H / 4) · (W / 4)]`.
    fn forward(&self, img: Tensor<4>, pixels: bool) -> (Tensor<2>, Option<Tensor<3>>) {
        let mut x = self
            .pool
            .forward(relu(self.stem_bn.forward(self.stem.forward(img.clone()))));
        let mut map = None;
        for (i, b) in self.blocks.iter().enumerate() {
            x = b.forward(x);
            if pixels && i == 1 {
                map = Some(pixel_map(x.clone(), img.clone()));
            }
        }
        let x: Tensor<2> = self.gap.forward(x).flatten(1, 3);
        let x = leaky_relu(self.head_bn.forward(self.head1.forward(x)), self.slope);
        (l2_normalize(self.head2.forward(x)), map)
    }
}

/// A stride-4 feature map `[B, C, S, S]` and the image `[B, 3, 4S, 4S]` averaged over 4 × 4
/// blocks, side by side and flattened: `[B, C + 3, S²]`.
fn pixel_map(features: Tensor<4>, img: Tensor<4>) -> Tensor<3> {
    let [b, c, s, _] = features.dims();
    let rgb: Tensor<4> = img
        .reshape([b, 3, s, 4, s, 4])
        .mean_dim(5)
        .mean_dim(3)
        .reshape([b, 3, s, s]);
    Tensor::cat(vec![features, rgb], 1).reshape([b, c + 3, s * s])
}

/// Samples `[B, C, S²]` maps at bilinear taps (`[B, N · 4]` indices, `[B, N, 4]` weights):
/// `[B, N, C]`. The map is laid out as rows of C channels and the taps pick whole rows
/// (`select`), so a batch streams `[B, 4N, C]` once instead of gathering every channel
/// through an index expanded to `[B, C, 4N]`.
pub fn sample_taps(map: Tensor<3>, taps: Tensor<2, Int>, weights: Tensor<3>) -> Tensor<3> {
    let [b, c, cells] = map.dims();
    let [_, n, k] = weights.dims();
    let rows: Tensor<2> = map.swap_dims(1, 2).reshape([b * cells, c]);
    let first_row: Tensor<2, Int> = Tensor::<1, Int>::arange(0..b as i64, &rows.device())
        .mul_scalar(cells as i64)
        .unsqueeze_dim(1);
    let idx: Tensor<1, Int> = (taps + first_row).reshape([b * n * k]);
    let picked: Tensor<4> = rows.select(0, idx).reshape([b, n, k, c]);
    let w: Tensor<4> = weights.unsqueeze_dim(3);
    (picked * w).sum_dim(2).reshape([b, n, c])
}

/// PointNet: shared 1-D convolutions 3 → … → latent with BatchNorm (LeakyReLU between,
/// not after the last), max over points, ℓ2-normalised.
#[derive(Module, Debug)]
pub struct DsmEncoder {
    pub(super) convs: Vec<Conv1d>,
    pub(super) norms: Vec<BatchNorm>,
    pub(super) slope: f64,
}

impl DsmEncoder {
    fn new(c: &ModelConfig, device: &Device) -> Self {
        let mut widths = vec![3];
        widths.extend(&c.pointnet);
        widths.push(c.latent);
        let convs = widths
            .windows(2)
            .map(|w| Conv1dConfig::new(w[0], w[1], 1).init(device))
            .collect();
        let norms = widths[1..]
            .iter()
            .map(|&w| BatchNormConfig::new(w).init(device))
            .collect();
        Self {
            convs,
            norms,
            slope: c.leaky_slope,
        }
    }

    /// `[B, P, 3]` in the unit cube → `[B, latent]`.
    fn forward(&self, pts: Tensor<3>) -> Tensor<2> {
        let mut x = pts.swap_dims(1, 2);
        let last = self.convs.len() - 1;
        for (i, (c, n)) in self.convs.iter().zip(&self.norms).enumerate() {
            x = n.forward(c.forward(x));
            if i < last {
                x = leaky_relu(x, self.slope);
            }
        }
        let x: Tensor<2> = x.max_dim(2).squeeze_dim(2);
        l2_normalize(x)
    }
}

/// One decoder layer: per-point features and the per-tree latent projected and summed,
/// LayerNorm, LeakyReLU, dropout, plus the input when the widths match.
#[derive(Module, Debug)]
pub struct DecoderLayer {
    pub(super) features: Linear,
    pub(super) latent: Linear,
    pub(super) norm: LayerNorm,
    pub(super) drop: Dropout,
    pub(super) residual: bool,
}

/// The coarse logits, the refined logits and the colours of the query points.
#[derive(Debug, Clone)]
pub struct NetworkOutput {
    /// `[B, N]` coarse occupancy logits.
    pub coarse: Tensor<2>,
    /// `[B, N]` refined occupancy logits (coarse + the refinement's delta).
    pub logits: Tensor<2>,
    /// `[B, N, 3]` colours in [0, 1].
    pub colours: Tensor<3>,
}

/// The per-query local inputs of a locally conditioned network (see [`crate::local`]).
#[derive(Debug, Clone)]
pub struct LocalInputs {
    /// `[B, N, 4]` height-aligned features (present when the network uses them).
    pub heights: Option<Tensor<3>>,
    /// `[B, N · 4]` bilinear tap indices into the pixel map and `[B, N, 4]` their weights
    /// (present when the network uses pixel-aligned features).
    pub taps: Option<(Tensor<2, Int>, Tensor<3>)>,
}

/// What the encoders give a tree: the fused latent and, for pixel-aligned features, the
/// flattened pixel map.
#[derive(Debug, Clone)]
pub struct Encoded {
    /// `[B, 2 · latent]`.
    pub latent: Tensor<2>,
    /// `[B, C, S²]`.
    pub pixels: Option<Tensor<3>>,
}

/// A hidden layer beside the colour head's linear map ([`ModelConfig::colour_hidden`]):
/// its output is added to the linear map's before the sigmoid. It reads the last decoder
/// features and the local inputs, not the Fourier encoding: the encoding is separable in x
/// and y, and a head that learnt bark from it drew bark along a cross through the crown.
#[derive(Module, Debug)]
pub struct ColourMlp {
    pub(super) hidden: Linear,
    pub(super) out: Linear,
}

impl ColourMlp {
    pub(super) fn new(inputs: usize, hidden: usize, device: &Device) -> Self {
        Self {
            hidden: LinearConfig::new(inputs, hidden).init(device),
            out: LinearConfig::new(hidden, 3).init(device),
        }
    }
}

/// The whole network.
#[derive(Module, Debug)]
pub struct Network {
    pub(super) image: ImageEncoder,
    pub(super) dsm: DsmEncoder,
    pub(super) layers: Vec<DecoderLayer>,
    pub(super) occupancy: Linear,
    pub(super) colour: Linear,
    pub(super) colour_mlp: Option<ColourMlp>,
    pub(super) refine: Vec<(Linear, LayerNorm)>,
    pub(super) refine_out: Linear,
    pub(super) bands: usize,
    pub(super) slope: f64,
    pub(super) height_features: bool,
    /// Width of the height features (with the context, if any).
    pub(super) height_dims: usize,
    pub(super) pixel_features: bool,
}

impl Network {
    /// A freshly initialised network of shape `c`.
    pub fn new(c: &ModelConfig, device: &Device) -> Self {
        let z = 2 * c.latent;
        let mut layers = Vec::new();
        let mut cin = c.query_dims() + c.local_dims();
        for &w in &c.decoder {
            layers.push(DecoderLayer {
                features: LinearConfig::new(cin, w).init(device),
                latent: LinearConfig::new(z, w).with_bias(false).init(device),
                norm: LayerNormConfig::new(w)
                    .with_epsilon(LAYER_NORM_EPSILON)
                    .init(device),
                drop: DropoutConfig::new(c.dropout).init(),
                residual: cin == w,
            });
            cin = w;
        }
        let mut refine = Vec::new();
        let mut rin = cin;
        for &w in &c.refine {
            refine.push((
                LinearConfig::new(rin, w).init(device),
                LayerNormConfig::new(w)
                    .with_epsilon(LAYER_NORM_EPSILON)
                    .init(device),
            ));
            rin = w;
        }
        Self {
            image: ImageEncoder::new(c, device),
            dsm: DsmEncoder::new(c, device),
            layers,
            occupancy: LinearConfig::new(cin, 1).init(device),
            colour: LinearConfig::new(cin + c.query_dims() + c.local_dims(), 3).init(device),
            colour_mlp: (c.colour_hidden > 0)
                .then(|| ColourMlp::new(cin + c.local_dims(), c.colour_hidden, device)),
            refine,
            refine_out: LinearConfig::new(rin, 1).init(device),
            bands: c.fourier_bands,
            slope: c.leaky_slope,
            height_features: c.height_features,
            height_dims: c.height_dims(),
            pixel_features: c.pixel_features,
        }
    }

    /// This network with its decoder's dropout at `prob` (in [0, 1)): no weight depends on
    /// it, so trained weights can be fine-tuned at another rate (`treeon-train fit --dropout`).
    pub fn with_dropout(mut self, prob: f64) -> Self {
        for l in &mut self.layers {
            l.drop.prob = prob;
        }
        self
    }

    /// This network with only its colour head trainable (`treeon-train fit --colour-only`):
    /// the rest frozen, its dropout off, so that the occupancy, and the shapes drawn from
    /// it, stay exactly as they are. With a hidden colour layer, that layer alone: the
    /// linear map, which reads the Fourier encoding, stays as it is.
    pub fn colour_head_only(self) -> Self {
        let mut n = self.freeze();
        match n.colour_mlp.take() {
            Some(m) => n.colour_mlp = Some(m.unfreeze()),
            None => n.colour = n.colour.unfreeze(),
        }
        n
    }

    /// The colour head before its sigmoid, on the last decoder features `x` and the query
    /// input `pe` (the Fourier encoding, then the local inputs).
    fn colour_logits(&self, x: Tensor<3>, pe: Tensor<3>) -> Tensor<3> {
        let linear = self
            .colour
            .forward(Tensor::cat(vec![x.clone(), pe.clone()], 2));
        let Some(m) = &self.colour_mlp else {
            return linear;
        };
        let [_, _, width] = pe.dims();
        let fourier = 3 + 6 * self.bands;
        let input = if width > fourier {
            Tensor::cat(vec![x, pe.narrow(2, fourier, width - fourier)], 2)
        } else {
            x
        };
        linear
            + m.out
                .forward(leaky_relu(m.hidden.forward(input), self.slope))
    }

    /// Whether the decoder takes per-query local inputs.
    pub fn is_local(&self) -> bool {
        self.height_features || self.pixel_features
    }

    /// The fused latent of each tree: `[B, 2 · latent]`.
    pub fn encode(&self, image: Tensor<4>, dsm: Tensor<3>) -> Tensor<2> {
        self.encode_all(image, dsm).latent
    }

    /// The fused latent and, for pixel-aligned features, the pixel map.
    pub fn encode_all(&self, image: Tensor<4>, dsm: Tensor<3>) -> Encoded {
        let (img, pixels) = self.image.forward(image, self.pixel_features);
        Encoded {
            latent: Tensor::cat(vec![self.dsm.forward(dsm), img], 1),
            pixels,
        }
    }

    /// Decodes query points `[B, N, 3]` (unit cube) for fused latents `[B, 2 · latent]` (a
    /// network without local conditioning).
    pub fn decode(&self, latent: Tensor<2>, queries: Tensor<3>) -> NetworkOutput {
        let enc = Encoded {
            latent,
            pixels: None,
        };
        self.decode_local(&enc, queries, None)
    }

    /// The decoder's per-query input: the Fourier encoding and the local features.
    fn query_input(
        &self,
        enc: &Encoded,
        queries: Tensor<3>,
        local: Option<&LocalInputs>,
    ) -> Tensor<3> {
        let mut parts = fourier_parts(queries, self.bands);
        if self.height_features {
            let h = local.and_then(|l| l.heights.clone());
            parts.push(h.expect("a height-conditioned network needs height features"));
        }
        if self.pixel_features {
            let (taps, w) = local
                .and_then(|l| l.taps.clone())
                .expect("a pixel-conditioned network needs pixel taps");
            let map = enc.pixels.clone().expect("encode_all gives the pixel map");
            parts.push(sample_taps(map, taps, w));
        }
        Tensor::cat(parts, 2)
    }

    /// Decodes query points `[B, N, 3]` with their local inputs (required, and only used,
    /// when the network is locally conditioned).
    pub fn decode_local(
        &self,
        enc: &Encoded,
        queries: Tensor<3>,
        local: Option<&LocalInputs>,
    ) -> NetworkOutput {
        let latent = enc.latent.clone();
        let pe = self.query_input(enc, queries, local);
        let mut x = pe.clone();
        for l in &self.layers {
            // The latent's share: one [B, w] projection per tree, broadcast over its points.
            let z: Tensor<3> = l.latent.forward(latent.clone()).unsqueeze_dim(1);
            let h = l.features.forward(x.clone()) + z;
            let h = l.drop.forward(leaky_relu(l.norm.forward(h), self.slope));
            x = if l.residual { h + x } else { h };
        }
        let coarse: Tensor<2> = self.occupancy.forward(x.clone()).squeeze_dim(2);
        let colours = sigmoid(self.colour_logits(x.clone(), pe));
        let mut r = x;
        for (lin, norm) in &self.refine {
            r = leaky_relu(norm.forward(lin.forward(r)), self.slope);
        }
        let delta: Tensor<2> = self.refine_out.forward(r).squeeze_dim(2);
        NetworkOutput {
            logits: coarse.clone() + delta,
            coarse,
            colours,
        }
    }

    /// Encode and decode in one go (a network without local conditioning).
    pub fn forward(&self, image: Tensor<4>, dsm: Tensor<3>, queries: Tensor<3>) -> NetworkOutput {
        self.forward_local(image, dsm, queries, None)
    }

    /// Encode and decode in one go, with the queries' local inputs.
    pub fn forward_local(
        &self,
        image: Tensor<4>,
        dsm: Tensor<3>,
        queries: Tensor<3>,
        local: Option<&LocalInputs>,
    ) -> NetworkOutput {
        let enc = self.encode_all(image, dsm);
        self.decode_local(&enc, queries, local)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> ModelConfig {
        ModelConfig::tiny()
    }

    /// Uniform random inputs for `trees` trees of `tiny()`: a 32 px image, `dsm` DSM points
    /// and `queries` queries each.
    fn random_inputs(
        trees: usize,
        dsm: usize,
        queries: usize,
        device: &Device,
    ) -> (Tensor<4>, Tensor<3>, Tensor<3>) {
        let u = |shape: [usize; 3]| {
            Tensor::<3>::random(shape, burn::tensor::Distribution::Uniform(0.0, 1.0), device)
        };
        let img = Tensor::<4>::random(
            [trees, 3, 32, 32],
            burn::tensor::Distribution::Uniform(0.0, 1.0),
            device,
        );
        (img, u([trees, dsm, 3]), u([trees, queries, 3]))
    }

    #[test]
    fn shapes_and_ranges() {
        let device = Device::flex();
        let c = tiny();
        let net = Network::new(&c, &device);
        let (img, dsm, q) = random_inputs(2, 50, 70, &device);
        let latent = net.encode(img.clone(), dsm.clone());
        assert_eq!(latent.dims(), [2, 32]);
        // Each half of the latent has unit norm.
        let norms = latent
            .clone()
            .narrow(1, 0, 16)
            .powf_scalar(2.0)
            .sum_dim(1)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(norms.iter().all(|n| (n - 1.0).abs() < 1e-4), "{norms:?}");
        let out = net.decode(latent, q.clone());
        assert_eq!(out.logits.dims(), [2, 70]);
        assert_eq!(out.colours.dims(), [2, 70, 3]);
        let rgb = out.colours.into_data().try_to_vec::<f32>().unwrap();
        assert!(rgb.iter().all(|v| (0.0..=1.0).contains(v)));
        assert_eq!(fourier_encode(q, 2).dims(), [2, 70, 3 + 12]);
    }

    #[test]
    fn the_fourier_features_are_each_bands_sine_and_cosine_in_order() {
        let device = Device::flex();
        // The served networks' 8 bands and the paper's 25.
        for bands in [8, 25] {
            let (b, n) = (2, 50);
            let q: Vec<f32> = (0..b * n * 3).map(|i| (i as f32 * 0.0137) % 1.0).collect();
            let t = Tensor::<3>::from_data(TensorData::new(q.clone(), [b, n, 3]), &device);
            let got = fourier_encode(t, bands)
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            let width = 3 + 6 * bands;
            assert_eq!(got.len(), b * n * width);
            let mut worst = 0.0f32;
            for (row, p) in q.chunks(3).enumerate() {
                // The direct sines of each band's f32 angle.
                let x: Vec<f32> = p.iter().map(|v| (v - 0.5) * 2.0).collect();
                let mut want = x.clone();
                for k in 0..bands {
                    let f = ((1u64 << k) as f64 * std::f64::consts::PI) as f32;
                    want.extend(x.iter().map(|v| (v * f).sin()));
                    want.extend(x.iter().map(|v| (v * f).cos()));
                }
                let have = &got[row * width..(row + 1) * width];
                for (h, w) in have.iter().zip(&want) {
                    worst = worst.max((h - w).abs());
                }
            }
            assert!(worst < 2e-6, "{bands} bands: {worst}");
        }
    }

    #[test]
    fn taps_weigh_the_map_cells_they_name() {
        let device = Device::flex();
        let (b, c, cells, n) = (2, 3, 5, 2);
        let map: Vec<f32> = (0..b * c * cells).map(|i| i as f32).collect();
        let taps: Vec<i64> = vec![0, 1, 4, 4, 2, 3, 3, 0, 1, 1, 2, 3, 4, 0, 2, 1];
        let w: Vec<f32> = (0..b * n * 4).map(|i| 0.1 * (i % 4 + 1) as f32).collect();
        let out = sample_taps(
            Tensor::<3>::from_data(TensorData::new(map.clone(), [b, c, cells]), &device),
            Tensor::<2, Int>::from_data(TensorData::new(taps.clone(), [b, n * 4]), &device),
            Tensor::<3>::from_data(TensorData::new(w.clone(), [b, n, 4]), &device),
        );
        assert_eq!(out.dims(), [b, n, c]);
        let got = out.into_data().try_to_vec::<f32>().unwrap();
        for bi in 0..b {
            for ni in 0..n {
                for ci in 0..c {
                    let want: f32 = (0..4)
                        .map(|k| {
                            let cell = taps[bi * n * 4 + ni * 4 + k] as usize;
                            w[bi * n * 4 + ni * 4 + k] * map[bi * c * cells + ci * cells + cell]
                        })
                        .sum();
                    let v = got[bi * n * c + ni * c + ci];
                    assert!(
                        (v - want).abs() < 1e-4,
                        "({bi}, {ni}, {ci}): {v} against {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn every_part_gets_gradients() {
        let device = Device::flex().autodiff();
        let c = tiny();
        let net = Network::new(&c, &device);
        let (img, dsm, q) = random_inputs(2, 50, 20, &device);
        let out = net.forward(img, dsm, q);
        let loss = out.logits.powf_scalar(2.0).mean() + out.colours.mean();
        let grads = loss.backward();
        let has = |p: &burn::module::Param<Tensor<4>>| p.grad(&grads).is_some();
        assert!(has(&net.image.stem.weight), "stem");
        assert!(has(&net.image.blocks[0].conv1.weight), "first block");
        assert!(has(&net.image.blocks[7].conv2.weight), "last block");
        assert!(net.image.head2.weight.grad(&grads).is_some(), "image head");
        assert!(net.dsm.convs[0].weight.grad(&grads).is_some(), "pointnet");
        assert!(
            net.layers[0].latent.weight.grad(&grads).is_some(),
            "latent projection"
        );
        assert!(net.refine_out.weight.grad(&grads).is_some(), "refinement");
    }

    #[test]
    fn dropout_can_be_set_on_a_built_network() {
        // In training (an autodiff device) dropout draws a fresh mask per pass; at 0 the
        // passes agree, as they do for the network built with dropout 0.
        let device = Device::flex().autodiff();
        let c = ModelConfig {
            dropout: 0.5,
            ..tiny()
        };
        let (img, dsm, q) = random_inputs(1, 50, 40, &device);
        let pass = |net: &Network| {
            net.forward(img.clone(), dsm.clone(), q.clone())
                .logits
                .into_data()
                .try_to_vec::<f32>()
                .unwrap()
        };
        let net = Network::new(&c, &device);
        assert_ne!(pass(&net), pass(&net), "dropout 0.5 draws no mask");
        let net = net.with_dropout(0.0);
        assert_eq!(pass(&net), pass(&net), "dropout 0 still draws masks");
    }

    #[test]
    fn a_blank_input_trains_without_nan() {
        // Ablations blank one input (constant DSM points or a black image): the encoders'
        // outputs are then all-equal or zero, and the gradients must stay finite.
        let device = Device::flex().autodiff();
        let net = Network::new(&tiny(), &device);
        let img = Tensor::<4>::zeros([2, 3, 32, 32], &device);
        let dsm = Tensor::<3>::full([2, 50, 3], 0.5, &device);
        let q = Tensor::<3>::random(
            [2, 20, 3],
            burn::tensor::Distribution::Uniform(0.0, 1.0),
            &device,
        );
        let out = net.forward(img, dsm, q);
        let grads = out.logits.powf_scalar(2.0).mean().backward();
        let g = net.layers[0].latent.weight.grad(&grads).unwrap();
        let g = g.into_data().try_to_vec::<f32>().unwrap();
        assert!(g.iter().all(|v| v.is_finite()), "non-finite gradient");
    }

    #[test]
    fn trees_are_independent_in_a_batch() {
        // Tree 0's outputs do not depend on tree 1's inputs (eval mode: BatchNorm uses its
        // running statistics on a device without autodiff).
        let device = Device::flex();
        let net = Network::new(&tiny(), &device);
        let (img, dsm, q) = random_inputs(2, 50, 20, &device);
        let a = net
            .forward(img.clone(), dsm.clone(), q.clone())
            .logits
            .narrow(0, 0, 1)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let img2 = Tensor::cat(
            vec![img.clone().narrow(0, 0, 1), img.narrow(0, 1, 1) * 0.5],
            0,
        );
        let b = net
            .forward(img2, dsm, q)
            .logits
            .narrow(0, 0, 1)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5));
    }
}
