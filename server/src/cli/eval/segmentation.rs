//! `treeon segmentation-eval`: how well the segmentation finds trees, and how fast, on
//! synthetic regions with ground truth and on the real datasets in `shared/data/real`.
//! Prints markdown tables (docs/segmentation.md holds a run).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use treeon_server::LogFormat;
use treeon_synth::{Layout, RegionSpec, generate_region};
use treeon_tiles::dataset::Dataset;
use treeon_tiles::eval::{chm_from_points, match_nearest, read_las};
use treeon_tiles::raster::{RasterKind, RasterSource};
use treeon_tiles::segment::{SegmentationParams, segment};
use treeon_tiles::{DatasetConfig, TreeSelection, detect_trees};

use crate::cli::setup::init_logging;

/// Treetops closer than this are a match (the criterion).
const MATCH_M: f64 = 1.5;

#[derive(Default)]
struct Counts {
    truth: usize,
    detected: usize,
    matched: usize,
}

impl Counts {
    fn precision(&self) -> f64 {
        self.matched as f64 / self.detected.max(1) as f64
    }
    fn recall(&self) -> f64 {
        self.matched as f64 / self.truth.max(1) as f64
    }
    fn f1(&self) -> f64 {
        let (p, r) = (self.precision(), self.recall());
        if p + r == 0.0 {
            0.0
        } else {
            2.0 * p * r / (p + r)
        }
    }
    fn row(&self, name: &str) -> String {
        format!(
            "| {name} | {} | {} | {} | {:.3} | {:.3} | {:.3} |\n",
            self.truth,
            self.detected,
            self.matched,
            self.precision(),
            self.recall(),
            self.f1()
        )
    }
}

const HEADER: &str = "| set | true trees | detections | matched | precision | recall | F1 |\n|---|---|---|---|---|---|---|\n";

#[derive(clap::Args)]
pub struct SegmentationArgs {
    /// Folder for the generated regions (reused between runs).
    #[arg(long, default_value = "target/segmentation-eval")]
    work: PathBuf,
    /// Number of synthetic regions (seeds 1..=N).
    #[arg(long, default_value_t = 3)]
    regions: u64,
    /// The real datasets [default: $TREEON_REAL_DATA].
    #[arg(long)]
    real_data: Option<PathBuf>,
}

/// `treeon segmentation-eval`: prints the report.
pub fn run(args: SegmentationArgs) -> anyhow::Result<()> {
    init_logging(LogFormat::Text);
    let real = real_data_dir(args.real_data);
    print!("{}", report(&args.work, args.regions, real.as_deref())?);
    Ok(())
}

/// Runs every experiment; returns the report.
pub fn report(work: &Path, regions: u64, real: Option<&Path>) -> anyhow::Result<String> {
    let mut out = String::new();
    let params = SegmentationParams::default();
    writeln!(
        out,
        "Segmentation parameters: {params:?}; match distance {MATCH_M} m between treetops.\n"
    )?;

    synthetic(&mut out, work, regions)?;
    if let Some(real) = real {
        real_data(&mut out, real, &params)?;
    }
    speed(&mut out, work, &params)?;
    Ok(out)
}

/// Synthetic regions with ground truth: all trees, isolated trees, and the height and
/// crown-diameter errors of the matched isolated ones.
fn synthetic(out: &mut String, work: &Path, regions: u64) -> anyhow::Result<()> {
    let mut all = Counts::default();
    // Isolated trees: recall over the true isolated trees (found by any detection);
    // precision over the detections flagged isolated (what the service reconstructs by
    // default) that are real trees.
    let (mut iso_truth, mut iso_found, mut iso_flagged, mut iso_flagged_real) = (0, 0, 0, 0);
    let (mut dh, mut dd) = (Vec::new(), Vec::new());
    for seed in 1..=regions {
        let spec = RegionSpec {
            seed,
            ..RegionSpec::demo()
        };
        let region = generate_region(&spec, &work.join(format!("region-seed{seed}")))
            .with_context(|| format!("generating region seed {seed}"))?;
        let mut cfg = DatasetConfig::new("eval", &region.orthophoto, &region.dsm, &region.dtm);
        cfg.trees = TreeSelection::All;
        let ds = Dataset::open(cfg)?;
        let found = detect_trees(&ds, ds.bounds)?;
        let det: Vec<(f64, f64)> = found.iter().map(|t| (t.x, t.y)).collect();
        let truth: Vec<(f64, f64)> = region
            .trees
            .iter()
            .map(|t| (t.apex[0], t.apex[1]))
            .collect();
        let pairs = match_nearest(&det, &truth, MATCH_M);
        all.truth += truth.len();
        all.detected += det.len();
        all.matched += pairs.len();
        let true_iso: Vec<bool> = region
            .trees
            .iter()
            .map(|t| t.layout == Layout::Isolated)
            .collect();
        let n_iso = true_iso.iter().filter(|b| **b).count();
        iso_truth += n_iso;
        let flagged = found.iter().filter(|t| t.isolated).count();
        iso_flagged += flagged;
        let mut flagged_real = 0;
        for &(i, j, _) in &pairs {
            let (d, t) = (&found[i], &region.trees[j]);
            flagged_real += usize::from(d.isolated);
            if true_iso[j] {
                iso_found += 1;
                dh.push(d.height_m - t.height_m);
                dd.push(d.crown_diameter_m - 2.0 * t.crown_radius_m);
            }
        }
        iso_flagged_real += flagged_real;
        writeln!(
            out,
            "- region seed {seed}: {} trees ({n_iso} isolated), {} detections ({flagged} flagged isolated, {flagged_real} of them real trees)",
            truth.len(),
            det.len(),
        )?;
    }
    out.push_str(
        "\nSynthetic regions (500 m × 500 m, 90 trees each, `treeon-train region --seed S`):\n\n",
    );
    out.push_str(HEADER);
    out.push_str(&all.row("all trees"));
    let (p, r) = (
        iso_flagged_real as f64 / iso_flagged.max(1) as f64,
        iso_found as f64 / iso_truth.max(1) as f64,
    );
    let f = if p + r == 0.0 {
        0.0
    } else {
        2.0 * p * r / (p + r)
    };
    writeln!(
        out,
        "| isolated trees | {iso_truth} | {iso_flagged} flagged | {iso_found} found | {p:.3} | {r:.3} | {f:.3} |"
    )?;
    let stats = |v: &[f64]| {
        let n = v.len().max(1) as f64;
        let mean = v.iter().sum::<f64>() / n;
        let mae = v.iter().map(|x| x.abs()).sum::<f64>() / n;
        let rmse = (v.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
        (mean, mae, rmse)
    };
    let (hb, hm, hr) = stats(&dh);
    let (db, dm, dr) = stats(&dd);
    writeln!(
        out,
        "\nMatched isolated trees ({}): height error bias {hb:+.2} m, MAE {hm:.2} m, RMSE {hr:.2} m; \
         crown diameter (equal-area circle vs 2 × true crown radius) bias {db:+.2} m, MAE {dm:.2} m, RMSE {dr:.2} m.\n",
        dh.len()
    )?;

    Ok(())
}

/// The real datasets: mixedconifer against its LiDAR's tree tops, pycrown and kootenay as
/// detections per hectare.
fn real_data(out: &mut String, real: &Path, params: &SegmentationParams) -> anyhow::Result<()> {
    out.push_str("Real data (`TREEON_REAL_DATA`):\n\n");
    out.push_str(HEADER);
    let mut lines = String::new();
    // MixedConifer: CHM rasterised from the LiDAR (highest return per 0.5 m cell).
    let laz = real.join("mixedconifer/MixedConifer.laz");
    let (pts, ids) = read_las(&laz, Some("treeID")).with_context(|| laz.display().to_string())?;
    let ids = ids.expect("asked for treeID");
    let mut tops: std::collections::BTreeMap<u64, [f64; 3]> = std::collections::BTreeMap::new();
    for (p, id) in pts.iter().zip(&ids) {
        if id.is_finite() && *id > 0.0 && *id < 1e9 {
            let e = tops.entry(*id as u64).or_insert(*p);
            if p[2] > e[2] {
                *e = *p;
            }
        }
    }
    let truth: Vec<(f64, f64)> = tops
        .values()
        .filter(|p| p[2] >= params.min_height_m as f64)
        .map(|p| (p[0], p[1]))
        .collect();
    let chm = chm_from_points(&pts, 0.5);
    let segs = segment(&chm, params, 12.0);
    let det: Vec<(f64, f64)> = segs
        .iter()
        .map(|s| chm.cell_centre(s.apex.0, s.apex.1))
        .collect();
    let c = Counts {
        truth: truth.len(),
        detected: det.len(),
        matched: match_nearest(&det, &truth, MATCH_M).len(),
    };
    out.push_str(&c.row("mixedconifer (CHM 0.5 m from LiDAR, lidR treeID tops ≥ 2 m)"));
    let area_ha = chm.width as f64 * chm.height as f64 * 0.25 / 1e4;
    writeln!(
        lines,
        "- mixedconifer: {:.1} detections/ha over {area_ha:.2} ha ({} trees/ha in the truth)",
        det.len() as f64 / area_ha,
        (truth.len() as f64 / area_ha).round()
    )?;
    // CHM rasters without tree-level truth: detections per hectare.
    for (name, file) in [
        ("pycrown", "pycrown/CHM.tif"),
        ("kootenay", "kootenay/kootenayCHM.tif"),
    ] {
        let path = real.join(file);
        let r = RasterSource::open("CHM", &path, RasterKind::Heights)?;
        let g = r.read_heights(r.bounds())?.context("empty CHM")?;
        let valid = g.data.iter().filter(|v| v.is_finite()).count();
        let area_ha = valid as f64 * g.res_x * g.res_y / 1e4;
        let segs = segment(&g, params, 12.0);
        let iso_n = segs.iter().filter(|s| s.isolated).count();
        writeln!(
            lines,
            "- {name}: {} detections over {area_ha:.2} ha = {:.0}/ha ({iso_n} flagged isolated); no tree-level truth",
            segs.len(),
            segs.len() as f64 / area_ha
        )?;
    }
    out.push('\n');
    out.push_str(&lines);
    out.push('\n');

    Ok(())
}

/// Speed: segmentation of a 1 km² CHM at 1 m, and the whole detection.
fn speed(out: &mut String, work: &Path, params: &SegmentationParams) -> anyhow::Result<()> {
    let spec = RegionSpec {
        size_m: 1000.0,
        trees: 360,
        seed: 9,
        ..RegionSpec::demo()
    };
    let region = generate_region(&spec, &work.join("speed-1km"))?;
    let ds = Dataset::open(DatasetConfig::new(
        "speed",
        &region.orthophoto,
        &region.dsm,
        &region.dtm,
    ))?;
    let dsm = RasterSource::open("DSM", &region.dsm, RasterKind::Heights)?;
    let dtm = RasterSource::open("DTM", &region.dtm, RasterKind::Heights)?;
    let (mut s, t) = (
        dsm.read_heights(dsm.bounds())?.context("dsm")?,
        dtm.read_heights(dtm.bounds())?.context("dtm")?,
    );
    for (a, b) in s.data.iter_mut().zip(&t.data) {
        *a = (*a - b).max(0.0);
    }
    let runs = 5;
    let t0 = Instant::now();
    let mut n = 0;
    for _ in 0..runs {
        n = segment(&s, params, 12.0).len();
    }
    let seg_s = t0.elapsed().as_secs_f64() / runs as f64;
    let t1 = Instant::now();
    for _ in 0..runs {
        detect_trees(&ds, ds.bounds)?;
    }
    let all_s = t1.elapsed().as_secs_f64() / runs as f64;
    writeln!(
        out,
        "Speed (1 km² at 1 m, {} cells, {n} trees, mean of {runs} runs): segmentation {seg_s:.3} s/km²; \
         read DSM + DTM, CHM, segmentation, outlines {all_s:.3} s/km².",
        s.width * s.height
    )?;
    Ok(())
}

/// Where the real datasets are: the flag, else `TREEON_REAL_DATA`.
fn real_data_dir(flag: Option<PathBuf>) -> Option<PathBuf> {
    flag.or_else(|| std::env::var_os("TREEON_REAL_DATA").map(PathBuf::from))
        .filter(|p| p.is_dir())
}
