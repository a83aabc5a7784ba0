//! Whole synthetic regions written as GeoTIFFs with their ground truth.

use std::fs;
use std::path::{Path, PathBuf};

use gdal::DriverManager;
use gdal::raster::{Buffer, RasterCreationOptions};
use gdal::spatial_ref::SpatialRef;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::SynthError;
use glam::DVec3;
use rayon::prelude::*;

use crate::noise::Noise;
use crate::render::{self, RegionGround};
use crate::sample::write_las;
use crate::sampling::poisson_cloud;
use crate::scene::{self, Ground, Sun};
use crate::species::SPECIES;
use crate::trees::{self, TreeTruth};

/// Bumped whenever the generator's output for a given spec changes.
pub const GENERATOR_VERSION: u32 = 4;
/// Name of the ground-truth tree list inside a region folder.
pub const TREES_FILE: &str = "trees.json";
const MANIFEST_FILE: &str = "region.json";

/// What to generate. Same spec → same bytes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegionSpec {
    /// Side of the square region, metres.
    pub size_m: f64,
    /// Number of trees to place (fewer when they do not fit).
    pub trees: usize,
    pub seed: u64,
    /// EPSG code of a projected CRS in metres, easting/northing.
    pub epsg: u32,
    /// Easting and northing of the region's south-west corner.
    pub origin: [f64; 2],
    /// Orthophoto ground sampling distance, metres.
    pub ortho_res_m: f64,
    /// DSM/DTM cell size, metres.
    pub dsm_res_m: f64,
}

impl RegionSpec {
    /// The demo region: 500 m of farmland near Mistelbach, Lower Austria, in EPSG:31287
    /// (MGI / Austria Lambert).
    pub fn demo() -> Self {
        Self {
            size_m: 500.0,
            trees: 90,
            seed: 2026,
            epsg: 31287,
            origin: [638_500.0, 523_700.0],
            ortho_res_m: 0.3,
            dsm_res_m: 1.0,
        }
    }

    fn validate(&self) -> Result<(), SynthError> {
        let bad = |m: String| Err(SynthError::InvalidSpec(m));
        if !(self.size_m.is_finite() && (50.0..=5_000.0).contains(&self.size_m)) {
            return bad(format!(
                "size {} m: must be between 50 and 5000 m",
                self.size_m
            ));
        }
        if !(self.ortho_res_m >= 0.05 && self.ortho_res_m <= 2.0) {
            return bad(format!(
                "orthophoto resolution {} m: must be 0.05–2 m",
                self.ortho_res_m
            ));
        }
        if !(self.dsm_res_m >= 0.25 && self.dsm_res_m <= 5.0) {
            return bad(format!(
                "DSM resolution {} m: must be 0.25–5 m",
                self.dsm_res_m
            ));
        }
        let max_trees = (self.size_m * self.size_m / 100.0) as usize;
        if self.trees > max_trees {
            return bad(format!(
                "{} trees do not fit in {} m (at most {max_trees})",
                self.trees, self.size_m
            ));
        }
        if !self.origin.iter().all(|v| v.is_finite()) {
            return bad("origin must be finite".into());
        }
        let srs = SpatialRef::from_epsg(self.epsg)
            .map_err(|e| SynthError::InvalidSpec(format!("EPSG:{}: {e}", self.epsg)))?;
        if !srs.is_projected() {
            return bad(format!("EPSG:{} is not a projected CRS", self.epsg));
        }
        Ok(())
    }
}

#[derive(Debug, Serialize, Deserialize, PartialEq)]
struct Manifest {
    generator_version: u32,
    spec: RegionSpec,
    files: Vec<String>,
}

/// A region folder on disk.
#[derive(Debug, Clone)]
pub struct GeneratedRegion {
    pub dir: PathBuf,
    pub orthophoto: PathBuf,
    pub dsm: PathBuf,
    pub dtm: PathBuf,
    pub trees: Vec<TreeTruth>,
    /// `false` when an existing, complete folder for the same spec was reused.
    pub generated: bool,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io {
        path: path.to_owned(),
        source,
    }
}

impl GeneratedRegion {
    fn at(dir: &Path, trees: Vec<TreeTruth>, generated: bool) -> Self {
        Self {
            dir: dir.to_owned(),
            orthophoto: dir.join("ortho.tif"),
            dsm: dir.join("dsm.tif"),
            dtm: dir.join("dtm.tif"),
            trees,
            generated,
        }
    }

    /// Opens a complete region folder written for exactly `spec`, if there is one.
    fn existing(dir: &Path, spec: &RegionSpec) -> Result<Option<Self>, SynthError> {
        let manifest_path = dir.join(MANIFEST_FILE);
        let Ok(text) = fs::read_to_string(&manifest_path) else {
            return Ok(None);
        };
        let Ok(manifest) = serde_json::from_str::<Manifest>(&text) else {
            return Ok(None);
        };
        if manifest.generator_version != GENERATOR_VERSION || &manifest.spec != spec {
            return Ok(None);
        }
        if !manifest.files.iter().all(|f| dir.join(f).is_file()) {
            return Ok(None);
        }
        let trees_path = dir.join(TREES_FILE);
        let text = fs::read_to_string(&trees_path).map_err(io_err(&trees_path))?;
        let trees = serde_json::from_str(&text).map_err(|source| SynthError::Json {
            path: trees_path,
            source,
        })?;
        Ok(Some(Self::at(dir, trees, false)))
    }
}

/// Generates the region for `spec` into `dir`, or reuses `dir` when it already holds exactly
/// that region. The files are written into a temporary sibling folder that is renamed into
/// place when complete, so `dir` never looks complete while it is not. A `dir` holding
/// something else is refused.
pub fn generate_region(spec: &RegionSpec, dir: &Path) -> Result<GeneratedRegion, SynthError> {
    spec.validate()?;
    if let Some(region) = GeneratedRegion::existing(dir, spec)? {
        return Ok(region);
    }
    if dir.exists() && fs::read_dir(dir).map_err(io_err(dir))?.next().is_some() {
        return Err(SynthError::InvalidSpec(format!(
            "{} exists and holds something other than this region; choose an empty or new folder",
            dir.display()
        )));
    }
    let parent = match dir.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_owned(),
        _ => PathBuf::from("."),
    };
    fs::create_dir_all(&parent).map_err(io_err(&parent))?;
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = parent.join(format!(".{name}.partial-{}", std::process::id()));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
    let result = write_region(spec, &tmp);
    if let Err(e) = result {
        let _ = fs::remove_dir_all(&tmp);
        return Err(e);
    }
    if dir.exists() {
        fs::remove_dir(dir).map_err(io_err(dir))?;
    }
    fs::rename(&tmp, dir).map_err(io_err(dir))?;
    let mut region = GeneratedRegion::existing(dir, spec)?.ok_or_else(|| {
        SynthError::InvalidSpec(format!("{}: region vanished after writing", dir.display()))
    })?;
    region.generated = true;
    Ok(region)
}

fn write_region(spec: &RegionSpec, dir: &Path) -> Result<(), SynthError> {
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let placed = trees::place(&mut rng, spec.trees, spec.size_m);
    let ground = RegionGround {
        terrain: Noise::new(rng.random(), 400.0, 4),
        base_elevation: rng.random_range(180.0..320.0),
        relief_m: rng.random_range(2.0..8.0),
        tilt: [rng.random_range(-0.02..0.02), rng.random_range(-0.02..0.02)],
        fields: Noise::new(rng.random(), 120.0, 3),
        texture: Noise::new(rng.random(), 1.5, 3),
    };
    let sun = Sun {
        azimuth_deg: rng.random_range(110.0..250.0),
        elevation_deg: rng.random_range(40.0..65.0),
        angular_diameter_deg: rng.random_range(0.53..2.0),
    };
    tracing::info!(
        trees = placed.len(),
        size_m = spec.size_m,
        "rendering synthetic region"
    );
    let mut splats = Vec::new();
    let mut feet = Vec::with_capacity(placed.len());
    for (i, t) in placed.iter().enumerate() {
        let foot = DVec3::new(t.x, t.y, ground.height(t.x, t.y));
        splats.extend(scene::splats(&t.model, foot, i as u16 + 1));
        feet.push(foot);
    }

    let wkt = SpatialRef::from_epsg(spec.epsg)
        .and_then(|s| s.to_wkt())
        .map_err(|e| SynthError::InvalidSpec(format!("EPSG:{}: {e}", spec.epsg)))?;
    let top = spec.origin[1] + spec.size_m;
    let heights_at = Placement {
        n: render::cells(spec.size_m, spec.dsm_res_m),
        west: spec.origin[0],
        north: top,
        res: spec.dsm_res_m,
        wkt: &wkt,
    };
    write_f32(
        &dir.join("dtm.tif"),
        &heights_at,
        &render::dtm(&ground, spec.size_m, spec.dsm_res_m),
    )?;
    write_f32(
        &dir.join("dsm.tif"),
        &heights_at,
        &render::dsm(&splats, &ground, spec.size_m, spec.dsm_res_m),
    )?;
    let ortho_at = Placement {
        n: render::cells(spec.size_m, spec.ortho_res_m),
        res: spec.ortho_res_m,
        ..heights_at
    };
    let rgb = render::ortho(
        &splats,
        &ground,
        spec.size_m,
        spec.ortho_res_m,
        sun,
        &mut rng,
    );
    write_rgb(&dir.join("ortho.tif"), &ortho_at, rgb)?;

    // Per-tree ground-truth clouds in the region CRS, each from its own stream.
    let clouds = dir.join("trees");
    fs::create_dir_all(&clouds).map_err(io_err(&clouds))?;
    let truth: Vec<TreeTruth> = placed
        .par_iter()
        .zip(feet.par_iter())
        .enumerate()
        .map(|(i, (t, foot))| {
            let id = i as u32 + 1;
            let mut trng = ChaCha8Rng::seed_from_u64(
                spec.seed ^ (0xC10D_0000 + id as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
            );
            let cloud = poisson_cloud(&t.model, 6000, &mut trng);
            let name = format!("trees/{id:04}.las");
            let origin = DVec3::new(spec.origin[0], spec.origin[1], 0.0) + *foot;
            let pts: Vec<_> = cloud
                .iter()
                .map(|p| (p.p + origin, Some(p.colour), p.wood))
                .collect();
            write_las(&dir.join(&name), &pts)?;
            let sp = &SPECIES[t.model.species];
            let apex = pts
                .iter()
                .map(|p| p.0)
                .fold(DVec3::splat(f64::NEG_INFINITY), |a, p| {
                    if p.z > a.z { p } else { a }
                });
            Ok(TreeTruth {
                apex: apex.to_array(),
                id,
                species: sp.name.to_owned(),
                conifer: sp.conifer,
                x: spec.origin[0] + t.x,
                y: spec.origin[1] + t.y,
                ground_z: foot.z,
                height_m: apex.z - foot.z,
                crown_radius_m: t.radius,
                crown_base_m: t.model.crown_base,
                layout: t.layout,
                cloud: name,
            })
        })
        .collect::<Result<_, SynthError>>()?;
    write_json(&dir.join(TREES_FILE), &truth)?;
    let mut files = ["ortho.tif", "dsm.tif", "dtm.tif", TREES_FILE]
        .map(String::from)
        .to_vec();
    files.extend(truth.iter().map(|t| t.cloud.clone()));
    let manifest = Manifest {
        generator_version: GENERATOR_VERSION,
        spec: spec.clone(),
        files,
    };
    // The manifest is written last: its presence marks a complete folder.
    write_json(&dir.join(MANIFEST_FILE), &manifest)
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), SynthError> {
    let text = serde_json::to_string_pretty(value).map_err(|source| SynthError::Json {
        path: path.to_owned(),
        source,
    })?;
    fs::write(path, text + "\n").map_err(io_err(path))
}

fn gdal_err(path: &Path) -> impl Fn(gdal::errors::GdalError) -> SynthError + '_ {
    move |source| SynthError::Gdal {
        path: path.to_owned(),
        source,
    }
}

/// Where a square raster lies: `n × n` cells of `res` metres from the north-west corner.
struct Placement<'a> {
    n: usize,
    west: f64,
    north: f64,
    res: f64,
    wkt: &'a str,
}

fn create<T: gdal::raster::GdalType>(
    path: &Path,
    at: &Placement,
    bands: usize,
    options: &[&str],
) -> Result<gdal::Dataset, SynthError> {
    let err = gdal_err(path);
    let driver = DriverManager::get_driver_by_name("GTiff").map_err(&err)?;
    let opts = RasterCreationOptions::from_iter(options.iter().copied());
    let mut ds = driver
        .create_with_band_type_with_options::<T, _>(path, at.n, at.n, bands, &opts)
        .map_err(&err)?;
    ds.set_geo_transform(&[at.west, at.res, 0.0, at.north, 0.0, -at.res])
        .map_err(&err)?;
    ds.set_projection(at.wkt).map_err(&err)?;
    Ok(ds)
}

fn write_f32(path: &Path, at: &Placement, data: &[f32]) -> Result<(), SynthError> {
    let options = ["TILED=YES", "COMPRESS=DEFLATE", "PREDICTOR=3"];
    let ds = create::<f32>(path, at, 1, &options)?;
    let err = gdal_err(path);
    {
        let mut band = ds.rasterband(1).map_err(&err)?;
        band.set_no_data_value(Some(-9999.0)).map_err(&err)?;
        let mut buf = Buffer::new((at.n, at.n), data.to_vec());
        band.write((0, 0), (at.n, at.n), &mut buf).map_err(&err)?;
    }
    ds.close().map_err(&err)
}

fn write_rgb(path: &Path, at: &Placement, bands: [Vec<u8>; 3]) -> Result<(), SynthError> {
    let options = [
        "TILED=YES",
        "COMPRESS=DEFLATE",
        "PREDICTOR=2",
        "PHOTOMETRIC=RGB",
    ];
    let ds = create::<u8>(path, at, 3, &options)?;
    let err = gdal_err(path);
    for (i, data) in bands.into_iter().enumerate() {
        let mut band = ds.rasterband(i + 1).map_err(&err)?;
        let mut buf = Buffer::new((at.n, at.n), data);
        band.write((0, 0), (at.n, at.n), &mut buf).map_err(&err)?;
    }
    ds.close().map_err(&err)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> RegionSpec {
        RegionSpec {
            size_m: 120.0,
            trees: 8,
            seed: 7,
            ..RegionSpec::demo()
        }
    }

    #[test]
    fn same_spec_same_bytes_and_reuse() {
        let tmp = tempfile::tempdir().unwrap();
        let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
        let ra = generate_region(&small(), &a).unwrap();
        assert!(ra.generated);
        assert!(!ra.trees.is_empty());
        generate_region(&small(), &b).unwrap();
        for f in ["ortho.tif", "dsm.tif", "dtm.tif", TREES_FILE] {
            assert_eq!(
                fs::read(a.join(f)).unwrap(),
                fs::read(b.join(f)).unwrap(),
                "{f} differs"
            );
        }
        let again = generate_region(&small(), &a).unwrap();
        assert!(!again.generated);
        assert_eq!(again.trees, ra.trees);
        // No temporary folder left behind.
        let names: Vec<_> = fs::read_dir(tmp.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 2, "{names:?}");
    }

    #[test]
    fn rasters_are_georeferenced() {
        let tmp = tempfile::tempdir().unwrap();
        let r = generate_region(&small(), &tmp.path().join("r")).unwrap();
        let ds = gdal::Dataset::open(&r.dsm).unwrap();
        assert_eq!(ds.raster_size(), (120, 120));
        let gt = ds.geo_transform().unwrap();
        assert_eq!(gt, [638_500.0, 1.0, 0.0, 523_820.0, 0.0, -1.0]);
        assert_eq!(ds.spatial_ref().unwrap().auth_code().unwrap(), 31287);
        let ortho = gdal::Dataset::open(&r.orthophoto).unwrap();
        assert_eq!(ortho.raster_count(), 3);
        assert_eq!(ortho.raster_size(), (400, 400));
    }

    #[test]
    fn bad_specs_are_refused_without_output() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("x");
        for spec in [
            RegionSpec {
                size_m: -1.0,
                ..small()
            },
            RegionSpec {
                trees: 1_000_000,
                ..small()
            },
            RegionSpec {
                epsg: 4326,
                ..small()
            },
            RegionSpec {
                ortho_res_m: 0.0,
                ..small()
            },
        ] {
            let err = generate_region(&spec, &dir).unwrap_err();
            assert!(matches!(err, SynthError::InvalidSpec(_)), "{err}");
            assert!(!dir.exists());
        }
        // A folder holding something else is refused.
        fs::create_dir_all(&dir).unwrap();
        fs::write(dir.join("mine.txt"), "x").unwrap();
        assert!(generate_region(&small(), &dir).is_err());
        assert!(dir.join("mine.txt").exists());
    }
}
