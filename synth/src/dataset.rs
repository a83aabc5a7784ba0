//! A whole training set: `samples/NNNNN/` folders made in parallel (rayon), each written
//! under a temporary name and renamed when complete, so an interrupted run leaves nothing
//! that looks finished and a rerun skips what is done.

use std::fs;
use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::sample::{SampleSpec, build_sample};
use crate::species::SPECIES;
use crate::views::{side_view, unit_cube_of};
use crate::{GENERATOR_VERSION, SynthError};

/// The dataset manifest (`manifest.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetManifest {
    pub generator_version: u32,
    pub trees: usize,
    pub spec: SampleSpec,
}

impl DatasetManifest {
    /// The manifest of the dataset in `dir`: `None` when there is no readable
    /// `manifest.json`, an error when it does not parse.
    pub fn read(dir: &Path) -> Option<Result<Self, SynthError>> {
        let path = dir.join("manifest.json");
        let text = fs::read_to_string(&path).ok()?;
        Some(serde_json::from_str(&text).map_err(|source| SynthError::Json { path, source }))
    }
}

/// What a run did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DatasetRun {
    pub made: usize,
    pub skipped: usize,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io {
        path: path.to_owned(),
        source,
    }
}

/// The folder of sample `index`.
pub fn sample_dir(out: &Path, index: usize) -> PathBuf {
    out.join("samples").join(format!("{index:05}"))
}

/// Makes samples `0..trees` of `spec` under `out`, skipping finished ones. `progress` is
/// called once per sample made or skipped.
pub fn generate_dataset(
    spec: &SampleSpec,
    trees: usize,
    out: &Path,
    progress: &(dyn Fn() + Sync),
) -> Result<DatasetRun, SynthError> {
    spec.validate()?;
    if trees == 0 || trees > 1_000_000 {
        return Err(SynthError::InvalidSpec(format!(
            "trees = {trees}: must be 1–1000000"
        )));
    }
    let manifest = DatasetManifest {
        generator_version: GENERATOR_VERSION,
        trees,
        spec: spec.clone(),
    };
    let manifest_path = out.join("manifest.json");
    if let Some(old) = DatasetManifest::read(out) {
        let old = old?;
        // More trees with the same spec extend a dataset; anything else would mix datasets.
        if old.spec != manifest.spec || old.generator_version != GENERATOR_VERSION {
            return Err(SynthError::InvalidSpec(format!(
                "{} holds a dataset made with other settings; use a new folder",
                out.display()
            )));
        }
    } else if out.exists() && fs::read_dir(out).map_err(io_err(out))?.next().is_some() {
        return Err(SynthError::InvalidSpec(format!(
            "{} exists, is not empty and is not a treeon dataset",
            out.display()
        )));
    }
    let samples = out.join("samples");
    fs::create_dir_all(&samples).map_err(io_err(&samples))?;
    let text = serde_json::to_string_pretty(&manifest).map_err(|source| SynthError::Json {
        path: manifest_path.clone(),
        source,
    })?;
    fs::write(&manifest_path, text + "\n").map_err(io_err(&manifest_path))?;
    let species_path = out.join("species.json");
    let text =
        serde_json::to_string_pretty(&SPECIES.to_vec()).map_err(|source| SynthError::Json {
            path: species_path.clone(),
            source,
        })?;
    fs::write(&species_path, text + "\n").map_err(io_err(&species_path))?;

    let results: Vec<Result<bool, SynthError>> = (0..trees)
        .into_par_iter()
        .map(|i| {
            let dir = sample_dir(out, i);
            let done = dir.join("tree.json").is_file();
            if !done {
                let tmp = samples.join(format!(".{i:05}.partial-{}", std::process::id()));
                if tmp.exists() {
                    fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
                }
                fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
                let result = build_sample(spec, i, None).write(&tmp);
                if let Err(e) = result {
                    let _ = fs::remove_dir_all(&tmp);
                    return Err(e);
                }
                if dir.exists() {
                    fs::remove_dir_all(&dir).map_err(io_err(&dir))?; // an incomplete leftover
                }
                fs::rename(&tmp, &dir).map_err(io_err(&dir))?;
            }
            progress();
            Ok(!done)
        })
        .collect();
    let mut run = DatasetRun {
        made: 0,
        skipped: 0,
    };
    for r in results {
        if r? {
            run.made += 1;
        } else {
            run.skipped += 1;
        }
    }
    // Leftovers of killed runs (other process ids) are not samples.
    for entry in fs::read_dir(&samples).map_err(io_err(&samples))?.flatten() {
        if entry.file_name().to_string_lossy().starts_with('.') {
            let _ = fs::remove_dir_all(entry.path());
        }
    }
    Ok(run)
}

/// A contact sheet: per species one row of orthophoto (first sun), DSM and side view.
pub fn contact_sheet(spec: &SampleSpec, out: &Path) -> Result<(), SynthError> {
    let cell = 160u32;
    let mut sheet =
        RgbImage::from_pixel(cell * 3, cell * SPECIES.len() as u32, Rgb([255, 255, 255]));
    let rows: Vec<_> = (0..SPECIES.len())
        .into_par_iter()
        .map(|sp| {
            let s = build_sample(spec, sp, Some(sp));
            let ortho = image::imageops::resize(
                &s.orthos[0],
                cell,
                cell,
                image::imageops::FilterType::Triangle,
            );
            let dsm_rgb = RgbImage::from_fn(s.dsm_image.width(), s.dsm_image.height(), |x, y| {
                let v = s.dsm_image.get_pixel(x, y).0[0];
                Rgb([v, v, v])
            });
            let dsm =
                image::imageops::resize(&dsm_rgb, cell, cell, image::imageops::FilterType::Nearest);
            let side = side_view(&s.gt, &unit_cube_of(&s.gt), cell, 1);
            (ortho, dsm, side)
        })
        .collect();
    for (i, (ortho, dsm, side)) in rows.into_iter().enumerate() {
        let y = (i as u32 * cell) as i64;
        image::imageops::overlay(&mut sheet, &ortho, 0, y);
        image::imageops::overlay(&mut sheet, &dsm, cell as i64, y);
        image::imageops::overlay(&mut sheet, &side, 2 * cell as i64, y);
    }
    sheet.save(out).map_err(|e| SynthError::Io {
        path: out.to_owned(),
        source: std::io::Error::other(e),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    fn tiny() -> SampleSpec {
        SampleSpec {
            points: 800,
            dsm_points: 800,
            suns: 2,
            ..SampleSpec::default()
        }
    }

    #[test]
    fn resumable_and_byte_identical() {
        let tmp = tempfile::tempdir().unwrap();
        let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
        let count = AtomicUsize::new(0);
        let run = generate_dataset(&tiny(), 3, &a, &|| {
            count.fetch_add(1, Ordering::Relaxed);
        })
        .unwrap();
        assert_eq!(
            run,
            DatasetRun {
                made: 3,
                skipped: 0
            }
        );
        assert_eq!(count.load(Ordering::Relaxed), 3);
        // A sample removed (as if never finished) is made again, the rest skipped.
        fs::remove_dir_all(sample_dir(&a, 1)).unwrap();
        let run = generate_dataset(&tiny(), 4, &a, &|| {}).unwrap();
        assert_eq!(
            run,
            DatasetRun {
                made: 2,
                skipped: 2
            }
        );
        generate_dataset(&tiny(), 4, &b, &|| {}).unwrap();
        for i in 0..4 {
            for f in [
                "gt.las",
                "dsm_points.las",
                "ortho_01.png",
                "shadow_00.png",
                "dsm.tif",
                "dsm.png",
                "sil_045.png",
                "tree.json",
            ] {
                let (x, y) = (
                    fs::read(sample_dir(&a, i).join(f)).unwrap(),
                    fs::read(sample_dir(&b, i).join(f)).unwrap(),
                );
                assert!(x == y, "sample {i} {f} differs");
            }
        }
        // Other settings in the same folder are refused.
        let other = SampleSpec { suns: 3, ..tiny() };
        assert!(generate_dataset(&other, 4, &a, &|| {}).is_err());
    }

    #[test]
    fn unwritable_or_foreign_folders_are_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let foreign = tmp.path().join("f");
        fs::create_dir_all(&foreign).unwrap();
        fs::write(foreign.join("x.txt"), "mine").unwrap();
        assert!(generate_dataset(&tiny(), 1, &foreign, &|| {}).is_err());
        let file = tmp.path().join("file");
        fs::write(&file, "x").unwrap();
        let e = generate_dataset(&tiny(), 1, &file.join("sub"), &|| {}).unwrap_err();
        assert!(e.to_string().contains("file"), "{e}");
        assert!(
            generate_dataset(
                &SampleSpec { suns: 0, ..tiny() },
                1,
                &tmp.path().join("n"),
                &|| {}
            )
            .is_err()
        );
        assert!(!tmp.path().join("n").exists());
    }
}
