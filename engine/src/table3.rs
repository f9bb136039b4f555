//! `rats table3`: the paper's Table III (the 6 × 6 × 2 mm square well) from this engine,
//! beside the paper's rows.
//!
//! The runs are one sweep ([`sweep_text`]): the built-in `square_well` (the default plant),
//! feedforward and feedback, seeds `1..=n`, under both planner presets (`default`, and
//! `reference`, which mirrors the reference code; [`crate::planner::PlannerParams::preset`]).
//! Feedforward and feedback on one seed see the same plant draws (common random numbers),
//! so their difference is paired (`paired.csv` of the sweep). [`rows`] turns the sweep's
//! `summary.csv` rows into Table III rows (mean ± sd over seeds); [`draw`] plots IoU and
//! %OC of every row.

use crate::report::ReportError;
use plotters::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;

/// The paper's Table III (SPEC §11): condition, RMSE (mm), MAE (mm), %OC, %UC, IoU %.
pub const PAPER: [(&str, [f64; 5]); 4] = [
    ("paper: feedforward, simulation", [0.798, 0.554, 15.0, 24.7, 62.3]),
    ("paper: feedforward, real", [1.007, 0.797, 9.8, 47.3, 21.1]),
    ("paper: feedback, simulation", [1.199, 0.842, 37.1, 23.3, 60.0]),
    ("paper: feedback, real", [0.842, 0.630, 19.3, 25.8, 60.0]),
];

/// The presets compared, in table order.
pub const PRESETS: [&str; 2] = ["default", "reference"];

/// The sweep behind the table: `square_well`, both modes, seeds `1..=seeds`, both presets.
pub fn sweep_text(seeds: u64) -> String {
    let presets = PRESETS.map(|p| format!("\"{p}\"")).join(", ");
    format!(
        "# rats table3: the paper's Table III case under both planner presets.\n\
         scenario = \"square_well\"\n\
         seeds = {{ first = 1, count = {seeds} }}\n\
         modes = [\"feedforward\", \"feedback\"]\n\
         [grid]\n\
         \"planner.preset\" = [{presets}]\n"
    )
}

/// One row of the table: mean and sd over the runs (sd 0 and `runs` 0 for the paper's).
#[derive(Clone, Debug, PartialEq)]
pub struct Row {
    /// What the row is (`engine (default): feedback, simulation`, `paper: …`).
    pub condition: String,
    /// Runs averaged (0: a paper row).
    pub runs: usize,
    /// RMSE, MAE (mm), %OC, %UC, IoU % — means.
    pub mean: [f64; 5],
    /// Their sds over seeds.
    pub sd: [f64; 5],
}

/// Table III rows from a sweep summary (`sweep::summarize`'s rows, from [`sweep_text`]):
/// the engine's rows (preset, then mode), then the paper's. `None` when a preset × mode
/// row is missing (runs not finished).
pub fn rows(summary: &[BTreeMap<String, String>]) -> Option<Vec<Row>> {
    let num = |r: &BTreeMap<String, String>, k: &str| r.get(k).and_then(|v| v.parse::<f64>().ok());
    let mut out = Vec::new();
    for preset in PRESETS {
        for mode in ["feedforward", "feedback"] {
            let r = summary.iter().find(|r| {
                r.get("mode").map(String::as_str) == Some(mode)
                    && r.get("planner.preset").map(|v| v.trim_matches('"')) == Some(preset)
            })?;
            let pick = |suffix: &str| {
                let keys = ["rmse_mm", "mae_mm", "overcut_pct", "undercut_pct", "iou"];
                let mut v = [0.0; 5];
                for (k, key) in keys.iter().enumerate() {
                    v[k] = num(r, &format!("{key}_{suffix}")).unwrap_or(f64::NAN);
                }
                v[4] *= 100.0;
                v
            };
            out.push(Row {
                condition: format!("engine ({preset}): {mode}, simulation"),
                runs: num(r, "runs").unwrap_or(0.0) as usize,
                mean: pick("mean"),
                sd: pick("sd"),
            });
        }
    }
    out.extend(PAPER.iter().map(|(c, v)| Row {
        condition: c.to_string(),
        runs: 0,
        mean: *v,
        sd: [0.0; 5],
    }));
    Some(out)
}

/// The rows as a Markdown table (mean ± sd over seeds for the engine's rows).
pub fn markdown(rows: &[Row]) -> String {
    let mut s =
        String::from("| condition | runs | RMSE mm | MAE mm | %OC | %UC | IoU % |\n|---|---|---|---|---|---|---|\n");
    for r in rows {
        let cell = |k: usize, digits: usize| {
            if r.runs == 0 {
                format!("{:.*}", digits, r.mean[k])
            } else {
                format!("{:.*} ± {:.*}", digits, r.mean[k], digits, r.sd[k])
            }
        };
        let runs = if r.runs == 0 {
            "—".to_string()
        } else {
            r.runs.to_string()
        };
        s += &format!(
            "| {} | {runs} | {} | {} | {} | {} | {} |\n",
            r.condition,
            cell(0, 3),
            cell(1, 3),
            cell(2, 1),
            cell(3, 1),
            cell(4, 1)
        );
    }
    s
}

/// The rows as CSV (`condition,runs,rmse_mm,rmse_mm_sd,…`).
pub fn csv(rows: &[Row]) -> String {
    let names = ["rmse_mm", "mae_mm", "overcut_pct", "undercut_pct", "iou_pct"];
    let mut s = String::from("condition,runs");
    for n in names {
        s += &format!(",{n},{n}_sd");
    }
    s.push('\n');
    for r in rows {
        s += &format!("\"{}\",{}", r.condition, r.runs);
        for k in 0..5 {
            s += &format!(",{:.6},{:.6}", r.mean[k], r.sd[k]);
        }
        s.push('\n');
    }
    s
}

/// Two bar panels, IoU % and %OC, one bar per row (engine rows with ± sd whiskers, paper
/// rows hatched grey).
pub fn draw(rows: &[Row], png: &Path) -> Result<(), ReportError> {
    crate::report::register_font()?;
    let fail = |e: &dyn std::fmt::Display| ReportError::Draw {
        path: png.to_path_buf(),
        message: e.to_string(),
    };
    let root = BitMapBackend::new(png, (1200, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let (head, body) = root.split_vertically(70);
    head.draw(&Text::new(
        "Table III, 6 x 6 x 2 mm square well: this engine beside the paper",
        (15, 10),
        ("sans-serif", 20),
    ))
    .map_err(|e| fail(&e))?;
    let runs = rows.iter().map(|r| r.runs).max().unwrap_or(0);
    head.draw(&Text::new(
        format!("def / ref: this engine, default / reference planner preset (blue / orange, mean ± sd over {runs} seeds); P: the paper (grey); ff / fb: feedforward / feedback"),
        (15, 40),
        ("sans-serif", 14),
    ))
    .map_err(|e| fail(&e))?;
    let panels = body.split_evenly((1, 2));
    let n = rows.len();
    for (area, (k, title)) in panels.iter().zip([(4usize, "IoU %"), (2, "%OC")]) {
        let y_hi = rows
            .iter()
            .map(|r| r.mean[k] + r.sd[k])
            .filter(|v| v.is_finite())
            .fold(1.0, f64::max)
            * 1.15;
        let mut chart = ChartBuilder::on(area)
            .caption(title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(-0.5..(n as f64 - 0.5), 0.0..y_hi)
            .map_err(|e| fail(&e))?;
        let labels: Vec<String> = rows.iter().map(|r| short_label(&r.condition)).collect();
        let fmt = move |x: &f64| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                labels.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        };
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(n)
            .x_label_formatter(&fmt)
            .x_label_style(("sans-serif", 12))
            .y_desc(title)
            .draw()
            .map_err(|e| fail(&e))?;
        for (i, r) in rows.iter().enumerate() {
            let x = i as f64;
            let color = if r.runs == 0 {
                RGBColor(150, 150, 150)
            } else if r.condition.contains("reference") {
                RGBColor(230, 140, 40)
            } else {
                RGBColor(40, 110, 190)
            };
            let v = r.mean[k];
            if !v.is_finite() {
                continue;
            }
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x - 0.35, 0.0), (x + 0.35, v)],
                    color.filled(),
                )))
                .map_err(|e| fail(&e))?;
            if r.runs > 0 && r.sd[k] > 0.0 {
                let (lo, hi) = ((v - r.sd[k]).max(0.0), v + r.sd[k]);
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(x, lo), (x, hi)],
                        BLACK.stroke_width(2),
                    )))
                    .map_err(|e| fail(&e))?;
            }
        }
    }
    root.present().map_err(|e| fail(&e))
}

/// A bar's label: `def fb`, `ref ff`, `P fb real`, …
fn short_label(condition: &str) -> String {
    let engine = !condition.starts_with("paper");
    condition
        .replace("engine (default): ", "def ")
        .replace("engine (reference): ", "ref ")
        .replace("paper: ", "P ")
        .replace("feedforward", "ff")
        .replace("feedback", "fb")
        .replace(", simulation", if engine { "" } else { " sim" })
        .replace(", real", " real")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary_row(preset: &str, mode: &str, iou: f64) -> BTreeMap<String, String> {
        let mut r = BTreeMap::new();
        r.insert("mode".into(), mode.into());
        r.insert("planner.preset".into(), format!("\"{preset}\""));
        r.insert("runs".into(), "3".into());
        for (k, v) in [
            ("rmse_mm", 0.5),
            ("mae_mm", 0.3),
            ("overcut_pct", 7.0),
            ("undercut_pct", 20.0),
            ("iou", iou),
        ] {
            r.insert(format!("{k}_mean"), v.to_string());
            r.insert(format!("{k}_sd"), (v / 10.0).to_string());
        }
        r
    }

    #[test]
    fn the_sweep_builds_both_presets_and_modes_and_the_rows_follow_its_summary() {
        let s = crate::sweep::Sweep::from_text(&sweep_text(2), "<table3>", Path::new("scenarios")).unwrap();
        assert_eq!(s.configs.len(), 4);
        assert_eq!(s.runs().len(), 8);
        let presets: Vec<_> = s.configs.iter().map(|c| c.scenario.file.planner.clone()).collect();
        let reference = crate::planner::PlannerParams::preset("reference").unwrap();
        assert!(presets.contains(&reference) && presets.contains(&crate::planner::PlannerParams::default()));
        let summary: Vec<_> = PRESETS
            .iter()
            .flat_map(|p| [summary_row(p, "feedforward", 0.6), summary_row(p, "feedback", 0.75)])
            .collect();
        let rows = rows(&summary).unwrap();
        assert_eq!(rows.len(), 4 + PAPER.len());
        assert_eq!(rows[1].condition, "engine (default): feedback, simulation");
        assert!((rows[1].mean[4] - 75.0).abs() < 1e-9 && (rows[1].sd[4] - 7.5).abs() < 1e-9);
        assert_eq!(rows[4].condition, "paper: feedforward, simulation");
        let md = markdown(&rows);
        assert!(
            md.contains("| paper: feedback, real | — | 0.842 | 0.630 | 19.3 | 25.8 | 60.0 |"),
            "{md}"
        );
        assert!(md.contains("75.0 ± 7.5"), "{md}");
        assert_eq!(csv(&rows).lines().count(), 1 + rows.len());
        assert_eq!(short_label(&rows[1].condition), "def fb");
        assert_eq!(short_label(&rows[7].condition), "P fb real");
        // A missing preset × mode row is not papered over.
        assert!(super::rows(&summary[1..]).is_none());
    }
}
