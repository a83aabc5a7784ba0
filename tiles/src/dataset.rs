//! A dataset: an orthophoto with its heights (DSM + DTM, or a CHM), validated at open.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::crs::{self, WEB_MERCATOR, WGS84};
use crate::raster::{RasterKind, RasterSource};
use crate::segment::SegmentationParams;
use crate::{Bounds, TilesError};

/// Which of the segmented trees are reconstructed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TreeSelection {
    /// Only trees flagged isolated, as the TreeON method intends.
    #[default]
    Isolated,
    /// Every segmented tree.
    All,
}

fn default_min_zoom() -> u8 {
    15
}
fn default_max_zoom() -> u8 {
    21
}
fn default_max_crown_radius() -> f64 {
    12.0
}
fn default_max_window_cells() -> u64 {
    16_000_000
}
fn default_lod_levels() -> u8 {
    2
}
fn default_point_spacing() -> f64 {
    0.4
}

/// The zoom of `tileset.json`'s leaves where the configuration names none.
pub const DEFAULT_TILESET_ZOOM: u8 = 18;

/// One `[[datasets]]` entry of the configuration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetConfig {
    /// URL-safe name: letters, digits, `-` and `_`.
    pub name: String,
    /// RGB orthophoto (8-bit, 3 or 4 bands).
    pub orthophoto: PathBuf,
    /// Digital surface model; needs `dtm`.
    #[serde(default)]
    pub dsm: Option<PathBuf>,
    /// Digital terrain model; needs `dsm`.
    #[serde(default)]
    pub dtm: Option<PathBuf>,
    /// Canopy height model (heights above ground), instead of `dsm` + `dtm`.
    #[serde(default)]
    pub chm: Option<PathBuf>,
    /// Shallowest zoom served (tiles above it hold too many trees).
    #[serde(default = "default_min_zoom")]
    pub min_zoom: u8,
    /// Deepest zoom served.
    #[serde(default = "default_max_zoom")]
    pub max_zoom: u8,
    /// Zoom of the tiles that `tileset.json` points at (clamped to `min_zoom..max_zoom`;
    /// default 18).
    #[serde(default)]
    pub tileset_zoom: Option<u8>,
    /// `isolated` (default) or `all`.
    #[serde(default)]
    pub trees: TreeSelection,
    /// Largest crown radius expected, metres: caps crowns and sets how far reads reach past
    /// a tile's edge.
    #[serde(default = "default_max_crown_radius")]
    pub max_crown_radius_m: f64,
    #[serde(default)]
    pub segmentation: SegmentationParams,
    /// DSM-only datasets: width of the morphological opening that estimates the ground,
    /// metres (wider than the widest crown; default 2.5 × max_crown_radius_m).
    #[serde(default)]
    pub ground_window_m: Option<f64>,
    /// Most height cells one tile may read (memory and time guard); `min_zoom` is raised at
    /// open until a tile's window fits.
    #[serde(default = "default_max_window_cells")]
    pub max_window_cells: u64,
    /// Zoom levels above `tileset_zoom` whose tiles carry thinned trees in the tileset
    /// (levels of detail; at most down to `min_zoom`).
    #[serde(default = "default_lod_levels")]
    pub lod_levels: u8,
    /// Point spacing of the tileset's leaves, ground metres (doubling per level above).
    #[serde(default = "default_point_spacing")]
    pub point_spacing_m: f64,
}

impl DatasetConfig {
    /// The zoom of the content tiles of `tileset.json`: `tileset_zoom` (default
    /// [`DEFAULT_TILESET_ZOOM`]) within the served zoom range.
    pub fn tileset_zoom(&self) -> u8 {
        self.tileset_zoom
            .unwrap_or(DEFAULT_TILESET_ZOOM)
            .clamp(self.min_zoom, self.max_zoom)
    }

    /// A DSM + DTM dataset with default settings.
    pub fn new(name: &str, orthophoto: &Path, dsm: &Path, dtm: &Path) -> Self {
        Self {
            name: name.to_owned(),
            orthophoto: orthophoto.to_owned(),
            dsm: Some(dsm.to_owned()),
            dtm: Some(dtm.to_owned()),
            chm: None,
            min_zoom: default_min_zoom(),
            max_zoom: default_max_zoom(),
            tileset_zoom: None,
            trees: TreeSelection::default(),
            max_crown_radius_m: default_max_crown_radius(),
            segmentation: SegmentationParams::default(),
            max_window_cells: default_max_window_cells(),
            ground_window_m: None,
            lod_levels: default_lod_levels(),
            point_spacing_m: default_point_spacing(),
        }
    }
}

/// Where the heights come from.
#[derive(Debug, Clone)]
pub enum Heights {
    /// Surface and terrain: CHM = DSM − DTM, ground from the DTM.
    SurfaceAndTerrain {
        dsm: RasterSource,
        dtm: RasterSource,
    },
    /// A surface model alone: the ground is estimated from it (a morphological opening
    /// wider than any crown, see `pipeline::estimate_ground`).
    Surface { dsm: RasterSource },
    /// A canopy height model: z is height above ground.
    Canopy { chm: RasterSource },
}

impl Heights {
    /// Every height raster.
    pub fn all(&self) -> Vec<&RasterSource> {
        match self {
            Heights::SurfaceAndTerrain { dsm, dtm } => vec![dsm, dtm],
            Heights::Surface { dsm } => vec![dsm],
            Heights::Canopy { chm } => vec![chm],
        }
    }

    /// The raster whose grid the CHM is computed on.
    pub fn primary(&self) -> &RasterSource {
        match self {
            Heights::SurfaceAndTerrain { dsm, .. } | Heights::Surface { dsm } => dsm,
            Heights::Canopy { chm } => chm,
        }
    }
}

/// A validated dataset, ready to serve.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub config: DatasetConfig,
    pub orthophoto: RasterSource,
    pub heights: Heights,
    /// The CRS of all its rasters, as WKT.
    pub wkt: String,
    /// Its EPSG code, where it has one.
    pub epsg: Option<u32>,
    /// Its name, e.g. `MGI / Austria Lambert`.
    pub crs_name: String,
    /// The area all rasters cover, in the dataset CRS.
    pub bounds: Bounds,
    /// The same in EPSG:3857 and in WGS84 degrees.
    pub bounds_mercator: Bounds,
    pub bounds_lonlat: Bounds,
    /// Fingerprint of the rasters (path, size, modification time) and of the settings that
    /// change the output: part of every cache key.
    pub data_version: String,
    /// Metres per unit of the CRS's axes (1 for metre grids, 0.3048 for feet).
    pub unit_m: f64,
    /// [`Dataset::map_per_metre`] at the centre of the data (for dataset-wide choices such
    /// as zoom levels; per-tile work asks at the tile).
    pub centre_scale: f64,
    /// The height range of the implicit tileset's tiles above the content zooms (from the
    /// rasters' statistics, looked up once: [`crate::implicit`]).
    pub(crate) coarse_heights: std::sync::Arc<std::sync::OnceLock<(f64, f64)>>,
}

/// The smallest height raster accepted, cells per side.
const MIN_HEIGHT_CELLS: usize = 3;

/// A configuration problem of `config`.
fn config_error(config: &DatasetConfig, problem: String) -> TilesError {
    TilesError::Config {
        dataset: config.name.clone(),
        problem,
    }
}

/// The checks of a configuration that need no raster: its name, zoom range and crown radius.
fn check_config(config: &DatasetConfig) -> Result<(), TilesError> {
    if config.name.is_empty()
        || !config
            .name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        return Err(config_error(
            config,
            format!("name {:?} must be letters, digits, '-' or '_'", config.name),
        ));
    }
    if config.min_zoom > config.max_zoom || config.max_zoom > 24 {
        return Err(config_error(
            config,
            format!(
                "zoom range {}..{} must satisfy min ≤ max ≤ 24",
                config.min_zoom, config.max_zoom
            ),
        ));
    }
    if !(config.max_crown_radius_m > 0.0 && config.max_crown_radius_m <= 50.0) {
        return Err(config_error(
            config,
            format!(
                "max_crown_radius_m {} must be in (0, 50]",
                config.max_crown_radius_m
            ),
        ));
    }
    if !(config.point_spacing_m >= 0.05 && config.point_spacing_m <= 5.0) || config.lod_levels > 6 {
        return Err(config_error(
            config,
            format!(
                "point_spacing_m {} must be in [0.05, 5] and lod_levels {} at most 6",
                config.point_spacing_m, config.lod_levels
            ),
        ));
    }
    Ok(())
}

/// The height rasters of a configuration: DSM + DTM, a CHM, or a DSM alone.
fn open_heights(config: &DatasetConfig) -> Result<Heights, TilesError> {
    Ok(match (&config.dsm, &config.dtm, &config.chm) {
        (Some(dsm), Some(dtm), None) => Heights::SurfaceAndTerrain {
            dsm: RasterSource::open("DSM", dsm, RasterKind::Heights)?,
            dtm: RasterSource::open("DTM", dtm, RasterKind::Heights)?,
        },
        (None, None, Some(chm)) => Heights::Canopy {
            chm: RasterSource::open("CHM", chm, RasterKind::Heights)?,
        },
        (Some(dsm), None, None) => Heights::Surface {
            dsm: RasterSource::open("DSM", dsm, RasterKind::Heights)?,
        },
        (None, Some(_), None) => return Err(config_error(config, "a DTM needs a DSM".into())),
        (None, None, None) => {
            return Err(config_error(
                config,
                "no heights: give dsm + dtm, or chm".into(),
            ));
        }
        _ => {
            return Err(config_error(
                config,
                "give either dsm + dtm or chm, not both".into(),
            ));
        }
    })
}

/// A height raster must span a tree (a smaller one is a mistake: a thumbnail, a wrong band or
/// file, not data) and hold data.
fn check_height_raster(r: &RasterSource) -> Result<(), TilesError> {
    if r.width < MIN_HEIGHT_CELLS || r.height < MIN_HEIGHT_CELLS {
        return Err(TilesError::Raster {
            role: r.role,
            path: r.path.clone(),
            problem: format!(
                "is {} × {} cells: too small to hold a tree (at least {MIN_HEIGHT_CELLS} × {MIN_HEIGHT_CELLS})",
                r.width, r.height
            ),
        });
    }
    r.check_has_data()
}

/// The extent every raster covers, in the CRS `wkt` of the `primary` height raster.
fn common_bounds(
    rasters: &[&RasterSource],
    primary: &RasterSource,
    wkt: &str,
) -> Result<Bounds, TilesError> {
    let mut bounds = primary.bounds();
    for r in rasters {
        let extent = if r.foreign_crs {
            crs::transform_bounds(&r.wkt, wkt, r.bounds()).map_err(|e| TilesError::Raster {
                role: r.role,
                path: r.path.clone(),
                problem: format!(
                    "extent cannot be transformed to the {} CRS: {}",
                    primary.role,
                    crate::error::chain(&e)
                ),
            })?
        } else {
            r.bounds()
        };
        bounds = bounds
            .intersection(&extent)
            .ok_or_else(|| TilesError::Raster {
                role: r.role,
                path: r.path.clone(),
                problem: format!(
                    "extent {extent:?} does not overlap the other rasters' common extent {bounds:?}"
                ),
            })?;
    }
    Ok(bounds)
}

/// Raises `min_zoom` until a tile's read window (tile + two crown radii on each side) fits
/// the cell limit at latitude `lat_deg`, in ground metres (`res`: the height raster's cell
/// in CRS units, `res_m` in ground metres); an error when not even `max_zoom` fits.
fn fit_min_zoom(
    config: &mut DatasetConfig,
    res: f64,
    res_m: f64,
    lat_deg: f64,
) -> Result<(), TilesError> {
    let lat = lat_deg.to_radians();
    let cells_at = |z: u8| {
        let side = crate::TileId::size_m(z) * lat.cos() + 4.0 * config.max_crown_radius_m;
        ((side / res_m).ceil() as u64).pow(2)
    };
    let first =
        (config.min_zoom..=config.max_zoom).find(|&z| cells_at(z) <= config.max_window_cells);
    match first {
        Some(z) if z > config.min_zoom => {
            tracing::warn!(
                dataset = %config.name,
                from = config.min_zoom,
                to = z,
                "min_zoom raised: shallower tiles would read more than max_window_cells"
            );
            config.min_zoom = z;
            Ok(())
        }
        Some(_) => Ok(()),
        None => Err(config_error(
            config,
            format!(
                "even zoom {} tiles read {} cells at {res} m, more than max_window_cells = {}",
                config.max_zoom,
                cells_at(config.max_zoom),
                config.max_window_cells
            ),
        )),
    }
}

impl Dataset {
    /// Opens every raster of the configuration and checks that they fit together.
    pub fn open(mut config: DatasetConfig) -> Result<Self, TilesError> {
        check_config(&config)?;
        let mut orthophoto = RasterSource::open("orthophoto", &config.orthophoto, RasterKind::Rgb)?;
        let mut heights = open_heights(&config)?;
        let srs = |r: &RasterSource| {
            gdal::spatial_ref::SpatialRef::from_wkt(&r.wkt).map_err(crate::raster::gdal_error(
                r.role,
                &r.path,
                "unreadable CRS".into(),
            ))
        };
        // Rasters in another CRS than the height raster are read through PROJ.
        let base = srs(heights.primary())?;
        let wkt = heights.primary().wkt.clone();
        orthophoto.foreign_crs = srs(&orthophoto)? != base;
        if let Heights::SurfaceAndTerrain { dtm, .. } = &mut heights {
            dtm.foreign_crs = srs(dtm)? != base;
        }
        let mut rasters = vec![&orthophoto];
        match &heights {
            Heights::SurfaceAndTerrain { dsm, dtm } => rasters.extend([dsm, dtm]),
            Heights::Surface { dsm } => rasters.push(dsm),
            Heights::Canopy { chm } => rasters.push(chm),
        }
        for r in rasters.iter().filter(|r| r.kind == RasterKind::Heights) {
            check_height_raster(r)?;
        }
        let bounds = common_bounds(&rasters, heights.primary(), &wkt)?;
        let epsg = base.auth_code().ok().and_then(|c| u32::try_from(c).ok());
        let unit_m = match base.linear_units() {
            u if u.is_finite() && u > 0.0 => u,
            _ => 1.0,
        };
        let crs_name = base.name().unwrap_or_default();
        let bounds_mercator = crs::transform_bounds(&wkt, WEB_MERCATOR, bounds)?;
        let bounds_lonlat = crs::transform_bounds(&wkt, WGS84, bounds)?;
        let (res, _) = heights.primary().pixel_size();
        let centre = bounds.centre();
        let scale = crs::scale_factor(&wkt, centre[0], centre[1])? / unit_m;
        fit_min_zoom(&mut config, res, res / scale, bounds_lonlat.centre()[1])?;
        let data_version = fingerprint(&config, &rasters);
        Ok(Self {
            config,
            orthophoto,
            heights,
            wkt,
            epsg,
            crs_name,
            bounds,
            bounds_mercator,
            bounds_lonlat,
            data_version,
            unit_m,
            centre_scale: scale,
            coarse_heights: Default::default(),
        })
    }

    pub fn name(&self) -> &str {
        &self.config.name
    }

    /// Does on this thread what its first tile or subtree would: builds its PROJ
    /// transformers for the dataset's CRS and reads a cell of each height raster at the
    /// centre (opening a source parses its CRS through GDAL's per-thread PROJ context).
    pub fn warm_thread(&self) -> Result<(), TilesError> {
        crate::crs::warm(&self.wkt)?;
        let [x, y] = self.bounds.centre();
        for r in self.heights.all() {
            let (px, py) = r.pixel_size();
            r.read_heights(Bounds::new(x, y, x + px, y + py))?;
        }
        Ok(())
    }

    /// The zoom of the content tiles of `tileset.json` ([`DatasetConfig::tileset_zoom`]).
    pub fn tileset_zoom(&self) -> u8 {
        self.config.tileset_zoom()
    }

    /// Levels of detail above the tileset's leaves: `lod_levels`, at most down to `min_zoom`.
    pub fn lod_levels(&self) -> u8 {
        self.config
            .lod_levels
            .min(self.tileset_zoom() - self.config.min_zoom)
    }

    /// Width of the ground-estimating opening for DSM-only datasets, metres.
    pub fn ground_window_m(&self) -> f64 {
        self.config
            .ground_window_m
            .unwrap_or(2.5 * self.config.max_crown_radius_m)
    }

    /// CRS units per ground metre at (`x`, `y`): PROJ's scale factor there over the unit's
    /// length. Every size in metres (crown radii, windows, crops, cells) becomes CRS units
    /// through it, and back.
    pub fn map_per_metre(&self, x: f64, y: f64) -> Result<f64, TilesError> {
        Ok(crs::scale_factor(&self.wkt, x, y)? / self.unit_m)
    }

    /// `b` grown by `metres` of ground on every side, and the scale used ([`Self::map_per_metre`]
    /// at its centre).
    pub fn expand_m(&self, b: Bounds, metres: f64) -> Result<(Bounds, f64), TilesError> {
        let c = b.centre();
        let scale = self.map_per_metre(c[0], c[1])?;
        Ok((b.expand(metres * scale), scale))
    }

    /// Height cells a read of `b` would cover (before clipping to the raster).
    pub fn window_cells(&self, b: &Bounds) -> u64 {
        let (px, py) = self.heights.primary().pixel_size();
        ((b.width() / px).ceil().max(0.0) as u64) * ((b.height() / py).ceil().max(0.0) as u64)
    }

    /// Checks that every raster can still be opened and read (for readiness probes): fresh
    /// handles, not the threads' open ones (a file removed under them reads on).
    pub fn check_readable(&self) -> Result<(), TilesError> {
        let c = self.bounds.centre();
        let probe = Bounds::new(c[0] - 1.0, c[1] - 1.0, c[0] + 1.0, c[1] + 1.0);
        let heights = |r: &RasterSource| {
            r.read_heights_with(&r.handle()?, r.probe_window(probe))
                .map(|_| ())
        };
        match &self.heights {
            Heights::SurfaceAndTerrain { dsm, dtm } => {
                heights(dsm)?;
                heights(dtm)?;
            }
            Heights::Surface { dsm } => heights(dsm)?,
            Heights::Canopy { chm } => heights(chm)?,
        }
        let ortho = self.orthophoto.handle()?;
        let at = self.orthophoto.probe_window(probe);
        self.orthophoto.read_rgb_with(&ortho, at, 2)?;
        Ok(())
    }
}

fn fingerprint(config: &DatasetConfig, rasters: &[&RasterSource]) -> String {
    let mut h = Sha256::new();
    for r in rasters {
        h.update(r.path.to_string_lossy().as_bytes());
        if let Ok(meta) = std::fs::metadata(&r.path) {
            h.update(meta.len().to_le_bytes());
            if let Ok(t) = meta.modified().and_then(|t| {
                t.duration_since(std::time::UNIX_EPOCH)
                    .map_err(std::io::Error::other)
            }) {
                h.update(t.as_nanos().to_le_bytes());
            }
        }
    }
    let settings = serde_json::json!({
        "trees": config.trees,
        "max_crown_radius_m": config.max_crown_radius_m,
    "segmentation": config.segmentation,
        "ground_window_m": config.ground_window_m,
        // Sizes in ground metres through PROJ's scale factors (before: in CRS units).
        "sizes": "ground-metres",
        // Crops past the orthophoto or into its nodata take the nearest colour (before:
        // black), which changes the trees of such crops.
        "ortho_missing": "nearest",
    });
    // (min_zoom and max_window_cells only decide which tiles are served, not their content.)
    h.update(settings.to_string().as_bytes());
    let digest = h.finalize();
    digest.iter().take(8).map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raster::tests::write_tif;

    const GEO: [f64; 6] = [638_500.0, 1.0, 0.0, 524_200.0, 0.0, -1.0];

    fn files(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
        let (o, s, t) = (dir.join("o.tif"), dir.join("dsm.tif"), dir.join("dtm.tif"));
        write_tif(
            &o,
            30,
            30,
            3,
            &[100u8; 900],
            [638_500.0, 0.5, 0.0, 524_200.0, 0.0, -0.5],
            Some(31287),
            None,
        );
        write_tif(
            &s,
            20,
            20,
            1,
            &[210.0f32; 400],
            GEO,
            Some(31287),
            Some(-9999.0),
        );
        write_tif(
            &t,
            20,
            20,
            1,
            &[200.0f32; 400],
            GEO,
            Some(31287),
            Some(-9999.0),
        );
        (o, s, t)
    }

    #[test]
    fn opens_and_reports_bounds() {
        let tmp = tempfile::tempdir().unwrap();
        let (o, s, t) = files(tmp.path());
        let ds = Dataset::open(DatasetConfig::new("demo", &o, &s, &t)).unwrap();
        assert_eq!(ds.epsg, Some(31287));
        assert_eq!(ds.crs_name, "MGI / Austria Lambert");
        // The orthophoto covers 15 m, the DSM 20 m: the common part is 15 m.
        assert_eq!(
            ds.bounds,
            Bounds::new(638_500.0, 524_185.0, 638_515.0, 524_200.0)
        );
        assert!(
            (ds.bounds_lonlat.min_x - 16.566).abs() < 0.01,
            "{:?}",
            ds.bounds_lonlat
        );
        assert!(
            (ds.bounds_lonlat.min_y - 48.572).abs() < 0.01,
            "{:?}",
            ds.bounds_lonlat
        );
        assert_eq!(ds.data_version.len(), 16);
        ds.check_readable().unwrap();
    }

    #[test]
    fn min_zoom_rises_until_a_window_fits() {
        let tmp = tempfile::tempdir().unwrap();
        let (o, s, t) = files(tmp.path());
        let mut c = DatasetConfig::new("demo", &o, &s, &t);
        c.min_zoom = 10;
        c.max_window_cells = 1_000_000; // 1000 × 1000 cells of 1 m
        let ds = Dataset::open(c.clone()).unwrap();
        // z15 tiles are ~810 m wide at 48.6° N (+48 m margin): the first that fits.
        assert_eq!(ds.config.min_zoom, 15);
        c.max_window_cells = 100;
        assert!(
            Dataset::open(c)
                .unwrap_err()
                .to_string()
                .contains("max_window_cells")
        );
    }

    #[test]
    fn bad_combinations_are_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let (o, s, t) = files(tmp.path());
        let mut c = DatasetConfig::new("demo", &o, &s, &t);
        c.dtm = None;
        assert!(matches!(
            Dataset::open(c.clone()).unwrap().heights,
            Heights::Surface { .. }
        ));
        c.chm = Some(s.clone());
        c.dsm = None;
        Dataset::open(c).unwrap();
        let mut c = DatasetConfig::new("bad name!", &o, &s, &t);
        assert!(Dataset::open(c.clone()).is_err());
        c.name = "ok".into();
        c.min_zoom = 22;
        c.max_zoom = 18;
        assert!(
            Dataset::open(c)
                .unwrap_err()
                .to_string()
                .contains("zoom range")
        );
    }

    #[test]
    fn mismatched_rasters_name_the_file() {
        let tmp = tempfile::tempdir().unwrap();
        let (o, s, _) = files(tmp.path());
        let far = tmp.path().join("far.tif");
        write_tif(
            &far,
            20,
            20,
            1,
            &[1.0f32; 400],
            [100.0, 1.0, 0.0, 100.0, 0.0, -1.0],
            Some(31287),
            None,
        );
        let e = Dataset::open(DatasetConfig::new("d", &o, &s, &far))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("far.tif") && e.contains("does not overlap"),
            "{e}"
        );
        let utm = tmp.path().join("utm.tif");
        write_tif(&utm, 20, 20, 1, &[1.0f32; 400], GEO, Some(32633), None);
        // A DTM in another CRS far away does not overlap once transformed.
        let e = Dataset::open(DatasetConfig::new("d", &o, &s, &utm))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("utm.tif") && e.contains("does not overlap"),
            "{e}"
        );
        let empty = tmp.path().join("empty.tif");
        write_tif(
            &empty,
            20,
            20,
            1,
            &[-9999.0f32; 400],
            GEO,
            Some(31287),
            Some(-9999.0),
        );
        let e = Dataset::open(DatasetConfig::new("d", &o, &s, &empty))
            .unwrap_err()
            .to_string();
        assert!(e.contains("empty.tif") && e.contains("only nodata"), "{e}");
        let dot = tmp.path().join("dot.tif");
        write_tif(&dot, 1, 1, 1, &[12.0f32], GEO, Some(31287), None);
        let e = Dataset::open(DatasetConfig::new("d", &o, &dot, &s))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("dot.tif") && e.contains("1 × 1 cells: too small"),
            "{e}"
        );
    }
}
