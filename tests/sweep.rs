//! `rats sweep` and `rats sweep summarize`, end to end.

use crate::util::*;
use std::path::Path;

fn results_without_timing(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("results.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let keep: Vec<usize> = (0..header.len())
        .filter(|&i| !rats_engine::study::sweep::TIMING_COLUMNS.contains(&header[i]))
        .collect();
    std::iter::once(lines.clone().count().to_string())
        .chain(text.lines().map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            keep.iter()
                .map(|&i| c.get(i).copied().unwrap_or(""))
                .collect::<Vec<_>>()
                .join(",")
        }))
        .collect()
}

#[test]
fn three_shards_merged_equal_one_sweep_and_a_restart_skips_done_runs() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("small.toml"),
        SMALL
            .replace("nodes = 1200", "nodes = 300")
            .replace("max_shots = 60", "max_shots = 12"),
    )
    .unwrap();
    let sweep = dir.path().join("sweep.toml");
    std::fs::write(
        &sweep,
        "scenario = \"small.toml\"\nseeds = [1, 2, 3]\n[grid]\n\"plant.debris_loss_per_shot\" = [0.0, 0.05]\n",
    )
    .unwrap();
    let (a, b) = (dir.path().join("sharded"), dir.path().join("whole"));
    for i in 0..3 {
        let shard = format!("{i}/3");
        let o = rats(&[
            "sweep",
            sweep.to_str().unwrap(),
            "--out",
            a.to_str().unwrap(),
            "--shard",
            &shard,
            "--jobs",
            "1",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let o = rats(&[
        "sweep",
        sweep.to_str().unwrap(),
        "--out",
        b.to_str().unwrap(),
        "--jobs",
        "2",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("6 runs done now"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    let o = rats(&["sweep", "summarize", a.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(a.join("summary.png").exists() && a.join("summary.csv").exists());
    let ra = results_without_timing(&a);
    assert_eq!(ra[0], "6", "six runs");
    assert_eq!(ra, results_without_timing(&b), "3 shards merged = one sweep");
    // Restart: nothing is run again.
    let o = rats(&["sweep", sweep.to_str().unwrap(), "--out", b.to_str().unwrap()]);
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("0 runs done now, 6 already done"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
}

#[test]
fn a_sweep_over_a_missing_field_fails_before_any_run() {
    let dir = tempfile::tempdir().unwrap();
    let sweep = dir.path().join("sweep.toml");
    std::fs::write(
        &sweep,
        "scenario = \"square_well\"\nseeds = [1]\n[grid]\n\"plant.debris\" = [0.1]\n",
    )
    .unwrap();
    let out = dir.path().join("out");
    let o = rats(&["sweep", sweep.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("debris") && stderr(&o).contains("sweep.toml"),
        "{}",
        stderr(&o)
    );
    assert!(!out.join("runs").exists(), "no run started");
}

#[test]
fn summarize_of_small_debris_plots_each_metric_against_debris_loss_one_series_per_mode() {
    // One seed of every configuration of the example sweep (`--shard 0/25`: its 25 seeds
    // per configuration are consecutive runs), then the summary's plot description.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let sweep = concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios/sweeps/small_debris.toml");
    let o = rats(&[
        "sweep",
        sweep,
        "--out",
        out.to_str().unwrap(),
        "--shard",
        "0/25",
        "--jobs",
        "2",
        "--backend",
        "cpu",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = rats(&["sweep", "summarize", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let spec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary_plot.json")).unwrap()).unwrap();
    assert_eq!(spec["x_field"], "plant.debris_loss_per_shot");
    assert_eq!(
        spec["x_title"],
        "plant.debris_loss_per_shot (fraction of transmission lost per shot)"
    );
    assert_eq!(spec["legend_title"], "scenario small_well, 1 seed per point");
    assert_eq!(spec["columns"], 1, "one swept field: no small multiples");
    let panels = spec["panels"].as_array().unwrap();
    let metrics: Vec<&str> = panels.iter().map(|p| p["metric"].as_str().unwrap()).collect();
    assert_eq!(metrics, ["iou", "overcut_pct", "undercut_pct"]);
    let y: Vec<&str> = panels.iter().map(|p| p["y_title"].as_str().unwrap()).collect();
    assert_eq!(
        y,
        ["IoU (%)", "%OC (% of objective volume)", "%UC (% of objective volume)"]
    );
    // summary.csv's means, per (mode, debris level), against what each panel plots.
    let csv = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<String>> = lines.map(|l| l.split(',').map(String::from).collect()).collect();
    assert_eq!(rows.len(), 8, "4 debris levels × 2 modes");
    for (p, scale) in panels.iter().zip([100.0, 1.0, 1.0]) {
        let series = p["series"].as_array().unwrap();
        let labels: Vec<&str> = series.iter().map(|s| s["label"].as_str().unwrap()).collect();
        assert_eq!(labels, ["feedforward", "feedback"], "{}", p["metric"]);
        for s in series {
            let xs: Vec<f64> = s["points"]
                .as_array()
                .unwrap()
                .iter()
                .map(|q| q["x"].as_f64().unwrap())
                .collect();
            assert_eq!(xs, [0.0, 0.03, 0.06, 0.09]);
            for q in s["points"].as_array().unwrap() {
                let r = rows
                    .iter()
                    .find(|r| {
                        r[col("mode")] == s["label"].as_str().unwrap()
                            && (r[col("plant.debris_loss_per_shot")].parse::<f64>().unwrap() - q["x"].as_f64().unwrap())
                                .abs()
                                < 1e-12
                    })
                    .unwrap();
                let mean: f64 = r[col(&format!("{}_mean", p["metric"].as_str().unwrap()))]
                    .parse()
                    .unwrap();
                assert!((q["mean"].as_f64().unwrap() - scale * mean).abs() < 1e-9, "{p} {q}");
                assert_eq!(q["runs"], 1);
            }
        }
    }
    assert!(out.join("summary.png").exists());
}
