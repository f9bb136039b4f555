//! `rats table3`: the paper's Table III (the 6 × 6 × 2 mm square well) from this engine,
//! beside the paper's rows.
//!
//! The runs are one sweep ([`sweep_text`]): the built-in `square_well`, feedforward and
//! feedback, seeds `1..=n`, stopped at 15 % and at the paper's 25 % residual, in four
//! [`CASES`]: both planner presets (`default`, and `reference`, which mirrors the reference
//! code: [`crate::plan::PlannerParams::preset`], without self-calibration and with the
//! nominal transmission), each against the **ideal plant** (the planner's own model, as the
//! paper's simulation rows ran it) and against the **default plant** (this engine's
//! simulated rig, not the paper's simulation). Feedforward and feedback on one seed see the
//! same plant draws (common random numbers), so their difference is paired (`paired.csv`
//! of the sweep). [`rows`] turns the sweep's `summary.csv` rows into Table III rows (mean
//! ± sd over seeds); [`draw`] plots IoU and %OC of every row.
//!
//! The paper's IoU column does not satisfy IoU = (1 − UC)/(1 + OC), which SPEC §5's
//! definitions give exactly (feedforward, real: (1 − 0.473)/1.098 = 0.48 against 21.1
//! printed), so %OC, %UC and RMSE are the comparable columns ([`NOTE`]).

use crate::study::report::ReportError;
use plotters::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;

/// The paper's Table III (SPEC §11): condition, RMSE (mm), MAE (mm), %OC, %UC, IoU %. Its
/// simulation rows ran the model as the plant and stopped at 25 % residual.
pub const PAPER: [(&str, [f64; 5]); 4] = [
    (
        "paper: feedforward, simulation (model as plant, 25 %)",
        [0.798, 0.554, 15.0, 24.7, 62.3],
    ),
    ("paper: feedforward, real", [1.007, 0.797, 9.8, 47.3, 21.1]),
    (
        "paper: feedback, simulation (model as plant, 25 %)",
        [1.199, 0.842, 37.1, 23.3, 60.0],
    ),
    ("paper: feedback, real", [0.842, 0.630, 19.3, 25.8, 60.0]),
];

/// The table's footnote.
pub const NOTE: &str = "The paper's IoU column does not satisfy IoU = (1 − UC)/(1 + OC), which its own \
definitions give (feedforward, real: (1 − 0.473)/1.098 = 0.48 against 21.1 printed): compare %OC, %UC \
and RMSE. Ideal-plant rows are the counterpart of the paper's simulation rows (the model as plant); \
default-plant rows run this engine's simulated rig, which is not the planner's model.";

/// The planner presets compared.
pub const PRESETS: [&str; 2] = ["default", "reference"];

/// The stop values (% residual undercut): this engine's default and the paper's.
pub const STOPS: [f64; 2] = [15.0, 25.0];

/// The table's cases: `(name, preset, ideal plant, extra overrides)`.
pub const CASES: [(&str, &str, bool, &str); 4] = [
    ("default preset, ideal plant", "default", true, ""),
    ("default preset, default plant", "default", false, ""),
    (
        "reference preset, ideal plant",
        "reference",
        true,
        ", \"run.self_calibrate\" = false, \"rig_model.debris_loss_max_per_shot\" = 0.0",
    ),
    (
        "reference preset, default plant",
        "reference",
        false,
        ", \"run.self_calibrate\" = false, \"rig_model.debris_loss_max_per_shot\" = 0.0",
    ),
];

/// The sweep behind the table: `square_well`, both modes, seeds `1..=seeds`, both stop
/// values, every case of [`CASES`].
pub fn sweep_text(seeds: u64) -> String {
    let stops = STOPS.map(|s| format!("{s:.1}")).join(", ");
    let mut t = format!(
        "# rats table3: the paper's Table III case, both planner presets, ideal and default plant.\n\
         scenario = \"square_well\"\n\
         seeds = {{ first = 1, count = {seeds} }}\n\
         modes = [\"feedforward\", \"feedback\"]\n\
         [grid]\n\
         \"run.stop_uc_pct\" = [{stops}]\n"
    );
    for (name, preset, ideal, extra) in CASES {
        t += &format!(
            "[[cases]]\nname = \"{name}\"\nideal = {ideal}\nset = {{ \"planner.preset\" = \"{preset}\"{extra} }}\n"
        );
    }
    t
}

/// One row of the table: mean and sd over the runs (sd 0 and `runs` 0 for the paper's).
#[derive(Clone, Debug, PartialEq)]
pub struct Row {
    /// What the row is (`engine, default preset, ideal plant: feedback`, `paper: …`).
    pub condition: String,
    /// The stop value (% residual; the paper's simulation rows: 25).
    pub stop_pct: Option<f64>,
    /// Runs averaged (0: a paper row).
    pub runs: usize,
    /// RMSE, MAE (mm), %OC, %UC, IoU % — means.
    pub mean: [f64; 5],
    /// Their sds over seeds.
    pub sd: [f64; 5],
}

/// Table III rows from a sweep summary (`sweep::summarize`'s rows, from [`sweep_text`]):
/// the engine's rows (case, then mode, then stop value), then the paper's. `None` when a
/// row is missing (runs not finished).
pub fn rows(summary: &[BTreeMap<String, String>]) -> Option<Vec<Row>> {
    let num = |r: &BTreeMap<String, String>, k: &str| r.get(k).and_then(|v| v.parse::<f64>().ok());
    let mut out = Vec::new();
    for (case, ..) in CASES {
        for mode in ["feedforward", "feedback"] {
            for stop in STOPS {
                let r = summary.iter().find(|r| {
                    r.get("mode").map(String::as_str) == Some(mode)
                        // summary.csv writes a cell's commas as semicolons.
                        && r.get("case").map(String::as_str) == Some(case.replace(',', ";").as_str())
                        && r.get("run.stop_uc_pct").and_then(|v| v.parse::<f64>().ok()) == Some(stop)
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
                    condition: format!("engine, {case}: {mode}"),
                    stop_pct: Some(stop),
                    runs: num(r, "runs").unwrap_or(0.0) as usize,
                    mean: pick("mean"),
                    sd: pick("sd"),
                });
            }
        }
    }
    out.extend(PAPER.iter().map(|(c, v)| Row {
        condition: c.to_string(),
        stop_pct: c.contains("simulation").then_some(25.0),
        runs: 0,
        mean: *v,
        sd: [0.0; 5],
    }));
    Some(out)
}

/// The rows as a Markdown table (mean ± sd over seeds for the engine's rows).
pub fn markdown(rows: &[Row]) -> String {
    let mut s = String::from(
        "| condition | stop % | runs | RMSE mm | MAE mm | %OC | %UC | IoU % |\n|---|---|---|---|---|---|---|---|\n",
    );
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
        let stop = r.stop_pct.map(|v| format!("{v:.0}")).unwrap_or_else(|| "—".into());
        s += &format!(
            "| {} | {stop} | {runs} | {} | {} | {} | {} | {} |\n",
            r.condition,
            cell(0, 3),
            cell(1, 3),
            cell(2, 1),
            cell(3, 1),
            cell(4, 1)
        );
    }
    s += &format!("\n{NOTE}\n");
    s
}

/// The rows as CSV (`condition,runs,rmse_mm,rmse_mm_sd,…`).
pub fn csv(rows: &[Row]) -> String {
    let names = ["rmse_mm", "mae_mm", "overcut_pct", "undercut_pct", "iou_pct"];
    let mut s = String::from("condition,stop_pct,runs");
    for n in names {
        s += &format!(",{n},{n}_sd");
    }
    s.push('\n');
    for r in rows {
        let stop = r.stop_pct.map(|v| v.to_string()).unwrap_or_default();
        s += &format!("\"{}\",{stop},{}", r.condition, r.runs);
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
    crate::study::report::register_font()?;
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
        format!("def / ref: default / reference planner preset (blue / orange, mean ± sd over {runs} seeds), id / rig: ideal / default plant, stop 15 or 25 %; P: the paper (grey); ff / fb: feedforward / feedback"),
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
        let labels: Vec<String> = rows.iter().map(short_label).collect();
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

/// A bar's label: `def id fb 15`, `ref rig ff 25`, `P fb real`, …
fn short_label(r: &Row) -> String {
    let mut l = r
        .condition
        .replace("engine, default preset, ", "def ")
        .replace("engine, reference preset, ", "ref ")
        .replace("ideal plant: ", "id ")
        .replace("default plant: ", "rig ")
        .replace("paper: ", "P ")
        .replace("feedforward", "ff")
        .replace("feedback", "fb")
        .replace(", simulation (model as plant, 25 %)", " sim")
        .replace(", real", " real");
    if let (Some(stop), true) = (r.stop_pct, r.runs > 0) {
        l += &format!(" {stop:.0}");
    }
    l
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary_row(case: &str, mode: &str, stop: f64, iou: f64) -> BTreeMap<String, String> {
        let mut r = BTreeMap::new();
        r.insert("mode".into(), mode.into());
        // As summary.csv writes it: commas as semicolons.
        r.insert("case".into(), case.replace(',', ";"));
        r.insert("run.stop_uc_pct".into(), format!("{stop:.1}"));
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
    fn the_sweep_builds_every_case_mode_and_stop_and_the_rows_follow_its_summary() {
        let s = crate::study::sweep::Sweep::from_text(&sweep_text(2), "<table3>", Path::new("scenarios")).unwrap();
        assert_eq!(s.configs.len(), CASES.len() * 2 * STOPS.len());
        assert_eq!(s.runs().len(), 2 * s.configs.len());
        let reference = crate::plan::PlannerParams::preset("reference").unwrap();
        for c in &s.configs {
            let (_, preset, ideal, _) = CASES.iter().find(|k| Some(k.0) == c.case.as_deref()).unwrap();
            assert_eq!(c.ideal, *ideal);
            let f = &c.scenario.file;
            if *preset == "reference" {
                // The reference code plans with the nominal model: no self-calibration, the
                // nominal transmission.
                assert_eq!(f.planner, reference);
                assert!(!f.run.self_calibrate && f.rig_model.debris_loss_max_per_shot == 0.0);
            } else {
                assert_eq!(f.planner, crate::plan::PlannerParams::default());
                assert!(f.run.self_calibrate);
            }
        }
        let summary: Vec<_> = CASES
            .iter()
            .flat_map(|(c, ..)| {
                STOPS.iter().flat_map(move |&stop| {
                    [
                        summary_row(c, "feedforward", stop, 0.6),
                        summary_row(c, "feedback", stop, 0.75),
                    ]
                })
            })
            .collect();
        let rows = rows(&summary).unwrap();
        assert_eq!(rows.len(), CASES.len() * 4 + PAPER.len());
        assert_eq!(rows[2].condition, "engine, default preset, ideal plant: feedback");
        assert_eq!(rows[2].stop_pct, Some(15.0));
        assert!((rows[2].mean[4] - 75.0).abs() < 1e-9 && (rows[2].sd[4] - 7.5).abs() < 1e-9);
        assert_eq!(
            rows[16].condition,
            "paper: feedforward, simulation (model as plant, 25 %)"
        );
        let md = markdown(&rows);
        assert!(
            md.contains("| paper: feedback, real | — | — | 0.842 | 0.630 | 19.3 | 25.8 | 60.0 |"),
            "{md}"
        );
        assert!(md.contains("75.0 ± 7.5") && md.contains("(1 − 0.473)/1.098"), "{md}");
        assert_eq!(csv(&rows).lines().count(), 1 + rows.len());
        assert_eq!(short_label(&rows[2]), "def id fb 15");
        assert_eq!(short_label(&rows[19]), "P fb real");
        // A missing row is not papered over.
        assert!(super::rows(&summary[1..]).is_none());
    }
}
