//! The training curves (`log.csv` → `log.png`): training and validation loss per epoch,
//! with the validation loss's four weighted terms. Drawn with plotters into a buffer and
//! written with `image`; text uses a system TrueType font (DejaVu Sans, Debian
//! `fonts-dejavu-core`) through ab_glyph.

use std::path::Path;

use plotters::prelude::*;

const FONT_PATHS: [&str; 2] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

fn register_font() -> Result<(), String> {
    static DONE: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    DONE.get_or_init(|| {
        let bytes = FONT_PATHS
            .iter()
            .find_map(|p| std::fs::read(p).ok())
            .ok_or_else(|| format!("no TrueType font at {}", FONT_PATHS.join(" or ")))?;
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| "the font does not parse".to_string())
    })
    .clone()
}

/// Reads `csv` (the fit log) and writes the curves to `png`.
pub fn plot_log(csv: &Path, png: &Path) -> Result<(), String> {
    register_font()?;
    let text = std::fs::read_to_string(csv).map_err(|e| format!("{}: {e}", csv.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name);
    let rows: Vec<Vec<f64>> = lines
        .map(|l| {
            l.split(',')
                .map(|v| v.parse().unwrap_or(f64::NAN))
                .collect()
        })
        .collect();
    if rows.is_empty() {
        return Err(format!("{}: no epochs yet", csv.display()));
    }
    let series = |name: &str| -> Vec<(f64, f64)> {
        let (Some(e), Some(c)) = (col("epoch"), col(name)) else {
            return vec![];
        };
        rows.iter()
            .filter(|r| r.len() > c && r[c].is_finite() && r[c] > 0.0)
            .map(|r| (r[e], r[c]))
            .collect()
    };
    let names = [
        ("train_total", "training loss", BLACK),
        ("val_total", "validation loss", RED),
        ("val_occupancy", "val: occupancy", BLUE),
        ("val_colour", "val: colour", GREEN),
        ("val_shadow", "val: shadow", MAGENTA),
        ("val_silhouette", "val: silhouettes", CYAN),
    ];
    let all: Vec<(f64, f64)> = names.iter().flat_map(|(n, _, _)| series(n)).collect();
    let (mut lo, mut hi) = (f64::MAX, f64::MIN);
    for (_, v) in &all {
        lo = lo.min(*v);
        hi = hi.max(*v);
    }
    let last = rows.len() as f64;
    let (w, h) = (900u32, 540u32);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let mut chart = ChartBuilder::on(&root)
            .caption("treeon-train fit: losses per epoch", ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(
                0.5f64..last.max(1.0) + 0.5,
                (lo * 0.8).max(1e-6)..(hi * 1.25).max(1e-5),
            )
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc("epoch")
            .y_desc("loss (weighted)")
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|e| e.to_string())?;
        for (name, label, colour) in names {
            let s = series(name);
            if s.is_empty() {
                continue;
            }
            chart
                .draw_series(LineSeries::new(s, colour.stroke_width(2)))
                .map_err(|e| e.to_string())?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())?;
    }
    let img = image::RgbImage::from_raw(w, h, buf).ok_or("plot buffer size")?;
    img.save(png).map_err(|e| format!("{}: {e}", png.display()))
}
