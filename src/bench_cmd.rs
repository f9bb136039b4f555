//! `rats bench`: planner throughput on the embedded square_well — repeated whole trees and
//! raw `evaluate_shot` batches ([`rats_engine::bench`] builds both problems).

use crate::backend::{self, BackendArg};
use anyhow::{anyhow, bail, Result};
use clap::Args;
use rats_engine::bench::{median, peak_rss_mib, BatchBench};
use rats_engine::planner::Planner;
use serde_json::json;
use std::io::Write;

/// `rats bench` arguments.
#[derive(Args)]
pub struct BenchArgs {
    /// Nodes per tree.
    #[arg(long, default_value_t = 10_000)]
    nodes: usize,
    /// Timed repetitions (the median is reported) after one warm-up tree.
    #[arg(long, default_value_t = 7)]
    repeat: usize,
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
    let repeat = a.repeat.max(1);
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
    let tree_ms = median(&mut times) * 1e3;
    let eps = median(&mut rates);
    let views = bb.parents();
    let mut batch_rows = Vec::new();
    let timed = |problem: &rats_engine::planner::Problem, n: usize| {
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
    let nominal = bb.problem(params.lambda as f32, rats_engine::kernels::Robustness::nominal());
    for &n in &a.batches {
        let s = timed(&nominal, n);
        batch_rows.push(json!({"batch": n, "batch_ms": s * 1e3, "evaluations_per_s": n as f64 / s}));
    }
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
    let v = json!({
        "nodes": a.nodes,
        "evaluations": evaluations,
        "evaluations_per_s": eps,
        "tree_ms": tree_ms,
        "batch_evaluations_per_s": largest,
        "robust_evaluations_per_s": robust_row["robust_evaluations_per_s"],
        "robust": robust_row,
        "peak_rss_mib": peak_rss_mib(),
        "threads": rayon::current_num_threads(),
        "cpu_kernels": rats_engine::kernel_math::cpu_kernels(),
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
    println!(
        "square_well, {}-node tree (batch {}), backend {} on {} (CPU kernels: {}): median {:.1} ms per tree, {} evaluations, {:.0} evaluations/s, peak RSS {:.1} MiB",
        a.nodes,
        params.batch,
        evaluator.name(),
        backend.adapter,
        rats_engine::kernel_math::cpu_kernels(),
        tree_ms,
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
        "  robust batch {:>6} × {} samples: {:>8.2} ms, {:>12.0} (candidate × sample) evaluations/s",
        robust_row["batch"],
        k,
        robust_row["batch_ms"].as_f64().unwrap_or(0.0),
        robust_row["robust_evaluations_per_s"].as_f64().unwrap_or(0.0)
    );
    Ok(())
}
