//! `rats run`: a whole closed-loop resection — against the simulated plant, or with
//! `--rig sim|lab` through a rig's devices — and `rats report DIR`.

use crate::backend::{self, BackendArg};
use crate::execute_cmd::{self, RigKind};
use crate::recording::{self, Recording};
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use rats_engine::closed_loop::{self, Progress, RunOptions, RunResult};
use rats_engine::scenario::{Mode, Scenario};
use rats_engine::{study::outputs, study::report};
use serde_json::json;
use std::path::PathBuf;

/// Feedforward or feedback on the command line.
#[derive(Clone, Copy, ValueEnum)]
pub enum ModeArg {
    /// Plan on the model only.
    Feedforward,
    /// Rescan and re-plan.
    Feedback,
}

impl ModeArg {
    /// The mode, or the scenario's `run.mode` when none was given.
    pub fn or_scenario(m: Option<ModeArg>, sc: &Scenario) -> Mode {
        match m {
            Some(ModeArg::Feedforward) => Mode::Feedforward,
            Some(ModeArg::Feedback) => Mode::Feedback,
            None => sc.file.run.mode,
        }
    }
}

/// `rats run` arguments.
#[derive(Args)]
pub struct RunArgs {
    /// Scenario TOML file, or a built-in name (square_well, subsurface_sphere, ex_vivo_4x4,
    /// small_well, wide_lesion). Default: the embedded square_well.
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
    /// Planner preset (`default`, or `reference`: the reference code's choices, SPEC §6);
    /// the scenario's own `[planner]` fields still apply on top.
    #[arg(long, value_name = "NAME")]
    preset: Option<String>,
    #[command(flatten)]
    set: crate::set_arg::SetArgs,
    /// Output folder (metrics.json, shots.csv, progress.csv, surfaces, report.png).
    /// Default: rats-out/<scenario>-<mode>-seed<N>[-<rig>].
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
    rig: Option<RigKind>,
    /// rig.toml for --rig lab.
    #[arg(long, requires = "rig")]
    config: Option<PathBuf>,
    /// Multiplier of every wait with --rig sim (default 0.01).
    #[arg(long, requires = "rig")]
    time_scale: Option<f64>,
    /// Session log with --rig (default: beside the outputs, session.mcap).
    #[arg(long, requires = "rig", value_name = "FILE.mcap")]
    log: Option<PathBuf>,
    /// Where a --rig run starts: `oct` (one OCT field over the whole grid) or `camera`
    /// (the wrist camera's frame → ROI → the OCT fields that cover it, stitched; the
    /// simulated rig only). The camera's frames and roi.png go to OUT/camera.
    #[arg(long, value_enum, requires = "rig", default_value = "oct")]
    start: StartArg,
    /// With --start camera or --fields: the simulated OCT's field side (mm; the
    /// Lumedica's 7.168).
    #[arg(long, default_value_t = 7.168, requires = "rig")]
    oct_field_mm: f64,
    /// Scan the OCT fields of a roi.json (`rats roi --tcp-pose … --config rig.toml`, or an
    /// earlier `--start camera` run's OUT/camera/roi.json) instead of one field.
    #[arg(long, requires = "rig", conflicts_with = "start", value_name = "ROI.json")]
    fields: Option<PathBuf>,
    /// With --start camera: overlap of neighbouring OCT fields (mm).
    #[arg(long, default_value_t = 1.0, requires = "rig")]
    overlap_mm: f64,
}

/// Where a `--rig` run starts.
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum StartArg {
    /// One OCT scan at the calibrated scan pose.
    Oct,
    /// The camera stage first: ROI, then the OCT fields over it.
    Camera,
}

fn progress_bar(max_shots: usize, prefix: String) -> ProgressBar {
    let bar = ProgressBar::new(max_shots as u64);
    bar.set_style(
        ProgressStyle::with_template("{spinner} {prefix} [{bar:30}] {pos}/{len} shots {msg} ({elapsed})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_prefix(prefix);
    bar
}

/// `rats run`.
pub fn cmd_run(a: RunArgs) -> Result<()> {
    let overrides: Vec<_> = a
        .preset
        .iter()
        .map(|p| ("planner.preset".to_string(), toml::Value::String(p.clone())))
        .chain(a.set.set.iter().cloned())
        .collect();
    let sc = Scenario::resolve_with(a.scenario.as_deref().unwrap_or("square_well"), &overrides)?;
    let mode = ModeArg::or_scenario(a.mode, &sc);
    if a.rig == Some(RigKind::Lab) && a.ideal {
        bail!("--ideal: the lab rig's plant is the real tissue; --ideal applies to simulations only");
    }
    let sink = recording::sink(a.rerun, a.rerun_connect)?;
    let backend = backend::open(a.backend)?;
    let scene = sc.build_scene(a.seed)?;
    // A simulation (the plant, or the simulated rig) lets the loop learn the rig; the lab's
    // rig does not (see `RunOptions::learn_rig`).
    let opts = RunOptions {
        learn_rig: !matches!(a.rig, Some(RigKind::Lab)),
        ..RunOptions::simulation(mode, a.ideal, a.seed)
    };
    let rig_name = a.rig.map(RigKind::name);
    let out = a.out.unwrap_or_else(|| {
        let rig = rig_name.map(|r| format!("-{r}")).unwrap_or_default();
        PathBuf::from(format!("rats-out/{}-{mode}-seed{}{rig}", sc.file.name, a.seed))
    });
    let bar = progress_bar(sc.file.run.max_shots, format!("{} {mode}", sc.file.name));
    let recording = sink
        .map(|s| Recording::open(s, &sc.file.name, &scene, sc.laser()))
        .transpose()?;
    let mut record_err = None;
    let mut on_shot = |p: Progress| {
        bar.set_position(p.shots as u64);
        bar.set_message(format!("replans {} believed UC {:.1}%", p.replans, p.belief_uc_pct));
        if let (Some(r), None) = (&recording, &record_err) {
            record_err = r.shot(&p).err();
        }
    };
    let evaluator = backend.evaluator();
    let (result, log) = match a.rig {
        None => (closed_loop::simulate(&sc, &scene, opts, evaluator, &mut on_shot)?, None),
        Some(kind) => {
            std::fs::create_dir_all(&out).with_context(|| format!("cannot create output folder {}", out.display()))?;
            let log = a.log.unwrap_or_else(|| out.join("session.mcap"));
            let camera = (a.start == StartArg::Camera).then(|| execute_cmd::CameraStart {
                oct_field_mm: a.oct_field_mm,
                stage: rats_hardware::camera_stage::StageOptions {
                    overlap_mm: a.overlap_mm,
                    ..Default::default()
                },
                out: out.join("camera"),
            });
            let rig = execute_cmd::RigRun {
                kind,
                config: a.config,
                time_scale: a.time_scale,
                log: log.clone(),
                camera,
                fields: a.fields.map(|f| (f, a.oct_field_mm)),
            };
            (rig.run(&sc, &scene, opts, evaluator, &mut on_shot)?, Some(log))
        }
    };
    bar.finish_and_clear();
    if let Some(e) = record_err {
        eprintln!("warning: the rerun recording stopped early: {e:#}");
    }
    if let Some(r) = recording {
        r.finish()?;
    }
    let mut m = result.metrics_json(&sc.file.name, mode, a.seed, a.ideal, evaluator.name(), scene.grid());
    m["adapter"] = json!(backend.adapter);
    if let (Some(rig), Some(log)) = (rig_name, &log) {
        m["rig"] = json!(rig);
        m["log"] = json!(log.display().to_string());
    }
    outputs::write_run(&out, &m, &result, &scene, &sc.laser())?;
    // The report is a convenience: a missing font must not lose the run's data.
    if let Err(e) = report::ReportInput::from_dir(&out).and_then(|input| report::draw(&input, &out.join("report.png")))
    {
        eprintln!("warning: report.png not written: {e}");
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&m)?);
    } else {
        print_table_row(&result, mode, a.ideal, rig_name, evaluator.name(), &out);
    }
    Ok(())
}

/// The run as a row in the shape of the paper's Table III, and a summary line.
fn print_table_row(r: &RunResult, mode: Mode, ideal: bool, rig: Option<&str>, backend: &str, out: &std::path::Path) {
    let m = &r.metrics;
    let cond = format!(
        "{mode}, {}{}",
        rig.map(|k| format!("rig {k}")).unwrap_or_else(|| "simulation".into()),
        if ideal { " (ideal plant)" } else { "" }
    );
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
        m.objective_volume_mm3,
        m.rmse_mm,
        m.mae_mm,
        m.overcut_pct,
        m.undercut_pct,
        100.0 * m.iou
    );
    if !r.metrics_from_truth {
        println!("(metrics of the planner's belief: the last scan and the predictions since; a real rig has no truth)");
    }
    let truth_violations = if r.metrics_from_truth {
        m.constraint_violations.to_string()
    } else {
        "unknown".into()
    };
    println!(
        "\n{} shots, {} replans, stop: {}; predicted IoU {:.1}%; constraint violations predicted {} / true {}",
        r.shots.len(),
        r.replans,
        r.stop_reason,
        100.0 * r.predicted.iou,
        r.predicted_violations,
        truth_violations
    );
    println!(
        "{} evaluations in {:.2} s of planning ({:.0}/s, backend {backend}); run {:.2} s; outputs in {}",
        r.evaluations,
        r.plan_s,
        r.evaluations as f64 / r.plan_s.max(1e-9),
        r.wall_s,
        out.display()
    );
}

/// `rats report DIR`.
pub fn cmd_report(dir: &std::path::Path) -> Result<()> {
    let input = report::ReportInput::from_dir(dir)?;
    let png = dir.join("report.png");
    report::draw(&input, &png)?;
    println!("{}", png.display());
    Ok(())
}
