//! `rig.toml`: the lab rig's calibration and device settings, one file shared by
//! `rats calibrate` (which writes the `[calibration]` section) and the hardware module
//! (which reads all of it).
//!
//! Units follow SPEC §1: millimetres and radians inside the engine; fields whose name
//! ends in `_deg`, `_m` or `_s` say so. Transforms are named `a_from_b` and map
//! coordinates in frame b to frame a.
//!
//! The frames (`base`, `ee`, `oct`, `laser`, `tissue`) are described in
//! `rats_engine::see::geometry`, beside the [`Transform`] and [`OctSpacing`] types the
//! engine shares with this file.
//!
//! A minimal file is empty: every section has defaults (identity transforms, the
//! SPEC §7 OCT spacing, the lab's usual addresses), so `rig.toml` only needs what
//! differs. Unknown fields are errors.

use std::path::Path;

use glam::DAffine3;
use serde::{Deserialize, Serialize};

use rats_engine::see::geometry::{OctSpacing, Transform};
use rats_engine::{EngineError, Result};

/// The `[calibration]` section: what `rats calibrate` measures.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Calibration {
    /// OCT frame in the end-effector frame (hand–eye, two-dot board).
    pub ee_from_oct: Transform,
    /// Laser frame (origin at the focal point) in the OCT frame.
    pub oct_from_laser: Transform,
    /// The planner's tissue frame in the OCT frame.
    pub oct_from_tissue: Transform,
    /// Camera frame in the end-effector frame (hand–eye, checkerboard), if calibrated.
    pub ee_from_camera: Option<Transform>,
    /// OCT voxel spacing.
    pub oct_spacing: OctSpacing,
    /// Free-form provenance notes written by `rats calibrate` (input file, residuals).
    pub notes: Vec<String>,
    /// Height of the laser's focal plane in the OCT frame used for `oct_from_laser` (mm),
    /// if the laser was calibrated.
    pub focal_z_mm: Option<f64>,
    /// RMS distance of the calibration crater centres from the fitted laser axis (mm).
    pub laser_axis_rms_mm: Option<f64>,
}

/// The `[robot]` section: the UR5e controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// Controller host name or IP address.
    pub host: String,
    /// RTDE port.
    pub rtde_port: u16,
    /// URScript port (secondary interface 30002 or real-time 30003).
    pub script_port: u16,
    /// Dashboard server port.
    pub dashboard_port: u16,
    /// Maximum beam tilt from vertical the executor accepts (degrees): the total angle
    /// between the beam and the tissue's vertical (SPEC §2), at most 10.
    pub tilt_max_deg: f64,
    /// The tool offset set on the controller (flange → TCP), as the controller reports
    /// it in RTDE `tcp_offset`: `[x, y, z (m), rx, ry, rz (rotation vector, rad)]`.
    /// `movel` targets and `actual_TCP_pose` are this TCP; the executor converts, and
    /// refuses to start when the controller reports another offset.
    pub tcp_offset: [f64; 6],
    /// FK of `actual_q` (nominal UR5e DH) and `actual_TCP_pose` must agree within this
    /// (mm; the angle within a fifth of it, in degrees): the nominal DH and a real arm's
    /// calibrated kinematics differ by a few mm at most.
    pub fk_tolerance_mm: f64,
    /// Points of the tool in the flange frame (mm) that must stay inside the workspace
    /// box, besides the flange and the OCT frame's origin (the tool's tip).
    pub tool_points_mm: Vec<[f64; 3]>,
    /// IK solutions closer than this to a wrist or elbow singularity are refused (deg).
    pub singularity_margin_deg: f64,
    /// Workspace box in the base frame the tool flange must stay inside: min corner (mm).
    pub workspace_min_mm: [f64; 3],
    /// Workspace box in the base frame: max corner (mm).
    pub workspace_max_mm: [f64; 3],
    /// Position tolerance for "settled" (mm).
    pub settle_tolerance_mm: f64,
    /// Orientation tolerance for "settled" (degrees).
    pub settle_tolerance_deg: f64,
    /// How long a move may take before it is a timeout (s).
    pub move_timeout_s: f64,
    /// Tool speed for linear moves (m/s, as URScript takes it).
    pub speed_m_s: f64,
    /// Tool acceleration for linear moves (m/s², as URScript takes it).
    pub accel_m_s2: f64,
    /// Joint angles of the scan pose (degrees): where the OCT images the tissue and
    /// where `calibration.oct_from_tissue` was measured.
    pub scan_joints_deg: [f64; 6],
    /// RTDE output frequency requested from the controller (Hz, at most 500).
    pub rtde_frequency_hz: f64,
    /// A robot state older than this is a lost connection (s).
    pub state_timeout_s: f64,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            host: "192.168.1.10".into(),
            rtde_port: 30004,
            script_port: 30002,
            dashboard_port: 29999,
            tilt_max_deg: 10.0,
            tcp_offset: [0.0; 6],
            fk_tolerance_mm: 5.0,
            tool_points_mm: Vec::new(),
            singularity_margin_deg: 5.0,
            workspace_min_mm: [-600.0, -600.0, 0.0],
            workspace_max_mm: [600.0, 600.0, 700.0],
            settle_tolerance_mm: 0.05,
            settle_tolerance_deg: 0.1,
            move_timeout_s: 20.0,
            speed_m_s: 0.05,
            accel_m_s2: 0.2,
            scan_joints_deg: [0.0, -90.0, 90.0, -90.0, -90.0, 0.0],
            rtde_frequency_hz: 125.0,
            state_timeout_s: 0.5,
        }
    }
}

/// The `[laser]` section: the Raspberry Pi that gates the fibre laser (SPEC §10).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LaserConfig {
    /// The Pi's host name or IP address.
    pub host: String,
    /// JSON-over-TCP port.
    pub port: u16,
    /// PWM frequency for shots (Hz).
    pub pwm_frequency_hz: f64,
    /// Delay between `start(0)` and `set_pwm` (s).
    pub arm_delay_s: f64,
    /// Timeout for one request/reply (s).
    pub reply_timeout_s: f64,
    /// Clean the protective window every this many shots (0 = never).
    pub window_cleaning_every: u32,
    /// How long the executor pauses, laser off, for a window cleaning (s).
    pub window_cleaning_pause_s: f64,
    /// Shot exposure (s) at the commanded duty cycle (SPEC §2: 1.5 s).
    pub exposure_s: f64,
    /// The watchdog stops the laser when the executor has not checked in for this long
    /// while the laser is on, beyond the exposure (s).
    pub watchdog_margin_s: f64,
    /// Height of the focal plane in the tissue frame (mm): the arm keeps this working
    /// distance, the beam axis passes through each shot's aim point.
    pub focal_plane_z_mm: f64,
    /// The highest duty cycle a shot may ask for (%); the laser daemon has its own.
    pub duty_max_pct: f64,
    /// The key the laser daemon's `start`/`set_pwm` must prove (64 hex digits, the same
    /// as the Pi's key file); without it a daemon that requires one refuses to fire.
    /// Never logged: session logs carry its fingerprint ([`RigConfig::for_log`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub key: Option<LaserKey>,
}

/// The laser daemon's shared key as rig.toml holds it (64 hex digits); `Debug` hides it.
#[derive(Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct LaserKey(pub String);

impl std::fmt::Debug for LaserKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("LaserKey(<hidden>)")
    }
}

impl Default for LaserConfig {
    fn default() -> Self {
        Self {
            host: "192.168.1.20".into(),
            port: 8000,
            pwm_frequency_hz: 100.0,
            arm_delay_s: 0.2,
            reply_timeout_s: 2.0,
            window_cleaning_every: 5,
            window_cleaning_pause_s: 5.0,
            exposure_s: 1.5,
            watchdog_margin_s: 1.0,
            focal_plane_z_mm: 0.0,
            duty_max_pct: 100.0,
            key: None,
        }
    }
}

/// The `[oct]` section: the Lumedica scanner's serial line and where it saves B-scans.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OctConfig {
    /// Serial device (e.g. `/dev/ttyUSB0`, `COM3`).
    pub serial_port: String,
    /// Baud rate (8N1).
    pub baud: u32,
    /// Folder the vendor software saves B-scans into.
    pub save_dir: String,
    /// Timeout for `StartCapture VolumeScan` → `CaptureComplete` (s).
    pub capture_timeout_s: f64,
    /// Timeout for `SaveQueueImages` → `SaveQueueImagesComplete` (s).
    pub save_timeout_s: f64,
    /// A-scans per B-scan (the simulated scanner's; the loader reads what was saved).
    pub a_scans: usize,
    /// B-scans per volume (the simulated scanner's).
    pub b_scans: usize,
    /// Axial pixels per A-scan (the simulated scanner's).
    pub depth_px: usize,
    /// Surface extraction: lateral box-filter half-width (A-scans), as
    /// `rats_engine::see::oct::ExtractParams::lateral_smooth`.
    pub extract_lateral_smooth: usize,
    /// Surface extraction: lateral median half-width (A-scans).
    pub extract_median_radius: usize,
    /// The OCT fields one scan is made of, as the centres of their fields relative to the
    /// calibrated scan pose's (tissue frame, mm): each is scanned from the scan pose moved
    /// by that much, and the fields are stitched into one surface
    /// (`rats_engine::closed_loop::fields`). Empty (the default): one field, at the scan
    /// pose. `rats run --rig sim --start camera` fills it from the camera's ROI.
    pub fields_mm: Vec<[f64; 2]>,
}

impl OctConfig {
    /// How a surface is extracted from this OCT's scans (`extract_*`).
    pub fn extract_params(&self) -> rats_engine::see::oct::ExtractParams {
        rats_engine::see::oct::ExtractParams::with_filters(self.extract_lateral_smooth, self.extract_median_radius)
    }
}

impl Default for OctConfig {
    fn default() -> Self {
        Self {
            serial_port: "/dev/ttyUSB0".into(),
            baud: 115_200,
            save_dir: "oct-scans".into(),
            capture_timeout_s: 30.0,
            save_timeout_s: 60.0,
            a_scans: 512,
            b_scans: 256,
            depth_px: 512,
            extract_lateral_smooth: 1,
            extract_median_radius: 2,
            fields_mm: Vec::new(),
        }
    }
}

/// Most OCT fields one scan may have (`oct.fields_mm`).
pub const MAX_OCT_FIELDS: usize = 64;

/// Longest wait (timeout, exposure, pause) a rig.toml may set: a day, in seconds.
pub const MAX_WAIT_S: f64 = 86_400.0;

/// The whole `rig.toml`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RigConfig {
    /// Frames and spacing measured by `rats calibrate`.
    pub calibration: Calibration,
    /// The robot controller.
    pub robot: RobotConfig,
    /// The laser's Pi.
    pub laser: LaserConfig,
    /// The OCT scanner.
    pub oct: OctConfig,
}

impl RigConfig {
    /// Parses and validates `rig.toml` text; `source` names the file in errors.
    pub fn from_toml(text: &str, source: &str) -> Result<Self> {
        let cfg: RigConfig = toml::from_str(text).map_err(|e| EngineError::ParseScenario {
            path: source.to_string(),
            message: e.to_string(),
        })?;
        cfg.validate(source)?;
        Ok(cfg)
    }

    /// Reads and validates a `rig.toml`.
    pub fn load(path: &Path) -> Result<Self> {
        let text = rats_engine::input::read_text(path, rats_engine::input::MAX_CONFIG_BYTES, "a rig.toml")?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// The settings as a session log records them: `laser.key` replaced by
    /// `"(set: 64 hex digits, not logged)"`, so a log never carries the laser's key.
    pub fn for_log(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(self).expect("plain data");
        if let Some(k) = v.get_mut("laser").and_then(|l| l.get_mut("key")) {
            *k = serde_json::Value::String("(set: 64 hex digits, not logged)".into());
        }
        v
    }

    /// Writes the file atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = toml::to_string_pretty(self).map_err(|e| EngineError::Array {
            path: path.to_path_buf(),
            message: format!("cannot serialise rig config: {e}"),
        })?;
        let tmp = path.with_extension("toml.tmp");
        let w = |source| EngineError::Write {
            path: path.to_path_buf(),
            source,
        };
        std::fs::write(
            &tmp,
            format!("# RATS rig configuration (see `rats-engine` rig.rs)\n{text}"),
        )
        .map_err(w)?;
        std::fs::rename(&tmp, path).map_err(w)
    }

    /// Checks every value the engine or the hardware module relies on.
    pub fn validate(&self, source: &str) -> Result<()> {
        let c = &self.calibration;
        c.ee_from_oct.validate(source, "calibration.ee_from_oct")?;
        c.oct_from_laser.validate(source, "calibration.oct_from_laser")?;
        c.oct_from_tissue.validate(source, "calibration.oct_from_tissue")?;
        if let Some(t) = &c.ee_from_camera {
            t.validate(source, "calibration.ee_from_camera")?;
        }
        let bad = |field: &str, value: String, reason: &str| EngineError::InvalidField {
            path: source.to_string(),
            field: field.to_string(),
            value,
            reason: reason.to_string(),
        };
        for (f, v) in [
            ("calibration.oct_spacing.x_mm", c.oct_spacing.x_mm),
            ("calibration.oct_spacing.y_mm", c.oct_spacing.y_mm),
            ("calibration.oct_spacing.z_mm", c.oct_spacing.z_mm),
            ("robot.settle_tolerance_mm", self.robot.settle_tolerance_mm),
            ("robot.settle_tolerance_deg", self.robot.settle_tolerance_deg),
            ("robot.move_timeout_s", self.robot.move_timeout_s),
            ("robot.speed_m_s", self.robot.speed_m_s),
            ("robot.accel_m_s2", self.robot.accel_m_s2),
            ("laser.pwm_frequency_hz", self.laser.pwm_frequency_hz),
            ("laser.reply_timeout_s", self.laser.reply_timeout_s),
            ("oct.capture_timeout_s", self.oct.capture_timeout_s),
            ("oct.save_timeout_s", self.oct.save_timeout_s),
            ("robot.rtde_frequency_hz", self.robot.rtde_frequency_hz),
            ("robot.state_timeout_s", self.robot.state_timeout_s),
            ("laser.exposure_s", self.laser.exposure_s),
            ("laser.watchdog_margin_s", self.laser.watchdog_margin_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(f, v.to_string(), "must be a positive finite number"));
            }
        }
        // Durations become `std::time::Duration`s (which hold at most ~5.8e11 years and
        // panic beyond); no wait of the rig is longer than a day.
        for (f, v) in [
            ("robot.move_timeout_s", self.robot.move_timeout_s),
            ("robot.state_timeout_s", self.robot.state_timeout_s),
            ("laser.reply_timeout_s", self.laser.reply_timeout_s),
            ("laser.exposure_s", self.laser.exposure_s),
            ("laser.watchdog_margin_s", self.laser.watchdog_margin_s),
            ("laser.arm_delay_s", self.laser.arm_delay_s),
            ("laser.window_cleaning_pause_s", self.laser.window_cleaning_pause_s),
            ("oct.capture_timeout_s", self.oct.capture_timeout_s),
            ("oct.save_timeout_s", self.oct.save_timeout_s),
        ] {
            if v > MAX_WAIT_S {
                return Err(bad(f, v.to_string(), "must be at most 86400 s (a day)"));
            }
        }
        if let Some(k) = &self.laser.key {
            let t = k.0.trim();
            if t.len() != 64 || !t.chars().all(|c| c.is_ascii_hexdigit()) {
                return Err(bad(
                    "laser.key",
                    format!("({} characters, not shown)", t.len()),
                    "must be 64 hex digits (the laser daemon's 32-byte key)",
                ));
            }
        }
        if !(self.laser.arm_delay_s.is_finite() && self.laser.arm_delay_s >= 0.0) {
            return Err(bad(
                "laser.arm_delay_s",
                self.laser.arm_delay_s.to_string(),
                "must be ≥ 0",
            ));
        }
        let t = self.robot.tilt_max_deg;
        if !(t.is_finite() && (0.0..=10.0).contains(&t)) {
            return Err(bad(
                "robot.tilt_max_deg",
                t.to_string(),
                "must be in [0, 10] degrees (SPEC §2: the total tilt limit keeps the tool clear)",
            ));
        }
        // Upper limits: values past them are typing errors, not a rig (a settle
        // tolerance of metres, an exposure of minutes, the arm at full speed over tissue).
        for (f, v, max, why) in [
            ("laser.exposure_s", self.laser.exposure_s, 10.0, "s"),
            ("laser.watchdog_margin_s", self.laser.watchdog_margin_s, 2.0, "s"),
            ("laser.arm_delay_s", self.laser.arm_delay_s, 2.0, "s"),
            ("laser.reply_timeout_s", self.laser.reply_timeout_s, 10.0, "s"),
            (
                "laser.pwm_frequency_hz",
                self.laser.pwm_frequency_hz,
                290.0,
                "Hz (the Pi refuses more)",
            ),
            ("laser.duty_max_pct", self.laser.duty_max_pct, 100.0, "%"),
            ("robot.settle_tolerance_mm", self.robot.settle_tolerance_mm, 0.5, "mm"),
            (
                "robot.settle_tolerance_deg",
                self.robot.settle_tolerance_deg,
                1.0,
                "degrees",
            ),
            ("robot.speed_m_s", self.robot.speed_m_s, 0.25, "m/s"),
            ("robot.accel_m_s2", self.robot.accel_m_s2, 1.5, "m/s²"),
            ("robot.state_timeout_s", self.robot.state_timeout_s, 2.0, "s"),
            ("robot.move_timeout_s", self.robot.move_timeout_s, 120.0, "s"),
            ("robot.fk_tolerance_mm", self.robot.fk_tolerance_mm, 20.0, "mm"),
            (
                "robot.singularity_margin_deg",
                self.robot.singularity_margin_deg,
                30.0,
                "degrees",
            ),
        ] {
            if !(v.is_finite() && v <= max) {
                return Err(bad(f, v.to_string(), &format!("must be at most {max} {why}")));
            }
        }
        for (f, v) in [
            ("laser.duty_max_pct", self.laser.duty_max_pct),
            ("robot.fk_tolerance_mm", self.robot.fk_tolerance_mm),
            ("robot.singularity_margin_deg", self.robot.singularity_margin_deg),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(f, v.to_string(), "must be a positive finite number"));
            }
        }
        if let Some(v) = self
            .robot
            .tcp_offset
            .iter()
            .chain(self.robot.tool_points_mm.iter().flatten())
            .find(|v| !v.is_finite())
        {
            return Err(bad(
                "robot.tcp_offset",
                v.to_string(),
                "tcp_offset and tool_points_mm must be finite",
            ));
        }
        if self.robot.tool_points_mm.len() > 64 {
            return Err(bad(
                "robot.tool_points_mm",
                self.robot.tool_points_mm.len().to_string(),
                "at most 64 points",
            ));
        }
        let (lo, hi) = (self.robot.workspace_min_mm, self.robot.workspace_max_mm);
        for k in 0..3 {
            if !(lo[k].is_finite() && hi[k].is_finite() && lo[k] < hi[k]) {
                return Err(bad(
                    "robot.workspace_min_mm",
                    format!("{lo:?} (max {hi:?})"),
                    "each min must be finite and below its max",
                ));
            }
        }
        if !(self.laser.window_cleaning_pause_s.is_finite() && self.laser.window_cleaning_pause_s >= 0.0) {
            return Err(bad(
                "laser.window_cleaning_pause_s",
                self.laser.window_cleaning_pause_s.to_string(),
                "must be ≥ 0",
            ));
        }
        if !self.laser.focal_plane_z_mm.is_finite() {
            return Err(bad(
                "laser.focal_plane_z_mm",
                self.laser.focal_plane_z_mm.to_string(),
                "must be finite",
            ));
        }
        if self.robot.rtde_frequency_hz > 500.0 {
            return Err(bad(
                "robot.rtde_frequency_hz",
                self.robot.rtde_frequency_hz.to_string(),
                "the UR5e streams at most 500 Hz",
            ));
        }
        if let Some(v) = self
            .robot
            .scan_joints_deg
            .iter()
            .find(|v| !(v.is_finite() && v.abs() <= 360.0))
        {
            return Err(bad(
                "robot.scan_joints_deg",
                v.to_string(),
                "each joint must be finite and within ±360°",
            ));
        }
        for (f, v) in [
            ("oct.a_scans", self.oct.a_scans),
            ("oct.b_scans", self.oct.b_scans),
            ("oct.depth_px", self.oct.depth_px),
        ] {
            if !(2..=4096).contains(&v) {
                return Err(bad(f, v.to_string(), "must be in [2, 4096]"));
            }
        }
        let voxels = (self.oct.a_scans * self.oct.b_scans) as u64 * self.oct.depth_px as u64;
        if voxels > rats_engine::input::MAX_VOLUME_VOXELS {
            return Err(bad(
                "oct.a_scans",
                format!(
                    "{} × {} × {} = {voxels} voxels",
                    self.oct.a_scans, self.oct.b_scans, self.oct.depth_px
                ),
                &format!(
                    "a_scans × b_scans × depth_px must be at most {} (the volume ceiling)",
                    rats_engine::input::MAX_VOLUME_VOXELS
                ),
            ));
        }
        for (f, v) in [
            ("oct.extract_lateral_smooth", self.oct.extract_lateral_smooth),
            ("oct.extract_median_radius", self.oct.extract_median_radius),
        ] {
            // The median's window is (2r + 1)² A-scans for every A-scan.
            if v > 32 {
                return Err(bad(f, v.to_string(), "must be in [0, 32] A-scans"));
            }
        }
        if self.oct.baud == 0 {
            return Err(bad("oct.baud", "0".into(), "must be positive"));
        }
        if self.oct.fields_mm.len() > MAX_OCT_FIELDS {
            return Err(bad(
                "oct.fields_mm",
                format!("{} fields", self.oct.fields_mm.len()),
                &format!("at most {MAX_OCT_FIELDS} fields a scan"),
            ));
        }
        if let Some(f) = self
            .oct
            .fields_mm
            .iter()
            .find(|f| !f.iter().all(|v| v.is_finite() && v.abs() <= 100.0))
        {
            return Err(bad(
                "oct.fields_mm",
                format!("{f:?}"),
                "each field centre must be finite and within 100 mm of the scan pose's",
            ));
        }
        Ok(())
    }

    /// `ee_from_laser = ee_from_oct · oct_from_laser` (mm).
    pub fn ee_from_laser(&self) -> DAffine3 {
        self.calibration.ee_from_oct.to_affine() * self.calibration.oct_from_laser.to_affine()
    }

    /// `ee_from_tissue = ee_from_oct · oct_from_tissue` (mm).
    pub fn ee_from_tissue(&self) -> DAffine3 {
        self.calibration.ee_from_oct.to_affine() * self.calibration.oct_from_tissue.to_affine()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    #[test]
    fn empty_file_gives_defaults_and_round_trips() {
        let cfg = RigConfig::from_toml("", "rig.toml").unwrap();
        assert_eq!(cfg, RigConfig::default());
        let mut cfg = cfg;
        let a = DAffine3::from_rotation_z(0.3) * DAffine3::from_translation(DVec3::new(1.0, 2.0, 3.0));
        cfg.calibration.ee_from_oct = Transform::from_affine(&a);
        let dir = std::env::temp_dir().join(format!("rats-rig-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("rig.toml");
        cfg.save(&p).unwrap();
        let back = RigConfig::load(&p).unwrap();
        assert!(back.calibration.ee_from_oct.to_affine().abs_diff_eq(a, 1e-12));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn rig_sizes_that_would_fail_an_allocation_are_refused() {
        let e = RigConfig::from_toml("[oct]\na_scans = 4096\nb_scans = 4096\ndepth_px = 4096\n", "r.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("r.toml") && e.contains("68719476736 voxels"), "{e}");
        let e = RigConfig::from_toml("[oct]\nextract_median_radius = 100000\n", "r.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("oct.extract_median_radius") && e.contains("100000"), "{e}");
        let e = RigConfig::from_toml("[oct]\nfields_mm = [[0.0, 0.0], [6.2, 1e9]]\n", "r.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("oct.fields_mm") && e.contains("1000000000"), "{e}");
        let ok = RigConfig::from_toml("[oct]\nfields_mm = [[-3.1, -3.1], [3.1, 3.1]]\n", "r.toml").unwrap();
        assert_eq!(ok.oct.fields_mm, vec![[-3.1, -3.1], [3.1, 3.1]]);
        // A timeout that would not fit a std::time::Duration.
        let e = RigConfig::from_toml("[laser]\nreply_timeout_s = 1e300\n", "r.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("laser.reply_timeout_s") && e.contains("86400"), "{e}");
    }

    #[test]
    fn bad_rig_files_name_the_field() {
        let e = RigConfig::from_toml("[robot]\nspeed = 1\n", "r.toml").unwrap_err();
        assert!(e.to_string().contains("speed"), "{e}");
        let e = RigConfig::from_toml(
            "[calibration.ee_from_oct]\nrotation = [[1,0,0],[0,1,0],[0,0,2]]\ntranslation_mm = [0,0,0]\n",
            "r.toml",
        )
        .unwrap_err();
        assert!(e.to_string().contains("calibration.ee_from_oct"), "{e}");
        let e = RigConfig::from_toml("[robot]\ntilt_max_deg = 120\n", "r.toml").unwrap_err();
        assert!(e.to_string().contains("robot.tilt_max_deg"), "{e}");
    }

    /// The paper's 10° limit is the total tilt; 30° was the default before.
    #[test]
    fn the_tilt_limit_is_at_most_10_degrees_and_10_by_default() {
        assert_eq!(RigConfig::default().robot.tilt_max_deg, 10.0);
        let e = RigConfig::from_toml("[robot]\ntilt_max_deg = 15\n", "r.toml").unwrap_err();
        assert!(
            e.to_string().contains("robot.tilt_max_deg") && e.to_string().contains("10"),
            "{e}"
        );
    }

    /// Values that were only checked to be positive now have ceilings.
    #[test]
    fn exposure_margins_speeds_and_tolerances_have_upper_limits() {
        for (text, field) in [
            ("[laser]\nexposure_s = 60\n", "laser.exposure_s"),
            ("[laser]\nwatchdog_margin_s = 30\n", "laser.watchdog_margin_s"),
            ("[robot]\nspeed_m_s = 1.0\n", "robot.speed_m_s"),
            ("[robot]\nsettle_tolerance_mm = 5\n", "robot.settle_tolerance_mm"),
            ("[laser]\npwm_frequency_hz = 1000\n", "laser.pwm_frequency_hz"),
            ("[laser]\nduty_max_pct = 120\n", "laser.duty_max_pct"),
        ] {
            let e = RigConfig::from_toml(text, "r.toml").unwrap_err().to_string();
            assert!(e.contains(field) && e.contains("at most"), "{text}: {e}");
        }
    }
}
