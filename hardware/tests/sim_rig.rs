//! End-to-end tests of the executor against the simulated devices, through real
//! sockets and a pty: the happy path, every fault path, resume and dry run.

use rats_engine::model::scene::Scene;
use rats_engine::model::shot::Shot;
use rats_engine::scenario::Scenario;
use rats_hardware::executor::Options;
use rats_hardware::log::read_log;
use rats_hardware::plan::Plan;
use rats_hardware::rig_config::RigConfig;
use rats_hardware::sessions::{connect_sim, execute_plan, resume_info, start_sim, PlanJob, Session, SimRigSpec};
use rats_hardware::sim::{Faults, SimRig};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::Duration;

const SCALE: f64 = 0.01;

fn scenario() -> Scenario {
    Scenario::from_toml(
        "name = \"tiny\"\n[grid]\nsize_mm = [4.0, 4.0]\n[objective]\nkind = \"rect_well\"\nsize_mm = [2.0, 2.0]\ndepth_mm = 1.0\n\
         [planner]\nnodes = 300\n[run]\nmax_shots = 12\nrescan_every = 4\n",
        "tiny.toml",
        ".".into(),
    )
    .unwrap()
}

struct Setup {
    sim: SimRig,
    rig: RigConfig,
    _sc: Scenario,
    scene: Scene,
    dir: tempfile::TempDir,
}

fn setup(faults: Faults) -> Setup {
    setup_scaled(faults, SCALE)
}

/// [`setup`] with the simulated world's durations times `scale`.
fn setup_scaled(faults: Faults, scale: f64) -> Setup {
    let sc = scenario();
    let scene = sc.build_scene(1).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (sim, rig) = start_sim(SimRigSpec::new(&sc, &scene, 1, scale, &dir.path().join("oct"))).unwrap();
    sim.state().faults = faults;
    Setup {
        sim,
        rig,
        _sc: sc,
        scene,
        dir,
    }
}

fn plan(n: usize) -> Plan {
    let shots = (0..n)
        .map(|i| Shot {
            x_mm: -0.6 + 0.4 * (i % 4) as f64,
            y_mm: -0.6 + 0.4 * (i / 4) as f64,
            z_mm: 0.0,
            tilt_x_rad: if i % 2 == 0 { 0.05 } else { 0.0 },
            tilt_y_rad: 0.0,
            duty_pct: 40.0,
        })
        .collect();
    Plan::new(Some("tiny".into()), Some(1), Some([-2.0, -2.0, 2.0, 2.0]), shots)
}

fn opts() -> Options {
    Options {
        time_scale: SCALE,
        ..Options::default()
    }
}

fn opts_exec() -> Options {
    opts()
}

/// A plan file's job as the tests run it (source `plan.json`, not a resume).
fn job<'a>(
    p: &'a Plan,
    fired: &'a BTreeSet<usize>,
    final_scan: Option<&'a rats_engine::model::heightfield::Grid>,
) -> PlanJob<'a> {
    PlanJob {
        plan: p,
        source: "plan.json",
        already_fired: fired,
        resumed_from: None,
        final_scan_grid: final_scan,
    }
}

/// A session on `rig` logged to `log`.
fn session<'a>(rig: &'a RigConfig, log: &'a Path, o: Options) -> Session<'a> {
    Session {
        rig,
        log_path: log,
        opts: o,
    }
}

fn run(
    s: &mut Setup,
    p: &Plan,
    log: &Path,
    o: Options,
    fired: &BTreeSet<usize>,
) -> rats_hardware::Result<rats_hardware::sessions::ExecReport> {
    let dev = connect_sim(&mut s.sim, &s.rig).unwrap();
    execute_plan(job(p, fired, None), dev, session(&s.rig, log, o))
}

/// The state every fault must end in: laser off (the Pi's own state), arm still, no
/// interlock violation, log finished and readable with the error recorded.
fn assert_safe_end(s: &Setup, log: &Path, want_error: &str, err: &rats_hardware::HwError) {
    let msg = err.to_string();
    assert!(msg.contains(want_error), "error {msg:?} should mention {want_error:?}");
    // The laser is off when the session returns its error (its stop was confirmed by
    // `status`): 0 ms after the return, as the laser daemon drove the output.
    assert!(
        !s.sim.state().laser_emitting(),
        "the laser daemon's output is on when the session returned: {msg}"
    );
    // The arm decelerates on `stopl`: still within 30 ms. (Still whether or not the
    // arm was stopped, once a move ends: `stopl` itself must have arrived.)
    std::thread::sleep(Duration::from_millis(30));
    let mut w = s.sim.state();
    assert!(w.stops >= 1, "no stopl was sent after: {msg}");
    assert!(!w.arm_moving(), "the arm still moves after: {msg}");
    assert_eq!(w.interlock_violations, 0);
    drop(w);
    let c = read_log(log).unwrap();
    assert!(c.finished && c.damaged.is_none(), "log not complete");
    assert!(
        c.errors.iter().any(|e| e.contains(want_error)),
        "log errors {:?}",
        c.errors
    );
}

/// Resumes from `log` with the faults cleared; every planned shot ends up fired exactly
/// once across both sessions.
fn resume_completes_without_repeats(s: &mut Setup, log: &Path, n: usize) {
    let before = s.sim.state().emissions.len();
    let (p, fired) = resume_info(log).unwrap();
    s.sim.state().faults = Faults::default();
    s.sim.state().unlock_protective_stop();
    std::thread::sleep(Duration::from_millis(60)); // let a transient glitch pass
    let log2 = s.dir.path().join("resume.mcap");
    let r = run(s, &p, &log2, opts(), &fired).unwrap();
    assert_eq!(r.skipped, fired.len());
    assert_eq!(r.fired, n - fired.len());
    let w = s.sim.state();
    assert_eq!(
        w.emissions.len(),
        n,
        "total emissions over both sessions (before resume: {before})"
    );
    // No aim repeated: each emission hit a different planned point.
    let mut seen = BTreeSet::new();
    for e in &w.emissions {
        assert!(
            seen.insert(((e.hit_mm[0] * 10.0).round() as i64, (e.hit_mm[1] * 10.0).round() as i64)),
            "repeated shot at {:?}",
            e.hit_mm
        );
    }
    let c = read_log(&log2).unwrap();
    let all: BTreeSet<usize> = c.fired.clone();
    assert_eq!(all, (0..n).collect::<BTreeSet<_>>());
}

fn log_path(s: &Setup) -> PathBuf {
    s.dir.path().join("session.mcap")
}

#[test]
fn plan_runs_through_the_sockets_and_cuts_where_the_beam_meets_the_tissue() {
    let mut s = setup(Faults::default());
    let p = plan(6);
    let log = log_path(&s);
    let r = run(&mut s, &p, &log, opts(), &BTreeSet::new()).unwrap();
    assert_eq!((r.fired, r.skipped), (6, 0));
    let w = s.sim.state();
    assert_eq!(w.emissions.len(), 6);
    assert_eq!(w.interlock_violations, 0);
    assert!(!w.laser_emitting());
    for (e, sh) in w.emissions.iter().zip(&p.shots) {
        // The beam met the tissue on the planned axis (through the aim point along the
        // tilted beam), within the settle tolerance, wherever the surface really was.
        let v = sh.beam_direction();
        let t = (e.hit_mm[2] - sh.z_mm) / v[2];
        let (x, y) = (sh.x_mm + t * v[0], sh.y_mm + t * v[1]);
        assert!(
            (e.hit_mm[0] - x).abs() < 0.06 && (e.hit_mm[1] - y).abs() < 0.06,
            "{e:?} vs {sh:?}"
        );
        assert!((e.exposure_fraction - 1.0).abs() < 1e-12);
        assert!(!e.arm_moved);
    }
    assert_eq!(w.laser_requests.iter().filter(|a| *a == "set_pwm").count(), 6);
    drop(w);
    let c = read_log(&log).unwrap();
    assert!(c.finished);
    assert_eq!(c.done, (0..6).collect());
    assert!(c.counts["/command"] > 6 * 4 && c.counts["/reply"] > 6 * 3);
}

#[test]
fn a_calibration_error_shows_where_the_laser_really_cuts() {
    let mut s = setup(Faults::default());
    // The true laser focus sits 0.5 mm further along OCT x than rig.toml says.
    let mut truth = s.rig.clone();
    let mut t = truth.calibration.oct_from_laser;
    t.translation_mm[0] += 0.5;
    truth.calibration.oct_from_laser = t;
    s.sim.state().chain = rats_hardware::chain::Chain::new(&truth);
    let p = plan(4);
    let log = log_path(&s);
    run(&mut s, &p, &log, opts(), &BTreeSet::new()).unwrap();
    let w = s.sim.state();
    for (e, sh) in w.emissions.iter().zip(&p.shots).filter(|(_, sh)| sh.tilt_x_rad == 0.0) {
        assert!(
            (e.hit_mm[0] - sh.x_mm - 0.5).abs() < 0.06 && (e.hit_mm[1] - sh.y_mm).abs() < 0.06,
            "{e:?} vs {sh:?}"
        );
    }
}

#[test]
fn disconnect_mid_move_stops_everything_and_resumes() {
    let mut s = setup(Faults {
        rtde_disconnect_at_move: Some(3),
        ..Faults::default()
    });
    let log = log_path(&s);
    let e = run(&mut s, &plan(6), &log, opts(), &BTreeSet::new()).unwrap_err();
    assert_safe_end(&s, &log, "RTDE stream lost", &e);
    assert_eq!(s.sim.state().emissions.len(), 2, "shots before the disconnected move");
    resume_completes_without_repeats(&mut s, &log, 6);
}

#[test]
fn missing_laser_reply_times_out_and_the_laser_is_stopped_on_a_fresh_connection() {
    let mut s = setup(Faults {
        laser_silent: Some(("set_pwm".into(), 2)),
        ..Faults::default()
    });
    s.rig.laser.reply_timeout_s = 0.3;
    let log = log_path(&s);
    let e = run(&mut s, &plan(6), &log, opts(), &BTreeSet::new()).unwrap_err();
    assert_safe_end(&s, &log, "timeout", &e);
    // The silent set_pwm had turned the laser on: the stop went out anyway.
    assert_eq!(s.sim.state().emissions.len(), 2);
    resume_completes_without_repeats(&mut s, &log, 6);
}

#[test]
fn garbage_laser_reply_is_a_protocol_error() {
    let mut s = setup(Faults {
        laser_garbage: Some(("status".into(), 3)),
        ..Faults::default()
    });
    let log = log_path(&s);
    let e = run(&mut s, &plan(6), &log, opts(), &BTreeSet::new()).unwrap_err();
    assert_safe_end(&s, &log, "not a valid reply", &e);
    resume_completes_without_repeats(&mut s, &log, 6);
}

#[test]
fn oct_capture_timeout_is_an_error_and_resume_fires_nothing_again() {
    let mut s = setup(Faults {
        oct_capture_timeout_at: Some(1),
        ..Faults::default()
    });
    s.rig.oct.capture_timeout_s = 0.5;
    let log = log_path(&s);
    let p = plan(4);
    let dev = connect_sim(&mut s.sim, &s.rig).unwrap();
    let grid = *s.scene.grid();
    let none = BTreeSet::new();
    let e = execute_plan(job(&p, &none, Some(&grid)), dev, session(&s.rig, &log, opts())).unwrap_err();
    assert_safe_end(&s, &log, "CaptureComplete", &e);
    let (p2, fired) = resume_info(&log).unwrap();
    assert_eq!(fired.len(), 4);
    let dev = connect_sim(&mut s.sim, &s.rig).unwrap();
    let r_log = s.dir.path().join("r.mcap");
    let r = execute_plan(job(&p2, &fired, Some(&grid)), dev, session(&s.rig, &r_log, opts())).unwrap();
    assert_eq!((r.fired, r.skipped), (0, 4));
    assert_eq!(s.sim.state().emissions.len(), 4);
    // The rescan through B-scans sees the cut: the surface is below the initial one.
    let scan = r.final_scan.unwrap();
    let truth = s.sim.state().plant.surface.clone();
    let (lo, _) = scan.min_max();
    assert!(lo < -0.5, "deepest scanned point {lo}");
    // Away from the steep crater walls (where the 0.07 mm repositioning error dominates)
    // the scan is the truth plus 0.02 mm speckle: the median error is well below 0.05 mm.
    let mut d: Vec<f64> = scan
        .z_mm
        .iter()
        .zip(&truth.z_mm)
        .map(|(a, b)| ((a - b) as f64).abs())
        .collect();
    d.sort_by(f64::total_cmp);
    assert!(d[d.len() / 2] < 0.03, "median |scan - truth| {} mm", d[d.len() / 2]);
}

#[test]
fn protective_stop_mid_move_ends_safely_and_resumes_after_unlock() {
    let mut s = setup(Faults {
        protective_stop_at_move: Some(2),
        ..Faults::default()
    });
    let log = log_path(&s);
    let e = run(&mut s, &plan(6), &log, opts(), &BTreeSet::new()).unwrap_err();
    assert_safe_end(&s, &log, "protective stop", &e);
    assert_eq!(s.sim.state().emissions.len(), 1);
    resume_completes_without_repeats(&mut s, &log, 6);
}

#[test]
fn nan_pose_from_the_controller_is_an_error() {
    let mut s = setup(Faults {
        nan_pose_at_move: Some(2),
        ..Faults::default()
    });
    let log = log_path(&s);
    let e = run(&mut s, &plan(6), &log, opts(), &BTreeSet::new()).unwrap_err();
    assert_safe_end(&s, &log, "non-finite pose", &e);
    resume_completes_without_repeats(&mut s, &log, 6);
}

#[test]
fn ctrl_c_mid_shot_stops_the_laser_and_the_shot_is_not_repeated() {
    let mut s = setup(Faults::default());
    let log = log_path(&s);
    let o = Options {
        time_scale: 0.05,
        ..Options::default()
    };
    let cancel = o.cancel.clone();
    let world = s.sim.state.clone();
    let watcher = std::thread::spawn(move || loop {
        let (on, n) = {
            let w = world.lock().unwrap();
            (
                w.laser_emitting(),
                w.laser_requests.iter().filter(|a| *a == "set_pwm").count(),
            )
        };
        if on && n == 3 {
            cancel.store(true, Ordering::SeqCst); // what the Ctrl-C handler does
            return;
        }
        std::thread::sleep(Duration::from_millis(1));
    });
    let e = run(&mut s, &plan(6), &log, o, &BTreeSet::new()).unwrap_err();
    watcher.join().unwrap();
    assert_safe_end(&s, &log, "Ctrl-C", &e);
    {
        let w = s.sim.state();
        assert_eq!(w.emissions.len(), 3);
        assert!(w.emissions[2].exposure_fraction < 1.0, "the third shot was cut short");
    }
    resume_completes_without_repeats(&mut s, &log, 6);
}

/// A setup whose exposure is 0.75 s (time scale 0.5) and whose daemon has the limits
/// `daemon`: long enough that keepalives run and that the daemon's on-time limit cannot
/// end a shot before the watchdog or the deadman has to.
fn long_exposure_setup(faults: Faults, daemon: rats_hardware::laserd::Config) -> Setup {
    let sc = scenario();
    let scene = sc.build_scene(1).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let oct = dir.path().join("oct");
    let (sim, rig) = start_sim(SimRigSpec {
        daemon: Some(daemon),
        ..SimRigSpec::new(&sc, &scene, 1, LONG_SCALE, &oct)
    })
    .unwrap();
    sim.state().faults = faults;
    Setup {
        sim,
        rig,
        _sc: sc,
        scene,
        dir,
    }
}

const LONG_SCALE: f64 = 0.5;

/// One shot whose executor stalls `stall_ms` mid-exposure, its watchdog margin
/// `margin_s`: the log and the session's error.
fn stall_one_shot(s: &mut Setup, margin_s: f64, stall_ms: u64) -> (PathBuf, rats_hardware::HwError) {
    s.rig.laser.watchdog_margin_s = margin_s;
    let log = log_path(s);
    let o = Options {
        time_scale: LONG_SCALE,
        stall_during_exposure: Some(Duration::from_millis(stall_ms)),
        ..Options::default()
    };
    let e = run(s, &plan(1), &log, o, &BTreeSet::new()).unwrap_err();
    (log, e)
}

/// The daemon's events so far.
fn laser_events(s: &Setup) -> Vec<rats_hardware::laserd::Event> {
    s.sim.state().laser_events.iter().cloned().collect()
}

/// The executor stalls mid-exposure for 1.5 s: its watchdog (0.2 s) stops the laser on
/// a fresh connection. The daemon's deadman (1 s here) and on-time limit (0.875 s) come
/// later, so only the watchdog can have ended it: the daemon records a `stop` request,
/// no cut-off of its own. Before, the exposure was 15 ms: the on-time limit ended it
/// first and the test passed with the watchdog broken.
#[test]
fn watchdog_stops_the_laser_when_the_executor_stalls() {
    let mut s = long_exposure_setup(
        Faults::default(),
        rats_hardware::laserd::Config {
            deadman_s: 1.0,
            min_off_s: 0.0,
            ..Default::default()
        },
    );
    let (log, e) = stall_one_shot(&mut s, 0.2, 1500);
    assert_safe_end(&s, &log, "watchdog", &e);
    let ev = laser_events(&s);
    assert!(
        ev.iter().any(|e| e.kind == "stop" && e.detail.contains("after")),
        "no stop request ended the emission: {ev:?}"
    );
    assert!(
        !ev.iter().any(|e| e.kind == "off"),
        "the daemon cut it off itself, so the watchdog did not act: {ev:?}"
    );
    resume_completes_without_repeats(&mut s, &log, 1);
}

/// The executor stalls with its watchdog at its slowest (2 s): the daemon's deadman
/// (0.25 s without a keepalive) ends the emission, and the executor reports the daemon's
/// reason when it wakes. The next session sees the cut-off at its start, logs it and
/// acknowledges it.
#[test]
fn the_daemons_deadman_ends_the_shot_of_a_stalled_executor() {
    let mut s = long_exposure_setup(Faults::default(), Default::default());
    let (log, e) = stall_one_shot(&mut s, 2.0, 1200);
    assert_safe_end(&s, &log, "deadman", &e);
    let ev = laser_events(&s);
    assert!(
        ev.iter().any(|e| e.kind == "off" && e.detail.contains("deadman")),
        "{ev:?}"
    );
    std::thread::sleep(Duration::from_millis(150)); // the daemon's minimum off time
    resume_completes_without_repeats(&mut s, &log, 1);
    let c = read_log(&s.dir.path().join("resume.mcap")).unwrap();
    assert!(
        c.events
            .iter()
            .any(|e| e["kind"] == "laser_cutoff_before_session" && e["reason"].as_str().unwrap().contains("deadman")),
        "{:?}",
        c.events
    );
}

/// Keepalives run during a 0.75 s exposure (four per 0.25 s deadman interval), written
/// without waiting for their replies; the shot ends by the executor's stop. Before, every
/// test exposure was shorter than the first keepalive's interval.
#[test]
fn keepalives_hold_a_long_exposure_and_the_executor_ends_it() {
    let mut s = long_exposure_setup(Faults::default(), Default::default());
    let log = log_path(&s);
    let o = Options {
        time_scale: LONG_SCALE,
        ..Options::default()
    };
    run(&mut s, &plan(2), &log, o, &BTreeSet::new()).unwrap();
    assert_eq!(read_log(&log).unwrap().done.len(), 2);
    let w = s.sim.state();
    // Keepalives the daemon received between each set_pwm and the stop after it.
    let mut per_shot = Vec::new();
    let mut n: Option<usize> = None;
    for a in &w.laser_requests {
        match a.as_str() {
            "set_pwm" => n = Some(0),
            "keepalive" => n = n.map(|k| k + 1),
            "stop" => per_shot.extend(n.take()),
            _ => {}
        }
    }
    assert_eq!(per_shot.len(), 2, "{:?}", w.laser_requests);
    assert!(
        per_shot.iter().all(|k| *k >= 6),
        "keepalives per 0.75 s exposure: {per_shot:?}"
    );
    let ev: Vec<_> = w.laser_events.iter().collect();
    assert!(!ev.iter().any(|e| e.kind == "off"), "the daemon cut a shot: {ev:?}");
    assert_eq!(ev.iter().filter(|e| e.kind == "stop").count(), 2, "{ev:?}");
}

/// RTDE goes silent while the laser is on (the connection stays open): the executor
/// stops the laser once no newer sample came for 3 periods. Before, a sample 0.5 s old
/// passed the watch. Asserted on events: no sample was sent while the laser was on, and
/// the error names the last sample's controller time.
#[test]
fn rtde_stalled_while_emitting_stops_the_laser() {
    // A 75 ms exposure: longer than the window (3 periods at 125 Hz, 24 ms).
    let scale = 0.05;
    let mut s = setup_scaled(
        Faults {
            rtde_stall_when_on: true,
            ..Faults::default()
        },
        scale,
    );
    let log = log_path(&s);
    let o = Options {
        time_scale: scale,
        ..Options::default()
    };
    let e = run(&mut s, &plan(2), &log, o, &BTreeSet::new()).unwrap_err();
    assert_safe_end(&s, &log, "an RTDE sample newer than controller time", &e);
    let w = s.sim.state();
    assert_eq!(w.emissions.len(), 1);
    assert_eq!(
        w.trace.on_at_sample, w.trace.off_at_sample,
        "samples were sent while on"
    );
    let last = format!("{:.4}", w.trace.last_sample_ts_at_off);
    assert!(
        e.to_string().contains(&last),
        "{e} should name the last sample, t = {last} s"
    );
}

#[test]
fn out_of_reach_shot_is_refused_before_anything_moves() {
    let mut s = setup(Faults::default());
    let mut p = plan(4);
    p.bounds_mm = None;
    p.shots[3].x_mm = 900.0; // outside the workspace box
    let log = log_path(&s);
    let e = run(&mut s, &p, &log, opts(), &BTreeSet::new()).unwrap_err();
    assert!(
        e.to_string().contains("shot 3") && e.to_string().contains("workspace"),
        "{e}"
    );
    let w = s.sim.state();
    assert_eq!(w.moves, 0, "nothing moved");
    assert!(
        !w.laser_requests.iter().any(|a| a == "start" || a == "set_pwm"),
        "{:?}",
        w.laser_requests
    );
    assert!(w.emissions.is_empty());
    drop(w);
    assert!(read_log(&log).unwrap().finished);
}

#[test]
fn dry_run_moves_nothing_and_fires_nothing() {
    let mut s = setup(Faults::default());
    let log = log_path(&s);
    let o = Options {
        dry_run: true,
        ..opts()
    };
    let r = run(&mut s, &plan(6), &log, o, &BTreeSet::new()).unwrap();
    assert_eq!(r.fired, 0);
    let w = s.sim.state();
    assert_eq!(
        (w.moves, w.stops, w.laser_requests.len(), w.emissions.len()),
        (0, 0, 0, 0)
    );
    drop(w);
    let c = read_log(&log).unwrap();
    assert!(c.fired.is_empty() && c.counts["/shot"] == 6);
}

/// One scenario through both worlds of the engine's one closed loop: the plant directly,
/// and the simulated devices over their sockets and pty. Both runs are
/// `rats_engine::closed_loop::run`; the rig's session log shows the loop's own events
/// (one `plan` event per replan, the constraint's source, one `/scan` per scan). The
/// metrics agree within the plant's noise: the median of three rig seeds against the mean
/// of five direct seeds, within 4× the direct runs' seed-to-seed sd (floors of 0.03 IoU and
/// 5 % of the removed volume). One seed alone is not a fair comparison: with ~10 shots a
/// single different shot moves the removed volume by ~20 % (seed 2 did, after the f32
/// crater profile changed which shots the tree found).
#[test]
fn closed_loop_through_the_devices_matches_the_simulation_within_noise() {
    use rats_engine::closed_loop::metrics::Metrics;
    use rats_engine::closed_loop::{self, RunOptions};
    use rats_engine::plan::CpuEvaluator;
    use rats_engine::scenario::Mode;
    let sc = scenario();
    let opts = |seed| RunOptions::simulation(Mode::Feedback, false, seed);
    let direct = |seed: u64| {
        let scene = sc.build_scene(seed).unwrap();
        closed_loop::simulate(&sc, &scene, opts(seed), &CpuEvaluator, &mut |_| {}).unwrap()
    };
    let spread: Vec<_> = (2..7).map(direct).collect();
    let stats = |f: &dyn Fn(&Metrics) -> f64| {
        let v: Vec<f64> = spread.iter().map(|r| f(&r.metrics)).collect();
        let m = v.iter().sum::<f64>() / v.len() as f64;
        let sd = (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt();
        (m, sd)
    };
    let mut rig_metrics = Vec::new();
    for seed in [2u64, 3, 4] {
        let scene = sc.build_scene(seed).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let (mut sim, rig) = start_sim(SimRigSpec::new(&sc, &scene, seed, SCALE, &dir.path().join("oct"))).unwrap();
        let dev = connect_sim(&mut sim, &rig).unwrap();
        let log = dir.path().join("loop.mcap");
        let mut seen = 0;
        let job = rats_hardware::sessions::LoopJob {
            scenario: &sc,
            scene: &scene,
            opts: opts(seed),
            evaluator: &CpuEvaluator,
            truth: Some(sim.state.clone()),
        };
        let r =
            rats_hardware::sessions::run_closed_loop_session(job, dev, session(&rig, &log, opts_exec()), &mut |p| {
                seen = p.shots
            })
            .unwrap();
        assert!(r.metrics_from_truth, "the simulated rig's truth gives the metrics");
        assert_eq!(seen, r.shots.len(), "progress reported every shot");
        let truth = rats_engine::closed_loop::metrics::compute(&scene, &sim.state().plant.surface.z_mm);
        assert_eq!(r.metrics, truth);
        assert!(!r.shots.is_empty() && r.rescans > 0);
        assert_eq!(sim.state().interlock_violations, 0);
        let c = read_log(&log).unwrap();
        assert!(c.finished && c.counts["/scan"] as usize == r.rescans + 1);
        let plan_events = c.events.iter().filter(|e| e["kind"] == "plan").count();
        assert_eq!(plan_events, r.replans, "one loop event per replan");
        let constraint = c
            .events
            .iter()
            .find(|e| e["kind"] == "constraint")
            .expect("constraint event");
        assert_eq!(
            constraint["source"], "segmented first scan",
            "the rig's own scan is segmented"
        );
        rig_metrics.push(truth);
    }
    assert!(spread.iter().all(|d| d.rescans > 0));
    let median = |f: &dyn Fn(&Metrics) -> f64| {
        let mut v: Vec<f64> = rig_metrics.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (m_iou, sd_iou) = stats(&|m| m.iou);
    let tol_iou = (4.0 * sd_iou).max(0.03);
    let rig_iou = median(&|m| m.iou);
    assert!(
        (rig_iou - m_iou).abs() <= tol_iou,
        "IoU: rig median {rig_iou} vs direct mean {m_iou} (tolerance {tol_iou})"
    );
    let (m_v, sd_v) = stats(&|m| m.removed_volume_mm3);
    let tol_v = (4.0 * sd_v).max(0.05 * m_v);
    let rig_v = median(&|m| m.removed_volume_mm3);
    assert!(
        (rig_v - m_v).abs() <= tol_v,
        "removed: rig median {rig_v} vs direct mean {m_v} mm³ (tolerance {tol_v})"
    );
}

// ---------------------------------------------------------------- misbehaving devices

/// A Pi whose every read succeeds but whose reply never completes in time: the timeout
/// holds for the whole reply, so the session ends at 0.3 s with a protocol error.
#[test]
fn a_laser_that_trickles_its_reply_times_out_and_the_laser_is_stopped() {
    let mut s = setup(Faults {
        laser_trickle: Some(("status".into(), 3)),
        ..Faults::default()
    });
    // Every read gets a byte within 50 ms; the whole reply takes longer than 0.3 s.
    s.rig.laser.reply_timeout_s = 0.3;
    let log = log_path(&s);
    let e = run(&mut s, &plan(4), &log, opts(), &BTreeSet::new()).unwrap_err();
    assert_safe_end(&s, &log, "incomplete after 0.3", &e);
    assert!(e.to_string().contains("laser (Pi)"), "{e}");
    resume_completes_without_repeats(&mut s, &log, 4);
}

#[test]
fn garbage_on_the_rtde_stream_is_a_device_error_with_the_laser_off() {
    let mut s = setup(Faults {
        rtde_garbage_at_move: Some(2),
        ..Faults::default()
    });
    let log = log_path(&s);
    let e = run(&mut s, &plan(4), &log, opts(), &BTreeSet::new()).unwrap_err();
    assert_safe_end(&s, &log, "RTDE stream lost", &e);
    assert!(e.to_string().contains("below the 3-byte header"), "{e}");
}

#[test]
fn a_garbage_line_from_the_oct_is_a_protocol_error_with_the_laser_off() {
    let mut s = setup(Faults {
        oct_garbage_at: Some(1),
        ..Faults::default()
    });
    let log = log_path(&s);
    let dev = connect_sim(&mut s.sim, &s.rig).unwrap();
    let grid = *s.scene.grid();
    let (p, none) = (plan(2), BTreeSet::new());
    let e = execute_plan(job(&p, &none, Some(&grid)), dev, session(&s.rig, &log, opts())).unwrap_err();
    assert_safe_end(&s, &log, "OCT (Lumedica): protocol error", &e);
}

// ---------------------------------------------------------------- hostile clients

mod hostile {
    use super::*;
    use rats_hardware::rtde::{Codec, Packet, Side, OUTPUTS};
    use std::io::{Read, Write};
    use std::net::TcpStream;
    use std::time::Instant;

    fn connect(addr: std::net::SocketAddr) -> TcpStream {
        let c = TcpStream::connect(addr).unwrap();
        c.set_read_timeout(Some(Duration::from_millis(300))).unwrap();
        c
    }

    /// Reads what the server sends until it closes or `limit` passes.
    fn read_all(c: &mut TcpStream, limit: Duration) -> (Vec<u8>, bool) {
        let (mut out, t0) = (Vec::new(), Instant::now());
        let mut b = [0u8; 1024];
        while t0.elapsed() < limit {
            match c.read(&mut b) {
                Ok(0) => return (out, true),
                Ok(n) => out.extend_from_slice(&b[..n]),
                Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
                Err(_) => return (out, true),
            }
        }
        (out, false)
    }

    fn pseudo_random(n: usize, seed: u32) -> Vec<u8> {
        let mut x = seed.wrapping_mul(2_654_435_761).max(1);
        (0..n)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                x as u8
            })
            .collect()
    }

    #[test]
    fn rtde_server_survives_garbage_cut_packets_slow_bytes_and_odd_rates() {
        let s = setup(Faults::default());
        // Random bytes: the session waits for the packet their first two bytes declare, or
        // ends at a framing error; a size below the header always ends it.
        for seed in 1..4 {
            let mut c = connect(s.sim.rtde);
            let _ = c.write_all(&pseudo_random(300, seed));
            let _ = read_all(&mut c, Duration::from_millis(50));
        }
        let mut c = connect(s.sim.rtde);
        c.write_all(&[0, 1, b'V', 0xff, 0xff]).unwrap();
        let (_, closed) = read_all(&mut c, Duration::from_millis(300));
        assert!(
            closed,
            "the server closes a session whose packet size is below the header"
        );
        // A client that stops mid-packet, then hangs up.
        let mut c = connect(s.sim.rtde);
        c.write_all(&Packet::RequestProtocolVersion(2).encode()[..3]).unwrap();
        std::thread::sleep(Duration::from_millis(50));
        drop(c);
        // A byte every 20 ms still frames: the server answers the whole request.
        let mut c = connect(s.sim.rtde);
        for b in Packet::RequestProtocolVersion(2).encode() {
            c.write_all(&[b]).unwrap();
            std::thread::sleep(Duration::from_millis(20));
        }
        let mut codec = Codec::default();
        let mut b = [0u8; 64];
        let n = c.read(&mut b).unwrap();
        codec.push(&b[..n]);
        assert_eq!(
            codec.next_packet(Side::Controller).unwrap(),
            Some(Packet::ProtocolVersionReply(true))
        );
        // A rate of 1e-300 Hz (a period no Duration holds) and a NaN rate.
        for f in [1e-300, f64::NAN, f64::INFINITY] {
            let mut c = connect(s.sim.rtde);
            c.write_all(
                &Packet::SetupOutputs {
                    frequency_hz: f,
                    names: OUTPUTS.map(String::from).to_vec(),
                }
                .encode(),
            )
            .unwrap();
            c.write_all(&Packet::Start.encode()).unwrap();
            let (got, _) = read_all(&mut c, Duration::from_millis(100));
            let mut codec = Codec::default();
            codec.push(&got);
            assert!(
                matches!(
                    codec.next_packet(Side::Controller),
                    Ok(Some(Packet::OutputsReply { .. }))
                ),
                "rate {f}: {got:?}"
            );
        }
        // Many connections at once: those beyond the cap are closed, the rest served.
        let many: Vec<TcpStream> = (0..40).map(|_| connect(s.sim.rtde)).collect();
        std::thread::sleep(Duration::from_millis(100));
        assert!(s.sim.stats.refused.load(Ordering::SeqCst) >= 40 - rats_hardware::sim::MAX_SESSIONS_PER_DEVICE);
        drop(many);
        std::thread::sleep(Duration::from_millis(50));
        assert_eq!(s.sim.stats.panics.load(Ordering::SeqCst), 0, "a device thread panicked");
        still_serves_a_plan(s);
    }

    #[test]
    fn pi_and_script_servers_survive_garbage_cut_requests_and_slow_clients() {
        let s = setup(Faults::default());
        // Random bytes: an error reply, then the connection closes.
        let mut c = connect(s.sim.pi);
        c.write_all(b"\xff\xfe garbage {{").unwrap();
        let (got, closed) = read_all(&mut c, Duration::from_millis(300));
        let v: serde_json::Value = serde_json::from_slice(&got).unwrap();
        assert!(closed && v["status"] == "error", "{v}");
        // A byte every 200 ms: dropped at the deadline with an error reply, the laser
        // untouched.
        let mut c = connect(s.sim.pi);
        let t0 = Instant::now();
        let mut closed = false;
        let mut got = Vec::new();
        for b in br#"{"action":"set_pwm","duty_cycle":50,"frequency":100}"# {
            if c.write_all(&[*b]).is_err() {
                break;
            }
            let (g, cl) = read_all(&mut c, Duration::from_millis(200));
            got.extend(g);
            if cl {
                closed = true;
                break;
            }
        }
        assert!(closed, "the slow client was not dropped");
        assert!(
            t0.elapsed() < rats_hardware::sim::PI_REQUEST_DEADLINE + Duration::from_millis(400),
            "{:?}",
            t0.elapsed()
        );
        assert!(String::from_utf8_lossy(&got).contains("incomplete"), "{got:?}");
        // A request cut off mid-way by a client that hangs up.
        let mut c = connect(s.sim.pi);
        c.write_all(br#"{"action":"sta"#).unwrap();
        drop(c);
        // Script port: garbage, an over-long line, a NaN pose, a huge speed.
        let mut c = connect(s.sim.script);
        c.write_all(&pseudo_random(500, 9)).unwrap();
        c.write_all(&[b'x'; 10_000]).unwrap();
        c.write_all(
            b"\nmovel(p[NaN, 0, 0, 0, 0, 0], a=1, v=1)\nmovel(p[0.1, 0.1, 0.1, 0, 0, 0], a=1e308, v=1e308)\nstopl(1)\n",
        )
        .unwrap();
        drop(c);
        std::thread::sleep(Duration::from_millis(100));
        {
            let mut w = s.sim.state();
            assert!(!w.laser_emitting(), "a hostile client turned the laser on");
            assert!(w.emissions.is_empty());
            // The NaN pose is unreachable: the simulated controller stops, as a UR does.
            assert_eq!(w.safety_status, rats_hardware::rtde::SAFETY_PROTECTIVE_STOP);
            assert!(!w.arm_moving());
            w.unlock_protective_stop();
        }
        assert_eq!(s.sim.stats.panics.load(Ordering::SeqCst), 0, "a device thread panicked");
        still_serves_a_plan(s);
    }

    #[test]
    fn oct_device_survives_garbage_long_lines_and_a_sample_name_leading_out_of_its_folder() {
        use rats_hardware::devices::{LumedicaClient, OctScanner};
        let mut s = setup(Faults::default());
        let mut port = s.sim.new_oct_port(&s.rig).unwrap();
        port.write_all(&pseudo_random(700, 5)).unwrap();
        port.write_all(&[b'A'; 9000]).unwrap();
        port.write_all(b"\nSetSampleName ../../escaped\nSetSampleName /tmp/abs\nSetScanOffsets nan 1e999\n")
            .unwrap();
        port.flush().unwrap();
        std::thread::sleep(Duration::from_millis(100));
        // The same device, now asked properly, still captures and saves.
        let mut client = LumedicaClient::from_port(Box::new(port));
        client.set_sample_name("after_garbage").unwrap();
        let no = std::sync::atomic::AtomicBool::new(false);
        client.capture(Duration::from_secs(5), &no).unwrap();
        client.save(Duration::from_secs(5), &no).unwrap();
        let saved = s.sim.save_dir.join("after_garbage");
        assert!(saved.is_dir(), "{saved:?}");
        let escaped = s.sim.save_dir.parent().unwrap().parent().unwrap().join("escaped");
        assert!(!escaped.exists(), "a sample name led out of the save folder");
        assert_eq!(s.sim.stats.panics.load(Ordering::SeqCst), 0, "a device thread panicked");
    }

    /// After the hostile clients, a real session still runs.
    fn still_serves_a_plan(mut s: Setup) {
        let log = log_path(&s);
        let r = run(&mut s, &plan(2), &log, opts(), &BTreeSet::new()).unwrap();
        assert_eq!(r.fired, 2);
        assert_eq!(s.sim.state().interlock_violations, 0);
    }
}

// ------------------------------------------------------------- issue 12: rig safety

/// Every `stop` is applied but never answered: the executor cannot know the laser is
/// off. Before the fix `safe_stop` gave up silently and the session ended with the
/// ordinary error (the RTDE drop); now the error says the laser state is unknown and
/// the log records the failed stop.
/// Every `stop` goes unanswered from the moment the laser is on (the Pi applies them;
/// its replies are lost). The session says the laser state is unknown; `stopl` goes out
/// after the first fresh-connection stop, not after all three tries (before: after ~24 s
/// of retries on a real rig); after the session returned, the watchdog keeps retrying
/// until a stop is confirmed (before: dropping the executor ended its retries). Before,
/// this test silenced `begin()`'s stop, so the laser was never on.
#[test]
fn a_laser_stop_that_never_confirms_is_reported_not_swallowed() {
    let mut s = setup(Faults::default());
    // The watchdog at its slowest, so that the only stops before `stopl` are the
    // executor's own.
    s.rig.laser.watchdog_margin_s = 2.0;
    let log = s.dir.path().join("s.mcap");
    let world = s.sim.state.clone();
    let watcher = std::thread::spawn(move || loop {
        let mut w = world.lock().unwrap();
        if w.laser_emitting() {
            w.faults.laser_stop_silent = 1000;
            return;
        }
        drop(w);
        std::thread::sleep(Duration::from_micros(200));
    });
    let err = run(&mut s, &plan(3), &log, opts_exec(), &BTreeSet::new()).unwrap_err();
    watcher.join().unwrap();
    let msg = err.to_string();
    assert!(msg.contains("LASER STATE UNKNOWN") && msg.contains("3 times"), "{msg}");
    let c = read_log(&log).unwrap();
    assert!(c.finished, "the log is finished even so");
    assert!(
        c.events.iter().any(|e| e["kind"] == "laser_stop_failed"),
        "{:?}",
        c.events
    );
    let stops_then = {
        let w = s.sim.state();
        assert_eq!(w.emissions.len(), 1, "the laser was on");
        assert!(
            !w.laser_emitting(),
            "the stops were applied (only their replies were lost)"
        );
        // The held connection's stop, then the first fresh one; then `stopl`.
        let k = *w.trace.stopl_after_laser_requests.first().expect("stopl sent");
        let on = w.laser_requests.iter().position(|a| a == "set_pwm").unwrap();
        let before = w.laser_requests[on..k].iter().filter(|a| *a == "stop").count();
        let total = w.laser_requests.iter().filter(|a| *a == "stop").count();
        assert_eq!(
            before, 2,
            "stopl after {before} laser stops ({total} in all): {:?}",
            w.laser_requests
        );
        assert!(total >= 4, "{total} stop requests");
        total
    };
    // The Pi answers again: the executor is gone, its watchdog retries and confirms.
    s.sim.state().faults.laser_stop_silent = 0;
    let t0 = std::time::Instant::now();
    loop {
        let n = s.sim.state().laser_requests.iter().filter(|a| *a == "stop").count();
        if n > stops_then {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "no stop retried after the session returned"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The controller's TCP is 150 mm below the flange. With the same `robot.tcp_offset` in
/// rig.toml every shot lands on its aim; with none the session is refused before any
/// move (before the fix the offset was assumed zero: targets and poses were read as the
/// flange's).
#[test]
fn the_controllers_tool_offset_is_used_and_a_mismatch_refused_before_moving() {
    let tcp = [0.0, 0.0, 0.15, 0.0, 0.0, 0.0];
    let mut s = setup(Faults::default());
    s.sim.state().tcp_offset = tcp;
    s.rig.robot.tcp_offset = tcp;
    let log = s.dir.path().join("ok.mcap");
    let p = plan(3);
    run(&mut s, &p, &log, opts_exec(), &BTreeSet::new()).unwrap();
    {
        let w = s.sim.state();
        assert_eq!(w.emissions.len(), 3);
        for (e, shot) in w.emissions.iter().zip(&p.shots) {
            let d = ((e.hit_mm[0] - shot.x_mm).powi(2) + (e.hit_mm[1] - shot.y_mm).powi(2)).sqrt();
            assert!(d < 0.1, "hit {:?} for aim ({}, {})", e.hit_mm, shot.x_mm, shot.y_mm);
        }
    }
    s.rig.robot.tcp_offset = [0.0; 6];
    let moves = s.sim.state().moves;
    let log = s.dir.path().join("bad.mcap");
    let err = run(&mut s, &p, &log, opts_exec(), &BTreeSet::new()).unwrap_err();
    assert!(err.to_string().contains("tcp_offset"), "{err}");
    assert_eq!(s.sim.state().moves, moves, "no move was sent");
    assert_safe_end(&s, &log, "tcp_offset", &err);
}

/// The arm settles 0.08° off (inside the 0.1° angular tolerance, the flange exactly on
/// target): at the 150 mm working distance the focal point is 0.2 mm off, four times the
/// 0.05 mm settle tolerance. Before the fix the flange was checked and the shot fired.
#[test]
fn aim_is_checked_at_the_focal_point_not_the_flange() {
    let mut s = setup(Faults::default());
    s.sim.state().settle_rotation_deg = 0.08;
    let log = s.dir.path().join("s.mcap");
    let err = run(&mut s, &plan(2), &log, opts_exec(), &BTreeSet::new()).unwrap_err();
    assert!(err.to_string().contains("focal point"), "{err}");
    assert_eq!(s.sim.state().emissions.len(), 0, "nothing fired off target");
    assert_safe_end(&s, &log, "focal point", &err);
}

/// A controller whose RTDE never shows the program running (a short move that starts and
/// ends between two samples read under load) still moved the arm: that is a started
/// script, and the session ends on the aim check, not on a false "rejected the script".
/// Before the fix this was `aim_is_checked_at_the_focal_point_not_the_flange`'s flake on a
/// loaded 2-core CI machine.
#[test]
fn a_move_seen_only_by_the_arm_leaving_counts_as_a_started_script() {
    let mut s = setup(Faults {
        runtime_never_playing: true,
        ..Faults::default()
    });
    s.sim.state().settle_rotation_deg = 0.08;
    let log = s.dir.path().join("s.mcap");
    let err = run(&mut s, &plan(2), &log, opts_exec(), &BTreeSet::new()).unwrap_err();
    assert!(err.to_string().contains("focal point"), "{err}");
    assert_eq!(s.sim.state().emissions.len(), 0, "nothing fired off target");
    assert_safe_end(&s, &log, "focal point", &err);
}

/// A controller in local control ignores scripts from the network. Before the
/// dashboard client this showed up as a move timeout; now the session is refused at
/// start, naming the cause, before any move.
#[test]
fn a_controller_in_local_control_is_refused_at_session_start() {
    let mut s = setup(Faults::default());
    s.sim.state().remote_control = false;
    let log = s.dir.path().join("s.mcap");
    let t0 = std::time::Instant::now();
    let err = run(&mut s, &plan(2), &log, opts_exec(), &BTreeSet::new()).unwrap_err();
    assert!(err.to_string().contains("remote control"), "{err}");
    assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
    assert_eq!(s.sim.state().moves, 0);
    assert_safe_end(&s, &log, "remote control", &err);
}

/// Resuming into the log being resumed would truncate the record of what was fired;
/// resuming on another rig (here another TCP) would aim every remaining shot wrong.
/// Both are refused and the source log is left as it was.
#[test]
fn resume_refuses_the_same_file_and_another_rig() {
    let mut s = setup(Faults {
        rtde_disconnect_at_move: Some(3),
        ..Faults::default()
    });
    let log = s.dir.path().join("s.mcap");
    let p = plan(4);
    run(&mut s, &p, &log, opts_exec(), &BTreeSet::new()).unwrap_err();
    s.sim.state().faults = Faults::default();
    let before = std::fs::read(&log).unwrap();
    let (p2, fired) = resume_info(&log).unwrap();
    assert!(!fired.is_empty());
    let dev = connect_sim(&mut s.sim, &s.rig).unwrap();
    let resume = PlanJob {
        source: "r",
        resumed_from: Some(&log),
        ..job(&p2, &fired, None)
    };
    let err = execute_plan(resume, dev, session(&s.rig, &log, opts())).unwrap_err();
    assert!(err.to_string().contains("is the log being resumed"), "{err}");
    assert_eq!(std::fs::read(&log).unwrap(), before, "the source log is untouched");
    let mut other = s.rig.clone();
    other.robot.tcp_offset = [0.0, 0.0, 0.01, 0.0, 0.0, 0.0];
    let dev = connect_sim(&mut s.sim, &other).unwrap();
    let log2 = s.dir.path().join("r.mcap");
    let err = execute_plan(resume, dev, session(&other, &log2, opts())).unwrap_err();
    assert!(err.to_string().contains("robot.tcp_offset"), "{err}");
    // The same rig resumes.
    let dev = connect_sim(&mut s.sim, &s.rig).unwrap();
    let r = execute_plan(resume, dev, session(&s.rig, &log2, opts())).unwrap();
    assert_eq!(r.fired + r.skipped, 4);
}

/// A shot the closed loop makes (not from a plan file) is checked as a plan's are: NaN
/// duty, a duty over rig.toml's ceiling, a combined tilt over 10°.
#[test]
fn closed_loop_shots_are_checked_like_plan_shots() {
    use rats_hardware::executor::check_shot;
    let mut rig = RigConfig::default();
    rig.laser.duty_max_pct = 60.0;
    let ok = Shot {
        x_mm: 0.0,
        y_mm: 0.0,
        z_mm: 0.0,
        tilt_x_rad: 0.1,
        tilt_y_rad: 0.1,
        duty_pct: 50.0,
    };
    check_shot(&ok, &rig, "s").unwrap();
    for (shot, want) in [
        (
            Shot {
                duty_pct: f64::NAN,
                ..ok
            },
            "duty_pct",
        ),
        (Shot { duty_pct: 61.0, ..ok }, "duty_max_pct"),
        (
            Shot {
                tilt_x_rad: 0.15,
                tilt_y_rad: 0.15,
                ..ok
            },
            "total tilt",
        ),
    ] {
        let e = check_shot(&shot, &rig, "closed loop shot 7").unwrap_err().to_string();
        assert!(e.contains(want) && e.contains("shot 7"), "{e}");
    }
}

// ------------------------------------------------------------- the rats-laserd binary

mod laserd_binary {
    use std::io::{BufRead, BufReader, Read, Write};
    use std::net::TcpStream;
    use std::process::{Child, Command, Stdio};
    use std::sync::mpsc::Receiver;
    use std::time::{Duration, Instant};

    fn spawn(extra: &[&str]) -> (Child, Receiver<serde_json::Value>, u16) {
        let mut c = Command::new(env!("CARGO_BIN_EXE_rats-laserd"))
            .args(["--output", "sim", "--listen", "127.0.0.1:0"])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let out = c.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for l in BufReader::new(out).lines().map_while(Result::ok) {
                let _ = tx.send(serde_json::from_str::<serde_json::Value>(&l).unwrap());
            }
        });
        let first = rx.recv_timeout(Duration::from_secs(10)).unwrap();
        assert_eq!(first["event"], "start", "{first}");
        let d = first["detail"].as_str().unwrap();
        assert!(d.contains("output off"), "{d}");
        let port = d
            .split("serving 127.0.0.1:")
            .nth(1)
            .unwrap()
            .split(' ')
            .next()
            .unwrap()
            .parse()
            .unwrap();
        (c, rx, port)
    }

    fn ask(s: &mut TcpStream, req: &str) -> serde_json::Value {
        s.write_all(req.as_bytes()).unwrap();
        let mut b = vec![0u8; 1024];
        let n = s.read(&mut b).unwrap();
        serde_json::from_slice(&b[..n]).unwrap()
    }

    fn switch_on(port: u16) -> TcpStream {
        let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        assert_eq!(ask(&mut s, r#"{"action":"start","duty_cycle":0}"#)["status"], "ok");
        assert_eq!(
            ask(
                &mut s,
                r#"{"action":"set_pwm","duty_cycle":40,"frequency":100,"max_on_s":1.5}"#
            )["status"],
            "ok"
        );
        s
    }

    fn next_event(rx: &Receiver<serde_json::Value>, kind: &str) -> serde_json::Value {
        let t0 = Instant::now();
        loop {
            let e = rx
                .recv_timeout(Duration::from_secs(5).saturating_sub(t0.elapsed()))
                .unwrap_or_else(|_| panic!("no {kind} event"));
            if e["event"] == kind {
                return e;
            }
        }
    }

    /// Every signal that ends a process and can be caught, while emitting: the daemon
    /// switches the output off, says so, and exits 0. Before, USR1, USR2 and ALRM (and
    /// the rest beyond INT, TERM, HUP, QUIT) ended it with the output as it was.
    #[test]
    fn every_catchable_signal_switches_the_output_off_and_exits() {
        for sig in [
            "INT", "TERM", "HUP", "QUIT", "USR1", "USR2", "ALRM", "VTALRM", "PROF", "PWR", "IO",
        ] {
            let (mut c, rx, port) = spawn(&[]);
            let _s = switch_on(port);
            assert_eq!(next_event(&rx, "on")["event"], "on");
            assert!(Command::new("kill")
                .args([&format!("-{sig}"), &c.id().to_string()])
                .status()
                .unwrap()
                .success());
            let e = next_event(&rx, "shutdown");
            let d = e["detail"].as_str().unwrap();
            assert!(
                d.contains("daemon shut down: signal") && d.contains("had been on"),
                "SIG{sig}: {d}"
            );
            assert_eq!(c.wait().unwrap().code(), Some(0), "SIG{sig}");
        }
    }

    /// A fatal signal (ABRT, SEGV: what a panic, or systemd's watchdog, ends in) while
    /// emitting: the handler writes "0" to the output's emergency file (the PWM's sysfs
    /// `enable` on the Pi; a plain file here) and the process dies of the signal.
    #[test]
    fn a_fatal_signal_disables_the_output_through_its_emergency_file() {
        for sig in ["ABRT", "SEGV"] {
            let dir = tempfile::tempdir().unwrap();
            let enable = dir.path().join("enable");
            std::fs::write(&enable, "1").unwrap();
            let (mut c, rx, port) = spawn(&["--emergency-off-file", enable.to_str().unwrap()]);
            let _s = switch_on(port);
            next_event(&rx, "on");
            assert!(Command::new("kill")
                .args([&format!("-{sig}"), &c.id().to_string()])
                .status()
                .unwrap()
                .success());
            next_event(&rx, "fatal");
            let st = c.wait().unwrap();
            use std::os::unix::process::ExitStatusExt;
            assert!(st.signal().is_some(), "SIG{sig}: died of the signal, not {st:?}");
            assert_eq!(std::fs::read_to_string(&enable).unwrap().trim(), "0", "SIG{sig}");
        }
    }

    /// Under systemd (`NOTIFY_SOCKET`) the daemon says READY once it serves and feeds the
    /// watchdog from its supervisor, about every 100 ms.
    #[test]
    fn the_daemon_tells_systemd_it_is_ready_and_feeds_the_watchdog() {
        let dir = tempfile::tempdir().unwrap();
        let sock_path = dir.path().join("notify");
        let sock = std::os::unix::net::UnixDatagram::bind(&sock_path).unwrap();
        sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut c = Command::new(env!("CARGO_BIN_EXE_rats-laserd"))
            .args(["--output", "sim", "--listen", "127.0.0.1:0"])
            .env("NOTIFY_SOCKET", &sock_path)
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        let mut got = Vec::new();
        let t0 = Instant::now();
        let mut b = [0u8; 256];
        while got.iter().filter(|m: &&String| m.as_str() == "WATCHDOG=1").count() < 5 {
            let n = sock.recv(&mut b).expect("a notification");
            got.push(String::from_utf8_lossy(&b[..n]).to_string());
            assert!(t0.elapsed() < Duration::from_secs(5), "{got:?}");
        }
        assert!(got.contains(&"READY=1".to_string()), "{got:?}");
        c.kill().unwrap();
        c.wait().unwrap();
    }

    /// The owner goes silent (the connection stays open: a hung PC): the deadman ends
    /// the emission after its interval, measured by the daemon itself.
    #[test]
    fn the_binarys_deadman_ends_a_silent_owners_emission() {
        let (mut c, rx, port) = spawn(&["--deadman-s", "0.1"]);
        let _s = switch_on(port);
        next_event(&rx, "on");
        let e = next_event(&rx, "off");
        let d = e["detail"].as_str().unwrap();
        assert!(d.contains("deadman"), "{d}");
        let on_s: f64 = d
            .split("on for ")
            .nth(1)
            .unwrap()
            .trim_end_matches(" s")
            .parse()
            .unwrap();
        assert!((0.1..0.2).contains(&on_s), "{d}");
        c.kill().unwrap();
        c.wait().unwrap();
    }

    /// `--output gpio` where there is no Pi PWM (or no `gpio` feature) is an error that
    /// names the output, not a daemon that serves a laser it cannot switch.
    #[test]
    fn a_gpio_output_that_cannot_be_opened_is_an_error() {
        let o = Command::new(env!("CARGO_BIN_EXE_rats-laserd"))
            .args(["--output", "gpio", "--listen", "127.0.0.1:0"])
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2));
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains("PWM channel 0"), "{e}");
    }
}

// ------------------------------------------------------------- the OCT client (item 10)

/// A `CaptureComplete` left over from an earlier capture (it came late, after that wait
/// timed out) must not answer the next capture: the input is cleared before each
/// command. Before, the stale line satisfied the wait at once.
#[test]
fn a_late_capture_complete_never_answers_the_next_capture() {
    use rats_hardware::devices::{LumedicaClient, OctScanner};
    use std::io::Write;
    let (mut device, client_end) = serialport::TTYPort::pair().unwrap();
    let mut client = LumedicaClient::from_port(Box::new(client_end));
    device.write_all(b"CaptureComplete\n").unwrap();
    device.flush().unwrap();
    std::thread::sleep(Duration::from_millis(50));
    let no = std::sync::atomic::AtomicBool::new(false);
    let err = client.capture(Duration::from_millis(300), &no).unwrap_err();
    assert!(err.to_string().contains("CaptureComplete"), "{err}");
    assert!(matches!(err, rats_hardware::HwError::Timeout { .. }), "{err}");
}

/// Cancel (Ctrl-C, SIGTERM) while the OCT captures ends the wait at once, not at the
/// capture timeout. Before, cancel was not polled during a scan.
#[test]
fn cancel_is_polled_while_the_oct_captures() {
    use rats_hardware::devices::{LumedicaClient, OctScanner};
    let (_device, client_end) = serialport::TTYPort::pair().unwrap();
    let mut client = LumedicaClient::from_port(Box::new(client_end));
    let cancel = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let c2 = cancel.clone();
    std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(100));
        c2.store(true, Ordering::SeqCst);
    });
    let t0 = std::time::Instant::now();
    let err = client.capture(Duration::from_secs(20), &cancel).unwrap_err();
    assert!(matches!(err, rats_hardware::HwError::Interrupted(_)), "{err}");
    assert!(t0.elapsed() < Duration::from_secs(2), "{:?}", t0.elapsed());
}

// ------------------------------------------------------------- degraded mode (plain Pi)

/// A Pi that knows only SPEC §10's four actions and answers one request per connection,
/// as the reference code's Pi side does. Returns its address and every request it got,
/// with the number of requests seen on that request's connection.
fn plain_pi() -> (
    std::net::SocketAddr,
    std::sync::Arc<std::sync::Mutex<Vec<(String, usize)>>>,
) {
    use std::io::{Read, Write};
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let s2 = seen.clone();
    std::thread::spawn(move || {
        let (mut armed, mut duty) = (false, 0.0f64);
        for c in l.incoming() {
            let Ok(mut c) = c else { continue };
            c.set_read_timeout(Some(Duration::from_millis(500))).ok();
            let mut buf = Vec::new();
            let mut chunk = [0u8; 1024];
            let mut n_req = 0;
            while let Ok(n) = c.read(&mut chunk) {
                if n == 0 {
                    break;
                }
                buf.extend_from_slice(&chunk[..n]);
                let Ok(v) = serde_json::from_slice::<serde_json::Value>(&buf) else {
                    continue;
                };
                n_req += 1;
                let action = v["action"].as_str().unwrap_or("?").to_string();
                match action.as_str() {
                    "start" => (armed, duty) = (true, 0.0),
                    "set_pwm" => duty = v["duty_cycle"].as_f64().unwrap_or(0.0),
                    "stop" => (armed, duty) = (false, 0.0),
                    _ => {}
                }
                s2.lock()
                    .unwrap()
                    .push((String::from_utf8_lossy(&buf).into_owned(), n_req));
                let reply = serde_json::json!({"status": "ok", "running": armed, "duty_cycle": duty});
                let _ = c.write_all(reply.to_string().as_bytes());
                break; // one request per connection
            }
        }
    });
    (addr, seen)
}

/// Degraded mode: against a plain Pi the session still runs, one connection per request,
/// no keepalive and no `max_on_s` sent (the Pi would not know them), and the log says
/// that only this process's watchdog guarded the exposures.
#[test]
fn a_pi_that_knows_only_the_four_spec_actions_is_driven_in_degraded_mode() {
    let mut s = setup(Faults::default());
    let (addr, seen) = plain_pi();
    s.rig.laser.port = addr.port();
    let log = log_path(&s);
    let r = run(&mut s, &plan(2), &log, opts_exec(), &BTreeSet::new()).unwrap();
    assert_eq!(r.fired, 2);
    let c = read_log(&log).unwrap();
    assert!(
        c.events
            .iter()
            .any(|e| e["kind"] == "laser_mode" && e["mode"] == "degraded"),
        "{:?}",
        c.events
    );
    let seen = seen.lock().unwrap();
    assert!(seen.iter().all(|(_, n)| *n == 1), "one request per connection");
    assert!(
        !seen
            .iter()
            .any(|(r, _)| r.contains("keepalive") || r.contains("max_on_s")),
        "{seen:?}"
    );
    assert_eq!(seen.iter().filter(|(r, _)| r.contains("set_pwm")).count(), 2);
}

/// The dashboard says the controller is ready, but it runs none of our scripts: the
/// first `movel` not started within 0.5 s (`runtime_state` never PLAYING, the arm not
/// there) is an error at once, not a move timeout (robot.move_timeout_s = 20 s).
#[test]
fn a_script_the_controller_does_not_run_is_an_error_at_once_not_a_move_timeout() {
    let mut s = setup(Faults {
        scripts_ignored: true,
        ..Faults::default()
    });
    s.rig.robot.move_timeout_s = 20.0;
    let o = Options {
        time_scale: 1.0,
        ..Options::default()
    };
    let log = log_path(&s);
    let t0 = std::time::Instant::now();
    let err = run(&mut s, &plan(2), &log, o, &BTreeSet::new()).unwrap_err();
    assert!(err.to_string().contains("did not start"), "{err}");
    assert!(t0.elapsed() < Duration::from_secs(3), "{:?}", t0.elapsed());
    assert_eq!(s.sim.state().emissions.len(), 0);
    assert_safe_end(&s, &log, "did not start", &err);
}

/// Each shot's `fire` record is synced to disk (`fdatasync`) before the laser opens, and
/// its `done` record after: two syncs a shot at least. Before, the log was only flushed
/// to the page cache, which a power cut loses.
#[test]
fn every_fire_and_done_record_is_synced_to_disk() {
    let mut s = setup(Faults::default());
    let log = log_path(&s);
    let r = run(&mut s, &plan(3), &log, opts_exec(), &BTreeSet::new()).unwrap();
    let c = read_log(&log).unwrap();
    let syncs = c.metrics.as_ref().unwrap()["log_syncs"].as_u64().unwrap();
    assert!(syncs >= 2 * r.fired as u64, "{syncs} syncs for {} shots", r.fired);
}

/// The flange turns 0.3° about itself once the laser is on (its origin does not move):
/// the focal point moves ~0.8 mm. The "arm still" check during the exposure compares
/// the focal point and the beam, so the exposure is cut short; before, it compared the
/// flange's position only and saw nothing.
/// The session ended at the first sample that showed the fault's rotation: its error is
/// the motion check's, naming that sample's controller time.
fn assert_stopped_at_the_rotated_sample(s: &Setup, log: &Path, err: &rats_hardware::HwError) {
    assert_safe_end(s, log, "moved while the laser was armed", err);
    let t = s
        .sim
        .state()
        .trace
        .first_rotated_sample_ts
        .expect("a sample showed the rotation");
    assert!(
        err.to_string().contains(&format!("controller time {t:.4} s")),
        "{err}: the first rotated sample was t = {t:.4} s"
    );
}

/// A rotation of the flange when the laser comes on: the focal point moves, the
/// flange does not. Asserted on events: the executor's error names the controller time
/// of the first sample that showed the rotation (it checks every sample, not the latest
/// when it happens to look), and only the shot that was on was fired. Before, the test
/// asserted a wall-clock fraction of a 15 ms exposure and failed under load.
#[test]
fn a_rotation_during_the_exposure_is_motion_at_the_focal_point() {
    let mut s = setup(Faults {
        rotate_when_on_deg: 0.3,
        ..Faults::default()
    });
    let log = log_path(&s);
    let err = run(&mut s, &plan(2), &log, opts_exec(), &BTreeSet::new()).unwrap_err();
    assert_stopped_at_the_rotated_sample(&s, &log, &err);
    assert_eq!(s.sim.state().emissions.len(), 1, "only the shot that was on");
}

/// One RTDE sample during the exposure shows the flange rotated (the arm itself does not
/// move): the executor, which checks every sample the controller sends, stops at that
/// sample. A watch that reads only the latest state every poll misses most such samples.
#[test]
fn one_bad_sample_during_the_exposure_is_caught() {
    let mut s = setup(Faults {
        glitch_when_on_deg: 0.3,
        ..Faults::default()
    });
    let log = log_path(&s);
    let err = run(&mut s, &plan(2), &log, opts_exec(), &BTreeSet::new()).unwrap_err();
    assert_stopped_at_the_rotated_sample(&s, &log, &err);
}

/// The session log records the rig's settings but never the laser's key: `laser.key`
/// reads as set, not logged, in every record read back.
#[test]
fn the_session_log_never_holds_the_laser_key() {
    let mut s = setup(Faults::default());
    let key = s.rig.laser.key.clone().expect("the simulated rig has a key").0;
    let log = log_path(&s);
    run(&mut s, &plan(1), &log, opts(), &BTreeSet::new()).unwrap();
    let c = read_log(&log).unwrap();
    let start = c.sessions.iter().find(|v| v["kind"] == "start").unwrap();
    assert_eq!(
        start["rig"]["laser"]["key"], "(set: 64 hex digits, not logged)",
        "{start}"
    );
    let all = format!("{:?} {:?} {:?}", c.sessions, c.events, c.plan);
    assert!(!all.contains(&key), "the key is in the log");
}

/// Keepalives never hold the watch: the daemon never answers the first keepalive (its
/// reply is owed for the 0.5 s reply timeout), and 150 ms into a 0.75 s exposure one
/// RTDE sample shows the flange rotated. The executor stops at that sample; with a
/// keepalive that waits for its reply (as before) it would have been blocked from the
/// first keepalive (~62 ms) to the timeout (~560 ms) and seen nothing.
#[test]
fn an_unanswered_keepalive_does_not_hold_the_watch() {
    let mut s = long_exposure_setup(
        Faults {
            laser_silent: Some(("keepalive".into(), 1)),
            glitch_when_on_deg: 0.3,
            glitch_after_on: Duration::from_millis(150),
            ..Faults::default()
        },
        Default::default(),
    );
    let log = log_path(&s);
    let o = Options {
        time_scale: LONG_SCALE,
        ..Options::default()
    };
    let err = run(&mut s, &plan(1), &log, o, &BTreeSet::new()).unwrap_err();
    assert_stopped_at_the_rotated_sample(&s, &log, &err);
}
