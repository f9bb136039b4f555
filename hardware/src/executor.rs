//! The executor: shot by shot, move → wait until settled within tolerance → fire →
//! confirm → log, with the interlocks.
//!
//! Interlocks and error paths:
//! - The laser is off by default: a session starts with `stop` + `status` and refuses to
//!   go on unless the Pi says it is not emitting.
//! - Never on while the arm moves: the laser opens only after the arm has been settled
//!   within tolerance for [`SETTLE_SAMPLES`] consecutive RTDE samples, and during the
//!   exposure every sample is checked — any motion or a non-normal safety status stops the
//!   laser at once.
//! - Laser stop goes out first on every error, on Ctrl-C (the shared cancel flag, polled
//!   every [`POLL`]) and on every timeout, on a fresh connection (a hung one cannot block it),
//!   then the arm is stopped; both are logged.
//! - A watchdog thread stops the laser if the executor has not checked in for
//!   `laser.watchdog_margin_s` while the laser is on.
//! - Every shot is checked (IK, tilt, workspace box, non-finite) before the first move.
//! - `dry_run` reads the robot state and logs what it would do; it sends no motion and
//!   no laser request at all.
//! - A shot is logged as `fire` (and the log flushed) before the laser opens, so a resume
//!   never repeats a shot that may have delivered energy.

use crate::chain::{ur_pose_to_affine_mm, Chain, Target};
use crate::devices::{Arm, Laser, OctScanner};
use crate::error::{HwError, Result};
use crate::foxglove;
use crate::kinematics;
use crate::laser_proto::Request;
use crate::log::{now_ns, SessionLog};
use crate::rtde::{RobotState, ROBOT_MODE_RUNNING, SAFETY_NORMAL};
use glam::{DAffine3, DVec3};
use rats_engine::heightfield::Grid;
use rats_engine::lti::{Laser as LaserModel, LtiParams};
use rats_engine::rig::RigConfig;
use rats_engine::shot::Shot;
use rats_engine::world::Scan;
use serde_json::{json, Value};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How often waits poll the robot, the cancel flag and the watchdog.
pub const POLL: Duration = Duration::from_millis(2);
/// Consecutive in-tolerance, unchanged samples that count as settled.
pub const SETTLE_SAMPLES: usize = 3;

/// A function that stops the laser on its own connection (error paths, watchdog).
pub type LaserStop = Arc<dyn Fn() -> Result<()> + Send + Sync>;

/// The connected devices.
pub struct Devices {
    /// The arm.
    pub arm: Box<dyn Arm>,
    /// The laser's controller.
    pub laser: Box<dyn Laser>,
    /// The OCT scanner (needed for scans).
    pub oct: Option<Box<dyn OctScanner>>,
    /// Stops the laser independently of `laser`.
    pub laser_stop: LaserStop,
}

/// Executor options.
#[derive(Clone)]
pub struct Options {
    /// Multiplier of every wait (exposure, arm delay, pauses); 1 on real hardware.
    pub time_scale: f64,
    /// Move nothing, fire nothing.
    pub dry_run: bool,
    /// Set by the Ctrl-C handler (or a test) to stop the session.
    pub cancel: Arc<AtomicBool>,
    /// Test hook: the executor stalls this long during the exposure without checking in
    /// (the watchdog must stop the laser).
    pub stall_during_exposure: Option<Duration>,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            time_scale: 1.0,
            dry_run: false,
            cancel: Arc::new(AtomicBool::new(false)),
            stall_during_exposure: None,
        }
    }
}

/// The executor over connected devices.
pub struct Executor<'a> {
    dev: Devices,
    /// The calibration chain of `rig.toml`.
    pub chain: Chain,
    rig: RigConfig,
    log: &'a mut SessionLog,
    opts: Options,
    laser_on: Arc<AtomicBool>,
    heartbeat: Arc<Mutex<Instant>>,
    tripped: Arc<AtomicBool>,
    wd_quit: Arc<AtomicBool>,
    q_prev: [f64; 6],
    shots_since_clean: usize,
    /// Shots fired in this session.
    pub fired: usize,
    scans: usize,
    /// The crater model of the shot markers in the log (`/shot_markers`).
    crater_model: LaserModel,
}

fn state_json(s: &RobotState) -> Value {
    serde_json::to_value(s).unwrap_or(Value::Null)
}

impl<'a> Executor<'a> {
    /// Wraps connected devices and starts the watchdog.
    pub fn new(dev: Devices, rig: &RigConfig, log: &'a mut SessionLog, opts: Options) -> Self {
        let laser_on = Arc::new(AtomicBool::new(false));
        let heartbeat = Arc::new(Mutex::new(Instant::now()));
        let tripped = Arc::new(AtomicBool::new(false));
        let wd_quit = Arc::new(AtomicBool::new(false));
        {
            let (on, hb, tr, quit) = (laser_on.clone(), heartbeat.clone(), tripped.clone(), wd_quit.clone());
            let stop = dev.laser_stop.clone();
            let limit = Duration::from_secs_f64(rig.laser.watchdog_margin_s);
            std::thread::spawn(move || {
                while !quit.load(Ordering::Relaxed) {
                    let stale = hb.lock().map(|t| t.elapsed() > limit).unwrap_or(true);
                    if on.load(Ordering::SeqCst) && stale {
                        tr.store(true, Ordering::SeqCst);
                        if stop().is_ok() {
                            on.store(false, Ordering::SeqCst);
                        }
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
            });
        }
        let chain = Chain::new(rig);
        Executor {
            q_prev: chain.scan_q,
            chain,
            rig: rig.clone(),
            dev,
            log,
            opts,
            laser_on,
            heartbeat,
            tripped,
            wd_quit,
            shots_since_clean: 0,
            fired: 0,
            scans: 0,
            crater_model: LaserModel {
                lti: LtiParams::default(),
                exposure_s: rig.laser.exposure_s,
            },
        }
    }

    /// The crater model the log's shot markers are drawn with (by default Table I's with
    /// the rig's exposure); the closed loop sets its scenario's.
    pub fn set_crater_model(&mut self, laser: LaserModel) {
        self.crater_model = laser;
    }

    /// Logs the flange pose of a robot state for Foxglove: `base → flange` on `/tf` and
    /// the pose on `/flange_pose`.
    fn log_flange(&mut self, s: &RobotState) -> Result<()> {
        let t = now_ns();
        let base_from_ee = ur_pose_to_affine_mm(&s.tcp_pose);
        self.log
            .write_at("/tf", t, &foxglove::frame_transform(t, "base", "flange", &base_from_ee))?;
        self.log
            .write_at("/flange_pose", t, &foxglove::pose_in_frame(t, "base", &base_from_ee))
    }

    fn kick(&self) {
        if let Ok(mut t) = self.heartbeat.lock() {
            *t = Instant::now();
        }
    }

    fn scaled(&self, s: f64) -> Duration {
        Duration::from_secs_f64((s * self.opts.time_scale).max(0.0))
    }

    /// A timeout, scaled but never below 2 s: a time-scaled simulated device still needs
    /// real time to compute (rendering a C-scan) and the OS time to schedule it.
    fn timeout(&self, s: f64) -> Duration {
        Duration::from_secs_f64((s * self.opts.time_scale).max(2.0f64.min(s)))
    }

    fn check_cancel(&self) -> Result<()> {
        if self.opts.cancel.load(Ordering::SeqCst) {
            return Err(HwError::Interrupted("Ctrl-C (operator stop)".into()));
        }
        Ok(())
    }

    /// Sleeps `d`, checking in with the watchdog and polling the cancel flag.
    fn wait(&self, d: Duration) -> Result<()> {
        let t0 = Instant::now();
        while t0.elapsed() < d {
            self.kick();
            self.check_cancel()?;
            std::thread::sleep(POLL.min(d.saturating_sub(t0.elapsed())));
        }
        self.kick();
        Ok(())
    }

    fn state(&mut self) -> Result<RobotState> {
        let s = self.dev.arm.state()?;
        if s.robot_mode != ROBOT_MODE_RUNNING {
            return Err(HwError::Device {
                device: "robot (RTDE)",
                message: format!("robot_mode = {} (not running)", s.robot_mode),
            });
        }
        if s.safety_status != SAFETY_NORMAL {
            return Err(HwError::Device {
                device: "robot (RTDE)",
                message: format!(
                    "safety_status = {}{}",
                    s.safety_status,
                    if s.safety_status == crate::rtde::SAFETY_PROTECTIVE_STOP {
                        " (protective stop)"
                    } else {
                        ""
                    }
                ),
            });
        }
        Ok(s)
    }

    fn laser_request(&mut self, r: Request) -> Result<crate::laser_proto::Reply> {
        self.log.write("/command", &json!({"device": "laser", "request": r}))?;
        let reply = self.dev.laser.request(&r);
        match &reply {
            Ok(rep) => self.log.write(
                "/reply",
                &json!({"device": "laser", "action": r.action(), "reply": rep}),
            )?,
            Err(e) => self.log.write(
                "/reply",
                &json!({"device": "laser", "action": r.action(), "error": e.to_string()}),
            )?,
        }
        reply
    }

    /// Session start: the robot must be running with normal safety, and (unless dry run)
    /// the laser must confirm it is off.
    pub fn begin(&mut self) -> Result<()> {
        let s = self.state()?;
        self.q_prev = s.q;
        self.log
            .write("/pose", &json!({"label": "session start", "state": state_json(&s)}))?;
        // The calibration's fixed frames, then where the flange is.
        let t = now_ns();
        let fixed = [
            ("base", "tissue", self.chain.base_from_tissue),
            ("flange", "oct", self.rig.calibration.ee_from_oct.to_affine()),
            ("flange", "laser", self.chain.ee_from_laser),
        ];
        for (parent, child, a) in fixed {
            self.log
                .write_at("/tf", t, &foxglove::frame_transform(t, parent, child, &a))?;
        }
        self.log_flange(&s)?;
        if !self.opts.dry_run {
            self.laser_request(Request::Stop)?;
            let st = self.laser_request(Request::Status)?;
            if st.emitting() {
                return Err(HwError::Device {
                    device: "laser (Pi)",
                    message: format!("still emitting after `stop` at session start: {st:?}"),
                });
            }
        }
        Ok(())
    }

    /// The flange pose for a shot: the beam axis through the aim point, the focal point on
    /// it at the focal plane (`laser.focal_plane_z_mm`).
    pub fn shot_pose(&self, s: &Shot) -> DAffine3 {
        let v = DVec3::from_array(s.beam_direction());
        let t = (self.rig.laser.focal_plane_z_mm - s.z_mm) / v.z;
        let f = DVec3::new(s.x_mm, s.y_mm, s.z_mm) + v * t;
        self.chain.ee_for_shot(f.to_array(), s.tilt_x_rad, s.tilt_y_rad)
    }

    /// Checks every shot before anything moves; returns the targets in order.
    pub fn prepare(&mut self, shots: &[(usize, Shot)], source: &str) -> Result<Vec<Target>> {
        let mut q = self.q_prev;
        let mut out = Vec::with_capacity(shots.len());
        for (i, s) in shots {
            let t = self
                .chain
                .check(&self.shot_pose(s), &q, &format!("{source}: shot {i}"))?;
            q = t.q;
            out.push(t);
        }
        Ok(out)
    }

    /// Moves to `target` and waits until settled.
    fn move_and_settle(&mut self, target: &Target, label: &str) -> Result<RobotState> {
        let r = self.rig.robot.clone();
        let (speed, accel) = (r.speed_m_s, r.accel_m_s2);
        let line = self.dev.arm.move_linear(target.ur_pose, speed, accel)?;
        self.log
            .write("/command", &json!({"device": "robot", "script": line, "label": label}))?;
        let deadline = self.timeout(self.rig.robot.move_timeout_s);
        let t0 = Instant::now();
        let mut good = 0usize;
        let mut last: Option<RobotState> = None;
        loop {
            self.kick();
            self.check_cancel()?;
            let s = self.state()?;
            if last.is_none_or(|l| l.timestamp_s != s.timestamp_s) {
                let (dp_mm, da) = kinematics::pose_distance(&ur_pose_to_affine_mm(&s.tcp_pose), &target.base_from_ee);
                let still = last.is_some_and(|l| {
                    kinematics::pose_distance(&ur_pose_to_affine_mm(&l.tcp_pose), &ur_pose_to_affine_mm(&s.tcp_pose)).0
                        < 1e-3
                });
                if dp_mm <= r.settle_tolerance_mm && da.to_degrees() <= r.settle_tolerance_deg && still {
                    good += 1;
                } else {
                    good = 0;
                }
                last = Some(s);
                if good >= SETTLE_SAMPLES {
                    self.q_prev = s.q;
                    self.log.write(
                        "/pose",
                        &json!({"label": format!("{label} settled"), "state": state_json(&s), "error_mm": dp_mm}),
                    )?;
                    self.log_flange(&s)?;
                    return Ok(s);
                }
            }
            if t0.elapsed() > deadline {
                return Err(HwError::Timeout {
                    device: "robot (RTDE)",
                    what: format!(
                        "{label}: the arm to settle within {} mm / {}°",
                        r.settle_tolerance_mm, r.settle_tolerance_deg
                    ),
                    after_s: t0.elapsed().as_secs_f64(),
                });
            }
            std::thread::sleep(POLL);
        }
    }

    fn assert_still(&mut self, settled: &RobotState, what: &str) -> Result<()> {
        let s = self.state()?;
        let d = kinematics::pose_distance(
            &ur_pose_to_affine_mm(&s.tcp_pose),
            &ur_pose_to_affine_mm(&settled.tcp_pose),
        )
        .0;
        if d > self.rig.robot.settle_tolerance_mm {
            return Err(HwError::Device {
                device: "robot (RTDE)",
                message: format!("{what}: the arm moved {d:.3} mm while the laser was armed"),
            });
        }
        Ok(())
    }

    /// One shot: move → settle → fire → confirm → log.
    pub fn execute_shot(&mut self, index: usize, shot: &Shot, target: &Target) -> Result<()> {
        self.check_cancel()?;
        let label = format!("shot {index}");
        if self.opts.dry_run {
            return self.log.write(
                "/shot",
                &json!({"index": index, "phase": "dry_run", "shot": shot, "target_ur_pose": target.ur_pose, "q": target.q}),
            );
        }
        let settled = self.move_and_settle(target, &label)?;
        self.assert_still(&settled, &label)?;
        // Logged and flushed before the laser opens: a resume never repeats this shot.
        self.log.write(
            "/shot",
            &json!({"index": index, "phase": "fire", "shot": shot, "state": state_json(&settled)}),
        )?;
        let t = now_ns();
        let energy_j = self.crater_model.energy_j(shot).unwrap_or(0.0);
        let radius_mm = self.crater_model.lti.radius_mm(energy_j);
        self.log.write_at(
            "/shot_markers",
            t,
            &foxglove::shot_scene_update(t, "tissue", index, shot, energy_j, radius_mm),
        )?;
        self.log.flush()?;
        let l = self.rig.laser.clone();
        self.laser_on.store(true, Ordering::SeqCst);
        self.tripped.store(false, Ordering::SeqCst);
        self.kick();
        self.laser_request(Request::Start { duty_cycle: 0.0 })?;
        self.wait(self.scaled(l.arm_delay_s))?;
        self.assert_still(&settled, &label)?;
        self.laser_request(Request::SetPwm {
            duty_cycle: shot.duty_pct,
            frequency: l.pwm_frequency_hz,
        })?;
        let exposure = self.scaled(l.exposure_s);
        let t0 = Instant::now();
        if let Some(stall) = self.opts.stall_during_exposure.take() {
            std::thread::sleep(stall); // no check-in: the watchdog must act
        }
        while t0.elapsed() < exposure {
            self.kick();
            self.check_cancel()?;
            if self.tripped.load(Ordering::SeqCst) {
                break;
            }
            self.assert_still(&settled, &label)?;
            std::thread::sleep(POLL.min(exposure.saturating_sub(t0.elapsed())));
        }
        self.laser_request(Request::Stop)?;
        self.laser_on.store(false, Ordering::SeqCst);
        let st = self.laser_request(Request::Status)?;
        if st.emitting() {
            return Err(HwError::Device {
                device: "laser (Pi)",
                message: format!("{label}: still emitting after `stop`: {st:?}"),
            });
        }
        if self.tripped.swap(false, Ordering::SeqCst) {
            return Err(HwError::Interrupted(format!(
                "{label}: the watchdog stopped the laser (the executor stalled for more than laser.watchdog_margin_s = {} s)",
                self.rig.laser.watchdog_margin_s
            )));
        }
        let after = self.state()?;
        self.fired += 1;
        self.log.write("/shot", &json!({"index": index, "phase": "done", "state": state_json(&after), "exposure_s": t0.elapsed().as_secs_f64()}))?;
        self.log.flush()?;
        self.shots_since_clean += 1;
        let n = self.rig.laser.window_cleaning_every as usize;
        if n > 0 && self.shots_since_clean >= n {
            self.shots_since_clean = 0;
            self.log.write(
                "/event",
                &json!({"kind": "window_cleaning", "after_shot": index, "pause_s": l.window_cleaning_pause_s}),
            )?;
            self.wait(self.scaled(l.window_cleaning_pause_s))?;
        }
        Ok(())
    }

    /// Moves to the scan pose, captures, saves, loads the B-scans and extracts the surface
    /// onto `grid` (tissue frame); the volume comes with it for segmentation.
    pub fn scan(&mut self, grid: &Grid) -> Result<Scan> {
        self.check_cancel()?;
        self.scans += 1;
        let name = format!("scan_{:04}", self.scans);
        let q = self.q_prev;
        let target = self.chain.check(&self.chain.base_from_ee_scan, &q, "scan pose")?;
        let settled = self.move_and_settle(&target, &name)?;
        let o = self.rig.oct.clone();
        let (capture_to, save_to) = (self.timeout(o.capture_timeout_s), self.timeout(o.save_timeout_s));
        let oct = self.dev.oct.as_mut().ok_or_else(|| HwError::Device {
            device: "OCT (Lumedica)",
            message: "no OCT scanner connected".into(),
        })?;
        self.log.write(
            "/command",
            &json!({"device": "oct", "line": format!("SetSampleName {name}")}),
        )?;
        oct.set_sample_name(&name)?;
        self.log
            .write("/command", &json!({"device": "oct", "line": "StartCapture VolumeScan"}))?;
        let r = oct.capture(capture_to);
        self.log.write("/reply", &json!({"device": "oct", "line": r.as_ref().map(|_| "CaptureComplete".to_string()).unwrap_or_else(|e| e.to_string())}))?;
        r?;
        self.log
            .write("/command", &json!({"device": "oct", "line": "SaveQueueImages"}))?;
        let r = oct.save(save_to);
        self.log.write("/reply", &json!({"device": "oct", "line": r.as_ref().map(|_| "SaveQueueImagesComplete".to_string()).unwrap_or_else(|e| e.to_string())}))?;
        r?;
        let dir = PathBuf::from(&o.save_dir).join(&name);
        let vol = crate::bscan::load(&dir, self.rig.calibration.oct_spacing)?;
        // Where the OCT really was: the settled flange pose through the calibration.
        let base_from_oct = ur_pose_to_affine_mm(&settled.tcp_pose) * self.rig.calibration.ee_from_oct.to_affine();
        let oct_from_tissue = base_from_oct.inverse() * self.chain.base_from_tissue;
        let ep = rats_engine::oct::ExtractParams {
            lateral_smooth: o.extract_lateral_smooth,
            median_radius: o.extract_median_radius,
            ..Default::default()
        };
        let dims = [vol.nx, vol.ny, vol.nz];
        let scan = crate::bscan::scan_in_tissue(vol, &oct_from_tissue, grid, &ep)?;
        scan.surface.check_finite(&format!("OCT scan {name}"))?;
        self.log.write(
            "/scan",
            &json!({"name": name, "dir": dir.display().to_string(), "grid": grid, "volume": dims, "z_mm": scan.surface.z_mm}),
        )?;
        let t = now_ns();
        self.log
            .write_at("/scan_grid", t, &foxglove::grid(t, "tissue", &scan.surface))?;
        self.log.flush()?;
        Ok(scan)
    }

    /// Stops the laser first (on its own connection, retried), then the arm; logs both.
    pub fn safe_stop(&mut self, why: &str) {
        let mut laser = Err(HwError::Interrupted("not tried".into()));
        if !self.opts.dry_run {
            for _ in 0..3 {
                laser = (self.dev.laser_stop)();
                if laser.is_ok() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        self.laser_on.store(false, Ordering::SeqCst);
        let arm = if self.opts.dry_run {
            Ok(String::new())
        } else {
            self.dev.arm.stop()
        };
        let _ = self.log.write(
            "/event",
            &json!({"kind": "stop", "why": why, "laser_stop": laser.as_ref().map(|_| "ok".to_string()).unwrap_or_else(|e| e.to_string()),
                    "arm_stop": arm.as_ref().map(|_| "ok".to_string()).unwrap_or_else(|e| e.to_string())}),
        );
        let _ = self.log.flush();
    }

    /// Logs an event.
    pub fn event(&mut self, v: Value) -> Result<()> {
        self.log.write("/event", &v)
    }

    /// The log.
    pub fn log(&mut self) -> &mut SessionLog {
        self.log
    }
}

impl Drop for Executor<'_> {
    fn drop(&mut self) {
        if self.laser_on.load(Ordering::SeqCst) {
            let _ = (self.dev.laser_stop)();
        }
        self.wd_quit.store(true, Ordering::Relaxed);
    }
}

/// Runs `body` and, on any error, stops the laser first, then the arm, logs the error,
/// and returns it.
pub fn guarded<T>(ex: &mut Executor, body: impl FnOnce(&mut Executor) -> Result<T>) -> Result<T> {
    let r = body(ex);
    if let Err(e) = &r {
        ex.safe_stop(&e.to_string());
        let _ = ex.event(json!({"kind": "error", "message": e.to_string()}));
    }
    r
}
