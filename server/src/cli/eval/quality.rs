//! `treeon quality-eval`: every tree of a dataset reconstructed as tiles reconstruct it,
//! checked against its own inputs with the label-free measures of
//! [`treeon_model::quality`] (top-view IoU with the segmented crown, points above the
//! measured surface, top-view colour against the orthophoto, the radius profile's slope),
//! and a contact sheet (orthophoto crop | side view | top view) to look at them.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use image::{Rgb, RgbImage};
use treeon_model::local::ImageFrame;
use treeon_model::{HeightPatch, InferenceParams, Reconstructor, TreeCloud, TreeInput, quality};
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
    /// (CELLS,MIN_P; 0: the plain top-K) [default: the engine's, as served].
    #[arg(long, value_delimiter = ',')]
    pub spread: Option<Vec<f32>>,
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
    delta_e_top: f64,
    profile_slope: f64,
    /// The crown's shape in the height model ([`quality::surface_profile`]).
    surface: [f32; quality::PROFILE_BINS],
}

fn model(args: &QualityArgs) -> anyhow::Result<Box<dyn Reconstructor>> {
    Ok(match &args.model {
        None => Box::new(treeon_model::GeometricStandIn::default()),
        Some(dir) => {
            let (device, label) = treeon_model::choose_device(treeon_model::BackendChoice::Cpu)?;
            let weights = treeon_model::network::load_weights(dir, &device)
                .with_context(|| format!("loading the network from {}", dir.display()))?;
            let mut net = treeon_model::NetworkReconstructor::new(weights, device, label);
            let mut params = net.params().clone();
            if let Some(f) = args.observed_surface {
                params.surface_fraction = f;
            }
            if let Some(v) = &args.spread {
                params.spread =
                    InferenceParams::spread_from(v).context(InferenceParams::SPREAD_FORM)?;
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
    let model = model(args)?;
    let inputs = treeon_tiles::area_inputs(&ds, ds.bounds, model.as_ref())?;
    anyhow::ensure!(
        !inputs.is_empty(),
        "no trees found in {}",
        args.chm.display()
    );
    let batch: Vec<TreeInput> = inputs.iter().map(|(_, i)| i.clone()).collect();
    let clouds = model.reconstruct(&batch)?;
    let rows: Vec<Row> = inputs
        .iter()
        .zip(&clouds)
        .map(|((tree, input), cloud)| measure(tree, input, cloud))
        .collect();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    std::fs::write(args.out.join("trees.csv"), csv(&rows))?;
    let summary = summary(&rows, &model.info().key());
    std::fs::write(args.out.join("summary.md"), &summary)?;
    // The sheet: the tallest isolated trees first, then the tallest others.
    let mut order: Vec<usize> = (0..rows.len()).collect();
    order.sort_by(|&a, &b| {
        let (ta, tb) = (&rows[a].tree, &rows[b].tree);
        tb.isolated
            .cmp(&ta.isolated)
            .then(tb.height_m.total_cmp(&ta.height_m))
    });
    order.truncate(args.sheet);
    let picked: Vec<(&TreeInput, &TreeCloud)> =
        order.iter().map(|&i| (&inputs[i].1, &clouds[i])).collect();
    contact_sheet(&picked)
        .save(args.out.join("contact-sheet.png"))
        .context("writing the contact sheet")?;
    Ok(summary)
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
        delta_e_top,
        profile_slope: quality::upper_profile_slope(&quality::radius_profile(p, [0.0, 0.0])),
        surface: quality::surface_profile(&input.chm, [0.0, 0.0]),
    }
}

fn csv(rows: &[Row]) -> String {
    let mut s = String::from(
        "id,x,y,height_m,crown_diameter_m,isolated,points,top_iou,above_share,delta_e_top,profile_slope\n",
    );
    for r in rows {
        let _ = writeln!(
            s,
            "{},{:.2},{:.2},{:.2},{:.2},{},{},{:.4},{:.4},{:.3},{:.4}",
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
            r.profile_slope
        );
    }
    s
}

fn summary(rows: &[Row], model: &str) -> String {
    let mut s = format!(
        "model {model}\n\n| trees | n | top-view IoU (median) | points > 0.5 m above the DSM | ΔE00 top view vs orthophoto (median) | profile narrows upwards |\n|---|---|---|---|---|---|\n"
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
        let _ = writeln!(
            s,
            "| {label} | {} | {:.3} | {:.2} % | {:.2} | {} of {} ({:.0} %) |",
            of.len(),
            quality::median(of.iter().map(|r| r.top_iou)),
            100.0 * above,
            quality::median(of.iter().map(|r| r.delta_e_top)),
            narrowing,
            of.len(),
            100.0 * narrowing as f64 / of.len() as f64
        );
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
/// surface's silhouette in grey, and the top view with the crown's cells outlined.
fn contact_sheet(trees: &[(&TreeInput, &TreeCloud)]) -> RgbImage {
    let gap = 6;
    let mut sheet = RgbImage::from_pixel(
        3 * PANEL + 4 * gap,
        trees.len().max(1) as u32 * (PANEL + gap) + gap,
        Rgb([255, 255, 255]),
    );
    for (k, (input, cloud)) in trees.iter().enumerate() {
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
        image::imageops::overlay(&mut sheet, &crop, gap as i64, y0 as i64);
        let side = side_view(input, cloud);
        image::imageops::overlay(&mut sheet, &side, (2 * gap + PANEL) as i64, y0 as i64);
        let top = top_view(input, cloud);
        image::imageops::overlay(&mut sheet, &top, (3 * gap + 2 * PANEL) as i64, y0 as i64);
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
