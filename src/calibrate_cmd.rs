//! `rats calibrate`: the rig's frames (SPEC §8), written into `[calibration]` of a
//! `rig.toml` (loaded first if it exists; only the calibrated fields change).
//!
//! - `rats calibrate hand-eye POSES.json` — Park–Martin `AX = XB`. POSES.json:
//!   ```json
//!   { "sensor": "oct",
//!     "poses": [
//!       { "base_from_ee": { "tcp_pose": [0.40, 0.05, 0.20, 3.14, 0.0, 0.0] },
//!         "dot1_mm": [0.1, -0.2, -1.0], "dot2_mm": [2.9, -0.1, -1.05],
//!         "board_points_mm": [[0, 0, -1.0], [3, 0, -1.05], [0, 3, -0.98]] },
//!       { "base_from_ee": { "rotation": [[1,0,0],[0,1,0],[0,0,1]], "translation_mm": [400, 50, 200] },
//!         "sensor_from_target": { "matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,-100],[0,0,0,1]] } } ] }
//!   ```
//!   `sensor` is `oct` (writes `ee_from_oct`; two-dot boards: +X dot 1 → dot 2, +Z the
//!   board normal given as `normal` or fitted to `board_points_mm`) or `camera` (writes
//!   `ee_from_camera`; give `sensor_from_target`, the checkerboard pose). A pose is
//!   `{rotation, translation_mm}`, a row-major 4×4 `matrix` (mm), or a UR `tcp_pose`
//!   (`actual_TCP_pose`: metres, rotation vector in rad).
//! - `rats calibrate laser CRATERS.csv --focal-z-mm Z` — rows `x,y,z` (mm, OCT frame):
//!   the centre of each calibration crater and the height it was cut at; writes
//!   `oct_from_laser` (origin at the focal point, where the fitted axis crosses z = Z).
//! - `rats calibrate spacing --x PX:MM [--y PX:MM] [--z PX:MM]` — fiducials of known
//!   size: pixel distance and true distance per axis; writes `oct_spacing`.
//! - `rats calibrate simulate` — the whole procedure on synthetic data with the paper's
//!   noise levels, printing the recovered errors (no file written).

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use rand::Rng as _;
use rats_engine::rng::rng_for;
use rats_engine::see::calib::{self, PosesFile};
use rats_engine::see::geometry::Transform;
use rats_hardware::rig_config::RigConfig;
use serde_json::json;
use std::path::{Path, PathBuf};

/// `rats calibrate` arguments.
#[derive(Args)]
pub struct CalibrateArgs {
    #[command(subcommand)]
    action: Action,
}

#[derive(Subcommand)]
enum Action {
    /// Hand–eye calibration (AX = XB) from robot poses and sensor views of a fixed target.
    HandEye {
        /// POSES.json (format in `rats calibrate --help` docs / README).
        poses: PathBuf,
        /// The rig file to update.
        #[arg(long, default_value = "rig.toml")]
        rig: PathBuf,
    },
    /// Laser axis and focal point from crater centres cut at several heights.
    Laser {
        /// CSV of crater centres `x,y,z` (mm, OCT frame).
        craters: PathBuf,
        /// Height of the focal plane in the OCT frame (mm).
        #[arg(long, allow_hyphen_values = true)]
        focal_z_mm: f64,
        /// The rig file to update.
        #[arg(long, default_value = "rig.toml")]
        rig: PathBuf,
    },
    /// OCT voxel spacing from fiducials of known size.
    Spacing {
        /// Lateral x: `PIXELS:MM`.
        #[arg(long)]
        x: Option<String>,
        /// Lateral y (across B-scans): `PIXELS:MM`.
        #[arg(long)]
        y: Option<String>,
        /// Axial: `PIXELS:MM`.
        #[arg(long)]
        z: Option<String>,
        /// The rig file to update.
        #[arg(long, default_value = "rig.toml")]
        rig: PathBuf,
    },
    /// Calibrate synthetic data with the paper's noise levels and report the errors.
    Simulate {
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Verification trials (each a fresh calibration).
        #[arg(long, default_value_t = 20)]
        trials: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

fn load_rig(path: &Path) -> Result<RigConfig> {
    if path.exists() {
        Ok(RigConfig::load(path)?)
    } else {
        Ok(RigConfig::default())
    }
}

fn ratio(s: &Option<String>, axis: &str) -> Result<Option<(f64, f64)>> {
    let Some(s) = s else { return Ok(None) };
    let (a, b) = s
        .split_once(':')
        .with_context(|| format!("--{axis} {s}: expected PIXELS:MM, e.g. 250:3.5"))?;
    let px: f64 = a
        .trim()
        .parse()
        .with_context(|| format!("--{axis} {s}: pixels `{a}` is not a number"))?;
    let mm: f64 = b
        .trim()
        .parse()
        .with_context(|| format!("--{axis} {s}: millimetres `{b}` is not a number"))?;
    Ok(Some((px, mm)))
}

/// Runs `rats calibrate`.
pub fn run(a: CalibrateArgs) -> Result<()> {
    match a.action {
        Action::HandEye { poses, rig } => {
            let src = poses.display().to_string();
            let f = PosesFile::load(&poses)?;
            let he = calib::hand_eye(&f.pairs(&src)?, &src)?;
            let mut cfg = load_rig(&rig)?;
            let t = Transform::from_affine(&he.ee_from_sensor);
            let field = if f.sensor == "camera" {
                cfg.calibration.ee_from_camera = Some(t);
                "ee_from_camera"
            } else {
                cfg.calibration.ee_from_oct = t;
                "ee_from_oct"
            };
            cfg.calibration.notes.push(format!(
                "{field}: Park–Martin from {src} ({} poses, {} motion pairs); residual rotation {:.4} rad, translation {:.3} mm; target origin spread {:.3} mm",
                f.poses.len(),
                he.pairs,
                he.rot_rms_rad,
                he.trans_rms_mm,
                he.target_origin_rms_mm
            ));
            cfg.validate(&rig.display().to_string())?;
            cfg.save(&rig)?;
            println!(
                "{field} written to {}: translation {:?} mm; AX−XB residual {:.4} rad / {:.3} mm; target origin spread {:.3} mm",
                rig.display(),
                t.translation_mm,
                he.rot_rms_rad,
                he.trans_rms_mm,
                he.target_origin_rms_mm
            );
            Ok(())
        }
        Action::Laser {
            craters,
            focal_z_mm,
            rig,
        } => {
            let src = craters.display().to_string();
            let centres = calib::read_centres(&craters)?;
            let l = calib::laser_axis(&centres, focal_z_mm, &src)?;
            let rms = (l.residuals_mm.iter().map(|r| r * r).sum::<f64>() / l.residuals_mm.len() as f64).sqrt();
            let mut cfg = load_rig(&rig)?;
            cfg.calibration.oct_from_laser = Transform::from_affine(&l.oct_from_laser);
            cfg.calibration.focal_z_mm = Some(focal_z_mm);
            cfg.calibration.laser_axis_rms_mm = Some(rms);
            cfg.calibration.notes.push(format!(
                "oct_from_laser: axis fit to {} crater centres from {src}; focal plane z = {focal_z_mm} mm; RMS distance from the axis {rms:.3} mm",
                centres.len()
            ));
            cfg.validate(&rig.display().to_string())?;
            cfg.save(&rig)?;
            println!(
                "oct_from_laser written to {}: focal point {:?} mm, axis {:?}, RMS residual {rms:.3} mm",
                rig.display(),
                l.focal_point_mm.to_array(),
                l.direction.to_array()
            );
            Ok(())
        }
        Action::Spacing { x, y, z, rig } => {
            let (x, y, z) = (ratio(&x, "x")?, ratio(&y, "y")?, ratio(&z, "z")?);
            if x.is_none() && y.is_none() && z.is_none() {
                bail!("rats calibrate spacing: give at least one of --x, --y, --z as PIXELS:MM");
            }
            let mut cfg = load_rig(&rig)?;
            let s = calib::spacing_from_fiducials(x, y, z, cfg.calibration.oct_spacing, "rats calibrate spacing")?;
            cfg.calibration.oct_spacing = s;
            cfg.calibration.notes.push(format!("oct_spacing from fiducials: {s:?}"));
            cfg.validate(&rig.display().to_string())?;
            cfg.save(&rig)?;
            println!("oct_spacing written to {}: {:?}", rig.display(), s);
            Ok(())
        }
        Action::Simulate { seed, trials, json } => simulate(seed, trials, json),
    }
}

/// Synthetic laser calibration and verification with the paper's noise: crater centres
/// found to the OCT's lateral pixel (sd 0.014 mm per axis) in scans each repositioned by
/// N(0.071, 0.009) mm (paper), craters cut at heights −2 … 2 mm; verification aims at a
/// 3 × 3 grid of targets on z = 0 through the fitted axis and measures where the true
/// beam lands, as the paper's four-blob test does.
fn simulate(seed: u64, trials: usize, json_out: bool) -> Result<()> {
    use glam::DVec3;
    let mut errs = Vec::new();
    let mut exact = 0.0f64;
    for t in 0..trials.max(1) {
        let mut rng = rng_for(seed, "calib-sim", t as u64);
        let g = |r: &mut rats_engine::rng::Rng| r.sample::<f64, _>(rand_distr::StandardNormal);
        let dir = DVec3::new(0.03 * g(&mut rng), 0.03 * g(&mut rng), 1.0).normalize();
        let focal = DVec3::new(0.5 * g(&mut rng), 0.5 * g(&mut rng), 0.0);
        let heights = [-2.0, -1.0, 0.0, 1.0, 2.0];
        let noisy = |rng: &mut rats_engine::rng::Rng, p: DVec3| {
            let mag = (0.071 + 0.009 * g(rng)).max(0.0);
            let a = rng.random::<f64>() * std::f64::consts::TAU;
            p + DVec3::new(mag * a.cos() + 0.014 * g(rng), mag * a.sin() + 0.014 * g(rng), 0.0)
        };
        let truth: Vec<DVec3> = heights.iter().map(|&z| focal + dir * (z / dir.z)).collect();
        let l0 = calib::laser_axis(&truth, 0.0, "simulated")?;
        exact = exact
            .max((l0.focal_point_mm - focal).length())
            .max((l0.direction - dir).length());
        let measured: Vec<DVec3> = truth.iter().map(|&p| noisy(&mut rng, p)).collect();
        let l = calib::laser_axis(&measured, 0.0, "simulated")?;
        for i in -1..=1 {
            for j in -1..=1 {
                let target = DVec3::new(i as f64 * 1.5, j as f64 * 1.5, 0.0);
                // Move the beam so the fitted axis passes through the target; where does the
                // true axis (shifted by the same move) hit z = 0?
                let shift = target - l.focal_point_mm;
                let hit = focal + shift;
                let seen = noisy(&mut rng, hit);
                errs.push((seen - target).truncate().length());
            }
        }
    }
    // Hand–eye: 15 robot poses around a fixed two-dot board; the OCT sees the dots to
    // its lateral pixel (0.014 mm per coordinate, 3 mm apart) and the board normal to the
    // matching angle; exact without noise.
    let (he_exact, he_noisy) = {
        use glam::{DAffine3, DQuat};
        let x = DAffine3::from_rotation_translation(
            DQuat::from_euler(glam::EulerRot::XYZ, 0.02, -0.03, 1.57),
            DVec3::new(5.0, -40.0, 120.0),
        );
        let gen = |noise_mm: f64, salt: u64| -> Result<(f64, f64, f64)> {
            let mut rng = rng_for(seed, "calib-sim-handeye", salt);
            let g = |r: &mut rats_engine::rng::Rng| r.sample::<f64, _>(rand_distr::StandardNormal);
            let base_from_board = DAffine3::from_translation(DVec3::new(450.0, 20.0, 0.0));
            let mut poses = Vec::new();
            for _ in 0..15 {
                let axis = DVec3::new(g(&mut rng), g(&mut rng), g(&mut rng)).normalize();
                let e = DAffine3::from_translation(DVec3::new(450.0, 20.0, 130.0))
                    * DAffine3::from_rotation_x(std::f64::consts::PI)
                    * DAffine3::from_rotation_translation(
                        DQuat::from_axis_angle(axis, 0.35 * g(&mut rng)),
                        DVec3::new(15.0 * g(&mut rng), 15.0 * g(&mut rng), 10.0 * g(&mut rng)),
                    );
                let oct_from_board = (e * x).inverse() * base_from_board;
                let d1 = oct_from_board.transform_point3(DVec3::ZERO);
                let d2 = oct_from_board.transform_point3(DVec3::new(3.0, 0.0, 0.0));
                let n = oct_from_board.transform_vector3(DVec3::Z);
                let jit = |r: &mut rats_engine::rng::Rng| DVec3::new(g(r), g(r), g(r)) * noise_mm;
                let nj = n + jit(&mut rng) / 3.0;
                let seen = calib::marker_frame(d1 + jit(&mut rng), d2 + jit(&mut rng), nj, "simulated")?;
                poses.push((e, seen));
            }
            let he = calib::hand_eye(&poses, "simulated")?;
            let dt = (he.ee_from_sensor.translation - x.translation).length();
            let dr = (he.ee_from_sensor.matrix3 - x.matrix3)
                .to_cols_array()
                .iter()
                .fold(0.0f64, |a, v| a.max(v.abs()));
            Ok((dt, dr, he.target_origin_rms_mm))
        };
        (gen(0.0, 0)?, gen(0.014, 1)?)
    };
    let n = errs.len() as f64;
    let m = errs.iter().sum::<f64>() / n;
    let sd = (errs.iter().map(|e| (e - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt();
    if json_out {
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "seed": seed, "trials": trials, "targets": errs.len(),
                "zero_noise_max_error_mm": exact,
                "hand_eye_zero_noise": { "translation_error_mm": he_exact.0, "rotation_max_entry_error": he_exact.1 },
                "hand_eye_noisy": { "translation_error_mm": he_noisy.0, "rotation_max_entry_error": he_noisy.1, "target_origin_rms_mm": he_noisy.2 },
                "laser_to_oct_error_mm": { "mean": m, "sd": sd },
                "paper_mm": { "mean": 0.161, "sd": 0.031 },
            }))?
        );
    } else {
        println!(
            "zero noise: laser focal-point / axis error {exact:.2e}; hand–eye translation {:.2e} mm, rotation {:.2e}",
            he_exact.0, he_exact.1
        );
        println!(
            "hand–eye with 0.014 mm dot noise: translation error {:.3} mm, rotation {:.2e}, board-origin spread {:.3} mm (paper OCT-to-EE reprojection 0.638 mm)",
            he_noisy.0, he_noisy.1, he_noisy.2
        );
        println!(
            "laser-to-OCT error over {} targets ({} calibrations): {m:.3} ± {sd:.3} mm (paper: 0.161 ± 0.031 mm)",
            errs.len(),
            trials
        );
    }
    Ok(())
}
