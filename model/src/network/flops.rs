//! Counting the network's arithmetic, for `treeon bench model`: the floating-point
//! operations of its convolutions and matrix products (2 per multiply-add), read off the
//! layers' actual weight shapes. Normalisations, activations and pooling are a few
//! operations per activation and are left out, as is usual for FLOP counts of networks.

use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::prelude::*;

use serde::Serialize;

use super::layers::Network;

/// FLOPs of one tree's pass through the network.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FlopCount {
    /// The ResNet trunk and projection head, once per tree.
    pub image_encoder: u64,
    /// The PointNet, once per tree.
    pub dsm_encoder: u64,
    /// The decoder layers' latent projections, once per tree.
    pub latent_projections: u64,
    /// The decoder, the heads and the refinement, per query point.
    pub per_query: u64,
}

impl FlopCount {
    /// All FLOPs of one tree decoded at `queries` points.
    pub fn per_tree(&self, queries: usize) -> u64 {
        self.image_encoder
            + self.dsm_encoder
            + self.latent_projections
            + self.per_query * queries as u64
    }
}

fn linear_flops(w: &burn::nn::Linear) -> u64 {
    let [i, o] = w.weight.dims();
    2 * (i * o) as u64
}

/// FLOPs of `c` on an input of `h × w`; returns them and the output size.
fn conv2d_flops(c: &Conv2d, (h, w): (usize, usize)) -> (u64, (usize, usize)) {
    let [cout, cin_g, kh, kw] = c.weight.dims();
    let (pt, pl, pb, pr) = match c.padding {
        PaddingConfig2d::Explicit(t, l, b, r) => (t, l, b, r),
        // Same keeps the size (stride 1); Valid pads nothing.
        PaddingConfig2d::Same => ((kh - 1) / 2, (kw - 1) / 2, kh / 2, kw / 2),
        PaddingConfig2d::Valid => (0, 0, 0, 0),
    };
    let out = |n: usize, a: usize, b: usize, k: usize, s: usize, d: usize| {
        (n + a + b).saturating_sub(d * (k - 1) + 1) / s + 1
    };
    let ho = out(h, pt, pb, kh, c.stride[0], c.dilation[0]);
    let wo = out(w, pl, pr, kw, c.stride[1], c.dilation[1]);
    (2 * (cout * cin_g * kh * kw * ho * wo) as u64, (ho, wo))
}

impl Network {
    /// The network's FLOPs for orthophoto crops of `image_px` and `dsm_points` DSM points.
    pub fn flops(&self, image_px: usize, dsm_points: usize) -> FlopCount {
        let e = &self.image;
        let (mut image, mut hw) = conv2d_flops(&e.stem, (image_px, image_px));
        // The 3 × 3 / 2 max-pool with padding 1.
        hw = (hw.0.div_ceil(2), hw.1.div_ceil(2));
        for b in &e.blocks {
            let (f1, out) = conv2d_flops(&b.conv1, hw);
            let (f2, _) = conv2d_flops(&b.conv2, out);
            image += f1 + f2;
            if let Some((d, _)) = &b.down {
                image += conv2d_flops(d, hw).0;
            }
            hw = out;
        }
        image += linear_flops(&e.head1) + linear_flops(&e.head2);
        let dsm = self
            .dsm
            .convs
            .iter()
            .map(|c| {
                let [o, i, k] = c.weight.dims();
                2 * (o * i * k * dsm_points) as u64
            })
            .sum();
        let latent_projections = self.layers.iter().map(|l| linear_flops(&l.latent)).sum();
        let per_query = self
            .layers
            .iter()
            .map(|l| linear_flops(&l.features))
            .sum::<u64>()
            + linear_flops(&self.occupancy)
            + linear_flops(&self.colour)
            + self
                .colour_mlp
                .as_ref()
                .map_or(0, |m| linear_flops(&m.hidden) + linear_flops(&m.out))
            + self
                .refine
                .iter()
                .map(|(l, _)| linear_flops(l))
                .sum::<u64>()
            + linear_flops(&self.refine_out);
        FlopCount {
            image_encoder: image,
            dsm_encoder: dsm,
            latent_projections,
            per_query,
        }
    }
}

/// This machine's `n × n` f32 matrix-product rate on `device`, GFLOP/s (best of `runs`),
/// the yardstick for how much of the hardware the network uses.
pub fn matmul_gflops(device: &Device, n: usize, runs: usize) -> f64 {
    let dist = burn::tensor::Distribution::Uniform(-1.0, 1.0);
    let b = Tensor::<2>::random([n, n], dist, device);
    // Each run multiplies a different matrix (made before the clock starts) and reads the
    // full product back, so that no backend can reuse an earlier result or skip the work (a
    // repeated identical product measured 33 TFLOP/s on lavapipe). The first run is a
    // warm-up (kernel compilation on wgpu).
    let lhs: Vec<Tensor<2>> = (0..=runs.max(1))
        .map(|_| {
            let a = Tensor::<2>::random([n, n], dist, device);
            let _ = a.clone().into_data();
            a
        })
        .collect();
    let mut best = f64::INFINITY;
    for (k, a) in lhs.into_iter().enumerate() {
        // Nothing queued before the clock starts; everything done when it stops.
        let _ = device.sync();
        let t = std::time::Instant::now();
        let product = a.matmul(b.clone());
        let _ = device.sync();
        let out = product.into_data();
        if k > 0 {
            best = best.min(t.elapsed().as_secs_f64());
        }
        assert_eq!(out.num_elements(), n * n);
    }
    2.0 * (n as f64).powi(3) / best / 1e9
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::ModelConfig;

    #[test]
    fn resnet18_counts_as_published() {
        // ResNet-18 at 224 px: 1.82 GMAC = 3.64 GFLOP for the trunk (torchvision's count,
        // without the 1000-way classifier); our head adds 2 · (512·1024 + 1024·1024).
        let c = ModelConfig::paper();
        let net = Network::new(&c, &Device::flex());
        let f = net.flops(224, c.dsm_points);
        let head = 2 * (512 * 1024 + 1024 * 1024) as u64;
        let trunk = f.image_encoder - head;
        assert!(
            (trunk as f64 / 3.628e9 - 1.0).abs() < 0.01,
            "ResNet-18 trunk: {trunk} FLOPs"
        );
        // PointNet 3 → 64 → 128 → 1024 over 6000 points.
        assert_eq!(
            f.dsm_encoder,
            2 * 6000 * (3 * 64 + 64 * 128 + 128 * 1024) as u64
        );
        // Decoder per query: 153 → 512 → 512 → 256 → 256 → 128 → 64, heads, refinement.
        let dec = 153 * 512 + 512 * 512 + 512 * 256 + 256 * 256 + 256 * 128 + 128 * 64;
        let heads = 64 + (64 + 153) * 3 + 64 * 64 + 64 * 32 + 32;
        assert_eq!(f.per_query, 2 * (dec + heads) as u64);
        assert_eq!(
            f.latent_projections,
            2 * 2048 * (512 + 512 + 256 + 256 + 128 + 64) as u64
        );
    }
}
