//! The 17 species of the TreeON paper, and Norway spruce, with the parameters of their habit.
//!
//! Values are plausible ranges for open-grown trees of central Europe (habit, height, crown
//! width to height ratio, crown base, branch angles, bark and foliage colours); the
//! generator draws each tree's parameters inside them. Spruce is not in the paper's list:
//! it is the commonest conifer of the forests treeon maps, and its crown (near-cylindrical
//! below, a pointed paraboloid above) is the one real height models show (docs/evaluation.md).

use serde::Serialize;

/// The crown envelope: how wide the crown is at each relative height.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Habit {
    /// Widest at the base, pointed top (fir).
    Conical,
    /// Near-cylindrical lower crown under a pointed paraboloid (spruce).
    Spruce,
    /// Broad ovoid (beech, linden, hornbeam, maples, alder).
    Ovoid,
    /// Broad, round and wide-spreading (oak, plane, elm, ash).
    Spreading,
    /// Narrow and tall (Lombardy poplar).
    Columnar,
    /// Narrow ovoid with drooping branch tips (birch, aspen).
    NarrowOvoid,
    /// Irregular, round-topped with a long bare trunk (Scots and Austrian pine).
    RoundPine,
    /// Flat, wide umbrella on a tall bare trunk (stone pine).
    Umbrella,
}

impl Habit {
    /// Relative crown radius (0–1) at relative height `t` in the crown (0 = crown base,
    /// 1 = apex).
    pub fn envelope(self, t: f64) -> f64 {
        let t = t.clamp(0.0, 1.0);
        let pi = std::f64::consts::PI;
        match self {
            Habit::Conical => (1.0 - t).powf(0.9) * (0.6 + 0.4 * (t * 6.0).min(1.0)),
            // Full width up to 40 % of the crown, then r ∝ (1 − t)^0.6 to the apex: the
            // shape kootenay's height model shows (full width to ~55 % of the height).
            Habit::Spruce => {
                if t < 0.4 {
                    0.88 + 0.12 * t / 0.4
                } else {
                    ((1.0 - t) / 0.6).powf(0.6)
                }
            }
            Habit::Ovoid => (pi * t.powf(0.85)).sin().max(0.0).powf(0.75),
            Habit::Spreading => (pi * t.powf(0.75)).sin().max(0.0).powf(0.5),
            Habit::Columnar => (pi * t.powf(0.9)).sin().max(0.0).powf(0.7),
            Habit::NarrowOvoid => (pi * t.powf(1.1)).sin().max(0.0).powf(0.8),
            Habit::RoundPine => (pi * t.powf(0.7)).sin().max(0.0).powf(0.6),
            Habit::Umbrella => {
                if t < 0.55 {
                    0.35 + 0.65 * (t / 0.55).powf(0.6)
                } else {
                    (1.0 - ((t - 0.55) / 0.45).powi(2)).max(0.0).sqrt()
                }
            }
        }
    }
}

/// One species' parameter ranges.
#[derive(Debug, Clone, Serialize)]
pub struct Species {
    pub name: &'static str,
    pub conifer: bool,
    pub habit: Habit,
    /// Height range, metres.
    pub height_m: (f64, f64),
    /// Crown radius as a fraction of the height.
    pub crown_ratio: (f64, f64),
    /// Crown base height as a fraction of the height.
    pub crown_base: (f64, f64),
    /// Angle of first-order branches from the vertical, degrees (90 = horizontal).
    pub branch_angle_deg: (f64, f64),
    /// Upward (+) or downward (−) bending of branches along their length.
    pub gravitropism: f64,
    /// Excurrent (a leader to the apex: conifers, poplar) or decurrent (the trunk splits).
    pub excurrent: bool,
    pub bark: [u8; 3],
    pub foliage: [u8; 3],
    /// Foliage cluster radius, metres.
    pub cluster_m: (f64, f64),
    /// Vertical / horizontal radius of foliage clusters (< 1: flat sprays).
    pub cluster_flatness: f64,
}

/// One table row: the arguments are the fields of [`Species`] in order, so the table below
/// reads as a table.
#[allow(clippy::too_many_arguments)]
const fn sp(
    name: &'static str,
    conifer: bool,
    habit: Habit,
    height_m: (f64, f64),
    crown_ratio: (f64, f64),
    crown_base: (f64, f64),
    branch_angle_deg: (f64, f64),
    gravitropism: f64,
    excurrent: bool,
    bark: [u8; 3],
    foliage: [u8; 3],
    cluster_m: (f64, f64),
    cluster_flatness: f64,
) -> Species {
    Species {
        name,
        conifer,
        habit,
        height_m,
        crown_ratio,
        crown_base,
        branch_angle_deg,
        gravitropism,
        excurrent,
        bark,
        foliage,
        cluster_m,
        cluster_flatness,
    }
}

use Habit::*;

/// The paper's 17 species and spruce: 13 broadleaves, 5 conifers.
pub const SPECIES: [Species; 18] = [
    sp(
        "Beech",
        false,
        Ovoid,
        (15.0, 40.0),
        (0.26, 0.34),
        (0.15, 0.3),
        (45.0, 65.0),
        0.15,
        false,
        [128, 124, 116],
        [62, 104, 44],
        (0.6, 1.1),
        0.75,
    ),
    sp(
        "Oak",
        false,
        Spreading,
        (12.0, 35.0),
        (0.32, 0.42),
        (0.15, 0.3),
        (55.0, 80.0),
        0.05,
        false,
        [92, 84, 72],
        [58, 92, 40],
        (0.7, 1.2),
        0.8,
    ),
    sp(
        "Birch",
        false,
        NarrowOvoid,
        (8.0, 25.0),
        (0.16, 0.22),
        (0.2, 0.4),
        (35.0, 55.0),
        -0.25,
        true,
        [214, 210, 200],
        [108, 140, 58],
        (0.4, 0.7),
        0.7,
    ),
    sp(
        "Hornbeam",
        false,
        Ovoid,
        (8.0, 25.0),
        (0.25, 0.32),
        (0.15, 0.3),
        (40.0, 60.0),
        0.15,
        false,
        [118, 116, 108],
        [70, 110, 46],
        (0.5, 0.9),
        0.75,
    ),
    sp(
        "Alder",
        false,
        NarrowOvoid,
        (8.0, 25.0),
        (0.18, 0.24),
        (0.2, 0.35),
        (45.0, 65.0),
        0.0,
        true,
        [86, 78, 70],
        [48, 84, 40],
        (0.5, 0.8),
        0.8,
    ),
    sp(
        "Aspen",
        false,
        NarrowOvoid,
        (10.0, 25.0),
        (0.15, 0.21),
        (0.3, 0.5),
        (35.0, 55.0),
        0.1,
        true,
        [170, 168, 150],
        [96, 134, 60],
        (0.4, 0.7),
        0.75,
    ),
    sp(
        "Poplar",
        false,
        Columnar,
        (15.0, 35.0),
        (0.07, 0.11),
        (0.08, 0.2),
        (10.0, 25.0),
        0.4,
        true,
        [110, 104, 92],
        [74, 112, 52],
        (0.4, 0.7),
        0.9,
    ),
    sp(
        "Ash",
        false,
        Spreading,
        (12.0, 35.0),
        (0.25, 0.33),
        (0.25, 0.4),
        (40.0, 60.0),
        0.2,
        false,
        [124, 120, 108],
        [82, 120, 56],
        (0.5, 0.9),
        0.6,
    ),
    sp(
        "Linden",
        false,
        Ovoid,
        (12.0, 35.0),
        (0.26, 0.33),
        (0.15, 0.3),
        (50.0, 70.0),
        0.05,
        false,
        [104, 96, 86],
        [72, 114, 46],
        (0.6, 1.0),
        0.8,
    ),
    sp(
        "Elm",
        false,
        Spreading,
        (12.0, 35.0),
        (0.28, 0.36),
        (0.2, 0.35),
        (35.0, 55.0),
        0.3,
        false,
        [96, 88, 78],
        [64, 100, 44],
        (0.5, 0.9),
        0.7,
    ),
    sp(
        "Maple",
        false,
        Ovoid,
        (10.0, 30.0),
        (0.27, 0.34),
        (0.15, 0.3),
        (45.0, 65.0),
        0.1,
        false,
        [112, 104, 94],
        [74, 118, 48],
        (0.6, 1.0),
        0.75,
    ),
    sp(
        "Field Maple",
        false,
        Ovoid,
        (5.0, 15.0),
        (0.3, 0.38),
        (0.1, 0.25),
        (50.0, 70.0),
        0.05,
        false,
        [116, 100, 84],
        [88, 122, 54],
        (0.4, 0.7),
        0.8,
    ),
    sp(
        "Plane",
        false,
        Spreading,
        (15.0, 40.0),
        (0.3, 0.38),
        (0.15, 0.3),
        (45.0, 65.0),
        0.1,
        false,
        [168, 158, 128],
        [80, 118, 52],
        (0.7, 1.2),
        0.75,
    ),
    sp(
        "Fir",
        true,
        Conical,
        (15.0, 50.0),
        (0.12, 0.17),
        (0.05, 0.2),
        (80.0, 100.0),
        -0.05,
        true,
        [96, 90, 84],
        [30, 62, 40],
        (0.35, 0.6),
        0.45,
    ),
    sp(
        "Spruce",
        true,
        Spruce,
        (12.0, 45.0),
        (0.11, 0.16),
        (0.05, 0.25),
        (75.0, 100.0),
        -0.2,
        true,
        [108, 86, 72],
        [28, 56, 36],
        (0.3, 0.55),
        0.5,
    ),
    sp(
        "Austrian Pine",
        true,
        RoundPine,
        (10.0, 35.0),
        (0.2, 0.26),
        (0.35, 0.55),
        (60.0, 80.0),
        0.15,
        true,
        [74, 66, 60],
        [34, 66, 36],
        (0.5, 0.8),
        0.7,
    ),
    sp(
        "Scots Pine",
        true,
        RoundPine,
        (10.0, 35.0),
        (0.16, 0.22),
        (0.5, 0.7),
        (60.0, 85.0),
        0.1,
        true,
        [176, 108, 66],
        [58, 84, 50],
        (0.5, 0.8),
        0.65,
    ),
    sp(
        "Stone Pine",
        true,
        Umbrella,
        (8.0, 25.0),
        (0.35, 0.45),
        (0.55, 0.72),
        (40.0, 60.0),
        0.25,
        false,
        [110, 82, 62],
        [46, 80, 42],
        (0.7, 1.1),
        0.55,
    ),
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eighteen_species_five_conifers_valid_ranges() {
        assert_eq!(SPECIES.len(), 18);
        assert_eq!(SPECIES.iter().filter(|s| s.conifer).count(), 5);
        for s in &SPECIES {
            assert!(s.height_m.0 >= 5.0 && s.height_m.1 <= 50.0, "{}", s.name);
            for (a, b) in [
                s.height_m,
                s.crown_ratio,
                s.crown_base,
                s.branch_angle_deg,
                s.cluster_m,
            ] {
                assert!(a < b, "{}", s.name);
            }
        }
    }

    #[test]
    fn envelopes_are_bounded_and_shaped() {
        for h in [
            Conical,
            Spruce,
            Ovoid,
            Spreading,
            Columnar,
            NarrowOvoid,
            RoundPine,
            Umbrella,
        ] {
            for i in 0..=100 {
                let w = h.envelope(i as f64 / 100.0);
                assert!((0.0..=1.0 + 1e-9).contains(&w), "{h:?} {w}");
            }
        }
        // Fir is widest low down, the stone pine high up.
        assert!(Conical.envelope(0.15) > Conical.envelope(0.7));
        assert!(Umbrella.envelope(0.6) > Umbrella.envelope(0.2));
        // Spruce keeps its width through the lower crown, then tapers to a point.
        assert!(Spruce.envelope(0.05) > 0.85 && Spruce.envelope(0.39) > 0.99);
        assert!(Spruce.envelope(0.7) < 0.8 && Spruce.envelope(0.97) < 0.2);
    }
}
