//! `rats`: plan and simulate OCT-guided robotic laser resection.
//!
//! This file is the argument types and the dispatch; each command lives in its own module
//! beside it (`run_cmd.rs`, `plan_cmd.rs`, …) and the work itself in the `rats-engine`
//! and `rats-hardware` crates.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

mod backend;
mod bench_cmd;
mod calibrate_cmd;
mod execute_cmd;
mod fit_cmd;
mod plan_cmd;
mod recording;
mod rig_cmd;
mod roi_cmd;
mod run_cmd;
mod scan_cmd;
mod set_arg;
mod sweep_cmd;
mod table3_cmd;

#[derive(Parser)]
#[command(
    name = "rats",
    version,
    about = "RATS engine: plan and simulate OCT-guided robotic laser resection"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Simulate a whole closed-loop resection (or run it through a rig) and print a
    /// Table III row.
    Run(run_cmd::RunArgs),
    /// Plan one tree from the initial surface and print its shots and predicted metrics.
    Plan(plan_cmd::PlanArgs),
    /// Execute a plan file on a rig, shot by shot, with a session log (MCAP).
    Execute(execute_cmd::ExecuteArgs),
    /// A simulated rig that real clients can talk to: `rats rig serve --sim`.
    Rig {
        #[command(subcommand)]
        action: rig_cmd::RigAction,
    },
    /// Session logs: `rats log summary FILE.mcap`.
    Log {
        #[command(subcommand)]
        action: execute_cmd::LogAction,
    },
    /// Run a parameter sweep (or `rats sweep summarize DIR`): see `scenarios/README.md`.
    Sweep(sweep_cmd::SweepArgs),
    /// Draw DIR/report.png from the files `rats run --out DIR` wrote.
    Report {
        /// A run's output folder.
        dir: PathBuf,
    },
    /// Fit the LTI crater model to measured craters and print a Table II.
    Fit(fit_cmd::FitArgs),
    /// Calibrate the rig's frames and write them to rig.toml.
    Calibrate(calibrate_cmd::CalibrateArgs),
    /// OCT volumes: simulate a scan with known truth, or extract surface and constraint.
    Scan(scan_cmd::ScanArgs),
    /// The region of interest from an RGB-D camera frame, and the OCT scan poses that
    /// cover it (`--simulate`: on the simulated camera's frames).
    Roi(roi_cmd::RoiArgs),
    /// Measure planner throughput: one tree on the embedded square_well, repeated.
    Bench(bench_cmd::BenchArgs),
    /// The paper's Table III (square_well, feedforward and feedback, both planner
    /// presets, seeds 1..=N) beside the paper's rows, with table3.png.
    Table3(table3_cmd::Table3Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // The Vulkan loader complains on stderr when XDG_RUNTIME_DIR is unset (headless
    // machines, CI); any writable folder silences it. Set before any thread starts.
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir());
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Run(a) => run_cmd::cmd_run(a),
        Command::Plan(a) => plan_cmd::cmd_plan(a),
        Command::Execute(a) => execute_cmd::cmd_execute(a),
        Command::Rig { action } => rig_cmd::cmd_rig(action),
        Command::Log { action } => execute_cmd::cmd_log(action),
        Command::Sweep(a) => sweep_cmd::cmd_sweep(a),
        Command::Report { dir } => run_cmd::cmd_report(&dir),
        Command::Fit(a) => fit_cmd::run(a),
        Command::Calibrate(a) => calibrate_cmd::run(a),
        Command::Scan(a) => scan_cmd::run(a),
        Command::Roi(a) => roi_cmd::cmd_roi(a),
        Command::Bench(a) => bench_cmd::cmd_bench(a),
        Command::Table3(a) => table3_cmd::cmd_table3(a),
    }
}
