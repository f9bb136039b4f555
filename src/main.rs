//! `rats`: plan and simulate OCT-guided robotic laser resection.

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use rats_engine::gpu::{AdapterKind, GpuEvaluator};
use rats_engine::planner::{CpuEvaluator, Evaluator, Planner};
use rats_engine::scenario::{Mode, Scenario};
use rats_engine::sim::{self, RunOptions, RunResult};
use rats_engine::{kernels, metrics, report};
use serde_json::json;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

mod calibrate_cmd;
mod execute_cmd;
mod fit_cmd;
mod scan_cmd;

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

#[derive(Clone, Copy, ValueEnum)]
enum ModeArg {
    Feedforward,
    Feedback,
}

#[derive(Subcommand)]
enum SweepAction {
    /// Merge every run under DIR into results.csv, summary.csv (mean ± sd per
    /// configuration) and summary.png.
    Summarize {
        /// The sweep's output folder.
        dir: PathBuf,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum BackendArg {
    /// A hardware GPU if there is one, else the CPU (a software GPU is not faster).
    Auto,
    /// The CPU twins of the kernels, in parallel with rayon.
    Cpu,
    /// The WGSL kernels through wgpu, on any adapter (software ones included).
    Gpu,
}

#[derive(Subcommand)]
enum Command {
    /// Simulate a whole closed-loop resection and print a Table III row.
    Run {
        /// Scenario TOML file, or a built-in name (square_well, subsurface_sphere,
        /// ex_vivo_4x4). Default: the embedded square_well.
        scenario: Option<String>,
        /// Feedforward (plan on the model only) or feedback (rescan and re-plan).
        /// Default: the scenario's `run.mode`.
        #[arg(long, value_enum)]
        mode: Option<ModeArg>,
        /// Turn every plant deviation off: the plant equals the planner's model.
        #[arg(long)]
        ideal: bool,
        /// Seed of every random choice of the run.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output folder for metrics.json, shots.csv and final_surface.npy.
        /// Default: rats-out/<scenario>-<mode>-seed<N>.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the metrics object on stdout and nothing else there.
        #[arg(long)]
        json: bool,
        /// Evaluation backend.
        #[arg(long, value_enum, default_value = "auto")]
        backend: BackendArg,
        /// Record the run for the rerun viewer into FILE.rrd (needs the `rerun` feature).
        #[arg(long, value_name = "FILE.rrd")]
        rerun: Option<PathBuf>,
        /// Stream the run to a live rerun viewer at ADDR, e.g.
        /// rerun+http://127.0.0.1:9876/proxy (needs the `rerun` feature).
        #[arg(long, value_name = "ADDR", conflicts_with = "rerun")]
        rerun_connect: Option<String>,
        /// Run the closed loop through a rig's devices (sim: simulated devices on sockets).
        #[arg(long, value_enum)]
        rig: Option<execute_cmd::RigKind>,
        /// rig.toml for --rig lab.
        #[arg(long, requires = "rig")]
        config: Option<PathBuf>,
        /// Multiplier of every wait with --rig sim (default 0.01).
        #[arg(long, requires = "rig")]
        time_scale: Option<f64>,
        /// Session log with --rig (default rats-out/<scenario>-<mode>-seed<N>-<rig>.mcap).
        #[arg(long, requires = "rig", value_name = "FILE.mcap")]
        log: Option<PathBuf>,
    },
    /// Plan one tree from the initial surface and print its shots and predicted metrics.
    Plan {
        /// Scenario TOML file or built-in name. Default: the embedded square_well.
        scenario: Option<String>,
        /// Seed of the tree.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
        /// Evaluation backend.
        #[arg(long, value_enum, default_value = "auto")]
        backend: BackendArg,
        /// Also write the executable plan file (for `rats execute`).
        #[arg(long, value_name = "PLAN.json")]
        out: Option<PathBuf>,
    },
    /// Execute a plan file on a rig, shot by shot, with a session log (MCAP).
    Execute(execute_cmd::ExecuteArgs),
    /// Session logs: `rats log summary FILE.mcap`.
    Log {
        #[command(subcommand)]
        action: execute_cmd::LogAction,
    },
    /// Run a parameter sweep (or `rats sweep summarize DIR`): see `scenarios/README.md`.
    #[command(args_conflicts_with_subcommands = true)]
    Sweep {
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
    },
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
    /// Measure planner throughput: one tree on the embedded square_well, repeated.
    Bench {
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
    },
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

fn load(arg: Option<&str>) -> Result<Scenario> {
    let arg = arg.unwrap_or("square_well");
    let path = Path::new(arg);
    if path.exists() {
        return Ok(Scenario::from_path(path)?);
    }
    if let Some(s) = Scenario::builtin(arg) {
        return Ok(s?);
    }
    bail!("scenario `{arg}`: no such file, and not a built-in scenario (square_well, subsurface_sphere, ex_vivo_4x4)")
}

#[cfg(feature = "rerun")]
mod recording;
#[cfg(feature = "rerun")]
use recording::{Recording, Sink};

/// Where a recording goes (the `rerun` feature is off: nothing can be recorded).
#[cfg(not(feature = "rerun"))]
enum Sink {}
#[cfg(not(feature = "rerun"))]
enum Recording {}

fn recording_sink(file: Option<PathBuf>, addr: Option<String>) -> Result<Option<Sink>> {
    #[cfg(feature = "rerun")]
    {
        Ok(file.map(Sink::File).or(addr.map(Sink::Connect)))
    }
    #[cfg(not(feature = "rerun"))]
    {
        if file.is_some() || addr.is_some() {
            bail!("--rerun/--rerun-connect: this rats was built without the `rerun` feature; rebuild with `cargo build --release --features rerun`");
        }
        Ok(None)
    }
}

#[cfg(feature = "rerun")]
fn open_recording(
    s: Sink,
    name: &str,
    scene: &rats_engine::scene::Scene,
    lti: rats_engine::LtiParams,
) -> Result<Recording> {
    Recording::open(s, name, scene, lti)
}
#[cfg(feature = "rerun")]
fn record_shot(r: &Recording, p: &sim::Progress) -> Result<()> {
    r.shot(p)
}
#[cfg(feature = "rerun")]
fn finish_recording(r: Recording) -> Result<()> {
    r.finish()
}
#[cfg(not(feature = "rerun"))]
fn open_recording(s: Sink, _: &str, _: &rats_engine::scene::Scene, _: rats_engine::LtiParams) -> Result<Recording> {
    match s {}
}
#[cfg(not(feature = "rerun"))]
fn record_shot(r: &Recording, _: &sim::Progress) -> Result<()> {
    match *r {}
}
#[cfg(not(feature = "rerun"))]
fn finish_recording(r: Recording) -> Result<()> {
    match r {}
}

/// The chosen evaluation backend and a description of where it runs.
struct Backend {
    evaluator: Box<dyn Evaluator>,
    adapter: String,
}

impl Backend {
    fn open(arg: BackendArg) -> Result<Self> {
        let cpu = || Backend {
            evaluator: Box::new(CpuEvaluator),
            adapter: format!("cpu ({} threads)", rayon::current_num_threads()),
        };
        let b = match arg {
            BackendArg::Cpu => cpu(),
            BackendArg::Gpu => {
                let g = GpuEvaluator::new(AdapterKind::Any).context("--backend gpu")?;
                Backend {
                    adapter: g.adapter().to_string(),
                    evaluator: Box::new(g),
                }
            }
            BackendArg::Auto => match GpuEvaluator::new(AdapterKind::Hardware) {
                Ok(g) => Backend {
                    adapter: g.adapter().to_string(),
                    evaluator: Box::new(g),
                },
                Err(_) => cpu(),
            },
        };
        eprintln!("backend: {} on {}", b.evaluator.name(), b.adapter);
        Ok(b)
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Run {
            scenario,
            mode,
            ideal,
            seed,
            out,
            json,
            backend,
            rerun,
            rerun_connect,
            rig,
            config,
            time_scale,
            log,
        } => {
            if let Some(kind) = rig {
                let sc = load(scenario.as_deref())?;
                let mode = match mode {
                    Some(ModeArg::Feedforward) => Mode::Feedforward,
                    Some(ModeArg::Feedback) => Mode::Feedback,
                    None => sc.file.run.mode,
                };
                let b = Backend::open(backend)?;
                let m = execute_cmd::cmd_run_rig(
                    &sc,
                    mode,
                    seed,
                    ideal,
                    kind,
                    config.as_deref(),
                    time_scale,
                    log,
                    b.evaluator.as_ref(),
                )?;
                println!("{}", serde_json::to_string_pretty(&m)?);
                let _ = (out, json);
                return Ok(());
            }
            let sink = recording_sink(rerun, rerun_connect)?;
            let b = Backend::open(backend)?;
            cmd_run(scenario.as_deref(), mode, ideal, seed, out, json, &b, sink)
        }
        Command::Plan {
            scenario,
            seed,
            json,
            backend,
            out,
        } => cmd_plan(
            scenario.as_deref(),
            seed,
            json,
            &Backend::open(backend)?,
            out.as_deref(),
        ),
        Command::Execute(a) => execute_cmd::cmd_execute(a),
        Command::Log { action } => execute_cmd::cmd_log(action),
        Command::Sweep {
            action: Some(SweepAction::Summarize { dir }),
            ..
        } => cmd_summarize(&dir),
        Command::Sweep {
            action: None,
            sweep,
            out,
            shard,
            jobs,
            backend,
        } => {
            let sweep = sweep.context("rats sweep: give a SWEEP.toml (or `rats sweep summarize DIR`)")?;
            let out = out.context("rats sweep: --out DIR is required")?;
            cmd_sweep(&sweep, &out, shard.as_deref(), jobs, &Backend::open(backend)?)
        }
        Command::Report { dir } => {
            let input = report::ReportInput::from_dir(&dir)?;
            let png = dir.join("report.png");
            report::draw(&input, &png)?;
            println!("{}", png.display());
            Ok(())
        }
        Command::Bench {
            nodes,
            repeat,
            batch,
            batches,
            json,
            backend,
        } => cmd_bench(nodes, repeat, batch, &batches, json, &Backend::open(backend)?),
        Command::Fit(a) => fit_cmd::run(a),
        Command::Calibrate(a) => calibrate_cmd::run(a),
        Command::Scan(a) => scan_cmd::run(a),
    }
}

#[allow(clippy::too_many_arguments)]
fn cmd_run(
    scenario: Option<&str>,
    mode: Option<ModeArg>,
    ideal: bool,
    seed: u64,
    out: Option<PathBuf>,
    json: bool,
    backend: &Backend,
    sink: Option<Sink>,
) -> Result<()> {
    let sc = load(scenario)?;
    let mode = match mode {
        Some(ModeArg::Feedforward) => Mode::Feedforward,
        Some(ModeArg::Feedback) => Mode::Feedback,
        None => sc.file.run.mode,
    };
    let scene = sc.build_scene(seed)?;
    let evaluator = backend.evaluator.as_ref();
    let bar = ProgressBar::new(sc.file.run.max_shots as u64);
    bar.set_style(
        ProgressStyle::with_template("{spinner} {prefix} [{bar:30}] {pos}/{len} shots {msg} ({elapsed})")
            .unwrap()
            .progress_chars("=> "),
    );
    bar.set_prefix(format!("{} {mode}", sc.file.name));
    let opts = RunOptions { mode, ideal, seed };
    let recording = sink
        .map(|s| open_recording(s, &sc.file.name, &scene, sc.laser().lti))
        .transpose()?;
    let mut record_err = None;
    let result = sim::run(&sc, &scene, opts, evaluator, &mut |p| {
        bar.set_position(p.shots as u64);
        bar.set_message(format!("replans {} believed UC {:.1}%", p.replans, p.belief_uc_pct));
        if let (Some(r), None) = (&recording, &record_err) {
            record_err = record_shot(r, &p).err();
        }
    })?;
    bar.finish_and_clear();
    if let Some(e) = record_err {
        eprintln!("warning: the rerun recording stopped early: {e:#}");
    }
    if let Some(r) = recording {
        finish_recording(r)?;
    }
    let out = out.unwrap_or_else(|| PathBuf::from(format!("rats-out/{}-{mode}-seed{seed}", sc.file.name)));
    let mut m = result.metrics_json(&sc.file.name, mode, seed, ideal, evaluator.name(), scene.grid());
    m["adapter"] = json!(backend.adapter);
    write_outputs(&out, &m, &result, &scene)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&m)?);
        return Ok(());
    }
    let r = &result.metrics;
    let cond = format!("{mode}, simulation{}", if ideal { " (ideal plant)" } else { "" });
    println!(
        "{:<36} {:>10} {:>9} {:>8} {:>6} {:>6} {:>6}",
        "condition", "Obj.Vol", "RMSE", "MAE", "%OC", "%UC", "IoU%"
    );
    println!(
        "{:<36} {:>10} {:>9} {:>8} {:>6} {:>6} {:>6}",
        "", "(mm3)", "(mm)", "(mm)", "", "", ""
    );
    println!(
        "{:<36} {:>10.1} {:>9.3} {:>8.3} {:>6.1} {:>6.1} {:>6.1}",
        cond,
        r.objective_volume_mm3,
        r.rmse_mm,
        r.mae_mm,
        r.overcut_pct,
        r.undercut_pct,
        100.0 * r.iou
    );
    println!(
        "\n{} shots, {} replans, stop: {}; predicted IoU {:.1}%; constraint violations predicted {} / true {}",
        result.shots.len(),
        result.replans,
        result.stop_reason,
        100.0 * result.predicted.iou,
        result.predicted_violations,
        r.constraint_violations
    );
    println!(
        "{} evaluations in {:.2} s of planning ({:.0}/s, backend {}); run {:.2} s; outputs in {}",
        result.evaluations,
        result.plan_s,
        result.evaluations as f64 / result.plan_s.max(1e-9),
        evaluator.name(),
        result.wall_s,
        out.display()
    );
    Ok(())
}

fn write_outputs(dir: &Path, m: &serde_json::Value, r: &RunResult, scene: &rats_engine::scene::Scene) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create output folder {}", dir.display()))?;
    let path = dir.join("metrics.json");
    std::fs::write(&path, serde_json::to_string_pretty(m)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    let path = dir.join("shots.csv");
    let mut csv = String::from("x_mm,y_mm,tilt_x_rad,tilt_y_rad,duty_pct,energy_j\n");
    for s in &r.shots {
        let p = &s.shot;
        csv += &format!(
            "{:.6},{:.6},{:.6},{:.6},{:.4},{:.6}\n",
            p.x_mm, p.y_mm, p.tilt_x_rad, p.tilt_y_rad, s.duty_pct, p.energy_j
        );
    }
    std::fs::write(&path, csv).with_context(|| format!("cannot write {}", path.display()))?;
    r.final_surface.write_npy(&dir.join("final_surface.npy"))?;
    let field = |z: &[f32]| rats_engine::Heightfield {
        grid: *scene.grid(),
        z_mm: z.to_vec(),
    };
    scene.z0.write_npy(&dir.join("initial_surface.npy"))?;
    field(&scene.target).write_npy(&dir.join("objective.npy"))?;
    field(&scene.constraint).write_npy(&dir.join("constraint.npy"))?;
    r.belief.write_npy(&dir.join("predicted_surface.npy"))?;
    let path = dir.join("progress.csv");
    let mut csv = String::from("shot,removed_volume_mm3,predicted_removed_volume_mm3,iou,predicted_iou\n");
    for h in &r.history {
        csv += &format!(
            "{},{:.6},{:.6},{:.6},{:.6}\n",
            h.shot, h.removed_volume_mm3, h.predicted_removed_volume_mm3, h.iou, h.predicted_iou
        );
    }
    std::fs::write(&path, csv).with_context(|| format!("cannot write {}", path.display()))?;
    // The report is a convenience: a missing font must not lose the run's data.
    if let Err(e) = report::ReportInput::from_dir(dir).and_then(|input| report::draw(&input, &dir.join("report.png"))) {
        eprintln!("warning: report.png not written: {e}");
    }
    Ok(())
}

fn cmd_plan(scenario: Option<&str>, seed: u64, json: bool, backend: &Backend, out: Option<&Path>) -> Result<()> {
    let sc = load(scenario)?;
    let scene = sc.build_scene(seed)?;
    let laser = sc.laser();
    let evaluator = backend.evaluator.as_ref();
    let planner = Planner::new(&scene, laser.lti_capped(), &sc.file.planner, evaluator);
    let plan = planner.plan_tree(&scene.z0, sc.file.planner.nodes, seed);
    if let Some(p) = out {
        execute_cmd::write_plan(p, scenario.unwrap_or("square_well"), seed, scene.grid(), &plan.shots)?;
    }
    let mut z = scene.z0.clone();
    let g = kernels::GridInfo::from(scene.grid());
    let model = kernels::Model::from(&laser.lti);
    for s in &plan.shots {
        let (lo, hi) = z.min_max();
        kernels::apply_shot(&g, &model, &mut z.z_mm, &s.kshot(&laser.lti), lo, hi);
    }
    let pm = metrics::compute(&scene, &z.z_mm);
    if json {
        let shots: Vec<_> = plan.shots.iter().map(|s| json!({"x_mm": s.x_mm, "y_mm": s.y_mm, "tilt_x_rad": s.tilt_x_rad, "tilt_y_rad": s.tilt_y_rad, "duty_pct": s.duty_pct(), "energy_j": s.energy_j})).collect();
        let v = json!({"scenario": sc.file.name, "seed": seed, "backend": evaluator.name(), "adapter": backend.adapter, "nodes": plan.nodes, "evaluations": plan.evaluations, "tree_ms": plan.wall_s * 1e3, "root_cost_mm": plan.root_cost, "best_cost_mm": plan.best_cost, "shots": shots, "predicted": pm});
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!(
        "{} shots planned ({} nodes, {} evaluations, {:.1} ms); cost {:.3} -> {:.3} mm",
        plan.shots.len(),
        plan.nodes,
        plan.evaluations,
        plan.wall_s * 1e3,
        plan.root_cost,
        plan.best_cost
    );
    println!(
        "{:>3} {:>9} {:>9} {:>11} {:>11} {:>8} {:>9}",
        "#", "x_mm", "y_mm", "tilt_x_rad", "tilt_y_rad", "duty_%", "energy_J"
    );
    for (i, s) in plan.shots.iter().enumerate() {
        println!(
            "{:>3} {:>9.3} {:>9.3} {:>11.4} {:>11.4} {:>8.2} {:>9.3}",
            i + 1,
            s.x_mm,
            s.y_mm,
            s.tilt_x_rad,
            s.tilt_y_rad,
            s.duty_pct(),
            s.energy_j
        );
    }
    println!(
        "predicted: RMSE {:.3} mm, MAE {:.3} mm, %OC {:.1}, %UC {:.1}, IoU {:.1}%, violations {}",
        pm.rmse_mm,
        pm.mae_mm,
        pm.overcut_pct,
        pm.undercut_pct,
        100.0 * pm.iou,
        pm.constraint_violations
    );
    Ok(())
}

fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map(|kib| kib / 1024.0)
        .unwrap_or(f64::NAN)
}

fn cmd_bench(
    nodes: usize,
    repeat: usize,
    batch: Option<usize>,
    batches: &[usize],
    json: bool,
    backend: &Backend,
) -> Result<()> {
    if nodes < 2 {
        bail!("--nodes {nodes}: a tree needs at least 2 nodes");
    }
    let sc = load(None)?;
    let scene = sc.build_scene(1)?;
    let evaluator = backend.evaluator.as_ref();
    let mut params = sc.file.planner.clone();
    if let Some(b) = batch {
        params.batch = b;
        params.parents_per_round = params.parents_per_round.min(b);
    }
    params
        .validate()
        .map_err(|(f, v, why)| anyhow::anyhow!("--batch: planner.{f} = {v}: {why}"))?;
    let planner = Planner::new(&scene, sc.laser().lti_capped(), &params, evaluator);
    let _warm = planner.plan_tree(&scene.z0, nodes, 0);
    let mut times = Vec::new();
    let mut evals = Vec::new();
    let mut evaluations = 0;
    for k in 0..repeat.max(1) {
        let p = planner.plan_tree(&scene.z0, nodes, 1 + k as u64);
        times.push(p.wall_s);
        evals.push(p.evaluations as f64 / p.wall_s);
        evaluations = p.evaluations;
        if !json {
            eprint!(".");
            std::io::stderr().flush().ok();
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let tree_ms = median(&mut times) * 1e3;
    let eps = median(&mut evals);
    // Raw batch throughput: the evaluator alone on a partly cut square well.
    let lti = sc.laser().lti;
    let g = kernels::GridInfo::from(scene.grid());
    let model = kernels::Model::from(&lti);
    let mut rng = rats_engine::rng::rng_for(1, "bench", 0);
    let mut parent = scene.z0.z_mm.clone();
    use rand::Rng as _;
    for _ in 0..30 {
        let s = kernels::KShot::new(
            &lti,
            [rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0), 0.0],
            [0.0, 0.0],
            3.5,
        );
        kernels::apply_shot(&g, &model, &mut parent, &s, -2.0, 0.0);
    }
    let problem = rats_engine::planner::Problem {
        grid: g,
        model,
        target: &scene.target,
        constraint: &scene.constraint,
        roi: &scene.roi,
        lambda: params.lambda as f32,
        z_hi: 0.0,
    };
    let views = [rats_engine::planner::ParentView { z: &parent, z_lo: -2.0 }];
    let mut batch_rows = Vec::new();
    for &n in batches {
        let cands: Vec<rats_engine::planner::Candidate> = (0..n)
            .map(|_| {
                let (x, y) = (rng.random_range(-3.0f32..3.0), rng.random_range(-3.0f32..3.0));
                let z = rats_engine::heightfield::bilinear(scene.grid(), &parent, x, y);
                let shot = kernels::KShot::new(
                    &lti,
                    [x, y, z],
                    [rng.random_range(-0.17..0.17), rng.random_range(-0.17..0.17)],
                    rng.random_range(2.0..3.6),
                );
                rats_engine::planner::Candidate { slot: 0, shot }
            })
            .collect();
        let _ = evaluator.evaluate(&problem, &views, &cands);
        let mut t = Vec::new();
        for _ in 0..repeat.max(1) {
            let t0 = std::time::Instant::now();
            let _ = evaluator.evaluate(&problem, &views, &cands);
            t.push(t0.elapsed().as_secs_f64());
        }
        let s = median(&mut t);
        batch_rows.push(json!({"batch": n, "batch_ms": s * 1e3, "evaluations_per_s": n as f64 / s}));
    }
    let v = json!({
        "nodes": nodes,
        "evaluations": evaluations,
        "evaluations_per_s": eps,
        "tree_ms": tree_ms,
        "peak_rss_mib": peak_rss_mib(),
        "threads": rayon::current_num_threads(),
        "backend": evaluator.name(),
        "adapter": backend.adapter,
        "planner_batch": params.batch,
        "repeat": repeat.max(1),
        "batches": batch_rows,
    });
    if json {
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        eprintln!();
        println!("square_well, {nodes}-node tree (batch {}), backend {} on {}: median {:.1} ms per tree, {} evaluations, {:.0} evaluations/s, peak RSS {:.1} MiB", params.batch, evaluator.name(), backend.adapter, tree_ms, evaluations, eps, v["peak_rss_mib"].as_f64().unwrap_or(f64::NAN));
        for r in &batch_rows {
            println!(
                "  batch {:>6}: {:>8.2} ms, {:>12.0} evaluations/s",
                r["batch"],
                r["batch_ms"].as_f64().unwrap_or(0.0),
                r["evaluations_per_s"].as_f64().unwrap_or(0.0)
            );
        }
    }
    Ok(())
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

fn cmd_sweep(file: &Path, out: &Path, shard: Option<&str>, jobs: usize, backend: &Backend) -> Result<()> {
    let (i, n) = shard.map(parse_shard).transpose()?.unwrap_or((0, 1));
    let sweep = rats_engine::sweep::Sweep::from_path(file)?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    sweep.write_design(out)?;
    let ids = sweep.shard(i, n);
    eprintln!(
        "sweep: {} configurations × {} seeds = {} runs; shard {i}/{n} has {}",
        sweep.configs.len(),
        sweep.seeds.len(),
        sweep.runs().len(),
        ids.len()
    );
    let bar = ProgressBar::new(ids.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{spinner} sweep [{bar:30}] {pos}/{len} runs {msg} ({elapsed}, eta {eta})")
            .unwrap()
            .progress_chars("=> "),
    );
    let skipped = std::sync::atomic::AtomicUsize::new(0);
    let ran = sweep.execute(&ids, out, jobs, backend.evaluator.as_ref(), &|_, fresh| {
        if !fresh {
            skipped.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    let rows = rats_engine::sweep::summarize(out)?;
    println!(
        "{ran} runs done now, {} already done; {} configurations summarised in {}",
        skipped.into_inner(),
        rows.len(),
        out.join("summary.csv").display()
    );
    Ok(())
}

fn cmd_summarize(dir: &Path) -> Result<()> {
    let rows = rats_engine::sweep::summarize(dir)?;
    if rows.is_empty() {
        bail!("{}: no finished runs under runs/", dir.display());
    }
    let png = dir.join("summary.png");
    report::draw_sweep_summary(&rows, &png)?;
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
    println!("{} and {}", dir.join("summary.csv").display(), png.display());
    Ok(())
}
