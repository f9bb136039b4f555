//! `rats execute`, `rats log summary`, `rats plan --out` and the rig half of
//! `rats run --rig`: the CLI side of the hardware module (`rats-hardware`).

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use rats_engine::closed_loop::{Progress, RunOptions, RunResult};
use rats_engine::model::heightfield::Grid;
use rats_engine::model::scene::Scene;
use rats_engine::model::shot::Shot;
use rats_engine::plan::Evaluator;
use rats_engine::scenario::Scenario;
use rats_hardware::executor::Options;
use rats_hardware::plan::Plan;
use rats_hardware::rig_config::RigConfig;
use rats_hardware::sessions::{
    connect_lab, connect_sim, default_log_path, execute_plan, resume_info, run_closed_loop_session, start_sim, LoopJob,
    PlanJob, Session, SimRigSpec,
};
use rats_hardware::sim::SimRig;
use serde_json::json;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Which rig to drive.
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RigKind {
    /// Simulated devices on loopback sockets and a pty, in this process.
    Sim,
    /// The lab's devices named by `--config rig.toml`.
    Lab,
}

impl RigKind {
    /// `sim` or `lab`.
    pub fn name(self) -> &'static str {
        match self {
            RigKind::Sim => "sim",
            RigKind::Lab => "lab",
        }
    }
}

/// `rats execute` arguments.
#[derive(Args)]
pub struct ExecuteArgs {
    /// The plan file (`rats plan --out PLAN.json`); not needed with --resume.
    plan: Option<PathBuf>,
    /// Which rig.
    #[arg(long, value_enum)]
    rig: RigKind,
    /// rig.toml (required with --rig lab).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Session log to write (default: next to the plan, PLAN-session.mcap).
    #[arg(long, value_name = "FILE.mcap")]
    log: Option<PathBuf>,
    /// Continue the session in FILE.mcap: its plan, skipping every shot it fired.
    #[arg(long, value_name = "FILE.mcap")]
    resume: Option<PathBuf>,
    /// Check every shot and log what would be done; move nothing, fire nothing.
    #[arg(long)]
    dry_run: bool,
    /// Multiplier of every wait (simulated rig only; default 0.01).
    #[arg(long)]
    time_scale: Option<f64>,
    /// Scan the surface after the last shot.
    #[arg(long)]
    final_scan: bool,
    /// Simulated rig: plant equals the model.
    #[arg(long)]
    ideal: bool,
    /// Execute a plan made against the nominal constraint (no allowance for the plant:
    /// a hand-written plan, or `[constraint] plant_allowance = false`) open loop anyway.
    #[arg(long)]
    open_loop: bool,
}

/// `rats log` actions.
#[derive(Subcommand)]
pub enum LogAction {
    /// Print what a session log holds: topics, shots planned/fired/done, outcome, errors.
    Summary {
        /// The session log.
        file: PathBuf,
    },
}

fn cancel_flag() -> Arc<AtomicBool> {
    let flag = Arc::new(AtomicBool::new(false));
    let f = flag.clone();
    // The handler only sets the flag: the executor polls it, stops the laser first and
    // ends the session cleanly with a finished log.
    if let Err(e) = ctrlc::set_handler(move || f.store(true, Ordering::SeqCst)) {
        eprintln!("warning: no Ctrl-C handler: {e}");
    }
    flag
}

fn time_scale(rig: RigKind, t: Option<f64>) -> Result<f64> {
    match (rig, t) {
        (RigKind::Lab, None) | (RigKind::Lab, Some(1.0)) => Ok(1.0),
        (RigKind::Lab, Some(t)) => bail!("--time-scale {t}: the lab rig runs in real time (1.0) only"),
        (RigKind::Sim, None) => Ok(0.01),
        (RigKind::Sim, Some(t)) if t.is_finite() && t > 0.0 && t <= 10.0 => Ok(t),
        (RigKind::Sim, Some(t)) => bail!("--time-scale {t}: must be in (0, 10]"),
    }
}

fn load_rig(config: Option<&Path>) -> Result<RigConfig> {
    let p = config.context("--rig lab needs --config rig.toml")?;
    Ok(RigConfig::load(p)?)
}

/// The camera stage on the simulated rig: its frames, `roi.json` and `roi.png` into
/// `c.out`; returns the OCT fields (`oct.fields_mm`).
fn camera_start(sim: &SimRig, rig: &RigConfig, c: &CameraStart, seed: u64) -> Result<Vec<[f64; 2]>> {
    use rats_engine::see::camera::sim::SimCamera;
    let camera = SimCamera::color_aligned();
    let stage = rats_hardware::camera_stage::camera_stage(
        sim,
        rig,
        &camera,
        &c.stage,
        rats_engine::rng::derive_seed(seed, "camera", 0),
    )?;
    std::fs::create_dir_all(&c.out).with_context(|| format!("creating {}", c.out.display()))?;
    let [d, col, i] = stage.frame.save(&c.out, "camera", camera.depth_scale_m)?;
    let inputs = json!({"depth": d, "color": col, "intrinsics": i, "selection": "tint", "source": "simulated wrist camera at the scan pose"});
    let (jp, pp) = crate::roi_cmd::write_roi(
        &c.out,
        &stage.frame,
        &stage.roi,
        &stage.base_from_camera,
        rig,
        inputs,
        1.0,
        Some(&stage.fields_mm),
    )?;
    eprintln!(
        "camera stage: ROI of {} pixels; {} OCT field(s) of {:.2} mm overlapping by {} mm ({} and {})",
        stage.roi.mask.iter().filter(|m| **m).count(),
        stage.fields_mm.len(),
        stage.roi.field_mm,
        c.stage.overlap_mm,
        jp.display(),
        pp.display()
    );
    Ok(stage.fields_mm)
}

fn sim_report(sim: &SimRig) {
    let mut w = sim.state();
    eprintln!(
        "sim: laser emitting = {}, arm moving = {}, interlock violations = {}, emissions = {}",
        w.laser_emitting(),
        w.arm_moving(),
        w.interlock_violations,
        w.emissions.len()
    );
}

/// `rats execute`.
pub fn cmd_execute(a: ExecuteArgs) -> Result<()> {
    let (plan, source, fired) = match (&a.resume, &a.plan) {
        (Some(log), _) => {
            let (p, fired) = resume_info(log)?;
            eprintln!(
                "resume: {} of {} shots already fired in {}",
                fired.len(),
                p.shots.len(),
                log.display()
            );
            (p, format!("{} (/plan)", log.display()), fired)
        }
        (None, Some(p)) => (Plan::load(p)?, p.display().to_string(), BTreeSet::new()),
        (None, None) => bail!("rats execute: give a PLAN.json (or --resume FILE.mcap)"),
    };
    if !plan.robust() && !a.open_loop && !a.dry_run {
        bail!(
            "{source}: the plan was made against the nominal constraint (planned_against: {}), with no allowance for the plant's errors, and `rats execute` runs it open loop, with no rescan: plan it with `[constraint] plant_allowance = true` (`rats plan --out`), run the closed loop (`rats run --rig`), or pass --open-loop to execute it as it is",
            plan.planned_against.map(|p| format!("{p:?}")).unwrap_or_else(|| "absent".into())
        );
    }
    let base = a
        .resume
        .clone()
        .or(a.plan.clone())
        .unwrap_or_else(|| PathBuf::from("session"));
    let log = a
        .log
        .clone()
        .unwrap_or_else(|| default_log_path(&base, a.resume.is_some()));
    let opts = Options {
        time_scale: time_scale(a.rig, a.time_scale)?,
        dry_run: a.dry_run,
        cancel: cancel_flag(),
        stall_during_exposure: None,
    };
    let (result, sim) = match a.rig {
        RigKind::Lab => {
            let rig = load_rig(a.config.as_deref())?;
            let dev = if a.dry_run {
                dry_devices(&rig)?
            } else {
                connect_lab(&rig)?
            };
            (
                execute_plan(
                    PlanJob {
                        plan: &plan,
                        source: &source,
                        already_fired: &fired,
                        resumed_from: a.resume.as_deref(),
                        final_scan_grid: None,
                    },
                    dev,
                    Session {
                        rig: &rig,
                        log_path: &log,
                        opts,
                    },
                ),
                None,
            )
        }
        RigKind::Sim => {
            let name = plan
                .scenario
                .clone()
                .context("--rig sim: the plan names no `scenario` to simulate")?;
            let sc = Scenario::resolve(&name)?;
            let seed = plan.seed.unwrap_or(1);
            let scene = sc.build_scene(seed)?;
            let oct_dir = log.with_extension("oct");
            let (mut sim, rig) = start_sim(SimRigSpec {
                ideal: a.ideal,
                ..SimRigSpec::new(&sc, &scene, seed, opts.time_scale, &oct_dir)
            })?;
            let dev = connect_sim(&mut sim, &rig)?;
            let grid = *scene.grid();
            let r = execute_plan(
                PlanJob {
                    plan: &plan,
                    source: &source,
                    already_fired: &fired,
                    resumed_from: a.resume.as_deref(),
                    final_scan_grid: a.final_scan.then_some(&grid),
                },
                dev,
                Session {
                    rig: &rig,
                    log_path: &log,
                    opts,
                },
            );
            if r.is_ok() {
                let m = rats_engine::closed_loop::metrics::compute(&scene, &sim.state().plant.surface.z_mm);
                println!("{}", serde_json::to_string_pretty(&json!({"true_metrics": m}))?);
            }
            (r, Some(sim))
        }
    };
    if let Some(s) = &sim {
        sim_report(s);
    }
    let r = result.with_context(|| format!("session log: {}", log.display()))?;
    eprintln!(
        "{} shots fired, {} skipped (fired earlier); log {}",
        r.fired,
        r.skipped,
        log.display()
    );
    Ok(())
}

/// Lab dry run: the robot's state only (read-only RTDE); the laser and OCT are never
/// contacted.
fn dry_devices(rig: &RigConfig) -> Result<rats_hardware::executor::Devices> {
    let r = &rig.robot;
    let arm = rats_hardware::devices::UrClient::connect(
        &r.host,
        r.rtde_port,
        r.script_port,
        r.rtde_frequency_hz,
        std::time::Duration::from_secs_f64(r.state_timeout_s),
    )?;
    struct NoLaser;
    impl rats_hardware::devices::Laser for NoLaser {
        fn request(
            &mut self,
            r: &rats_hardware::laser_proto::Request,
        ) -> rats_hardware::Result<rats_hardware::laser_proto::Reply> {
            Err(rats_hardware::HwError::Refused(format!(
                "dry run: laser request `{}` not sent",
                r.action()
            )))
        }
    }
    Ok(rats_hardware::executor::Devices {
        arm: Box::new(arm),
        laser: Box::new(NoLaser),
        oct: None,
        laser_stop: Arc::new(|| Ok(())),
    })
}

/// `rats log summary`.
pub fn cmd_log(a: LogAction) -> Result<()> {
    match a {
        LogAction::Summary { file } => print!("{}", rats_hardware::log::summary(&file)?),
    }
    Ok(())
}

/// `rats plan --out`: writes the executable plan file.
pub fn write_plan(path: &Path, scenario: &str, seed: u64, grid: &Grid, shots: &[Shot], robust: bool) -> Result<()> {
    let b = grid.bounds_mm();
    let mut p = Plan::new(Some(scenario.to_string()), Some(seed), Some(b), shots.to_vec());
    p.planned_against = Some(if robust {
        rats_hardware::plan::Planned::PlantAllowance
    } else {
        rats_hardware::plan::Planned::Nominal
    });
    p.validate(&path.display().to_string())?;
    p.save(path)?;
    eprintln!("plan: {} shots written to {}", p.shots.len(), path.display());
    Ok(())
}

/// `rats run SCENARIO --rig sim|lab`: the engine's closed loop with the rig as its world.
pub struct RigRun {
    /// Which rig.
    pub kind: RigKind,
    /// rig.toml (lab).
    pub config: Option<PathBuf>,
    /// `--time-scale`.
    pub time_scale: Option<f64>,
    /// The session log.
    pub log: PathBuf,
    /// Start from the camera stage (`--start camera`, simulated rig only).
    pub camera: Option<CameraStart>,
    /// `--fields roi.json`: scan the OCT fields `rats roi` chose (its `oct_fields_mm`), and
    /// on the simulated rig an OCT field of this side (mm).
    pub fields: Option<(PathBuf, f64)>,
}

/// The OCT fields (`oct.fields_mm`) of a `roi.json` written by `rats roi --tcp-pose …
/// --config rig.toml` (or by `--start camera`).
fn fields_from_roi(path: &Path) -> Result<Vec<[f64; 2]>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("--fields: reading {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("--fields: {} is not JSON", path.display()))?;
    let f = v.get("oct_fields_mm").with_context(|| {
        format!(
            "--fields: {} has no `oct_fields_mm` (rats roi writes it when given --tcp-pose and --config rig.toml)",
            path.display()
        )
    })?;
    let fields: Vec<[f64; 2]> = serde_json::from_value(f.clone()).with_context(|| {
        format!(
            "--fields: {} field `oct_fields_mm` = {f}: must be a list of [x, y] (mm)",
            path.display()
        )
    })?;
    if fields.is_empty() {
        bail!("--fields: {} field `oct_fields_mm` is empty", path.display());
    }
    Ok(fields)
}

/// `rig` scanning `fields`, checked as rig.toml's `oct.fields_mm` (named after `source`).
fn with_fields(mut rig: RigConfig, fields: Vec<[f64; 2]>, source: &Path) -> Result<RigConfig> {
    rig.oct.fields_mm = fields;
    rig.validate(&source.display().to_string())?;
    Ok(rig)
}

/// `--start camera`: the simulated rig's wrist camera → ROI → the OCT fields that cover
/// it → the closed loop on their stitched scans.
#[derive(Clone, Debug)]
pub struct CameraStart {
    /// The simulated OCT's field side (mm).
    pub oct_field_mm: f64,
    /// How the fields are laid over the ROI.
    pub stage: rats_hardware::camera_stage::StageOptions,
    /// Where the camera's frames, roi.json and roi.png go.
    pub out: PathBuf,
}

impl RigRun {
    /// Connects (starting the simulated rig for `sim`) and runs the loop; true metrics come
    /// from the simulated plant, none from the lab.
    pub fn run(
        &self,
        sc: &Scenario,
        scene: &Scene,
        opts: RunOptions,
        evaluator: &dyn Evaluator,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<RunResult> {
        let exec = Options {
            time_scale: time_scale(self.kind, self.time_scale)?,
            dry_run: false,
            cancel: cancel_flag(),
            stall_during_exposure: None,
        };
        let log = &self.log;
        let job = |truth| LoopJob {
            scenario: sc,
            scene,
            opts,
            evaluator,
            truth,
        };
        let session = |rig| Session {
            rig,
            log_path: log,
            opts: exec.clone(),
        };
        let r = match self.kind {
            RigKind::Lab => {
                if self.camera.is_some() {
                    bail!(
                        "--start camera: the lab rig has no camera driver here; run `rats roi` on the RealSense's frames \
                         (with --tcp-pose and --config rig.toml), then `rats run … --rig lab --fields OUT/roi.json` \
                         (or put the `fields_mm` it prints into rig.toml's [oct] table)"
                    );
                }
                let mut rig = load_rig(self.config.as_deref())?;
                if let Some((f, _)) = &self.fields {
                    rig = with_fields(rig, fields_from_roi(f)?, f)?;
                }
                let dev = connect_lab(&rig)?;
                run_closed_loop_session(job(None), dev, session(&rig), progress)
            }
            RigKind::Sim => {
                let oct = log.with_extension("oct");
                let (mut sim, mut rig) = start_sim(SimRigSpec {
                    ideal: opts.ideal,
                    oct_field_mm: self
                        .camera
                        .as_ref()
                        .map(|c| c.oct_field_mm)
                        .or(self.fields.as_ref().map(|f| f.1)),
                    ..SimRigSpec::new(sc, scene, opts.seed, exec.time_scale, &oct)
                })?;
                if let Some(c) = &self.camera {
                    let fields = camera_start(&sim, &rig, c, opts.seed)?;
                    rig = with_fields(rig, fields, &c.out.join("roi.json"))?;
                } else if let Some((f, _)) = &self.fields {
                    rig = with_fields(rig, fields_from_roi(f)?, f)?;
                }
                let dev = connect_sim(&mut sim, &rig)?;
                let r = run_closed_loop_session(job(Some(sim.state.clone())), dev, session(&rig), progress);
                sim_report(&sim);
                r
            }
        };
        r.with_context(|| format!("session log: {}", log.display()))
    }
}
