//! Value noise: a hashed lattice with smooth interpolation, summed over octaves. Written here
//! because the generator needs exactly reproducible noise keyed by a seed, and that is a few
//! lines.

/// A 2D fractal value-noise field.
#[derive(Debug, Clone, Copy)]
pub struct Noise {
    seed: u64,
    /// Wavelength of the first octave, in the caller's units.
    pub wavelength: f64,
    pub octaves: u32,
}

fn hash(seed: u64, x: i64, y: i64) -> f64 {
    // SplitMix64 over the lattice coordinates.
    let mut z = seed
        ^ (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

impl Noise {
    pub fn new(seed: u64, wavelength: f64, octaves: u32) -> Self {
        Self {
            seed,
            wavelength,
            octaves,
        }
    }

    fn lattice(&self, seed: u64, x: f64, y: f64) -> f64 {
        let (x0, y0) = (x.floor(), y.floor());
        let (tx, ty) = (x - x0, y - y0);
        let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
        let (ix, iy) = (x0 as i64, y0 as i64);
        let a = hash(seed, ix, iy);
        let b = hash(seed, ix + 1, iy);
        let c = hash(seed, ix, iy + 1);
        let d = hash(seed, ix + 1, iy + 1);
        (a + (b - a) * sx) * (1.0 - sy) + (c + (d - c) * sx) * sy
    }

    /// Noise in [-1, 1] at (x, y).
    pub fn at(&self, x: f64, y: f64) -> f64 {
        let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0 / self.wavelength);
        for o in 0..self.octaves {
            sum += amp * (self.lattice(self.seed.wrapping_add(o as u64), x * f, y * f) * 2.0 - 1.0);
            norm += amp;
            amp *= 0.5;
            f *= 2.0;
        }
        sum / norm
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounded_deterministic_and_seeded() {
        let n = Noise::new(1, 50.0, 4);
        let m = Noise::new(2, 50.0, 4);
        let mut differs = false;
        for i in 0..1000 {
            let (x, y) = (i as f64 * 1.37, i as f64 * 0.71);
            let v = n.at(x, y);
            assert!((-1.0..=1.0).contains(&v));
            assert_eq!(v, n.at(x, y));
            differs |= (v - m.at(x, y)).abs() > 1e-9;
        }
        assert!(differs);
    }

    #[test]
    fn continuous() {
        let n = Noise::new(3, 10.0, 3);
        for i in 0..100 {
            let x = i as f64 * 0.913;
            assert!((n.at(x, 5.0) - n.at(x + 1e-4, 5.0)).abs() < 1e-2);
        }
    }
}
