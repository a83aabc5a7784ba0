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
                n.iter()
                    .zip(from)
                    .map(|((_, j), c)| lab(*c).difference(lab(to[*j])) as f64)
                    .sum::<f64>()
                    / n.len() as f64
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

/// Chamfer distance alone.
pub fn chamfer(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    compare(a, None, b, None, 0.0).cd
}

/// COV over a test set: predictions `preds[i]` and ground truths `gts[j]` (the same
/// frame for all, e.g. each tree's own metres centred on its trunk), each subsampled to at
/// most `points` points (evenly by index) to keep the |P| × |Q| Chamfer matrix affordable.
pub fn coverage(preds: &[Vec<[f32; 3]>], gts: &[Vec<[f32; 3]>], points: usize) -> f64 {
    let sub = |c: &Vec<[f32; 3]>| -> Vec<[f32; 3]> {
        if c.len() <= points {
            return c.clone();
        }
        let step = c.len() as f64 / points as f64;
        (0..points).map(|i| c[(i as f64 * step) as usize]).collect()
    };
    let ps: Vec<Vec<[f32; 3]>> = preds.iter().map(sub).collect();
    let gs: Vec<Vec<[f32; 3]>> = gts.iter().map(sub).collect();
    if gs.is_empty() {
        return 0.0;
    }
    let trees: Vec<KdTree<f32, 3>> = gs.iter().map(|g| tree_of(g)).collect();
    let ptrees: Vec<KdTree<f32, 3>> = ps.iter().map(|p| tree_of(p)).collect();
    let nearest: Vec<usize> = ps
        .par_iter()
        .zip(&ptrees)
        .map(|(p, pt)| {
            let mut best = (f64::INFINITY, 0usize);
            for (j, (g, gt)) in gs.iter().zip(&trees).enumerate() {
                if p.is_empty() || g.is_empty() {
                    continue;
                }
                let a = nearest_sq(p, gt).iter().map(|d| d.0 as f64).sum::<f64>() / p.len() as f64;
                let b = nearest_sq(g, pt).iter().map(|d| d.0 as f64).sum::<f64>() / g.len() as f64;
                if a + b < best.0 {
                    best = (a + b, j);
                }
            }
            best.1
        })
        .collect();
    let mut hit = vec![false; gs.len()];
    for j in nearest {
        hit[j] = true;
    }
    hit.iter().filter(|h| **h).count() as f64 / gs.len() as f64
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
