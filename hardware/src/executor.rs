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
use crate::rig_config::RigConfig;
use crate::rtde::{RobotState, ROBOT_MODE_RUNNING, SAFETY_NORMAL};
use glam::{DAffine3, DVec3};
use rats_engine::model::lti::{Laser as LaserModel, LtiParams};
use rats_engine::model::shot::Shot;
use serde_json::{json, Value};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How often waits poll the robot, the cancel flag and the watchdog.
pub const POLL: Duration = Duration::from_millis(2);
/// Consecutive in-tolerance, unchanged samples that count as settled.
pub const SETTLE_SAMPLES: usize = 3;
/// How soon after a `movel` the controller must show it runs it.
pub const SCRIPT_START_TIMEOUT: Duration = Duration::from_millis(500);
/// A focal point this far (mm, deg) from where it was at the `movel` means the arm moved:
/// the script started. Far above RTDE's pose noise (µm), far below any planned move.
pub const MOVED_MM_DEG: (f64, f64) = (0.02, 0.01);

/// A function that stops the laser on its own connection (error paths, watchdog).
pub type LaserStop = Arc<dyn Fn() -> Result<()> + Send + Sync>;

mod exposure;
mod scan;
pub use scan::StitchPrior;
mod stop;

pub use stop::guarded;

pub use exposure::STALE_PERIODS;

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
    /// How the fields of a scan of several are stitched (`oct.fields_mm`).
    pub stitch_prior: StitchPrior,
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
                // Told to quit, it still stays while the laser is not known to be off.
                while !quit.load(Ordering::SeqCst) || on.load(Ordering::SeqCst) {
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
                incidence: false,
            },
            stitch_prior: StitchPrior::default(),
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
            return Err(HwError::Interrupted("Ctrl-C, SIGTERM or SIGHUP (operator stop)".into()));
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
        check_running(&s)?;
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
        // A controller in local control (or stopped, or playing a program) ignores our
        // scripts: say so now, not as a move timeout.
        self.dev.arm.preflight()?;
        // The controller's TCP and kinematics must be the ones this rig assumes before
        // the first target is sent.
        self.check_kinematics(&s, "session start")?;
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
            let daemon = self.dev.laser.daemon();
            self.log.write(
                "/event",
                &json!({"kind": "laser_mode", "mode": if daemon.is_some() { "daemon" } else { "degraded" }, "daemon": daemon}),
            )?;
            if let Some(d) = &daemon {
                let at = format!("{}:{}", self.rig.laser.host, self.rig.laser.port);
                if d.auth_required && !self.dev.laser.has_key() {
                    return Err(HwError::Refused(format!(
                        "the laser daemon at {at} authenticates start/set_pwm and rig.toml has no laser.key: set laser.key to the key in the Pi's key file"
                    )));
                }
                if !d.auth_required {
                    let msg = format!("the laser daemon at {at} has no key: anyone who can reach it can switch the laser on (give it --key-file and set laser.key)");
                    eprintln!("warning: {msg}");
                    self.log.write("/event", &json!({"kind": "warning", "message": msg}))?;
                }
                // A cut-off from before this session: logged, then acknowledged, so that
                // every off_reason seen later is this session's.
                if let Some(reason) = st.off_reason.as_deref() {
                    self.log.write(
                        "/event",
                        &json!({"kind": "laser_cutoff_before_session", "reason": reason}),
                    )?;
                    self.laser_request(Request::Ack)?;
                }
                let need = Self::max_on_s(self.scaled(self.rig.laser.exposure_s));
                if need > d.max_on_s {
                    return Err(HwError::Refused(format!(
                        "laser.exposure_s = {} s needs an on-time limit of {need:.3} s; the laser daemon allows at most {} s",
                        self.rig.laser.exposure_s, d.max_on_s
                    )));
                }
                if self.rig.laser.duty_max_pct > d.duty_max_pct {
                    self.log.write("/event", &json!({"kind": "note", "message": format!("the daemon's duty ceiling {} % is below rig.toml laser.duty_max_pct {} %", d.duty_max_pct, self.rig.laser.duty_max_pct)}))?;
                }
            } else {
                eprintln!(
                    "warning: laser (Pi) at {}:{} is not the rats laser daemon: degraded mode, only this process's watchdog guards the exposure",
                    self.rig.laser.host, self.rig.laser.port
                );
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

    /// Moves to `target` and waits until settled: the **focal point** within
    /// `robot.settle_tolerance_mm` of the target's and the beam within
    /// `robot.settle_tolerance_deg`, unchanged over [`SETTLE_SAMPLES`] samples. The
    /// controller must show it runs the move (`runtime_state` playing, or the arm already
    /// there) within [`SCRIPT_START_TIMEOUT`]: a script it rejected is an error at once,
    /// not a move timeout.
    fn move_and_settle(&mut self, target: &Target, label: &str) -> Result<RobotState> {
        let r = self.rig.robot.clone();
        let (speed, accel) = (r.speed_m_s, r.accel_m_s2);
        let line = self.dev.arm.move_linear(target.ur_pose, speed, accel)?;
        self.log
            .write("/command", &json!({"device": "robot", "script": line, "label": label}))?;
        let deadline = self.timeout(self.rig.robot.move_timeout_s);
        let t0 = Instant::now();
        let mut good = 0usize;
        let mut started = false;
        let mut first: Option<DAffine3> = None;
        let mut last: Option<RobotState> = None;
        loop {
            self.kick();
            self.check_cancel()?;
            let s = self.state()?;
            if last.is_none_or(|l| l.timestamp_s != s.timestamp_s) {
                let flange = self.chain.flange(&s);
                let (dp_mm, da) = self.chain.aim_error(&flange, &target.base_from_ee);
                let still = last.is_some_and(|l| self.chain.aim_error(&self.chain.flange(&l), &flange).0 < 1e-3);
                let at = dp_mm <= r.settle_tolerance_mm && da.to_degrees() <= r.settle_tolerance_deg;
                // Started: the controller says so, the arm is there, or it has left where it
                // was (a short move can start and end between two samples read under load).
                let (moved_mm, moved_rad) = self.chain.aim_error(first.get_or_insert(flange), &flange);
                let moved = moved_mm > MOVED_MM_DEG.0 || moved_rad.to_degrees() > MOVED_MM_DEG.1;
                started |= s.runtime_state == crate::rtde::RUNTIME_PLAYING || at || moved;
                if at && still {
                    good += 1;
                } else {
                    good = 0;
                }
                last = Some(s);
                if good >= SETTLE_SAMPLES {
                    self.check_kinematics(&s, label)?;
                    self.q_prev = s.q;
                    self.log.write(
                        "/pose",
                        &json!({"label": format!("{label} settled"), "state": state_json(&s), "focal_error_mm": dp_mm, "beam_error_deg": da.to_degrees()}),
                    )?;
                    self.log_flange(&s)?;
                    return Ok(s);
                }
                if !started && t0.elapsed() > SCRIPT_START_TIMEOUT {
                    return Err(HwError::Device {
                        device: "robot (URScript)",
                        message: format!(
                            "{label}: the controller did not start `{}` within {:.1} s (runtime_state = {}, arm still at the start): it rejected the script (not in remote control, a program running, or stopped)",
                            line.trim(),
                            SCRIPT_START_TIMEOUT.as_secs_f64(),
                            s.runtime_state
                        ),
                    });
                }
            }
            if t0.elapsed() > deadline {
                return Err(HwError::Timeout {
                    device: "robot (RTDE)",
                    what: format!(
                        "{label}: the focal point to settle within {} mm / {}° of the target",
                        r.settle_tolerance_mm, r.settle_tolerance_deg
                    ),
                    after_s: t0.elapsed().as_secs_f64(),
                });
            }
            std::thread::sleep(POLL);
        }
    }

    /// The controller's tool offset must be the one rig.toml declares, and FK of
    /// `actual_q` (nominal UR5e DH) must agree with `actual_TCP_pose` within
    /// `robot.fk_tolerance_mm`: otherwise targets and poses are read in the wrong frame.
    fn check_kinematics(&self, s: &RobotState, what: &str) -> Result<()> {
        let offset = ur_pose_to_affine_mm(&s.tcp_offset);
        let (dp, da) = kinematics::pose_distance(&offset, &self.chain.ee_from_tcp);
        if dp > 0.01 || da > 1e-4 {
            return Err(HwError::Device {
                device: "robot (RTDE)",
                message: format!(
                    "{what}: the controller's tcp_offset {:?} differs from rig.toml robot.tcp_offset {:?} ({dp:.3} mm, {:.4}°): set the same TCP on the pendant and in rig.toml",
                    s.tcp_offset, self.rig.robot.tcp_offset, da.to_degrees()
                ),
            });
        }
        let fk = crate::chain::m_to_mm(&kinematics::forward(&s.q)) * offset;
        let (dp, da) = kinematics::pose_distance(&fk, &ur_pose_to_affine_mm(&s.tcp_pose));
        if dp > self.rig.robot.fk_tolerance_mm || da.to_degrees() > self.rig.robot.fk_tolerance_mm / 5.0 {
            return Err(HwError::Device {
                device: "robot (RTDE)",
                message: format!(
                    "{what}: FK(actual_q {:?}) · tcp_offset is {dp:.3} mm / {:.3}° from actual_TCP_pose {:?} (robot.fk_tolerance_mm = {}): the controller's kinematics or TCP are not what this rig assumes",
                    s.q, da.to_degrees(), s.tcp_pose, self.rig.robot.fk_tolerance_mm
                ),
            });
        }
        Ok(())
    }

    /// The arm has not moved since `settled`: the focal point within the settle tolerance
    /// and the beam within the angular one (a rotation about the flange moves the focal
    /// point though the flange stays put). Returns the state it checked.
    fn assert_still(&mut self, settled: &RobotState, what: &str) -> Result<RobotState> {
        let s = self.state()?;
        self.still_at(settled, &s, what)?;
        Ok(s)
    }

    /// [`Executor::assert_still`] for one state `s`.
    fn still_at(&self, settled: &RobotState, s: &RobotState, what: &str) -> Result<()> {
        let (d, a) = self.chain.aim_error(&self.chain.flange(s), &self.chain.flange(settled));
        if d > self.rig.robot.settle_tolerance_mm || a.to_degrees() > self.rig.robot.settle_tolerance_deg {
            return Err(HwError::Device {
                device: "robot (RTDE)",
                message: format!(
                    "{what}: the arm moved while the laser was armed: the focal point by {d:.3} mm, the beam by {:.4}° (controller time {:.4} s)",
                    a.to_degrees(),
                    s.timestamp_s
                ),
            });
        }
        Ok(())
    }

    /// The on-time limit sent to the daemon with `set_pwm`: the exposure plus 10 % and
    /// 50 ms (the client's own `stop` normally ends the emission first).
    pub fn max_on_s(exposure: Duration) -> f64 {
        exposure.as_secs_f64() * 1.1 + 0.05
    }

    /// One shot: move → settle → fire → confirm → log.
    pub fn execute_shot(&mut self, index: usize, shot: &Shot, target: &Target) -> Result<()> {
        self.check_cancel()?;
        let label = format!("shot {index}");
        check_shot(shot, &self.rig, &label)?;
        if self.opts.dry_run {
            return self.log.write(
                "/shot",
                &json!({"index": index, "phase": "dry_run", "shot": shot, "target_ur_pose": target.ur_pose, "q": target.q}),
            );
        }
        let settled = self.move_and_settle(target, &label)?;
        self.assert_still(&settled, &label)?;
        // Logged and synced to disk before the laser opens: a resume never repeats this
        // shot, even after a power cut.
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
        self.log.sync()?;
        let l = self.rig.laser.clone();
        let daemon = self.dev.laser.daemon();
        self.laser_on.store(true, Ordering::SeqCst);
        self.tripped.store(false, Ordering::SeqCst);
        self.kick();
        self.laser_request(Request::Start { duty_cycle: 0.0 })?;
        self.wait(self.scaled(l.arm_delay_s))?;
        let checked = self.assert_still(&settled, &label)?;
        // When that sample arrived: the freshness window starts there.
        let checked_at = self
            .dev
            .arm
            .states_after(checked.timestamp_s - 1e-9, Duration::ZERO)?
            .first()
            .map_or_else(Instant::now, |s| s.1);
        let exposure = self.scaled(l.exposure_s);
        self.laser_request(Request::SetPwm {
            duty_cycle: shot.duty_pct,
            frequency: l.pwm_frequency_hz,
            max_on_s: daemon.as_ref().map(|_| Self::max_on_s(exposure)),
        })?;
        let t0 = Instant::now();
        let keepalives = self.watch_exposure(
            &label,
            &settled,
            (checked.timestamp_s, checked_at),
            exposure,
            daemon.as_ref(),
            t0,
        )?;
        let on_s = t0.elapsed().as_secs_f64();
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
        if let Some(reason) = st.off_reason.as_deref().filter(|_| daemon.is_some()) {
            return Err(HwError::Device {
                device: "laser (Pi daemon)",
                message: format!("{label}: the daemon switched the laser off on its own: {reason}"),
            });
        }
        let after = self.state()?;
        self.fired += 1;
        self.log.write("/shot", &json!({"index": index, "phase": "done", "state": state_json(&after), "exposure_s": on_s, "keepalives": keepalives}))?;
        self.log.sync()?;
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

    /// Logs an event.
    pub fn event(&mut self, v: Value) -> Result<()> {
        self.log.write("/event", &v)
    }

    /// The log.
    pub fn log(&mut self) -> &mut SessionLog {
        self.log
    }
}

/// Checks one shot as a plan file's are checked ([`crate::plan::check_shot`]) and
/// against the rig's duty ceiling (`laser.duty_max_pct`): the closed loop's shots do not
/// come from a plan file.
pub fn check_shot(shot: &Shot, rig: &RigConfig, what: &str) -> Result<()> {
    crate::plan::check_shot(shot, what)?;
    if shot.duty_pct > rig.laser.duty_max_pct {
        return Err(HwError::Refused(format!(
            "{what}: duty_pct {} exceeds rig.toml laser.duty_max_pct = {}",
            shot.duty_pct, rig.laser.duty_max_pct
        )));
    }
    Ok(())
}

/// A state the executor may act on: the robot running with normal safety.
fn check_running(s: &RobotState) -> Result<()> {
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
    Ok(())
}
