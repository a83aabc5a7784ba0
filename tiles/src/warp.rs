//! The rasters as web-mercator XYZ tiles, reprojected through GDAL's warper: orthophoto
//! image tiles (PNG with alpha, or JPEG) for map clients, and heightmaps of the surface
//! (DSM) and the ground (DTM) for 3D clients' terrain.
//!
//! - Each tile is warped from the source raster in its own CRS (the orthophoto and the DTM
//!   may be in other CRSs than the dataset) into a GDAL MEM raster whose geotransform is the
//!   tile's, in EPSG:3857 (`GDALReprojectImage`, bilinear: GDAL widens the kernel when it
//!   downsamples, so a tile coarser than the source is filtered, not point-sampled).
//! - The source is read at the overview level closest to (not coarser than) the tile's
//!   resolution when the raster has overviews (as `gdalwarp -ovr AUTO`), and a tile whose
//!   read would exceed [`MAX_READ_PIXELS`] source pixels is refused
//!   ([`TilesError::TileTooLarge`]): without overviews, shallow zooms would read a large
//!   orthophoto whole for each tile.
//! - Outside the data: a tile that overlaps neither the source raster nor the dataset's
//!   WGS84 bounds (as `/datasets` reports them) is `None` (the server answers 404), so a
//!   client that keeps to the advertised bounds never meets a 404; elsewhere PNG pixels
//!   without data are transparent (alpha 0, from a mask band GDAL derives from the source's
//!   nodata, alpha or mask), JPEG pixels black, heights NaN.
//! - Heightmaps are `HEIGHTMAP_SIZE` × `HEIGHTMAP_SIZE` samples at points spaced evenly from
//!   the tile's west to east and north to south edge, both edges included (so adjacent
//!   tiles share their edge samples, as terrain meshes need), row-major from the north-west
//!   corner. Heights are the raster values, metres (taken as heights above the WGS84
//!   ellipsoid by the 3D Tiles content, see [`crate::crs::to_ecef`]); for CHM-only datasets
//!   the surface is the CHM and the ground 0.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use gdal::cpl::CslStringList;
use gdal::programs::raster::{BuildVRTOptions, build_vrt};
use gdal::raster::{Buffer, ColorInterpretation};
use gdal::spatial_ref::SpatialRef;
use gdal::{Dataset as GdalDataset, DatasetOptions, DriverManager, Metadata};

use crate::crs::{self, WEB_MERCATOR};
use crate::dataset::Heights;
use crate::raster::{Pooled, RasterSource};
use crate::{Bounds, Dataset, TileId, TilesError};

/// Pixels per edge of an image tile (the XYZ convention).
pub const IMAGE_TILE_PX: usize = 256;
/// Samples per edge of a heightmap tile (Cesium's default heightmap width: 2^6 + 1).
pub const HEIGHTMAP_SIZE: usize = 65;
/// The most source pixels one tile may read (at the overview level chosen): 4096².
pub const MAX_READ_PIXELS: u64 = 1 << 24;
/// JPEG quality of image tiles.
const JPEG_QUALITY: u8 = 85;

/// Encodings of orthophoto tiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    /// RGBA: transparent outside the data.
    Png,
    /// RGB: black outside the data; about a tenth of the PNG's size.
    Jpeg,
}

impl ImageFormat {
    pub const ALL: [ImageFormat; 2] = [Self::Png, Self::Jpeg];

    /// From the URL extension.
    pub fn parse(ext: &str) -> Option<Self> {
        match ext {
            "png" => Some(Self::Png),
            "jpg" | "jpeg" => Some(Self::Jpeg),
            _ => None,
        }
    }

    pub fn extension(self) -> &'static str {
        match self {
            Self::Png => "png",
            Self::Jpeg => "jpg",
        }
    }

    pub fn content_type(self) -> &'static str {
        match self {
            Self::Png => "image/png",
            Self::Jpeg => "image/jpeg",
        }
    }
}

/// Which height surface a heightmap samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Surface {
    /// The top of everything: the DSM (the CHM for CHM-only datasets), the 2.5D view.
    #[default]
    Dsm,
    /// The bare ground: the DTM (0 for CHM-only datasets).
    Dtm,
}

impl Surface {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "dsm" => Some(Self::Dsm),
            "dtm" => Some(Self::Dtm),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Dsm => "dsm",
            Self::Dtm => "dtm",
        }
    }
}

/// Where the samples of a warped tile sit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    /// `n` × `n` pixels covering the tile exactly (images).
    Pixels(usize),
    /// `n` × `n` points from edge to edge, both included (heightmaps).
    EdgePoints(usize),
}

impl Layout {
    fn size(self) -> usize {
        match self {
            Layout::Pixels(n) | Layout::EdgePoints(n) => n,
        }
    }

    /// The GDAL geotransform (EPSG:3857) of the destination raster.
    fn geo_transform(self, b: Bounds) -> [f64; 6] {
        match self {
            Layout::Pixels(n) => {
                let (sx, sy) = (b.width() / n as f64, b.height() / n as f64);
                [b.min_x, sx, 0.0, b.max_y, 0.0, -sy]
            }
            Layout::EdgePoints(n) => {
                let d = (n - 1).max(1) as f64;
                let (sx, sy) = (b.width() / d, b.height() / d);
                // Pixel centres on the points: the raster reaches half a step past each edge.
                [b.min_x - sx / 2.0, sx, 0.0, b.max_y + sy / 2.0, 0.0, -sy]
            }
        }
    }

    /// The area the destination raster covers.
    fn extent(self, b: Bounds) -> Bounds {
        let g = self.geo_transform(b);
        let n = self.size() as f64;
        Bounds::new(g[0], g[3] + n * g[5], g[0] + n * g[1], g[3])
    }
}

fn gdal_err(source: &RasterSource, what: &str, e: gdal::errors::GdalError) -> TilesError {
    crate::raster::gdal_error(source.role, &source.path, what.to_owned())(e)
}

/// The overview to read for a target cell size: the coarsest whose cells are not larger
/// than `target` (index, cell size), or `None` for the full resolution.
fn overview_level(
    source: &RasterSource,
    ds: &GdalDataset,
    target: f64,
) -> Result<Option<(usize, f64)>, TilesError> {
    let (px, py) = source.pixel_size();
    let base = px.max(py);
    if target <= base {
        return Ok(None);
    }
    let band = ds
        .rasterband(1)
        .map_err(|e| gdal_err(source, "band 1", e))?;
    let count = band.overview_count().unwrap_or(0).max(0) as usize;
    let mut level: Option<(usize, f64)> = None;
    for i in 0..count {
        let Ok(ovr) = band.overview(i) else { continue };
        let (w, _) = ovr.size();
        if w == 0 {
            continue;
        }
        // Overview i: the base width over its width, times the base cell size.
        let cell = base * source.width as f64 / w as f64;
        if cell <= target * (1.0 + 1e-9) && level.is_none_or(|(_, c)| cell > c) {
            level = Some((i, cell));
        }
    }
    Ok(level)
}

/// The source opened for a tile, at the overview level closest to the tile's resolution
/// without being coarser ([`overview_level`]), or `None` when the tile misses the raster.
/// Refuses reads of more than `limit` source pixels. Handles come from the pool (the
/// full-resolution raster's are the tree reads'; an overview level's under its own key,
/// with the file's cap): opening a large VRT mosaic, its XML, was most of a raster tile's
/// time.
fn open_for_tile(
    source: &RasterSource,
    tile: TileId,
    layout: Layout,
    limit: u64,
) -> Result<Option<Pooled>, TilesError> {
    let area = crs::transform_bounds(
        WEB_MERCATOR,
        &source.wkt,
        layout.extent(tile.mercator_bounds()),
    )?;
    let Some(inside) = area.intersection(&source.bounds()) else {
        return Ok(None);
    };
    // The tile's cell size in the source CRS (the larger axis: the coarser estimate).
    let target = area.width().max(area.height()) / layout.size() as f64;
    let ds = source.shared()?;
    let level = overview_level(source, &ds, target)?;
    let (px, py) = source.pixel_size();
    let cell = level.map_or(px.max(py), |(_, c)| c);
    let pixels = (inside.width() / cell).ceil() * (inside.height() / cell).ceil();
    if pixels > limit as f64 {
        return Err(TilesError::TileTooLarge {
            tile: tile.to_string(),
            cells: pixels as u64,
            limit,
        });
    }
    let Some((i, _)) = level else {
        return Ok(Some(ds));
    };
    drop(ds);
    let opt = format!("OVERVIEW_LEVEL={i}");
    // A NUL never occurs in a path: the key is the file's own, lossless, and no file's.
    let mut key = source.path.as_os_str().to_owned();
    key.push(format!("\0{opt}"));
    crate::pool::take_capped(Path::new(&key), source.handle_cap(), || {
        let opts = [opt.as_str()];
        GdalDataset::open_ex(
            &source.path,
            DatasetOptions {
                open_options: Some(&opts),
                ..Default::default()
            },
        )
        .map_err(|e| gdal_err(source, &format!("opening overview {i}"), e))
    })
    .map(Some)
}

/// `src` (held by this thread) as RGBA: RGB + an alpha band derived from its mask (nodata,
/// alpha or mask band); a 4-band source already has its alpha. GDALBuildVRT reopens a
/// source by its name (through GDAL's proxy pool, whose datasets threads may share, and
/// without an overview level's open option: it read the full raster's pixels); with the
/// name cleared it takes `src` itself, which must outlive the VRT.
fn rgba_vrt(source: &RasterSource, src: &mut Pooled) -> Result<GdalDataset, TilesError> {
    let name = src.description().unwrap_or_default();
    src.set_description("")
        .map_err(|e| gdal_err(source, "VRT source", e))?;
    let built = if src.raster_count() == 3 {
        BuildVRTOptions::new(["-addalpha"])
            .and_then(|opts| build_vrt(Some(Path::new("")), &[&**src], Some(opts)))
    } else {
        build_vrt(Some(Path::new("")), &[&**src], None)
    };
    src.set_description(&name)
        .map_err(|e| gdal_err(source, "VRT source", e))?;
    built.map_err(|e| gdal_err(source, "alpha VRT", e))
}

/// A MEM raster with the tile's georeferencing.
fn mem_raster<T: gdal::raster::GdalType>(
    source: &RasterSource,
    tile: TileId,
    layout: Layout,
    bands: usize,
) -> Result<GdalDataset, TilesError> {
    let n = layout.size();
    let driver =
        DriverManager::get_driver_by_name("MEM").map_err(|e| gdal_err(source, "MEM driver", e))?;
    let mut ds = driver
        .create_with_band_type::<T, _>("", n, n, bands)
        .map_err(|e| gdal_err(source, "creating the tile raster", e))?;
    ds.set_geo_transform(&layout.geo_transform(tile.mercator_bounds()))
        .map_err(|e| gdal_err(source, "tile geotransform", e))?;
    let wkt = SpatialRef::from_epsg(3857)
        .and_then(|s| s.to_wkt())
        .map_err(|e| gdal_err(source, "EPSG:3857", e))?;
    ds.set_projection(&wkt)
        .map_err(|e| gdal_err(source, "tile CRS", e))?;
    Ok(ds)
}

/// The orthophoto tile `tile`, `IMAGE_TILE_PX` square, encoded as `format`; `None` when the
/// tile overlaps neither the orthophoto nor the dataset's WGS84 bounds.
pub fn ortho_tile(
    ds: &Dataset,
    tile: TileId,
    format: ImageFormat,
) -> Result<Option<Vec<u8>>, TilesError> {
    let source = &ds.orthophoto;
    let layout = Layout::Pixels(IMAGE_TILE_PX);
    let n = IMAGE_TILE_PX;
    let in_bounds = tile.lonlat_bounds().intersects(&ds.bounds_lonlat);
    let empty = || -> Result<Option<Vec<u8>>, TilesError> {
        if !in_bounds {
            return Ok(None);
        }
        let planes = vec![vec![0u8; n * n]; 4];
        encode_image(&planes, format).map(Some)
    };
    let Some(mut src) = open_for_tile(source, tile, layout, MAX_READ_PIXELS)? else {
        return empty();
    };
    // Declared after `src`, so dropped before it.
    let rgba = rgba_vrt(source, &mut src)?;
    let dst = mem_raster::<u8>(source, tile, layout, 4)?;
    for (i, ci) in [
        ColorInterpretation::RedBand,
        ColorInterpretation::GreenBand,
        ColorInterpretation::BlueBand,
        ColorInterpretation::AlphaBand,
    ]
    .into_iter()
    .enumerate()
    {
        let mut band = dst
            .rasterband(i + 1)
            .map_err(|e| gdal_err(source, "tile band", e))?;
        band.set_color_interpretation(ci)
            .map_err(|e| gdal_err(source, "tile band", e))?;
    }
    gdal::raster::reproject(&rgba, &dst).map_err(|e| gdal_err(source, "warp", e))?;
    let mut planes = Vec::with_capacity(4);
    for b in 1..=4 {
        let band = dst
            .rasterband(b)
            .map_err(|e| gdal_err(source, "tile band", e))?;
        let buf = band
            .read_as::<u8>((0, 0), (n, n), (n, n), None)
            .map_err(|e| gdal_err(source, "reading the tile", e))?;
        planes.push(buf.into_shape_and_vec().1);
    }
    if planes[3].iter().all(|&a| a == 0) {
        // Overlapping the raster's box but not its data (a rotated or ragged footprint).
        return empty();
    }
    encode_image(&planes, format).map(Some)
}

/// Encodes RGBA planes of an image tile.
fn encode_image(planes: &[Vec<u8>], format: ImageFormat) -> Result<Vec<u8>, TilesError> {
    let n = IMAGE_TILE_PX;
    match format {
        ImageFormat::Png => encode(planes, n, "PNG", &[("ZLEVEL", "6")]),
        ImageFormat::Jpeg => {
            let q = JPEG_QUALITY.to_string();
            encode(&planes[..3], n, "JPEG", &[("QUALITY", q.as_str())])
        }
    }
}

/// Writes 8-bit planes through a GDAL driver into memory and returns the file's bytes.
fn encode(
    planes: &[Vec<u8>],
    n: usize,
    driver: &str,
    options: &[(&str, &str)],
) -> Result<Vec<u8>, TilesError> {
    static SEQ: AtomicU64 = AtomicU64::new(0);
    let err = |e: gdal::errors::GdalError| TilesError::Encode(format!("{driver} tile: {e}"));
    let mem = DriverManager::get_driver_by_name("MEM").map_err(err)?;
    let ds = mem
        .create_with_band_type::<u8, _>("", n, n, planes.len())
        .map_err(err)?;
    for (i, p) in planes.iter().enumerate() {
        let mut band = ds.rasterband(i + 1).map_err(err)?;
        let mut buf = Buffer::new((n, n), p.clone());
        band.write((0, 0), (n, n), &mut buf).map_err(err)?;
    }
    let mut opts = CslStringList::new();
    for (k, v) in options {
        opts.set_name_value(k, v).map_err(err)?;
    }
    let out = DriverManager::get_driver_by_name(driver).map_err(err)?;
    let path = format!(
        "/vsimem/treeon-tile-{}-{}.{}",
        std::process::id(),
        SEQ.fetch_add(1, Ordering::Relaxed),
        driver.to_ascii_lowercase()
    );
    let copy = ds.create_copy(&out, &path, &opts).map_err(err)?;
    drop(copy); // closes and flushes the file
    gdal::vsi::get_vsi_mem_file_bytes_owned(&path).map_err(err)
}

/// The heightmap of `surface` over `tile`: `HEIGHTMAP_SIZE`² heights (row-major from the
/// north-west corner, NaN where there is no data), or `None` when the tile overlaps neither
/// the raster nor the dataset's WGS84 bounds. A dataset without the surface (a DSM alone: its ground is estimated per tile)
/// answers [`TilesError::Unavailable`] for the DTM.
pub fn height_tile(
    ds: &Dataset,
    tile: TileId,
    surface: Surface,
) -> Result<Option<Vec<f32>>, TilesError> {
    let (source, zero) = match (&ds.heights, surface) {
        (Heights::SurfaceAndTerrain { dsm, .. }, Surface::Dsm)
        | (Heights::Surface { dsm }, Surface::Dsm) => (dsm, false),
        (Heights::SurfaceAndTerrain { dtm, .. }, Surface::Dtm) => (dtm, false),
        (Heights::Canopy { chm }, Surface::Dsm) => (chm, false),
        // Heights above ground: the ground is 0 wherever the CHM has data.
        (Heights::Canopy { chm }, Surface::Dtm) => (chm, true),
        (Heights::Surface { .. }, Surface::Dtm) => {
            return Err(TilesError::Unavailable {
                dataset: ds.name().to_owned(),
                what: "DTM (it has a DSM alone; its ground is estimated per tile)".into(),
            });
        }
    };
    let layout = Layout::EdgePoints(HEIGHTMAP_SIZE);
    let n = HEIGHTMAP_SIZE;
    let in_bounds = tile.lonlat_bounds().intersects(&ds.bounds_lonlat);
    let empty = || in_bounds.then(|| vec![f32::NAN; n * n]);
    let Some(src) = open_for_tile(source, tile, layout, MAX_READ_PIXELS)? else {
        return Ok(empty());
    };
    let dst = mem_raster::<f32>(source, tile, layout, 1)?;
    {
        let mut band = dst
            .rasterband(1)
            .map_err(|e| gdal_err(source, "tile band", e))?;
        // The warper writes only where it has source data: the rest stays NaN.
        band.set_no_data_value(Some(f64::NAN))
            .map_err(|e| gdal_err(source, "tile nodata", e))?;
        band.fill(f64::NAN, None)
            .map_err(|e| gdal_err(source, "tile fill", e))?;
    }
    gdal::raster::reproject(&src, &dst).map_err(|e| gdal_err(source, "warp", e))?;
    let band = dst
        .rasterband(1)
        .map_err(|e| gdal_err(source, "tile band", e))?;
    let mut heights = band
        .read_as::<f32>((0, 0), (n, n), (n, n), None)
        .map_err(|e| gdal_err(source, "reading the tile", e))?
        .into_shape_and_vec()
        .1;
    let nd = source
        .nodata
        .map(|v| v.clamp(f32::MIN as f64, f32::MAX as f64) as f32);
    for h in &mut heights {
        if !h.is_finite() || Some(*h) == nd {
            *h = f32::NAN;
        } else if zero {
            *h = 0.0;
        }
    }
    if heights.iter().all(|h| h.is_nan()) {
        return Ok(empty());
    }
    Ok(Some(heights))
}

/// The shallowest zoom whose tiles, `steps` samples across, are at least as fine as the
/// source cells of `cell_m` metres at latitude `lat_deg` (clamped to `min..=max`): deeper
/// tiles add no detail, a client may as well magnify these.
pub fn native_zoom(cell_m: f64, steps: usize, lat_deg: f64, min: u8, max: u8) -> u8 {
    let ground = 2.0 * crate::tile::HALF_WORLD_M * lat_deg.to_radians().cos();
    let z = (ground / (steps as f64 * cell_m)).log2().ceil();
    if z.is_finite() {
        (z.max(0.0) as u8).clamp(min, max)
    } else {
        max
    }
}

/// [`native_zoom`] of the orthophoto's image tiles.
pub fn ortho_native_zoom(ds: &Dataset) -> u8 {
    let (px, py) = ds.orthophoto.pixel_size();
    let c = &ds.config;
    // In ground metres (the orthophoto's CRS may differ from the dataset's; the scale of
    // its own CRS is what matters, and it is the dataset's when they agree).
    let scale = if ds.orthophoto.foreign_crs {
        let c = ds.bounds_lonlat.centre();
        let mut p = [(c[0], c[1])];
        crate::crs::transform_points(crate::crs::WGS84, &ds.orthophoto.wkt, &mut p)
            .and_then(|_| crate::crs::scale_factor(&ds.orthophoto.wkt, p[0].0, p[0].1))
            .unwrap_or(1.0)
    } else {
        ds.centre_scale
    };
    native_zoom(
        px.min(py) / scale,
        IMAGE_TILE_PX,
        ds.bounds_lonlat.centre()[1],
        c.min_zoom,
        c.max_zoom,
    )
}

/// [`native_zoom`] of the heightmaps (the DSM's or CHM's cells).
pub fn heights_native_zoom(ds: &Dataset) -> u8 {
    let (px, py) = ds.heights.primary().pixel_size();
    let c = &ds.config;
    native_zoom(
        px.min(py) / ds.centre_scale,
        HEIGHTMAP_SIZE - 1,
        ds.bounds_lonlat.centre()[1],
        c.min_zoom,
        c.max_zoom,
    )
}

/// The surfaces [`height_tile`] serves for a dataset: both, but no DTM for a DSM alone.
pub fn surfaces(ds: &Dataset) -> &'static [Surface] {
    match ds.heights {
        Heights::Surface { .. } => &[Surface::Dsm],
        _ => &[Surface::Dsm, Surface::Dtm],
    }
}

/// Little-endian bytes of a heightmap (the `.f32` tile format).
pub fn heights_to_bytes(heights: &[f32]) -> Vec<u8> {
    heights.iter().flat_map(|h| h.to_le_bytes()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DatasetConfig;
    use crate::raster::tests::write_tif;
    use crate::tile::lonlat_to_mercator;

    /// 400 m × 400 m in EPSG:31287: orthophoto at 0.5 m (red rises eastwards, green
    /// constant, blue 0), DSM = DTM + 10 and DTM = 200 + x / 10 at 1 m.
    const WEST: f64 = 638_400.0;
    const NORTH: f64 = 524_400.0;

    fn dtm_at(x: f64) -> f64 {
        200.0 + (x - WEST) / 10.0
    }

    fn dataset(dir: &Path) -> Dataset {
        Dataset::open(rasters(dir)).unwrap()
    }

    /// The test rasters written into `dir`: a 400 m square, orthophoto at 0.5 m, DSM 10 m
    /// over a DTM sloping west to east.
    fn rasters(dir: &Path) -> DatasetConfig {
        let (o, s, t) = (dir.join("o.tif"), dir.join("dsm.tif"), dir.join("dtm.tif"));
        let n = 800;
        let mut rgb = vec![0u8; n * n * 3];
        for r in 0..n {
            for c in 0..n {
                rgb[r * n + c] = (c * 255 / (n - 1)) as u8;
                rgb[n * n + r * n + c] = 160;
            }
        }
        // write_tif writes the same data to every band: write the planes band by band.
        let driver = DriverManager::get_driver_by_name("GTiff").unwrap();
        let mut ds = driver.create_with_band_type::<u8, _>(&o, n, n, 3).unwrap();
        ds.set_geo_transform(&[WEST, 0.5, 0.0, NORTH, 0.0, -0.5])
            .unwrap();
        let srs = SpatialRef::from_epsg(31287).unwrap();
        ds.set_projection(&srs.to_wkt().unwrap()).unwrap();
        for b in 0..3 {
            let mut band = ds.rasterband(b + 1).unwrap();
            let mut buf = Buffer::new((n, n), rgb[b * n * n..(b + 1) * n * n].to_vec());
            band.write((0, 0), (n, n), &mut buf).unwrap();
        }
        drop(ds);
        let m = 400;
        let geo = [WEST, 1.0, 0.0, NORTH, 0.0, -1.0];
        let dtm: Vec<f32> = (0..m * m)
            .map(|i| dtm_at(WEST + (i % m) as f64 + 0.5) as f32)
            .collect();
        let dsm: Vec<f32> = dtm.iter().map(|h| h + 10.0).collect();
        write_tif(&s, m, m, 1, &dsm, geo, Some(31287), Some(-9999.0));
        write_tif(&t, m, m, 1, &dtm, geo, Some(31287), Some(-9999.0));
        DatasetConfig::new("w", &o, &s, &t)
    }

    fn tile_at(ds: &Dataset, z: u8, x: f64, y: f64) -> TileId {
        let mut p = [(x, y)];
        crs::transform_points(&ds.wkt, WEB_MERCATOR, &mut p).unwrap();
        TileId::containing(z, p[0].0, p[0].1).unwrap()
    }

    fn decode_png(bytes: &[u8]) -> image::RgbaImage {
        image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
            .unwrap()
            .to_rgba8()
    }

    #[test]
    fn ortho_tiles_inside_at_the_edge_and_outside() {
        let tmp = tempfile::tempdir().unwrap();
        let ds = dataset(tmp.path());
        // A z20 tile (~25 m) in the middle: opaque, the source's colours.
        let t = tile_at(&ds, 20, WEST + 200.0, NORTH - 200.0);
        let img = decode_png(&ortho_tile(&ds, t, ImageFormat::Png).unwrap().unwrap());
        assert_eq!(img.dimensions(), (256, 256));
        assert!(img.pixels().all(|p| p[3] == 255));
        let g: Vec<u8> = img.pixels().map(|p| p[1]).collect();
        assert!(g.iter().all(|&v| v.abs_diff(160) <= 1), "green stays 160");
        // Red rises eastwards (the source's gradient, about 128 mid-way).
        let (left, right) = (img.get_pixel(2, 128)[0], img.get_pixel(253, 128)[0]);
        assert!(left < right && left.abs_diff(127) < 12, "{left} {right}");
        // A tile across the west edge: transparent outside, opaque inside.
        let t = tile_at(&ds, 19, WEST + 1.0, NORTH - 200.0);
        let img = decode_png(&ortho_tile(&ds, t, ImageFormat::Png).unwrap().unwrap());
        let alpha: Vec<u8> = img.pixels().map(|p| p[3]).collect();
        assert!(alpha.contains(&0) && alpha.contains(&255));
        assert_eq!(img.get_pixel(0, 128)[3], 0, "west of the data");
        assert_eq!(img.get_pixel(255, 128)[3], 255, "inside the data");
        // JPEG: the same tile, RGB, black outside.
        let jpg = ortho_tile(&ds, t, ImageFormat::Jpeg).unwrap().unwrap();
        assert_eq!(&jpg[..3], &[0xFF, 0xD8, 0xFF]);
        let path = "/vsimem/treeon-test-jpg.jpg";
        gdal::vsi::create_mem_file(path, jpg).unwrap();
        let j = GdalDataset::open(path).unwrap();
        assert_eq!((j.raster_size(), j.raster_count()), ((256, 256), 3));
        let g = j.rasterband(2).unwrap();
        let px = |x: isize| {
            g.read_as::<u8>((x, 128), (1, 1), (1, 1), None)
                .unwrap()
                .data()[0]
        };
        assert!(
            px(0) < 10 && px(255).abs_diff(160) < 8,
            "{} {}",
            px(0),
            px(255)
        );
        drop(j);
        gdal::vsi::unlink_mem_file(path).unwrap();
        // Far away: nothing.
        let (mx, my) = lonlat_to_mercator(10.0, 40.0);
        let far = TileId::containing(18, mx, my).unwrap();
        assert_eq!(ortho_tile(&ds, far, ImageFormat::Png).unwrap(), None);
    }

    #[test]
    fn heightmaps_sample_the_rasters_at_the_edge_points() {
        let tmp = tempfile::tempdir().unwrap();
        let ds = dataset(tmp.path());
        let t = tile_at(&ds, 19, WEST + 200.0, NORTH - 200.0);
        let n = HEIGHTMAP_SIZE;
        let dtm = height_tile(&ds, t, Surface::Dtm).unwrap().unwrap();
        let dsm = height_tile(&ds, t, Surface::Dsm).unwrap().unwrap();
        assert_eq!(dtm.len(), n * n);
        let b = t.mercator_bounds();
        for (row, col) in [(0, 0), (0, n - 1), (n - 1, 0), (32, 32), (n - 1, n - 1)] {
            let mx = b.min_x + b.width() * col as f64 / (n - 1) as f64;
            let my = b.max_y - b.height() * row as f64 / (n - 1) as f64;
            let mut p = [(mx, my)];
            crs::transform_points(WEB_MERCATOR, &ds.wkt, &mut p).unwrap();
            let want = dtm_at(p[0].0);
            let got = dtm[row * n + col] as f64;
            // Linear in x: bilinear sampling is exact up to the grid's half-cell rounding.
            assert!((got - want).abs() < 0.06, "({row}, {col}): {got} vs {want}");
            assert!((dsm[row * n + col] - dtm[row * n + col] - 10.0).abs() < 1e-3);
        }
        // Across the east edge: NaN outside, heights inside.
        let t = tile_at(&ds, 19, WEST + 399.0, NORTH - 200.0);
        let h = height_tile(&ds, t, Surface::Dtm).unwrap().unwrap();
        assert!(h[32 * n].is_finite() && h[32 * n + n - 1].is_nan());
        let bytes = heights_to_bytes(&h);
        assert_eq!(bytes.len(), 4 * n * n);
        // DSM-only datasets have no DTM heightmap.
        let mut c = ds.config.clone();
        c.dtm = None;
        let surface_only = Dataset::open(c).unwrap();
        assert!(matches!(
            height_tile(&surface_only, t, Surface::Dtm),
            Err(TilesError::Unavailable { .. })
        ));
        assert!(
            height_tile(&surface_only, t, Surface::Dsm)
                .unwrap()
                .is_some()
        );
    }

    #[test]
    fn overviews_are_chosen_and_large_reads_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let config = rasters(tmp.path());
        // Before the dataset opens it: its pooled handles keep the file as it was.
        {
            let mut o = GdalDataset::open(&config.orthophoto).unwrap();
            o.build_overviews("AVERAGE", &[2, 4], &[]).unwrap();
        }
        let ds = Dataset::open(config).unwrap();
        let src = &ds.orthophoto;
        let h = src.handle().unwrap();
        assert_eq!(
            overview_level(src, &h, 0.4).unwrap(),
            None,
            "finer than the source"
        );
        assert_eq!(overview_level(src, &h, 1.5).unwrap(), Some((0, 1.0)));
        assert_eq!(overview_level(src, &h, 2.0).unwrap(), Some((1, 2.0)));
        assert_eq!(overview_level(src, &h, 50.0).unwrap(), Some((1, 2.0)));
        // The deepest tile holding the whole orthophoto (pixels of 2 m or more): it reads
        // the 2 m overview, 200 × 200 pixels (not 800 × 800); a limit below that refuses it.
        let t = (10..=15)
            .rev()
            .map(|z| tile_at(&ds, z, WEST + 0.1, NORTH - 0.1))
            .find(|&t| t == tile_at(&ds, t.z, WEST + 399.9, NORTH - 399.9))
            .unwrap();
        let layout = Layout::Pixels(IMAGE_TILE_PX);
        assert!(open_for_tile(src, t, layout, 201 * 201).unwrap().is_some());
        assert!(matches!(
            open_for_tile(src, t, layout, 199 * 199),
            Err(TilesError::TileTooLarge { .. })
        ));
        let img = decode_png(&ortho_tile(&ds, t, ImageFormat::Png).unwrap().unwrap());
        assert!(img.pixels().any(|p| p[3] == 255) && img.pixels().any(|p| p[3] == 0));
        // The overview's own pixels: red runs 0 → 255 west to east over the whole
        // orthophoto (read through a VRT that reopened the file by name, the full raster's
        // north-west sixteenth was stretched over it: red at most 63).
        let red = img.pixels().filter(|p| p[3] == 255).map(|p| p[0]);
        assert!(red.clone().max().unwrap() > 240 && red.min().unwrap() < 15);
        // Two threads at once, each with its own overview handle from the pool.
        std::thread::scope(|scope| {
            let tiles: Vec<_> = (0..2)
                .map(|_| scope.spawn(|| ortho_tile(&ds, t, ImageFormat::Png).unwrap().unwrap()))
                .collect();
            let first = ortho_tile(&ds, t, ImageFormat::Png).unwrap().unwrap();
            for h in tiles {
                assert_eq!(h.join().unwrap(), first);
            }
        });
    }

    #[test]
    fn layouts() {
        let b = Bounds::new(0.0, 0.0, 256.0, 256.0);
        assert_eq!(
            Layout::Pixels(256).geo_transform(b),
            [0.0, 1.0, 0.0, 256.0, 0.0, -1.0]
        );
        assert_eq!(Layout::Pixels(256).extent(b), b);
        // 65 points from edge to edge: 64 steps of 4 m, the first centred on the west edge.
        let b = Bounds::new(0.0, 0.0, 256.0, 256.0);
        let g = Layout::EdgePoints(65).geo_transform(b);
        assert_eq!(g, [-2.0, 4.0, 0.0, 258.0, 0.0, -4.0]);
        assert_eq!(g[0] + 0.5 * g[1], b.min_x);
        assert_eq!(g[0] + 64.5 * g[1], b.max_x);
        assert_eq!(
            Layout::EdgePoints(65).extent(b),
            Bounds::new(-2.0, -2.0, 258.0, 258.0)
        );
    }

    #[test]
    fn names_round_trip() {
        for f in ImageFormat::ALL {
            assert_eq!(ImageFormat::parse(f.extension()), Some(f));
        }
        assert_eq!(ImageFormat::parse("jpeg"), Some(ImageFormat::Jpeg));
        assert_eq!(ImageFormat::parse("webp"), None);
        for s in [Surface::Dsm, Surface::Dtm] {
            assert_eq!(Surface::parse(s.name()), Some(s));
        }
        assert_eq!(Surface::parse("chm"), None);
    }

    #[test]
    fn native_zooms() {
        // 0.3 m orthophoto pixels at 48.6° N: z19 tiles have 0.2 m pixels, z18 0.41 m.
        assert_eq!(native_zoom(0.3, 256, 48.57, 15, 21), 19);
        // 1 m DSM cells, 64 steps per heightmap: z19 steps are 0.79 m, z18 1.58 m.
        assert_eq!(native_zoom(1.0, 64, 48.57, 15, 21), 19);
        // Clamped to the dataset's zooms.
        assert_eq!(native_zoom(0.01, 256, 48.57, 15, 21), 21);
        assert_eq!(native_zoom(100.0, 256, 48.57, 15, 21), 15);
        // Exactly at a level's resolution: that level.
        let z18 = 2.0 * crate::tile::HALF_WORLD_M / (1 << 18) as f64 / 256.0;
        assert_eq!(native_zoom(z18, 256, 0.0, 0, 30), 18);
    }

    #[test]
    fn heights_bytes_are_little_endian() {
        let b = heights_to_bytes(&[1.0, f32::NAN]);
        assert_eq!(&b[..4], &1.0f32.to_le_bytes());
        assert!(f32::from_le_bytes(b[4..8].try_into().unwrap()).is_nan());
    }
}
