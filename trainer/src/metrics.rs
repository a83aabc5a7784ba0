//! The evaluation metrics of the paper (§4.1), by its formulas:
//! - CD(P, Q) = mean over P of the squared distance to Q + mean over Q of the squared
//!   distance to P (m² for clouds in metres; the authors' code takes a double square root,
//!   a bug the notes mention, which we do not copy);
//! - NCD = CD / v^(2/3), v the ground truth's convex-hull volume (m³);
//! - F1 at ε: precision = share of P within ε of Q, recall = share of Q within ε of P;
//! - COV: the share of ground-truth shapes that are the CD-nearest of at least one
//!   prediction;
//! - ΔE00: CIEDE2000 colour difference (palette), between each point and its nearest
//!   neighbour in the other cloud, averaged over both directions.

use kiddo::{KdTree, SquaredEuclidean};
use palette::color_difference::Ciede2000;
use palette::{IntoColor, Lab, Srgb};
use rayon::prelude::*;

fn tree_of(points: &[[f32; 3]]) -> KdTree<f32, 3> {
    let mut t: KdTree<f32, 3> = KdTree::with_capacity(points.len().max(1));
    for (i, p) in points.iter().enumerate() {
        t.add(p, i as u64);
    }
    t
}

/// Squared distance from each of `from` to its nearest in `to` (and that neighbour's index).
fn nearest_sq(from: &[[f32; 3]], to: &KdTree<f32, 3>) -> Vec<(f32, usize)> {
    from.iter()
        .map(|p| {
            let n = to.nearest_one::<SquaredEuclidean>(p);
            (n.distance, n.item as usize)
        })
        .collect()
}

/// One prediction against one ground truth.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PairMetrics {
    pub cd: f64,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
    /// ΔE00 averaged over both directions; NaN when either cloud has no colours.
    pub delta_e00: f64,
}

fn f1(p: f64, r: f64) -> f64 {
    if p + r > 0.0 {
        2.0 * p * r / (p + r)
    } else {
        0.0
    }
}

fn lab(c: [u8; 3]) -> Lab {
    Srgb::new(c[0], c[1], c[2])
        .into_format::<f32>()
        .into_color()
}

/// CD, F1 at `eps` (same units as the points) and ΔE00 of `pred` against `gt`.
pub fn compare(
    pred: &[[f32; 3]],
    pred_rgb: Option<&[[u8; 3]]>,
    gt: &[[f32; 3]],
    gt_rgb: Option<&[[u8; 3]]>,
    eps: f64,
) -> PairMetrics {
    if pred.is_empty() || gt.is_empty() {
        return PairMetrics {
            cd: f64::INFINITY,
            precision: 0.0,
            recall: 0.0,
            f1: 0.0,
            delta_e00: f64::NAN,
        };
    }
    let (tp, tg) = (tree_of(pred), tree_of(gt));
    let p2g = nearest_sq(pred, &tg);
    let g2p = nearest_sq(gt, &tp);
    let mean = |v: &[(f32, usize)]| v.iter().map(|d| d.0 as f64).sum::<f64>() / v.len() as f64;
    let within = |v: &[(f32, usize)]| {
        v.iter().filter(|d| (d.0 as f64).sqrt() < eps).count() as f64 / v.len() as f64
    };
    let (precision, recall) = (within(&p2g), within(&g2p));
    let delta_e00 = match (pred_rgb, gt_rgb) {
        (Some(pc), Some(gc)) => {
            let one = |n: &[(f32, usize)], from: &[[u8; 3]], to: &[[u8; 3]]| {
                differences(n, from, to).sum::<f64>() / n.len() as f64
            };
            0.5 * (one(&p2g, pc, gc) + one(&g2p, gc, pc))
        }
        _ => f64::NAN,
    };
    PairMetrics {
        cd: mean(&p2g) + mean(&g2p),
        precision,
        recall,
        f1: f1(precision, recall),
        delta_e00,
    }
}

/// ΔE00 between each point (coloured `from`) and the colour of its neighbour in `near`
/// (indices into `to`).
fn differences<'a>(
    near: &'a [(f32, usize)],
    from: &'a [[u8; 3]],
    to: &'a [[u8; 3]],
) -> impl Iterator<Item = f64> + 'a {
    near.iter()
        .zip(from)
        .map(|((_, j), c)| lab(*c).difference(lab(to[*j])) as f64)
}

/// ΔE00 of each of `points` (coloured `rgb`) against the colour of its nearest point in
/// `pred` (coloured `pred_rgb`), NaN each when `pred` is empty: averaged over a part of the
/// ground truth, such as its bark, how that part is coloured in a cloud.
pub fn delta_e00_each(
    points: &[[f32; 3]],
    rgb: &[[u8; 3]],
    pred: &[[f32; 3]],
    pred_rgb: &[[u8; 3]],
) -> Vec<f64> {
    if pred.is_empty() {
        return vec![f64::NAN; points.len()];
    }
    differences(&nearest_sq(points, &tree_of(pred)), rgb, pred_rgb).collect()
}

/// Chamfer distance alone.
pub fn chamfer(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    compare(a, None, b, None, 0.0).cd
}

/// COV over a test set: predictions `preds[i]` and ground truths `gts[j]` (the same
/// frame for all, e.g. each tree's own metres centred on its trunk), each subsampled to at
/// most `points` points (evenly by index; 0 keeps all) to bound the cost of the |P| × |Q|
/// Chamfer matrix.
///
/// Each prediction's nearest ground truth is found exactly but without computing every
/// Chamfer distance in full: candidates are visited in the order of a cheap estimate (the
/// Chamfer distance of 64-point subsamples), and a candidate's sum of squared distances is
/// abandoned as soon as it exceeds the best so far (both of its terms only grow). Ties
/// go to the lowest index, as in a plain scan.
pub fn coverage(preds: &[Vec<[f32; 3]>], gts: &[Vec<[f32; 3]>], points: usize) -> f64 {
    coverage_of(&nearest_ground_truths(preds, gts, points, false), gts.len())
}

/// COV from each prediction's nearest ground truth ([`nearest_ground_truths`]) among `gts`.
pub fn coverage_of(nearest: &[Option<(usize, f64)>], gts: usize) -> f64 {
    if gts == 0 {
        return 0.0;
    }
    let mut hit = vec![false; gts];
    for (j, _) in nearest.iter().flatten() {
        hit[*j] = true;
    }
    hit.iter().filter(|h| **h).count() as f64 / gts as f64
}

/// `c` evenly subsampled by index to at most `points` points (0: all).
fn subsample(c: &[[f32; 3]], points: usize) -> Vec<[f32; 3]> {
    if points == 0 || c.len() <= points {
        return c.to_vec();
    }
    let step = c.len() as f64 / points as f64;
    (0..points).map(|i| c[(i as f64 * step) as usize]).collect()
}

/// For each prediction, its Chamfer-nearest ground truth and that distance (None for an
/// empty prediction), at `points` points per cloud; with `exclude_self`, ground truth `i`
/// is not a candidate for prediction `i` (for a ground truth's nearest *other* tree).
pub fn nearest_ground_truths(
    preds: &[Vec<[f32; 3]>],
    gts: &[Vec<[f32; 3]>],
    points: usize,
    exclude_self: bool,
) -> Vec<Option<(usize, f64)>> {
    let sub = |c: &Vec<[f32; 3]>, points: usize| subsample(c, points);
    let gs: Vec<Vec<[f32; 3]>> = gts.iter().map(|c| sub(c, points)).collect();
    let trees: Vec<KdTree<f32, 3>> = gs.iter().map(|g| tree_of(g)).collect();
    const ESTIMATE_POINTS: usize = 64;
    let gs_small: Vec<Vec<[f32; 3]>> = gts.iter().map(|c| sub(c, ESTIMATE_POINTS)).collect();
    let trees_small: Vec<KdTree<f32, 3>> = gs_small.iter().map(|g| tree_of(g)).collect();
    let mean_sq = |from: &[[f32; 3]], to: &KdTree<f32, 3>| -> f64 {
        from.iter()
            .map(|q| to.nearest_one::<SquaredEuclidean>(q).distance as f64)
            .sum::<f64>()
            / from.len() as f64
    };
    preds
        .par_iter()
        .enumerate()
        .map(|(i, pred)| {
            let p = sub(pred, points);
            if p.is_empty() {
                return None;
            }
            let pt = tree_of(&p);
            let p_small = sub(pred, ESTIMATE_POINTS);
            let pt_small = tree_of(&p_small);
            let mut order: Vec<(f64, usize)> = (0..gs.len())
                .filter(|&j| !(gs[j].is_empty() || (exclude_self && j == i)))
                .map(|j| {
                    let e = mean_sq(&p_small, &trees_small[j]) + mean_sq(&gs_small[j], &pt_small);
                    (e, j)
                })
                .collect();
            order.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let mut best = (f64::INFINITY, usize::MAX);
            'candidates: for &(_, j) in &order {
                let g = &gs[j];
                // CD = Σa/|p| + Σb/|g|: stop once the partial value passes the best.
                let mut a = 0.0;
                for q in &p {
                    a += trees[j].nearest_one::<SquaredEuclidean>(q).distance as f64;
                    if a / p.len() as f64 > best.0 {
                        continue 'candidates;
                    }
                }
                let a = a / p.len() as f64;
                let mut b = 0.0;
                for q in g {
                    b += pt.nearest_one::<SquaredEuclidean>(q).distance as f64;
                    if a + b / g.len() as f64 > best.0 {
                        continue 'candidates;
                    }
                }
                let cd = a + b / g.len() as f64;
                if cd < best.0 || (cd == best.0 && j < best.1) {
                    best = (cd, j);
                }
            }
            (best.1 != usize::MAX).then_some((best.1, best.0))
        })
        .collect()
}

/// What limits COV on a test set whose `preds[i]` reconstructs `gts[i]` (all at `points`
/// points per cloud): medians over the trees.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CoverageDiagnosis {
    /// Share of predictions whose Chamfer-nearest ground truth is their own tree.
    pub self_match: f64,
    /// Median Chamfer distance of a prediction to its own tree.
    pub own_cd: f64,
    /// Median Chamfer distance of a ground truth to its nearest other ground truth.
    pub nearest_other_cd: f64,
    /// Median Chamfer distance between two disjoint `points`-point subsamples of one
    /// ground truth: the sampling noise in every entry of the matrix.
    pub split_half_cd: f64,
}

/// See [`CoverageDiagnosis`]; `nearest` is [`nearest_ground_truths`] of the same clouds
/// (COV's own search, not repeated here).
pub fn diagnose_coverage(
    preds: &[Vec<[f32; 3]>],
    gts: &[Vec<[f32; 3]>],
    points: usize,
    nearest: &[Option<(usize, f64)>],
) -> CoverageDiagnosis {
    let median = |mut v: Vec<f64>| -> f64 {
        if v.is_empty() {
            return f64::NAN;
        }
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let self_match = nearest
        .iter()
        .enumerate()
        .filter(|(i, n)| matches!(n, Some((j, _)) if j == i))
        .count() as f64
        / preds.len().max(1) as f64;
    let own = preds
        .iter()
        .zip(gts)
        .filter(|(p, g)| !p.is_empty() && !g.is_empty())
        .map(|(p, g)| chamfer(&subsample(p, points), &subsample(g, points)))
        .collect();
    let others = nearest_ground_truths(gts, gts, points, true)
        .into_iter()
        .flatten()
        .map(|(_, cd)| cd)
        .collect();
    let halves = gts
        .iter()
        .filter(|g| g.len() >= 2)
        .map(|g| {
            let both = subsample(g, 2 * points);
            let (even, odd): (Vec<_>, Vec<_>) =
                both.iter().enumerate().partition(|(k, _)| k % 2 == 0);
            let strip =
                |v: Vec<(usize, &[f32; 3])>| v.into_iter().map(|(_, q)| *q).collect::<Vec<_>>();
            chamfer(&strip(even), &strip(odd))
        })
        .collect();
    CoverageDiagnosis {
        self_match,
        own_cd: median(own),
        nearest_other_cd: median(others),
        split_half_cd: median(halves),
    }
}

/// Volume of the convex hull (m³ for metres); 0 when degenerate — the engine's own, which
/// scales top-K by it.
pub use treeon_model::hull_volume;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chamfer_of_shifted_clouds() {
        let a: Vec<[f32; 3]> = (0..100).map(|i| [i as f32, 0.0, 0.0]).collect();
        let b: Vec<[f32; 3]> = a.iter().map(|p| [p[0], 0.5, 0.0]).collect();
        // Every point is 0.5 from its nearest: 0.25 each way.
        assert!((chamfer(&a, &b) - 0.5).abs() < 1e-6);
        assert_eq!(chamfer(&a, &a), 0.0);
    }

    #[test]
    fn f1_counts_within_epsilon() {
        let gt: Vec<[f32; 3]> = (0..10).map(|i| [i as f32, 0.0, 0.0]).collect();
        // Half the prediction on the ground truth, half far away.
        let mut pred: Vec<[f32; 3]> = gt[..5].to_vec();
        pred.extend((0..5).map(|i| [i as f32, 10.0, 0.0]));
        let m = compare(&pred, None, &gt, None, 0.1);
        assert!((m.precision - 0.5).abs() < 1e-9);
        assert!((m.recall - 0.5).abs() < 1e-9);
        assert!((m.f1 - 0.5).abs() < 1e-9);
    }

    #[test]
    fn delta_e00_is_zero_for_equal_colours_and_known_for_a_reference_pair() {
        let p = vec![[0.0f32; 3]];
        let same = compare(&p, Some(&[[10, 120, 30]]), &p, Some(&[[10, 120, 30]]), 1.0);
        assert!(same.delta_e00.abs() < 1e-6);
        // Black against white: ΔE00 = 100.
        let bw = compare(&p, Some(&[[0, 0, 0]]), &p, Some(&[[255, 255, 255]]), 1.0);
        assert!((bw.delta_e00 - 100.0).abs() < 0.5, "{}", bw.delta_e00);
    }

    #[test]
    fn delta_e00_each_takes_each_points_nearest_cloud_colour() {
        // A white point near the cloud's white end, a black one near its black end: 0; the
        // other way round: 100 each.
        let cloud = [[0.0f32, 0.0, 0.0], [10.0, 0.0, 0.0]];
        let rgb = [[255u8; 3], [0; 3]];
        let pts = [[1.0f32, 0.0, 0.0], [9.0, 0.0, 0.0]];
        let mean = |v: Vec<f64>| v.iter().sum::<f64>() / v.len() as f64;
        assert!(mean(delta_e00_each(&pts, &rgb, &cloud, &rgb)).abs() < 1e-6);
        let swapped = mean(delta_e00_each(&pts, &[[0; 3], [255; 3]], &cloud, &rgb));
        assert!((swapped - 100.0).abs() < 0.5, "{swapped}");
        assert!(mean(delta_e00_each(&[], &[], &cloud, &rgb)).is_nan());
        assert!(
            delta_e00_each(&pts, &rgb, &[], &[])
                .iter()
                .all(|d| d.is_nan())
        );
    }

    #[test]
    fn coverage_sees_mode_collapse() {
        let shape = |s: f32| -> Vec<[f32; 3]> {
            (0..50).map(|i| [s * (i as f32 / 50.0), s, 0.0]).collect()
        };
        let gts = vec![shape(1.0), shape(5.0), shape(9.0)];
        assert_eq!(coverage(&gts, &gts, 64), 1.0);
        let collapsed = vec![shape(1.0), shape(1.1), shape(0.9)];
        assert!((coverage(&collapsed, &gts, 64) - 1.0 / 3.0).abs() < 1e-9);
    }

    #[test]
    fn pruned_coverage_equals_the_full_matrix() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        // Blobs of different sizes, centres and point counts; predictions are noisy copies
        // of a random ground truth, some clouds empty.
        let mut blob = |n: usize, r: f32, c: f32| -> Vec<[f32; 3]> {
            (0..n)
                .map(|_| {
                    [
                        c + r * rng.random_range(-1.0f32..1.0),
                        r * rng.random_range(-1.0f32..1.0),
                        r * rng.random_range(0.0f32..2.0),
                    ]
                })
                .collect()
        };
        let gts: Vec<Vec<[f32; 3]>> = (0..30)
            .map(|k| {
                blob(
                    80 + 7 * k,
                    1.0 + 0.1 * (k % 9) as f32,
                    0.05 * (k % 5) as f32,
                )
            })
            .collect();
        let mut preds: Vec<Vec<[f32; 3]>> = (0..30)
            .map(|k| blob(60 + 11 * k, 1.0 + 0.1 * ((k * 7) % 9) as f32, 0.0))
            .collect();
        preds[3].clear();
        let brute = |points: usize| -> f64 {
            let sub = |c: &Vec<[f32; 3]>| -> Vec<[f32; 3]> {
                if points == 0 || c.len() <= points {
                    return c.clone();
                }
                let step = c.len() as f64 / points as f64;
                (0..points).map(|i| c[(i as f64 * step) as usize]).collect()
            };
            let mut hit = vec![false; gts.len()];
            for p in preds.iter().map(sub).filter(|p| !p.is_empty()) {
                let cds: Vec<f64> = gts.iter().map(|g| chamfer(&p, &sub(g))).collect();
                let j = (0..cds.len())
                    .min_by(|a, b| cds[*a].total_cmp(&cds[*b]).then(a.cmp(b)))
                    .unwrap();
                hit[j] = true;
            }
            hit.iter().filter(|h| **h).count() as f64 / gts.len() as f64
        };
        for points in [0, 50, 100] {
            let (fast, slow) = (coverage(&preds, &gts, points), brute(points));
            assert!((fast - slow).abs() < 1e-12, "{points}: {fast} vs {slow}");
            assert!(slow > 0.0 && slow < 1.0, "{slow}");
        }
    }

    #[test]
    fn diagnosis_of_perfect_and_collapsed_predictions() {
        let shape = |s: f32| -> Vec<[f32; 3]> {
            (0..40).map(|i| [s * (i as f32 / 40.0), s, 0.0]).collect()
        };
        let gts = vec![shape(1.0), shape(3.0), shape(9.0)];
        let d = diagnose_coverage(&gts, &gts, 0, &nearest_ground_truths(&gts, &gts, 0, false));
        assert_eq!(d.self_match, 1.0);
        assert_eq!(d.own_cd, 0.0);
        // Nearest others: 1 → 3, 3 → 1, 9 → 3; the median is CD(1, 3).
        assert!(chamfer(&gts[0], &gts[1]) < chamfer(&gts[1], &gts[2]));
        assert!((d.nearest_other_cd - chamfer(&gts[0], &gts[1])).abs() < 1e-9);
        assert!(d.split_half_cd > 0.0);
        let collapsed = vec![shape(1.0), shape(1.0), shape(1.0)];
        let c = diagnose_coverage(
            &collapsed,
            &gts,
            0,
            &nearest_ground_truths(&collapsed, &gts, 0, false),
        );
        assert!((c.self_match - 1.0 / 3.0).abs() < 1e-9);
        assert!(c.own_cd > 0.0);
    }

    #[test]
    fn coverage_subsampling_can_hide_differences() {
        // B is A with every odd point moved: the even-index subsample cannot tell them
        // apart, every point can.
        let a: Vec<[f32; 3]> = (0..50).map(|i| [i as f32, 0.0, 0.0]).collect();
        let b: Vec<[f32; 3]> = a
            .iter()
            .enumerate()
            .map(|(i, p)| [p[0], (i % 2) as f32, 0.0])
            .collect();
        let clouds = vec![a, b];
        assert_eq!(coverage(&clouds, &clouds, 25), 0.5);
        assert_eq!(coverage(&clouds, &clouds, 0), 1.0);
        assert_eq!(coverage(&clouds, &clouds, 50), 1.0);
    }

    #[test]
    fn hull_of_a_unit_cube() {
        let mut c = vec![];
        for x in [0.0f32, 1.0] {
            for y in [0.0, 1.0] {
                for z in [0.0, 1.0] {
                    c.push([x, y, z]);
                }
            }
        }
        assert!((hull_volume(&c) - 1.0).abs() < 1e-9);
    }
}
