//! `treeon quality-eval`: every tree of a dataset reconstructed as tiles reconstruct it,
//! checked against its own inputs with the label-free measures of
//! [`treeon_model::quality`] (top-view IoU with the segmented crown, points above the
//! measured surface, top-view colour against the orthophoto, the radius profile's slope),
//! and a contact sheet (orthophoto crop | side view | top view) to look at them. With an
//! airborne survey of the same ground (`--lidar`), each cloud is also compared with the
//! survey's points of its crown ([`quality::against_survey`]), and the sheet gains the
//! survey's side view.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use image::{Rgb, RgbImage};
use treeon_model::local::ImageFrame;
use treeon_model::{HeightPatch, InferenceSettings, Reconstructor, TreeCloud, TreeInput, quality};
use treeon_server::LogFormat;
use treeon_tiles::{Dataset, DatasetConfig, TileTree, TreeSelection};

use crate::cli::setup::init_logging;

#[derive(clap::Args, Debug, Clone)]
pub struct QualityArgs {
    /// The orthophoto (8-bit RGB).
    #[arg(long)]
    pub orthophoto: PathBuf,
    /// A canopy height model (heights above ground).
    #[arg(long)]
    pub chm: PathBuf,
    /// The network's weights [default: the geometric stand-in].
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// The observed surface per selected point [default: the engine's, as served].
    #[arg(long)]
    pub observed_surface: Option<f32>,
    /// Spread the top-K over CELLS³ cells, among the queries at least MIN_P probable
    /// (CELLS,MIN_P; 0: the plain top-K) [default: as served: the --model folder's
    /// inference.json, else the engine's].
    #[arg(long, value_delimiter = ',')]
    pub spread: Option<Vec<f32>>,
    /// Lower the spread's MIN_P in steps of 0.1, down to LOWEST, while the cloud covers
    /// under TARGET of the crown's cells seen from above (TARGET,LOWEST; 0: off)
    /// [default: as served: the --model folder's inference.json, else the engine's].
    #[arg(long, value_delimiter = ',')]
    pub crown_cover: Option<Vec<f32>>,
    /// Queries under the measured surface per tree: N spread over the crown's cells, up
    /// to DEPTH_M metres under each cell's height (N,DEPTH_M; 0: none) [default: as served: the
    /// --model folder's inference.json, else the engine's].
    #[arg(long, value_delimiter = ',')]
    pub surface_queries: Option<Vec<f32>>,
    /// Queries along the stem per tree: N in a cylinder of RADIUS_M about the crown's
    /// centre, and each 0.5 m under the cloud's lowest point keeps its most probable ones
    /// (N,RADIUS_M; 0: none) [default: as served: the
    /// --model folder's inference.json, else the engine's].
    #[arg(long, value_delimiter = ',')]
    pub stem_queries: Option<Vec<f32>>,
    /// Ask the network only in query cells that can hold a point the height envelope
    /// admits (true/false) [default: as served: the --model folder's inference.json, else
    /// the engine's].
    #[arg(long)]
    pub envelope_queries: Option<bool>,
    /// Draw the bare trunk under the crown as a straight trunk of the stem diameter
    /// allometry gives the tree's size (true/false) [default: as served: the --model
    /// folder's inference.json, else the engine's].
    #[arg(long)]
    pub trunk: Option<bool>,
    /// Average the network's answers over this many views of each tree, turned and
    /// mirrored about the vertical (1, 2, 4 or 8; 1: the tree as it is) [default: the weights
    /// folder's inference.json, else the engine's].
    #[arg(long)]
    pub symmetries: Option<usize>,
    /// Every segmented tree, or only the isolated ones.
    #[arg(long, value_enum, default_value = "all")]
    pub trees: Selection,
    /// Largest crown radius expected, metres (the dataset setting `max_crown_radius_m`).
    #[arg(long, default_value_t = 12.0)]
    pub max_crown_radius: f64,
    /// Output folder: trees.csv, summary.md, contact-sheet.png.
    #[arg(long)]
    pub out: PathBuf,
    /// Trees on the contact sheet (the tallest isolated ones first).
    #[arg(long, default_value_t = 12)]
    pub sheet: usize,
    /// The trees on the contact sheet instead, by their id in trees.csv, in this order
    /// (to look at the trees a setting changes).
    #[arg(long, value_delimiter = ',')]
    pub sheet_trees: Vec<u64>,
    /// Also write each tree's cloud as `DIR/<id>.las` (the id of trees.csv): ground metres
    /// about the tree's position (trees.csv's x, y), z above the ground, with colours.
    #[arg(long)]
    pub save_clouds: Option<PathBuf>,
    /// An airborne survey (LAS/LAZ) of the same ground, in the rasters' CRS (a file that
    /// names another one is refused; one that names none is taken to be in it), z in metres
    /// above ground as the CHM: each cloud is compared with the survey's points in its crown.
    #[arg(long)]
    pub lidar: Option<PathBuf>,
    /// The survey comparison looks at the crown above this share of the tree's height (the
    /// part an airborne survey sees, without the understorey).
    #[arg(long, default_value_t = 0.5)]
    pub lidar_floor: f64,
    /// A survey point counts as covered with a cloud point this near, metres.
    #[arg(long, default_value_t = 1.0)]
    pub lidar_cover: f32,
}

#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Selection {
    All,
    Isolated,
}

/// One tree's measures.
struct Row {
    tree: TileTree,
    points: usize,
    top_iou: f64,
    above_share: f64,
    /// The cloud's top under the measured surface ([`quality::top_depth`]), metres.
    top_depth: f64,
    /// The cloud's lowest point above the ground, metres: a tree stands on the ground.
    base: f64,
    delta_e_top: f64,
    profile_slope: f64,
    /// The slope of the crown alone, above its bare trunk ([`quality::crown_profile_slope`]).
    crown_slope: f64,
    /// The crown's shape in the height model ([`quality::surface_profile`]).
    surface: [f32; quality::PROFILE_BINS],
    /// Against the survey, with `--lidar`.
    survey: Option<quality::SurveyMeasures>,
}

fn model(args: &QualityArgs) -> anyhow::Result<Box<dyn Reconstructor>> {
    Ok(match &args.model {
        None => Box::new(treeon_model::GeometricStandIn::default()),
        Some(dir) => {
            let (device, label) = treeon_model::choose_device(treeon_model::BackendChoice::Cpu)?;
            let mut net = treeon_model::NetworkReconstructor::load(dir, device, label)
                .with_context(|| format!("loading the network from {}", dir.display()))?;
            let flags = InferenceSettings {
                spread: args.spread.clone(),
                crown_cover: args.crown_cover.clone(),
                surface_queries: args.surface_queries.clone(),
                stem_queries: args.stem_queries.clone(),
                envelope_queries: args.envelope_queries,
                trunk: args.trunk,
                symmetries: args.symmetries,
                ..Default::default()
            };
            let mut params = flags
                .apply(net.params())
                .map_err(|e| anyhow::anyhow!(e.as_flag()))?;
            if let Some(f) = args.observed_surface {
                params.surface_fraction = f;
            }
            net.set_params(params);
            Box::new(net)
        }
    })
}

/// `treeon quality-eval`: prints the summary.
pub fn run(args: &QualityArgs) -> anyhow::Result<()> {
    init_logging(LogFormat::Text);
    print!("{}", evaluate(args)?);
    Ok(())
}

/// Runs the evaluation; returns the summary (also written to `OUT/summary.md`).
fn evaluate(args: &QualityArgs) -> anyhow::Result<String> {
    anyhow::ensure!(
        (0.0..1.0).contains(&args.lidar_floor) && args.lidar_cover > 0.0,
        "--lidar-floor must be in [0, 1) and --lidar-cover positive"
    );
    // The survey first: a bad file fails before the reconstructions.
    let survey = match &args.lidar {
        Some(path) => Some(Survey::read(path)?),
        None => None,
    };
    let mut config = DatasetConfig::new("quality", &args.orthophoto, &args.chm, &args.chm);
    config.dsm = None;
    config.dtm = None;
    config.chm = Some(args.chm.clone());
    config.max_crown_radius_m = args.max_crown_radius;
    config.trees = match args.trees {
        Selection::All => TreeSelection::All,
        Selection::Isolated => TreeSelection::Isolated,
    };
    let ds = Dataset::open(config).context("opening the rasters")?;
    if let Some(path) = &args.lidar {
        check_survey_crs(path, &ds)?;
    }
    let model = model(args)?;
    let inputs = treeon_tiles::area_inputs(&ds, ds.bounds, model.as_ref())?;
    anyhow::ensure!(
        !inputs.is_empty(),
        "no trees found in {}",
        args.chm.display()
    );
    // The sheet's trees first: an id that is no tree's fails before the reconstructions.
    let trees: Vec<&TileTree> = inputs.iter().map(|(tree, _)| tree).collect();
    let order = sheet_order(&trees, args)?;
    let batch: Vec<TreeInput> = inputs.iter().map(|(_, i)| i.clone()).collect();
    let clouds = model.reconstruct(&batch)?;
    let crowns: Vec<Vec<[f32; 3]>> = match &survey {
        Some(s) => inputs.iter().map(|(tree, _)| s.crown(tree)).collect(),
        None => Vec::new(),
    };
    let rows: Vec<Row> = inputs
        .iter()
        .zip(&clouds)
        .enumerate()
        .map(|(k, ((tree, input), cloud))| {
            let mut row = measure(tree, input, cloud);
            row.survey = crowns.get(k).map(|pts| {
                let floor = (args.lidar_floor * tree.height_m) as f32;
                quality::against_survey(&cloud.positions, pts, [0.0, 0.0], floor, args.lidar_cover)
            });
            row
        })
        .collect();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    if let Some(dir) = &args.save_clouds {
        save_clouds(dir, &rows, &clouds)?;
    }
    std::fs::write(args.out.join("trees.csv"), csv(&rows))?;
    let summary = summary(&rows, &model.info().key());
    std::fs::write(args.out.join("summary.md"), &summary)?;
    let picked: Vec<(&TreeInput, &TreeCloud, Option<TreeCloud>)> = order
        .iter()
        .map(|&i| {
            let seen = crowns.get(i).map(|pts| survey_cloud(pts));
            (&inputs[i].1, &clouds[i], seen)
        })
        .collect();
    contact_sheet(&picked)
        .save(args.out.join("contact-sheet.png"))
        .context("writing the contact sheet")?;
    Ok(summary)
}

/// `--save-clouds`: one LAS file per tree, in the tree's own frame.
fn save_clouds(dir: &std::path::Path, rows: &[Row], clouds: &[TreeCloud]) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for (row, cloud) in rows.iter().zip(clouds) {
        let path = dir.join(format!("{}.las", row.tree.id));
        treeon_synth::sample::write_coloured_las(&path, &cloud.positions, &cloud.colours)?;
    }
    Ok(())
}

/// The sheet's trees: those `--sheet-trees` names, else the tallest isolated trees first,
/// then the tallest others.
fn sheet_order(trees: &[&TileTree], args: &QualityArgs) -> anyhow::Result<Vec<usize>> {
    if !args.sheet_trees.is_empty() {
        return args
            .sheet_trees
            .iter()
            .map(|id| {
                trees.iter().position(|t| t.id == *id).ok_or_else(|| {
                    anyhow::anyhow!(
                        "--sheet-trees: no segmented tree has id {id} (the ids of trees.csv)"
                    )
                })
            })
            .collect();
    }
    let mut order: Vec<usize> = (0..trees.len()).collect();
    order.sort_by(|&a, &b| {
        let (ta, tb) = (trees[a], trees[b]);
        tb.isolated
            .cmp(&ta.isolated)
            .then(tb.height_m.total_cmp(&ta.height_m))
    });
    order.truncate(args.sheet);
    Ok(order)
}

fn measure(tree: &TileTree, input: &TreeInput, cloud: &TreeCloud) -> Row {
    let p = &cloud.positions;
    let frame = ImageFrame::centred(input.ortho_half_extent_m);
    let delta_e_top = quality::top_view_delta_e(p, &cloud.colours, &input.ortho, frame, &input.chm);
    Row {
        tree: tree.clone(),
        points: p.len(),
        top_iou: quality::top_view_iou(p, &input.chm),
        above_share: quality::above_surface_share(p, &input.chm, 0.5),
        top_depth: quality::top_depth(p, &input.chm),
        base: p.iter().map(|q| f64::from(q[2])).fold(f64::NAN, f64::min),
        delta_e_top,
        profile_slope: quality::upper_profile_slope(&quality::radius_profile(p, [0.0, 0.0])),
        crown_slope: quality::crown_profile_slope(p, [0.0, 0.0]),
        surface: quality::surface_profile(&input.chm, [0.0, 0.0]),
        survey: None,
    }
}

/// A survey in another horizontal CRS than the rasters would be compared with the wrong
/// crowns: refused, naming both. One that names no CRS is taken to be in the rasters'.
fn check_survey_crs(path: &std::path::Path, ds: &Dataset) -> anyhow::Result<()> {
    use treeon_tiles::eval::LasCrsMatch;
    match treeon_tiles::eval::las_crs_match(path, ds)
        .with_context(|| format!("reading the survey {}", path.display()))?
    {
        LasCrsMatch::Same => Ok(()),
        LasCrsMatch::Unnamed => {
            tracing::warn!(survey = %path.display(), crs = %ds.crs_name, "the survey names no CRS: taken to be the rasters'");
            Ok(())
        }
        LasCrsMatch::Other(name) => anyhow::bail!(
            "{}: the survey is in {name}, the rasters in {}: reproject it to the rasters' CRS",
            path.display(),
            ds.crs_name
        ),
    }
}

/// An airborne survey's points, bucketed in square cells of the CRS for the crown lookups:
/// cells sized so that a survey spread evenly holds about 16 points in each, whatever the
/// CRS's unit (a metre, a foot or a degree).
struct Survey {
    points: Vec<[f64; 3]>,
    cell: f64,
    cells: std::collections::HashMap<(i64, i64), Vec<u32>>,
}

impl Survey {
    fn read(path: &std::path::Path) -> anyhow::Result<Self> {
        let (points, _) = treeon_tiles::eval::read_las(path, None)
            .with_context(|| format!("reading the survey {}", path.display()))?;
        anyhow::ensure!(!points.is_empty(), "{}: no points", path.display());
        Ok(Self::of(points))
    }

    fn of(points: Vec<[f64; 3]>) -> Self {
        // The extent between the 1st and 99th percentiles: a few stray points far out do
        // not make the cells huge.
        let spread = |axis: usize| {
            let mut v: Vec<f64> = points.iter().map(|p| p[axis]).collect();
            let (lo, hi) = (v.len() / 100, (v.len() * 99 / 100).min(v.len() - 1));
            let a = *v.select_nth_unstable_by(lo, f64::total_cmp).1;
            let b = *v.select_nth_unstable_by(hi, f64::total_cmp).1;
            b - a
        };
        let extent = spread(0).max(spread(1));
        let cell = extent / (points.len() as f64 * 0.98 / 16.0).sqrt().max(1.0);
        let cell = if cell > 0.0 { cell } else { 1.0 };
        let mut cells: std::collections::HashMap<(i64, i64), Vec<u32>> = Default::default();
        for (i, p) in points.iter().enumerate() {
            cells
                .entry(Self::key(p[0], p[1], cell))
                .or_default()
                .push(i as u32);
        }
        Self {
            points,
            cell,
            cells,
        }
    }

    fn key(x: f64, y: f64, cell: f64) -> (i64, i64) {
        ((x / cell).floor() as i64, (y / cell).floor() as i64)
    }

    /// The survey's points inside the tree's crown outline, in its cloud's frame (metres
    /// from the apex, z above ground).
    fn crown(&self, tree: &TileTree) -> Vec<[f32; 3]> {
        use geo::{BoundingRect, Contains};
        let Some(rect) = tree.crown.bounding_rect() else {
            return Vec::new();
        };
        let (lo, hi) = (
            Self::key(rect.min().x, rect.min().y, self.cell),
            Self::key(rect.max().x, rect.max().y, self.cell),
        );
        let mut out = Vec::new();
        for cx in lo.0..=hi.0 {
            for cy in lo.1..=hi.1 {
                for &i in self.cells.get(&(cx, cy)).into_iter().flatten() {
                    let p = self.points[i as usize];
                    if tree.crown.contains(&geo::Point::new(p[0], p[1])) {
                        out.push([
                            ((p[0] - tree.x) / tree.scale) as f32,
                            ((p[1] - tree.y) / tree.scale) as f32,
                            (p[2] - tree.ground_z) as f32,
                        ]);
                    }
                }
            }
        }
        out
    }
}

/// The survey's crown points as a cloud for the contact sheet, in one slate colour.
fn survey_cloud(points: &[[f32; 3]]) -> TreeCloud {
    TreeCloud {
        id: 0,
        positions: points.to_vec(),
        colours: vec![[70, 80, 110]; points.len()],
        normals: vec![[0.0, 0.0, 1.0]; points.len()],
    }
}

fn csv(rows: &[Row]) -> String {
    let mut s = String::from(
        "id,x,y,height_m,crown_diameter_m,isolated,points,top_iou,above_share,delta_e_top,profile_slope,top_depth_m,base_m,crown_slope",
    );
    let surveyed = rows.iter().any(|r| r.survey.is_some());
    if surveyed {
        s.push_str(",lidar_points,lidar_profile_r,lidar_radius_bias,lidar_top_m,lidar_cover");
    }
    s.push('\n');
    for r in rows {
        let _ = write!(
            s,
            "{},{:.2},{:.2},{:.2},{:.2},{},{},{:.4},{:.4},{:.3},{:.4},{:.3},{:.2},{:.4}",
            r.tree.id,
            r.tree.x,
            r.tree.y,
            r.tree.height_m,
            r.tree.crown_diameter_m,
            r.tree.isolated,
            r.points,
            r.top_iou,
            r.above_share,
            r.delta_e_top,
            r.profile_slope,
            r.top_depth,
            r.base,
            r.crown_slope
        );
        if let Some(m) = r.survey {
            let _ = write!(
                s,
                ",{},{:.4},{:.4},{:.2},{:.4}",
                m.points, m.profile_r, m.radius_bias, m.top_m, m.cover
            );
        }
        s.push('\n');
    }
    s
}

fn summary(rows: &[Row], model: &str) -> String {
    let mut s = format!(
        "model {model}\n\n| trees | n | top-view IoU (median) | points > 0.5 m above the DSM | ΔE00 top view vs orthophoto (median) | profile narrows upwards | crown above its bare trunk narrows upwards | top under the DSM (median) | stands on the ground (lowest point ≤ 0.5 m) | lowest point (median) |\n|---|---|---|---|---|---|---|---|---|---|\n"
    );
    for (label, keep) in [("all", false), ("isolated", true)] {
        let of: Vec<&Row> = rows.iter().filter(|r| !keep || r.tree.isolated).collect();
        if of.is_empty() {
            continue;
        }
        let points: usize = of.iter().map(|r| r.points).sum();
        let above: f64 = of
            .iter()
            .map(|r| r.above_share * r.points as f64)
            .sum::<f64>()
            / points.max(1) as f64;
        let narrowing = of.iter().filter(|r| r.profile_slope < 0.0).count();
        let crown_narrowing = of.iter().filter(|r| r.crown_slope < 0.0).count();
        let standing = of.iter().filter(|r| r.base <= 0.5).count();
        let _ = writeln!(
            s,
            "| {label} | {} | {:.3} | {:.2} % | {:.2} | {} of {} ({:.0} %) | {} of {} ({:.0} %) | {:.2} m | {} of {} ({:.0} %) | {:.2} m |",
            of.len(),
            quality::median(of.iter().map(|r| r.top_iou)),
            100.0 * above,
            quality::median(of.iter().map(|r| r.delta_e_top)),
            narrowing,
            of.len(),
            100.0 * narrowing as f64 / of.len() as f64,
            crown_narrowing,
            of.len(),
            100.0 * crown_narrowing as f64 / of.len() as f64,
            quality::median(of.iter().map(|r| r.top_depth)),
            standing,
            of.len(),
            100.0 * standing as f64 / of.len() as f64,
            quality::median(of.iter().map(|r| r.base))
        );
    }
    if rows.iter().any(|r| r.survey.is_some()) {
        s.push_str(
            "\nAgainst the airborne survey (`quality::against_survey`, medians over the trees with \
             survey points above the floor): the crown above the floor, cloud against survey.\n\n\
             | trees | n | radius-profile r | crown-radius bias | top, cloud − survey | survey points covered |\n\
             |---|---|---|---|---|---|\n",
        );
        for (label, keep) in [("all", false), ("isolated", true)] {
            let of: Vec<quality::SurveyMeasures> = rows
                .iter()
                .filter(|r| !keep || r.tree.isolated)
                .filter_map(|r| r.survey)
                .filter(|m| m.cover.is_finite())
                .collect();
            if of.is_empty() {
                continue;
            }
            let _ = writeln!(
                s,
                "| {label} | {} | {:.3} | {:+.1} % | {:+.2} m | {:.1} % |",
                of.len(),
                quality::median(of.iter().map(|m| m.profile_r)),
                100.0 * quality::median(of.iter().map(|m| m.radius_bias)),
                quality::median(of.iter().map(|m| m.top_m)),
                100.0 * quality::median(of.iter().map(|m| m.cover)),
            );
        }
    }
    s.push_str(
        "\nThe crowns in the height model (`quality::surface_profile`, medians): the radius of the \
         crown cells at least as high as 5, 15, …, 95 % of the top, over the crown's radius.\n\n\
         | trees | surface profile |\n|---|---|\n",
    );
    for (label, keep) in [("all", false), ("isolated", true)] {
        let of: Vec<&[f32; quality::PROFILE_BINS]> = rows
            .iter()
            .filter(|r| !keep || r.tree.isolated)
            .map(|r| &r.surface)
            .collect();
        if !of.is_empty() {
            let m = quality::median_profile(of);
            let _ = writeln!(s, "| {label} | {} |", quality::profile_text(&m));
        }
    }
    s
}

/// Side of each panel of the contact sheet, pixels.
const PANEL: u32 = 200;

/// One row per tree: the orthophoto crop, a side view (looking north) with the measured
/// surface's silhouette in grey, the survey's side view where there is one, and the top view
/// with the crown's cells outlined.
fn contact_sheet(trees: &[(&TreeInput, &TreeCloud, Option<TreeCloud>)]) -> RgbImage {
    let gap = 6;
    let panels = if trees.iter().any(|t| t.2.is_some()) {
        4
    } else {
        3
    };
    let mut sheet = RgbImage::from_pixel(
        panels * PANEL + (panels + 1) * gap,
        trees.len().max(1) as u32 * (PANEL + gap) + gap,
        Rgb([255, 255, 255]),
    );
    for (k, (input, cloud, seen)) in trees.iter().enumerate() {
        let y0 = gap + k as u32 * (PANEL + gap);
        // The orthophoto around the apex at the views' scale (the crop is centred on it).
        let (w, _) = input.ortho.dimensions();
        let px_per_m = w as f32 / (2.0 * input.ortho_half_extent_m);
        let side = ((view_extent(input) * px_per_m).round() as u32).clamp(1, w);
        let zoomed =
            image::imageops::crop_imm(&input.ortho, (w - side) / 2, (w - side) / 2, side, side)
                .to_image();
        let crop =
            image::imageops::resize(&zoomed, PANEL, PANEL, image::imageops::FilterType::Triangle);
        let at = |panel: u32| (gap + panel * (gap + PANEL)) as i64;
        image::imageops::overlay(&mut sheet, &crop, at(0), y0 as i64);
        image::imageops::overlay(&mut sheet, &side_view(input, cloud), at(1), y0 as i64);
        if let Some(seen) = seen {
            image::imageops::overlay(&mut sheet, &side_view(input, seen), at(2), y0 as i64);
        }
        let top = top_view(input, cloud);
        image::imageops::overlay(&mut sheet, &top, at(panels - 1), y0 as i64);
    }
    sheet
}

/// The side of the ground the panels show, metres: the tree with some room around it.
fn view_extent(input: &TreeInput) -> f32 {
    (1.3 * input.height_m.max(2.0 * input.crown_radius_m + 2.0))
        .min(2.0 * input.ortho_half_extent_m)
}

/// Metres per pixel of the panels (all three share it).
fn scale(input: &TreeInput) -> f32 {
    view_extent(input) / PANEL as f32
}

fn put(img: &mut RgbImage, u: f32, v: f32, c: [u8; 3]) {
    let (u, v) = (u.round() as i64, v.round() as i64);
    for (du, dv) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
        let (x, y) = (u + du, v + dv);
        if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
            img.put_pixel(x as u32, y as u32, Rgb(c));
        }
    }
}

fn side_view(input: &TreeInput, cloud: &TreeCloud) -> RgbImage {
    let mut img = RgbImage::from_pixel(PANEL, PANEL, Rgb([235, 240, 245]));
    let s = scale(input);
    let ground = PANEL as f32 - 0.1 * PANEL as f32;
    let u = |x: f32| PANEL as f32 * 0.5 + x / s;
    surface_silhouette(&mut img, &input.chm, s, ground);
    // Far (north) points first, so the nearer ones cover them.
    let mut order: Vec<usize> = (0..cloud.len()).collect();
    order.sort_by(|&a, &b| cloud.positions[b][1].total_cmp(&cloud.positions[a][1]));
    for i in order {
        let p = cloud.positions[i];
        put(&mut img, u(p[0]), ground - p[2] / s, cloud.colours[i]);
    }
    for x in 0..PANEL {
        img.put_pixel(x, ground as u32 + 1, Rgb([120, 100, 80]));
    }
    img
}

/// The highest measured crown cell over each column of the side view, in grey.
fn surface_silhouette(img: &mut RgbImage, chm: &HeightPatch, s: f32, ground: f32) {
    for col in 0..chm.width {
        let top = (0..chm.height)
            .filter(|&r| chm.crown[r * chm.width + col])
            .map(|r| chm.heights[r * chm.width + col])
            .fold(f32::NAN, f32::max);
        if !top.is_finite() {
            continue;
        }
        let [cx, _] = chm.cell_centre(col, 0);
        let (x0, x1) = (cx - 0.5 * chm.cell_m, cx + 0.5 * chm.cell_m);
        let v = ground - top / s;
        let mut u = PANEL as f32 * 0.5 + x0 / s;
        while u <= PANEL as f32 * 0.5 + x1 / s {
            put(img, u, v, [150, 150, 150]);
            u += 1.0;
        }
    }
}

fn top_view(input: &TreeInput, cloud: &TreeCloud) -> RgbImage {
    let mut img = RgbImage::from_pixel(PANEL, PANEL, Rgb([235, 240, 245]));
    let s = scale(input);
    let at = |x: f32, y: f32| (PANEL as f32 * 0.5 + x / s, PANEL as f32 * 0.5 - y / s);
    // Lowest first, so the top of the crown shows.
    let mut order: Vec<usize> = (0..cloud.len()).collect();
    order.sort_by(|&a, &b| cloud.positions[a][2].total_cmp(&cloud.positions[b][2]));
    for i in order {
        let p = cloud.positions[i];
        let (u, v) = at(p[0], p[1]);
        put(&mut img, u, v, cloud.colours[i]);
    }
    // The crown's cells: their outline in red.
    let chm = &input.chm;
    let crown = |c: i64, r: i64| {
        c >= 0
            && r >= 0
            && (c as usize) < chm.width
            && (r as usize) < chm.height
            && chm.crown[r as usize * chm.width + c as usize]
    };
    for r in 0..chm.height as i64 {
        for c in 0..chm.width as i64 {
            if !crown(c, r) {
                continue;
            }
            let [cx, cy] = chm.cell_centre(c as usize, r as usize);
            let h = 0.5 * chm.cell_m;
            let steps = (chm.cell_m / s).ceil().max(1.0) as usize;
            for (dc, dr, horizontal, fixed) in [
                (0, -1, true, cy + h),
                (0, 1, true, cy - h),
                (-1, 0, false, cx - h),
                (1, 0, false, cx + h),
            ] {
                if crown(c + dc, r + dr) {
                    continue;
                }
                for k in 0..=steps {
                    let t = -h + chm.cell_m * k as f32 / steps as f32;
                    let (x, y) = if horizontal {
                        (cx + t, fixed)
                    } else {
                        (fixed, cy + t)
                    };
                    let (u, v) = at(x, y);
                    put(&mut img, u, v, [220, 30, 30]);
                }
            }
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The buckets follow the survey's spacing, not the CRS's unit: a survey in degrees
    /// (where a 1-unit cell would hold all of it) is cut as finely as one in metres.
    #[test]
    fn survey_buckets_hold_a_few_points_in_any_crs_unit() {
        for spacing in [0.5, 5e-6] {
            let points: Vec<[f64; 3]> = (0..100)
                .flat_map(|i| {
                    (0..100).map(move |j| {
                        [170.0 + i as f64 * spacing, -43.0 + j as f64 * spacing, 10.0]
                    })
                })
                .collect();
            let mut points = points;
            // A stray point far out does not change the cells.
            points.push([0.0, 0.0, 0.0]);
            let s = Survey::of(points);
            let per_cell = s.points.len() as f64 / s.cells.len() as f64;
            assert!((8.0..=32.0).contains(&per_cell), "{spacing}: {per_cell}");
        }
    }
}
