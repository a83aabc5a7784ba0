//! One tile, end to end up to the encoder: tile bounds through PROJ → windowed reads →
//! canopy height model → segmentation → the trees whose apex the tile owns → per-tree inputs
//! → the reconstructor → clouds placed back in the dataset CRS.

use std::time::{Duration, Instant};

use serde::Serialize;
use treeon_model::{HeightPatch, Reconstructor, TreeCloud, TreeInput};

use crate::crs::{self, WEB_MERCATOR};
use crate::dataset::{Dataset, Heights, TreeSelection};
use crate::raster::Grid;
use crate::segment::{self, Segment};
use crate::{Bounds, TileId, TilesError};

/// One tree of a tile, in the dataset CRS.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TileTree {
    /// Stable id: 1 + the apex cell's index in the height raster (row-major).
    pub id: u64,
    /// Apex position (easting, northing) in the dataset CRS.
    pub x: f64,
    pub y: f64,
    /// Ground height under the apex (0 for CHM-only datasets, whose z is above ground).
    pub ground_z: f64,
    pub height_m: f64,
    pub crown_area_m2: f64,
    pub crown_diameter_m: f64,
    pub crown_radius_m: f64,
    pub isolated: bool,
    pub confidence: f32,
    /// The crown's outline in the dataset CRS.
    pub crown: geo::Polygon<f64>,
    /// CRS units per ground metre at the tree ([`Dataset::map_per_metre`]): its cloud, in
    /// metres, is scaled by it horizontally to sit in the map at its true size.
    #[serde(skip)]
    pub scale: f64,
}

/// Wall-clock time per stage.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageTimings {
    pub read: Duration,
    pub segment: Duration,
    /// The network's inputs: orthophoto crops and height patches, per tree.
    pub prepare: Duration,
    /// The reconstructor itself (for the network: its forward passes), without `densify`.
    pub infer: Duration,
    /// The reconstructor's post-processing: top-K, densification, trunk, colours (zero
    /// for models that report none, such as the geometric stand-in).
    pub densify: Duration,
}

impl std::ops::AddAssign for StageTimings {
    fn add_assign(&mut self, o: StageTimings) {
        self.read += o.read;
        self.segment += o.segment;
        self.prepare += o.prepare;
        self.infer += o.infer;
        self.densify += o.densify;
    }
}

/// The trees of a tile with their clouds (same order), in the dataset CRS.
#[derive(Debug, Clone, Default)]
pub struct TileOutput {
    pub tile: Option<TileId>,
    /// The tile's bounds in the dataset CRS (enclosing the curved mercator edges).
    pub bounds: Option<Bounds>,
    pub trees: Vec<TileTree>,
    /// Per tree: points in the local frame of the tree (offsets from its apex and ground).
    pub clouds: Vec<TreeCloud>,
    pub timings: StageTimings,
}

impl TileOutput {
    pub fn point_count(&self) -> usize {
        self.clouds.iter().map(|c| c.len()).sum()
    }

    /// Every point in the dataset CRS (x, y and z = ground + the cloud's height), tree by
    /// tree in the order of `trees` and `clouds`.
    pub fn dataset_points(&self) -> Vec<[f64; 3]> {
        let mut pts = Vec::with_capacity(self.point_count());
        for (tree, cloud) in self.trees.iter().zip(&self.clouds) {
            pts.extend(cloud.positions.iter().map(|p| {
                [
                    tree.x + p[0] as f64 * tree.scale,
                    tree.y + p[1] as f64 * tree.scale,
                    tree.ground_z + p[2] as f64,
                ]
            }));
        }
        pts
    }
}

/// Heights below ground are clamped to it; nodata (NaN) stays nodata (`f32::max` would turn
/// it into 0, i.e. open ground).
fn non_negative(v: f32) -> f32 {
    if v.is_nan() { v } else { v.max(0.0) }
}

/// The ground under every cell of `surface`, from a DTM on any grid and in any CRS:
/// bilinear at the DSM cell centres (transformed by PROJ when the DTM's CRS differs).
fn ground_under(
    ds: &Dataset,
    surface: &Grid,
    dtm: &crate::raster::RasterSource,
) -> Result<Option<Vec<f32>>, TilesError> {
    let mut centres = Vec::with_capacity(surface.width * surface.height);
    for row in 0..surface.height {
        for col in 0..surface.width {
            centres.push(surface.cell_centre(col, row));
        }
    }
    let mut area = surface.bounds();
    if dtm.foreign_crs {
        crs::transform_points(&ds.wkt, &dtm.wkt, &mut centres)?;
        area = crs::transform_bounds(&ds.wkt, &dtm.wkt, area)?;
    }
    let Some(terrain) = dtm.read_heights(area.expand(2.0 * dtm.pixel_size().0))? else {
        return Ok(None);
    };
    Ok(Some(
        centres.iter().map(|&(x, y)| terrain.sample(x, y)).collect(),
    ))
}

/// Estimates the ground under a surface model by a grey-scale opening (erosion, then
/// dilation) with a square window wider than any crown: trees vanish, terrain (which the
/// opening preserves where it is smoother than the window) stays. Nodata cells are ignored
/// and stay nodata.
pub fn estimate_ground(surface: &Grid, window_cells: usize) -> Vec<f32> {
    let r = window_cells / 2;
    let eroded = morph(&surface.data, surface.width, surface.height, r, f32::min);
    let opened = morph(&eroded, surface.width, surface.height, r, f32::max);
    opened
        .iter()
        .zip(&surface.data)
        .map(|(g, s)| if s.is_nan() { f32::NAN } else { *g })
        .collect()
}

/// A separable running min or max over a (2r + 1)² square, NaN ignored. Written here with
/// monotonic queues (O(1) per cell whatever the window): the image crates' morphology works
/// on 8-bit images only.
fn morph(data: &[f32], w: usize, h: usize, r: usize, pick: fn(f32, f32) -> f32) -> Vec<f32> {
    let better = |a: f32, b: f32| pick(a, b) == a && a != b;
    let pass = |src: &[f32], len: usize, lines: usize, at: &dyn Fn(usize, usize) -> usize| {
        let mut out = vec![f32::NAN; src.len()];
        let mut queue: std::collections::VecDeque<usize> = std::collections::VecDeque::new();
        for line in 0..lines {
            queue.clear();
            let mut next = 0;
            for i in 0..len {
                // Admit everything up to i + r.
                while next < len && next <= i + r {
                    let v = src[at(line, next)];
                    if !v.is_nan() {
                        while let Some(&back) = queue.back() {
                            if better(v, src[at(line, back)]) || v == src[at(line, back)] {
                                queue.pop_back();
                            } else {
                                break;
                            }
                        }
                        queue.push_back(next);
                    }
                    next += 1;
                }
                while let Some(&front) = queue.front() {
                    if front + r < i {
                        queue.pop_front();
                    } else {
                        break;
                    }
                }
                if let Some(&front) = queue.front() {
                    out[at(line, i)] = src[at(line, front)];
                }
            }
        }
        out
    };
    let rows = pass(data, w, h, &|line, i| line * w + i);
    pass(&rows, h, w, &|line, i| i * w + line)
}

/// Reads the CHM (and the ground) over `b`, where the CRS has `scale` units per ground
/// metre (the grids carry it).
fn read_chm(
    ds: &Dataset,
    b: Bounds,
    scale: f64,
) -> Result<Option<(Grid, Option<Grid>)>, TilesError> {
    let scaled = |found: Option<(Grid, Option<Grid>)>| {
        found.map(|(mut chm, ground)| {
            chm.scale = scale;
            (chm, ground.map(|g| Grid { scale, ..g }))
        })
    };
    Ok(scaled(read_unscaled_chm(ds, b, scale)?))
}

fn read_unscaled_chm(
    ds: &Dataset,
    b: Bounds,
    scale: f64,
) -> Result<Option<(Grid, Option<Grid>)>, TilesError> {
    match &ds.heights {
        Heights::Canopy { chm } => Ok(chm.read_heights(b)?.map(|mut g| {
            for v in &mut g.data {
                *v = non_negative(*v);
            }
            (g, None)
        })),
        Heights::SurfaceAndTerrain { dsm, dtm } => {
            let Some(mut surface) = dsm.read_heights(b)? else {
                return Ok(None);
            };
            let Some(ground) = ground_under(ds, &surface, dtm)? else {
                return Ok(None);
            };
            for (s, g) in surface.data.iter_mut().zip(&ground) {
                *s = non_negative(*s - g);
            }
            let ground = Grid {
                data: ground,
                ..surface.clone()
            };
            Ok(Some((surface, Some(ground))))
        }
        Heights::Surface { dsm } => {
            // Read far enough round the window that the opening sees the ground beside
            // every crown inside it, then keep the window.
            let span = ds.ground_window_m();
            let Some(wide) = dsm.read_heights(b.expand(span * scale))? else {
                return Ok(None);
            };
            let window = (span * scale / wide.res_x).ceil() as usize | 1;
            let ground = estimate_ground(&wide, window);
            let mut chm = wide.clone();
            for (s, g) in chm.data.iter_mut().zip(&ground) {
                *s = non_negative(*s - g);
            }
            let ground = Grid {
                data: ground,
                ..wide
            };
            let (Some(chm), Some(ground)) = (chm.crop(b), ground.crop(b)) else {
                return Ok(None);
            };
            Ok(Some((chm, Some(ground))))
        }
    }
}

/// The network input of one segmented tree.
fn tree_input(
    ds: &Dataset,
    ortho: &gdal::Dataset,
    chm: &Grid,
    seg: &Segment,
    tree: &TileTree,
    model: &dyn Reconstructor,
) -> Result<TreeInput, TilesError> {
    let (id, apex, scale) = (tree.id, (tree.x, tree.y), tree.scale);
    let (mut c0, mut r0, mut c1, mut r1) = (usize::MAX, usize::MAX, 0, 0);
    for &i in &seg.cells {
        let (c, r) = (i % chm.width, i / chm.width);
        (c0, r0, c1, r1) = (c0.min(c), r0.min(r), c1.max(c), r1.max(r));
    }
    // One cell of context round the crown.
    let (c0, r0) = (c0.saturating_sub(1), r0.saturating_sub(1));
    let (c1, r1) = ((c1 + 1).min(chm.width - 1), (r1 + 1).min(chm.height - 1));
    let (w, h) = (c1 - c0 + 1, r1 - r0 + 1);
    let mut heights = Vec::with_capacity(w * h);
    let mut crown = vec![false; w * h];
    for r in r0..=r1 {
        for c in c0..=c1 {
            let v = chm.at(c, r);
            heights.push(if v.is_finite() { v } else { 0.0 });
        }
    }
    for &i in &seg.cells {
        let (c, r) = (i % chm.width, i / chm.width);
        crown[(r - r0) * w + (c - c0)] = true;
    }
    let west = chm.west + c0 as f64 * chm.res_x;
    let north = chm.north - r0 as f64 * chm.res_y;
    let spec = model.input_spec();
    // The crop is so many ground metres wide: that many CRS units times the scale.
    let e = spec.half_extent_m(seg.radius_max_m as f32);
    let e_map = e as f64 * scale;
    let crop = Bounds::new(
        apex.0 - e_map,
        apex.1 - e_map,
        apex.0 + e_map,
        apex.1 + e_map,
    );
    // Pixel centres of the crop, in the orthophoto's CRS (through PROJ when it is not the
    // dataset's): where it has data.
    let n = spec.image_px as usize;
    let step = crop.width() / n as f64;
    let mut centres = Vec::with_capacity(n * n);
    for r in 0..n {
        for c in 0..n {
            centres.push((
                crop.min_x + (c as f64 + 0.5) * step,
                crop.max_y - (r as f64 + 0.5) * step,
            ));
        }
    }
    let mut ortho = if ds.orthophoto.foreign_crs {
        crs::transform_points(&ds.wkt, &ds.orthophoto.wkt, &mut centres)?;
        let colours = ds.orthophoto.sample_rgb_with(ortho, &centres)?;
        image::RgbImage::from_fn(spec.image_px, spec.image_px, |c, r| {
            image::Rgb(colours[r as usize * n + c as usize])
        })
    } else {
        ds.orthophoto.read_rgb_with(ortho, crop, spec.image_px)?
    };
    // A crop past the orthophoto's edge or into its nodata: the nearest colour with data
    // there, not black (the network never saw black ground, and the colour match would
    // darken the crown).
    let missing: Vec<bool> = centres
        .iter()
        .zip(ortho.pixels())
        .map(|(&(x, y), p)| !ds.orthophoto.has_data_at(x, y, p.0))
        .collect();
    if missing.contains(&true) {
        crate::raster::fill_from_nearest(&mut ortho, &missing);
    }
    Ok(TreeInput {
        id,
        height_m: seg.height_m,
        crown_radius_m: seg.radius_max_m as f32,
        ortho,
        ortho_half_extent_m: e,
        chm: HeightPatch {
            cell_m: (chm.res_x / scale) as f32,
            width: w,
            height: h,
            origin: [
                ((west - apex.0) / scale) as f32,
                ((north - apex.1) / scale) as f32,
            ],
            heights,
            crown,
        },
    })
}

/// A segmented tree with its record.
struct Found {
    seg: Segment,
    tree: TileTree,
}

/// Reads and segments the heights over `window` and keeps the selected trees (isolated
/// ones unless the dataset says `all`) whose apex lies inside the dataset and whose ground
/// is known.
fn detect(
    ds: &Dataset,
    window: Bounds,
    scale: f64,
    timings: &mut StageTimings,
) -> Result<Option<(Grid, Vec<Found>)>, TilesError> {
    let t0 = Instant::now();
    let Some((chm, ground)) = read_chm(ds, window, scale)? else {
        return Ok(None);
    };
    timings.read = t0.elapsed();
    let t1 = Instant::now();
    let raster_width = ds.heights.primary().width as u64;
    let mut found = Vec::new();
    for mut seg in segment::segment(&chm, &ds.config.segmentation, ds.config.max_crown_radius_m) {
        if ds.config.trees == TreeSelection::Isolated && !seg.isolated {
            continue;
        }
        let (x, y) = chm.cell_centre(seg.apex.0, seg.apex.1);
        // Sizes at the tree's own scale: the same whichever window found it.
        let scale = ds.map_per_metre(x, y)?;
        seg.measure(chm.res_x / scale, chm.res_y / scale);
        let ground_z = match &ground {
            Some(g) => g.at(seg.apex.0, seg.apex.1) as f64,
            None => 0.0,
        };
        if !ds.bounds.contains(x, y) || !ground_z.is_finite() {
            continue;
        }
        let id = 1 + (chm.row0 + seg.apex.1) as u64 * raster_width + (chm.col0 + seg.apex.0) as u64;
        let tree = TileTree {
            id,
            x,
            y,
            ground_z,
            height_m: seg.height_m as f64,
            crown_area_m2: seg.area_m2,
            crown_diameter_m: seg.diameter_m,
            crown_radius_m: seg.radius_max_m,
            isolated: seg.isolated,
            confidence: seg.confidence,
            crown: seg.outline(&chm),
            scale,
        };
        found.push(Found { seg, tree });
    }
    timings.segment = t1.elapsed();
    Ok(Some((chm, found)))
}

/// Every selected tree whose apex lies in `area` (dataset CRS), segmented in one piece with
/// the same margin as tiles get. For whole-area analyses (accuracy checks, inventories).
pub fn detect_trees(ds: &Dataset, area: Bounds) -> Result<Vec<TileTree>, TilesError> {
    let (window, scale) = ds.expand_m(area, 2.0 * ds.config.max_crown_radius_m)?;
    Ok(detect(ds, window, scale, &mut StageTimings::default())?
        .map(|(_, found)| {
            found
                .into_iter()
                .map(|f| f.tree)
                .filter(|t| area.contains(t.x, t.y))
                .collect()
        })
        .unwrap_or_default())
}

/// Every selected tree whose apex lies in `area` (as [`detect_trees`]) with the inputs
/// `model` gets for it, cut exactly as tiles cut them: for checking reconstructions of a
/// whole area against their own inputs.
pub fn area_inputs(
    ds: &Dataset,
    area: Bounds,
    model: &dyn Reconstructor,
) -> Result<Vec<(TileTree, TreeInput)>, TilesError> {
    let (window, scale) = ds.expand_m(area, 2.0 * ds.config.max_crown_radius_m)?;
    let Some((chm, found)) = detect(ds, window, scale, &mut StageTimings::default())? else {
        return Ok(Vec::new());
    };
    let ortho = ds.orthophoto.shared()?;
    found
        .into_iter()
        .filter(|f| area.contains(f.tree.x, f.tree.y))
        .map(|f| {
            let input = tree_input(ds, &ortho, &chm, &f.seg, &f.tree, model)?;
            Ok((f.tree, input))
        })
        .collect()
}

/// The trees of one tile with their segmentation, before reconstruction: fills `out`'s
/// bounds, trees and read/segment timings, and returns the height grid with each tree's
/// segment (in the order of `out.trees`). `None` when the tile holds no data.
fn owned_trees(
    ds: &Dataset,
    tile: TileId,
    out: &mut TileOutput,
) -> Result<Option<(Grid, Vec<Segment>)>, TilesError> {
    // Plain spherical math first: a tile far away may lie outside the dataset CRS's domain,
    // where PROJ cannot transform it at all.
    if !tile
        .lonlat_bounds()
        .intersects(&ds.bounds_lonlat.expand(0.01))
    {
        return Ok(None);
    }
    let bounds = crs::transform_bounds(WEB_MERCATOR, &ds.wkt, tile.mercator_bounds())?;
    out.bounds = Some(bounds);
    if !bounds.intersects(&ds.bounds) {
        return Ok(None);
    }
    // Reach past the tile far enough that a crown whose apex is inside is read whole, and
    // its neighbours too, so the segmentation near the edge matches the neighbour tile's.
    let (window, scale) = ds.expand_m(bounds, 2.0 * ds.config.max_crown_radius_m)?;
    let cells = ds.window_cells(&window);
    if cells > ds.config.max_window_cells {
        return Err(TilesError::TileTooLarge {
            tile: tile.to_string(),
            cells,
            limit: ds.config.max_window_cells,
        });
    }
    let Some((chm, found)) = detect(ds, window, scale, &mut out.timings)? else {
        return Ok(None);
    };

    // The tile owns the trees whose apex lies in it (in web mercator).
    let t1 = Instant::now();
    let mut mercator: Vec<(f64, f64)> = found.iter().map(|f| (f.tree.x, f.tree.y)).collect();
    crs::transform_points(&ds.wkt, WEB_MERCATOR, &mut mercator)?;
    let (segs, trees): (Vec<Segment>, Vec<TileTree>) = found
        .into_iter()
        .zip(&mercator)
        .filter(|(_, m)| tile.owns(m.0, m.1))
        .map(|(f, _)| (f.seg, f.tree))
        .unzip();
    out.timings.segment += t1.elapsed();
    out.trees = trees;
    Ok(Some((chm, segs)))
}

/// The trees of one tile (segmentation only, no clouds): what an inventory needs, without
/// the cost of the reconstruction. The same trees, in the same order, as [`compute_tile`].
pub fn tile_trees(ds: &Dataset, tile: TileId) -> Result<TileOutput, TilesError> {
    let mut out = TileOutput {
        tile: Some(tile),
        ..Default::default()
    };
    owned_trees(ds, tile, &mut out)?;
    Ok(out)
}

/// Computes the trees of one tile. A tile outside the dataset gives an empty output.
pub fn compute_tile(
    ds: &Dataset,
    tile: TileId,
    model: &dyn Reconstructor,
) -> Result<TileOutput, TilesError> {
    let mut out = TileOutput {
        tile: Some(tile),
        ..Default::default()
    };
    let Some((chm, segs)) = owned_trees(ds, tile, &mut out)? else {
        return Ok(out);
    };
    let t2 = Instant::now();
    let ortho = ds.orthophoto.shared()?;
    let mut inputs = Vec::with_capacity(segs.len());
    for (seg, tree) in segs.iter().zip(&out.trees) {
        inputs.push(tree_input(ds, &ortho, &chm, seg, tree, model)?);
    }
    // Back in the pool before the network runs: a huge orthophoto's few handles serve
    // the other tiles' crops meanwhile.
    drop(ortho);
    out.timings.prepare = t2.elapsed();

    let t3 = Instant::now();
    let (clouds, post) = model.reconstruct_split(&inputs)?;
    out.clouds = clouds;
    out.timings.infer = t3.elapsed().saturating_sub(post);
    out.timings.densify = post;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(data: &[f32], w: usize, h: usize, r: usize, min: bool) -> Vec<f32> {
        let mut out = vec![f32::NAN; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut best: Option<f32> = None;
                for yy in y.saturating_sub(r)..=(y + r).min(h - 1) {
                    for xx in x.saturating_sub(r)..=(x + r).min(w - 1) {
                        let v = data[yy * w + xx];
                        if !v.is_nan() {
                            best = Some(match best {
                                None => v,
                                Some(b) if min => b.min(v),
                                Some(b) => b.max(v),
                            });
                        }
                    }
                }
                out[y * w + x] = best.unwrap_or(f32::NAN);
            }
        }
        out
    }

    #[test]
    fn running_min_max_match_brute_force() {
        let (w, h) = (23, 17);
        let data: Vec<f32> = (0..w * h)
            .map(|i| {
                if i % 11 == 3 {
                    f32::NAN
                } else {
                    ((i * 7919) % 101) as f32
                }
            })
            .collect();
        for r in [0, 1, 3, 8] {
            let a = morph(&data, w, h, r, f32::min);
            let b = brute(&data, w, h, r, true);
            assert!(
                a.iter()
                    .zip(&b)
                    .all(|(x, y)| x == y || (x.is_nan() && y.is_nan())),
                "min r={r}"
            );
            let a = morph(&data, w, h, r, f32::max);
            let b = brute(&data, w, h, r, false);
            assert!(
                a.iter()
                    .zip(&b)
                    .all(|(x, y)| x == y || (x.is_nan() && y.is_nan())),
                "max r={r}"
            );
        }
    }

    #[test]
    fn opening_removes_trees_and_keeps_a_slope() {
        let (w, h) = (80, 60);
        let mut data = Vec::new();
        for r in 0..h {
            for c in 0..w {
                let ground = 300.0 + 0.1 * c as f32 - 0.05 * r as f32;
                let d = ((c as f32 - 30.0).powi(2) + (r as f32 - 25.0).powi(2)).sqrt();
                data.push(ground + if d < 6.0 { 15.0 - d } else { 0.0 });
            }
        }
        let g = Grid {
            west: 0.0,
            north: 0.0,
            res_x: 1.0,
            res_y: 1.0,
            width: w,
            height: h,
            data,
            col0: 0,
            row0: 0,
            scale: 1.0,
        };
        let ground = estimate_ground(&g, 21);
        // Away from the edges (where windows are cut short; the pipeline reads a margin and
        // keeps only the inside) the opening is the plane, and under the tree within a few
        // tenths of a metre on this 10 % slope (windows whose lowest corner lands in the crown
        // are lifted): the price of a DSM without a DTM.
        for (i, v) in ground.iter().enumerate() {
            let (c, r) = ((i % w) as f32, (i / w) as f32);
            if c < 10.0 || r < 10.0 || c >= (w - 10) as f32 || r >= (h - 10) as f32 {
                continue;
            }
            let truth = 300.0 + 0.1 * c - 0.05 * r;
            assert!((v - truth).abs() < 0.6, "cell {c},{r}: {v} vs {truth}");
        }
    }
}
