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
}

/// Wall-clock time per stage.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageTimings {
    pub read: Duration,
    pub segment: Duration,
    pub prepare: Duration,
    pub infer: Duration,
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
}

/// Reads the CHM (and the ground) over `b`.
fn read_chm(ds: &Dataset, b: Bounds) -> Result<Option<(Grid, Option<Grid>)>, TilesError> {
    match &ds.heights {
        Heights::Canopy { chm } => Ok(chm.read_heights(b)?.map(|mut g| {
            for v in &mut g.data {
                *v = v.max(0.0);
            }
            (g, None)
        })),
        Heights::SurfaceAndTerrain { dsm, dtm } => {
            let Some(mut surface) = dsm.read_heights(b)? else {
                return Ok(None);
            };
            // The DTM is sampled at the DSM's cell centres, whatever its own grid.
            let Some(terrain) =
                dtm.read_heights(surface.bounds().expand(2.0 * dtm.pixel_size().0))?
            else {
                return Ok(None);
            };
            let mut ground = surface.clone();
            for row in 0..surface.height {
                for col in 0..surface.width {
                    let (x, y) = surface.cell_centre(col, row);
                    let g = terrain.sample(x, y);
                    let i = row * surface.width + col;
                    ground.data[i] = g;
                    surface.data[i] = (surface.data[i] - g).max(0.0); // NaN stays NaN
                }
            }
            Ok(Some((surface, Some(ground))))
        }
    }
}

/// The network input of one segmented tree.
fn tree_input(
    ds: &Dataset,
    chm: &Grid,
    seg: &Segment,
    id: u64,
    apex: (f64, f64),
    model: &dyn Reconstructor,
) -> Result<TreeInput, TilesError> {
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
    let e = spec.half_extent_m(seg.radius_max_m as f32);
    let crop = Bounds::new(
        apex.0 - e as f64,
        apex.1 - e as f64,
        apex.0 + e as f64,
        apex.1 + e as f64,
    );
    let ortho = ds.orthophoto.read_rgb(crop, spec.image_px)?;
    Ok(TreeInput {
        id,
        height_m: seg.height_m,
        crown_radius_m: seg.radius_max_m as f32,
        ortho,
        ortho_half_extent_m: e,
        chm: HeightPatch {
            cell_m: chm.res_x as f32,
            width: w,
            height: h,
            origin: [(west - apex.0) as f32, (north - apex.1) as f32],
            heights,
            crown,
        },
    })
}

/// Computes the trees of one tile. A tile outside the dataset gives an empty output.
pub fn compute_tile(
    ds: &Dataset,
    tile: TileId,
    model: &dyn Reconstructor,
) -> Result<TileOutput, TilesError> {
    let t0 = Instant::now();
    let mut out = TileOutput {
        tile: Some(tile),
        ..Default::default()
    };
    let bounds = crs::transform_bounds(WEB_MERCATOR, &ds.wkt, tile.mercator_bounds())?;
    out.bounds = Some(bounds);
    if !bounds.intersects(&ds.bounds) {
        return Ok(out);
    }
    // Reach past the tile far enough that a crown whose apex is inside is read whole, and
    // its neighbours too, so the segmentation near the edge matches the neighbour tile's.
    let window = bounds.expand(2.0 * ds.config.max_crown_radius_m);
    let Some((chm, ground)) = read_chm(ds, window)? else {
        return Ok(out);
    };
    out.timings.read = t0.elapsed();

    let t1 = Instant::now();
    let segments = segment::segment(&chm, &ds.config.segmentation, ds.config.max_crown_radius_m);
    let segments: Vec<Segment> = segments
        .into_iter()
        .filter(|s| ds.config.trees == TreeSelection::All || s.isolated)
        .collect();
    let mut apexes: Vec<(f64, f64)> = segments
        .iter()
        .map(|s| chm.cell_centre(s.apex.0, s.apex.1))
        .collect();
    let mut mercator = apexes.clone();
    crs::transform_points(&ds.wkt, WEB_MERCATOR, &mut mercator)?;
    let raster_width = ds.heights.primary().width as u64;
    let mut owned = Vec::new();
    for ((seg, apex), m) in segments.iter().zip(apexes.drain(..)).zip(&mercator) {
        if tile.owns(m.0, m.1) && ds.bounds.contains(apex.0, apex.1) {
            let id =
                1 + (chm.row0 + seg.apex.1) as u64 * raster_width + (chm.col0 + seg.apex.0) as u64;
            owned.push((seg, apex, id));
        }
    }
    out.timings.segment = t1.elapsed();

    let t2 = Instant::now();
    let mut inputs = Vec::with_capacity(owned.len());
    for (seg, apex, id) in &owned {
        inputs.push(tree_input(ds, &chm, seg, *id, *apex, model)?);
        let ground_z = ground
            .as_ref()
            .map(|g| g.at(seg.apex.0, seg.apex.1) as f64)
            .filter(|v| v.is_finite())
            .unwrap_or(0.0);
        out.trees.push(TileTree {
            id: *id,
            x: apex.0,
            y: apex.1,
            ground_z,
            height_m: seg.height_m as f64,
            crown_area_m2: seg.area_m2,
            crown_diameter_m: seg.diameter_m,
            crown_radius_m: seg.radius_max_m,
            isolated: seg.isolated,
            confidence: seg.confidence,
        });
    }
    out.timings.prepare = t2.elapsed();

    let t3 = Instant::now();
    out.clouds = model.reconstruct(&inputs)?;
    out.timings.infer = t3.elapsed();
    Ok(out)
}
