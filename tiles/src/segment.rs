//! Individual-tree segmentation on a canopy height model.
//!
//! 1. Gaussian smoothing of the CHM (σ configurable).
//! 2. Treetops: local maxima of the smoothed CHM above a minimum height, within a circular
//!    window whose diameter grows with the height (lidR `lmf` style; the function
//!    `ws(h) = 3 + 2.6 · (1 − e^(−0.08 (h − 2)))` metres).
//! 3. Crowns: marker-controlled region growing (a watershed from the treetops): cells are
//!    taken in descending height order by the first crown that reaches them, if they are
//!    above the minimum height and a fraction of that crown's apex height, and within the
//!    maximum crown radius of its apex; touching crowns whose highest pass nearly reaches
//!    the lower apex are merged (one broad crown with several tops).
//! 4. Per crown: apex (highest raw cell), height, area, diameter of the circle of equal area,
//!    the largest apex-to-cell distance, an `isolated` flag and a confidence (see
//!    [`Segment`]).

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use serde::{Deserialize, Serialize};

use crate::raster::Grid;

/// Tunables of the segmentation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SegmentationParams {
    /// Cells lower than this are ground, not tree (metres).
    pub min_height_m: f32,
    /// σ of the Gaussian smoothing before treetop detection (metres; 0 turns it off).
    pub smoothing_sigma_m: f32,
    /// A cell joins a crown only above this fraction of the crown's apex height.
    pub crown_height_fraction: f32,
    /// Crowns smaller than this are dropped (square metres).
    pub min_crown_area_m2: f32,
    /// Two touching crowns are one when the highest pass between them is at least this
    /// fraction of the lower apex (a broad crown with several near-equal tops); above 1
    /// nothing is merged.
    pub merge_saddle_fraction: f32,
}

impl Default for SegmentationParams {
    fn default() -> Self {
        Self {
            min_height_m: 2.0,
            smoothing_sigma_m: 0.7,
            crown_height_fraction: 0.3,
            min_crown_area_m2: 4.0,
            merge_saddle_fraction: 0.95,
        }
    }
}

/// Treetop search window diameter (metres) for a tree of height `h` metres.
pub fn window_diameter_m(h: f32) -> f32 {
    3.0 + 2.6 * (1.0 - (-0.08 * (h - 2.0).max(0.0)).exp())
}

/// One segmented crown, in the cells of the grid it was found in.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// Apex cell (highest CHM cell of the crown).
    pub apex: (usize, usize),
    pub height_m: f32,
    /// Row-major indices of the crown's cells.
    pub cells: Vec<usize>,
    pub area_m2: f64,
    /// Diameter of the circle with the crown's area.
    pub diameter_m: f64,
    /// Largest distance from the apex to the far edge of a crown cell.
    pub radius_max_m: f64,
    /// The same, in cells (the metres follow from the cell size: [`Segment::measure`]).
    pub radius_max_cells: f64,
    /// No cell of the crown touches another crown, nodata, or the edge of the window.
    pub isolated: bool,
    /// In [0, 1]: the share of the crown's outline that borders open ground, times its
    /// compactness (area over the area of the circle of radius `radius_max_m`).
    pub confidence: f32,
}

impl Segment {
    /// Sets the crown's sizes in metres from its cells, for cells of `cell_x` × `cell_y`
    /// ground metres — at the tree itself, so they do not depend on the window it was found
    /// in (whose scale is taken at its centre).
    pub fn measure(&mut self, cell_x: f64, cell_y: f64) {
        self.area_m2 = self.cells.len() as f64 * cell_x * cell_y;
        self.diameter_m = 2.0 * (self.area_m2 / std::f64::consts::PI).sqrt();
        self.radius_max_m = self.radius_max_cells * cell_x.min(cell_y);
    }

    /// The crown's outline as a polygon in the grid's CRS: the boundary of its cells traced
    /// edge by edge (mask on the left, so the outer ring runs counter-clockwise), then
    /// simplified by a quarter cell. Holes (gaps inside a crown) become interior rings.
    pub fn outline(&self, grid: &Grid) -> geo::Polygon<f64> {
        use geo::{Area, Simplify};
        use std::collections::{HashMap, HashSet};
        let w = grid.width as i64;
        let cells: HashSet<(i64, i64)> = self
            .cells
            .iter()
            .map(|&i| ((i as i64) % w, (i as i64) / w))
            .collect();
        let inside = |c: i64, r: i64| cells.contains(&(c, r));
        // Directed edges between cell corners (col, row), the crown on the left (rows grow
        // southwards, so "left" in map coordinates is the cell's side in the walk).
        let mut next: HashMap<(i64, i64), Vec<(i64, i64)>> = HashMap::new();
        let ordered: Vec<(i64, i64)> = self
            .cells
            .iter()
            .map(|&i| ((i as i64) % w, (i as i64) / w))
            .collect();
        for &(c, r) in &ordered {
            if !inside(c, r - 1) {
                next.entry((c + 1, r)).or_default().push((c, r)); // north edge, westwards
            }
            if !inside(c, r + 1) {
                next.entry((c, r + 1)).or_default().push((c + 1, r + 1)); // south edge, eastwards
            }
            if !inside(c - 1, r) {
                next.entry((c, r)).or_default().push((c, r + 1)); // west edge, southwards
            }
            if !inside(c + 1, r) {
                next.entry((c + 1, r + 1)).or_default().push((c + 1, r)); // east edge, northwards
            }
        }
        let to_xy = |(c, r): (i64, i64)| geo::Coord {
            x: grid.west + c as f64 * grid.res_x,
            y: grid.north - r as f64 * grid.res_y,
        };
        let mut rings: Vec<geo::LineString<f64>> = Vec::new();
        let mut starts: Vec<(i64, i64)> = next.keys().copied().collect();
        starts.sort_unstable();
        for start in starts {
            while next.get(&start).is_some_and(|v| !v.is_empty()) {
                let mut ring = vec![to_xy(start)];
                let mut at = start;
                let mut prev: Option<(i64, i64)> = None;
                while let Some(list) = next.get_mut(&at) {
                    if list.is_empty() {
                        break;
                    }
                    // Where two edges leave a corner (crown cells touching diagonally), take
                    // the one turning most one way: a rule of geometry alone, so the outline
                    // does not depend on the window the crown was found in.
                    let pick = match prev {
                        Some(p) if list.len() > 1 => {
                            let din = (at.0 - p.0, at.1 - p.1);
                            (0..list.len())
                                .max_by_key(|&k| {
                                    let d = (list[k].0 - at.0, list[k].1 - at.1);
                                    (din.0 * d.1 - din.1 * d.0, d)
                                })
                                .unwrap_or(0)
                        }
                        _ => (0..list.len()).min_by_key(|&k| list[k]).unwrap_or(0),
                    };
                    let to = list.swap_remove(pick);
                    ring.push(to_xy(to));
                    prev = Some(at);
                    at = to;
                    if at == start {
                        break;
                    }
                }
                if ring.len() >= 4 {
                    rings.push(geo::LineString::new(ring));
                }
            }
        }
        // The ring with the largest area is the outline, the others holes.
        rings.sort_by(|a, b| {
            let area =
                |l: &geo::LineString<f64>| geo::Polygon::new(l.clone(), vec![]).unsigned_area();
            area(b).total_cmp(&area(a))
        });
        let mut rings = rings.into_iter();
        let exterior = rings.next().unwrap_or_else(|| geo::LineString::new(vec![]));
        geo::Polygon::new(exterior, rings.collect()).simplify(0.25 * grid.res_x)
    }
}

fn gaussian_smooth(data: &[f32], w: usize, h: usize, sigma_cells: f32) -> Vec<f32> {
    let clean: Vec<f32> = data
        .iter()
        .map(|v| if v.is_finite() { *v } else { 0.0 })
        .collect();
    if sigma_cells <= 0.0 {
        return clean;
    }
    let r = (3.0 * sigma_cells).ceil() as isize;
    let kernel: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f32 / (2.0 * sigma_cells * sigma_cells)).exp())
        .collect();
    let pass = |src: &[f32], horizontal: bool| {
        let mut out = vec![0.0; w * h];
        for row in 0..h {
            for col in 0..w {
                let (mut s, mut norm) = (0.0, 0.0);
                for (k, kv) in kernel.iter().enumerate() {
                    let d = k as isize - r;
                    let (c, rr) = if horizontal {
                        (col as isize + d, row as isize)
                    } else {
                        (col as isize, row as isize + d)
                    };
                    if c >= 0 && rr >= 0 && (c as usize) < w && (rr as usize) < h {
                        s += kv * src[rr as usize * w + c as usize];
                        norm += kv;
                    }
                }
                out[row * w + col] = s / norm;
            }
        }
        out
    };
    pass(&pass(&clean, true), false)
}

#[derive(PartialEq)]
struct Frontier {
    h: f32,
    idx: usize,
    label: u32,
}
impl Eq for Frontier {}
impl PartialOrd for Frontier {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Frontier {
    fn cmp(&self, o: &Self) -> Ordering {
        self.h.total_cmp(&o.h).then_with(|| o.idx.cmp(&self.idx))
    }
}

const NEIGHBOURS: [(isize, isize); 8] = [
    (-1, -1),
    (0, -1),
    (1, -1),
    (-1, 0),
    (1, 0),
    (-1, 1),
    (0, 1),
    (1, 1),
];

/// Merges touching crowns whose highest pass (the largest min(h_i, h_j) over neighbouring
/// cells of the two) reaches `fraction` × the lower apex, highest passes first (the
/// watershed's "dynamics"), where one of the two touches no third crown and their treetops
/// lie within `max_radius_cells`. A wide crown with several near-equal tops (a spreading
/// oak) is then one tree; two trees keep the dip between them, and a closed canopy is left
/// as the watershed cut it.
fn merge_high_saddles(
    label: &mut [u32],
    (w, h): (usize, usize),
    raw: &impl Fn(usize) -> f32,
    apex_h: &[f32],
    seeds: &[usize],
    fraction: f32,
    max_radius_cells: f64,
) {
    if fraction > 1.0 || seeds.len() < 2 {
        return;
    }
    let mut saddles: std::collections::HashMap<(u32, u32), f32> = Default::default();
    for row in 0..h {
        for col in 0..w {
            let i = row * w + col;
            let a = label[i];
            if a == 0 {
                continue;
            }
            // Each neighbouring pair once: east, south-west, south, south-east.
            for (dc, dr) in [(1isize, 0isize), (-1, 1), (0, 1), (1, 1)] {
                let (c, r) = (col as isize + dc, row as isize + dr);
                if c < 0 || c as usize >= w || r as usize >= h {
                    continue;
                }
                let j = r as usize * w + c as usize;
                let b = label[j];
                if b == 0 || b == a {
                    continue;
                }
                let pass = raw(i).min(raw(j));
                let s = saddles.entry((a.min(b), a.max(b))).or_insert(pass);
                *s = s.max(pass);
            }
        }
    }
    let mut pairs: Vec<((u32, u32), f32)> = saddles.into_iter().collect();
    pairs.sort_by(|x, y| y.1.total_cmp(&x.1).then(x.0.cmp(&y.0)));
    let mut touching: Vec<Vec<u32>> = vec![Vec::new(); apex_h.len()];
    for &((a, b), _) in &pairs {
        touching[a as usize].push(b);
        touching[b as usize].push(a);
    }
    let mut parent: Vec<u32> = (0..apex_h.len() as u32).collect();
    // The labels of each group, under its root.
    let mut members: Vec<Vec<u32>> = (0..apex_h.len() as u32).map(|l| vec![l]).collect();
    fn root(parent: &mut [u32], mut l: u32) -> u32 {
        while parent[l as usize] != l {
            parent[l as usize] = parent[parent[l as usize] as usize];
            l = parent[l as usize];
        }
        l
    }
    for ((a, b), pass) in pairs {
        let (ra, rb) = (root(&mut parent, a), root(&mut parent, b));
        if ra == rb {
            continue;
        }
        // A group is named by its highest treetop.
        let (hi, lo) = if apex_h[ra as usize] >= apex_h[rb as usize] {
            (ra, rb)
        } else {
            (rb, ra)
        };
        let (sh, sl) = (seeds[hi as usize - 1], seeds[lo as usize - 1]);
        let d2 = ((sh % w) as f64 - (sl % w) as f64).powi(2)
            + ((sh / w) as f64 - (sl / w) as f64).powi(2);
        if pass < fraction * apex_h[lo as usize] || d2 > max_radius_cells * max_radius_cells {
            continue;
        }
        // Only where one of the two touches no third crown: in a closed canopy, where every
        // crown has several neighbours, high passes are between trees, not limbs.
        let alone = |parent: &mut [u32], r: u32| {
            members[r as usize].iter().all(|&l| {
                touching[l as usize].iter().all(|&n| {
                    let rn = root(parent, n);
                    rn == ra || rn == rb
                })
            })
        };
        if alone(&mut parent, ra) || alone(&mut parent, rb) {
            parent[lo as usize] = hi;
            let moved = std::mem::take(&mut members[lo as usize]);
            members[hi as usize].extend(moved);
        }
    }
    for l in label.iter_mut().filter(|l| **l != 0) {
        *l = root(&mut parent, *l);
    }
}

/// Segments the trees of a CHM grid (heights above ground; NaN = nodata).
pub fn segment(chm: &Grid, p: &SegmentationParams, max_crown_radius_m: f64) -> Vec<Segment> {
    // Every size here is in ground metres: cells × their ground size.
    let (cell_x, cell_y) = chm.cell_m();
    let res = cell_x.min(cell_y);
    let smooth = gaussian_smooth(
        &chm.data,
        chm.width,
        chm.height,
        p.smoothing_sigma_m / res as f32,
    );
    let seeds = treetops(chm, &smooth, p, res);
    let (mut label, apex_h) = watershed(chm, &smooth, &seeds, p, res, max_crown_radius_m);
    merge_high_saddles(
        &mut label,
        (chm.width, chm.height),
        &|i| raw_height(chm, i),
        &apex_h,
        &seeds,
        p.merge_saddle_fraction,
        max_crown_radius_m / res,
    );
    crowns(chm, &label, seeds.len(), p)
}

/// The CHM's height at cell `i`, nodata as ground (0).
fn raw_height(chm: &Grid, i: usize) -> f32 {
    if chm.data[i].is_finite() {
        chm.data[i]
    } else {
        0.0
    }
}

/// Treetops: the cells of the smoothed CHM that are the highest within a window that grows
/// with their height, in raster order.
fn treetops(chm: &Grid, smooth: &[f32], p: &SegmentationParams, res: f64) -> Vec<usize> {
    let (w, h) = (chm.width, chm.height);
    let mut seeds = Vec::new();
    for row in 0..h {
        for col in 0..w {
            let i = row * w + col;
            let v = smooth[i];
            if v < p.min_height_m || !chm.data[i].is_finite() {
                continue;
            }
            let rad = window_diameter_m(v) as f64 * 0.5;
            let rc = (rad / res).floor() as isize;
            let mut is_max = true;
            'win: for dr in -rc..=rc {
                for dc in -rc..=rc {
                    if (dr == 0 && dc == 0) || ((dr * dr + dc * dc) as f64 * res * res) > rad * rad
                    {
                        continue;
                    }
                    let (c, r) = (col as isize + dc, row as isize + dr);
                    if c < 0 || r < 0 || c as usize >= w || r as usize >= h {
                        continue;
                    }
                    let j = r as usize * w + c as usize;
                    // Ties go to the first cell in raster order.
                    if smooth[j] > v || (smooth[j] == v && j < i) {
                        is_max = false;
                        break 'win;
                    }
                }
            }
            if is_max {
                seeds.push(i);
            }
        }
    }
    seeds
}

/// Crowns: a watershed from the treetops on the raw CHM, bounded by the minimum height, the
/// crown-height fraction of the apex and the maximum crown radius. Returns each cell's
/// label (0: none; k + 1: the crown of `seeds[k]`) and each label's apex height.
fn watershed(
    chm: &Grid,
    smooth: &[f32],
    seeds: &[usize],
    p: &SegmentationParams,
    res: f64,
    max_crown_radius_m: f64,
) -> (Vec<u32>, Vec<f32>) {
    let (w, h) = (chm.width, chm.height);
    let raw = |i: usize| raw_height(chm, i);
    let mut label = vec![0u32; w * h];
    let mut heap = BinaryHeap::new();
    let mut apex_h = vec![0.0f32];
    for (k, &i) in seeds.iter().enumerate() {
        label[i] = k as u32 + 1;
        apex_h.push(raw(i).max(smooth[i]));
        heap.push(Frontier {
            h: raw(i),
            idx: i,
            label: k as u32 + 1,
        });
    }
    let max_r2 = max_crown_radius_m * max_crown_radius_m;
    while let Some(Frontier { idx, label: l, .. }) = heap.pop() {
        let (col, row) = ((idx % w) as isize, (idx / w) as isize);
        let seed = seeds[l as usize - 1];
        let (sc, sr) = ((seed % w) as f64, (seed / w) as f64);
        for (dc, dr) in NEIGHBOURS {
            let (c, r) = (col + dc, row + dr);
            if c < 0 || r < 0 || c as usize >= w || r as usize >= h {
                continue;
            }
            let j = r as usize * w + c as usize;
            if label[j] != 0 || !chm.data[j].is_finite() {
                continue;
            }
            let v = raw(j);
            let d2 = ((c as f64 - sc).powi(2) + (r as f64 - sr).powi(2)) * res * res;
            if v >= p.min_height_m
                && v >= p.crown_height_fraction * apex_h[l as usize]
                && d2 <= max_r2
            {
                label[j] = l;
                heap.push(Frontier {
                    h: v,
                    idx: j,
                    label: l,
                });
            }
        }
    }
    (label, apex_h)
}

/// The crowns of a labelling (`labels` of them; merged crowns leave their label empty) that
/// are large enough, measured.
fn crowns(chm: &Grid, label: &[u32], labels: usize, p: &SegmentationParams) -> Vec<Segment> {
    let mut cells: Vec<Vec<usize>> = vec![Vec::new(); labels + 1];
    for (i, &l) in label.iter().enumerate() {
        if l != 0 {
            cells[l as usize].push(i);
        }
    }
    let (cell_x, cell_y) = chm.cell_m();
    let cell_area = cell_x * cell_y;
    let mut out = Vec::new();
    for (l, crown) in cells.into_iter().enumerate().skip(1) {
        if crown.is_empty() || crown.len() as f64 * cell_area < p.min_crown_area_m2 as f64 {
            continue;
        }
        let mut seg = crown_segment(chm, label, l as u32, crown, p);
        seg.measure(cell_x, cell_y);
        out.push(seg);
    }
    out
}

/// The segment of crown `l` (its `crown` cells): apex, radius, whether it is isolated, and a
/// confidence from its ground contact and compactness; its sizes are measured by the caller.
fn crown_segment(
    chm: &Grid,
    label: &[u32],
    l: u32,
    crown: Vec<usize>,
    p: &SegmentationParams,
) -> Segment {
    let (w, h) = (chm.width, chm.height);
    let raw = |i: usize| raw_height(chm, i);
    let apex_idx = *crown
        .iter()
        .max_by(|a, b| raw(**a).total_cmp(&raw(**b)).then(b.cmp(a)))
        .expect("crown has cells");
    let (ac, ar) = (apex_idx % w, apex_idx / w);
    let (mut ground, mut others, mut isolated) = (0usize, 0usize, true);
    let mut radius_cells: f64 = 0.0;
    for &i in &crown {
        let (col, row) = ((i % w) as isize, (i / w) as isize);
        let d = (((col - ac as isize).pow(2) + (row - ar as isize).pow(2)) as f64).sqrt() + 0.5;
        radius_cells = radius_cells.max(d);
        for (dc, dr) in NEIGHBOURS {
            let (c, r) = (col + dc, row + dr);
            if c < 0 || r < 0 || c as usize >= w || r as usize >= h {
                isolated = false;
                continue;
            }
            let j = r as usize * w + c as usize;
            match label[j] {
                x if x == l => {}
                0 if chm.data[j].is_finite() && raw(j) < p.min_height_m => ground += 1,
                0 => {
                    // Tree-high but unclaimed (below the crown fraction) or nodata.
                    others += 1;
                    if !chm.data[j].is_finite() {
                        isolated = false;
                    }
                }
                _ => {
                    others += 1;
                    isolated = false;
                }
            }
        }
    }
    let contact = if ground + others == 0 {
        0.0
    } else {
        ground as f64 / (ground + others) as f64
    };
    // In cells, so that it does not depend on the scale (a ratio of areas).
    let aspect = chm.res_x.max(chm.res_y) / chm.res_x.min(chm.res_y);
    let compact = (crown.len() as f64 * aspect
        / (std::f64::consts::PI * radius_cells * radius_cells))
        .min(1.0);
    Segment {
        apex: (ac, ar),
        height_m: raw(apex_idx),
        cells: crown,
        area_m2: 0.0,
        diameter_m: 0.0,
        radius_max_m: 0.0,
        radius_max_cells: radius_cells,
        isolated,
        confidence: (contact * compact).clamp(0.0, 1.0) as f32,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_training_data_takes_crowns_as_the_default_segmentation_does() {
        // synth's crown cells (the network's crown mask and DSM points in training) follow
        // these defaults; a change here must change them too, and regenerate the data.
        let p = SegmentationParams::default();
        assert_eq!(p.min_height_m, treeon_synth::sample::CROWN_MIN_HEIGHT_M);
        assert_eq!(
            p.crown_height_fraction,
            treeon_synth::sample::CROWN_HEIGHT_FRACTION
        );
    }

    fn grid(w: usize, h: usize, f: impl Fn(f64, f64) -> f32) -> Grid {
        let mut data = Vec::with_capacity(w * h);
        for r in 0..h {
            for c in 0..w {
                data.push(f(c as f64 + 0.5, r as f64 + 0.5));
            }
        }
        Grid {
            west: 0.0,
            north: h as f64,
            res_x: 1.0,
            res_y: 1.0,
            width: w,
            height: h,
            data,
            col0: 0,
            row0: 0,
            scale: 1.0,
        }
    }

    fn dome(x: f64, y: f64, cx: f64, cy: f64, r: f64, hgt: f64) -> f32 {
        let d2 = ((x - cx).powi(2) + (y - cy).powi(2)) / (r * r);
        if d2 < 1.0 {
            (hgt * (0.4 + 0.6 * (1.0 - d2).sqrt())) as f32
        } else {
            0.0
        }
    }

    #[test]
    fn window_grows_with_height() {
        assert!((window_diameter_m(2.0) - 3.0).abs() < 1e-6);
        assert!(window_diameter_m(10.0) < window_diameter_m(30.0));
        assert!(window_diameter_m(60.0) < 5.6);
    }

    #[test]
    fn isolated_domes_are_found_once_each() {
        let g = grid(60, 40, |x, y| {
            dome(x, y, 15.0, 20.0, 5.0, 12.0).max(dome(x, y, 42.0, 18.0, 4.0, 9.0))
        });
        let s = segment(&g, &SegmentationParams::default(), 12.0);
        assert_eq!(s.len(), 2, "{s:?}");
        let a = s.iter().find(|t| t.height_m > 11.0).unwrap();
        assert!((a.apex.0 as f64 - 14.5).abs() <= 1.0 && (a.apex.1 as f64 - 19.5).abs() <= 1.0);
        assert!((a.diameter_m - 10.0).abs() < 1.5, "{}", a.diameter_m);
        assert!(s.iter().all(|t| t.isolated && t.confidence > 0.6), "{s:?}");
    }

    #[test]
    fn touching_crowns_are_split_and_not_isolated() {
        let g = grid(50, 30, |x, y| {
            dome(x, y, 18.0, 15.0, 5.0, 12.0).max(dome(x, y, 26.0, 15.0, 5.0, 11.0))
        });
        let s = segment(&g, &SegmentationParams::default(), 12.0);
        assert_eq!(s.len(), 2, "{s:?}");
        assert!(s.iter().all(|t| !t.isolated));
        assert!(s.iter().all(|t| t.confidence < 0.95));
    }

    #[test]
    fn a_broad_crown_with_two_tops_is_one_isolated_tree() {
        // A spreading crown (radius 9 m) with two limbs' tops 7 m apart, 0.3 m apart in
        // height, the pass between them about 0.6 m below the lower.
        let g = grid(50, 50, |x, y| {
            let crown = dome(x, y, 25.0, 25.0, 9.0, 20.0);
            let top = |cx: f64, hgt: f64| {
                let d2 = (x - cx).powi(2) + (y - 25.0).powi(2);
                (hgt * (-d2 / 4.0).exp()) as f32
            };
            if crown > 0.0 {
                crown + top(21.5, 2.0).max(top(28.5, 1.7))
            } else {
                0.0
            }
        });
        let s = segment(&g, &SegmentationParams::default(), 12.0);
        assert_eq!(s.len(), 1, "{s:?}");
        assert!(
            s[0].isolated && (s[0].diameter_m - 18.0).abs() < 2.0,
            "{s:?}"
        );
        // Without merging the two tops are two touching crowns.
        let split = SegmentationParams {
            merge_saddle_fraction: 1.5,
            ..Default::default()
        };
        let s = segment(&g, &split, 12.0);
        assert_eq!(s.len(), 2, "{s:?}");
        assert!(s.iter().all(|t| !t.isolated));
    }

    #[test]
    fn low_vegetation_and_nodata_are_not_trees() {
        let g = grid(30, 30, |x, y| {
            if x < 10.0 {
                f32::NAN
            } else {
                1.5 * dome(x, y, 20.0, 15.0, 4.0, 1.0)
            }
        });
        assert!(segment(&g, &SegmentationParams::default(), 12.0).is_empty());
    }

    #[test]
    fn outline_has_the_crown_area() {
        use geo::{Area, Contains};
        let g = grid(40, 40, |x, y| dome(x, y, 20.0, 20.0, 7.0, 12.0));
        let s = segment(&g, &SegmentationParams::default(), 12.0);
        assert_eq!(s.len(), 1);
        let poly = s[0].outline(&g);
        assert!(
            (poly.unsigned_area() - s[0].area_m2).abs() < 0.06 * s[0].area_m2,
            "{} vs {}",
            poly.unsigned_area(),
            s[0].area_m2
        );
        let (ax, ay) = g.cell_centre(s[0].apex.0, s[0].apex.1);
        assert!(poly.contains(&geo::Point::new(ax, ay)));
        assert!(!poly.contains(&geo::Point::new(1.0, 1.0)));
    }

    #[test]
    fn crowns_touching_nodata_are_not_isolated() {
        let g = grid(40, 40, |x, y| {
            if x > 22.0 && x < 25.0 && (y - 20.0).abs() < 2.0 {
                f32::NAN // a void in the DSM at the crown's edge
            } else {
                dome(x, y, 20.0, 20.0, 5.0, 12.0)
            }
        });
        let s = segment(&g, &SegmentationParams::default(), 12.0);
        assert_eq!(s.len(), 1);
        assert!(!s[0].isolated);
    }

    #[test]
    fn crown_radius_is_capped() {
        // A huge flat-topped blob: no crown may extend beyond the cap.
        let g = grid(80, 80, |x, y| dome(x, y, 40.0, 40.0, 35.0, 20.0));
        let s = segment(&g, &SegmentationParams::default(), 8.0);
        assert!(!s.is_empty());
        for t in s {
            assert!(t.radius_max_m <= 8.0 + 1.5, "{}", t.radius_max_m);
        }
    }
}
