//! Simulated devices that speak the real protocols over loopback TCP and a pty:
//! a UR controller (RTDE server on a free port, script port, finite-speed motion,
//! protective stop on demand), the laser's Pi (JSON over TCP) and a Lumedica scanner
//! (serial line on a pty, B-scans rendered from the plant and saved as .tif).
//!
//! One [`SimState`] holds the truth they share: the plant (the engine's
//! [`rats_engine::plant::Plant`], so a simulated shot cuts exactly as `rats run`'s plant
//! does), the arm's actual pose and the laser's state. The laser cuts where the beam —
//! from the arm's **actual** pose through the world's own (true) calibration — meets the
//! true surface, so a calibration or motion error shows in the result.
//!
//! The simulated OCT renders the plant's measured surface and the true subsurface
//! structures ([`SimState::oct`]) as the scanner sees them from the arm's actual
//! pose, so the closed loop segments the rig's own scans as it segments simulated ones.
//!
//! Time scale: every simulated duration (motion, capture) is multiplied by `time_scale`;
//! the protocols are unchanged. The energy of a shot is its duty cycle's Table I energy
//! times `min(1, on_time / (exposure_s · time_scale))`: a shot cut short (Ctrl-C, a
//! watchdog stop) delivers less.
//!
//! Faults (see [`Faults`]) are switched on by tests and each fires once.

use crate::chain::{affine_mm_to_ur_pose, m_to_mm, ur_pose_to_affine_mm, Chain};
use crate::kinematics;
use crate::rtde::{self, RobotState};
use crate::urscript::Script;
mod rtde_vars;
mod servers;

pub use servers::{SessionStats, SimOutput, SimPorts, SimRig, MAX_SESSIONS_PER_DEVICE, PI_REQUEST_DEADLINE};

use glam::{DAffine3, DVec3};
use rats_engine::closed_loop::plant_world::SimOct;
use rats_engine::model::heightfield::Heightfield;
use rats_engine::model::scene::Structure;
use rats_engine::model::shot::Shot;
use rats_engine::plant::Plant;
use rats_engine::see::camera::sim::SimCamera;
use rats_engine::see::camera::RgbdFrame;
use rats_engine::see::oct::{ScannerParams, Volume};
use serde::Serialize;
use std::time::{Duration, Instant};

/// Faults the simulated devices inject on demand; each fires once, then clears.
#[derive(Clone, Debug, Default)]
pub struct Faults {
    /// Drop the RTDE connection halfway through the N-th `movel` (1-based).
    pub rtde_disconnect_at_move: Option<usize>,
    /// Protective stop halfway through the N-th `movel`.
    pub protective_stop_at_move: Option<usize>,
    /// Report a NaN `actual_TCP_pose` during the N-th `movel`.
    pub nan_pose_at_move: Option<usize>,
    /// Apply, but never answer, the N-th request with this action.
    pub laser_silent: Option<(String, usize)>,
    /// Apply, then answer garbage to, the N-th request with this action.
    pub laser_garbage: Option<(String, usize)>,
    /// Never complete the N-th capture.
    pub oct_capture_timeout_at: Option<usize>,
    /// Answer the N-th request with this action one byte every 50 ms (a device that
    /// trickles: every read succeeds, the reply never completes in time).
    pub laser_trickle: Option<(String, usize)>,
    /// Send random bytes on the RTDE stream after the N-th `movel`, instead of data.
    pub rtde_garbage_at_move: Option<usize>,
    /// Answer the N-th capture with a line of garbage instead of `CaptureComplete`.
    pub oct_garbage_at: Option<usize>,
    /// Apply, but never answer, this many `stop` requests (every stop attempt fails).
    pub laser_stop_silent: usize,
    /// The controller ignores every script although the dashboard reports it ready (a
    /// script it rejects, as a syntax error or a safety setting makes it do).
    pub scripts_ignored: bool,
    /// RTDE never reports a program running (`runtime_state` stays 1) although scripts
    /// move the arm: a short move can start and end between two samples the client reads.
    pub runtime_never_playing: bool,
    /// When the laser comes on, rotate the flange about its own x axis by this much
    /// (deg): the flange stays where it was, the focal point 150 mm away moves.
    pub rotate_when_on_deg: f64,
    /// The first RTDE sample after the laser came on reports the flange rotated by this
    /// much (deg, about its x axis); the arm itself does not move: one bad sample, which
    /// a watch that reads only the latest state can miss.
    pub glitch_when_on_deg: f64,
    /// How long the laser must have been on before that sample (0: the first one).
    pub glitch_after_on: Duration,
    /// RTDE sends no sample while the laser is on (the connection stays open): a
    /// controller, or a network, that stalls mid-exposure.
    pub rtde_stall_when_on: bool,
}

/// How many of the laser daemon's events the world keeps.
pub const LASER_EVENTS_KEPT: usize = 1000;

/// What the simulated RTDE stream and laser did, in the controller's samples: for tests
/// that assert on events rather than on wall-clock time.
#[derive(Clone, Debug, Default)]
pub struct Trace {
    /// Samples sent on the RTDE stream.
    pub samples_sent: u64,
    /// The controller time of the first sample that showed the fault's rotation.
    pub first_rotated_sample_ts: Option<f64>,
    /// `samples_sent` when the laser last went on, and when it last went off.
    pub on_at_sample: Option<u64>,
    /// See `on_at_sample`.
    pub off_at_sample: Option<u64>,
    /// The controller time of the last sample sent.
    pub last_sample_ts: f64,
    /// The controller time of the last sample sent before the laser last went off.
    pub last_sample_ts_at_off: f64,
    /// The number of laser requests received when each `stopl` arrived.
    pub stopl_after_laser_requests: Vec<usize>,
    /// When the laser last went off (real time), and the last sample before it.
    pub off_at: Option<Instant>,
    /// When the last sample was sent (real time).
    pub last_sample_at: Option<Instant>,
    /// When the last sample before the laser last went off was sent (real time).
    pub last_sample_at_off: Option<Instant>,
}

/// One laser emission as the simulated world saw it.
#[derive(Clone, Debug, Serialize)]
pub struct Emission {
    /// Duty cycle (%).
    pub duty_pct: f64,
    /// Energy delivered before plant effects (J).
    pub energy_j: f64,
    /// Where the beam met the true surface (tissue frame, mm).
    pub hit_mm: [f64; 3],
    /// Whether the arm moved while the laser was on.
    pub arm_moved: bool,
    /// Fraction of the nominal exposure the laser was on.
    pub exposure_fraction: f64,
}

struct Motion {
    from: DAffine3,
    to: DAffine3,
    t0: Instant,
    dur_s: f64,
}

/// The shared truth of the simulated rig.
pub struct SimState {
    /// The true tissue.
    pub plant: Plant,
    /// The world's true calibration chain (may differ from the executor's `rig.toml`).
    pub chain: Chain,
    /// Multiplier of every simulated duration.
    pub time_scale: f64,
    /// Nominal exposure (s, unscaled).
    pub exposure_s: f64,
    /// Faults to inject.
    pub faults: Faults,
    pose: DAffine3,
    q: [f64; 6],
    motion: Option<Motion>,
    /// RTDE `safety_status`.
    pub safety_status: i32,
    /// The controller's tool offset (flange → TCP, UR pose): `actual_TCP_pose` reports
    /// the TCP and `movel` moves it, as a real controller does.
    pub tcp_offset: [f64; 6],
    /// Whether the controller is in remote control (the dashboard's `is in remote
    /// control`): in local mode it ignores scripts, as an e-Series does.
    pub remote_control: bool,
    /// Rotate the flange by this much (deg, about its x axis, focal point moving) at the
    /// end of every move: an arm that settles within 0.1° but off at the focal point.
    pub settle_rotation_deg: f64,
    /// `movel` commands received.
    pub moves: usize,
    /// `stopl` commands received (obeyed or not).
    pub stops: usize,
    /// Every laser request received, in order (action names).
    pub laser_requests: Vec<String>,
    duty: f64,
    freq: f64,
    on: Option<(Instant, DAffine3)>,
    /// Every emission.
    pub emissions: Vec<Emission>,
    /// Times the laser was switched on while the arm moved, or the arm moved while on.
    pub interlock_violations: usize,
    /// Captures started.
    pub captures: usize,
    start: Instant,
    /// The run's simulated OCT (the engine's, shared with `rats run`'s world): the true
    /// structures it images, its speckle, the repositioning of each scan.
    pub oct: SimOct,
    /// The tumour the camera sees tinted: per cell of the plant's grid, whether the
    /// objective lies below the initial surface there.
    pub lesion: Vec<bool>,
    nan_until: Option<Instant>,
    /// What the stream and the laser did, in samples.
    pub trace: Trace,
    /// The laser daemon's events (the last [`LASER_EVENTS_KEPT`]).
    pub laser_events: std::collections::VecDeque<crate::laserd::Event>,
    rotated: bool,
}

impl SimState {
    /// A world whose arm rests at the chain's scan pose.
    pub fn new(plant: Plant, oct: SimOct, chain: Chain, time_scale: f64, exposure_s: f64) -> Self {
        SimState {
            plant,
            pose: chain.base_from_ee_scan,
            q: chain.scan_q,
            chain,
            time_scale,
            exposure_s,
            faults: Faults::default(),
            motion: None,
            safety_status: rtde::SAFETY_NORMAL,
            tcp_offset: [0.0; 6],
            remote_control: true,
            settle_rotation_deg: 0.0,
            moves: 0,
            stops: 0,
            laser_requests: Vec::new(),
            duty: 0.0,
            freq: 0.0,
            on: None,
            emissions: Vec::new(),
            interlock_violations: 0,
            captures: 0,
            start: Instant::now(),
            lesion: Vec::new(),
            oct,
            nan_until: None,
            trace: Trace::default(),
            laser_events: Default::default(),
            rotated: false,
        }
    }

    /// Whether the RTDE server sends nothing now (the `rtde_stall_when_on` fault).
    pub(crate) fn rtde_stalled(&self) -> bool {
        self.faults.rtde_stall_when_on && self.laser_emitting()
    }

    /// The `glitch_when_on_deg` fault: this one sample shows the flange rotated.
    pub(crate) fn glitch(&mut self, st: &mut RobotState) -> bool {
        let deg = self.faults.glitch_when_on_deg;
        let on_for = self.on.as_ref().map(|(t, _)| t.elapsed());
        if deg == 0.0 || !self.laser_emitting() || on_for.is_none_or(|d| d < self.faults.glitch_after_on) {
            return false;
        }
        let pose = self.pose * DAffine3::from_rotation_x(deg.to_radians());
        st.tcp_pose = affine_mm_to_ur_pose(&(pose * ur_pose_to_affine_mm(&self.tcp_offset)));
        self.faults.glitch_when_on_deg = 0.0;
        self.rotated = true;
        true
    }

    /// Counts a sample the RTDE server sent.
    pub(crate) fn sample_sent(&mut self, st: &RobotState) {
        self.trace.samples_sent += 1;
        self.trace.last_sample_ts = st.timestamp_s;
        self.trace.last_sample_at = Some(Instant::now());
        if self.rotated && self.trace.first_rotated_sample_ts.is_none() {
            self.trace.first_rotated_sample_ts = Some(st.timestamp_s);
        }
    }

    fn update(&mut self) {
        let Some(m) = &self.motion else { return };
        let s = if m.dur_s <= 0.0 {
            1.0
        } else {
            (m.t0.elapsed().as_secs_f64() / m.dur_s).min(1.0)
        };
        if let Some(n) = self.faults.protective_stop_at_move {
            if n == self.moves && s >= 0.5 {
                self.faults.protective_stop_at_move = None;
                self.safety_status = rtde::SAFETY_PROTECTIVE_STOP;
                self.motion = None;
                return;
            }
        }
        let e = s * s * (3.0 - 2.0 * s); // smooth start and stop
        let (_, r0, t0) = m.from.to_scale_rotation_translation();
        let (_, r1, t1) = m.to.to_scale_rotation_translation();
        let pose = DAffine3::from_rotation_translation(r0.slerp(r1, e), t0.lerp(t1, e));
        if let Some(q) = kinematics::inverse_nearest(&crate::chain::mm_to_m(&pose), &self.q) {
            self.q = q;
        }
        self.pose = pose;
        if s >= 1.0 {
            self.pose = m.to;
            self.motion = None;
        }
    }

    /// Whether the arm is moving now.
    pub fn arm_moving(&mut self) -> bool {
        self.update();
        self.motion.is_some()
    }

    /// The arm's actual flange pose (mm).
    pub fn arm_pose(&mut self) -> DAffine3 {
        self.update();
        self.pose
    }

    /// Whether the laser is emitting now: the PWM output itself, as the laser daemon
    /// last drove it.
    pub fn laser_emitting(&self) -> bool {
        self.duty > 0.0
    }

    /// Clears a protective stop (the operator's unlock on the teach pendant).
    pub fn unlock_protective_stop(&mut self) {
        self.safety_status = rtde::SAFETY_NORMAL;
    }

    fn robot_state(&mut self) -> RobotState {
        self.update();
        let mut tcp = affine_mm_to_ur_pose(&(self.pose * ur_pose_to_affine_mm(&self.tcp_offset)));
        if let Some(n) = self.faults.nan_pose_at_move {
            if self.moves >= n {
                self.nan_until = Some(Instant::now() + Duration::from_millis(50));
                self.faults.nan_pose_at_move = None;
            }
        }
        // A 50 ms glitch of NaN poses.
        if self.nan_until.is_some_and(|t| Instant::now() < t) {
            tcp[0] = f64::NAN;
        }
        RobotState {
            timestamp_s: self.start.elapsed().as_secs_f64(),
            tcp_pose: tcp,
            q: self.q,
            robot_mode: rtde::ROBOT_MODE_RUNNING,
            safety_status: self.safety_status,
            tcp_offset: self.tcp_offset,
            runtime_state: if self.motion.is_some() && !self.faults.runtime_never_playing {
                2
            } else {
                1
            },
        }
    }

    fn script(&mut self, s: Script) {
        self.update();
        if matches!(s, Script::Stopl(_)) {
            // Received (counted) whether or not the controller obeys it.
            self.stops += 1;
            self.trace.stopl_after_laser_requests.push(self.laser_requests.len());
        }
        if !self.remote_control || self.faults.scripts_ignored {
            return; // local mode: the controller refuses scripts from the network
        }
        match s {
            Script::Movel { pose, a, v } => {
                self.moves += 1;
                if self.safety_status != rtde::SAFETY_NORMAL || !(v > 0.0 && a > 0.0) {
                    return; // a stopped controller ignores motion
                }
                // The target is the TCP; the flange goes to target · tcp_offset⁻¹.
                let mut to = ur_pose_to_affine_mm(&pose) * ur_pose_to_affine_mm(&self.tcp_offset).inverse();
                if self.settle_rotation_deg != 0.0 {
                    to *= DAffine3::from_rotation_x(self.settle_rotation_deg.to_radians());
                }
                if kinematics::inverse_nearest(&crate::chain::mm_to_m(&to), &self.q).is_none() {
                    self.safety_status = rtde::SAFETY_PROTECTIVE_STOP;
                    return;
                }
                let (dp_m, dr) =
                    kinematics::pose_distance(&crate::chain::mm_to_m(&self.pose), &crate::chain::mm_to_m(&to));
                // Trapezoid-ish duration; orientation moves at 1 rad/s.
                let dur = (dp_m / v + v / a).max(dr) * self.time_scale;
                if self.laser_emitting() {
                    self.interlock_violations += 1;
                }
                self.motion = Some(Motion {
                    from: self.pose,
                    to,
                    t0: Instant::now(),
                    dur_s: dur,
                });
            }
            Script::Movej { q, a, v } => {
                self.moves += 1;
                if self.safety_status != rtde::SAFETY_NORMAL || !(v > 0.0 && a > 0.0) {
                    return;
                }
                let to = m_to_mm(&kinematics::forward(&q));
                let dur = (kinematics::joint_distance(&q, &self.q) / v + v / a) * self.time_scale;
                self.motion = Some(Motion {
                    from: self.pose,
                    to,
                    t0: Instant::now(),
                    dur_s: dur,
                });
            }
            Script::Stopl(_) => {
                self.motion = None;
            }
        }
    }

    fn end_emission(&mut self) {
        let Some((t_on, pose_on)) = self.on.take() else { return };
        self.trace.off_at_sample = Some(self.trace.samples_sent);
        self.trace.last_sample_ts_at_off = self.trace.last_sample_ts;
        self.trace.last_sample_at_off = self.trace.last_sample_at;
        self.trace.off_at = Some(Instant::now());
        let on_s = t_on.elapsed().as_secs_f64();
        let now = self.arm_pose();
        let moved = kinematics::pose_distance(&now, &pose_on).0 > 1e-6;
        if moved {
            self.interlock_violations += 1;
        }
        let frac = (on_s / (self.exposure_s * self.time_scale).max(1e-9)).min(1.0);
        let duty = self.duty.clamp(0.0, 100.0);
        let energy = self.plant.laser().energy_from_duty(duty).unwrap_or(0.0) * frac;
        let (o, d) = self.chain.beam_in_tissue(&pose_on);
        let hit = intersect(&self.plant.surface, o, d);
        let tilt_y = (-d.x).clamp(-1.0, 1.0).asin();
        let tilt_x = d.y.atan2(-d.z);
        let shot = Shot {
            x_mm: hit.x,
            y_mm: hit.y,
            z_mm: hit.z,
            tilt_x_rad: tilt_x,
            tilt_y_rad: tilt_y,
            duty_pct: duty,
        };
        self.plant.fire_with_energy(&shot, energy);
        self.emissions.push(Emission {
            duty_pct: self.duty,
            energy_j: energy,
            hit_mm: hit.to_array(),
            arm_moved: moved,
            exposure_fraction: frac,
        });
    }

    /// The PWM output as the laser daemon drives it ([`crate::laserd`] through
    /// [`SimOutput`]): duty 0 ends an emission, duty > 0 starts one.
    fn pwm(&mut self, duty_pct: f64, frequency_hz: f64) {
        if duty_pct > 0.0 && self.duty > 0.0 {
            // Still emitting: a new duty (the plant integrates each part separately).
            self.end_emission();
        } else if duty_pct <= 0.0 {
            self.end_emission();
        }
        if duty_pct > 0.0 && self.on.is_none() {
            if self.arm_moving() {
                self.interlock_violations += 1;
            }
            if self.faults.rotate_when_on_deg != 0.0 {
                self.pose *= DAffine3::from_rotation_x(self.faults.rotate_when_on_deg.to_radians());
                self.faults.rotate_when_on_deg = 0.0;
                self.rotated = true;
            }
            self.trace.on_at_sample = Some(self.trace.samples_sent);
            let p = self.arm_pose();
            self.on = Some((Instant::now(), p));
        }
        self.duty = duty_pct.max(0.0);
        self.freq = frequency_hz;
    }

    /// Renders a volume of the true surface and structures as the OCT sees them from the
    /// arm's actual pose (true calibration), with the run's simulated OCT ([`SimOct`]): the
    /// probe lands off by the plant's repositioning draw and the volume is labelled as if
    /// it had not, as in `rats run`'s own world.
    fn render(&mut self, nx: usize, ny: usize, nz: usize, spacing: rats_engine::see::geometry::OctSpacing) -> Volume {
        let draw = self.oct.next_scan(&mut self.plant);
        let [dx, dy] = draw.offset_mm;
        let ee = self.arm_pose();
        let truth = &self.plant.surface;
        let base_from_oct = ee * self.chain.rig.calibration.ee_from_oct.to_affine();
        let tissue_from_oct = self.chain.base_from_tissue.inverse() * base_from_oct;
        let oct_from_tissue = tissue_from_oct.inverse();
        let f = |x: f64, y: f64| {
            let t = tissue_from_oct.transform_point3(DVec3::new(x, y, 0.0));
            let h = truth.sample(t.x + dx, t.y + dy) as f64;
            oct_from_tissue.transform_point3(DVec3::new(t.x, t.y, h)).z
        };
        // A structure at s in the tissue appears at s − d in the labelled volume.
        let labelled = oct_from_tissue * DAffine3::from_translation(DVec3::new(-dx, -dy, 0.0));
        let structures: Vec<Structure> = self.oct.structures.iter().map(|s| s.transformed(&labelled)).collect();
        let params = ScannerParams {
            speckle_looks: self.oct.speckle_looks,
            ..crate::bscan::oct_scanner(nx, ny, nz, spacing)
        };
        crate::bscan::render(params, &f, &structures, draw.speckle_seed)
    }
}

impl SimState {
    /// The RGB-D frame the simulated camera (`camera`) takes from the arm's actual pose
    /// through the world's true camera hand-eye (`calibration.ee_from_camera`, identity if
    /// none): the true surface, the lesion ([`SimState::lesion`]) tinted; `None` without
    /// a hand-eye.
    pub fn camera_frame(&mut self, camera: &SimCamera, seed: u64) -> Option<RgbdFrame> {
        let ee_from_camera = self.chain.rig.calibration.ee_from_camera?.to_affine();
        let tissue_from_camera = self.chain.base_from_tissue.inverse() * self.arm_pose() * ee_from_camera;
        let g = self.plant.surface.grid;
        let lesion = &self.lesion;
        let is_lesion = |x: f64, y: f64| {
            let ix = ((x - g.origin_mm[0]) / g.spacing_mm).round();
            let iy = ((y - g.origin_mm[1]) / g.spacing_mm).round();
            ix >= 0.0
                && iy >= 0.0
                && (ix as usize) < g.nx
                && (iy as usize) < g.ny
                && lesion.get(g.index(ix as usize, iy as usize)).copied().unwrap_or(false)
        };
        Some(camera.render(&self.plant.surface, &is_lesion, &tissue_from_camera, seed))
    }
}

/// Where a ray from `o` along unit `d` first meets the heightfield (tissue frame).
pub fn intersect(hf: &Heightfield, o: DVec3, d: DVec3) -> DVec3 {
    let g = |t: f64| {
        let p = o + d * t;
        p.z - hf.sample(p.x, p.y) as f64
    };
    // Search from 10 mm before the focal point to 10 mm past it.
    let (mut a, step) = (-10.0, 0.02);
    let mut ga = g(a);
    let mut b = a + step;
    while b <= 10.0 {
        let gb = g(b);
        if ga > 0.0 && gb <= 0.0 {
            for _ in 0..50 {
                let m = 0.5 * (a + b);
                if g(m) > 0.0 {
                    a = m;
                } else {
                    b = m;
                }
            }
            return o + d * b;
        }
        a = b;
        ga = gb;
        b += step;
    }
    o // no crossing: the focal point itself
}

#[cfg(test)]
mod tests;
