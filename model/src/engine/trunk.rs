//! The bare trunk under the crown drawn as a trunk. The network's occupancy labels dilate
//! the truth by τ (about 0.4 m on a 15 m tree), wider than any trunk, and the stem's queries
//! scatter over their cylinder: a cloud's trunk comes out twice the truth's width and
//! ragged. Under the crown's lowest slice (the first wide or dense one) the points are put
//! back on a straight, upright, tapering trunk under the crown's centre, of the width field
//! allometry gives the tree's size, each keeping its height and colour (docs/evaluation.md,
//! "Trunks as trunks").

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::queries::HeightEnvelope;
use crate::{HeightPatch, TreeCloud};

/// Height of the slices the trunk is found in, metres.
const SLICE_M: f32 = 0.5;
/// The most of a cloud's points a trunk's slice holds (on the tuning set nearly every slice
/// in the truth's bare trunk holds under it, most of the crown's well over it); on a tree of
/// over 50 slices, half an even share of them ([`find`]).
const TRUNK_SHARE: f32 = 0.01;
/// Breast height, where a stem diameter is measured, metres.
const BREAST_HEIGHT_M: f32 = 1.3;

/// Stem diameter at breast height from the tree's height and crown diameter: Jucker et al.
/// (2017, Global Change Biology 23, 177–190), the pooled equation D = 0.557 (H × CD)^0.809
/// (D in cm, H and CD in m), its median (no log-bias correction). Metres.
pub(crate) fn stem_diameter_m(height_m: f32, crown_diameter_m: f32) -> f32 {
    0.557 * (height_m * crown_diameter_m).max(0.0).powf(0.809) / 100.0
}

/// The tree's height (the highest crown cell) and crown diameter (of the circle of the
/// crown cells' area) from its height patch; None without crown cells.
fn size_of(chm: &HeightPatch) -> Option<(f32, f32)> {
    let n = chm.crown.iter().filter(|c| **c).count();
    let area = n as f32 * chm.cell_m * chm.cell_m;
    (n > 0).then(|| (chm.crown_top(), 2.0 * (area / std::f32::consts::PI).sqrt()))
}

/// The median of `v` (empty: 0), reordering it.
fn median(v: &mut [f32]) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, f32::total_cmp).1
}

/// The trunk's points: from the ground up, every slice of [`SLICE_M`] whose points lie,
/// three in four of them, within `widest_m` of their median (x, y), and that holds at most
/// [`TRUNK_SHARE`] of the cloud's points (at most half an even share of the tree's slices
/// on a tree of over 50 of them, whose crown spreads thinner), up to the first slice that
/// does not (the crown's
/// base: a slim crown is narrow too, but dense) or the tree's `top`; an empty slice does not
/// end the trunk. Of those slices, the points within `widest_m` of their slice's median
/// (farther ones belong to something else: a low branch); empty when the lowest slice with
/// points is already wide. (A trunk's slice holds 4–20 points: at nine in ten within the
/// width, one or two strays ended about twice as many of the tuning set's trunks under
/// half their height.) Points under the ground (the envelope admits a little) count in the
/// lowest slice.
fn find(positions: &[[f32; 3]], top: f32, widest_m: f32) -> Vec<usize> {
    let slices = (top / SLICE_M).ceil().max(1.0) as usize;
    let densest = TRUNK_SHARE.min(0.5 / slices as f32) * positions.len() as f32;
    let mut by_slice: Vec<Vec<usize>> = vec![Vec::new(); slices];
    for (i, p) in positions.iter().enumerate() {
        if p[2] < top {
            by_slice[((p[2].max(0.0) / SLICE_M) as usize).min(slices - 1)].push(i);
        }
    }
    let mut chosen = Vec::new();
    for slice in &by_slice {
        if slice.is_empty() {
            continue;
        }
        let centre =
            [0, 1].map(|a| median(&mut slice.iter().map(|&i| positions[i][a]).collect::<Vec<_>>()));
        let dist = |i: usize| (positions[i][0] - centre[0]).hypot(positions[i][1] - centre[1]);
        let mut d: Vec<f32> = slice.iter().map(|&i| dist(i)).collect();
        let p75 = {
            let at = (d.len() * 3).div_ceil(4).saturating_sub(1);
            *d.select_nth_unstable_by(at, f32::total_cmp).1
        };
        if p75 > widest_m || slice.len() as f32 > densest {
            break;
        }
        chosen.extend(slice.iter().copied().filter(|&i| dist(i) <= widest_m));
    }
    chosen
}

/// The trunk's radius at height `z` of a tree `top` metres tall whose radius at breast
/// height is `r_breast`: that radius up to breast height, narrowing linearly to 0 at the top.
fn radius_at(r_breast: f32, top: f32, z: f32) -> f32 {
    r_breast * ((top - z) / (top - BREAST_HEIGHT_M)).clamp(0.0, 1.0)
}

/// Puts the cloud's bare trunk ([`find`], `widest_m` wide at most) on an upright trunk
/// under `centre`, the crown's ([`super::queries::crown_centre`]: the trunk's foot lies
/// nearer it than to the network's trunk points) of [`stem_diameter_m`] at breast height and below, narrowing
/// linearly to nothing at the tree's top ([`radius_at`]): each point keeps its height and
/// colour and goes to a random side (the network's scatter says nothing of it), its normal
/// pointing outwards; one whose
/// place the `envelope` does not admit stays where it was. The tree's size comes from `chm`.
pub(crate) fn shape(
    cloud: &mut TreeCloud,
    chm: &HeightPatch,
    centre: [f32; 2],
    envelope: Option<&HeightEnvelope>,
    widest_m: f32,
    rng: &mut ChaCha8Rng,
) {
    let Some((top, crown_d)) = size_of(chm).filter(|(top, _)| *top > BREAST_HEIGHT_M) else {
        return;
    };
    let r_breast = stem_diameter_m(top, crown_d) / 2.0;
    for i in find(&cloud.positions, top, widest_m) {
        let z = cloud.positions[i][2];
        let a = std::f32::consts::TAU * rng.random::<f32>();
        let r = radius_at(r_breast, top, z);
        let p = [centre[0] + r * a.cos(), centre[1] + r * a.sin(), z];
        if envelope.is_none_or(|env| env.admits(p)) {
            cloud.positions[i] = p;
            if let Some(n) = cloud.normals.get_mut(i) {
                *n = [a.cos(), a.sin(), 0.0];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::queries::crown_centre;
    use super::*;
    use rand::SeedableRng;

    /// A flat crown of `cells` × `cells` 1 m cells at `top` metres.
    fn patch(cells: usize, top: f32) -> HeightPatch {
        HeightPatch {
            cell_m: 1.0,
            width: cells,
            height: cells,
            origin: [-(cells as f32) / 2.0, cells as f32 / 2.0],
            heights: vec![top; cells * cells],
            crown: vec![true; cells * cells],
        }
    }

    fn cloud_of(points: Vec<[f32; 3]>) -> TreeCloud {
        let n = points.len();
        TreeCloud {
            id: 1,
            positions: points,
            colours: vec![[90, 70, 50]; n],
            normals: vec![[0.0, 0.0, 1.0]; n],
        }
    }

    /// [`shape`] about the crown's centre, without an envelope.
    fn shape_about_centre(
        cloud: &mut TreeCloud,
        chm: &HeightPatch,
        widest_m: f32,
        rng: &mut ChaCha8Rng,
    ) {
        shape(cloud, chm, crown_centre(chm), None, widest_m, rng);
    }

    #[test]
    fn the_stem_diameter_follows_the_pooled_allometry() {
        // H × CD = 100: 0.557 · 100^0.809 = 23.1 cm.
        assert!((stem_diameter_m(20.0, 5.0) - 0.2308).abs() < 1e-3);
        assert!(stem_diameter_m(30.0, 10.0) > stem_diameter_m(15.0, 5.0));
        assert_eq!(stem_diameter_m(0.0, 5.0), 0.0);
        let (top, d) = size_of(&patch(4, 12.0)).unwrap();
        assert_eq!(top, 12.0);
        assert!((d - 2.0 * (16.0 / std::f32::consts::PI).sqrt()).abs() < 1e-5);
    }

    /// `n` points of a crown `radius_m` wide from `low` to `high` metres.
    fn crown(n: usize, radius_m: f32, low: f32, high: f32, rng: &mut ChaCha8Rng) -> Vec<[f32; 3]> {
        (0..n)
            .map(|i| {
                let (r, a) = (radius_m * rng.random::<f32>().sqrt(), i as f32);
                [
                    r * a.cos(),
                    r * a.sin(),
                    low + (high - low) * rng.random::<f32>(),
                ]
            })
            .collect()
    }

    #[test]
    fn the_trunk_keeps_its_breast_height_radius_below_it_and_narrows_to_the_top() {
        assert_eq!(radius_at(0.1, 11.3, 0.0), 0.1);
        assert_eq!(radius_at(0.1, 11.3, BREAST_HEIGHT_M), 0.1);
        assert!((radius_at(0.1, 11.3, 6.3) - 0.05).abs() < 1e-6);
        assert_eq!(radius_at(0.1, 11.3, 11.3), 0.0);
        assert_eq!(radius_at(0.1, 11.3, 12.0), 0.0);
        // A tree just over breast height: no wider at its foot.
        assert_eq!(radius_at(0.1, 1.31, 0.0), 0.1);
    }

    #[test]
    fn a_slice_is_trunk_while_three_in_four_of_its_points_are_within_the_width() {
        // Slice 0: 6 of 8 points on the axis, 2 a metre out; slice 1: 5 of 8, 3 out; a crown
        // of 4 000 points above 2 m keeps every slice's share small. Slice 0 is trunk (the
        // two far points not among its points), slice 1 ends it; one point under the
        // ground counts in slice 0.
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut pts = Vec::new();
        for (k, far) in [(0, 2), (1, 3)] {
            for j in 0..8 {
                let x = if j < far { 1.0 } else { 0.0 };
                pts.push([x, 0.0, k as f32 * SLICE_M + 0.05 * j as f32]);
            }
        }
        pts.push([0.0, 0.0, -0.2]);
        pts.extend(crown(4_000, 3.0, 2.0, 8.0, &mut rng));
        assert_eq!(find(&pts, 8.0, 0.5), vec![2, 3, 4, 5, 6, 7, 16]);
    }

    #[test]
    fn a_ragged_trunk_becomes_upright_and_thin_under_the_crown_centre() {
        // A trunk scattered over 0.5 m about a line leaning 0.1 m per metre up to 4 m, a crown
        // 3 m wide above; the crown's cells all of one height, so its centre is the patch's
        // (1, 0) m east of the origin.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut pts = Vec::new();
        for i in 0..200 {
            let z = 4.0 * i as f32 / 200.0;
            let (r, a) = (
                0.5 * rng.random::<f32>(),
                std::f32::consts::TAU * rng.random::<f32>(),
            );
            pts.push([0.1 * z + r * a.cos(), r * a.sin(), z]);
        }
        let trunk = pts.len();
        pts.extend(crown(4_000, 3.0, 4.0, 10.0, &mut rng));
        assert_eq!(find(&pts, 10.0, 1.0), (0..trunk).collect::<Vec<_>>());
        let above: Vec<[f32; 3]> = pts[trunk..].to_vec();
        let heights: Vec<f32> = pts.iter().map(|p| p[2]).collect();
        let mut cloud = cloud_of(pts);
        let mut chm = patch(6, 10.0);
        chm.origin[0] += 1.0;
        assert_eq!(crown_centre(&chm), [1.0, 0.0]);
        shape_about_centre(&mut cloud, &chm, 1.0, &mut rng);
        let r = stem_diameter_m(10.0, 2.0 * (36.0 / std::f32::consts::PI).sqrt()) / 2.0;
        let mut east = 0;
        for ((p, n), z) in cloud.positions[..trunk]
            .iter()
            .zip(&cloud.normals)
            .zip(&heights)
        {
            let taper = radius_at(r, 10.0, p[2]);
            let d = (p[0] - 1.0).hypot(p[1]);
            assert!(
                (d - taper).abs() < 1e-4,
                "{p:?} at {d} from the axis, not {taper}"
            );
            assert_eq!(p[2], *z);
            assert!(n[2].abs() < 1e-6 && (n[0].hypot(n[1]) - 1.0).abs() < 1e-5);
            assert!((n[0] - (p[0] - 1.0) / d).abs() < 1e-3, "outwards");
            east += usize::from(p[0] > 1.0);
        }
        assert!(
            (70..130).contains(&east),
            "all round the trunk: {east} of 200 east"
        );
        assert_eq!(
            &cloud.positions[trunk..],
            &above[..],
            "the crown is left as it was"
        );
        assert!(cloud.colours.iter().all(|c| *c == [90, 70, 50]));
    }

    #[test]
    fn a_crown_down_to_the_ground_a_slim_crown_or_a_far_point_is_left_alone() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        // A spruce's skirt: wide from the ground up.
        let skirt = crown(2_000, 2.5, 0.0, 8.0, &mut rng);
        let mut cloud = cloud_of(skirt.clone());
        shape_about_centre(&mut cloud, &patch(5, 8.0), 1.0, &mut rng);
        assert_eq!(cloud.positions, skirt);
        // A slim crown from 3 m up, no wider than a trunk but dense, on 40 trunk points: only
        // those go onto the trunk.
        let mut slim: Vec<[f32; 3]> = (0..40)
            .map(|i| [0.3, 0.0, 0.01 + i as f32 * 0.075])
            .collect();
        slim.extend(crown(3_000, 0.7, 3.0, 8.0, &mut rng));
        assert_eq!(find(&slim, 8.0, 1.0), (0..40).collect::<Vec<_>>());
        // A thin trunk with one point 0.9 m out in a narrow slice: only that point stays
        // (three in four of its slice are within the width, so the slice is trunk).
        let mut pts: Vec<[f32; 3]> = (0..40)
            .map(|i| [0.05, 0.0, 0.01 + i as f32 * 0.05])
            .collect();
        pts.push([0.9, 0.0, 0.3]);
        pts.extend(crown(4_000, 3.0, 2.0, 8.0, &mut rng));
        let mut cloud = cloud_of(pts);
        shape_about_centre(&mut cloud, &patch(5, 8.0), 0.8, &mut rng);
        assert_eq!(cloud.positions[40], [0.9, 0.0, 0.3]);
        let r = stem_diameter_m(8.0, 2.0 * (25.0 / std::f32::consts::PI).sqrt()) / 2.0;
        for p in &cloud.positions[..40] {
            let d = p[0].hypot(p[1]);
            let taper = radius_at(r, 8.0, p[2]);
            assert!((d - taper).abs() < 1e-4, "{p:?}");
        }
        // No crown cells, or a tree under breast height: nothing to size a trunk by.
        let mut flat = patch(5, 8.0);
        flat.crown.fill(false);
        let before = cloud.positions.clone();
        shape_about_centre(&mut cloud, &flat, 0.8, &mut rng);
        shape_about_centre(&mut cloud, &patch(5, 1.0), 0.8, &mut rng);
        assert_eq!(cloud.positions, before);
    }

    #[test]
    fn a_trunk_point_the_envelope_would_not_admit_stays_where_it_was() {
        // The crown cells 4 m high but the one under the crown's centre 1 m: the trunk's
        // points (in the cell east of it) up to 1.5 m move onto the trunk, those above it
        // stay (the envelope admits half a cell over a cell's height).
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut chm = patch(5, 4.0);
        chm.heights[12] = 1.0;
        let env = HeightEnvelope::new(&chm);
        let mut pts: Vec<[f32; 3]> = (0..30).map(|i| [0.6, 0.0, 0.05 + i as f32 * 0.1]).collect();
        pts.extend(crown(4_000, 2.4, 3.0, 4.0, &mut rng));
        let before = pts.clone();
        let mut cloud = cloud_of(pts);
        shape(
            &mut cloud,
            &chm,
            crown_centre(&chm),
            Some(&env),
            1.0,
            &mut rng,
        );
        for (p, q) in cloud.positions[..30].iter().zip(&before) {
            assert!(env.admits(*p), "{p:?}");
            assert_eq!(p == q, q[2] > 1.5, "{q:?} moved to {p:?}");
        }
    }
}
