//! Rig calibration (SPEC §8, paper §II-B): hand–eye `AX = XB` (Park–Martin), the two-dot
//! marker frame, the laser axis and focal point from crater centres, and OCT pixel
//! spacing from fiducials of known size.
//!
//! Hand–eye convention (eye in hand): for every pose `i` the robot reports
//! `base_from_ee_i` and the sensor sees the fixed target as `sensor_from_target_i`. Then
//! `base_from_ee_i · X · sensor_from_target_i` is constant, `X = ee_from_sensor`, and for
//! every pair `i < j`: `A X = X B` with `A = base_from_ee_j⁻¹ base_from_ee_i` and
//! `B = sensor_from_target_j sensor_from_target_i⁻¹`.
//!
//! Park–Martin: `R_X = (MᵀM)^{-1/2} Mᵀ`, `M = Σ β_k α_kᵀ` over the pairs' rotation logs
//! `α = log R_A`, `β = log R_B`; then `t_X` from the stacked `(R_A − I) t_X = R_X t_B − t_A`
//! by least squares. It needs at least two motions about non-parallel axes: fewer poses,
//! or (near-)parallel rotation axes (`MᵀM` rank-deficient), are errors.

use crate::error::{EngineError, Result};
use crate::see::geometry::{OctSpacing, Transform};
use glam::{DAffine3, DMat3, DQuat, DVec3};
use nalgebra::{DMatrix, DVector, Matrix3, SymmetricEigen};
use serde::{Deserialize, Serialize};
use std::path::Path;

fn degenerate(source: &str, field: &str, value: impl std::fmt::Display, reason: &str) -> EngineError {
    EngineError::InvalidField {
        path: source.to_string(),
        field: field.to_string(),
        value: value.to_string(),
        reason: reason.to_string(),
    }
}

fn to_na(m: &DMat3) -> Matrix3<f64> {
    Matrix3::from_fn(|i, j| m.col(j)[i])
}
fn from_na(m: &Matrix3<f64>) -> DMat3 {
    DMat3::from_cols(
        DVec3::new(m[(0, 0)], m[(1, 0)], m[(2, 0)]),
        DVec3::new(m[(0, 1)], m[(1, 1)], m[(2, 1)]),
        DVec3::new(m[(0, 2)], m[(1, 2)], m[(2, 2)]),
    )
}

/// Rotation log (axis · angle).
fn rot_log(m: &DMat3) -> DVec3 {
    let q = DQuat::from_mat3(m).normalize();
    let (axis, angle) = q.to_axis_angle();
    let angle = if angle > std::f64::consts::PI {
        angle - std::f64::consts::TAU
    } else {
        angle
    };
    axis * angle
}

/// Result of a hand–eye solve.
#[derive(Clone, Debug)]
pub struct HandEye {
    /// `X = ee_from_sensor`.
    pub ee_from_sensor: DAffine3,
    /// Motion pairs used.
    pub pairs: usize,
    /// RMS rotation residual of `A X` vs `X B` over the pairs (rad).
    pub rot_rms_rad: f64,
    /// RMS translation residual (mm).
    pub trans_rms_mm: f64,
    /// Spread of the target's position in the base frame over the poses (RMS about the
    /// mean, mm): the reprojection error of the origin.
    pub target_origin_rms_mm: f64,
}

/// Park–Martin hand–eye calibration from `(base_from_ee, sensor_from_target)` poses.
/// `source` names the input in errors.
pub fn hand_eye(poses: &[(DAffine3, DAffine3)], source: &str) -> Result<HandEye> {
    if poses.len() < 3 {
        return Err(degenerate(
            source,
            "poses",
            format!("{} pose(s)", poses.len()),
            "hand–eye calibration needs at least 3 poses (two motions about non-parallel axes)",
        ));
    }
    let mut ab = Vec::new();
    for i in 0..poses.len() {
        for j in i + 1..poses.len() {
            let a = poses[j].0.inverse() * poses[i].0;
            let b = poses[j].1 * poses[i].1.inverse();
            ab.push((a, b));
        }
    }
    let mut m = Matrix3::<f64>::zeros();
    for (a, b) in &ab {
        let (al, be) = (rot_log(&a.matrix3), rot_log(&b.matrix3));
        m += Matrix3::new(
            be.x * al.x,
            be.x * al.y,
            be.x * al.z,
            be.y * al.x,
            be.y * al.y,
            be.y * al.z,
            be.z * al.x,
            be.z * al.y,
            be.z * al.z,
        );
    }
    let mtm = m.transpose() * m;
    let eig = SymmetricEigen::new(mtm);
    let (lo, hi) = eig
        .eigenvalues
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(l, h), &v| (l.min(v), h.max(v)));
    if !(hi > 1e-12 && lo / hi > 1e-8) {
        return Err(degenerate(
            source,
            "poses (rotations)",
            format!("eigenvalues of MᵀM {:.3e} … {:.3e}", lo, hi),
            "degenerate motions: the rotation axes are (nearly) parallel or the robot barely rotated; \
             add poses rotated about a different axis",
        ));
    }
    let inv_sqrt = eig.eigenvectors
        * Matrix3::from_diagonal(&eig.eigenvalues.map(|v| 1.0 / v.sqrt()))
        * eig.eigenvectors.transpose();
    let rx_na = inv_sqrt * m.transpose();
    let rx = from_na(&rx_na);
    if rx.determinant() < 0.0 {
        return Err(degenerate(
            source,
            "poses",
            "det R_X < 0",
            "the motions do not determine a rotation",
        ));
    }
    // Translation: stack (R_A − I) t = R_X t_B − t_A.
    let n = ab.len();
    let mut c = DMatrix::<f64>::zeros(3 * n, 3);
    let mut d = DVector::<f64>::zeros(3 * n);
    for (k, (a, b)) in ab.iter().enumerate() {
        let ra = to_na(&a.matrix3) - Matrix3::identity();
        let rhs = rx * b.translation - a.translation;
        for r in 0..3 {
            for col in 0..3 {
                c[(3 * k + r, col)] = ra[(r, col)];
            }
            d[3 * k + r] = rhs[r];
        }
    }
    let svd = c.svd(true, true);
    let t = svd
        .solve(&d, 1e-12)
        .map_err(|e| degenerate(source, "poses (translations)", e, "cannot solve for the translation"))?;
    let x = DAffine3::from_mat3_translation(rx, DVec3::new(t[0], t[1], t[2]));
    let (mut sr, mut st) = (0.0, 0.0);
    for (a, b) in &ab {
        let l = *a * x;
        let r = x * *b;
        sr += rot_log(&(l.matrix3 * r.matrix3.transpose())).length_squared();
        st += (l.translation - r.translation).length_squared();
    }
    let origins: Vec<DVec3> = poses.iter().map(|(e, s)| (*e * x * *s).translation).collect();
    let mean = origins.iter().fold(DVec3::ZERO, |a, o| a + *o) / origins.len() as f64;
    let spread = (origins.iter().map(|o| (*o - mean).length_squared()).sum::<f64>() / origins.len() as f64).sqrt();
    Ok(HandEye {
        ee_from_sensor: x,
        pairs: n,
        rot_rms_rad: (sr / n as f64).sqrt(),
        trans_rms_mm: (st / n as f64).sqrt(),
        target_origin_rms_mm: spread,
    })
}

/// The two-dot marker frame in the OCT frame (paper §II-B): origin at dot 1, +X from dot 1
/// to dot 2 (made orthogonal to the normal), +Z the board normal, +Y = Z × X.
pub fn marker_frame(dot1_mm: DVec3, dot2_mm: DVec3, normal: DVec3, source: &str) -> Result<DAffine3> {
    let z = normal.normalize_or_zero();
    if z == DVec3::ZERO || !z.is_finite() {
        return Err(degenerate(
            source,
            "normal",
            format!("{normal:?}"),
            "the board normal must be a non-zero vector",
        ));
    }
    let d = dot2_mm - dot1_mm;
    let x = (d - z * d.dot(z)).normalize_or_zero();
    if x == DVec3::ZERO || d.length() < 1e-6 {
        return Err(degenerate(
            source,
            "dot2_mm",
            format!("{dot2_mm:?} (dot1 {dot1_mm:?})"),
            "the two dots coincide, or their line is parallel to the normal",
        ));
    }
    let y = z.cross(x);
    Ok(DAffine3::from_mat3_translation(DMat3::from_cols(x, y, z), dot1_mm))
}

/// Board normal from points on the board: the least-variance direction, oriented to +z.
pub fn plane_normal(points: &[DVec3]) -> Option<DVec3> {
    if points.len() < 3 {
        return None;
    }
    let c = points.iter().fold(DVec3::ZERO, |a, p| a + *p) / points.len() as f64;
    let mut cov = Matrix3::<f64>::zeros();
    for p in points {
        let d = *p - c;
        let v = nalgebra::Vector3::new(d.x, d.y, d.z);
        cov += v * v.transpose();
    }
    let e = SymmetricEigen::new(cov);
    let k = (0..3).min_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]))?;
    let v = e.eigenvectors.column(k);
    let n = DVec3::new(v[0], v[1], v[2]);
    Some(if n.z < 0.0 { -n } else { n })
}

/// The laser axis and focal point from crater centres.
#[derive(Clone, Debug)]
pub struct LaserAxis {
    /// `oct_from_laser`: origin at the focal point, +z back along the beam (towards the
    /// laser, up), +x the OCT's x made orthogonal, +y = z × x.
    pub oct_from_laser: DAffine3,
    /// Unit axis direction (pointing up, towards the laser).
    pub direction: DVec3,
    /// Focal point (mm, OCT frame).
    pub focal_point_mm: DVec3,
    /// Distance of each centre from the fitted line (mm).
    pub residuals_mm: Vec<f64>,
}

/// Fits the laser axis (3-D line of best fit, principal direction) through crater centres
/// `(x_i, y_i, z_i)` and takes the focal point where it crosses `z = focal_z_mm`.
pub fn laser_axis(centres: &[DVec3], focal_z_mm: f64, source: &str) -> Result<LaserAxis> {
    if centres.len() < 2 {
        return Err(degenerate(
            source,
            "craters",
            format!("{} crater(s)", centres.len()),
            "the laser axis needs crater centres at two or more heights",
        ));
    }
    if let Some((i, c)) = centres.iter().enumerate().find(|(_, c)| !c.is_finite()) {
        return Err(degenerate(
            source,
            &format!("crater {i}"),
            format!("{c:?}"),
            "coordinates must be finite",
        ));
    }
    let n = centres.len() as f64;
    let c = centres.iter().fold(DVec3::ZERO, |a, p| a + *p) / n;
    let mut cov = Matrix3::<f64>::zeros();
    for p in centres {
        let d = *p - c;
        let v = nalgebra::Vector3::new(d.x, d.y, d.z);
        cov += v * v.transpose();
    }
    let e = SymmetricEigen::new(cov);
    let k = (0..3)
        .max_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]))
        .unwrap_or(2);
    let v = e.eigenvectors.column(k);
    let mut dir = DVec3::new(v[0], v[1], v[2]).normalize_or_zero();
    if dir.z < 0.0 {
        dir = -dir;
    }
    let z_span = centres.iter().map(|p| p.z).fold(f64::NEG_INFINITY, f64::max)
        - centres.iter().map(|p| p.z).fold(f64::INFINITY, f64::min);
    if z_span < 1e-6 || dir.z.abs() < 0.1 {
        return Err(degenerate(
            source,
            "craters (z)",
            format!("heights span {z_span:.3e} mm"),
            "the craters must be cut at different heights along the OCT axis (and the laser cannot be more than ~84° from it)",
        ));
    }
    if !focal_z_mm.is_finite() {
        return Err(degenerate(source, "focal_z_mm", focal_z_mm, "must be finite"));
    }
    let focal = c + dir * ((focal_z_mm - c.z) / dir.z);
    let x = (DVec3::X - dir * dir.x).normalize();
    let y = dir.cross(x);
    let residuals_mm = centres
        .iter()
        .map(|p| {
            let d = *p - c;
            (d - dir * d.dot(dir)).length()
        })
        .collect();
    Ok(LaserAxis {
        oct_from_laser: DAffine3::from_mat3_translation(DMat3::from_cols(x, y, dir), focal),
        direction: dir,
        focal_point_mm: focal,
        residuals_mm,
    })
}

/// OCT voxel spacing from fiducials of known size: per axis, `(pixels, millimetres)` of
/// one measured separation; an axis without a measurement keeps `current`'s value.
pub fn spacing_from_fiducials(
    x: Option<(f64, f64)>,
    y: Option<(f64, f64)>,
    z: Option<(f64, f64)>,
    current: OctSpacing,
    source: &str,
) -> Result<OctSpacing> {
    let one = |axis: &str, m: Option<(f64, f64)>, cur: f64| -> Result<f64> {
        match m {
            None => Ok(cur),
            Some((px, mm)) if px.is_finite() && mm.is_finite() && px > 0.0 && mm > 0.0 => Ok(mm / px),
            Some((px, mm)) => Err(degenerate(
                source,
                &format!("fiducial {axis}"),
                format!("{px} px : {mm} mm"),
                "both the pixel distance and the known size must be positive",
            )),
        }
    };
    Ok(OctSpacing {
        x_mm: one("x", x, current.x_mm)?,
        y_mm: one("y", y, current.y_mm)?,
        z_mm: one("z", z, current.z_mm)?,
    })
}

/// A transform as a JSON pose: either `{"rotation": [[..]], "translation_mm": [..]}`, a
/// row-major 4×4 `"matrix"` (mm), or a UR `"tcp_pose": [x, y, z, rx, ry, rz]` (metres and
/// rotation vector in radians, as `actual_TCP_pose` reports it).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PoseJson {
    /// Rotation rows and translation (mm).
    Rt {
        /// Rotation matrix, row by row.
        rotation: [[f64; 3]; 3],
        /// Translation (mm).
        translation_mm: [f64; 3],
    },
    /// Homogeneous matrix, row-major, translation in mm.
    Matrix {
        /// The 4×4 matrix.
        matrix: [[f64; 4]; 4],
    },
    /// UR pose: metres and rotation vector (rad).
    Tcp {
        /// `[x, y, z, rx, ry, rz]`.
        tcp_pose: [f64; 6],
    },
}

impl PoseJson {
    /// As an affine in mm, validated (`field` names it in errors).
    pub fn to_affine(&self, source: &str, field: &str) -> Result<DAffine3> {
        let t = match self {
            PoseJson::Rt {
                rotation,
                translation_mm,
            } => Transform {
                rotation: *rotation,
                translation_mm: *translation_mm,
            },
            PoseJson::Matrix { matrix: m } => Transform {
                rotation: [
                    [m[0][0], m[0][1], m[0][2]],
                    [m[1][0], m[1][1], m[1][2]],
                    [m[2][0], m[2][1], m[2][2]],
                ],
                translation_mm: [m[0][3], m[1][3], m[2][3]],
            },
            PoseJson::Tcp { tcp_pose: p } => {
                if p.iter().any(|v| !v.is_finite()) {
                    return Err(degenerate(source, field, format!("{p:?}"), "must be finite"));
                }
                let rv = DVec3::new(p[3], p[4], p[5]);
                let q = if rv.length() > 0.0 {
                    DQuat::from_axis_angle(rv.normalize(), rv.length())
                } else {
                    DQuat::IDENTITY
                };
                Transform::from_affine(&DAffine3::from_rotation_translation(
                    q,
                    DVec3::new(p[0], p[1], p[2]) * 1000.0,
                ))
            }
        };
        t.validate(source, field)?;
        Ok(t.to_affine())
    }
}

/// What the sensor saw at one pose: the target's pose directly, or the two dots of the
/// marker board (with the board normal, or points on the board to fit it).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(untagged)]
pub enum SensorJson {
    /// The target's pose in the sensor frame.
    Pose {
        /// `sensor_from_target`.
        sensor_from_target: PoseJson,
    },
    /// Two-dot marker board seen by the OCT.
    Dots {
        /// Dot 1 (mm, OCT frame).
        dot1_mm: [f64; 3],
        /// Dot 2 (mm, OCT frame).
        dot2_mm: [f64; 3],
        /// Board normal (any length), or …
        #[serde(default)]
        normal: Option<[f64; 3]>,
        /// … points on the board (mm) to fit it.
        #[serde(default)]
        board_points_mm: Vec<[f64; 3]>,
    },
}

/// One pose of `POSES.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PoseEntry {
    /// The robot's flange pose.
    pub base_from_ee: PoseJson,
    /// What the sensor saw.
    #[serde(flatten)]
    pub sensor: SensorJson,
}

/// `POSES.json`: `{"sensor": "oct" | "camera", "poses": [...]}`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PosesFile {
    /// Which transform this calibrates: `oct` → `ee_from_oct`, `camera` → `ee_from_camera`.
    #[serde(default = "default_sensor")]
    pub sensor: String,
    /// The poses.
    pub poses: Vec<PoseEntry>,
}
fn default_sensor() -> String {
    "oct".into()
}

impl PosesFile {
    /// Reads and parses `POSES.json`.
    pub fn load(path: &Path) -> Result<Self> {
        let text = crate::input::read_text(path, crate::input::MAX_CONFIG_BYTES, "a poses.json")?;
        let f: PosesFile = serde_json::from_str(&text).map_err(|e| EngineError::ParseScenario {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        if f.sensor != "oct" && f.sensor != "camera" {
            return Err(degenerate(
                &path.display().to_string(),
                "sensor",
                &f.sensor,
                "must be \"oct\" or \"camera\"",
            ));
        }
        Ok(f)
    }

    /// The `(base_from_ee, sensor_from_target)` pairs.
    pub fn pairs(&self, source: &str) -> Result<Vec<(DAffine3, DAffine3)>> {
        self.poses
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let e = p.base_from_ee.to_affine(source, &format!("poses[{i}].base_from_ee"))?;
                let s = match &p.sensor {
                    SensorJson::Pose { sensor_from_target } => {
                        sensor_from_target.to_affine(source, &format!("poses[{i}].sensor_from_target"))?
                    }
                    SensorJson::Dots {
                        dot1_mm,
                        dot2_mm,
                        normal,
                        board_points_mm,
                    } => {
                        let n = match normal {
                            Some(n) => DVec3::from_array(*n),
                            None => {
                                let pts: Vec<DVec3> = board_points_mm.iter().map(|p| DVec3::from_array(*p)).collect();
                                plane_normal(&pts).ok_or_else(|| {
                                    degenerate(
                                        source,
                                        &format!("poses[{i}].board_points_mm"),
                                        format!("{} points", pts.len()),
                                        "give `normal` or at least 3 board points",
                                    )
                                })?
                            }
                        };
                        marker_frame(
                            DVec3::from_array(*dot1_mm),
                            DVec3::from_array(*dot2_mm),
                            n,
                            &format!("{source}: poses[{i}]"),
                        )?
                    }
                };
                Ok((e, s))
            })
            .collect()
    }
}

/// Reads crater centres for the laser calibration: CSV rows `x,y,z` (mm, OCT frame; a
/// header and `#` comments allowed).
pub fn read_centres(path: &Path) -> Result<Vec<DVec3>> {
    Ok(crate::see::fit::read_cloud(path)?
        .into_iter()
        .map(DVec3::from_array)
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::rng_for;
    use rand::Rng as _;
    use rand_distr::StandardNormal;

    fn rand_pose(rng: &mut crate::rng::Rng, rot: f64, trans: f64) -> DAffine3 {
        let axis = DVec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        )
        .normalize();
        DAffine3::from_rotation_translation(
            DQuat::from_axis_angle(axis, rng.random_range(-rot..rot)),
            DVec3::new(
                rng.random_range(-trans..trans),
                rng.random_range(-trans..trans),
                rng.random_range(-trans..trans),
            ),
        )
    }

    /// Synthetic poses: robot poses around a target, the sensor's view of it through the
    /// true `X`, with optional noise (rad, mm) on the sensor's view.
    pub(crate) fn synth(x: DAffine3, n: usize, noise_rad: f64, noise_mm: f64, seed: u64) -> Vec<(DAffine3, DAffine3)> {
        let mut rng = rng_for(seed, "handeye", 0);
        let base_from_target = DAffine3::from_translation(DVec3::new(400.0, 50.0, 0.0));
        (0..n)
            .map(|_| {
                let e = DAffine3::from_translation(DVec3::new(400.0, 50.0, 200.0))
                    * DAffine3::from_rotation_x(std::f64::consts::PI)
                    * rand_pose(&mut rng, 0.5, 40.0);
                let mut s = (e * x).inverse() * base_from_target;
                if noise_rad > 0.0 || noise_mm > 0.0 {
                    let g = |r: &mut crate::rng::Rng| r.sample::<f64, _>(StandardNormal);
                    let w = DVec3::new(g(&mut rng), g(&mut rng), g(&mut rng)) * noise_rad;
                    let q = if w.length() > 0.0 {
                        DQuat::from_axis_angle(w.normalize(), w.length())
                    } else {
                        DQuat::IDENTITY
                    };
                    let t = DVec3::new(g(&mut rng), g(&mut rng), g(&mut rng)) * noise_mm;
                    s = DAffine3::from_rotation_translation(q, t) * s;
                }
                (e, s)
            })
            .collect()
    }

    fn x_true() -> DAffine3 {
        DAffine3::from_rotation_translation(
            DQuat::from_euler(glam::EulerRot::XYZ, 0.1, -0.2, 1.3),
            DVec3::new(12.0, -30.0, 95.0),
        )
    }

    #[test]
    fn hand_eye_is_exact_without_noise_and_close_with_it() {
        let x = x_true();
        let he = hand_eye(&synth(x, 8, 0.0, 0.0, 1), "poses.json").unwrap();
        let d = he.ee_from_sensor;
        assert!(
            (d.matrix3 - x.matrix3).to_cols_array().iter().all(|v| v.abs() < 1e-6),
            "{d:?}"
        );
        assert!((d.translation - x.translation).length() < 1e-6);
        assert!(he.target_origin_rms_mm < 1e-6);
        // With OCT-marker-level noise the estimate stays within a fraction of a mm.
        let he = hand_eye(&synth(x, 60, 0.005, 0.1, 2), "poses.json").unwrap();
        assert!(
            (he.ee_from_sensor.translation - x.translation).length() < 1.5,
            "{:?}",
            he.ee_from_sensor.translation
        );
        let rot_err = rot_log(&(he.ee_from_sensor.matrix3 * x.matrix3.transpose())).length();
        assert!(
            rot_err < 0.01,
            "rotation error {rot_err} rad, translation {:?}",
            he.ee_from_sensor.translation - x.translation
        );
    }

    #[test]
    fn too_few_poses_and_parallel_rotations_are_errors() {
        let x = x_true();
        let e = hand_eye(&synth(x, 2, 0.0, 0.0, 1), "p.json").unwrap_err().to_string();
        assert!(e.contains("p.json") && e.contains("at least 3"), "{e}");
        // Every motion about the same axis (z): X's translation along it is unobservable.
        let base_from_target = DAffine3::from_translation(DVec3::new(400.0, 0.0, 0.0));
        let poses: Vec<_> = (0..5)
            .map(|k| {
                let e = DAffine3::from_translation(DVec3::new(k as f64 * 10.0, 0.0, 200.0))
                    * DAffine3::from_rotation_z(0.3 * k as f64);
                (e, (e * x).inverse() * base_from_target)
            })
            .collect();
        let e = hand_eye(&poses, "p.json").unwrap_err().to_string();
        assert!(e.contains("parallel"), "{e}");
    }

    #[test]
    fn marker_frame_follows_the_paper() {
        let f = marker_frame(
            DVec3::new(1.0, 2.0, 3.0),
            DVec3::new(1.0, 5.0, 3.0),
            DVec3::new(0.0, 0.0, 2.0),
            "m",
        )
        .unwrap();
        assert!((f.matrix3.x_axis - DVec3::Y).length() < 1e-12);
        assert!((f.matrix3.z_axis - DVec3::Z).length() < 1e-12);
        assert!((f.matrix3.y_axis - DVec3::new(-1.0, 0.0, 0.0)).length() < 1e-12);
        assert_eq!(f.translation, DVec3::new(1.0, 2.0, 3.0));
        let e = marker_frame(DVec3::ZERO, DVec3::ZERO, DVec3::Z, "m.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("coincide"), "{e}");
        let n = plane_normal(&[
            DVec3::new(0.0, 0.0, 1.0),
            DVec3::new(1.0, 0.0, 1.0),
            DVec3::new(0.0, 1.0, 1.0),
            DVec3::new(1.0, 1.0, 1.0),
        ])
        .unwrap();
        assert!((n - DVec3::Z).length() < 1e-9);
    }

    #[test]
    fn laser_axis_is_exact_without_noise_and_rejects_one_height() {
        let dir = DVec3::new(0.05, -0.03, 1.0).normalize();
        let focal = DVec3::new(0.3, -0.2, -1.0);
        let centres: Vec<DVec3> = [-1.0, 0.0, 1.5, 3.0].iter().map(|&s| focal + dir * s).collect();
        let l = laser_axis(&centres, -1.0, "c.csv").unwrap();
        assert!((l.direction - dir).length() < 1e-9 && (l.focal_point_mm - focal).length() < 1e-9);
        assert!((l.oct_from_laser.matrix3.z_axis - dir).length() < 1e-9);
        assert!(l.residuals_mm.iter().all(|r| *r < 1e-9));
        let flat: Vec<DVec3> = (0..4).map(|k| DVec3::new(k as f64, 0.0, 0.5)).collect();
        let e = laser_axis(&flat, 0.0, "c.csv").unwrap_err().to_string();
        assert!(e.contains("different heights"), "{e}");
        let e = laser_axis(&centres[..1], 0.0, "c.csv").unwrap_err().to_string();
        assert!(e.contains("two or more"), "{e}");
    }

    #[test]
    fn spacing_from_fiducials_divides_and_checks() {
        let s = spacing_from_fiducials(
            Some((250.0, 3.5)),
            None,
            Some((100.0, 1.459)),
            OctSpacing::default(),
            "f",
        )
        .unwrap();
        assert!((s.x_mm - 0.014).abs() < 1e-12 && (s.z_mm - 0.01459).abs() < 1e-12 && s.y_mm == 0.028);
        assert!(spacing_from_fiducials(Some((0.0, 1.0)), None, None, OctSpacing::default(), "f").is_err());
    }
}
