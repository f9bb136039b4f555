//! Sessions: connecting to the lab rig or a simulated one, executing a plan file
//! (with resume), and the rig as a [`World`] of the engine's one closed loop
//! ([`rats_engine::closed_loop::run`]): scan → plan → cut → rescan through the devices.

use crate::chain::Chain;
use crate::devices::{LumedicaClient, PiLaser, UrClient};
use crate::error::{HwError, Result};
use crate::executor::{guarded, Devices, Executor, Options};
use crate::log::{read_log, SessionLog};
use crate::plan::Plan;
use crate::rig_config::RigConfig;
use crate::sim::{SimPorts, SimRig, SimState};
use glam::{DAffine3, DVec3};
use rats_engine::closed_loop::plant_world::{run_plant, SimOct};
use rats_engine::closed_loop::world::{LoopEvent, RigTruth, Scan, World};
use rats_engine::closed_loop::{self, Progress, RunOptions, RunResult};
use rats_engine::model::heightfield::{Grid, Heightfield};
use rats_engine::model::scene::Scene;
use rats_engine::model::shot::Shot;
use rats_engine::plan::Evaluator;
use rats_engine::plant::Delivery;
use rats_engine::scenario::{ScanSpec, Scenario};
use rats_engine::see::geometry::Transform;
use serde_json::json;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The `rig.toml` of the simulated rig for a scenario grid and `[scan]` table: the OCT
/// looks straight down 150 mm below the flange, the laser's focal point 25 mm beside the
/// OCT's field centre, the OCT volume sampled `scan.ascans_per_cell` A-scans per grid cell
/// along x and y (segmenting structures needs at least 2), the tissue surface 1 mm below
/// the top of the image, the surface extracted with the scenario's `scan.extract_*` (as
/// `rats run` extracts its simulated scans), the RGB-D camera ~300 mm from the tissue. Timeouts and the watchdog margin are real
/// seconds.
pub fn sim_rig_config(grid: &Grid, save_dir: &Path, scan: &ScanSpec) -> RigConfig {
    let mut r = RigConfig::default();
    let c = [
        grid.origin_mm[0] + 0.5 * (grid.nx as f64 - 1.0) * grid.spacing_mm,
        grid.origin_mm[1] + 0.5 * (grid.ny as f64 - 1.0) * grid.spacing_mm,
    ];
    r.calibration.ee_from_oct = Transform::from_affine(
        &(DAffine3::from_translation(DVec3::new(0.0, 0.0, 150.0)) * DAffine3::from_rotation_x(std::f64::consts::PI)),
    );
    r.calibration.oct_from_laser = Transform::from_affine(&DAffine3::from_translation(DVec3::new(25.0, 0.0, 0.0)));
    // The RGB-D camera on the wrist, 40 mm beside the OCT and 150 mm behind the flange,
    // looking along the OCT's axis: ~300 mm from the tissue at the scan pose.
    r.calibration.ee_from_camera = Some(Transform::from_affine(&DAffine3::from_translation(DVec3::new(
        -40.0, 0.0, -150.0,
    ))));
    r.calibration.oct_from_tissue = Transform::from_affine(&DAffine3::from_translation(DVec3::new(-c[0], -c[1], -1.0)));
    let k = scan.ascans_per_cell.max(1);
    r.calibration.oct_spacing.x_mm = grid.spacing_mm / k as f64;
    r.calibration.oct_spacing.y_mm = grid.spacing_mm / k as f64;
    r.oct.a_scans = k * (grid.nx - 1) + 1;
    r.oct.b_scans = k * (grid.ny - 1) + 1;
    r.oct.depth_px = 320;
    // The scenario's extraction (its defaults, 0 and 1, suit A-scans 3.5–7× coarser than
    // the real scanner's 14 µm: rig.toml's default 3-A-scan lateral box filter would smear
    // each well wall over 0.15–0.3 mm and read the wall cells high — measured at 0.1 mm:
    // +4.9 mm³ of phantom material on a clean 6 × 6 × 2 mm well, +0.0 with these).
    r.oct.extract_lateral_smooth = scan.extract_lateral_smooth;
    r.oct.extract_median_radius = scan.extract_median_radius;
    r.oct.save_dir = save_dir.display().to_string();
    r.robot.host = "127.0.0.1".into();
    r.laser.host = "127.0.0.1".into();
    // SPEC §2: the total tilt (both axes together) is at most 10°.
    r.robot.tilt_max_deg = 10.0;
    // The lab's rate (rig.toml's default): the exposure's freshness window is 3 periods,
    // 24 ms, which a simulated controller on a loaded 2-core machine keeps (at 500 Hz,
    // 6 ms, a concurrent build made it miss).
    r.robot.rtde_frequency_hz = 125.0;
    r.laser.reply_timeout_s = 0.5;
    r.laser.watchdog_margin_s = 1.0;
    r.laser.window_cleaning_pause_s = 1.0;
    r
}

/// What a simulated rig is started from.
pub struct SimRigSpec<'a> {
    /// The scenario it simulates (plant settings, `[scan]`, laser, rig model).
    pub scenario: &'a Scenario,
    /// Its scene (initial surface, structures).
    pub scene: &'a Scene,
    /// The run's seed: the plant and the simulated OCT are seeded as `rats run` seeds them.
    pub seed: u64,
    /// The plant equal to the planner's model.
    pub ideal: bool,
    /// Multiplier of every simulated wait.
    pub time_scale: f64,
    /// Where the simulated OCT saves its B-scan folders.
    pub save_dir: &'a Path,
    /// A rig.toml to start from (its calibration, laser and robot settings; hosts and
    /// ports are replaced by the simulated devices'); `None`: [`sim_rig_config`].
    pub base: Option<RigConfig>,
    /// The loopback ports (default: free ones).
    pub ports: SimPorts,
    /// The laser daemon's limits (`None`: the Pi's defaults, its off time on the
    /// simulation's clock); the daemon always has a key, rig.toml's or a new one.
    pub daemon: Option<crate::laserd::Config>,
    /// The simulated OCT's field side (mm, to the nearest grid cell); `None`: one field
    /// the size of the whole grid (a scan sees everything at once).
    pub oct_field_mm: Option<f64>,
}

impl<'a> SimRigSpec<'a> {
    /// A simulated rig of `scenario` with the default plant, free ports, the Pi's daemon
    /// limits and [`sim_rig_config`].
    pub fn new(scenario: &'a Scenario, scene: &'a Scene, seed: u64, time_scale: f64, save_dir: &'a Path) -> Self {
        SimRigSpec {
            scenario,
            scene,
            seed,
            ideal: false,
            time_scale,
            save_dir,
            base: None,
            ports: SimPorts::default(),
            daemon: None,
            oct_field_mm: None,
        }
    }
}

/// Per cell of `scene`'s grid, whether the objective lies below the initial surface: the
/// tumour the simulated camera shows tinted.
pub fn objective_mask(scene: &Scene) -> Vec<bool> {
    scene
        .z0
        .z_mm
        .iter()
        .zip(&scene.target)
        .map(|(z, t)| *t < z - 1e-3)
        .collect()
}

/// A simulated rig: the world (plant with the scenario's plant settings, or an ideal
/// one; seeded as `rats run` seeds it) and its devices. The returned rig.toml names the
/// devices as the lab's are named (`rats rig serve --sim` prints it).
pub fn start_sim(spec: SimRigSpec) -> Result<(SimRig, RigConfig)> {
    let SimRigSpec {
        scenario: sc,
        scene,
        seed,
        ideal,
        time_scale,
        save_dir,
        base,
        ports,
        daemon,
        oct_field_mm,
    } = spec;
    let mut rig = base.unwrap_or_else(|| sim_rig_config(scene.grid(), save_dir, &sc.file.scan));
    if let Some(f) = oct_field_mm {
        let g = scene.grid();
        let cells = (f / g.spacing_mm).round();
        if !(2.0..=4000.0).contains(&cells) {
            return Err(HwError::Refused(format!(
                "simulated OCT field {f} mm: must span 2 or more cells of {} mm",
                g.spacing_mm
            )));
        }
        let k = sc.file.scan.ascans_per_cell.max(1);
        rig.oct.a_scans = k * cells as usize + 1;
        rig.oct.b_scans = k * cells as usize + 1;
        rig.validate(&format!("the simulated rig (OCT field {f} mm)"))?;
    }
    let opts = RunOptions::simulation(sc.file.run.mode, ideal, seed);
    let plant = run_plant(sc, &scene.z0, &opts.plant_params(sc), seed);
    let oct = SimOct::new(sc, &scene.z0, seed)?;
    rig.laser.exposure_s = sc.laser().exposure_s;
    // The lab's procedure, as the rig model states it (the plant's window follows its own
    // `[plant] clean_every`).
    rig.laser.window_cleaning_every = sc.file.rig_model.clean_every as u32;
    let mut state = SimState::new(plant, oct, Chain::new(&rig), time_scale, rig.laser.exposure_s);
    state.lesion = objective_mask(scene);
    // The daemon as the lab runs it: a key only this rig.toml holds, its off time on
    // the simulation's clock.
    // rig.toml's key when it has one (`rats rig serve --sim --config`), else a new one.
    let key = match &rig.laser.key {
        Some(k) => {
            crate::laser_auth::Key::from_hex(&k.0).map_err(|e| HwError::Refused(format!("rig.toml laser.key: {e}")))?
        }
        None => crate::laser_auth::Key::generate(),
    };
    let laserd = crate::laserd::Config {
        key: Some(key.clone()),
        ..daemon.unwrap_or_else(|| crate::laserd::Config {
            min_off_s: crate::laserd::Config::default().min_off_s * time_scale,
            ..crate::laserd::Config::default()
        })
    };
    rig.laser.key = Some(crate::rig_config::LaserKey(key.to_hex()));
    let sim = SimRig::start_with(state, &rig, save_dir.to_path_buf(), &laserd, ports)
        .map_err(|e| HwError::io("simulated rig", "127.0.0.1", e))?;
    rig.robot.host = "127.0.0.1".into();
    rig.laser.host = "127.0.0.1".into();
    rig.robot.rtde_port = sim.rtde.port();
    rig.robot.script_port = sim.script.port();
    rig.robot.dashboard_port = sim.dashboard.port();
    rig.laser.port = sim.pi.port();
    rig.oct.serial_port = "(simulated pty)".into();
    Ok((sim, rig))
}

fn devices(rig: &RigConfig, oct: Option<Box<dyn crate::devices::OctScanner>>) -> Result<Devices> {
    let r = &rig.robot;
    let arm = UrClient::connect(
        &r.host,
        r.rtde_port,
        r.script_port,
        r.rtde_frequency_hz,
        Duration::from_secs_f64(r.state_timeout_s),
    )?
    .with_dashboard(&r.host, r.dashboard_port)?;
    let key = rig
        .laser
        .key
        .as_ref()
        .map(|k| crate::laser_auth::Key::from_hex(&k.0))
        .transpose()
        .map_err(|e| HwError::Refused(format!("rig.toml laser.key: {e}")))?;
    let pi = PiLaser::new(
        &rig.laser.host,
        rig.laser.port,
        Duration::from_secs_f64(rig.laser.reply_timeout_s),
    )?
    .with_key(key);
    let stopper = pi.stopper();
    Ok(Devices {
        arm: Box::new(arm),
        laser: Box::new(pi),
        oct,
        laser_stop: std::sync::Arc::new(stopper),
    })
}

/// Connects to the simulated rig's devices through their real transports.
pub fn connect_sim(sim: &mut SimRig, rig: &RigConfig) -> Result<Devices> {
    let port = match sim.take_oct_port() {
        Some(p) => p,
        None => sim
            .new_oct_port(rig)
            .map_err(|e| HwError::io("OCT (Lumedica)", "pty", e))?,
    };
    devices(rig, Some(Box::new(LumedicaClient::from_port(Box::new(port)))))
}

/// Connects to the lab rig named by `rig.toml`.
pub fn connect_lab(rig: &RigConfig) -> Result<Devices> {
    let oct = LumedicaClient::open(&rig.oct.serial_port, rig.oct.baud)?;
    devices(rig, Some(Box::new(oct)))
}

/// The outcome of executing a plan.
#[derive(Clone, Debug)]
pub struct ExecReport {
    /// Shots fired in this session.
    pub fired: usize,
    /// Shots skipped because an earlier session fired them.
    pub skipped: usize,
    /// The surface scanned at the end (when requested).
    pub final_scan: Option<Heightfield>,
    /// What stitching that scan's OCT fields told (`oct.fields_mm`), when it had several.
    pub stitch: Option<rats_engine::closed_loop::fields::StitchReport>,
}

/// What a log says about resuming: the plan and the shots already fired.
pub fn resume_info(log_path: &Path) -> Result<(Plan, BTreeSet<usize>)> {
    let c = read_log(log_path)?;
    let plan = c.plan.ok_or_else(|| HwError::Log {
        path: log_path.display().to_string(),
        message: format!(
            "no /plan record: nothing to resume{}",
            c.damaged.map(|d| format!(" (the log is {d})")).unwrap_or_default()
        ),
    })?;
    let plan: Plan = serde_json::from_value(plan).map_err(|e| HwError::Log {
        path: log_path.display().to_string(),
        message: format!("the logged plan is not a valid plan: {e}"),
    })?;
    plan.validate(&format!("{} (/plan)", log_path.display()))?;
    Ok((plan, c.fired))
}

/// The settings of a rig.toml that a resumed session must share with the session it
/// resumes: all but where the devices are reached (hosts, ports, the OCT's serial port
/// and save folder).
fn resume_relevant(rig: &serde_json::Value) -> serde_json::Value {
    let mut v = rig.clone();
    for (table, keys) in [
        ("robot", &["host", "rtde_port", "script_port", "dashboard_port"][..]),
        ("laser", &["host", "port", "key"][..]),
        ("oct", &["serial_port", "save_dir"][..]),
    ] {
        if let Some(t) = v.get_mut(table).and_then(|t| t.as_object_mut()) {
            keys.iter().for_each(|k| {
                t.remove(*k);
            });
        }
    }
    v
}

/// A resume must run on the rig it started on: the calibration, the TCP, the laser's
/// settings of `rig` must equal those in the log's first `/session` start record. The
/// error names every field that differs.
pub fn check_resume_rig(log_path: &Path, rig: &RigConfig) -> Result<()> {
    let c = read_log(log_path)?;
    let bad = |message: String| HwError::Log {
        path: log_path.display().to_string(),
        message,
    };
    let logged = c
        .sessions
        .iter()
        .find(|s| s["kind"] == "start")
        .map(|s| s["rig"].clone())
        .filter(|r| r.is_object())
        .ok_or_else(|| bad("no /session start record with the rig's settings: cannot check the rig matches".into()))?;
    let now = rig.for_log();
    let (a, b) = (resume_relevant(&logged), resume_relevant(&now));
    let mut diffs = Vec::new();
    if let (Some(a), Some(b)) = (a.as_object(), b.as_object()) {
        for (table, va) in a {
            match (va.as_object(), b.get(table).and_then(|v| v.as_object())) {
                (Some(ta), Some(tb)) => {
                    for (k, x) in ta {
                        if tb.get(k) != Some(x) {
                            diffs.push(format!(
                                "{table}.{k}: logged {x}, now {}",
                                tb.get(k).unwrap_or(&serde_json::Value::Null)
                            ));
                        }
                    }
                }
                _ if b.get(table) != Some(va) => diffs.push(format!("{table}: logged {va}, now {:?}", b.get(table))),
                _ => {}
            }
        }
    }
    if diffs.is_empty() {
        Ok(())
    } else {
        Err(bad(format!(
            "the rig differs from the one the session started on ({}): resume on the same rig.toml",
            diffs.join("; ")
        )))
    }
}

/// Where a session runs and is logged: the rig, the session log, the executor's options.
#[derive(Clone)]
pub struct Session<'a> {
    /// The rig's configuration.
    pub rig: &'a RigConfig,
    /// The MCAP session log to create.
    pub log_path: &'a Path,
    /// The executor's options (dry run, time scale, …).
    pub opts: Options,
}

/// A plan file to execute.
#[derive(Clone, Copy)]
pub struct PlanJob<'a> {
    /// The plan.
    pub plan: &'a Plan,
    /// Where it came from (logged).
    pub source: &'a str,
    /// Shots of the plan already fired (a resume): skipped.
    pub already_fired: &'a BTreeSet<usize>,
    /// The session log a resume continues.
    pub resumed_from: Option<&'a Path>,
    /// Scan this grid after the last shot (not in a dry run).
    pub final_scan_grid: Option<&'a Grid>,
}

/// Executes `job.plan` (skipping `already_fired`) and logs the session into
/// `session.log_path`. On any error the laser is stopped first, then the arm; the log is
/// finished either way.
pub fn execute_plan(job: PlanJob, dev: Devices, session: Session) -> Result<ExecReport> {
    let PlanJob {
        plan,
        source,
        already_fired,
        resumed_from,
        final_scan_grid,
    } = job;
    let Session { rig, log_path, opts } = session;
    if let Some(src) = resumed_from {
        // Creating the new log would truncate the one being resumed.
        let same = src == log_path || matches!((src.canonicalize(), log_path.canonicalize()), (Ok(a), Ok(b)) if a == b);
        if same {
            return Err(HwError::Refused(format!(
                "--log {} is the log being resumed: writing it would destroy the record of what was fired; give another --log",
                log_path.display()
            )));
        }
        check_resume_rig(src, rig)?;
    }
    let start = json!({"kind": "start", "plan_file": source, "plan_fingerprint": plan.fingerprint(), "dry_run": opts.dry_run,
                       "time_scale": opts.time_scale, "rig": rig.for_log(), "resumed_from": resumed_from.map(|p| p.display().to_string()),
                       "already_fired": already_fired});
    let todo: Vec<(usize, Shot)> = plan
        .shots
        .iter()
        .copied()
        .enumerate()
        .filter(|(i, _)| !already_fired.contains(i))
        .collect();
    let skipped = plan.shots.len() - todo.len();
    let dry = opts.dry_run;
    let bracket = Bracket {
        log_path,
        start,
        preamble: Some(("/plan", serde_json::to_value(plan).expect("plain data"))),
        dev,
        rig,
        opts,
    };
    bracket.run(
        |_| {},
        |ex| {
            let targets = ex.prepare(&todo, source)?;
            for ((i, s), t) in todo.iter().zip(&targets) {
                ex.execute_shot(*i, s, t)?;
            }
            let (scan, stitch) = match (final_scan_grid, dry) {
                (Some(g), false) => {
                    let s = ex.scan(g)?;
                    (Some(s.surface), s.stitch)
                }
                _ => (None, None),
            };
            let fired = ex.fired;
            let syncs = ex.log().syncs();
            ex.log().write(
                "/metrics",
                &json!({"fired": fired, "skipped": skipped, "log_syncs": syncs}),
            )?;
            Ok(ExecReport {
                fired,
                skipped,
                final_scan: scan,
                stitch,
            })
        },
        |_| json!({"kind": "end", "outcome": "ok"}),
    )
}

/// One logged session on the rig, the bracket every session shares: the log is created
/// and opened with `start` (and `preamble`, flushed before anything moves), the executor
/// built on the devices and begun, `body` run [`guarded`] (on any error the laser is
/// stopped first, then the arm), and the log closed with an `end` record — `end(result)`
/// on success, the error otherwise — and finished either way.
struct Bracket<'a> {
    log_path: &'a Path,
    start: serde_json::Value,
    preamble: Option<(&'a str, serde_json::Value)>,
    dev: Devices,
    rig: &'a RigConfig,
    opts: Options,
}

impl Bracket<'_> {
    fn run<T>(
        self,
        setup: impl FnOnce(&mut Executor),
        body: impl FnOnce(&mut Executor) -> Result<T>,
        end: impl FnOnce(&T) -> serde_json::Value,
    ) -> Result<T> {
        let mut log = SessionLog::create(self.log_path)?;
        log.write("/session", &self.start)?;
        if let Some((topic, v)) = &self.preamble {
            log.write(topic, v)?;
            log.flush()?;
        }
        let result = {
            let mut ex = Executor::new(self.dev, self.rig, &mut log, self.opts);
            setup(&mut ex);
            guarded(&mut ex, |ex| {
                ex.begin()?;
                body(ex)
            })
        };
        let outcome = match &result {
            Ok(r) => end(r),
            Err(e) => json!({"kind": "end", "outcome": "error", "error": e.to_string()}),
        };
        log.write("/session", &outcome)?;
        log.finish()?;
        result
    }
}

/// The rig as a world of the engine's closed loop: every scan and shot goes through the
/// executor (and so through the devices, with the interlocks and the session log).
/// `truth` is the simulated rig's shared state, for metrics only; `None` on the lab rig.
pub struct RigWorld<'e, 'l> {
    /// The executor over the connected devices.
    pub ex: &'e mut Executor<'l>,
    /// The simulated rig's truth, when there is one.
    pub truth: Option<std::sync::Arc<std::sync::Mutex<SimState>>>,
}

impl World for RigWorld<'_, '_> {
    type Error = HwError;

    fn scan(&mut self, grid: &Grid) -> Result<Scan> {
        self.ex.scan(grid)
    }

    fn fire(&mut self, index: usize, shot: &Shot) -> Result<Option<Delivery>> {
        let t = self.ex.prepare(&[(index, *shot)], "closed loop")?;
        self.ex.execute_shot(index, shot, &t[0])?;
        Ok(None)
    }

    fn truth(&self) -> Option<Heightfield> {
        self.truth
            .as_ref()
            .map(|s| s.lock().unwrap_or_else(|p| p.into_inner()).plant.surface.clone())
    }

    fn rig_truth(&self) -> Option<RigTruth> {
        self.truth
            .as_ref()
            .map(|s| RigTruth::of(&s.lock().unwrap_or_else(|p| p.into_inner()).plant))
    }

    fn note(&mut self, event: &LoopEvent) -> Result<()> {
        self.ex.event(event.to_json())
    }
}

/// The engine's closed loop to run on the rig.
pub struct LoopJob<'a> {
    /// The scenario.
    pub scenario: &'a Scenario,
    /// Its scene.
    pub scene: &'a Scene,
    /// The run's options.
    pub opts: RunOptions,
    /// The planner's backend.
    pub evaluator: &'a dyn Evaluator,
    /// The simulated rig's state, for metrics only; `None` on the lab rig.
    pub truth: Option<std::sync::Arc<std::sync::Mutex<SimState>>>,
}

/// Runs the engine's closed loop on the rig with a session log; on error the laser is
/// stopped first and the log finished.
pub fn run_closed_loop_session(
    job: LoopJob,
    dev: Devices,
    session: Session,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunResult> {
    let LoopJob {
        scenario: sc,
        scene,
        opts,
        evaluator,
        truth,
    } = job;
    let Session {
        rig,
        log_path,
        opts: exec,
    } = session;
    let bracket = Bracket {
        log_path,
        start: json!({"kind": "start", "scenario": sc.file.name, "mode": opts.mode.to_string(), "seed": opts.seed, "time_scale": exec.time_scale, "rig": rig.for_log(), "already_fired": []}),
        preamble: None,
        dev,
        rig,
        opts: exec,
    };
    bracket.run(
        |ex| {
            ex.set_crater_model(sc.laser());
            ex.stitch_prior = stitch_prior(&sc.file.rig_model);
        },
        |ex| {
            let mut world = RigWorld { ex, truth };
            let r = closed_loop::run(&mut world, sc, scene, opts, evaluator, progress)?;
            world.ex.log().write(
                "/metrics",
                &json!({"source": if r.metrics_from_truth { "simulated plant (truth)" } else { "planner belief (last scan + predictions)" },
                        "metrics": r.metrics, "predicted": r.predicted, "shots": r.shots.len()}),
            )?;
            Ok(r)
        },
        |r| json!({"kind": "end", "outcome": "ok", "shots": r.shots.len(), "stop_reason": r.stop_reason.to_string()}),
    )
}

/// How a scan's OCT fields are stitched, from what the lab knows of its rig: each
/// field's placement error per axis from the repositioning error's magnitude
/// (`[mean, sd]`: `√((mean² + sd²)/2)`), the heights' noise from the scans' speckle.
pub fn stitch_prior(m: &rats_engine::model::rig_model::RigModel) -> crate::executor::StitchPrior {
    let [mean, sd] = m.reposition_mm;
    crate::executor::StitchPrior {
        placement_mm: ((mean * mean + sd * sd) / 2.0).sqrt().max(1e-3),
        height_mm: m.speckle_sd_mm.max(0.005),
    }
}

/// A default log path next to the plan: `PLAN-session.mcap`, or `-resume.mcap` for a resume.
pub fn default_log_path(base: &Path, resume: bool) -> PathBuf {
    let stem = base
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or("session".into());
    base.with_file_name(format!("{stem}-{}.mcap", if resume { "resume" } else { "session" }))
}
