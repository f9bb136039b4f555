//! The run report: one PNG in the spirit of the paper's Fig. 5, drawn with plotters from
//! the files `rats run --out DIR` writes (`rats report DIR` redraws it).
//!
//! Panels: removed depth with the objective outline; signed error with overcut (blue) and
//! undercut (red); a cross-section (initial, objective, predicted, final); removed volume
//! against shots (true and predicted, with the objective volume).
//!
//! Where the scene has a constraint ([`ConstraintLayers`]) both maps outline its footprint
//! (the true one thick magenta, the planner's thin orange), cells the final surface put
//! below it are filled yellow and crossed, and a ring marks the cell of closest approach
//! (or deepest violation). The cross-section then runs through that cell's row and draws
//! the constraint, the structure's top (the constraint less the clearance margin) and the
//! planning constraint; the title gives `min clearance`.
//!
//! Text needs a TrueType font: `RATS_FONT` if set, else DejaVu Sans from Debian's
//! `fonts-dejavu-core`.

use crate::model::heightfield::Heightfield;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

mod sweep;
pub use sweep::draw_sweep_summary;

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
    /// Title: a header line, then a line of metrics (more lines are not drawn).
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
    /// The true constraint (`-inf` where none; all `-inf` in a scene without one).
    pub constraint: Vec<f32>,
    /// The constraint the planner respected at the end, when the run folder has it.
    pub plan_constraint: Option<Vec<f32>>,
    /// The clearance margin between the constraint and the structure's top (mm), when
    /// `metrics.json` gives it.
    pub margin_mm: Option<f64>,
}

/// What the report draws of the constraint, computed from a [`ReportInput`] alone (the
/// test checks these, not pixels).
#[derive(Clone, Debug, PartialEq)]
pub struct ConstraintLayers {
    /// Cell edges around the true constraint's footprint (mm).
    pub true_outline: Vec<[(f64, f64); 2]>,
    /// Cell edges around the planning constraint's footprint (mm).
    pub plan_outline: Vec<[(f64, f64); 2]>,
    /// Cells where the final surface (the belief on a rig) lies below the true constraint.
    pub violated: Vec<usize>,
    /// The cell of closest approach to the true constraint (deepest violation if any) and
    /// its clearance `final - constraint` (mm); `None` without a constraint.
    pub closest: Option<(usize, f64)>,
    /// The row the cross-section cuts: the closest cell's, else the grid's centre row.
    pub row: usize,
}

impl ConstraintLayers {
    /// The layers of `input`.
    pub fn of(input: &ReportInput) -> Self {
        let g = input.initial.grid;
        let z = input.final_or_belief();
        let c = &input.constraint;
        let closest = crate::closed_loop::metrics::closest_approach(c, z);
        ConstraintLayers {
            true_outline: outline(&g, |i| c[i].is_finite()),
            plan_outline: input
                .plan_constraint
                .as_ref()
                .map(|p| outline(&g, |i| p[i].is_finite()))
                .unwrap_or_default(),
            violated: (0..g.len()).filter(|&i| z[i] < c[i]).collect(),
            closest,
            row: closest.map_or(g.ny / 2, |(i, _)| i / g.nx),
        }
    }
}

/// The cell edges between cells in and out of a set (mm), for outlines on the maps.
fn outline(g: &crate::model::heightfield::Grid, inside: impl Fn(usize) -> bool) -> Vec<[(f64, f64); 2]> {
    let h = 0.5 * g.spacing_mm;
    let mut segs = Vec::new();
    for iy in 0..g.ny {
        for ix in 0..g.nx {
            let i = g.index(ix, iy);
            let (x, y) = (g.x_mm(ix), g.y_mm(iy));
            if ix + 1 < g.nx && inside(i) != inside(i + 1) {
                segs.push([(x + h, y - h), (x + h, y + h)]);
            }
            if iy + 1 < g.ny && inside(i) != inside(i + g.nx) {
                segs.push([(x - h, y + h), (x + h, y + h)]);
            }
        }
    }
    segs
}

impl ReportInput {
    /// Reads a run folder written by `rats run --out DIR` (the formats of
    /// [`crate::study::outputs`]).
    pub fn from_dir(dir: &Path) -> Result<Self, ReportError> {
        use crate::study::outputs::{self, ProgressCsv};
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
        // Folders written before the constraint layers may lack these files.
        let optional = |name: &str| -> Result<Option<Vec<f32>>, ReportError> {
            if dir.join(name).exists() {
                read(name).map(Some)
            } else {
                Ok(None)
            }
        };
        let constraint = optional(outputs::CONSTRAINT_NPY)?.unwrap_or_else(|| vec![f32::NEG_INFINITY; grid.len()]);
        let plan_constraint = optional(outputs::PLAN_CONSTRAINT_NPY)?;
        let title =
            format!(
            "{} | {} | seed {} | {} shots\nIoU {:.1}% (predicted {:.1}%) | %OC {:.1} | %UC {:.1} | RMSE {:.3} mm | collateral {:.2} mm³, max overcut {:.2} mm{}",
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
        let final_surface = optional(outputs::FINAL_SURFACE_NPY)?;
        let mut input = ReportInput {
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
            constraint,
            plan_constraint,
            margin_mm: m["clearance_margin_mm"].as_f64(),
        };
        // From the surfaces, so that folders older than `min_clearance_mm` show it too.
        if let Some((_, d)) = crate::closed_loop::metrics::closest_approach(&input.constraint, input.final_or_belief())
        {
            input.title.push_str(&format!(" | min clearance {d:.3} mm"));
            if let Some(p) = &input.plan_constraint {
                if let (Some(gap), _) = crate::closed_loop::metrics::constraint_gap(&input.constraint, p) {
                    input
                        .title
                        .push_str(&format!(" | planning − true constraint ≥ {gap:.3} mm"));
                }
            }
        }
        Ok(input)
    }

    /// The true final surface, or the planner's final belief where there is no truth.
    pub fn final_or_belief(&self) -> &[f32] {
        self.final_surface.as_deref().unwrap_or(&self.predicted)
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

/// The true constraint's colour on every panel.
const TRUE_CONSTRAINT: RGBColor = RGBColor(220, 0, 190);
/// The planning constraint's colour.
const PLAN_CONSTRAINT: RGBColor = RGBColor(240, 140, 0);
/// Cells below the true constraint.
const VIOLATED: RGBColor = RGBColor(255, 225, 0);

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
    // The title's lines (the header, then the metrics), left-aligned.
    let (title, body) = root.split_vertically(76);
    for (k, line) in input.title.lines().take(2).enumerate() {
        title
            .draw(&Text::new(
                line.to_string(),
                (15, 8 + 32 * k as i32),
                ("sans-serif", 22 - 2 * k as u32),
            ))
            .map_err(|e| fail(&e))?;
    }
    let (top, bottom) = body.split_vertically(600);
    let panels = top.split_evenly((1, 3));
    let objective_outline = outline(&g, |i| input.objective[i] < z0[i]);
    let layers = ConstraintLayers::of(input);
    let constrained = layers.closest.is_some();
    // Without a truth (a real rig) the maps show the planner's final belief.
    let final_surface: &[f32] = input.final_or_belief();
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
                objective_outline
                    .iter()
                    .map(|seg| PathElement::new(seg.to_vec(), BLACK.stroke_width(2))),
            )
            .map_err(|e| fail(&e))?;
        if !constrained {
            continue;
        }
        let outlines = [
            ("true constraint", &layers.true_outline, TRUE_CONSTRAINT, 3),
            ("planning constraint", &layers.plan_outline, PLAN_CONSTRAINT, 1),
        ];
        for (name, segs, c, w) in outlines {
            if segs.is_empty() {
                continue;
            }
            chart
                .draw_series(segs.iter().map(|seg| PathElement::new(seg.to_vec(), c.stroke_width(w))))
                .map_err(|e| fail(&e))?
                .label(name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(w)));
        }
        // Violated cells: yellow, crossed.
        let cell = |i: usize| (g.x_mm(i % g.nx), g.y_mm(i / g.nx));
        chart
            .draw_series(layers.violated.iter().map(|&i| {
                let (x, y) = cell(i);
                Rectangle::new([(x - h, y - h), (x + h, y + h)], VIOLATED.filled())
            }))
            .map_err(|e| fail(&e))?
            .label(format!("below the constraint ({} cells)", layers.violated.len()))
            .legend(|(x, y)| Rectangle::new([(x, y - 6), (x + 12, y + 6)], VIOLATED.filled()));
        chart
            .draw_series(layers.violated.iter().flat_map(|&i| {
                let (x, y) = cell(i);
                [
                    PathElement::new(vec![(x - h, y - h), (x + h, y + h)], BLACK.stroke_width(1)),
                    PathElement::new(vec![(x - h, y + h), (x + h, y - h)], BLACK.stroke_width(1)),
                ]
            }))
            .map_err(|e| fail(&e))?;
        if let Some((i, d)) = layers.closest {
            let y = g.y_mm(layers.row);
            chart
                .draw_series([DashedPathElement::new(
                    vec![(x0 - h, y), (x1 + h, y)],
                    6,
                    4,
                    RGBColor(90, 90, 90).stroke_width(1),
                )])
                .map_err(|e| fail(&e))?
                .label("cross-section row")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RGBColor(90, 90, 90).stroke_width(1)));
            chart
                .draw_series([Circle::new(cell(i), 9, BLACK.stroke_width(3))])
                .map_err(|e| fail(&e))?
                .label(format!("closest approach ({d:.3} mm)"))
                .legend(|(x, y)| Circle::new((x + 10, y), 5, BLACK.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 12))
            .position(SeriesLabelPosition::UpperLeft)
            .draw()
            .map_err(|e| fail(&e))?;
    }
    // Cross-section through the closest approach to the constraint (else the centre row).
    let row = layers.row;
    let series =
        |f: &[f32]| -> Vec<(f64, f64)> { (0..g.nx).map(|ix| (g.x_mm(ix), f[g.index(ix, row)] as f64)).collect() };
    // The constraint's finite runs along the row, shifted by `dz` (the structure's top is
    // the constraint less the margin).
    let runs = |f: &[f32], dz: f64| -> Vec<Vec<(f64, f64)>> {
        let mut runs: Vec<Vec<(f64, f64)>> = vec![];
        let mut open = false;
        for ix in 0..g.nx {
            let v = f[g.index(ix, row)];
            if v.is_finite() {
                if !open {
                    runs.push(vec![]);
                }
                runs.last_mut()
                    .expect("a run was opened")
                    .push((g.x_mm(ix), v as f64 + dz));
            }
            open = v.is_finite();
        }
        runs
    };
    let margin = input.margin_mm.unwrap_or(0.0);
    let true_runs = runs(&input.constraint, 0.0);
    let top_runs = if margin > 0.0 {
        runs(&input.constraint, -margin)
    } else {
        vec![]
    };
    let plan_runs = input
        .plan_constraint
        .as_deref()
        .map(|p| runs(p, 0.0))
        .unwrap_or_default();
    let all: Vec<f64> = [z0, &input.objective, final_surface, &input.predicted]
        .iter()
        .flat_map(|f| (0..g.nx).map(|ix| f[g.index(ix, row)] as f64))
        .chain(
            [&true_runs, &top_runs, &plan_runs]
                .into_iter()
                .flatten()
                .flatten()
                .map(|p| p.1),
        )
        .collect();
    let (lo, hi) = all
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let caption = match layers.closest {
        Some((i, d)) => format!(
            "cross-section y = {:.2} mm (row {row}): closest approach {d:.3} mm at x = {:.2} mm",
            g.y_mm(row),
            g.x_mm(i % g.nx)
        ),
        None => format!("cross-section y = {:.2} mm (row {row}, the centre)", g.y_mm(row)),
    };
    let mut chart = ChartBuilder::on(&panels[2])
        .caption(caption, ("sans-serif", 16))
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
    let constraint_lines = [
        ("constraint (structure + margin)", &true_runs, TRUE_CONSTRAINT, 3, false),
        ("structure top", &top_runs, TRUE_CONSTRAINT, 1, true),
        ("planning constraint", &plan_runs, PLAN_CONSTRAINT, 2, false),
    ];
    for (name, runs, c, w, dashed) in constraint_lines {
        for (k, run) in runs.iter().enumerate() {
            let drawn = if dashed {
                chart.draw_series(std::iter::once(DashedPathElement::new(
                    run.clone(),
                    6,
                    4,
                    c.stroke_width(w),
                )))
            } else {
                chart.draw_series(LineSeries::new(run.clone(), c.stroke_width(w)))
            }
            .map_err(|e| fail(&e))?;
            if k == 0 {
                drawn
                    .label(name)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(w)));
            }
        }
    }
    if let Some((i, d)) = layers.closest {
        let x = g.x_mm(i % g.nx);
        let (zc, zf) = (input.constraint[i] as f64, final_surface[i] as f64);
        // The gap between surface and constraint (red where the surface went below it).
        let mark = if d < 0.0 { RGBColor(200, 0, 0) } else { BLACK };
        chart
            .draw_series([PathElement::new(vec![(x, zc), (x, zf)], mark.stroke_width(3))])
            .map_err(|e| fail(&e))?;
        chart
            .draw_series([Circle::new((x, zf), 6, BLACK.stroke_width(2))])
            .map_err(|e| fail(&e))?
            .label(format!("closest approach {d:.3} mm"))
            .legend(|(x, y)| Circle::new((x + 10, y), 5, BLACK.stroke_width(2)));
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::closed_loop::HistoryRow;
    use crate::model::heightfield::Grid;

    const NINF: f32 = f32::NEG_INFINITY;

    /// A 20 × 10 grid: a flat surface, a well at ix 2..10 cut to −1 mm, a structure under
    /// ix 12..16, iy 3..7 with its constraint at −0.8 mm, crossed at two known cells.
    fn crossed_run() -> (ReportInput, Vec<usize>, usize) {
        let g = Grid::centered(20, 10, 0.1, [0.0, 0.0]);
        let mut objective = vec![0.0f32; g.len()];
        let mut final_surface = vec![0.0f32; g.len()];
        let mut constraint = vec![NINF; g.len()];
        let mut plan = vec![NINF; g.len()];
        for iy in 0..g.ny {
            for ix in 0..g.nx {
                let i = g.index(ix, iy);
                if (2..10).contains(&ix) {
                    objective[i] = -1.0;
                    final_surface[i] = -1.05; // overcut, but no structure here
                }
                if (12..16).contains(&ix) && (3..7).contains(&iy) {
                    constraint[i] = -0.8;
                    final_surface[i] = -0.7; // 0.1 mm above it
                }
                if (11..17).contains(&ix) && (2..8).contains(&iy) {
                    plan[i] = -0.6;
                }
            }
        }
        let (a, b) = (g.index(13, 4), g.index(14, 5));
        final_surface[a] = -0.85;
        final_surface[b] = -1.0; // the deepest: clearance −0.2 mm
        let row = HistoryRow {
            shot: 0,
            removed_volume_mm3: Some(0.0),
            predicted_removed_volume_mm3: 0.0,
            iou: Some(0.0),
            predicted_iou: 0.0,
        };
        let input = ReportInput {
            title: "a run that crossed its constraint".into(),
            initial: Heightfield::flat(g, 0.0),
            objective,
            final_surface: Some(final_surface.clone()),
            predicted: final_surface,
            objective_volume_mm3: 0.64,
            progress: vec![row, HistoryRow { shot: 3, ..row }],
            constraint,
            plan_constraint: Some(plan),
            margin_mm: Some(0.2),
        };
        (input, vec![a, b], b)
    }

    #[test]
    fn the_layers_mark_the_crossed_cells_and_cut_through_the_deepest() {
        let (input, crossed, deepest) = crossed_run();
        let l = ConstraintLayers::of(&input);
        assert_eq!(l.violated, crossed, "exactly the cells below the true constraint");
        let (i, d) = l.closest.expect("a constraint, so a closest approach");
        assert_eq!(i, deepest);
        assert!((d - (-0.2)).abs() < 1e-6, "clearance {d}");
        assert_eq!(l.row, 5, "the cross-section cuts the deepest cell's row");
        // A 4 × 4 footprint away from the grid's edges: 16 cell edges; the planner's 6 × 6: 24.
        assert_eq!(l.true_outline.len(), 16);
        assert_eq!(l.plan_outline.len(), 24);
        // The clearance is the metrics' (the title's figure and metrics.json agree).
        let scene = crate::model::scene::Scene::new(
            input.initial.clone(),
            input.objective.clone(),
            input.constraint.clone(),
            vec![1.0; input.constraint.len()],
            vec![],
        );
        let m = crate::closed_loop::metrics::compute(&scene, input.final_or_belief());
        assert_eq!(m.min_clearance_mm, Some(d));
        assert_eq!(m.constraint_violations, crossed.len());
    }

    #[test]
    fn without_a_constraint_nothing_is_marked_and_the_section_is_central() {
        let (mut input, _, _) = crossed_run();
        input.constraint.fill(NINF);
        input.plan_constraint = None;
        let l = ConstraintLayers::of(&input);
        assert!(l.violated.is_empty() && l.true_outline.is_empty() && l.plan_outline.is_empty());
        assert_eq!((l.closest, l.row), (None, 5));
        // A surface that only touches the constraint does not violate it.
        let (mut input, _, _) = crossed_run();
        let i = input.constraint.iter().position(|c| c.is_finite()).unwrap();
        let fs = input.final_surface.as_mut().unwrap();
        for (z, c) in fs.iter_mut().zip(&input.constraint) {
            if c.is_finite() {
                *z = *c;
            }
        }
        let l = ConstraintLayers::of(&input);
        assert!(l.violated.is_empty());
        assert_eq!(l.closest, Some((i, 0.0)));
    }

    #[test]
    fn a_crossed_run_is_drawn() {
        if let Err(e) = register_font() {
            assert!(
                std::env::var("RATS_REQUIRE_FONT").map_or(true, |v| v != "1"),
                "RATS_REQUIRE_FONT=1 but {e}"
            );
            eprintln!("SKIPPED (no TrueType font): {e}");
            return;
        }
        let (input, _, _) = crossed_run();
        let dir = tempfile::tempdir().unwrap();
        let png = dir.path().join("report.png");
        draw(&input, &png).unwrap();
        let bytes = std::fs::read(&png).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    }
}
