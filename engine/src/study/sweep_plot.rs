//! What a sweep's `summary.png` shows, computed apart from the pixels: a [`PlotSpec`] of
//! panels, series and labels that [`crate::study::report::draw_sweep_summary`] draws and
//! `summary_plot.json` records, so a test (or a user's own plotting) reads the same
//! numbers the picture shows.
//!
//! Layout: one row of panels per metric (IoU, %OC, %UC); the x axis is the first swept
//! field whose value varies; a second varying field (and any further ones, combined)
//! splits the panels into columns — small multiples — up to [`MAX_FACETS`]; one series
//! per mode; each point is the mean over the configuration's seeds with an error bar of
//! ± 1 sd (the `_mean` and `_sd` columns of `summary.csv`).

use crate::error::{EngineError, Result};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;

/// Most columns of small multiples; beyond it the further fields are not separated (the
/// title says so).
pub const MAX_FACETS: usize = 6;

/// The metrics drawn, one row of panels each: `(summary column stem, title, axis
/// title, scale from the stored value to the axis)`.
pub const METRICS: [(&str, &str, &str, f64); 3] = [
    ("iou", "IoU", "IoU (%)", 100.0),
    ("overcut_pct", "overcut %OC", "%OC (% of objective volume)", 1.0),
    ("undercut_pct", "undercut %UC", "%UC (% of objective volume)", 1.0),
];

/// One point: a configuration's mean and sd over its seeds, on the axis's scale.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PlotPoint {
    /// Position on the x axis (the field's value, or its category's index).
    pub x: f64,
    /// Mean over the seeds.
    pub mean: f64,
    /// Standard deviation over the seeds (0 for one seed).
    pub sd: f64,
    /// Runs (seeds) behind the point.
    pub runs: usize,
    /// The configuration's index in `summary.csv`.
    pub config: u64,
}

/// One labelled series (one mode).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Series {
    /// The legend's label: the mode.
    pub label: String,
    /// Points in increasing x.
    pub points: Vec<PlotPoint>,
}

/// One panel: a metric, for one value of the facet fields.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Panel {
    /// The summary column stem (`iou`, `overcut_pct`, `undercut_pct`).
    pub metric: String,
    /// The panel's caption: the metric, and the facet value when there are facets.
    pub title: String,
    /// The y axis title, with its unit.
    pub y_title: String,
    /// The facet fields' values of this panel (`field = value, …`), if any.
    pub facet: Option<String>,
    /// One series per mode, in the order the modes first appear.
    pub series: Vec<Series>,
}

/// Everything `summary.png` shows.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PlotSpec {
    /// The figure's title.
    pub title: String,
    /// The legend's heading: the scenario and the seeds per point.
    pub legend_title: String,
    /// What the error bars are.
    pub error_bars: String,
    /// The field on the x axis (`None` when no swept field varies).
    pub x_field: Option<String>,
    /// The x axis title, with the field's unit.
    pub x_title: String,
    /// The x axis's category names when the field's values are not all numbers (points
    /// sit at the category's index).
    pub x_categories: Option<Vec<String>>,
    /// The fields that split the panels into columns.
    pub facet_fields: Vec<String>,
    /// Columns of panels (facet values; 1 without facets).
    pub columns: usize,
    /// Panels, row-major: each metric of [`METRICS`] across the facet values.
    pub panels: Vec<Panel>,
}

/// The axis title of a swept scenario field: its dotted name and its unit, read from the
/// unit suffix the scenario schema uses (`_mm`, `_deg`, `_pct`, `_j`, `_s`, …) or, for the
/// few fields whose name carries none, from `scenarios/README.md`'s description.
pub fn field_title(field: &str) -> String {
    let leaf = field.rsplit('.').next().unwrap_or(field);
    const DESCRIBED: [(&str, &str); 6] = [
        ("debris_loss_per_shot", "fraction of transmission lost per shot"),
        ("nodes", "tree nodes"),
        ("lambda", "undercut weight λ, no unit"),
        ("clean_every", "shots between window cleanings"),
        ("rescan_every", "shots between rescans"),
        ("max_shots", "shots"),
    ];
    const SUFFIXES: [(&str, &str); 9] = [
        ("_mm_per_j", "mm/J"),
        ("_mm3", "mm³"),
        ("_mm", "mm"),
        ("_deg", "°"),
        ("_rad", "rad"),
        ("_pct", "%"),
        ("_j", "J"),
        ("_hz", "Hz"),
        ("_s", "s"),
    ];
    let unit = DESCRIBED
        .iter()
        .find(|(name, _)| *name == leaf)
        .map(|(_, d)| *d)
        .or_else(|| SUFFIXES.iter().find(|(suf, _)| leaf.ends_with(suf)).map(|(_, u)| *u));
    match unit {
        Some(u) => format!("{field} ({u})"),
        None => format!("{field} (no unit)"),
    }
}

/// The swept columns of a sweep's output folder, in design order (`design.json`'s
/// `columns`, written by `Sweep::write_design`); without that file, the dotted columns
/// of the summary rows.
pub fn design_columns(out: &Path, rows: &[BTreeMap<String, String>]) -> Result<Vec<String>> {
    let p = out.join("design.json");
    if p.is_file() {
        let t = crate::input::read_text(&p, crate::input::MAX_CONFIG_BYTES, "a sweep's design.json")?;
        let v: serde_json::Value = serde_json::from_str(&t).map_err(|e| EngineError::Array {
            path: p.clone(),
            message: e.to_string(),
        })?;
        let cols = v["columns"].as_array().ok_or_else(|| EngineError::Array {
            path: p.clone(),
            message: "no `columns` array".into(),
        })?;
        return Ok(cols.iter().filter_map(|c| c.as_str().map(String::from)).collect());
    }
    let mut cols: Vec<String> = rows
        .iter()
        .flat_map(|r| r.keys().filter(|k| k.contains('.')).cloned())
        .collect();
    cols.sort();
    cols.dedup();
    Ok(cols)
}

fn order_of_first_appearance<'a>(values: impl Iterator<Item = &'a str>) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for v in values {
        if !out.iter().any(|o| o == v) {
            out.push(v.to_string());
        }
    }
    out
}

fn seeds_phrase(runs: &[usize]) -> String {
    let (lo, hi) = (
        runs.iter().copied().min().unwrap_or(0),
        runs.iter().copied().max().unwrap_or(0),
    );
    let n = if lo == hi {
        lo.to_string()
    } else {
        format!("{lo}–{hi}")
    };
    format!("{n} seed{} per point", if hi == 1 { "" } else { "s" })
}

/// The plot of a sweep's summary rows ([`crate::study::sweep::summarize`]); `columns` are the
/// swept fields in design order ([`design_columns`]). Pure: the rows in, the spec out.
pub fn plot_spec(rows: &[BTreeMap<String, String>], columns: &[String]) -> PlotSpec {
    let get = |r: &BTreeMap<String, String>, k: &str| r.get(k).cloned().unwrap_or_default();
    let varying: Vec<String> = columns
        .iter()
        .filter(|c| {
            order_of_first_appearance(rows.iter().filter_map(|r| r.get(c.as_str()).map(String::as_str))).len() > 1
        })
        .cloned()
        .collect();
    let x_field = varying.first().cloned();
    let mut facet_fields: Vec<String> = varying.iter().skip(1).cloned().collect();
    let facet_of = |r: &BTreeMap<String, String>, fields: &[String]| -> Option<String> {
        (!fields.is_empty()).then(|| {
            fields
                .iter()
                .map(|f| format!("{f} = {}", get(r, f)))
                .collect::<Vec<_>>()
                .join(", ")
        })
    };
    let mut facets = order_of_first_appearance(
        rows.iter()
            .filter_map(|r| facet_of(r, &facet_fields))
            .collect::<Vec<_>>()
            .iter()
            .map(String::as_str),
    );
    let mut unseparated = Vec::new();
    if facets.len() > MAX_FACETS {
        unseparated = std::mem::take(&mut facet_fields);
        facets.clear();
    }
    let x_raw: Vec<String> = rows
        .iter()
        .map(|r| x_field.as_ref().map(|f| get(r, f)).unwrap_or_default())
        .collect();
    let numeric: Option<Vec<f64>> = x_raw
        .iter()
        .map(|v| v.trim().parse::<f64>().ok().filter(|x| x.is_finite()))
        .collect();
    let (xs, x_categories) = match (&x_field, numeric) {
        (Some(_), Some(xs)) => (xs, None),
        _ => {
            let cats = order_of_first_appearance(x_raw.iter().map(String::as_str));
            let xs = x_raw
                .iter()
                .map(|v| cats.iter().position(|c| c == v).unwrap_or(0) as f64)
                .collect();
            let cats = if x_field.is_none() {
                vec!["all configurations".to_string()]
            } else {
                cats
            };
            (xs, Some(cats))
        }
    };
    let modes = order_of_first_appearance(rows.iter().filter_map(|r| r.get("mode").map(String::as_str)));
    let modes = if modes.is_empty() { vec![String::new()] } else { modes };
    let facet_keys: Vec<Option<String>> = if facets.is_empty() {
        vec![None]
    } else {
        facets.into_iter().map(Some).collect()
    };
    let mut panels = Vec::new();
    for (metric, name, y_title, scale) in METRICS {
        for facet in &facet_keys {
            let series = modes
                .iter()
                .map(|mode| {
                    let mut points: Vec<PlotPoint> = rows
                        .iter()
                        .zip(&xs)
                        .filter(|(r, _)| get(r, "mode") == *mode && facet_of(r, &facet_fields) == *facet)
                        .filter_map(|(r, &x)| {
                            let num = |k: String| r.get(&k).and_then(|v| v.parse::<f64>().ok());
                            Some(PlotPoint {
                                x,
                                mean: scale * num(format!("{metric}_mean"))?,
                                sd: scale * num(format!("{metric}_sd")).unwrap_or(0.0),
                                runs: get(r, "runs").parse().unwrap_or(0),
                                config: get(r, "config").parse().unwrap_or(0),
                            })
                        })
                        .collect();
                    points.sort_by(|a, b| a.x.total_cmp(&b.x));
                    Series {
                        label: if mode.is_empty() { "runs".into() } else { mode.clone() },
                        points,
                    }
                })
                .collect();
            panels.push(Panel {
                metric: metric.to_string(),
                title: match facet {
                    Some(f) => format!("{name} — {f}"),
                    None => name.to_string(),
                },
                y_title: y_title.to_string(),
                facet: facet.clone(),
                series,
            });
        }
    }
    let scenario =
        order_of_first_appearance(rows.iter().filter_map(|r| r.get("scenario").map(String::as_str))).join(", ");
    let runs: Vec<usize> = rows.iter().filter_map(|r| r.get("runs")?.parse().ok()).collect();
    let against = x_field.clone().unwrap_or_else(|| "mode".into());
    let mut title = format!("{scenario}: IoU, %OC and %UC against {against}");
    if !unseparated.is_empty() {
        title += &format!(" ({} also vary, not separated)", unseparated.join(", "));
    }
    PlotSpec {
        title,
        legend_title: format!("scenario {scenario}, {}", seeds_phrase(&runs)),
        error_bars: "mean ± 1 sd over seeds".into(),
        x_title: x_field.as_deref().map(field_title).unwrap_or_default(),
        x_field,
        x_categories,
        columns: facet_keys.len(),
        facet_fields,
        panels,
    }
}

/// Writes the spec as `summary_plot.json` in `out`.
pub fn write_json(out: &Path, spec: &PlotSpec) -> Result<()> {
    let p = out.join("summary_plot.json");
    let text = serde_json::to_string_pretty(spec).unwrap_or_default() + "\n";
    std::fs::write(&p, text).map_err(|source| EngineError::Write { path: p, source })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(config: u64, mode: &str, fields: &[(&str, &str)], iou: f64, runs: usize) -> BTreeMap<String, String> {
        let mut r = BTreeMap::new();
        r.insert("config".into(), config.to_string());
        r.insert("runs".into(), runs.to_string());
        r.insert("mode".into(), mode.into());
        r.insert("scenario".into(), "small_well".into());
        for (k, v) in fields {
            r.insert(k.to_string(), v.to_string());
        }
        r.insert("iou_mean".into(), iou.to_string());
        r.insert("iou_sd".into(), "0.01".into());
        r.insert("overcut_pct_mean".into(), "5.0".into());
        r.insert("overcut_pct_sd".into(), "1.0".into());
        r.insert("undercut_pct_mean".into(), "12.0".into());
        r.insert("undercut_pct_sd".into(), "2.0".into());
        r
    }

    #[test]
    fn one_field_gives_one_panel_per_metric_and_one_series_per_mode_against_the_field() {
        let f = "plant.debris_loss_per_shot";
        // Config order as a sweep writes it: design point major, mode minor.
        let rows: Vec<_> = [("0.06", 0.70), ("0.0", 0.80), ("0.03", 0.75)]
            .iter()
            .enumerate()
            .flat_map(|(k, (v, iou))| {
                [
                    row(2 * k as u64, "feedforward", &[(f, v)], *iou, 3),
                    row(2 * k as u64 + 1, "feedback", &[(f, v)], iou + 0.1, 3),
                ]
            })
            .collect();
        let s = plot_spec(&rows, &[f.to_string()]);
        assert_eq!(s.x_field.as_deref(), Some(f));
        assert_eq!(
            s.x_title,
            "plant.debris_loss_per_shot (fraction of transmission lost per shot)"
        );
        assert_eq!(s.x_categories, None);
        assert_eq!(s.columns, 1);
        assert_eq!(
            s.panels.iter().map(|p| p.metric.as_str()).collect::<Vec<_>>(),
            ["iou", "overcut_pct", "undercut_pct"]
        );
        assert_eq!(s.panels[0].y_title, "IoU (%)");
        let iou = &s.panels[0];
        assert_eq!(
            iou.series.iter().map(|s| s.label.as_str()).collect::<Vec<_>>(),
            ["feedforward", "feedback"]
        );
        let ff = &iou.series[0].points;
        assert_eq!(
            ff.iter().map(|p| p.x).collect::<Vec<_>>(),
            [0.0, 0.03, 0.06],
            "sorted by x"
        );
        assert!(
            (ff[0].mean - 80.0).abs() < 1e-9 && (ff[0].sd - 1.0).abs() < 1e-9,
            "IoU in %"
        );
        assert_eq!(ff[0].config, 2, "the point of debris 0.0 is config 2");
        assert!((iou.series[1].points[2].mean - 80.0).abs() < 1e-9, "feedback at 0.06");
        assert_eq!(s.legend_title, "scenario small_well, 3 seeds per point");
        assert!(s.title.contains("against plant.debris_loss_per_shot"), "{}", s.title);
    }

    #[test]
    fn a_second_varying_field_makes_small_multiples_and_a_constant_one_does_not() {
        let rows: Vec<_> = (0..4)
            .map(|k| {
                let nodes = if k < 2 { "500" } else { "900" };
                let lam = if k % 2 == 0 { "1.0" } else { "2.0" };
                row(
                    k,
                    "feedback",
                    &[
                        ("planner.nodes", nodes),
                        ("planner.lambda", lam),
                        ("run.max_shots", "40"),
                    ],
                    0.5,
                    2,
                )
            })
            .collect();
        let cols: Vec<String> = ["run.max_shots", "planner.lambda", "planner.nodes"]
            .map(String::from)
            .to_vec();
        let s = plot_spec(&rows, &cols);
        assert_eq!(
            s.x_field.as_deref(),
            Some("planner.lambda"),
            "first varying column in design order"
        );
        assert_eq!(s.facet_fields, ["planner.nodes"]);
        assert_eq!(s.columns, 2);
        assert_eq!(s.panels.len(), 6);
        assert_eq!(s.panels[0].facet.as_deref(), Some("planner.nodes = 500"));
        assert_eq!(s.panels[1].title, "IoU — planner.nodes = 900");
        assert_eq!(s.panels[1].series[0].points.len(), 2);
    }

    #[test]
    fn values_that_are_not_numbers_become_categories() {
        let rows = vec![
            row(0, "feedback", &[("scan.source", "\"oct\"")], 0.5, 1),
            row(1, "feedback", &[("scan.source", "\"direct\"")], 0.6, 1),
        ];
        let s = plot_spec(&rows, &["scan.source".to_string()]);
        assert_eq!(
            s.x_categories,
            Some(vec!["\"oct\"".to_string(), "\"direct\"".to_string()])
        );
        assert_eq!(
            s.panels[0].series[0].points.iter().map(|p| p.x).collect::<Vec<_>>(),
            [0.0, 1.0]
        );
        assert_eq!(s.legend_title, "scenario small_well, 1 seed per point");
    }

    #[test]
    fn field_titles_carry_units() {
        assert_eq!(field_title("plant.pointing_sd_mm"), "plant.pointing_sd_mm (mm)");
        assert_eq!(field_title("planner.tilt_max_deg"), "planner.tilt_max_deg (°)");
        assert_eq!(field_title("laser.a_mm_per_j"), "laser.a_mm_per_j (mm/J)");
        assert_eq!(field_title("laser.exposure_s"), "laser.exposure_s (s)");
        assert_eq!(field_title("planner.horizon"), "planner.horizon (no unit)");
    }
}
