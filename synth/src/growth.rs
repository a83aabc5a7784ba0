//! A parametric branching model in the spirit of Weber & Penn (1995): a trunk, whorled or
//! spiral first-order branches, two further orders, each branch a bent polyline of tapered
//! segments, lengths pruned to a species crown envelope, foliage clusters along the outer
//! twigs. Species differ in habit (envelope), branching (excurrent leader or a trunk that
//! splits into limbs), branch angles, bending, colours and cluster shapes, so they are told
//! apart in a side view.

use glam::DVec3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::species::{Habit, SPECIES, Species};

/// A wood segment: a tapered cylinder from `a` (radius `ra`) to `b` (radius `rb`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Capsule {
    pub a: DVec3,
    pub b: DVec3,
    pub ra: f64,
    pub rb: f64,
}

/// A foliage cluster: an ellipsoid of leaves with horizontal radius `rh`, vertical `rv`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Blob {
    pub c: DVec3,
    pub rh: f64,
    pub rv: f64,
    pub colour: [u8; 3],
}

/// One grown tree in its local frame: x east, y north, z up, the trunk's foot at the origin.
#[derive(Debug, Clone)]
pub struct TreeModel {
    pub species: usize,
    /// Target height, crown radius and crown base height (the envelope), metres.
    pub height: f64,
    pub crown_radius: f64,
    pub crown_base: f64,
    pub wood: Vec<Capsule>,
    pub foliage: Vec<Blob>,
    pub bark: [u8; 3],
}

struct Grower<'a> {
    sp: &'a Species,
    rng: &'a mut ChaCha8Rng,
    height: f64,
    radius: f64,
    base: f64,
    foliage_colour: [f64; 3],
    cluster: f64,
    wood: Vec<Capsule>,
    foliage: Vec<Blob>,
}

/// Unit vector at `polar` radians from `axis`, turned `azimuth` radians about it.
fn deviate(axis: DVec3, polar: f64, azimuth: f64) -> DVec3 {
    let axis = axis.normalize();
    let helper = if axis.z.abs() < 0.9 {
        DVec3::Z
    } else {
        DVec3::X
    };
    let u = axis.cross(helper).normalize();
    let v = axis.cross(u);
    (axis * polar.cos() + (u * azimuth.cos() + v * azimuth.sin()) * polar.sin()).normalize()
}

impl Grower<'_> {
    /// Allowed crown radius at height `z` (0 outside the crown's height range).
    fn envelope(&self, z: f64) -> f64 {
        if z < self.base * 0.85 || z > self.height {
            return 0.0;
        }
        let t = ((z - self.base) / (self.height - self.base)).max(0.0);
        self.radius * self.sp.habit.envelope(t)
    }

    fn inside(&self, p: DVec3) -> bool {
        p.truncate().length() <= self.envelope(p.z) + 0.05 * self.radius
    }

    /// Shortens a branch until its straight tip lies inside the envelope.
    fn prune(&self, start: DVec3, dir: DVec3, length: f64) -> f64 {
        let mut len = length;
        for _ in 0..12 {
            if self.inside(start + dir * len) {
                return len;
            }
            len *= 0.8;
        }
        len
    }

    fn leaf_colour(&mut self) -> [u8; 3] {
        let b = self.rng.random_range(0.85..1.15);
        let c = self.foliage_colour;
        [0, 1, 2].map(|i| (c[i] * b * self.rng.random_range(0.94..1.06)).clamp(0.0, 255.0) as u8)
    }

    fn add_cluster(&mut self, at: DVec3, scale: f64) {
        let r = self.cluster * scale * self.rng.random_range(0.75..1.25);
        let colour = self.leaf_colour();
        self.foliage.push(Blob {
            c: at,
            rh: r,
            rv: r * self.sp.cluster_flatness,
            colour,
        });
    }

    /// Grows one branch as a bent polyline; recurses into child orders; leaves foliage on
    /// the outer orders. Returns the tip.
    fn branch(&mut self, start: DVec3, dir: DVec3, length: f64, radius: f64, order: u32) -> DVec3 {
        let segments = ((length / 0.6).ceil() as usize).clamp(2, 8);
        let step = length / segments as f64;
        let mut pos = start;
        let mut d = dir.normalize();
        let mut points = vec![pos];
        let bend = self.sp.gravitropism * if order == 0 { 0.0 } else { 1.0 };
        for i in 0..segments {
            let jitter = DVec3::new(
                self.rng.random_range(-0.12..0.12),
                self.rng.random_range(-0.12..0.12),
                self.rng.random_range(-0.12..0.12),
            );
            d = (d
                + DVec3::Z * bend * step / length.max(1.0) * 2.0
                + jitter * (order.min(2) as f64) * 0.5)
                .normalize();
            let next = pos + d * step;
            let r0 = radius * (1.0 - i as f64 / segments as f64 * 0.8);
            let r1 = radius * (1.0 - (i + 1) as f64 / segments as f64 * 0.8);
            self.wood.push(Capsule {
                a: pos,
                b: next,
                ra: r0,
                rb: r1,
            });
            pos = next;
            points.push(pos);
        }
        let tip = pos;
        if order >= 1 {
            self.children(&points, length, radius, order);
        }
        tip
    }

    /// Child branches and foliage along a branch of order ≥ 1.
    fn children(&mut self, points: &[DVec3], length: f64, radius: f64, order: u32) {
        let along = |t: f64| {
            let f = t * (points.len() - 1) as f64;
            let i = (f.floor() as usize).min(points.len() - 2);
            points[i].lerp(points[i + 1], f - i as f64)
        };
        let dir_at = |t: f64| {
            let f = t * (points.len() - 1) as f64;
            let i = (f.floor() as usize).min(points.len() - 2);
            (points[i + 1] - points[i]).normalize()
        };
        let max_order = if self.sp.conifer { 2 } else { 3 };
        if order < max_order && length > 0.8 {
            let spacing = if order == 1 { 0.55 } else { 0.45 } * self.cluster.max(0.5) / 0.6;
            let count = ((length / spacing) as usize).clamp(1, 14);
            for k in 0..count {
                let t = 0.1 + 0.85 * (k as f64 + self.rng.random_range(0.0..1.0)) / count as f64;
                let start = along(t);
                let axis = dir_at(t);
                let polar = self.rng.random_range(35.0f64..65.0).to_radians();
                let azimuth = k as f64 * 2.399 + self.rng.random_range(-0.4..0.4);
                let mut d = deviate(axis, polar, azimuth);
                if self.sp.conifer {
                    d.z *= 0.3; // conifer laterals stay in the branch's plane
                    d = d.normalize();
                }
                let len = length * (1.0 - t).sqrt() * self.rng.random_range(0.5..0.8);
                let len = self.prune(start, d, len);
                if len > 0.15 {
                    self.branch(start, d, len, (radius * 0.5).max(0.008), order + 1);
                }
            }
        }
        // Foliage on the outer orders: conifers along orders 1–2, broadleaves on 2–3.
        let leafy = if self.sp.conifer {
            order >= 1
        } else {
            order >= 2
        };
        if leafy {
            let from = if order == max_order { 0.3 } else { 0.6 };
            let spacing = self.cluster * 1.3;
            let n = ((length * (1.0 - from) / spacing).ceil() as usize).max(1);
            for k in 0..n {
                let t = from + (1.0 - from) * (k as f64 + 0.5) / n as f64;
                let scale = if order == max_order { 1.0 } else { 0.8 };
                self.add_cluster(along(t), scale);
            }
        }
    }

    /// First-order branches on an excurrent leader: whorls (conifers) or a spiral.
    fn excurrent(&mut self, trunk_r: f64) {
        let leader_dir = DVec3::new(
            self.rng.random_range(-0.03..0.03),
            self.rng.random_range(-0.03..0.03),
            1.0,
        );
        self.branch(DVec3::ZERO, leader_dir, self.height, trunk_r, 0);
        let whorled = self.sp.conifer;
        let spacing = if whorled {
            self.rng.random_range(0.55..0.9) * (self.height / 20.0).clamp(0.7, 1.6)
        } else {
            0.45 * (self.height / 15.0).clamp(0.7, 1.6)
        };
        let mut z = self.base;
        let mut k = 0usize;
        while z < self.height * 0.97 {
            let per = if whorled {
                self.rng.random_range(4..=6)
            } else {
                1
            };
            let phase = self.rng.random_range(0.0..std::f64::consts::TAU);
            for j in 0..per {
                let azimuth = if whorled {
                    phase + j as f64 * std::f64::consts::TAU / per as f64
                } else {
                    k as f64 * 2.399
                };
                let angle = self
                    .rng
                    .random_range(self.sp.branch_angle_deg.0..self.sp.branch_angle_deg.1)
                    .to_radians();
                let d = DVec3::new(
                    angle.sin() * azimuth.cos(),
                    angle.sin() * azimuth.sin(),
                    angle.cos(),
                );
                let start = DVec3::new(0.0, 0.0, z);
                let reach = self
                    .envelope(z + 0.3 * self.envelope(z) * angle.cos())
                    .max(0.3);
                let f = self.rng.random_range(0.85..1.05);
                let len = self.prune(start, d, reach / angle.sin().max(0.2) * f);
                let r = (trunk_r * 0.35 * (1.0 - z / self.height)).max(0.015);
                self.branch(start, d, len, r, 1);
                k += 1;
            }
            z += spacing * self.rng.random_range(0.8..1.2);
        }
        // A tuft at the top of the leader.
        self.add_cluster(DVec3::new(0.0, 0.0, self.height - self.cluster * 0.6), 0.9);
    }

    /// A trunk that splits into limbs (broadleaves, stone pine).
    fn decurrent(&mut self, trunk_r: f64) {
        let split = self.base + (self.height - self.base) * self.rng.random_range(0.08..0.25);
        let top = self.branch(DVec3::ZERO, DVec3::new(0.0, 0.0, 1.0), split, trunk_r, 0);
        let limbs = match self.sp.habit {
            Habit::Umbrella => self.rng.random_range(4..=6),
            Habit::Spreading => self.rng.random_range(4..=6),
            _ => self.rng.random_range(3..=5),
        };
        let phase = self.rng.random_range(0.0..std::f64::consts::TAU);
        // A few low branches off the trunk below the split fill the lower crown.
        let low = if self.sp.habit == Habit::Umbrella {
            0
        } else {
            self.rng.random_range(2..=4)
        };
        for k in 0..low {
            let z = self.base + (split - self.base) * (k as f64 + 0.5) / low as f64;
            let az = phase + 1.0 + k as f64 * 2.399;
            let angle = self
                .rng
                .random_range(self.sp.branch_angle_deg.0..self.sp.branch_angle_deg.1)
                .to_radians();
            let d = DVec3::new(angle.sin() * az.cos(), angle.sin() * az.sin(), angle.cos());
            let start = DVec3::new(0.0, 0.0, z);
            let len = self.prune(
                start,
                d,
                self.envelope(z + 1.0).max(0.5) / angle.sin().max(0.3),
            );
            self.branch(start, d, len, trunk_r * 0.3, 1);
        }
        for j in 0..=limbs {
            // The last limb is the leader towards the apex.
            let (target_z, azimuth, reach) = if j == limbs {
                (self.height, 0.0, 0.0)
            } else {
                let tz = self.base + (self.height - self.base) * self.rng.random_range(0.3..0.85);
                let az = phase
                    + j as f64 * std::f64::consts::TAU / limbs as f64
                    + self.rng.random_range(-0.3..0.3);
                (
                    tz,
                    az,
                    self.envelope(tz) * self.rng.random_range(0.75..0.95),
                )
            };
            let target = DVec3::new(
                reach * azimuth.cos(),
                reach * azimuth.sin(),
                target_z - self.cluster * 0.5,
            );
            let d = (target - top).normalize();
            let len = (target - top).length();
            let r = trunk_r * if j == limbs { 0.55 } else { 0.45 };
            self.branch(top, d, len, r, 1);
        }
    }
}

/// What a tree draws before its branches: its size, crown base, tints and leaf-cluster
/// size. A twin ([`grow_with`] from another stream) shares them and nothing else.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TreeGlobals {
    pub height: f64,
    pub radius: f64,
    pub base: f64,
    tint: f64,
    cluster: f64,
    bark_tint: f64,
}

impl TreeGlobals {
    /// Draws the globals of a tree of species `species` (index into [`SPECIES`]).
    pub fn draw(species: usize, rng: &mut ChaCha8Rng) -> Self {
        let sp = &SPECIES[species];
        let height: f64 = rng.random_range(sp.height_m.0..sp.height_m.1);
        let radius = height * rng.random_range(sp.crown_ratio.0..sp.crown_ratio.1);
        let base = height * rng.random_range(sp.crown_base.0..sp.crown_base.1);
        let tint = rng.random_range(0.9..1.1);
        let cluster =
            rng.random_range(sp.cluster_m.0..sp.cluster_m.1) * (height / 20.0).clamp(0.7, 1.4);
        let bark_tint = rng.random_range(0.9..1.1);
        Self {
            height,
            radius,
            base,
            tint,
            cluster,
            bark_tint,
        }
    }
}

/// Grows a tree of species `species` (index into [`SPECIES`]).
pub fn grow(species: usize, rng: &mut ChaCha8Rng) -> TreeModel {
    let globals = TreeGlobals::draw(species, rng);
    grow_with(species, globals, rng)
}

/// Grows the branches and foliage of a tree with `globals` from `rng`.
pub fn grow_with(species: usize, globals: TreeGlobals, rng: &mut ChaCha8Rng) -> TreeModel {
    let sp = &SPECIES[species];
    let (height, radius, base) = (globals.height, globals.radius, globals.base);
    let trunk_r = 0.08 + 0.009 * height;
    let mut g = Grower {
        sp,
        rng,
        height,
        radius,
        base,
        foliage_colour: sp.foliage.map(|c| c as f64 * globals.tint),
        cluster: globals.cluster,
        wood: Vec::new(),
        foliage: Vec::new(),
    };
    if sp.excurrent {
        g.excurrent(trunk_r);
    } else {
        g.decurrent(trunk_r);
    }
    TreeModel {
        species,
        height,
        crown_radius: radius,
        crown_base: base,
        wood: g.wood,
        foliage: g.foliage,
        bark: sp
            .bark
            .map(|c| (c as f64 * globals.bark_tint).clamp(0.0, 255.0) as u8),
    }
}

impl TreeModel {
    /// The tree scaled by `f` about its foot (habit and proportions kept).
    pub fn scaled(&self, f: f64) -> TreeModel {
        TreeModel {
            height: self.height * f,
            crown_radius: self.crown_radius * f,
            crown_base: self.crown_base * f,
            wood: self
                .wood
                .iter()
                .map(|c| Capsule {
                    a: c.a * f,
                    b: c.b * f,
                    ra: c.ra * f,
                    rb: c.rb * f,
                })
                .collect(),
            foliage: self
                .foliage
                .iter()
                .map(|b| Blob {
                    c: b.c * f,
                    rh: b.rh * f,
                    rv: b.rv * f,
                    ..*b
                })
                .collect(),
            ..self.clone()
        }
    }

    /// Largest horizontal distance of the crown from the trunk axis, and the top.
    pub fn reach(&self) -> (f64, f64) {
        let r = self
            .foliage
            .iter()
            .map(|b| b.c.truncate().length() + b.rh)
            .fold(0.0, f64::max);
        let top = self
            .foliage
            .iter()
            .map(|b| b.c.z + b.rv)
            .fold(0.0, f64::max);
        (r, top)
    }

    /// Axis-aligned bounds of wood and foliage: (min, max).
    pub fn bounds(&self) -> (DVec3, DVec3) {
        let mut lo = DVec3::splat(f64::INFINITY);
        let mut hi = DVec3::splat(f64::NEG_INFINITY);
        for c in &self.wood {
            for (p, r) in [(c.a, c.ra), (c.b, c.rb)] {
                lo = lo.min(p - r);
                hi = hi.max(p + r);
            }
        }
        for b in &self.foliage {
            let e = DVec3::new(b.rh, b.rh, b.rv);
            lo = lo.min(b.c - e);
            hi = hi.max(b.c + e);
        }
        (lo, hi)
    }
}

#[cfg(test)]
mod twin_tests {
    use super::*;
    use rand::SeedableRng;

    /// A tree's globals drawn again from its stream grow, from another stream, a tree of
    /// exactly its size and crown base with other foliage.
    #[test]
    fn a_tree_grown_with_its_globals_from_another_stream_keeps_its_size() {
        let (sp, seed) = (4, 11);
        let tree = grow(sp, &mut ChaCha8Rng::seed_from_u64(seed));
        let globals = TreeGlobals::draw(sp, &mut ChaCha8Rng::seed_from_u64(seed));
        let twin = grow_with(sp, globals, &mut ChaCha8Rng::seed_from_u64(seed + 1));
        assert_eq!(
            (twin.height, twin.crown_radius, twin.crown_base, twin.bark),
            (tree.height, tree.crown_radius, tree.crown_base, tree.bark)
        );
        assert_ne!(twin.foliage[0].c, tree.foliage[0].c);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn every_species_grows_within_its_envelope() {
        for (i, sp) in SPECIES.iter().enumerate() {
            let mut rng = ChaCha8Rng::seed_from_u64(i as u64);
            let t = grow(i, &mut rng);
            assert!(!t.foliage.is_empty() && t.wood.len() > 10, "{}", sp.name);
            let (lo, hi) = t.bounds();
            assert!(lo.z > -0.5, "{}: below ground {}", sp.name, lo.z);
            assert!(
                hi.z <= t.height * 1.08 + 1.0 && hi.z >= t.height * 0.85,
                "{}: top {} vs {}",
                sp.name,
                hi.z,
                t.height
            );
            let half = (hi.x - lo.x).max(hi.y - lo.y) * 0.5;
            assert!(
                half <= t.crown_radius * 1.3 + 1.5,
                "{}: spread {half} vs crown {}",
                sp.name,
                t.crown_radius
            );
            assert!(
                half >= t.crown_radius * 0.4,
                "{}: spread {half} vs crown {}",
                sp.name,
                t.crown_radius
            );
        }
    }

    #[test]
    fn habits_differ_in_side_view() {
        // Height-to-width ratio: poplar tall and narrow, stone pine flat and wide.
        let ratio = |name: &str| {
            let i = SPECIES.iter().position(|s| s.name == name).unwrap();
            let t = grow(i, &mut ChaCha8Rng::seed_from_u64(3));
            let (lo, hi) = t.bounds();
            (hi.z - lo.z) / (hi.x - lo.x).max(hi.y - lo.y)
        };
        assert!(
            ratio("Poplar") > 2.5 * ratio("Stone Pine"),
            "{} {}",
            ratio("Poplar"),
            ratio("Stone Pine")
        );
        assert!(ratio("Fir") > ratio("Oak"));
    }

    #[test]
    fn deterministic() {
        let a = grow(4, &mut ChaCha8Rng::seed_from_u64(9));
        let b = grow(4, &mut ChaCha8Rng::seed_from_u64(9));
        assert_eq!(a.wood, b.wood);
        assert_eq!(a.foliage, b.foliage);
    }
}
