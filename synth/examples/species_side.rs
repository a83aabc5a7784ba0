//! Side views of one tree per species into one PNG (development aid).
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use treeon_synth::{growth, sampling, species::SPECIES, views};

fn main() {
    let out = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "species.png".into());
    let size = 200u32;
    let mut sheet = image::RgbImage::from_pixel(size * 6, size * 3, image::Rgb([255, 255, 255]));
    for (i, _) in SPECIES.iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(100 + i as u64);
        let t = growth::grow(i, &mut rng);
        let cloud = sampling::poisson_cloud(&t, 6000, &mut rng);
        let unit = views::UnitCube::of(&cloud);
        let img = views::side_view(&cloud, &unit, size, 1);
        image::imageops::overlay(
            &mut sheet,
            &img,
            ((i % 6) as u32 * size) as i64,
            ((i / 6) as u32 * size) as i64,
        );
    }
    sheet.save(out).unwrap();
}
