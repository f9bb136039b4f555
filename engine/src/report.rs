//! The run report: one PNG in the spirit of the paper's Fig. 5, drawn with plotters from
//! the files `rats run --out DIR` writes (`rats report DIR` redraws it).
//!
//! Panels: removed depth with the objective outline; signed error with overcut (blue) and
//! undercut (red); a cross-section through the centre row (initial, objective, predicted,
//! final); removed volume against shots (true and predicted, with the objective volume).
//!
//! Text needs a TrueType font: `RATS_FONT` if set, else DejaVu Sans from Debian's
//! `fonts-dejavu-core`.

use crate::heightfield::Heightfield;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// Why a report could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// A required input file is missing or unreadable.
    #[error("{path}: {message}")]
    Input {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// No usable font.
    #[error("no font for the report's text: {0} (install fonts-dejavu-core or set RATS_FONT to a .ttf file)")]
    Font(String),
    /// Drawing or writing the PNG failed.
    #[error("cannot draw {path}: {message}")]
    Draw {
        /// The PNG.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}

/// A map panel: caption and per-cell colour.
type MapPanel<'a> = (&'a str, Box<dyn Fn(usize) -> RGBColor + 'a>);
/// A line in the volume panel: legend, points, colour.
type Curve<'a> = (&'a str, Vec<(f64, f64)>, RGBColor);

const FONT_PATHS: [&str; 2] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

pub(crate) fn register_font() -> Result<(), ReportError> {
    static DONE: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    DONE.get_or_init(|| {
        let path = std::env::var("RATS_FONT")
            .ok()
            .map(PathBuf::from)
            .or_else(|| FONT_PATHS.iter().map(PathBuf::from).find(|p| p.exists()));
        let path = path.ok_or_else(|| format!("none of {FONT_PATHS:?} exists"))?;
        let bytes = std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| format!("{}: not a usable TrueType font", path.display()))
    })
    .clone()
    .map_err(ReportError::Font)
}

/// Everything the report draws.
pub struct ReportInput {
    /// Title line.
    pub title: String,
    /// Initial surface.
    pub initial: Heightfield,
    /// Objective.
    pub objective: Vec<f32>,
    /// True final surface (`None` for a run on a real rig, which has no truth).
    pub final_surface: Option<Vec<f32>>,
    /// Planner's final belief.
    pub predicted: Vec<f32>,
    /// Objective volume (mm³).
    pub objective_volume_mm3: f64,
    /// Volume history.
    pub progress: Vec<crate::closed_loop::HistoryRow>,
}

impl ReportInput {
    /// Reads a run folder written by `rats run --out DIR` (the formats of
    /// [`crate::outputs`]).
    pub fn from_dir(dir: &Path) -> Result<Self, ReportError> {
        use crate::outputs::{self, ProgressCsv};
        let input = |e: crate::EngineError| ReportError::Input {
            path: dir.to_path_buf(),
            message: e.to_string(),
        };
        let m = outputs::read_metrics(dir).map_err(input)?;
        let grid = outputs::grid_of(&m, &dir.join(outputs::METRICS_JSON)).map_err(input)?;
        let read = |name: &str| -> Result<Vec<f32>, ReportError> {
            let p = dir.join(name);
            let hf = Heightfield::read_npy_raw(&p).map_err(input)?;
            if hf.len() != grid.len() {
                return Err(ReportError::Input {
                    path: p,
                    message: format!("holds {} cells, metrics.json's grid has {}", hf.len(), grid.len()),
                });
            }
            Ok(hf)
        };
        let progress = ProgressCsv::read(&dir.join(outputs::PROGRESS_CSV)).map_err(input)?;
        let title =
            format!(
            "{} | {} | seed {} | {} shots | IoU {:.1}% (predicted {:.1}%) | %OC {:.1} | %UC {:.1} | RMSE {:.3} mm | collateral {:.2} mm³, max overcut {:.2} mm{}",
            m["scenario"].as_str().unwrap_or("?"),
            m["mode"].as_str().unwrap_or("?"),
            m["seed"],
            m["shots"],
            100.0 * m["iou"].as_f64().unwrap_or(f64::NAN),
            100.0 * m["predicted_iou"].as_f64().unwrap_or(f64::NAN),
            m["overcut_pct"].as_f64().unwrap_or(f64::NAN),
            m["undercut_pct"].as_f64().unwrap_or(f64::NAN),
            m["rmse_mm"].as_f64().unwrap_or(f64::NAN),
            m["collateral_mm3"].as_f64().unwrap_or(f64::NAN),
            m["max_overcut_mm"].as_f64().unwrap_or(f64::NAN),
            if m["metrics_from"] == "belief" { " (from the last scan)" } else { "" },
        );
        let final_surface = if dir.join(outputs::FINAL_SURFACE_NPY).exists() {
            Some(read(outputs::FINAL_SURFACE_NPY)?)
        } else {
            None
        };
        Ok(ReportInput {
            title,
            initial: Heightfield {
                grid,
                z_mm: read(outputs::INITIAL_SURFACE_NPY)?,
            },
            objective: read(outputs::OBJECTIVE_NPY)?,
            final_surface,
            predicted: read(outputs::PREDICTED_SURFACE_NPY)?,
            objective_volume_mm3: m["objective_volume_mm3"].as_f64().unwrap_or(f64::NAN),
            progress,
        })
    }
}

fn ramp(stops: &[(f64, [u8; 3])], v: f64) -> RGBColor {
    let v = v.clamp(stops[0].0, stops[stops.len() - 1].0);
    let k = stops.windows(2).position(|w| v <= w[1].0).unwrap_or(stops.len() - 2);
    let (a, b) = (stops[k], stops[k + 1]);
    let t = if b.0 > a.0 { (v - a.0) / (b.0 - a.0) } else { 0.0 };
    let mix = |i: usize| (a.1[i] as f64 + t * (b.1[i] as f64 - a.1[i] as f64)).round() as u8;
    RGBColor(mix(0), mix(1), mix(2))
}

/// Depth colours (0 = light, deep = dark blue-purple).
fn depth_color(d: f64, max: f64) -> RGBColor {
    ramp(
        &[
            (0.0, [250, 250, 235]),
            (0.33, [120, 200, 120]),
            (0.66, [40, 120, 160]),
            (1.0, [50, 20, 90]),
        ],
        d / max.max(1e-9),
    )
}

/// Error colours: overcut blue, undercut red, white within ±0.05 mm.
fn error_color(e: f64) -> RGBColor {
    ramp(
        &[
            (-1.0, [20, 40, 160]),
            (-0.05, [200, 215, 250]),
            (0.0, [255, 255, 255]),
            (0.05, [250, 210, 200]),
            (1.0, [170, 20, 20]),
        ],
        e,
    )
}

/// Draws the report PNG.
pub fn draw(input: &ReportInput, png: &Path) -> Result<(), ReportError> {
    register_font()?;
    let fail = |e: &dyn std::fmt::Display| ReportError::Draw {
        path: png.to_path_buf(),
        message: e.to_string(),
    };
    let g = input.initial.grid;
    let [x0, y0, x1, y1] = g.bounds_mm();
    let h = 0.5 * g.spacing_mm;
    let (xr, yr) = (x0 - h..x1 + h, y0 - h..y1 + h);
    let z0 = &input.initial.z_mm;
    let root = BitMapBackend::new(png, (1800, 1100)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let (title, body) = root.split_vertically(50);
    title.titled(&input.title, ("sans-serif", 22)).map_err(|e| fail(&e))?;
    let (top, bottom) = body.split_vertically(620);
    let panels = top.split_evenly((1, 3));
    let inside = |i: usize| input.objective[i] < z0[i];
    // Outline: cell edges between objective and non-objective cells.
    let mut outline = Vec::new();
    for iy in 0..g.ny {
        for ix in 0..g.nx {
            let i = g.index(ix, iy);
            let (x, y) = (g.x_mm(ix), g.y_mm(iy));
            if ix + 1 < g.nx && inside(i) != inside(i + 1) {
                outline.push([(x + h, y - h), (x + h, y + h)]);
            }
            if iy + 1 < g.ny && inside(i) != inside(i + g.nx) {
                outline.push([(x - h, y + h), (x + h, y + h)]);
            }
        }
    }
    // Without a truth (a real rig) the maps show the planner's final belief.
    let final_surface: &[f32] = input.final_surface.as_deref().unwrap_or(&input.predicted);
    let max_depth = (0..g.len())
        .map(|i| (z0[i] - final_surface[i]).max(0.0) as f64)
        .fold(0.0, f64::max);
    let maps: [MapPanel; 2] = [
        (
            "removed depth z0 - z (dark = deep), objective outline",
            Box::new(|i| depth_color((z0[i] - final_surface[i]).max(0.0) as f64, max_depth.max(1e-3))),
        ),
        (
            "error z - t: overcut blue, undercut red (±1 mm)",
            Box::new(|i| error_color((final_surface[i] - input.objective[i]) as f64)),
        ),
    ];
    for (area, (caption, color)) in panels.iter().zip(maps.iter()) {
        let mut chart = ChartBuilder::on(area)
            .caption(*caption, ("sans-serif", 16))
            .margin(12)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(xr.clone(), yr.clone())
            .map_err(|e| fail(&e))?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc("x (mm)")
            .y_desc("y (mm)")
            .draw()
            .map_err(|e| fail(&e))?;
        chart
            .draw_series((0..g.len()).map(|i| {
                let (x, y) = (g.x_mm(i % g.nx), g.y_mm(i / g.nx));
                Rectangle::new([(x - h, y - h), (x + h, y + h)], color(i).filled())
            }))
            .map_err(|e| fail(&e))?;
        chart
            .draw_series(
                outline
                    .iter()
                    .map(|seg| PathElement::new(seg.to_vec(), BLACK.stroke_width(2))),
            )
            .map_err(|e| fail(&e))?;
    }
    // Cross-section through the centre row.
    let row = g.ny / 2;
    let series =
        |f: &[f32]| -> Vec<(f64, f64)> { (0..g.nx).map(|ix| (g.x_mm(ix), f[g.index(ix, row)] as f64)).collect() };
    let all: Vec<f64> = [z0, &input.objective, final_surface, &input.predicted]
        .iter()
        .flat_map(|f| (0..g.nx).map(|ix| f[g.index(ix, row)] as f64))
        .collect();
    let (lo, hi) = all
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let mut chart = ChartBuilder::on(&panels[2])
        .caption(format!("cross-section y = {:.2} mm", g.y_mm(row)), ("sans-serif", 16))
        .margin(12)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(xr.clone(), (lo - 0.3)..(hi + 0.3))
        .map_err(|e| fail(&e))?;
    chart
        .configure_mesh()
        .x_desc("x (mm)")
        .y_desc("z (mm)")
        .draw()
        .map_err(|e| fail(&e))?;
    let lines: [(&str, &[f32], RGBColor); 4] = [
        ("initial", z0, RGBColor(120, 120, 120)),
        ("objective", &input.objective, BLACK),
        ("predicted", &input.predicted, RGBColor(30, 120, 220)),
        ("final", final_surface, RGBColor(220, 60, 30)),
    ];
    for (name, f, c) in lines {
        chart
            .draw_series(LineSeries::new(series(f), c.stroke_width(2)))
            .map_err(|e| fail(&e))?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(|e| fail(&e))?;
    // Removed volume against shots.
    let n = input.progress.last().map(|r| r.shot as f64).unwrap_or(1.0).max(1.0);
    let vmax = input
        .progress
        .iter()
        .map(|r| r.removed_volume_mm3.unwrap_or(0.0).max(r.predicted_removed_volume_mm3))
        .fold(input.objective_volume_mm3, f64::max)
        * 1.1;
    let mut chart = ChartBuilder::on(&bottom)
        .caption("removed volume vs shots", ("sans-serif", 16))
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..n, 0.0..vmax.max(1e-3))
        .map_err(|e| fail(&e))?;
    chart
        .configure_mesh()
        .x_desc("shots")
        .y_desc("volume (mm³)")
        .draw()
        .map_err(|e| fail(&e))?;
    let ov = input.objective_volume_mm3;
    let curves: [Curve; 3] = [
        ("objective volume", vec![(0.0, ov), (n, ov)], BLACK),
        (
            "predicted",
            input
                .progress
                .iter()
                .map(|r| (r.shot as f64, r.predicted_removed_volume_mm3))
                .collect(),
            RGBColor(30, 120, 220),
        ),
        (
            "true",
            input
                .progress
                .iter()
                .filter_map(|r| Some((r.shot as f64, r.removed_volume_mm3?)))
                .collect(),
            RGBColor(220, 60, 30),
        ),
    ];
    for (name, pts, c) in curves {
        chart
            .draw_series(LineSeries::new(pts, c.stroke_width(2)))
            .map_err(|e| fail(&e))?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(|e| fail(&e))?;
    root.present().map_err(|e| fail(&e))?;
    Ok(())
}

/// Colours of the series (modes) of a sweep plot, in order.
const SERIES_COLORS: [RGBColor; 6] = [
    RGBColor(30, 90, 180),
    RGBColor(220, 90, 30),
    RGBColor(40, 150, 70),
    RGBColor(150, 60, 160),
    RGBColor(120, 120, 120),
    RGBColor(200, 40, 60),
];

/// Draws `summary.png` for a sweep from its [`crate::sweep_plot::PlotSpec`]: one row of
/// panels per metric, one column per facet value, each mode a labelled series of means
/// with ± 1 sd error bars against the swept field.
pub fn draw_sweep_summary(spec: &crate::sweep_plot::PlotSpec, png: &Path) -> Result<(), ReportError> {
    register_font()?;
    let fail = |e: &dyn std::fmt::Display| ReportError::Draw {
        path: png.to_path_buf(),
        message: e.to_string(),
    };
    let cols = spec.columns.max(1);
    let rows = spec.panels.len().div_ceil(cols).max(1);
    let (w, h) = ((520 * cols).max(1100) as u32, (320 * rows + 90) as u32);
    let root = BitMapBackend::new(png, (w, h)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let (head, body) = root.split_vertically(80);
    head.draw(&Text::new(spec.title.clone(), (15, 10), ("sans-serif", 22)))
        .map_err(|e| fail(&e))?;
    head.draw(&Text::new(
        format!("{}; error bars: {}", spec.legend_title, spec.error_bars),
        (15, 45),
        ("sans-serif", 17),
    ))
    .map_err(|e| fail(&e))?;
    let areas = body.split_evenly((rows, cols));
    // Every panel shares the x range; each metric row shares its y range.
    let xs: Vec<f64> = spec
        .panels
        .iter()
        .flat_map(|p| p.series.iter().flat_map(|s| s.points.iter().map(|q| q.x)))
        .collect();
    let (x_lo, x_hi) = xs
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let (x_lo, x_hi) = if !x_lo.is_finite() {
        (-0.5, 0.5)
    } else if spec.x_categories.is_some() || x_hi <= x_lo {
        (x_lo - 0.5, x_hi + 0.5)
    } else {
        let pad = 0.06 * (x_hi - x_lo);
        (x_lo - pad, x_hi + pad)
    };
    for (k, (area, panel)) in areas.iter().zip(&spec.panels).enumerate() {
        let same_metric = spec.panels.iter().filter(|p| p.metric == panel.metric);
        let y_hi = same_metric
            .flat_map(|p| p.series.iter().flat_map(|s| s.points.iter().map(|q| q.mean + q.sd)))
            .filter(|v| v.is_finite())
            .fold(1.0, f64::max)
            * 1.12;
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, ("sans-serif", 17))
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(60)
            .build_cartesian_2d(x_lo..x_hi, 0.0..y_hi)
            .map_err(|e| fail(&e))?;
        let cats = spec.x_categories.clone();
        let x_fmt = move |x: &f64| match &cats {
            Some(c) if (x - x.round()).abs() < 1e-9 && *x >= 0.0 => c.get(*x as usize).cloned().unwrap_or_default(),
            Some(_) => String::new(),
            None => format!("{x}"),
        };
        chart
            .configure_mesh()
            .x_desc(spec.x_title.as_str())
            .y_desc(panel.y_title.as_str())
            .x_label_formatter(&x_fmt)
            .draw()
            .map_err(|e| fail(&e))?;
        let cap = 0.012 * (x_hi - x_lo);
        for (i, series) in panel.series.iter().enumerate() {
            let c = SERIES_COLORS[i % SERIES_COLORS.len()];
            let pts: Vec<(f64, f64)> = series.points.iter().map(|p| (p.x, p.mean)).collect();
            chart
                .draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))
                .map_err(|e| fail(&e))?
                .label(series.label.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3)));
            chart
                .draw_series(series.points.iter().flat_map(|p| {
                    let (lo, hi) = (p.mean - p.sd, p.mean + p.sd);
                    [
                        PathElement::new(vec![(p.x, lo), (p.x, hi)], c.stroke_width(2)),
                        PathElement::new(vec![(p.x - cap, lo), (p.x + cap, lo)], c.stroke_width(2)),
                        PathElement::new(vec![(p.x - cap, hi), (p.x + cap, hi)], c.stroke_width(2)),
                    ]
                }))
                .map_err(|e| fail(&e))?;
            chart
                .draw_series(pts.iter().map(|&(x, y)| Circle::new((x, y), 4, c.filled())))
                .map_err(|e| fail(&e))?;
        }
        // The legend in the first panel of each row names the modes.
        if k % cols == 0 {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(|e| fail(&e))?;
        }
    }
    root.present().map_err(|e| fail(&e))?;
    Ok(())
}
