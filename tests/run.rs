//! `rats run`, `rats plan`, `rats bench`, `rats report`, the backends and the scenario
//! errors, end to end.

use crate::util::*;

#[test]
fn run_json_prints_the_metrics_contract_and_writes_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let sc = scenario(dir.path(), SMALL);
    let out = dir.path().join("out");
    let o = rats(&[
        "run",
        sc.to_str().unwrap(),
        "--mode",
        "feedback",
        "--seed",
        "3",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m: serde_json::Value = serde_json::from_slice(&o.stdout).expect("stdout is exactly one JSON object");
    for key in [
        "scenario",
        "mode",
        "seed",
        "backend",
        "shots",
        "replans",
        "stop_reason",
        "rmse_mm",
        "mae_mm",
        "overcut_pct",
        "undercut_pct",
        "iou",
        "objective_volume_mm3",
        "removed_volume_mm3",
        "predicted_iou",
        "predicted_constraint_violations",
        "true_constraint_violations",
        "evaluations",
        "evaluations_per_s",
        "wall_s",
    ] {
        assert!(m.get(key).is_some(), "metrics.json lacks {key}: {m}");
    }
    assert_eq!(
        (m["scenario"].as_str(), m["mode"].as_str(), m["seed"].as_u64()),
        (Some("small_well"), Some("feedback"), Some(3))
    );
    let iou = m["iou"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&iou) && iou > 0.5, "{m}");
    assert!((m["objective_volume_mm3"].as_f64().unwrap() - 13.5).abs() < 1e-6);
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(file, m);
    let csv = std::fs::read_to_string(out.join("shots.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("x_mm,y_mm,z_mm,tilt_x_rad,tilt_y_rad,duty_pct,energy_j")
    );
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len() as u64, m["shots"].as_u64().unwrap());
    for r in &rows {
        assert_eq!(r.len(), 7);
        assert!(r[3].abs() <= 0.1746 && r[4].abs() <= 0.1746, "tilt over 10°: {r:?}");
        assert!(
            (0.0..=100.0).contains(&r[5]) && r[6] > 0.0 && r[6] <= 11.05 + 1e-9,
            "{r:?}"
        );
    }
    let npy = std::fs::read(out.join("final_surface.npy")).unwrap();
    assert_eq!(&npy[..6], b"\x93NUMPY");
}

#[test]
fn same_seed_and_any_thread_count_give_byte_identical_shots() {
    let dir = tempfile::tempdir().unwrap();
    let sc = scenario(dir.path(), SMALL);
    let run = |name: &str, threads: &str| {
        let out = dir.path().join(name);
        let o = rats_env(
            &[
                "run",
                sc.to_str().unwrap(),
                "--seed",
                "7",
                "--out",
                out.to_str().unwrap(),
                "--json",
            ],
            &[("RAYON_NUM_THREADS", threads)],
        );
        assert!(o.status.success(), "{}", stderr(&o));
        std::fs::read(out.join("shots.csv")).unwrap()
    };
    let a = run("a", "2");
    assert_eq!(a, run("b", "2"), "same seed twice");
    assert_eq!(a, run("c", "1"), "one thread vs two");
    let o = rats(&[
        "run",
        sc.to_str().unwrap(),
        "--seed",
        "8",
        "--out",
        dir.path().join("d").to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success());
    assert_ne!(
        a,
        std::fs::read(dir.path().join("d/shots.csv")).unwrap(),
        "another seed"
    );
}

#[test]
fn table_row_and_summary_on_stdout() {
    let dir = tempfile::tempdir().unwrap();
    let sc = scenario(dir.path(), SMALL);
    let o = rats(&[
        "run",
        sc.to_str().unwrap(),
        "--mode",
        "feedforward",
        "--ideal",
        "--out",
        dir.path().join("o").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(
        s.contains("IoU%") && s.contains("feedforward, simulation (ideal plant)") && s.contains("stop: "),
        "{s}"
    );
}

#[test]
fn unknown_field_is_an_error_naming_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let sc = scenario(dir.path(), &SMALL.replace("nodes = 1200", "nodes = 1200\nnodez = 3"));
    let o = rats(&["run", sc.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(
        e.contains("scenario.toml") && e.contains("nodez") && !e.contains("panicked"),
        "{e}"
    );
}

#[test]
fn bad_value_is_an_error_naming_field_and_value() {
    let dir = tempfile::tempdir().unwrap();
    let sc = scenario(dir.path(), &SMALL.replace("depth_mm = 1.5", "depth_mm = nan"));
    let o = rats(&["run", sc.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(e.contains("objective.depth_mm") && e.contains("NaN"), "{e}");
    let o = rats(&["run", "no/such/scenario.toml"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("no/such/scenario.toml"));
}

#[test]
fn plan_prints_shots_and_predicted_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let sc = scenario(dir.path(), SMALL);
    let o = rats(&["plan", sc.to_str().unwrap(), "--seed", "2", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let shots = v["shots"].as_array().unwrap();
    assert!(!shots.is_empty());
    assert!(v["best_cost_mm"].as_f64().unwrap() < v["root_cost_mm"].as_f64().unwrap());
    assert!(v["predicted"]["iou"].as_f64().unwrap() > 0.0);
    assert_eq!(v["predicted"]["constraint_violations"].as_u64(), Some(0));
}

#[test]
fn bench_reports_its_keys() {
    let o = rats(&["bench", "--nodes", "400", "--repeat", "1", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for key in [
        "nodes",
        "evaluations",
        "evaluations_per_s",
        "tree_ms",
        "peak_rss_mib",
        "threads",
        "batch_evaluations_per_s",
        "incidence_batch_evaluations_per_s",
    ] {
        assert!(v.get(key).is_some(), "{key}: {v}");
    }
    // Which CPU and kernel copy produced the figures, chosen how, and the measurement.
    let kernels = v["cpu_kernels"].as_str().unwrap_or_default();
    assert!(kernels.contains("-cell windows"), "cpu_kernels: {v}");
    assert!(!v["cpu"].as_str().unwrap_or_default().is_empty(), "cpu: {v}");
    let copy = v["kernel_copy"].as_str().unwrap_or_default();
    assert!(["baseline", "avx2", "avx512"].contains(&copy), "kernel_copy: {v}");
    assert_eq!(v["kernel_copy_how"].as_str(), Some("measured"), "{v}");
    assert!(v["kernel_copy_ns_per_shot"][copy].as_f64().unwrap_or(0.0) > 0.0, "{v}");
    assert_eq!(v["tree_ms_spread"]["n"].as_u64(), Some(1), "one repeat: {v}");
    assert!(
        v["incidence_batch_evaluations_per_s"].as_f64().unwrap_or(0.0) > 0.0,
        "{v}"
    );
    assert_eq!(v["nodes"].as_u64(), Some(400));
    assert!(v["evaluations"].as_u64().unwrap() >= 399 && v["peak_rss_mib"].as_f64().unwrap() > 0.0);
}

#[test]
fn a_requested_kernel_copy_runs_and_plans_the_same_bits() {
    let plan = |copy: &str| {
        let o = rats_env(
            &["plan", "small_well", "--json", "--backend", "cpu"],
            &[("RATS_KERNEL_COPY", copy)],
        );
        assert!(o.status.success(), "{copy}: {}", stderr(&o));
        let mut v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        v.as_object_mut()
            .unwrap()
            .retain(|k, _| !["tree_ms", "evaluations_per_s", "wall_s"].contains(&k.as_str()));
        v
    };
    let base = plan("baseline");
    assert_eq!(base, plan("avx2"), "the copies plan the same bits");
    assert_eq!(base, plan("avx512"));
    let o = rats_env(
        &["bench", "--nodes", "50", "--repeat", "1", "--json"],
        &[("RATS_KERNEL_COPY", "baseline")],
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        (v["kernel_copy"].as_str(), v["kernel_copy_how"].as_str()),
        (Some("baseline"), Some("RATS_KERNEL_COPY"))
    );
    let o = rats_env(
        &["bench", "--nodes", "50", "--repeat", "1", "--json"],
        &[("RATS_KERNEL_COPY", "sse9")],
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(
        v["kernel_copy_how"].as_str().unwrap_or_default().contains("refused"),
        "{v}"
    );
}

#[test]
fn bench_times_the_replans_of_a_scenarios_first_rescans() {
    let dir = tempfile::tempdir().unwrap();
    let sc = scenario(dir.path(), &SMALL.replace("nodes = 1200", "nodes = 200"));
    let o = rats(&[
        "bench",
        "--scenario",
        sc.to_str().unwrap(),
        "--rescans",
        "2",
        "--seeds",
        "1,2",
        "--repeat",
        "1",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let per_seed = v["per_seed"].as_array().unwrap();
    assert_eq!(per_seed.len(), 2, "{v}");
    let counted: u64 = per_seed.iter().map(|s| s["replan_ms"]["count"].as_u64().unwrap()).sum();
    assert_eq!(
        v["replan_ms"]["count"].as_u64(),
        Some(counted),
        "the pooled figure holds every seed's replans"
    );
    assert!(counted >= 2 * 3, "the first plan and one per rescan, at least: {v}");
    let l = &v["replan_ms"];
    let (med, p95, max) = (
        l["median"].as_f64().unwrap(),
        l["p95"].as_f64().unwrap(),
        l["max"].as_f64().unwrap(),
    );
    assert!(0.0 < med && med <= p95 && p95 <= max, "{v}");
    assert!(v["cpu"].is_string() && v["kernel_copy"].is_string(), "{v}");
    // A scenario that is none is a clear error.
    let o = rats(&["bench", "--scenario", "no_such_scene"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("no_such_scene"), "{}", stderr(&o));
}

#[test]
fn builtin_scenarios_plan_by_name() {
    for name in ["square_well", "subsurface_sphere", "ex_vivo_4x4"] {
        let o = rats(&["plan", name, "--json"]);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(v["scenario"].as_str(), Some(name));
        assert_eq!(v["predicted"]["constraint_violations"].as_u64(), Some(0), "{name}");
    }
}

#[test]
fn backend_gpu_without_an_adapter_is_a_clear_error() {
    // WGPU_BACKEND=metal leaves no usable backend on Linux: no adapter at all.
    let o = rats_env(
        &["plan", "square_well", "--backend", "gpu"],
        &[("WGPU_BACKEND", "metal")],
    );
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(e.contains("--backend gpu") && e.contains("no GPU adapter"), "{e}");
    // auto quietly takes the CPU then.
    let o = rats_env(
        &["plan", "square_well", "--backend", "auto", "--json"],
        &[("WGPU_BACKEND", "metal")],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["backend"].as_str(), Some("cpu"));
}

#[test]
fn gpu_and_cpu_backends_give_the_same_metrics_within_the_plant_noise() {
    if !gpu_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let sc = scenario(dir.path(), SMALL);
    let go = |backend: &str, seed: u32| {
        let out = dir.path().join(format!("{backend}-{seed}"));
        let seed = seed.to_string();
        let o = rats(&[
            "run",
            sc.to_str().unwrap(),
            "--seed",
            &seed,
            "--backend",
            backend,
            "--out",
            out.to_str().unwrap(),
            "--json",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let m: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        (m, std::fs::read(out.join("shots.csv")).unwrap())
    };
    let seeds = [5, 6, 7, 8];
    let cpu: Vec<_> = seeds.iter().map(|&s| go("cpu", s)).collect();
    let gpu: Vec<_> = seeds.iter().map(|&s| go("gpu", s)).collect();
    assert!(gpu.iter().all(|(m, _)| m["backend"].as_str() == Some("gpu")));
    let adapter = &gpu[0].0["adapter"];
    assert!(adapter.as_str().is_some_and(|a| !a.is_empty()));
    eprintln!("run parity on adapter {adapter}");
    // Plans agree until the first near-tie, then diverge (see README, Backends), so the two
    // backends' runs of one seed are two draws of the plant's noise: compare their means
    // over four seeds, within 3 sd of that mean difference (0.71 σ, σ the CPU backend's
    // seed-to-seed standard deviation on this scenario: IoU 0.020, %OC 1.6, %UC 2.0,
    // RMSE 0.020 mm over seeds 1–12 at cf0cf8f).
    for (k, sd) in [
        ("iou", 0.020),
        ("overcut_pct", 1.6),
        ("undercut_pct", 2.0),
        ("rmse_mm", 0.020),
    ] {
        let mean = |runs: &[(serde_json::Value, Vec<u8>)]| {
            runs.iter().map(|(m, _)| m[k].as_f64().unwrap()).sum::<f64>() / runs.len() as f64
        };
        let (c, g) = (mean(&cpu), mean(&gpu));
        let tol = 3.0 * 0.71 * sd;
        eprintln!("{k}: mean over seeds {seeds:?}: cpu {c} gpu {g}");
        assert!((c - g).abs() <= tol, "{k}: {c} (cpu) vs {g} (gpu), tolerance {tol}");
    }
    for (s, ((_, a), (_, b))) in seeds.iter().zip(cpu.iter().zip(&gpu)) {
        let same = a.iter().zip(b).take_while(|(x, y)| x == y).count();
        eprintln!("seed {s}: shots.csv identical for the first {same} bytes");
    }
}

/// Whether a GPU adapter exists; with RATS_REQUIRE_GPU=1 (CI) a missing one fails.
fn gpu_available() -> bool {
    let o = rats(&[
        "bench",
        "--backend",
        "gpu",
        "--nodes",
        "2",
        "--repeat",
        "1",
        "--batches",
        "1",
        "--json",
    ]);
    if o.status.success() {
        return true;
    }
    if std::env::var("RATS_REQUIRE_GPU").is_ok_and(|v| v == "1") {
        panic!("RATS_REQUIRE_GPU=1 but the GPU backend is unavailable: {}", stderr(&o));
    }
    eprintln!("SKIPPED (no GPU adapter): {}", stderr(&o));
    false
}

#[test]
fn run_writes_a_report_png_and_rats_report_redraws_it() {
    let dir = tempfile::tempdir().unwrap();
    let sc = scenario(dir.path(), SMALL);
    let out = dir.path().join("out");
    let o = rats(&["run", sc.to_str().unwrap(), "--out", out.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    if stderr(&o).contains("no font for the report") && std::env::var("RATS_REQUIRE_FONT").map_or(true, |v| v != "1") {
        eprintln!(
            "SKIPPED (no TrueType font; install fonts-dejavu-core, or set RATS_REQUIRE_FONT=1 to fail): {}",
            stderr(&o)
        );
        return;
    }
    assert!(!stderr(&o).contains("report.png not written"), "{}", stderr(&o));
    let png = std::fs::read(out.join("report.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let progress = std::fs::read_to_string(out.join("progress.csv")).unwrap();
    let shots: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        progress.lines().count() as u64,
        shots["shots"].as_u64().unwrap() + 2,
        "header + row 0 + one per shot"
    );
    std::fs::remove_file(out.join("report.png")).unwrap();
    let o = rats(&["report", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(out.join("report.png").exists());
    // A folder written before the constraint layers (no constraint files, no clearance in
    // metrics.json) is redrawn too.
    for f in ["constraint.npy", "plan_constraint.npy", "report.png"] {
        std::fs::remove_file(out.join(f)).unwrap();
    }
    let mut m: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    for k in [
        "min_clearance_mm",
        "clearance_margin_mm",
        "plan_constraint_above_true_mm",
        "replan_ms",
    ] {
        m.as_object_mut().unwrap().remove(k);
    }
    std::fs::write(out.join("metrics.json"), m.to_string()).unwrap();
    let o = rats(&["report", out.to_str().unwrap()]);
    assert!(o.status.success(), "an old run folder: {}", stderr(&o));
    assert!(out.join("report.png").exists());
    // A folder that is not a run is a clear error.
    let o = rats(&["report", dir.path().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("metrics.json"), "{}", stderr(&o));
}

#[cfg(feature = "rerun")]
#[test]
fn rerun_recording_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let sc = scenario(dir.path(), SMALL);
    let rrd = dir.path().join("run.rrd");
    let o = rats(&[
        "run",
        sc.to_str().unwrap(),
        "--out",
        dir.path().join("o").to_str().unwrap(),
        "--rerun",
        rrd.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!stderr(&o).contains("recording stopped early"), "{}", stderr(&o));
    let bytes = std::fs::read(&rrd).unwrap();
    // rerun's file header starts with its magic "RRF2".
    assert_eq!(&bytes[..4], b"RRF2", "not an .rrd file");
    assert!(
        bytes.len() > 50_000,
        "suspiciously small recording: {} bytes",
        bytes.len()
    );
}

#[cfg(not(feature = "rerun"))]
#[test]
fn rerun_flag_without_the_feature_says_how_to_get_it() {
    let o = rats(&["run", "small_well", "--rerun", "x.rrd"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--features rerun"), "{}", stderr(&o));
}
