//! `rats table3`: the paper's Table III from this engine (`rats_engine::study::table3`).

use crate::backend::{self, BackendArg};
use anyhow::{bail, Context, Result};
use clap::Args;
use rats_engine::study::sweep::{self, Sweep};
use rats_engine::study::table3;
use std::path::{Path, PathBuf};

/// `rats table3` arguments.
#[derive(Args)]
pub struct Table3Args {
    /// Seeds 1..=N per preset and mode.
    #[arg(long, default_value_t = 10)]
    seeds: u64,
    /// Output folder: the sweep's runs, summary.csv, paired.csv, table3.md, table3.csv,
    /// table3.png. Runs already there are kept (an interrupted table resumes).
    #[arg(long, default_value = "rats-out/table3")]
    out: PathBuf,
    /// Runs in parallel.
    #[arg(long, default_value_t = 2)]
    jobs: usize,
    /// Evaluation backend.
    #[arg(long, value_enum, default_value = "cpu")]
    backend: BackendArg,
    /// Overrides applied on top of every run of the table.
    #[command(flatten)]
    set: crate::set_arg::SetArgs,
}

/// `rats table3`.
pub fn cmd_table3(a: Table3Args) -> Result<()> {
    if a.seeds == 0 || a.seeds > 1000 {
        bail!("--seeds {}: must be in [1, 1000]", a.seeds);
    }
    let text = table3::sweep_text(a.seeds);
    let sweep = Sweep::from_text_with(&text, "<rats table3>", Path::new("scenarios"), &a.set.set)?;
    let out = &a.out;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    std::fs::write(out.join("sweep.toml"), &text)
        .with_context(|| format!("cannot write {}", out.join("sweep.toml").display()))?;
    sweep.write_design(out)?;
    let backend = backend::open(a.backend)?;
    let ids = sweep.runs();
    eprintln!(
        "table3: square_well, {} cases × {} stop values × 2 modes × {} seeds = {} runs in {}",
        table3::CASES.len(),
        table3::STOPS.len(),
        a.seeds,
        ids.len(),
        out.display()
    );
    let bar = crate::sweep_cmd::runs_bar(ids.len(), "table3");
    sweep.execute(&ids, out, a.jobs, backend.evaluator(), &|_, _| bar.inc(1))?;
    bar.finish_and_clear();
    let summary = sweep::summarize(out)?;
    let rows = table3::rows(&summary).context("table3: a preset × mode has no finished runs")?;
    let md = table3::markdown(&rows);
    let write = |name: &str, s: &str| {
        let p = out.join(name);
        std::fs::write(&p, s).with_context(|| format!("cannot write {}", p.display()))
    };
    write("table3.md", &md)?;
    write("table3.csv", &table3::csv(&rows))?;
    let png = out.join("table3.png");
    table3::draw(&rows, &png)?;
    print!("{md}");
    // The paired feedback − feedforward differences (common random numbers).
    let paired = std::fs::read_to_string(out.join(sweep::PAIRED_CSV)).unwrap_or_default();
    let mut lines = paired.lines();
    let head: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| head.iter().position(|h| *h == name);
    if let (Some(c), Some(st), Some(m), Some(lo), Some(hi)) = (
        col("case"),
        col("run.stop_uc_pct"),
        col("iou_diff_mean"),
        col("iou_diff_ci_lo"),
        col("iou_diff_ci_hi"),
    ) {
        for l in lines {
            let f: Vec<&str> = l.split(',').collect();
            let get = |i: usize| f.get(i).copied().unwrap_or_default();
            println!(
                "feedback − feedforward IoU ({}, stop {} %), paired by seed: {} [95 % CI {}, {}]",
                get(c).trim_matches('"'),
                get(st).trim_matches('"'),
                get(m),
                get(lo),
                get(hi)
            );
        }
    }
    println!(
        "{}, {}, {} and {}",
        out.join("table3.md").display(),
        out.join("table3.csv").display(),
        png.display(),
        out.join(sweep::PAIRED_CSV).display()
    );
    Ok(())
}
