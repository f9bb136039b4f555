//! `rats bench`: planner throughput on the embedded square_well — repeated whole trees and
//! raw `evaluate_shot` batches ([`rats_engine::study::bench`] builds both problems) — and with
//! `--scenario NAME` the replan latency of a real run's first rescans.

use crate::backend::{self, BackendArg};
use anyhow::{anyhow, bail, Result};
use clap::Args;
use rats_engine::closed_loop::{self, stats::Latency, RunOptions};
use rats_engine::model::kernels::copy as kernel_copy;
use rats_engine::plan::Planner;
use rats_engine::scenario::{Mode, Scenario};
use rats_engine::study::bench::{cpu_model, median, peak_rss_mib, spread, BatchBench};
use serde_json::json;
use std::io::Write;

/// `rats bench` arguments.
#[derive(Args)]
pub struct BenchArgs {
    /// Nodes per tree.
    #[arg(long, default_value_t = 10_000)]
    nodes: usize,
    /// Timed repetitions (the median is reported) after one warm-up tree; with
    /// `--scenario`, runs per seed (default 7 trees, 2 runs).
    #[arg(long)]
    repeat: Option<usize>,
    /// Time the replans of a feedback run of this scenario (file or built-in name) instead:
    /// the first plan and those after its first `--rescans` rescans.
    #[arg(long, value_name = "NAME")]
    scenario: Option<String>,
    /// With `--scenario`: rescans to time after the first plan.
    #[arg(long, default_value_t = 3, requires = "scenario")]
    rescans: usize,
    /// With `--scenario`: the seeds to run.
    #[arg(long, value_delimiter = ',', default_value = "1", requires = "scenario")]
    seeds: Vec<u64>,
    /// Candidates per planner round (default: the scenario's `planner.batch`).
    #[arg(long)]
    batch: Option<usize>,
    /// Raw batch sizes whose evaluation throughput is measured too.
    #[arg(long, value_delimiter = ',', default_value = "1024,4096,16384,65536")]
    batches: Vec<usize>,
    /// Print JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Evaluation backend.
    #[arg(long, value_enum, default_value = "auto")]
    backend: BackendArg,
}

/// `rats bench`.
pub fn cmd_bench(a: BenchArgs) -> Result<()> {
    if let Some(name) = a.scenario.clone() {
        return cmd_bench_scenario(&name, a);
    }
    if a.nodes < 2 {
        bail!("--nodes {}: a tree needs at least 2 nodes", a.nodes);
    }
    let backend = backend::open(a.backend)?;
    let evaluator = backend.evaluator();
    let bb = BatchBench::new()?;
    let (sc, scene) = (&bb.scenario, &bb.scene);
    let mut params = sc.file.planner.clone();
    if let Some(b) = a.batch {
        params.batch = b;
        params.parents_per_round = params.parents_per_round.min(b);
    }
    params
        .validate()
        .map_err(|(f, v, why)| anyhow!("--batch: planner.{f} = {v}: {why}"))?;
    let repeat = a.repeat.unwrap_or(7).max(1);
    let planner = Planner::new(scene, &sc.laser(), &params, evaluator);
    let _warm = planner.plan_tree(&scene.z0, a.nodes, 0);
    let (mut times, mut rates, mut evaluations) = (Vec::new(), Vec::new(), 0);
    for k in 0..repeat {
        let p = planner.plan_tree(&scene.z0, a.nodes, 1 + k as u64);
        times.push(p.wall_s);
        rates.push(p.evaluations as f64 / p.wall_s);
        evaluations = p.evaluations;
        if !a.json {
            eprint!(".");
            std::io::stderr().flush().ok();
        }
    }
    let tree_ms_repeats: Vec<f64> = times.iter().map(|t| t * 1e3).collect();
    let tree_ms = median(&mut times) * 1e3;
    let eps = median(&mut rates);
    let views = bb.parents();
    let mut batch_rows = Vec::new();
    let timed = |problem: &rats_engine::plan::Problem, n: usize| {
        let cands = bb.candidates(n, 1);
        let _ = evaluator.evaluate(problem, &views, &cands);
        let mut t = Vec::new();
        for _ in 0..repeat {
            let t0 = std::time::Instant::now();
            let _ = evaluator.evaluate(problem, &views, &cands);
            t.push(t0.elapsed().as_secs_f64());
        }
        median(&mut t)
    };
    let nominal = bb.problem(params.lambda as f32, rats_engine::model::kernels::Robustness::nominal());
    for &n in &a.batches {
        let s = timed(&nominal, n);
        batch_rows.push(json!({"batch": n, "batch_ms": s * 1e3, "evaluations_per_s": n as f64 / s}));
    }
    // The incidence loss (the closed loop's default model): the largest batch again, each
    // cell's energy times |v · n| from the parent's slopes.
    let n_largest = a.batches.iter().copied().max().unwrap_or(1024);
    let mut with_incidence = bb.problem(params.lambda as f32, rats_engine::model::kernels::Robustness::nominal());
    with_incidence.model = with_incidence.model.with_incidence(true);
    let s_inc = timed(&with_incidence, n_largest);
    let incidence_row = json!({"batch": n_largest, "batch_ms": s_inc * 1e3,
                               "evaluations_per_s": n_largest as f64 / s_inc});
    // Robust evaluation: the largest batch under the default plant's spread, K samples.
    let k = params.robust_samples as u32;
    let robust = bb.problem(params.lambda as f32, bb.default_robustness(k));
    let n_robust = a.batches.iter().copied().max().unwrap_or(1024);
    let s = timed(&robust, n_robust);
    let robust_row = json!({"batch": n_robust, "samples": k, "batch_ms": s * 1e3,
                            "robust_evaluations_per_s": (n_robust as f64 * k as f64) / s,
                            "candidates_per_s": n_robust as f64 / s});
    let largest = batch_rows
        .iter()
        .max_by_key(|r| r["batch"].as_u64().unwrap_or(0))
        .map(|r| r["evaluations_per_s"].clone())
        .unwrap_or(serde_json::Value::Null);
    let copy = kernel_copy::choice();
    let v = json!({
        "nodes": a.nodes,
        "evaluations": evaluations,
        "evaluations_per_s": eps,
        "tree_ms": tree_ms,
        "tree_ms_spread": spread(&tree_ms_repeats),
        "tree_ms_repeats": tree_ms_repeats,
        "batch_evaluations_per_s": largest,
        "incidence_batch_evaluations_per_s": incidence_row["evaluations_per_s"],
        "incidence": incidence_row,
        "robust_evaluations_per_s": robust_row["robust_evaluations_per_s"],
        "robust": robust_row,
        "peak_rss_mib": peak_rss_mib(),
        "threads": rayon::current_num_threads(),
        "cpu": cpu_model(),
        "kernel_copy": copy.chosen.name(),
        "kernel_copy_how": copy.how,
        "kernel_copy_ns_per_shot": copy_timings(copy),
        "cpu_kernels": kernel_copy::cpu_kernels(),
        "backend": evaluator.name(),
        "adapter": backend.adapter,
        "planner_batch": params.batch,
        "repeat": repeat,
        "batches": batch_rows,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    eprintln!();
    println!("{}", machine_line(copy));
    println!(
        "square_well, {}-node tree (batch {}), backend {} on {}: median {:.1} ms per tree (repeats {:.1}–{:.1} ms), {} evaluations, {:.0} evaluations/s, peak RSS {:.1} MiB",
        a.nodes,
        params.batch,
        evaluator.name(),
        backend.adapter,
        tree_ms,
        v["tree_ms_spread"]["min"].as_f64().unwrap_or(f64::NAN),
        v["tree_ms_spread"]["max"].as_f64().unwrap_or(f64::NAN),
        evaluations,
        eps,
        v["peak_rss_mib"].as_f64().unwrap_or(f64::NAN)
    );
    for r in &batch_rows {
        println!(
            "  batch {:>6}: {:>8.2} ms, {:>12.0} evaluations/s",
            r["batch"],
            r["batch_ms"].as_f64().unwrap_or(0.0),
            r["evaluations_per_s"].as_f64().unwrap_or(0.0)
        );
    }
    println!(
        "  batch {:>6} with the incidence loss: {:>8.2} ms, {:>12.0} evaluations/s",
        incidence_row["batch"],
        incidence_row["batch_ms"].as_f64().unwrap_or(0.0),
        incidence_row["evaluations_per_s"].as_f64().unwrap_or(0.0)
    );
    println!(
        "  robust batch {:>6} × {} samples: {:>8.2} ms, {:>12.0} (candidate × sample) evaluations/s",
        robust_row["batch"],
        k,
        robust_row["batch_ms"].as_f64().unwrap_or(0.0),
        robust_row["robust_evaluations_per_s"].as_f64().unwrap_or(0.0)
    );
    Ok(())
}

/// The kernel-copy measurement as `{copy: ns per shot}`.
fn copy_timings(c: &kernel_copy::CopyChoice) -> serde_json::Value {
    c.ns_per_shot
        .iter()
        .map(|(k, ns)| (k.name().to_string(), json!(ns)))
        .collect::<serde_json::Map<_, _>>()
        .into()
}

/// "CPU …, kernel copy … (how)" for the human-readable outputs.
fn machine_line(c: &kernel_copy::CopyChoice) -> String {
    let timings: Vec<String> = c
        .ns_per_shot
        .iter()
        .map(|(k, ns)| format!("{} {ns:.0} ns", k.name()))
        .collect();
    format!(
        "CPU {}, {} threads; kernel copy {} ({}: {})",
        cpu_model(),
        rayon::current_num_threads(),
        c.chosen.name(),
        c.how,
        timings.join(", ")
    )
}

/// `rats bench --scenario NAME`: feedback runs of `name` cut short after the first plan and
/// `--rescans` rescans, `--repeat` runs per seed; every replan timed as `metrics.json`'s
/// `replan_ms` times it.
fn cmd_bench_scenario(name: &str, a: BenchArgs) -> Result<()> {
    let probe = Scenario::resolve(name)?;
    let every = probe.file.run.rescan_every.max(1);
    // One shot short of the next rescan: the run ends on the budget before scanning again.
    let shots = every * (a.rescans + 1);
    let overrides = [("run.max_shots".to_string(), toml::Value::Integer(shots as i64))];
    let sc = Scenario::resolve_with(name, &overrides)?;
    let backend = backend::open(a.backend)?;
    let evaluator = backend.evaluator();
    let repeat = a.repeat.unwrap_or(2).max(1);
    let copy = kernel_copy::choice();
    let (mut all, mut per_seed) = (Vec::new(), Vec::new());
    for &seed in &a.seeds {
        let scene = sc.build_scene(seed)?;
        let mut times = Vec::new();
        let mut replans = 0;
        for _ in 0..repeat {
            let opts = RunOptions::simulation(Mode::Feedback, false, seed);
            let r = closed_loop::simulate(&sc, &scene, opts, evaluator, &mut |_| {})?;
            replans = r.replan_s.len();
            times.extend_from_slice(&r.replan_s);
            if !a.json {
                eprint!(".");
                std::io::stderr().flush().ok();
            }
        }
        all.extend_from_slice(&times);
        per_seed.push((seed, replans, Latency::of(&times)));
    }
    let latency = Latency::of(&all);
    let v = json!({
        "scenario": sc.file.name,
        "mode": "feedback",
        "rescans": a.rescans,
        "shots_per_run": shots,
        "seeds": a.seeds,
        "repeat": repeat,
        "replan_ms": latency,
        "per_seed": per_seed
            .iter()
            .map(|(seed, n, l)| json!({"seed": seed, "replans_per_run": n, "replan_ms": l}))
            .collect::<Vec<_>>(),
        "threads": rayon::current_num_threads(),
        "cpu": cpu_model(),
        "kernel_copy": copy.chosen.name(),
        "kernel_copy_how": copy.how,
        "kernel_copy_ns_per_shot": copy_timings(copy),
        "backend": evaluator.name(),
        "adapter": backend.adapter,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    eprintln!();
    println!("{}", machine_line(copy));
    let show = |l: &Option<Latency>| match l {
        Some(l) => format!(
            "median {:.0} ms, p95 {:.0} ms, max {:.0} ms over {} replans",
            l.median, l.p95, l.max, l.count
        ),
        None => "no replans".to_string(),
    };
    println!(
        "{}, feedback, the first plan and {} rescans ({} shots), {} run(s) per seed, backend {} on {}: {}",
        sc.file.name,
        a.rescans,
        shots,
        repeat,
        evaluator.name(),
        backend.adapter,
        show(&latency)
    );
    for (seed, _, l) in &per_seed {
        println!("  seed {seed}: {}", show(l));
    }
    Ok(())
}
