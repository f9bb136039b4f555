//! `rats sweep SWEEP.toml --out DIR` (run a sweep, or one shard of it) and
//! `rats sweep summarize DIR`.

use crate::backend::{self, BackendArg};
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use rats_engine::study::sweep::{self, Sweep};
use rats_engine::{study::report, study::sweep_plot};
use std::path::{Path, PathBuf};

/// `rats sweep` arguments.
#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct SweepArgs {
    #[command(subcommand)]
    action: Option<SweepAction>,
    /// The sweep TOML file.
    sweep: Option<PathBuf>,
    /// Output folder (shared by all shards).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Run only shard I of N (0-based), e.g. `--shard 2/10`.
    #[arg(long)]
    shard: Option<String>,
    /// Runs in parallel.
    #[arg(long, default_value_t = 2)]
    jobs: usize,
    /// Evaluation backend.
    #[arg(long, value_enum, default_value = "cpu")]
    backend: BackendArg,
    /// Overrides applied on top of every configuration of the sweep.
    #[command(flatten)]
    set: crate::set_arg::SetArgs,
}

#[derive(Subcommand)]
enum SweepAction {
    /// Merge every run under DIR into results.csv, summary.csv (mean ± sd per
    /// configuration), summary.png (each metric against the swept field, one series per
    /// mode) and summary_plot.json (what summary.png shows).
    Summarize {
        /// The sweep's output folder.
        dir: PathBuf,
    },
}

/// `rats sweep`.
pub fn cmd_sweep(a: SweepArgs) -> Result<()> {
    if let Some(SweepAction::Summarize { dir }) = a.action {
        return summarize(&dir);
    }
    let file = a
        .sweep
        .context("rats sweep: give a SWEEP.toml (or `rats sweep summarize DIR`)")?;
    let out = a.out.context("rats sweep: --out DIR is required")?;
    let (i, n) = a.shard.as_deref().map(parse_shard).transpose()?.unwrap_or((0, 1));
    let backend = backend::open(a.backend)?;
    let sweep = Sweep::from_path_with(&file, &a.set.set)?;
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    sweep.write_design(&out)?;
    let ids = sweep.shard(i, n);
    eprintln!(
        "sweep: {} configurations × {} seeds = {} runs; shard {i}/{n} has {}",
        sweep.configs.len(),
        sweep.seeds.len(),
        sweep.runs().len(),
        ids.len()
    );
    let bar = runs_bar(ids.len(), "sweep");
    let skipped = std::sync::atomic::AtomicUsize::new(0);
    let ran = sweep.execute(&ids, &out, a.jobs, backend.evaluator(), &|_, fresh| {
        if !fresh {
            skipped.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    let rows = sweep::summarize(&out)?;
    println!(
        "{ran} runs done now, {} already done; {} configurations summarised in {}",
        skipped.into_inner(),
        rows.len(),
        out.join("summary.csv").display()
    );
    let paired = out.join(sweep::PAIRED_CSV);
    if paired.exists() {
        println!(
            "feedback − feedforward per design point, paired by seed, with 95 % t-intervals: {}",
            paired.display()
        );
    }
    Ok(())
}

/// The progress bar of a batch of runs (`rats sweep`, `rats table3`).
pub fn runs_bar(runs: usize, label: &str) -> ProgressBar {
    let bar = ProgressBar::new(runs as u64);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{spinner}} {label} [{{bar:30}}] {{pos}}/{{len}} runs {{msg}} ({{elapsed}}, eta {{eta}})"
        ))
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar
}

fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let (i, n) = s
        .split_once('/')
        .with_context(|| format!("--shard {s}: expected I/N, e.g. 0/4"))?;
    let (i, n): (usize, usize) = (
        i.trim().parse().with_context(|| format!("--shard {s}: I"))?,
        n.trim().parse().with_context(|| format!("--shard {s}: N"))?,
    );
    if n == 0 || i >= n {
        bail!("--shard {s}: need 0 <= I < N");
    }
    Ok((i, n))
}

fn summarize(dir: &Path) -> Result<()> {
    let rows = sweep::summarize(dir)?;
    if rows.is_empty() {
        bail!("{}: no finished runs under runs/", dir.display());
    }
    let png = dir.join("summary.png");
    let spec = sweep_plot::plot_spec(&rows, &sweep_plot::design_columns(dir, &rows)?);
    sweep_plot::write_json(dir, &spec)?;
    report::draw_sweep_summary(&spec, &png)?;
    for r in &rows {
        let f = |k: &str| r.get(k).cloned().unwrap_or_default();
        let labels: Vec<String> = r
            .iter()
            .filter(|(k, _)| k.contains('.') || k.as_str() == "mode")
            .map(|(k, v)| format!("{k}={v}"))
            .collect();
        println!(
            "config {:>3} ({} runs) {}: IoU {} ± {}, %OC {} ± {}, %UC {} ± {}",
            f("config"),
            f("runs"),
            labels.join(" "),
            f("iou_mean"),
            f("iou_sd"),
            f("overcut_pct_mean"),
            f("overcut_pct_sd"),
            f("undercut_pct_mean"),
            f("undercut_pct_sd")
        );
    }
    println!(
        "{}, {} and {}",
        dir.join("summary.csv").display(),
        dir.join("summary_plot.json").display(),
        png.display()
    );
    Ok(())
}
