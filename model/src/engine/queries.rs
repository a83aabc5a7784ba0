//! Where the network is asked: the coarse-to-fine query cells over the unit cube, the
//! queries under the measured surface, and the DSM's upper envelope that can restrict them.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::{HeightPatch, UnitCube};

/// The measured surface as a hard envelope, in metres: a tree lies under its DSM and within
/// its crown. A point is admitted when its cell is a crown cell or touches one (the crown's
/// footprint grown by one cell) and it lies at most half a cell (and at most 0.5 m) above
/// that cell's measured height, and no more than that below the ground.
#[derive(Debug, Clone)]
pub struct HeightEnvelope {
    cell_m: f32,
    width: usize,
    height: usize,
    origin: [f32; 2],
    /// Highest admitted z per cell; −∞ outside the grown footprint.
    top: Vec<f32>,
}

impl HeightEnvelope {
    /// The envelope of `patch`, a valid one ([`crate::PreparedTree::new`] refuses others).
    ///
    /// # Panics
    /// On a patch whose sizes disagree ([`HeightPatch::validate`]).
    pub fn new(patch: &HeightPatch) -> Self {
        debug_assert!(patch.validate().is_ok(), "{:?}", patch.validate());
        let (w, h) = (patch.width, patch.height);
        let margin = Self::margin(patch.cell_m);
        let near_crown = |col: usize, row: usize| {
            (row.saturating_sub(1)..(row + 2).min(h))
                .any(|r| (col.saturating_sub(1)..(col + 2).min(w)).any(|c| patch.crown[r * w + c]))
        };
        let top = (0..w * h)
            .map(|i| {
                if near_crown(i % w, i / w) {
                    patch.heights[i] + margin
                } else {
                    f32::NEG_INFINITY
                }
            })
            .collect();
        Self {
            cell_m: patch.cell_m,
            width: w,
            height: h,
            origin: patch.origin,
            top,
        }
    }

    /// How far above a cell's measured height a point may lie: half a cell, at most 0.5 m.
    pub fn margin(cell_m: f32) -> f32 {
        (0.5 * cell_m).min(0.5)
    }

    /// Whether a point (local metres) lies inside the envelope.
    pub fn admits(&self, p: [f32; 3]) -> bool {
        let col = ((p[0] - self.origin[0]) / self.cell_m).floor();
        let row = ((self.origin[1] - p[1]) / self.cell_m).floor();
        if col < 0.0 || row < 0.0 || col >= self.width as f32 || row >= self.height as f32 {
            return false;
        }
        let top = self.top[row as usize * self.width + col as usize];
        p[2] <= top && p[2] >= -Self::margin(self.cell_m)
    }

    /// Whether the box from `lo` to `hi` (local metres) holds any admitted point: a
    /// patch cell it overlaps reaches up to its bottom, and its top is not under the ground.
    pub fn meets(&self, lo: [f32; 3], hi: [f32; 3]) -> bool {
        if hi[2] < -Self::margin(self.cell_m) {
            return false;
        }
        let (w, h) = (self.width as f32, self.height as f32);
        let cols = (lo[0] - self.origin[0]) / self.cell_m..=(hi[0] - self.origin[0]) / self.cell_m;
        let rows = (self.origin[1] - hi[1]) / self.cell_m..=(self.origin[1] - lo[1]) / self.cell_m;
        if *cols.end() < 0.0 || *cols.start() >= w || *rows.end() < 0.0 || *rows.start() >= h {
            return false;
        }
        let span = |r: &std::ops::RangeInclusive<f32>, n: f32| {
            r.start().floor().max(0.0) as usize..=r.end().floor().min(n - 1.0) as usize
        };
        span(&rows, h)
            .any(|row| span(&cols, w).any(|col| self.top[row * self.width + col] >= lo[2]))
    }

    /// `n` points drawn uniformly from the admitted volume (local metres): a column by its
    /// admitted height, then a point of it. Training asks the network where the engine
    /// does. Empty when nothing is admitted.
    pub fn uniform_points(&self, n: usize, rng: &mut impl Rng) -> Vec<[f32; 3]> {
        let floor = -Self::margin(self.cell_m);
        let mut total = 0.0;
        let columns: Vec<(usize, f32)> = (self.top.iter().enumerate())
            .filter(|(_, top)| **top > floor)
            .map(|(i, top)| {
                total += top - floor;
                (i, total)
            })
            .collect();
        if columns.is_empty() {
            return Vec::new();
        }
        (0..n)
            .map(|_| {
                let at = rng.random::<f32>() * total;
                let k = columns.partition_point(|(_, upto)| *upto <= at);
                let i = columns[k.min(columns.len() - 1)].0;
                let (col, row) = ((i % self.width) as f32, (i / self.width) as f32);
                [
                    self.origin[0] + (col + rng.random::<f32>()) * self.cell_m,
                    self.origin[1] - (row + rng.random::<f32>()) * self.cell_m,
                    floor + rng.random::<f32>() * (self.top[i] - floor),
                ]
            })
            .collect()
    }
}

/// The DSM's upper envelope in the unit cube: a tree lies under its surface model and
/// inside its footprint. From the DSM volume points on a grid of
/// [`DsmEnvelope::CELLS`]² columns: a column's top is the highest DSM point in it and its 8
/// neighbours (the dilation makes up for the volume points' sparse tops and for crown edges
/// that fall between columns); a column with no DSM point within one column is outside.
#[derive(Debug, Clone)]
pub struct DsmEnvelope {
    top: Vec<f32>,
}

impl DsmEnvelope {
    /// Columns per side: about one 1 m DSM cell of a 24 m tree.
    pub const CELLS: usize = 24;

    fn cell(v: f32) -> usize {
        ((v * Self::CELLS as f32).floor().max(0.0) as usize).min(Self::CELLS - 1)
    }

    pub fn of(dsm: &[[f32; 3]]) -> Self {
        let n = Self::CELLS;
        let mut highest = vec![f32::NEG_INFINITY; n * n];
        for q in dsm {
            let c = Self::cell(q[1]) * n + Self::cell(q[0]);
            highest[c] = highest[c].max(q[2]);
        }
        let mut top = vec![f32::NEG_INFINITY; n * n];
        for row in 0..n {
            for col in 0..n {
                for r in row.saturating_sub(1)..(row + 2).min(n) {
                    for c in col.saturating_sub(1)..(col + 2).min(n) {
                        top[row * n + col] = top[row * n + col].max(highest[r * n + c]);
                    }
                }
            }
        }
        Self { top }
    }

    /// Whether `q` is inside the footprint and at most `margin` above the envelope.
    pub fn admits(&self, q: &[f32; 3], margin: f32) -> bool {
        q[2] <= self.top[Self::cell(q[1]) * Self::CELLS + Self::cell(q[0])] + margin
    }
}

/// `n` queries in `cube`'s unit cube under the measured surface of `chm`: the crown's cells
/// in turn (row by row, then again; spread evenly over them when there are more cells than
/// queries, as on a fine CHM), each query at a random point of its cell and up to `depth_m`
/// under the cell's height (under the ground where a cell is lower: the envelope drops
/// those). Without crown cells, every cell of the patch takes their place.
pub(crate) fn under_surface(
    chm: &HeightPatch,
    cube: &UnitCube,
    n: usize,
    depth_m: f32,
    rng: &mut ChaCha8Rng,
) -> Vec<[f32; 3]> {
    let crown: Vec<usize> = (0..chm.width * chm.height)
        .filter(|i| chm.crown[*i])
        .collect();
    let cells = if crown.is_empty() {
        (0..chm.width * chm.height).collect()
    } else {
        crown
    };
    if cells.is_empty() {
        return Vec::new();
    }
    let len = cells.len();
    (0..n)
        .map(|j| {
            let i = cells[if len <= n { j % len } else { j * len / n }];
            let (col, row) = ((i % chm.width) as f32, (i / chm.width) as f32);
            let x = chm.origin[0] + (col + rng.random::<f32>()) * chm.cell_m;
            let y = chm.origin[1] - (row + rng.random::<f32>()) * chm.cell_m;
            let z = chm.heights[i] - rng.random::<f32>() * depth_m;
            cube.apply([x, y, z].map(f64::from)).map(|v| v as f32)
        })
        .collect()
}

/// `n` queries in `cube`'s unit cube along the stem: uniform in a vertical cylinder of
/// `radius_m` about `centre`, the crown's ([`crown_centre`]), from the ground to the crown's
/// highest cell. The coarse grid's cells are wider than a trunk, so the passes seldom ask
/// where it stands; the network still decides which of these are occupied.
pub(crate) fn along_stem(
    chm: &HeightPatch,
    centre: [f32; 2],
    cube: &UnitCube,
    n: usize,
    radius_m: f32,
    rng: &mut ChaCha8Rng,
) -> Vec<[f32; 3]> {
    let top = chm.crown_top();
    (0..n)
        .map(|_| {
            // Uniform over the disc: the radius goes as the square root.
            let (r, a) = (
                radius_m * rng.random::<f32>().sqrt(),
                std::f32::consts::TAU * rng.random::<f32>(),
            );
            let z = top * rng.random::<f32>();
            cube.apply([centre[0] + r * a.cos(), centre[1] + r * a.sin(), z].map(f64::from))
                .map(|v| v as f32)
        })
        .collect()
}

/// Where the trunk is taken to stand: the centroid of the crown's cells weighted by their
/// height (the centre of the crown's volume under the measured surface). Not the local
/// origin: a served tree's is its treetop, a synthetic sample's its trunk's foot, which no
/// input shows. Nor the apex: on the tuning set the trunk's foot lies a median 0.24 m from
/// this centre (90th percentile 0.50 m) and 0.44 m (1.43 m) from the generator's apex
/// (docs/evaluation.md, "Trunks as trunks"). The patch's centre without crown cells.
pub(crate) fn crown_centre(chm: &HeightPatch) -> [f32; 2] {
    let (mut sum, mut w) = ([0.0f64; 2], 0.0f64);
    for i in (0..chm.heights.len()).filter(|&i| chm.crown[i] && chm.heights[i] > 0.0) {
        let (c, h) = (
            chm.cell_centre(i % chm.width, i / chm.width),
            f64::from(chm.heights[i]),
        );
        sum = [sum[0] + h * f64::from(c[0]), sum[1] + h * f64::from(c[1])];
        w += h;
    }
    if w > 0.0 {
        sum.map(|v| (v / w) as f32)
    } else {
        let half = [chm.width, chm.height].map(|k| 0.5 * k as f32 * chm.cell_m);
        [chm.origin[0] + half[0], chm.origin[1] - half[1]]
    }
}

/// The height of the slices [`ground_stem`] keeps stem queries in, metres.
pub(crate) const STEM_SLICE_M: f32 = 0.5;
/// Stem queries kept per slice under a cloud's lowest point: about the served clouds'
/// density on a trunk (twice the ground truth's 6 000 points per tree).
pub(crate) const STEM_PER_SLICE: usize = 4;

/// Grounds a cloud on its stem: under the lowest of the `chosen` queries, each slice of
/// [`STEM_SLICE_M`] from the ground up takes its [`STEM_PER_SLICE`] most probable `stems`
/// that are `inside` the envelope, whatever their probability: where the network is
/// least unsure a trunk stands. `cube` maps the unit cube to metres above the ground.
/// `chosen` stays most probable first.
pub(crate) fn ground_stem(
    chosen: &mut Vec<Scored>,
    stems: &[Scored],
    cube: &UnitCube,
    inside: impl Fn(&[f32; 3]) -> bool,
) {
    let z = |q: &[f32; 3]| cube.invert(q.map(f64::from))[2] as f32;
    let Some(low) = chosen.iter().map(|s| z(&s.1)).reduce(f32::min) else {
        return;
    };
    if low <= STEM_SLICE_M {
        return;
    }
    let slices = (low / STEM_SLICE_M).ceil() as usize;
    let mut by_slice: Vec<Vec<Scored>> = vec![Vec::new(); slices];
    for s in stems {
        let h = z(&s.1);
        if (0.0..low).contains(&h) && inside(&s.1) {
            by_slice[((h / STEM_SLICE_M) as usize).min(slices - 1)].push(*s);
        }
    }
    for mut slice in by_slice {
        slice.sort_by(|a, b| b.0.total_cmp(&a.0));
        chosen.extend(slice.into_iter().take(STEM_PER_SLICE));
    }
    chosen.sort_by(most_probable_first);
}

/// Most probable first; ties by position, so that the order never depends on the input's.
pub(crate) fn most_probable_first(a: &Scored, b: &Scored) -> std::cmp::Ordering {
    b.0.total_cmp(&a.0)
        .then(a.1.partial_cmp(&b.1).unwrap_or(std::cmp::Ordering::Equal))
}

/// A query with its occupancy probability and colour.
pub(crate) type Scored = (f32, [f32; 3], [f32; 3]);

/// Keeps at most `k` of the queries at least `min_p` probable (or the `floor` most
/// probable, when fewer are: an untrained or lost network still gives points), spread over
/// `cells`³ cells of the unit cube: every cell's most probable query first (most probable
/// first), then every cell's second, and so on — so the points cover the whole occupied
/// volume instead of crowding where the finest queries went.
pub(crate) fn spread_top_k(pool: &mut Vec<Scored>, k: usize, floor: usize, cells: u32, min_p: f32) {
    pool.sort_by(|a, b| b.0.total_cmp(&a.0));
    let probable = pool.partition_point(|s| s.0 >= min_p);
    pool.truncate(probable.max(floor));
    let side = cells.max(1) as f32;
    let mut seen: rustc_hash::FxHashMap<[u32; 3], u32> = Default::default();
    let ranked: Vec<(u32, Scored)> = pool
        .drain(..)
        .map(|s| {
            let cell =
                s.1.map(|v| (v.clamp(0.0, 1.0) * side).min(side - 1.0) as u32);
            let rank = seen.entry(cell).or_insert(0);
            *rank += 1;
            (*rank, s)
        })
        .collect();
    // Stable: within a rank, still the most probable first.
    pool.extend(first_by_rank(ranked, k));
}

/// The first `k` of `ranked` by rank, in their order within a rank: what a stable sort by
/// rank and `take(k)` give, by counting (ranks run from 1 to at most the queries' number).
fn first_by_rank(ranked: Vec<(u32, Scored)>, k: usize) -> Vec<Scored> {
    let top = ranked.iter().map(|(r, _)| *r as usize).max().unwrap_or(0);
    // start[r]: where rank r's first query goes, the count of lower ranks.
    let mut start = vec![0usize; top + 2];
    for (r, _) in &ranked {
        start[*r as usize + 1] += 1;
    }
    for r in 1..start.len() {
        start[r] += start[r - 1];
    }
    let take = k.min(ranked.len());
    let mut out = vec![(0.0, [0.0; 3], [0.0; 3]); take];
    for (r, s) in ranked {
        let at = &mut start[r as usize];
        if *at < take {
            out[*at] = s;
        }
        *at += 1;
    }
    out
}

/// One resolution of the coarse-to-fine query scheme: cells of side 1 / `res` of the unit
/// cube, addressed by integer coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct CellLevel {
    pub(crate) res: u32,
}

impl CellLevel {
    pub(crate) fn grid(side: usize) -> Self {
        Self {
            res: side.max(1) as u32,
        }
    }

    pub(crate) fn finer(self) -> Self {
        Self { res: self.res * 2 }
    }

    /// Every cell of the level, x fastest.
    pub(crate) fn all_cells(&self) -> Vec<[u32; 3]> {
        let r = self.res;
        (0..r)
            .flat_map(|z| (0..r).flat_map(move |y| (0..r).map(move |x| [x, y, z])))
            .collect()
    }

    /// Whether `cell` of this level can hold a query that `envelope` admits: `cube` maps
    /// the unit cube to the envelope's metres.
    pub(crate) fn meets(&self, cell: [u32; 3], envelope: &HeightEnvelope, cube: &UnitCube) -> bool {
        let s = f64::from(self.res);
        let corner = |d: u32| {
            cube.invert(cell.map(|v| f64::from(v + d) / s))
                .map(|v| v as f32)
        };
        envelope.meets(corner(0), corner(1))
    }

    /// One uniformly jittered query in each cell.
    pub(crate) fn jittered(&self, cells: &[[u32; 3]], rng: &mut ChaCha8Rng) -> Vec<[f32; 3]> {
        let s = self.res as f32;
        cells
            .iter()
            .map(|c| c.map(|v| (v as f32 + rng.random::<f32>()) / s))
            .collect()
    }

    /// The children (next level) of the ⌈n / 8⌉ cells whose queries `scored` (probability
    /// first, in the order of `cells`) are the most probable; ties keep the lower index.
    /// With a `keep` test, children it refuses are skipped and the next most probable
    /// cells' children take their place, up to 8 × ⌈n / 8⌉ children.
    pub(crate) fn split_best(
        &self,
        cells: &[[u32; 3]],
        scored: &[Scored],
        n: usize,
        keep: Option<&dyn Fn(CellLevel, [u32; 3]) -> bool>,
    ) -> Vec<[u32; 3]> {
        let want = 8 * n.div_ceil(8).max(1);
        let mut order: Vec<usize> = (0..cells.len()).collect();
        let by_probability =
            |a: &usize, b: &usize| scored[*b].0.total_cmp(&scored[*a].0).then(a.cmp(b));
        let children = |i: usize| {
            let [x, y, z] = cells[i];
            (0..8u32).map(move |k| [2 * x + (k & 1), 2 * y + (k >> 1 & 1), 2 * z + (k >> 2)])
        };
        let Some(keep) = keep else {
            let parents = (want / 8).min(cells.len());
            if parents == 0 {
                return Vec::new();
            }
            order.select_nth_unstable_by(parents - 1, by_probability);
            order.truncate(parents);
            order.sort_unstable();
            return order.into_iter().flat_map(children).collect();
        };
        order.sort_unstable_by(by_probability);
        let finer = self.finer();
        let mut chosen: Vec<(usize, [u32; 3])> = Vec::with_capacity(want);
        for i in order {
            chosen.extend(children(i).filter(|c| keep(finer, *c)).map(|c| (i, c)));
            if chosen.len() >= want {
                break;
            }
        }
        chosen.truncate(want);
        // In the order of their parents, as without a test.
        chosen.sort_by_key(|(i, _)| *i);
        chosen.into_iter().map(|(_, c)| c).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::InferenceParams;
    use rand::SeedableRng;

    #[test]
    fn the_height_envelope_admits_the_crown_under_its_surface_and_one_cell_around() {
        let e = HeightEnvelope::new(&one_crown_cell());
        assert!(e.admits([0.0, 0.0, 6.4]));
        assert!(!e.admits([0.0, 0.0, 6.6]), "more than half a cell above");
        assert!(!e.admits([0.0, 0.0, -0.6]), "under the ground");
        // The ring around the crown: admitted up to its own height + half a cell.
        assert!(e.admits([1.0, 0.0, 0.4]));
        assert!(!e.admits([1.0, 0.0, 3.0]));
        // Two cells out (the tall neighbour): outside the footprint; outside the patch too.
        assert!(!e.admits([-2.0, 2.0, 1.0]));
        assert!(!e.admits([10.0, 0.0, 1.0]));
    }

    /// A 5 × 5 patch of 1 m cells, one 6 m crown cell in the middle, a 9 m neighbour in the
    /// corner.
    fn one_crown_cell() -> HeightPatch {
        let mut heights = vec![0.0; 25];
        let mut crown = vec![false; 25];
        heights[12] = 6.0;
        crown[12] = true;
        heights[0] = 9.0;
        HeightPatch {
            cell_m: 1.0,
            width: 5,
            height: 5,
            origin: [-2.5, 2.5],
            heights,
            crown,
        }
    }

    #[test]
    fn points_drawn_from_the_envelope_fill_it_by_volume() {
        let e = HeightEnvelope::new(&one_crown_cell());
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let pts = e.uniform_points(20_000, &mut rng);
        assert_eq!(pts.len(), 20_000);
        assert!(pts.iter().all(|p| e.admits(*p)));
        // The crown column holds 7 m of the 7 + 8 × 1 m admitted: 7 / 15 of the points.
        let crown = pts
            .iter()
            .filter(|p| p[0].abs() < 0.5 && p[1].abs() < 0.5)
            .count();
        let share = crown as f64 / pts.len() as f64;
        assert!((share - 7.0 / 15.0).abs() < 0.02, "{share}");
        // Nothing admitted, nothing drawn.
        let mut bare = one_crown_cell();
        bare.crown[12] = false;
        assert!(
            HeightEnvelope::new(&bare)
                .uniform_points(10, &mut rng)
                .is_empty()
        );
    }

    #[test]
    fn a_box_meets_the_envelope_where_it_holds_an_admitted_point() {
        let e = HeightEnvelope::new(&one_crown_cell());
        assert!(
            e.meets([-0.2, -0.2, 5.0], [0.2, 0.2, 7.0]),
            "across the crown's top"
        );
        assert!(!e.meets([-0.2, -0.2, 6.6], [0.2, 0.2, 8.0]), "above it");
        assert!(
            !e.meets([-0.2, -0.2, -3.0], [0.2, 0.2, -0.6]),
            "under the ground"
        );
        // Reaching from the ring (0.5 m high) into the crown cell, high up: the crown's.
        assert!(e.meets([0.3, -0.2, 4.0], [1.2, 0.2, 5.0]));
        assert!(
            !e.meets([0.6, -0.2, 4.0], [1.2, 0.2, 5.0]),
            "the ring only, too high"
        );
        // The tall tree outside the footprint, and outside the patch.
        assert!(!e.meets([-2.4, 1.6, 0.0], [-1.6, 2.4, 8.0]));
        assert!(!e.meets([3.0, -1.0, 0.0], [4.0, 1.0, 1.0]));
        // Spanning the whole patch.
        assert!(e.meets([-9.0, -9.0, -9.0], [9.0, 9.0, 9.0]));
    }

    #[test]
    fn no_cell_holding_an_admitted_point_is_skipped() {
        // Every admitted point of a random sample lies in a cell that meets the envelope, at
        // every level; and cells are skipped (most of the cube is outside the crown).
        let patch = one_crown_cell();
        let e = HeightEnvelope::new(&patch);
        let cube = UnitCube {
            centre: [0.0, 0.0, 3.0],
            scale: 7.0,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for res in [4, 8, 16, 32, 64] {
            let level = CellLevel { res };
            let mut admitted = 0;
            for _ in 0..20_000 {
                let u: [f32; 3] = [rng.random(), rng.random(), rng.random()];
                let m = cube.invert(u.map(f64::from)).map(|v| v as f32);
                if e.admits(m) {
                    admitted += 1;
                    let cell = u.map(|v| ((v * res as f32) as u32).min(res - 1));
                    assert!(level.meets(cell, &e, &cube), "{u:?} in {cell:?} at {res}");
                }
            }
            assert!(admitted > 50, "{admitted} at {res}");
            let meeting = level
                .all_cells()
                .into_iter()
                .filter(|c| level.meets(*c, &e, &cube));
            assert!(meeting.count() < (res as usize).pow(3) / 2, "at {res}");
        }
    }

    #[test]
    fn a_refinement_skips_refused_children_for_the_next_cells() {
        let level = CellLevel::grid(4);
        let cells = level.all_cells();
        // The most probable cell first, then by index.
        let scored: Vec<Scored> = (0..cells.len())
            .map(|i| {
                (
                    if i == 5 { 0.9 } else { 0.5 - 0.001 * i as f32 },
                    [0.0; 3],
                    [0.0; 3],
                )
            })
            .collect();
        // Children with an odd x refused: each parent gives 4, so 16 children take 4 parents.
        let keep = |_: CellLevel, c: [u32; 3]| c[0].is_multiple_of(2);
        let children = level.split_best(&cells, &scored, 16, Some(&keep));
        assert_eq!(children.len(), 16);
        assert!(children.iter().all(|c| c[0].is_multiple_of(2)));
        let parents: Vec<[u32; 3]> = children.iter().map(|c| c.map(|v| v / 2)).collect();
        let mut distinct = parents.clone();
        distinct.dedup();
        // In the parents' order: cells 0, 1, 2 and 5.
        assert_eq!(distinct, [cells[0], cells[1], cells[2], cells[5]]);
        // Fewer children than asked for where too few are kept; none where none is.
        let only_one = |_: CellLevel, c: [u32; 3]| c == [6, 6, 6];
        assert_eq!(
            level.split_best(&cells, &scored, 16, Some(&only_one)),
            [[6, 6, 6]]
        );
        assert!(level.split_best(&[], &[], 16, Some(&keep)).is_empty());
        assert!(level.split_best(&[], &[], 16, None).is_empty());
    }

    #[test]
    fn surface_queries_lie_in_the_crown_cells_just_under_their_heights() {
        // A 4 × 3 patch of 2 m cells; crown cells 5 (8 m) and 6 (4 m).
        let mut heights = vec![1.0; 12];
        let mut crown = vec![false; 12];
        (heights[5], heights[6]) = (8.0, 4.0);
        (crown[5], crown[6]) = (true, true);
        let mut chm = HeightPatch {
            cell_m: 2.0,
            width: 4,
            height: 3,
            origin: [-4.0, 3.0],
            heights,
            crown,
        };
        let cube = UnitCube {
            centre: [0.0, 0.0, 4.0],
            scale: 10.0,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let q = under_surface(&chm, &cube, 100, 0.5, &mut rng);
        assert_eq!(q.len(), 100);
        let mut per_cell = [0; 2];
        for u in &q {
            let m = cube.invert(u.map(f64::from));
            // Cell 5 is column 1, row 1: x ∈ [−2, 0), y ∈ (−1, 1]; cell 6 the next column.
            assert!((-1.0..=1.0).contains(&m[1]), "{m:?}");
            let (cell, top) = if m[0] < 0.0 { (0, 8.0) } else { (1, 4.0) };
            assert!((-2.0..2.0).contains(&m[0]), "{m:?}");
            assert!(m[2] <= top + 1e-5 && m[2] >= top - 0.5 - 1e-5, "{m:?}");
            per_cell[cell] += 1;
        }
        assert_eq!(per_cell, [50, 50], "the crown's cells in turn");
        // No crown: the whole patch's surface instead; no cell at all: no query.
        chm.crown = vec![false; 12];
        let q = under_surface(&chm, &cube, 24, 0.0, &mut rng);
        let mut per_cell = [0; 12];
        for u in &q {
            let m = cube.invert(u.map(f64::from));
            let (col, row) = (((m[0] + 4.0) / 2.0) as usize, ((3.0 - m[1]) / 2.0) as usize);
            let i = row * 4 + col;
            assert!(
                (m[2] - f64::from(chm.heights[i])).abs() < 1e-4,
                "{m:?} in cell {i}"
            );
            per_cell[i] += 1;
        }
        assert_eq!(per_cell, [2; 12], "every cell of the patch, twice");
        // More crown cells than queries (a fine CHM): spread over all of them, south too.
        let fine = HeightPatch {
            cell_m: 0.1,
            width: 100,
            height: 100,
            origin: [-5.0, 5.0],
            heights: vec![3.0; 10_000],
            crown: vec![true; 10_000],
        };
        let q = under_surface(&fine, &cube, 100, 0.5, &mut rng);
        let mut rows: Vec<u64> = q
            .iter()
            .map(|u| ((5.0 - cube.invert(u.map(f64::from))[1]) / 0.1) as u64)
            .collect();
        rows.dedup();
        assert_eq!(
            rows,
            (0..100).collect::<Vec<u64>>(),
            "one query per row, north to south"
        );
        let empty = HeightPatch {
            width: 0,
            height: 0,
            heights: vec![],
            crown: vec![],
            ..chm
        };
        assert!(under_surface(&empty, &cube, 24, 0.5, &mut rng).is_empty());
    }

    #[test]
    fn the_dsm_envelope_keeps_the_crown_and_drops_what_floats_or_strays() {
        // A column of DSM points up to 0.5 at x, y ∈ [0.4, 0.6).
        let mut dsm: Vec<[f32; 3]> = vec![];
        for x in 0..20 {
            for y in 0..20 {
                for z in [0.0, 0.25, 0.5] {
                    dsm.push([0.4 + 0.01 * x as f32, 0.4 + 0.01 * y as f32, z]);
                }
            }
        }
        let e = DsmEnvelope::of(&dsm);
        assert!(e.admits(&[0.5, 0.5, 0.3], 0.0));
        assert!(e.admits(&[0.5, 0.5, 0.51], 0.02));
        assert!(!e.admits(&[0.5, 0.5, 0.6], 0.02), "above the surface");
        assert!(!e.admits(&[0.1, 0.9, 0.1], 0.02), "outside the footprint");
        // The footprint covers columns 9..=14: column 15 is still in (dilation), 16 not.
        let centre = |c: f32| (c + 0.5) / DsmEnvelope::CELLS as f32;
        assert!(e.admits(&[centre(14.0), 0.5, 0.2], 0.0));
        assert!(e.admits(&[centre(15.0), 0.5, 0.2], 0.0));
        assert!(!e.admits(&[centre(16.0), 0.5, 0.2], 0.0));
        // Every DSM point is under the envelope it makes.
        assert!(dsm.iter().all(|q| e.admits(q, 0.0)));
    }

    #[test]
    fn refinement_splits_the_most_probable_cells_into_their_children() {
        let level = CellLevel::grid(4);
        let cells = level.all_cells();
        assert_eq!(cells.len(), 64);
        assert_eq!(cells[1], [1, 0, 0]);
        assert_eq!(cells[4], [0, 1, 0]);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let q = level.jittered(&cells, &mut rng);
        for (c, q) in cells.iter().zip(&q) {
            for a in 0..3 {
                assert!(q[a] >= c[a] as f32 / 4.0 && q[a] < (c[a] + 1) as f32 / 4.0);
            }
        }
        // Probable: the cells with z = 3 (the crown's top), most of all x = 0 there.
        let scored: Vec<(f32, [f32; 3], [f32; 3])> = cells
            .iter()
            .zip(&q)
            .map(|(c, q)| {
                let p = if c[2] == 3 {
                    0.5 + 0.1 * (c[0] == 0) as u8 as f32
                } else {
                    0.01
                };
                (p, *q, [0.0; 3])
            })
            .collect();
        // 30 queries → the 4 best cells (x = 0, z = 3) → 32 children at resolution 8.
        let children = level.split_best(&cells, &scored, 30, None);
        assert_eq!(children.len(), 32);
        let finer = level.finer();
        assert_eq!(finer.res, 8);
        for ch in &children {
            assert!(ch[0] <= 1 && ch[2] >= 6, "{ch:?}");
        }
        let mut uniq = children.clone();
        uniq.sort();
        uniq.dedup();
        assert_eq!(uniq.len(), 32, "every child once");
        // Asking for more than there are: every cell, each split.
        assert_eq!(
            level.split_best(&cells, &scored, 10_000, None).len(),
            64 * 8
        );
        // The engine's query count adds the refinements as multiples of 8.
        let p = InferenceParams {
            coarse_queries: 4096,
            fine_queries: vec![30, 16],
            surface_queries: Some((100, 0.5)),
            stem_queries: Some((7, 0.6)),
            ..InferenceParams::default()
        };
        assert_eq!(p.query_count(), 4096 + 32 + 16 + 100 + 7);
    }

    #[test]
    fn ranks_are_taken_as_a_stable_sort_by_rank_takes_them() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for n in [0usize, 1, 7, 300] {
            let ranked: Vec<(u32, Scored)> = (0..n)
                .map(|i| {
                    let r = rng.random_range(1..6u32);
                    (r, (i as f32, [r as f32, 0.0, 0.0], [0.0; 3]))
                })
                .collect();
            for k in [0, 1, n / 2, n, n + 3] {
                let mut sorted = ranked.clone();
                sorted.sort_by_key(|(r, _)| *r);
                let want: Vec<Scored> = sorted.into_iter().take(k).map(|(_, s)| s).collect();
                assert_eq!(first_by_rank(ranked.clone(), k), want, "n {n}, k {k}");
            }
        }
    }

    #[test]
    fn the_spread_top_k_covers_every_occupied_cell_before_a_second_point_in_any() {
        // Two cells of a 2³ grid: nine probable queries crowd the first, one the second;
        // one improbable query sits in a third.
        let mut pool: Vec<Scored> = (0..9)
            .map(|i| {
                (
                    0.9 - 0.01 * i as f32,
                    [0.1 + 0.01 * i as f32, 0.1, 0.1],
                    [0.0; 3],
                )
            })
            .collect();
        pool.push((0.6, [0.9, 0.9, 0.9], [1.0; 3]));
        pool.push((0.2, [0.9, 0.1, 0.1], [0.5; 3]));
        let mut top = pool.clone();
        spread_top_k(&mut top, 2, 0, 2, 0.5);
        // Plain top-2 would take two of the crowded cell.
        assert_eq!(top.iter().map(|s| s.0).collect::<Vec<_>>(), [0.9, 0.6]);
        // Asking for more: the crowded cell's next points, most probable first, and never
        // the improbable one.
        let mut top = pool.clone();
        spread_top_k(&mut top, 100, 0, 2, 0.5);
        assert_eq!(top.len(), 10);
        assert_eq!(top[2].0, 0.89);
        assert!(top.iter().all(|s| s.0 >= 0.5));
        // With a floor above the probable count, the most probable of the rest too.
        let mut top = pool.clone();
        spread_top_k(&mut top, 100, 11, 2, 0.5);
        assert_eq!(top.len(), 11);
    }

    #[test]
    fn stem_queries_stand_about_the_crown_centre_from_the_ground_to_the_top() {
        let chm = HeightPatch {
            cell_m: 1.0,
            width: 3,
            height: 3,
            origin: [-1.5, 1.5],
            heights: vec![2.0, 3.0, 2.0, 3.0, 3.0, 9.0, 2.0, 3.0, 12.0],
            // The 12 m corner is another tree's: the crown's top is 9 m, east of the patch's
            // centre (the origin: a sample's trunk foot); the crown's centre, weighted by
            // height, is (4, 2) / 27 m.
            crown: vec![true, true, true, true, true, true, true, true, false],
        };
        let cube = UnitCube {
            centre: [0.0, 0.0, 5.0],
            scale: 12.0,
        };
        let c = crown_centre(&chm);
        assert!((c[0] - 4.0 / 27.0).abs() < 1e-6 && (c[1] - 2.0 / 27.0).abs() < 1e-6);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let q = along_stem(&chm, c, &cube, 2_000, 0.4, &mut rng);
        assert_eq!(q.len(), 2_000);
        let m: Vec<[f64; 3]> = q.iter().map(|u| cube.invert(u.map(f64::from))).collect();
        assert!(
            m.iter()
                .all(|m| (m[0] - f64::from(c[0])).hypot(m[1] - f64::from(c[1])) <= 0.4 + 1e-5),
            "in the cylinder about the crown's centre"
        );
        assert!(
            m.iter().all(|m| (-1e-5..=9.0 + 1e-5).contains(&m[2])),
            "ground to top"
        );
        // Even over the height and over the disc (half the queries within r / √2).
        let low = m.iter().filter(|m| m[2] < 4.5).count();
        let inner = m
            .iter()
            .filter(|m| (m[0] - f64::from(c[0])).hypot(m[1] - f64::from(c[1])) < 0.4 / 2f64.sqrt())
            .count();
        assert!(
            (900..1_100).contains(&low) && (900..1_100).contains(&inner),
            "{low} {inner}"
        );
    }

    #[test]
    fn a_cloud_is_grounded_on_its_most_probable_stem_queries() {
        let cube = UnitCube {
            centre: [0.0, 0.0, 4.0],
            scale: 10.0,
        };
        let at = |z: f32| cube.apply([0.0, 0.0, f64::from(z)]).map(|v| v as f32);
        let crown: Vec<Scored> = (0..20)
            .map(|i| (0.9, at(3.0 + 0.1 * i as f32), [0.0; 3]))
            .collect();
        // Stem queries from 0 to 4 m: slice k (0.5 m each) holds 6 of them at p 0.1–0.6; one in
        // slice 2 is outside the envelope, and those above the crown's lowest point (3 m) or
        // under the ground are not taken.
        let mut stems: Vec<Scored> = Vec::new();
        for k in 0..8 {
            for j in 0..6 {
                let z = 0.5 * k as f32 + 0.05 + 0.07 * j as f32;
                stems.push((0.1 * (j + 1) as f32, at(z), [k as f32, j as f32, 0.0]));
            }
        }
        stems.push((0.99, at(-0.2), [0.0; 3]));
        let outside = stems[2 * 6 + 5].1;
        let mut chosen = crown.clone();
        ground_stem(&mut chosen, &stems, &cube, |q| *q != outside);
        let added: Vec<&Scored> = chosen.iter().filter(|s| s.0 < 0.9).collect();
        // Six slices under 3 m, four each, the most probable: j 5, 4, 3, 2 (in slice 2, 4 to 1).
        assert_eq!(added.len(), 6 * STEM_PER_SLICE);
        for k in 0..6 {
            let mut js: Vec<u32> = added
                .iter()
                .filter(|s| s.2[0] == k as f32)
                .map(|s| s.2[1] as u32)
                .collect();
            js.sort();
            assert_eq!(
                js,
                if k == 2 {
                    vec![1, 2, 3, 4]
                } else {
                    vec![2, 3, 4, 5]
                },
                "slice {k}"
            );
        }
        assert!(
            chosen.windows(2).all(|w| w[0].0 >= w[1].0),
            "most probable first"
        );
        // A cloud already on the ground takes none.
        let mut grounded = crown.clone();
        grounded.push((0.8, at(0.3), [0.0; 3]));
        let before = grounded.len();
        ground_stem(&mut grounded, &stems, &cube, |_| true);
        assert_eq!(grounded.len(), before);
    }
}
