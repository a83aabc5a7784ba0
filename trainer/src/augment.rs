//! Orthophoto augmentations that span real imagery: national orthophotos come at 0.1–0.5 m
//! per pixel, in other colour temperatures and saturations, blurred, JPEG-compressed and
//! noisy. Applied per tree and epoch to the `[3, px, px]` image the network sees; the
//! geometry is untouched, so the labels stay valid.

use image::codecs::jpeg::{JpegDecoder, JpegEncoder};
use image::imageops::FilterType;
use image::{ImageDecoder, RgbImage};
use rand::Rng;

/// One random augmentation of `img` (`[3, px, px]` in [0, 1]).
pub fn augment(img: &[f32], px: usize, rng: &mut impl Rng) -> Vec<f32> {
    let mut rgb = treeon_model::image_from_data(img, px);
    // Resolution: a coarser orthophoto (down to 0.6 of the pixels: 0.3 m → 0.5 m) brought
    // back to the network's size.
    if rng.random_bool(0.4) {
        let f = rng.random_range(0.55..1.0);
        let small = ((px as f64 * f).round() as u32).max(8);
        rgb = image::imageops::resize(&rgb, small, small, FilterType::Triangle);
        rgb = image::imageops::resize(&rgb, px as u32, px as u32, FilterType::Triangle);
    }
    if rng.random_bool(0.3) {
        rgb = image::imageops::blur(&rgb, rng.random_range(0.3..1.2));
    }
    if rng.random_bool(0.3) {
        rgb = jpeg_round_trip(&rgb, rng.random_range(30..90)).unwrap_or(rgb);
    }
    let mut out = treeon_model::image_data(&rgb, px);
    colour(&mut out, px * px, rng);
    out
}

/// Colour temperature (red against blue), brightness, saturation, gamma and sensor noise.
fn colour(data: &mut [f32], n: usize, rng: &mut impl Rng) {
    let warm: f32 = rng.random_range(-0.12..0.12);
    let bright: f32 = rng.random_range(0.75..1.25);
    let gains = [bright * (1.0 + warm), bright, bright * (1.0 - warm)];
    let sat: f32 = rng.random_range(0.55..1.35);
    let gamma: f32 = rng.random_range(0.8..1.25);
    let noise: f32 = rng.random_range(0.0..0.025);
    for i in 0..n {
        let c = [data[i], data[n + i], data[2 * n + i]];
        let lum = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2];
        for (k, v) in c.into_iter().enumerate() {
            let s = lum + sat * (v - lum);
            let g = (s * gains[k]).clamp(0.0, 1.0).powf(gamma);
            let e = noise * (rng.random::<f32>() - 0.5) * 3.46;
            data[k * n + i] = (g + e).clamp(0.0, 1.0);
        }
    }
}

fn jpeg_round_trip(img: &RgbImage, quality: u8) -> Option<RgbImage> {
    let mut bytes = Vec::new();
    JpegEncoder::new_with_quality(&mut bytes, quality)
        .encode_image(img)
        .ok()?;
    let dec = JpegDecoder::new(std::io::Cursor::new(bytes)).ok()?;
    let (w, h) = dec.dimensions();
    let mut buf = vec![0; dec.total_bytes() as usize];
    dec.read_image(&mut buf).ok()?;
    RgbImage::from_raw(w, h, buf)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn augmented_images_keep_their_shape_and_range_and_vary() {
        let px = 32;
        let img: Vec<f32> = (0..3 * px * px).map(|i| (i % 97) as f32 / 97.0).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let a = augment(&img, px, &mut rng);
        let b = augment(&img, px, &mut rng);
        assert_eq!(a.len(), img.len());
        assert!(a.iter().all(|v| (0.0..=1.0).contains(v)));
        assert_ne!(a, b);
        // Not noise: the augmented image still follows the original.
        let mean_diff =
            a.iter().zip(&img).map(|(x, y)| (x - y).abs()).sum::<f32>() / img.len() as f32;
        assert!(mean_diff < 0.3, "{mean_diff}");
    }

    #[test]
    fn a_jpeg_round_trip_is_close() {
        let img = RgbImage::from_fn(16, 16, |x, y| image::Rgb([x as u8 * 15, y as u8 * 15, 90]));
        let back = jpeg_round_trip(&img, 90).unwrap();
        assert_eq!(back.dimensions(), (16, 16));
        let d: i32 = img
            .pixels()
            .zip(back.pixels())
            .map(|(a, b)| (a.0[0] as i32 - b.0[0] as i32).abs())
            .max()
            .unwrap();
        assert!(d < 40, "{d}");
    }
}
