//! Raster sources read through GDAL: validated at open, read in windows.
//!
//! A [`RasterSource`] holds what was learnt when the file was opened; reads take an open
//! GDAL handle from a pool (`pool`), one thread at a time on each handle.

use std::path::{Path, PathBuf};

use gdal::Dataset as GdalDataset;
use gdal::errors::GdalError;
use gdal::raster::{GdalDataType, ResampleAlg};
use image::RgbImage;

use crate::{Bounds, TilesError};

/// Sets `VRT_SHARED_SOURCE=NO` once, before any raster is opened: a VRT shares its
/// sources' handles with the other VRT handles its thread opened, and pooled handles move
/// between threads, so each must own its sources.
fn vrt_sources_unshared() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if let Err(e) = gdal::config::set_config_option("VRT_SHARED_SOURCE", "NO") {
            tracing::warn!(error = %e, "VRT_SHARED_SOURCE not set");
        }
    });
}

pub use crate::pool::Pooled;

/// What kind of raster a role needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RasterKind {
    /// One band of heights (any numeric type, read as Float32).
    Heights,
    /// Three or four bands of 8-bit RGB(A).
    Rgb,
}

/// An opened, validated raster.
#[derive(Debug, Clone)]
pub struct RasterSource {
    /// What the raster is for (`orthophoto`, `DSM`, …): errors name it.
    pub role: &'static str,
    pub path: PathBuf,
    pub width: usize,
    pub height: usize,
    /// The GDAL geotransform (north-up: elements 2 and 4 are zero).
    pub geo: [f64; 6],
    /// The CRS as WKT.
    pub wkt: String,
    pub nodata: Option<f64>,
    pub kind: RasterKind,
    /// `true` when its CRS is not the dataset's: reads go through PROJ. Set by the dataset.
    pub foreign_crs: bool,
    /// How many handles on the file its reads may hold at once (`pool::handle_cap`).
    handle_cap: usize,
}

/// Cells a height raster may have for its data check to read all of it when a sample finds
/// nothing (256 M Float32 cells: 1 GB, read in strips of 1 M cells).
pub const DATA_CHECK_CELLS: usize = 256 << 20;
/// Cells read at most, in whole rows spread over it, from a bigger one.
pub const DATA_SAMPLE_CELLS: usize = 16 << 20;

/// A north-up window of heights. Nodata cells are NaN.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    /// Easting of the west edge and northing of the north edge.
    pub west: f64,
    pub north: f64,
    /// Cell width and height (both positive), CRS units.
    pub res_x: f64,
    pub res_y: f64,
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
    /// Position of cell (0, 0) in the source raster, for ids that are stable across windows.
    pub col0: usize,
    pub row0: usize,
    /// CRS units per ground metre over the window (PROJ's scale factor at its centre over
    /// the CRS's unit; [`crate::Dataset::map_per_metre`]): 1.51 in web mercator at 48.6° N,
    /// about 1 in a national grid in metres. Sizes in metres are cells × [`Grid::cell_m`].
    pub scale: f64,
}

impl Grid {
    /// A cell's width and height in ground metres.
    pub fn cell_m(&self) -> (f64, f64) {
        (self.res_x / self.scale, self.res_y / self.scale)
    }

    pub fn at(&self, col: usize, row: usize) -> f32 {
        self.data[row * self.width + col]
    }

    pub fn cell_centre(&self, col: usize, row: usize) -> (f64, f64) {
        (
            self.west + (col as f64 + 0.5) * self.res_x,
            self.north - (row as f64 + 0.5) * self.res_y,
        )
    }

    /// The smallest and largest finite value of the cells [`Grid::crop`] would keep
    /// (without copying them); `None` when there are none.
    pub fn min_max_in(&self, b: Bounds) -> Option<(f32, f32)> {
        let c0 = ((b.min_x - self.west) / self.res_x).floor().max(0.0) as usize;
        let c1 = (((b.max_x - self.west) / self.res_x).ceil().max(0.0) as usize).min(self.width);
        let r0 = ((self.north - b.max_y) / self.res_y).floor().max(0.0) as usize;
        let r1 = (((self.north - b.min_y) / self.res_y).ceil().max(0.0) as usize).min(self.height);
        let mut mm: Option<(f32, f32)> = None;
        for r in r0..r1.max(r0) {
            for &v in &self.data[r * self.width + c0.min(c1)..r * self.width + c1] {
                if v.is_finite() {
                    mm = Some(mm.map_or((v, v), |(lo, hi)| (lo.min(v), hi.max(v))));
                }
            }
        }
        mm
    }

    /// The cells of this grid inside `b` (whole cells), as a grid of its own.
    pub fn crop(&self, b: Bounds) -> Option<Grid> {
        let c0 = ((b.min_x - self.west) / self.res_x).floor().max(0.0) as usize;
        let c1 = (((b.max_x - self.west) / self.res_x).ceil().max(0.0) as usize).min(self.width);
        let r0 = ((self.north - b.max_y) / self.res_y).floor().max(0.0) as usize;
        let r1 = (((self.north - b.min_y) / self.res_y).ceil().max(0.0) as usize).min(self.height);
        if c1 <= c0 || r1 <= r0 {
            return None;
        }
        let mut data = Vec::with_capacity((c1 - c0) * (r1 - r0));
        for r in r0..r1 {
            data.extend_from_slice(&self.data[r * self.width + c0..r * self.width + c1]);
        }
        Some(Grid {
            west: self.west + c0 as f64 * self.res_x,
            north: self.north - r0 as f64 * self.res_y,
            width: c1 - c0,
            height: r1 - r0,
            data,
            col0: self.col0 + c0,
            row0: self.row0 + r0,
            ..*self
        })
    }

    pub fn bounds(&self) -> Bounds {
        Bounds::new(
            self.west,
            self.north - self.height as f64 * self.res_y,
            self.west + self.width as f64 * self.res_x,
            self.north,
        )
    }

    /// Bilinear value at (x, y) between cell centres, clamped at the edges; NaN where a
    /// contributing cell is nodata.
    pub fn sample(&self, x: f64, y: f64) -> f32 {
        let fc = ((x - self.west) / self.res_x - 0.5).clamp(0.0, (self.width - 1) as f64);
        let fr = ((self.north - y) / self.res_y - 0.5).clamp(0.0, (self.height - 1) as f64);
        let (c0, r0) = (fc.floor() as usize, fr.floor() as usize);
        let (c1, r1) = ((c0 + 1).min(self.width - 1), (r0 + 1).min(self.height - 1));
        let (tx, ty) = ((fc - c0 as f64) as f32, (fr - r0 as f64) as f32);
        let top = self.at(c0, r0) * (1.0 - tx) + self.at(c1, r0) * tx;
        let bottom = self.at(c0, r1) * (1.0 - tx) + self.at(c1, r1) * tx;
        top * (1.0 - ty) + bottom * ty
    }
}

fn is_virtual(path: &Path) -> bool {
    path.to_string_lossy().starts_with("/vsi")
}

/// A GDAL error on the raster `path` (in `role`), while doing `what`, as a
/// [`TilesError::Gdal`] that keeps GDAL's error as its source.
pub(crate) fn gdal_error(
    role: &'static str,
    path: &Path,
    what: String,
) -> impl FnOnce(GdalError) -> TilesError + use<> {
    let path = path.to_owned();
    move |source| TilesError::Gdal {
        role,
        path,
        what,
        source: Box::new(source),
    }
}

impl RasterSource {
    /// Opens and validates a raster: it must exist, be a raster GDAL reads, carry a projected
    /// CRS in metres, be north-up, and have the bands `kind` needs.
    pub fn open(role: &'static str, path: &Path, kind: RasterKind) -> Result<Self, TilesError> {
        let bad = |problem: String| TilesError::Raster {
            role,
            path: path.to_owned(),
            problem,
        };
        if !is_virtual(path) && !path.exists() {
            return Err(bad("file not found".into()));
        }
        if !is_virtual(path) && path.is_dir() {
            return Err(bad("is a folder, not a raster file".into()));
        }
        vrt_sources_unshared();
        let ds = GdalDataset::open(path).map_err(gdal_error(
            role,
            path,
            "not a raster GDAL can read".into(),
        ))?;
        let bands = ds.raster_count();
        if bands == 0 {
            return Err(bad("has no raster bands (a vector file?)".into()));
        }
        let wkt = ds.projection();
        if wkt.trim().is_empty() {
            return Err(bad(
                "has no CRS; assign one, e.g. gdal_edit.py -a_srs EPSG:…".into(),
            ));
        }
        let srs = ds
            .spatial_ref()
            .map_err(gdal_error(role, path, "unreadable CRS".into()))?;
        if !srs.is_projected() {
            return Err(bad("CRS is not projected; treeon needs a projected CRS in metres (reproject with gdalwarp -t_srs)".into()));
        }
        let unit = srs.linear_units();
        if (unit - 1.0).abs() > 1e-9 {
            return Err(bad(format!("CRS unit is {unit} m, not metres")));
        }
        let geo =
            ds.geo_transform()
                .map_err(gdal_error(role, path, "has no geotransform".into()))?;
        if geo[2] != 0.0 || geo[4] != 0.0 || geo[1] <= 0.0 || geo[5] >= 0.0 {
            return Err(bad(
                "is not a north-up raster (rotated or flipped geotransform); warp it first".into(),
            ));
        }
        if kind == RasterKind::Heights && ((geo[1] + geo[5]).abs() > 1e-6 * geo[1]) {
            return Err(bad(format!(
                "cells are {} × {} m; height rasters need square cells (gdalwarp -tr)",
                geo[1], -geo[5]
            )));
        }
        let band = ds
            .rasterband(1)
            .map_err(gdal_error(role, path, "band 1".into()))?;
        let band_type = band.band_type();
        match kind {
            RasterKind::Heights => {
                if bands != 1 {
                    return Err(bad(format!(
                        "has {bands} bands; a height raster must have exactly 1"
                    )));
                }
                if !matches!(
                    band_type,
                    GdalDataType::Float32
                        | GdalDataType::Float64
                        | GdalDataType::Int16
                        | GdalDataType::UInt16
                        | GdalDataType::Int32
                        | GdalDataType::UInt32
                ) {
                    return Err(bad(format!(
                        "band type {band_type:?} cannot hold heights; use Float32"
                    )));
                }
            }
            RasterKind::Rgb => {
                if !(3..=4).contains(&bands) {
                    return Err(bad(format!(
                        "has {bands} bands; an orthophoto must be RGB (3 bands, or 4 with alpha)"
                    )));
                }
                if band_type != GdalDataType::UInt8 {
                    return Err(bad(format!(
                        "band type {band_type:?}; an orthophoto must be 8-bit (Byte)"
                    )));
                }
            }
        }
        let nodata = band.no_data_value();
        let (width, height) = ds.raster_size();
        let cap = crate::pool::handle_cap(&ds);
        if crate::pool::index_is_large(cap) {
            tracing::info!(
                raster = %path.display(),
                handles = cap,
                "this raster's block index is large: its reads share at most this many handles"
            );
        }
        // The handle serves the first reads (no second parse of a large VRT).
        crate::pool::add(path, ds, cap);
        Ok(Self {
            role,
            path: path.to_owned(),
            width,
            height,
            geo,
            wkt,
            nodata,
            kind,
            foreign_crs: false,
            handle_cap: cap,
        })
    }

    /// Checks that the raster holds valid cells, in bounded time and memory whatever its
    /// size: a 64 × 64 sampled read (from overviews where there are some); if that finds
    /// none, every cell of a raster of at most [`DATA_CHECK_CELLS`] (an all-nodata one is
    /// refused), or whole rows spread over a bigger one, [`DATA_SAMPLE_CELLS`] at most.
    /// Finding none there is no proof (its data may be one small patch of a huge mosaic),
    /// so that is a warning, not a refusal. (GDAL's block-level data coverage would say
    /// for sparse files, but only through `unsafe` FFI, which this workspace forbids.)
    pub fn check_has_data(&self) -> Result<(), TilesError> {
        let mut ds = self.handle()?;
        let valid = |v: &f32| {
            v.is_finite()
                && self
                    .nodata
                    .is_none_or(|nd| *v != nd.clamp(f32::MIN as f64, f32::MAX as f64) as f32)
        };
        let block_w = ds
            .rasterband(1)
            .map_err(self.gdal("band 1".into()))?
            .block_size()
            .0
            .max(1);
        // A window read at `size` cells; with `drop`, the blocks it decoded are dropped from
        // GDAL's cache after it (GDALFlushCache): a huge raster's check decodes gigabytes of
        // blocks, and otherwise filled the cache the tiles share (startup held 0.6–1.1 GB).
        let read =
            |ds: &mut GdalDataset, at: (usize, usize), window: (usize, usize), size, drop| {
                let band = ds.rasterband(1).map_err(self.gdal("band 1".into()))?;
                let buf = band
                    .read_as::<f32>((at.0 as isize, at.1 as isize), window, size, None)
                    .map_err(self.gdal("read failed".into()))?;
                if drop {
                    ds.flush_cache()
                        .map_err(self.gdal("cache flush failed".into()))?;
                }
                Ok::<bool, TilesError>(buf.data().iter().any(valid))
            };
        let cells = self.width.saturating_mul(self.height);
        let huge = cells > DATA_CHECK_CELLS;
        // 64 × 64 samples touch at most 4096 blocks (a bigger sample of a huge raster reads
        // a block per sample: seconds of decoding for nothing); a huge raster's one sample
        // row at a time (the same ratio, so the same overview).
        let (w, h) = (self.width.min(64), self.height.min(64));
        let parts = if huge { h } else { 1 };
        for i in 0..parts {
            let (r0, r1) = (i * self.height / parts, (i + 1) * self.height / parts);
            if read(
                &mut ds,
                (0, r0),
                (self.width, r1 - r0),
                (w, h / parts),
                huge,
            )? {
                return Ok(());
            }
        }
        let started = std::time::Instant::now();
        tracing::info!(
            raster = %self.path.display(),
            width = self.width,
            height = self.height,
            "no valid cell in a sampled read: looking closer (bounded)"
        );
        if !huge {
            // Strips of 1 M cells; the blocks stay cached for the next strip, within the
            // cache's bound.
            let strip = ((1 << 20) / self.width.max(1)).max(1);
            let mut row = 0;
            while row < self.height {
                let n = strip.min(self.height - row);
                if read(&mut ds, (0, row), (self.width, n), (self.width, n), false)? {
                    return Ok(());
                }
                row += n;
            }
            return Err(self.err("holds only nodata (no valid cell)"));
        }
        let rows = (DATA_SAMPLE_CELLS / self.width.max(1)).clamp(1, self.height);
        let step = self.height as f64 / rows as f64;
        let piece = block_w.saturating_mul(64);
        for i in 0..rows {
            let r = (((i as f64 + 0.5) * step) as usize).min(self.height - 1);
            // A row of a huge raster crosses thousands of blocks: 64 of them at a time.
            for c in (0..self.width).step_by(piece) {
                let n = piece.min(self.width - c);
                if read(&mut ds, (c, r), (n, 1), (n, 1), true)? {
                    return Ok(());
                }
            }
        }
        tracing::warn!(
            raster = %self.path.display(),
            sampled_rows = rows,
            elapsed_s = started.elapsed().as_secs_f64(),
            "no valid cell found in a sample of this large raster: serving it, but it may hold only nodata (tiles without data are empty; overviews, gdaladdo, make the check thorough)"
        );
        Ok(())
    }

    /// The colours at `points` (in this raster's CRS), bilinear from one window read at
    /// native resolution: how crops are cut from an orthophoto in another CRS than the
    /// dataset's (the points are the crop's pixel centres transformed by PROJ). Points
    /// outside the raster are black.
    pub fn sample_rgb_with(
        &self,
        ds: &GdalDataset,
        points: &[(f64, f64)],
    ) -> Result<Vec<[u8; 3]>, TilesError> {
        let mut out = vec![[0u8; 3]; points.len()];
        let (mut lo_x, mut lo_y, mut hi_x, mut hi_y) = (
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        );
        for (x, y) in points {
            (lo_x, lo_y, hi_x, hi_y) = (lo_x.min(*x), lo_y.min(*y), hi_x.max(*x), hi_y.max(*y));
        }
        let (px, py) = self.pixel_size();
        let b = Bounds::new(lo_x, lo_y, hi_x, hi_y).expand(2.0 * px.max(py));
        let Some((c0, r0, w, h)) = self.window(b) else {
            return Ok(out);
        };
        let mut bands = Vec::with_capacity(3);
        for band_no in 1..=3 {
            let band = ds
                .rasterband(band_no)
                .map_err(self.gdal(format!("band {band_no}")))?;
            let buf = band
                .read_as::<u8>((c0 as isize, r0 as isize), (w, h), (w, h), None)
                .map_err(self.gdal("read failed".into()))?;
            bands.push(buf.into_shape_and_vec().1);
        }
        for (o, (x, y)) in out.iter_mut().zip(points) {
            // Fractional position in the window, between pixel centres.
            let fc = (x - self.geo[0]) / px - c0 as f64 - 0.5;
            let fr = (self.geo[3] - y) / py - r0 as f64 - 0.5;
            if fc < -0.5 || fr < -0.5 || fc > w as f64 - 0.5 || fr > h as f64 - 0.5 {
                continue;
            }
            let (fc, fr) = (fc.clamp(0.0, (w - 1) as f64), fr.clamp(0.0, (h - 1) as f64));
            let (i0, j0) = (fc as usize, fr as usize);
            let (i1, j1) = ((i0 + 1).min(w - 1), (j0 + 1).min(h - 1));
            let (tx, ty) = (fc - i0 as f64, fr - j0 as f64);
            for (ch, band) in bands.iter().enumerate() {
                let v = |i: usize, j: usize| band[j * w + i] as f64;
                let top = v(i0, j0) * (1.0 - tx) + v(i1, j0) * tx;
                let bottom = v(i0, j1) * (1.0 - tx) + v(i1, j1) * tx;
                o[ch] = (top * (1.0 - ty) + bottom * ty + 0.5) as u8;
            }
        }
        Ok(out)
    }

    /// The raster's extent in its CRS.
    pub fn bounds(&self) -> Bounds {
        let g = self.geo;
        Bounds::new(
            g[0],
            g[3] + self.height as f64 * g[5],
            g[0] + self.width as f64 * g[1],
            g[3],
        )
    }

    /// Whether an orthophoto colour read at (x, y) (this raster's CRS) is data: inside the
    /// raster, and not its nodata value in every band.
    pub fn has_data_at(&self, x: f64, y: f64, colour: [u8; 3]) -> bool {
        let b = self.bounds();
        let inside = x >= b.min_x && x < b.max_x && y > b.min_y && y <= b.max_y;
        inside
            && !self
                .nodata
                .is_some_and(|v| colour.iter().all(|&c| f64::from(c) == v))
    }

    /// Cell size (x, y), positive.
    pub fn pixel_size(&self) -> (f64, f64) {
        (self.geo[1], -self.geo[5])
    }

    /// A GDAL error on this raster, while doing `what`.
    fn gdal(&self, what: String) -> impl FnOnce(GdalError) -> TilesError + use<> {
        gdal_error(self.role, &self.path, what)
    }

    fn err(&self, problem: impl ToString) -> TilesError {
        TilesError::Raster {
            role: self.role,
            path: self.path.clone(),
            problem: problem.to_string(),
        }
    }

    /// A fresh GDAL handle on the file (what readiness checks open: the file is still there).
    pub fn handle(&self) -> Result<GdalDataset, TilesError> {
        GdalDataset::open(&self.path).map_err(self.gdal("cannot be opened any more".into()))
    }

    /// Where a readiness probe reads with a fresh handle: `centre` (a small window at the
    /// dataset's middle, which also proves a mosaic's sources there), or the raster's own
    /// middle cell when it is in another CRS; but the first cell of a TIFF whose block index
    /// is huge, as a read far into it costs a fresh handle hundreds of MB of index.
    pub fn probe_window(&self, centre: Bounds) -> Bounds {
        let (px, py) = self.pixel_size();
        let cell = |col: usize, row: usize| {
            let (x, y) = (self.geo[0] + col as f64 * px, self.geo[3] - row as f64 * py);
            Bounds::new(x, y - py, x + px, y)
        };
        if crate::pool::index_is_large(self.handle_cap) {
            cell(0, 0)
        } else if self.foreign_crs {
            cell(self.width / 2, self.height / 2)
        } else {
            centre
        }
    }

    /// How many handles on the file its reads may hold at once (`pool::handle_cap`).
    pub(crate) fn handle_cap(&self) -> usize {
        self.handle_cap
    }

    /// An open handle on the file from the process's pool (opened when none is free),
    /// back in the pool when dropped: the reads of tiles and subtrees. Opening is most of a
    /// small read's time for a VRT mosaic (its XML names every source: about 40 ms for
    /// 4 096 of them); a handle serves one thread at a time. A huge TIFF's reads wait for one
    /// of its few handles (`pool::handle_cap`); a thread holds one handle per file at most.
    pub fn shared(&self) -> Result<Pooled, TilesError> {
        // (VRT_SHARED_SOURCE is set: every RasterSource went through `open`.)
        crate::pool::take(&self.path, || self.handle())
    }

    /// Band 1's minimum and maximum where GDAL holds them already (statistics in the file
    /// or its `.aux.xml`; nothing is computed); `None` otherwise or on any error.
    pub fn cached_min_max(&self) -> Option<(f64, f64)> {
        let ds = self.shared().ok()?;
        let band = ds.rasterband(1).ok()?;
        // Exact statistics only: an approximate maximum could sit under a child's heights.
        let s = band.get_statistics(false, false).ok()??;
        (s.min.is_finite() && s.max.is_finite() && s.min <= s.max).then_some((s.min, s.max))
    }

    /// Whole-cell window (col, row, width, height) covering `b`, clipped to the raster.
    fn window(&self, b: Bounds) -> Option<(usize, usize, usize, usize)> {
        let (px, py) = self.pixel_size();
        let c0 = ((b.min_x - self.geo[0]) / px).floor().max(0.0);
        let c1 = ((b.max_x - self.geo[0]) / px).ceil().min(self.width as f64);
        let r0 = ((self.geo[3] - b.max_y) / py).floor().max(0.0);
        let r1 = ((self.geo[3] - b.min_y) / py)
            .ceil()
            .min(self.height as f64);
        (c1 > c0 && r1 > r0).then_some({
            (
                c0 as usize,
                r0 as usize,
                (c1 - c0) as usize,
                (r1 - r0) as usize,
            )
        })
    }

    /// Reads the heights covering `b` (whole cells, clipped to the raster); `None` when `b`
    /// misses the raster. Through this thread's open handle ([`RasterSource::shared`]).
    pub fn read_heights(&self, b: Bounds) -> Result<Option<Grid>, TilesError> {
        self.read_heights_with(&*self.shared()?, b)
    }

    /// [`RasterSource::read_heights`] through a given handle.
    pub fn read_heights_with(
        &self,
        ds: &GdalDataset,
        b: Bounds,
    ) -> Result<Option<Grid>, TilesError> {
        let Some((c0, r0, w, h)) = self.window(b) else {
            return Ok(None);
        };
        let band = ds.rasterband(1).map_err(self.gdal("band 1".into()))?;
        let buf = band
            .read_as::<f32>((c0 as isize, r0 as isize), (w, h), (w, h), None)
            .map_err(self.gdal(format!("read of window {c0},{r0} {w}x{h} failed")))?;
        let (_, mut data) = buf.into_shape_and_vec();
        // GDAL clamps values outside Float32's range when it converts (a Float64 nodata
        // of -1.7e308 arrives as -f32::MAX), so compare against the clamped value.
        let nd = self
            .nodata
            .map(|nd| nd.clamp(f32::MIN as f64, f32::MAX as f64) as f32);
        for v in &mut data {
            if Some(*v) == nd || !v.is_finite() {
                *v = f32::NAN;
            }
        }
        let (px, py) = self.pixel_size();
        Ok(Some(Grid {
            west: self.geo[0] + c0 as f64 * px,
            north: self.geo[3] - r0 as f64 * py,
            res_x: px,
            res_y: py,
            width: w,
            height: h,
            data,
            col0: c0,
            row0: r0,
            // Set by the caller, which knows the dataset's CRS (the raster's may differ).
            scale: 1.0,
        }))
    }

    /// Reads the RGB image of `b` resampled (bilinear) to `size × size` pixels. Parts of `b`
    /// outside the raster are black.
    pub fn read_rgb(&self, b: Bounds, size: u32) -> Result<RgbImage, TilesError> {
        self.read_rgb_with(&*self.shared()?, b, size)
    }

    /// [`RasterSource::read_rgb`] through a handle from [`RasterSource::handle`].
    pub fn read_rgb_with(
        &self,
        ds: &GdalDataset,
        b: Bounds,
        size: u32,
    ) -> Result<RgbImage, TilesError> {
        let mut img = RgbImage::new(size, size);
        let (px, py) = self.pixel_size();
        // Fractional pixel coordinates of the requested square, then the part inside.
        let (fc0, fc1) = ((b.min_x - self.geo[0]) / px, (b.max_x - self.geo[0]) / px);
        let (fr0, fr1) = ((self.geo[3] - b.max_y) / py, (self.geo[3] - b.min_y) / py);
        let (c0, c1) = (fc0.max(0.0).floor(), fc1.min(self.width as f64).ceil());
        let (r0, r1) = (fr0.max(0.0).floor(), fr1.min(self.height as f64).ceil());
        if c1 <= c0 || r1 <= r0 {
            return Ok(img);
        }
        let sx = size as f64 / (fc1 - fc0);
        let sy = size as f64 / (fr1 - fr0);
        let ox0 = ((c0 - fc0) * sx).round().clamp(0.0, size as f64) as u32;
        let ox1 = ((c1 - fc0) * sx).round().clamp(0.0, size as f64) as u32;
        let oy0 = ((r0 - fr0) * sy).round().clamp(0.0, size as f64) as u32;
        let oy1 = ((r1 - fr0) * sy).round().clamp(0.0, size as f64) as u32;
        let (ow, oh) = ((ox1 - ox0) as usize, (oy1 - oy0) as usize);
        if ow == 0 || oh == 0 {
            return Ok(img);
        }
        let window = (c0 as isize, r0 as isize);
        let window_size = ((c1 - c0) as usize, (r1 - r0) as usize);
        for band_no in 0..3 {
            let band = ds
                .rasterband(band_no + 1)
                .map_err(self.gdal(format!("band {}", band_no + 1)))?;
            let buf = band
                .read_as::<u8>(window, window_size, (ow, oh), Some(ResampleAlg::Bilinear))
                .map_err(self.gdal("read failed".into()))?;
            for (i, v) in buf.data().iter().enumerate() {
                let (x, y) = (ox0 + (i % ow) as u32, oy0 + (i / ow) as u32);
                img.get_pixel_mut(x, y).0[band_no] = *v;
            }
        }
        Ok(img)
    }
}

/// Gives each `missing` pixel of `img` the colour of the nearest pixel with data (4-connected
/// steps, ties to the first reached), so that a crop reaching past the orthophoto's edge or
/// into its nodata shows the ground beside it instead of black; unchanged when no pixel
/// has data.
pub fn fill_from_nearest(img: &mut RgbImage, missing: &[bool]) {
    let (w, h) = (img.width() as usize, img.height() as usize);
    debug_assert_eq!(missing.len(), w * h);
    let mut done: Vec<bool> = missing.iter().map(|m| !m).collect();
    let mut queue: std::collections::VecDeque<usize> = (0..w * h).filter(|&i| done[i]).collect();
    if queue.is_empty() {
        return;
    }
    while let Some(i) = queue.pop_front() {
        let (x, y) = (i % w, i / w);
        let colour = *img.get_pixel(x as u32, y as u32);
        let mut visit = |j: usize| {
            if !done[j] {
                done[j] = true;
                img.put_pixel((j % w) as u32, (j / w) as u32, colour);
                queue.push_back(j);
            }
        };
        if x > 0 {
            visit(i - 1);
        }
        if x + 1 < w {
            visit(i + 1);
        }
        if y > 0 {
            visit(i - w);
        }
        if y + 1 < h {
            visit(i + w);
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use gdal::DriverManager;
    use gdal::raster::Buffer;

    #[allow(clippy::too_many_arguments)]
    /// Writes a GeoTIFF with `bands` bands of type `T` in EPSG:31287 (or without a CRS).
    pub fn write_tif<T: gdal::raster::GdalType + Copy>(
        path: &Path,
        w: usize,
        h: usize,
        bands: usize,
        data: &[T],
        geo: [f64; 6],
        epsg: Option<u32>,
        nodata: Option<f64>,
    ) {
        let driver = DriverManager::get_driver_by_name("GTiff").unwrap();
        let mut ds = driver
            .create_with_band_type::<T, _>(path, w, h, bands)
            .unwrap();
        ds.set_geo_transform(&geo).unwrap();
        if let Some(code) = epsg {
            let srs = gdal::spatial_ref::SpatialRef::from_epsg(code).unwrap();
            ds.set_projection(&srs.to_wkt().unwrap()).unwrap();
        }
        for b in 1..=bands {
            let mut band = ds.rasterband(b).unwrap();
            band.set_no_data_value(nodata).unwrap();
            let mut buf = Buffer::new((w, h), data.to_vec());
            band.write((0, 0), (w, h), &mut buf).unwrap();
        }
    }

    const GEO: [f64; 6] = [1000.0, 1.0, 0.0, 2000.0, 0.0, -1.0];

    #[test]
    fn min_max_in_is_the_crops_min_max() {
        let g = Grid {
            west: 100.0,
            north: 50.0,
            res_x: 2.0,
            res_y: 2.0,
            width: 6,
            height: 4,
            data: (0..24)
                .map(|i| if i % 5 == 0 { f32::NAN } else { i as f32 })
                .collect(),
            col0: 0,
            row0: 0,
            scale: 1.0,
        };
        for b in [
            Bounds::new(101.0, 43.0, 105.0, 49.0),
            Bounds::new(90.0, 30.0, 130.0, 60.0),
            Bounds::new(110.5, 42.5, 111.0, 43.0),
            Bounds::new(200.0, 0.0, 210.0, 10.0),
        ] {
            let crop = g.crop(b).and_then(|c| crate::tileset::min_max([&c]));
            let direct = g.min_max_in(b).map(|(lo, hi)| (lo as f64, hi as f64));
            assert_eq!(direct, crop, "{b:?}");
        }
    }

    #[test]
    fn windowed_read_with_nodata() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("h.tif");
        let data: Vec<f32> = (0..100)
            .map(|i| if i == 55 { -9999.0 } else { i as f32 })
            .collect();
        write_tif(&p, 10, 10, 1, &data, GEO, Some(31287), Some(-9999.0));
        let r = RasterSource::open("DSM", &p, RasterKind::Heights).unwrap();
        assert_eq!(r.bounds(), Bounds::new(1000.0, 1990.0, 1010.0, 2000.0));
        let g = r
            .read_heights(Bounds::new(1002.5, 1993.5, 1006.5, 1996.0))
            .unwrap()
            .unwrap();
        assert_eq!((g.col0, g.row0, g.width, g.height), (2, 4, 5, 3));
        assert_eq!(g.at(0, 0), 42.0);
        assert!(g.at(3, 1).is_nan()); // cell 55
        assert_eq!(g.cell_centre(0, 0), (1002.5, 1995.5));
        // Outside: nothing.
        assert!(
            r.read_heights(Bounds::new(0.0, 0.0, 10.0, 10.0))
                .unwrap()
                .is_none()
        );
        // Partly outside: clipped.
        let g = r
            .read_heights(Bounds::new(1008.0, 1998.0, 1020.0, 2010.0))
            .unwrap()
            .unwrap();
        assert_eq!((g.col0, g.row0, g.width, g.height), (8, 0, 2, 2));
    }

    #[test]
    fn rgb_crop_partly_outside_is_black_there() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("o.tif");
        write_tif(&p, 10, 10, 3, &[200u8; 100], GEO, Some(31287), None);
        let r = RasterSource::open("orthophoto", &p, RasterKind::Rgb).unwrap();
        // Left half outside the raster.
        let img = r
            .read_rgb(Bounds::new(995.0, 1992.0, 1005.0, 2002.0), 20)
            .unwrap();
        assert_eq!(img.get_pixel(2, 10).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(15, 10).0, [200, 200, 200]);
    }

    #[test]
    fn which_colours_are_data() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("o.tif");
        write_tif(&p, 10, 10, 3, &[200u8; 100], GEO, Some(31287), Some(0.0));
        let r = RasterSource::open("orthophoto", &p, RasterKind::Rgb).unwrap();
        let b = r.bounds();
        let (x, y) = (0.5 * (b.min_x + b.max_x), 0.5 * (b.min_y + b.max_y));
        assert!(r.has_data_at(x, y, [200, 200, 200]));
        // Nodata in every band; a band at nodata alone is a colour.
        assert!(!r.has_data_at(x, y, [0, 0, 0]));
        assert!(r.has_data_at(x, y, [0, 0, 5]));
        // Outside the raster, whatever was read.
        assert!(!r.has_data_at(b.min_x - 0.1, y, [200, 200, 200]));
        assert!(!r.has_data_at(x, b.max_y + 0.1, [200, 200, 200]));
    }

    #[test]
    fn missing_pixels_take_the_nearest_colour_with_data() {
        // A 5 × 3 image: data in the left column (red on top, blue below), the rest missing.
        let mut img = RgbImage::new(5, 3);
        let mut missing = vec![true; 15];
        for (y, c) in [(0, [255, 0, 0]), (1, [255, 0, 0]), (2, [0, 0, 255])] {
            img.put_pixel(0, y, image::Rgb(c));
            missing[y as usize * 5] = false;
        }
        fill_from_nearest(&mut img, &missing);
        for x in 1..5 {
            assert_eq!(img.get_pixel(x, 0).0, [255, 0, 0]);
            assert_eq!(img.get_pixel(x, 2).0, [0, 0, 255]);
        }
        // Nothing with data: left as it was.
        let mut black = RgbImage::new(3, 3);
        fill_from_nearest(&mut black, &[true; 9]);
        assert!(black.pixels().all(|p| p.0 == [0, 0, 0]));
    }

    #[test]
    fn bad_rasters_name_the_file_and_the_problem() {
        let tmp = tempfile::tempdir().unwrap();
        let check = |p: &Path, kind, needle: &str| {
            let e = RasterSource::open("DSM", p, kind).unwrap_err().to_string();
            assert!(e.contains(&p.display().to_string()), "{e}");
            assert!(e.contains(needle), "{e} lacks {needle}");
        };
        check(
            &tmp.path().join("missing.tif"),
            RasterKind::Heights,
            "file not found",
        );
        let txt = tmp.path().join("notes.tif");
        std::fs::write(&txt, "this is not a raster").unwrap();
        check(&txt, RasterKind::Heights, "not a raster");
        let nocrs = tmp.path().join("nocrs.tif");
        write_tif(&nocrs, 4, 4, 1, &[1.0f32; 16], GEO, None, None);
        check(&nocrs, RasterKind::Heights, "no CRS");
        let geographic = tmp.path().join("ll.tif");
        write_tif(
            &geographic,
            4,
            4,
            1,
            &[1.0f32; 16],
            [16.0, 0.001, 0.0, 48.0, 0.0, -0.001],
            Some(4326),
            None,
        );
        check(&geographic, RasterKind::Heights, "not projected");
        let three = tmp.path().join("three.tif");
        write_tif(&three, 4, 4, 3, &[1.0f32; 16], GEO, Some(31287), None);
        check(&three, RasterKind::Heights, "3 bands");
        let gray = tmp.path().join("gray.tif");
        write_tif(&gray, 4, 4, 1, &[1u8; 16], GEO, Some(31287), None);
        check(&gray, RasterKind::Rgb, "1 bands");
        let float_rgb = tmp.path().join("frgb.tif");
        write_tif(&float_rgb, 4, 4, 3, &[1.0f32; 16], GEO, Some(31287), None);
        check(&float_rgb, RasterKind::Rgb, "8-bit");
    }

    #[test]
    fn gdal_errors_stay_the_source_and_the_chain_tells_them() {
        let tmp = tempfile::tempdir().unwrap();
        let txt = tmp.path().join("notes.tif");
        std::fs::write(&txt, "this is not a raster").unwrap();
        let e = RasterSource::open("DSM", &txt, RasterKind::Heights).unwrap_err();
        assert!(matches!(e, TilesError::Gdal { .. }), "{e:?}");
        let source = std::error::Error::source(&e).expect("GDAL's error is the source");
        let chain = crate::error_chain(&e);
        assert_eq!(
            chain,
            format!(
                "DSM raster {}: not a raster GDAL can read: {source}",
                txt.display()
            )
        );
    }
}
