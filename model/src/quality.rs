//! Quality measures of a reconstructed tree against its own inputs, needing no ground truth
//! (so they run on real data as on synthetic): the top view's footprint against the
//! segmented crown, the share of points above the measured surface, the top view's colour
//! against the orthophoto's crown pixels; and the crown-radius profile that is compared
//! with a ground truth where there is one.

use palette::color_difference::Ciede2000;
use palette::{IntoColor, Lab, Srgb};
use rustc_hash::FxHashSet;

use crate::HeightPatch;
use crate::local::ImageFrame;

/// Heights at which the radius profile is measured.
pub const PROFILE_BINS: usize = 10;

/// The patch cell holding local (x, y), as signed (col, row): outside the patch too.
fn cell_of(patch: &HeightPatch, x: f32, y: f32) -> (i64, i64) {
    (
        ((x - patch.origin[0]) / patch.cell_m).floor() as i64,
        ((patch.origin[1] - y) / patch.cell_m).floor() as i64,
    )
}

fn index_in(patch: &HeightPatch, (c, r): (i64, i64)) -> Option<usize> {
    (c >= 0 && r >= 0 && (c as usize) < patch.width && (r as usize) < patch.height)
        .then(|| r as usize * patch.width + c as usize)
}

/// The crown cell (patch index) under local (x, y), if it is one.
fn crown_cell(patch: &HeightPatch, x: f32, y: f32) -> Option<usize> {
    index_in(patch, cell_of(patch, x, y)).filter(|&i| patch.crown[i])
}

/// Per patch cell, the highest point over it (z, its index in `points`; the first of equal
/// ones) where the cell is crown; None elsewhere.
fn crown_tops(points: &[[f32; 3]], patch: &HeightPatch) -> Vec<Option<(f32, usize)>> {
    let mut top: Vec<Option<(f32, usize)>> = vec![None; patch.width * patch.height];
    for (k, p) in points.iter().enumerate() {
        if let Some(i) = crown_cell(patch, p[0], p[1])
            && top[i].is_none_or(|(z, _)| p[2] > z)
        {
            top[i] = Some((p[2], k));
        }
    }
    top
}

/// Intersection over union of the cells the cloud covers seen from above and the crown's
/// cells (cells outside the patch count as outside the crown).
pub fn top_view_iou(points: &[[f32; 3]], patch: &HeightPatch) -> f64 {
    let covered: FxHashSet<(i64, i64)> =
        points.iter().map(|p| cell_of(patch, p[0], p[1])).collect();
    let crown = patch.crown.iter().filter(|&&c| c).count();
    let both = covered
        .iter()
        .filter(|&&cell| index_in(patch, cell).is_some_and(|i| patch.crown[i]))
        .count();
    let union = covered.len() + crown - both;
    if union == 0 {
        return 0.0;
    }
    both as f64 / union as f64
}

/// How far under the measured surface the cloud's top stays: over the crown cells the
/// cloud covers, the median of the cell's height minus the cloud's highest point in it,
/// metres (about 0 where the cloud reaches the surface; NaN when it covers no crown cell).
pub fn top_depth(points: &[[f32; 3]], patch: &HeightPatch) -> f64 {
    median(
        crown_tops(points, patch)
            .iter()
            .enumerate()
            .filter_map(|(i, top)| top.map(|(z, _)| f64::from(patch.heights[i] - z))),
    )
}

/// Share of the crown's cells that hold a point seen from above (0 for a crown without
/// cells).
pub fn crown_cover(points: &[[f32; 3]], patch: &HeightPatch) -> f64 {
    let covered: FxHashSet<usize> = points
        .iter()
        .filter_map(|p| crown_cell(patch, p[0], p[1]))
        .collect();
    let crown = patch.crown.iter().filter(|&&c| c).count();
    if crown == 0 {
        return 0.0;
    }
    covered.len() as f64 / crown as f64
}

/// Share of points more than `margin_m` above the measured surface of their cell (the
/// nearest edge cell for points off the patch).
pub fn above_surface_share(points: &[[f32; 3]], patch: &HeightPatch, margin_m: f32) -> f64 {
    if points.is_empty() {
        return 0.0;
    }
    let above = points
        .iter()
        .filter(|p| {
            let (c, r) = cell_of(patch, p[0], p[1]);
            let c = c.clamp(0, patch.width as i64 - 1) as usize;
            let r = r.clamp(0, patch.height as i64 - 1) as usize;
            p[2] > patch.heights[r * patch.width + c] + margin_m
        })
        .count();
    above as f64 / points.len() as f64
}

/// The mean colour of the cloud seen from above: the highest point of each crown cell the
/// cloud covers. None when it covers none.
pub fn top_view_colour(
    points: &[[f32; 3]],
    colours: &[[u8; 3]],
    patch: &HeightPatch,
) -> Option<[u8; 3]> {
    let points = &points[..points.len().min(colours.len())];
    mean_colour(
        crown_tops(points, patch)
            .into_iter()
            .flatten()
            .map(|(_, k)| colours[k]),
    )
}

/// The mean colour of the orthophoto's pixels whose centres lie in crown cells.
pub fn ortho_crown_colour(
    ortho: &image::RgbImage,
    frame: ImageFrame,
    patch: &HeightPatch,
) -> Option<[u8; 3]> {
    let (w, h) = ortho.dimensions();
    let (sx, sy) = (frame.side_m / w as f32, frame.side_m / h as f32);
    mean_colour(ortho.enumerate_pixels().filter_map(|(x, y, p)| {
        let gx = frame.west + (x as f32 + 0.5) * sx;
        let gy = frame.north - (y as f32 + 0.5) * sy;
        crown_cell(patch, gx, gy).map(|_| p.0)
    }))
}

fn mean_colour(colours: impl Iterator<Item = [u8; 3]>) -> Option<[u8; 3]> {
    let (mut sum, mut n) = ([0.0f64; 3], 0usize);
    for c in colours {
        for k in 0..3 {
            sum[k] += c[k] as f64;
        }
        n += 1;
    }
    (n > 0).then(|| sum.map(|s| (s / n as f64).round() as u8))
}

/// ΔE00 between the cloud's top-view colour ([`top_view_colour`]) and the orthophoto's
/// crown pixels ([`ortho_crown_colour`]); NaN when either has no crown cell.
pub fn top_view_delta_e(
    points: &[[f32; 3]],
    colours: &[[u8; 3]],
    ortho: &image::RgbImage,
    frame: ImageFrame,
    patch: &HeightPatch,
) -> f64 {
    match (
        top_view_colour(points, colours, patch),
        ortho_crown_colour(ortho, frame, patch),
    ) {
        (Some(a), Some(b)) => delta_e00(a, b),
        _ => f64::NAN,
    }
}

/// The points' horizontal distances from the vertical axis through `axis`.
fn radii<'a>(points: &'a [[f32; 3]], axis: [f32; 2]) -> impl Iterator<Item = f32> + 'a {
    points
        .iter()
        .map(move |p| ((p[0] - axis[0]).powi(2) + (p[1] - axis[1]).powi(2)).sqrt())
}

/// CIEDE2000 difference of two sRGB colours.
pub fn delta_e00(a: [u8; 3], b: [u8; 3]) -> f64 {
    let lab = |c: [u8; 3]| -> Lab {
        Srgb::new(c[0], c[1], c[2])
            .into_format::<f32>()
            .into_color()
    };
    lab(a).difference(lab(b)) as f64
}

/// The crown's radius at [`PROFILE_BINS`] heights: the 90th percentile of the points'
/// horizontal distance from the axis through `axis` (x, y), in equal height bins from the
/// ground to the highest point; 0 for an empty bin.
pub fn radius_profile(points: &[[f32; 3]], axis: [f32; 2]) -> [f32; PROFILE_BINS] {
    radius_profile_above(points, axis, 0.0)
}

/// [`radius_profile`] of the points at least `floor_m` high, in equal bins from the floor
/// to the highest point (all 0 when none is above the floor).
pub fn radius_profile_above(
    points: &[[f32; 3]],
    axis: [f32; 2],
    floor_m: f32,
) -> [f32; PROFILE_BINS] {
    let top = points.iter().map(|p| p[2]).fold(floor_m, f32::max);
    let mut bins: Vec<Vec<f32>> = vec![Vec::new(); PROFILE_BINS];
    if top <= floor_m {
        return [0.0; PROFILE_BINS];
    }
    for (p, r) in points.iter().zip(radii(points, axis)) {
        if floor_m > 0.0 && p[2] < floor_m {
            continue;
        }
        let b = (((p[2] - floor_m).max(0.0) / (top - floor_m)) * PROFILE_BINS as f32) as usize;
        bins[b.min(PROFILE_BINS - 1)].push(r);
    }
    let mut out = [0.0; PROFILE_BINS];
    for (o, mut b) in out.iter_mut().zip(bins) {
        if !b.is_empty() {
            b.sort_by(f32::total_cmp);
            *o = b[((b.len() - 1) as f32 * 0.9).round() as usize];
        }
    }
    out
}

/// The crown radius: the 95th percentile of the points' horizontal distance from the axis.
pub fn crown_radius(points: &[[f32; 3]], axis: [f32; 2]) -> f32 {
    let mut r: Vec<f32> = radii(points, axis).collect();
    if r.is_empty() {
        return 0.0;
    }
    r.sort_by(f32::total_cmp);
    r[((r.len() - 1) as f32 * 0.95).round() as usize]
}

/// The crown's shape as its height model shows it, for any crown (real or synthetic, no
/// cloud needed): at [`PROFILE_BINS`] levels, bin centres from the ground to the crown's
/// top cell, the 90th-percentile distance from `axis` of the crown cells at least that
/// high, over the same for every crown cell. A cone falls linearly to 0 above its base, a
/// dome stays near 1 until close to the top; all 0 for a crown without cells.
pub fn surface_profile(patch: &HeightPatch, axis: [f32; 2]) -> [f32; PROFILE_BINS] {
    let cells: Vec<(f32, f32)> = (0..patch.width * patch.height)
        .filter(|&i| patch.crown[i])
        .map(|i| {
            let x = patch.origin[0] + ((i % patch.width) as f32 + 0.5) * patch.cell_m;
            let y = patch.origin[1] - ((i / patch.width) as f32 + 0.5) * patch.cell_m;
            (
                patch.heights[i],
                ((x - axis[0]).powi(2) + (y - axis[1]).powi(2)).sqrt(),
            )
        })
        .collect();
    let top = cells.iter().map(|c| c.0).fold(0.0f32, f32::max);
    let p90 = |level: f32| {
        let mut r: Vec<f32> = cells.iter().filter(|c| c.0 >= level).map(|c| c.1).collect();
        r.sort_by(f32::total_cmp);
        r.get(((r.len().max(1) - 1) as f32 * 0.9).round() as usize)
            .copied()
    };
    let mut out = [0.0; PROFILE_BINS];
    let Some(whole) = p90(f32::NEG_INFINITY).filter(|&r| r > 0.0 && top > 0.0) else {
        return out;
    };
    for (k, o) in out.iter_mut().enumerate() {
        let level = top * (k as f32 + 0.5) / PROFILE_BINS as f32;
        *o = p90(level).map_or(0.0, |r| r / whole);
    }
    out
}

/// The per-level median of profiles ([`surface_profile`], [`radius_profile`]).
pub fn median_profile<'a>(
    profiles: impl IntoIterator<Item = &'a [f32; PROFILE_BINS]>,
) -> [f32; PROFILE_BINS] {
    let all: Vec<&[f32; PROFILE_BINS]> = profiles.into_iter().collect();
    std::array::from_fn(|k| median(all.iter().map(|p| p[k] as f64)) as f32)
}

/// A profile as text: its levels to two decimals.
pub fn profile_text(profile: &[f32; PROFILE_BINS]) -> String {
    profile
        .iter()
        .map(|v| format!("{v:.2}"))
        .collect::<Vec<_>>()
        .join(" ")
}

/// The median of the finite values (NaN when there is none).
pub fn median(values: impl IntoIterator<Item = f64>) -> f64 {
    let mut v: Vec<f64> = values.into_iter().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

/// Pearson's correlation of two profiles (0 when either is constant).
pub fn correlation(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len().min(b.len()) as f64;
    let ma = a.iter().map(|&v| v as f64).sum::<f64>() / n;
    let mb = b.iter().map(|&v| v as f64).sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (dx, dy) = (x as f64 - ma, y as f64 - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    if saa <= 0.0 || sbb <= 0.0 {
        return 0.0;
    }
    sab / (saa * sbb).sqrt()
}

/// The slope of a profile's radius against height in the crown's upper two thirds, metres
/// of radius per bin (negative: the crown narrows upwards, as a conifer's does).
pub fn upper_profile_slope(profile: &[f32; PROFILE_BINS]) -> f64 {
    let lo = PROFILE_BINS / 3;
    let xs: Vec<f32> = (lo..PROFILE_BINS).map(|i| i as f32).collect();
    let ys = &profile[lo..];
    let mx = xs.iter().sum::<f32>() / xs.len() as f32;
    let my = ys.iter().sum::<f32>() / ys.len() as f32;
    let num: f32 = xs.iter().zip(ys).map(|(x, y)| (x - mx) * (y - my)).sum();
    let den: f32 = xs.iter().map(|x| (x - mx).powi(2)).sum();
    (num / den) as f64
}

/// Where the crown starts above its bare trunk, metres above the ground: from the ground
/// up, each [`BARE_SLICE_M`] slice whose points lie, three in four, within
/// [`BARE_TRUNK_M`] of their median (a trunk's diameter) and that holds at most
/// [`BARE_SHARE`] of the points (a slim crown is narrow too, but dense), or that is empty,
/// is bare trunk; the crown starts at the first slice that is not. 0 for a crown that
/// reaches the ground.
pub fn crown_base(points: &[[f32; 3]]) -> f32 {
    let top = points.iter().map(|p| p[2]).fold(0.0f32, f32::max);
    let slices = (top / BARE_SLICE_M).ceil() as usize;
    let last = slices.saturating_sub(1);
    let mut by_slice: Vec<Vec<[f32; 2]>> = vec![Vec::new(); last + 1];
    for p in points {
        let s = (p[2].max(0.0) / BARE_SLICE_M) as usize;
        by_slice[s.min(last)].push([p[0], p[1]]);
    }
    for (s, slice) in by_slice.iter().enumerate() {
        if slice.is_empty() {
            continue;
        }
        let centre = [0, 1].map(|a| median(slice.iter().map(|p| f64::from(p[a]))) as f32);
        let mut d: Vec<f32> = slice
            .iter()
            .map(|p| (p[0] - centre[0]).hypot(p[1] - centre[1]))
            .collect();
        let at = (d.len() * 3).div_ceil(4).saturating_sub(1);
        let dense = slice.len() as f32 > BARE_SHARE * points.len() as f32;
        if dense || *d.select_nth_unstable_by(at, f32::total_cmp).1 > BARE_TRUNK_M {
            return s as f32 * BARE_SLICE_M;
        }
    }
    top
}

/// [`crown_base`]'s slices, metres.
pub const BARE_SLICE_M: f32 = 0.5;
/// [`crown_base`]'s widest trunk, metres: a trunk's diameter (the served trunks' and the
/// generator's are at most ~0.8 m across at the foot), for a slice that holds a few points
/// of a trunk's surface has them up to a diameter from their median (a served beech of
/// 34 m: 3–12 points a slice, three in four within 0.4–0.7 m).
pub const BARE_TRUNK_M: f32 = 1.0;
/// [`crown_base`]'s densest trunk slice, a share of the cloud's points (as the served
/// trunk step's, `engine::trunk`).
pub const BARE_SHARE: f32 = 0.01;

/// [`upper_profile_slope`] of the crown alone: the radius profile above [`crown_base`].
/// The whole cloud's slope counts a long bare trunk, thin under a wide crown, as a crown
/// that widens upwards.
pub fn crown_profile_slope(points: &[[f32; 3]], axis: [f32; 2]) -> f64 {
    upper_profile_slope(&radius_profile_above(points, axis, crown_base(points)))
}

/// A cloud against an airborne survey (LiDAR) of its tree, both in the tree's frame and
/// above `floor_m` — the upper crown, which the survey sees and where no understorey
/// mixes in ([`against_survey`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurveyMeasures {
    /// Survey points above the floor.
    pub points: usize,
    /// Correlation of the two radius profiles above the floor ([`radius_profile_above`]).
    pub profile_r: f64,
    /// Crown radius ([`crown_radius`]) above the floor, cloud over survey, minus 1.
    pub radius_bias: f64,
    /// The cloud's highest point minus the survey's, metres.
    pub top_m: f64,
    /// Share of the survey's points with a cloud point within the cover distance.
    pub cover: f64,
}

/// The cloud against the survey points of its crown ([`SurveyMeasures`]); NaN measures when
/// either has no point above the floor.
pub fn against_survey(
    cloud: &[[f32; 3]],
    survey: &[[f32; 3]],
    axis: [f32; 2],
    floor_m: f32,
    cover_m: f32,
) -> SurveyMeasures {
    let above = |pts: &[[f32; 3]]| -> Vec<[f32; 3]> {
        pts.iter().copied().filter(|p| p[2] >= floor_m).collect()
    };
    let (c, s) = (above(cloud), above(survey));
    if c.is_empty() || s.is_empty() {
        return SurveyMeasures {
            points: s.len(),
            profile_r: f64::NAN,
            radius_bias: f64::NAN,
            top_m: f64::NAN,
            cover: f64::NAN,
        };
    }
    let top = |pts: &[[f32; 3]]| pts.iter().map(|p| p[2]).fold(f32::MIN, f32::max);
    let profile_r = correlation(
        &radius_profile_above(&c, axis, floor_m),
        &radius_profile_above(&s, axis, floor_m),
    );
    let radius_bias = (crown_radius(&c, axis) / crown_radius(&s, axis).max(1e-3) - 1.0) as f64;
    // Each position once: kiddo's leaves cannot hold more than 32 copies of one point.
    let mut unique: Vec<[u32; 3]> = c.iter().map(|p| p.map(f32::to_bits)).collect();
    unique.sort_unstable();
    unique.dedup();
    let mut tree: kiddo::KdTree<f32, 3> = kiddo::KdTree::with_capacity(unique.len());
    for (i, p) in unique.iter().enumerate() {
        tree.add(&p.map(f32::from_bits), i as u64);
    }
    let near = s
        .iter()
        .filter(|p| tree.nearest_one::<kiddo::SquaredEuclidean>(p).distance <= cover_m * cover_m)
        .count();
    SurveyMeasures {
        points: s.len(),
        profile_r,
        radius_bias,
        top_m: (top(&c) - top(&s)) as f64,
        cover: near as f64 / s.len() as f64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn patch() -> HeightPatch {
        // 4 × 4 cells of 1 m; the middle 2 × 2 are crown at 5 m.
        let mut heights = vec![0.0; 16];
        let mut crown = vec![false; 16];
        for i in [5, 6, 9, 10] {
            heights[i] = 5.0;
            crown[i] = true;
        }
        HeightPatch {
            cell_m: 1.0,
            width: 4,
            height: 4,
            origin: [-2.0, 2.0],
            heights,
            crown,
        }
    }

    #[test]
    fn top_view_iou_counts_cells() {
        let p = patch();
        // One point in each crown cell: IoU 1.
        let inside = [
            [-0.5, 0.5, 4.0],
            [0.5, 0.5, 4.0],
            [-0.5, -0.5, 4.0],
            [0.5, -0.5, 4.0],
        ];
        assert!((top_view_iou(&inside, &p) - 1.0).abs() < 1e-12);
        // Two crown cells and two outside (one off the patch): 2 / 6.
        let mixed = [
            [-0.5, 0.5, 4.0],
            [0.5, 0.5, 4.0],
            [1.5, 1.5, 1.0],
            [9.0, 9.0, 1.0],
        ];
        assert!((top_view_iou(&mixed, &p) - 2.0 / 6.0).abs() < 1e-12);
    }

    #[test]
    fn the_top_depth_is_the_median_depth_of_the_clouds_top_under_the_surface() {
        let p = patch();
        // Crown cells at 5 m: tops at 5, 4 and 2 m (the lower point under the 5 m top does
        // not count), one point outside the crown.
        let pts = [
            [-0.5, 0.5, 5.0],
            [-0.5, 0.5, 1.0],
            [0.5, 0.5, 4.0],
            [-0.5, -0.5, 2.0],
            [1.5, 1.5, 0.0],
        ];
        assert!((top_depth(&pts, &p) - 1.0).abs() < 1e-9);
        assert!(top_depth(&[[1.5, 1.5, 0.0]], &p).is_nan());
    }

    #[test]
    fn crown_cover_counts_the_crown_cells_seen_from_above() {
        let p = patch();
        // Two of the four crown cells (one twice), and one cell outside: 2 / 4.
        let pts = [
            [-0.5, 0.5, 4.0],
            [-0.4, 0.6, 3.0],
            [0.5, -0.5, 4.0],
            [1.5, 1.5, 1.0],
        ];
        assert!((crown_cover(&pts, &p) - 0.5).abs() < 1e-12);
        assert_eq!(crown_cover(&[], &p), 0.0);
    }

    #[test]
    fn points_above_the_surface_are_counted() {
        let p = patch();
        let pts = [
            [0.5, 0.5, 5.4],
            [0.5, 0.5, 5.6],
            [1.5, 1.5, 0.6],
            [-0.5, -0.5, 1.0],
        ];
        assert!((above_surface_share(&pts, &p, 0.5) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn top_view_colour_takes_the_highest_point_per_crown_cell() {
        let p = patch();
        let pts = [
            [0.5, 0.5, 5.0],
            [0.5, 0.5, 2.0],
            [-0.5, 0.5, 4.0],
            [1.5, 1.5, 9.0],
        ];
        let cols = [[100, 0, 0], [0, 0, 0], [0, 100, 0], [255, 255, 255]];
        assert_eq!(top_view_colour(&pts, &cols, &p), Some([50, 50, 0]));
        let ortho = image::RgbImage::from_fn(4, 4, |x, y| {
            if (1..3).contains(&x) && (1..3).contains(&y) {
                image::Rgb([10, 200, 10])
            } else {
                image::Rgb([200, 200, 200])
            }
        });
        let frame = ImageFrame::centred(2.0);
        assert_eq!(ortho_crown_colour(&ortho, frame, &p), Some([10, 200, 10]));
        assert!(delta_e00([10, 200, 10], [10, 200, 10]).abs() < 1e-9);
        assert!(delta_e00([0, 0, 0], [255, 255, 255]) > 99.0);
    }

    #[test]
    fn the_crown_starts_above_its_bare_trunk() {
        use rand::{Rng, SeedableRng};
        use rand_chacha::ChaCha8Rng;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        // A cone from 6 m to 16 m (radius 3 m at its base) on a trunk 0.2 m wide.
        let cone = |rng: &mut ChaCha8Rng| {
            let z = 6.0 + 10.0 * rng.random::<f32>();
            let r = 3.0 * (16.0 - z) / 10.0 * rng.random::<f32>().sqrt();
            let a = std::f32::consts::TAU * rng.random::<f32>();
            [r * a.cos(), r * a.sin(), z]
        };
        let trunk = |rng: &mut ChaCha8Rng, r: f32| {
            let a = std::f32::consts::TAU * rng.random::<f32>();
            [r * a.cos(), r * a.sin(), 6.0 * rng.random::<f32>()]
        };
        let mut pts: Vec<[f32; 3]> = (0..4000).map(|_| cone(&mut rng)).collect();
        pts.extend((0..300).map(|_| trunk(&mut rng, 0.2)));
        let base = crown_base(&pts);
        assert!((5.5..=6.5).contains(&base), "{base}");
        // A thick trunk seen through a few points a slice (its median is no centre).
        let mut sparse: Vec<[f32; 3]> = (0..4000).map(|_| cone(&mut rng)).collect();
        sparse.extend((0..50).map(|_| trunk(&mut rng, 0.4)));
        let base = crown_base(&sparse);
        assert!((5.5..=6.5).contains(&base), "{base}");
        // The crown alone narrows upwards.
        assert!(crown_profile_slope(&pts, [0.0, 0.0]) < 0.0);
        // A crown down to the ground has no bare trunk.
        let bush: Vec<[f32; 3]> = (0..2000)
            .map(|_| {
                let p = cone(&mut rng);
                [p[0], p[1], p[2] - 6.0]
            })
            .collect();
        assert_eq!(crown_base(&bush), 0.0);
        assert!(crown_base(&[]) == 0.0);
    }

    #[test]
    fn a_cone_narrows_upwards_and_correlates_with_itself() {
        // A cone: radius 3 m at the ground to 0 at 10 m.
        let mut pts = Vec::new();
        for k in 0..2000 {
            let z = (k % 100) as f32 * 0.1;
            let r = 3.0 * (1.0 - z / 10.0);
            let a = k as f32 * 0.7;
            pts.push([r * a.cos(), r * a.sin(), z]);
        }
        let prof = radius_profile(&pts, [0.0, 0.0]);
        assert!(prof.windows(2).all(|w| w[1] < w[0]), "{prof:?}");
        assert!(upper_profile_slope(&prof) < -0.2);
        assert!((correlation(&prof, &prof) - 1.0).abs() < 1e-9);
        let flipped: Vec<f32> = prof.iter().rev().copied().collect();
        assert!(correlation(&prof, &flipped) < -0.9);
        assert!((crown_radius(&pts, [0.0, 0.0]) - 3.0).abs() < 0.4);
    }

    #[test]
    fn the_surface_profile_tells_a_cone_from_a_dome() {
        // 21 × 21 cells of 0.5 m around the axis; a crown of radius 5 m either conical
        // (20 m at the axis down to 6 m at the edge) or a dome (flat 20 m, falling at the rim).
        let crown_of = |height: &dyn Fn(f32) -> f32| {
            let n = 21;
            let mut heights = vec![0.0; n * n];
            let mut crown = vec![false; n * n];
            for i in 0..n * n {
                let (x, y) = ((i % n) as f32 * 0.5 - 5.0, 5.0 - (i / n) as f32 * 0.5);
                let r = (x * x + y * y).sqrt();
                if r <= 5.0 {
                    heights[i] = height(r);
                    crown[i] = true;
                }
            }
            HeightPatch {
                cell_m: 0.5,
                width: n,
                height: n,
                origin: [-5.25, 5.25],
                heights,
                crown,
            }
        };
        let cone = surface_profile(&crown_of(&|r| 20.0 - 2.8 * r), [0.0, 0.0]);
        let dome = surface_profile(&crown_of(&|r| 20.0 - 0.6 * r * r / 5.0), [0.0, 0.0]);
        // Below the lowest crown cell every cell counts.
        assert_eq!(cone[0], 1.0);
        assert_eq!(dome[0], 1.0);
        // At 0.75 of the height the cone has ~a third of its radius left, the dome all.
        assert!((0.25..0.45).contains(&cone[7]), "{cone:?}");
        assert!(dome[7] > 0.9, "{dome:?}");
        assert!(cone.windows(2).all(|w| w[1] <= w[0]), "{cone:?}");
        assert_eq!(
            surface_profile(&crown_of(&|_| 0.0), [0.0, 0.0]),
            [0.0; PROFILE_BINS]
        );
    }

    /// Points on a body of revolution: radius `r(z)` at heights 0..h, 40 levels × 36 angles.
    fn revolved(h: f32, r: &dyn Fn(f32) -> f32) -> Vec<[f32; 3]> {
        let mut pts = Vec::new();
        for k in 0..40 {
            let z = h * k as f32 / 39.0;
            for a in 0..36 {
                let t = a as f32 * std::f32::consts::TAU / 36.0;
                pts.push([r(z) * t.cos(), r(z) * t.sin(), z]);
            }
        }
        pts
    }

    #[test]
    fn a_cloud_against_its_survey() {
        let cone = revolved(20.0, &|z| 4.0 * (1.0 - z / 20.0));
        let same = against_survey(&cone, &cone, [0.0, 0.0], 10.0, 0.5);
        assert_eq!(same.points, cone.iter().filter(|p| p[2] >= 10.0).count());
        assert!(same.profile_r > 0.99, "{same:?}");
        assert!(same.radius_bias.abs() < 1e-6 && same.top_m.abs() < 1e-6);
        assert_eq!(same.cover, 1.0);
        // A column where the survey saw a cone: the profiles disagree, the crown is too
        // wide, and the survey's points near the apex have no cloud point within 0.5 m.
        let column = revolved(18.0, &|_| 3.0);
        let off = against_survey(&column, &cone, [0.0, 0.0], 10.0, 0.5);
        assert!(off.profile_r < 0.5, "{off:?}");
        assert!(off.radius_bias > 0.2, "{off:?}");
        assert!((off.top_m + 2.0).abs() < 1e-4, "{off:?}");
        assert!(off.cover < 0.5, "{off:?}");
        // Nothing above the floor: NaN, not a number that looks like a result.
        let low = against_survey(&column, &cone, [0.0, 0.0], 30.0, 0.5);
        assert!(low.profile_r.is_nan() && low.cover.is_nan() && low.points == 0);
    }

    #[test]
    fn the_profile_above_a_floor_spans_the_floor_to_the_top() {
        let cone = revolved(20.0, &|z| 4.0 * (1.0 - z / 20.0));
        assert_eq!(
            radius_profile_above(&cone, [0.0, 0.0], 0.0),
            radius_profile(&cone, [0.0, 0.0])
        );
        let upper = radius_profile_above(&cone, [0.0, 0.0], 10.0);
        // The upper half of the cone: from radius 2 at the floor to ~0 at the top.
        assert!((1.6..=2.0).contains(&upper[0]), "{upper:?}");
        assert!(upper[9] < 0.5, "{upper:?}");
        assert!(upper.windows(2).all(|w| w[1] <= w[0]), "{upper:?}");
    }
}
