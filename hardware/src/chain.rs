//! Shot → tool pose through the calibration chain of `rig.toml`, and the checks that
//! refuse a pose before anything moves.
//!
//! Frames (see `rats_engine::rig`): at the scan pose `base_from_ee_scan = FK(scan_joints)`,
//! the tissue frame is `base_from_tissue = base_from_ee_scan · ee_from_oct · oct_from_tissue`.
//! A shot `(x, y, z, tilt_x, tilt_y)` in the tissue frame asks for the laser frame with
//! its origin (the focal point) at the aim point and its +z along `-v` (back along the
//! beam, `v` from SPEC §2); the rotation about the beam is the smallest rotation from the
//! laser's orientation at the scan pose. Then
//! `base_from_ee = base_from_tissue · tissue_from_laser · (ee_from_oct · oct_from_laser)⁻¹`.
//! The robot speaks metres and rotation vectors; this module converts at the boundary.

use crate::error::{HwError, Result};
use crate::kinematics;
use crate::rig_config::RigConfig;
use glam::{DAffine3, DMat3, DQuat, DVec3};

/// A UR pose `[x, y, z (m), rx, ry, rz (rotation vector, rad)]` → affine in **mm**.
pub fn ur_pose_to_affine_mm(p: &[f64; 6]) -> DAffine3 {
    let rot = DQuat::from_scaled_axis(DVec3::new(p[3], p[4], p[5]));
    DAffine3::from_rotation_translation(rot, DVec3::new(p[0], p[1], p[2]) * 1000.0)
}

/// Affine in mm → UR pose (m, rotation vector).
pub fn affine_mm_to_ur_pose(a: &DAffine3) -> [f64; 6] {
    let q = DQuat::from_mat3(&a.matrix3).normalize();
    let v = q.to_scaled_axis();
    let t = a.translation / 1000.0;
    [t.x, t.y, t.z, v.x, v.y, v.z]
}

/// Metres affine → mm affine.
pub fn m_to_mm(a: &DAffine3) -> DAffine3 {
    DAffine3::from_mat3_translation(a.matrix3, a.translation * 1000.0)
}

/// Mm affine → metres affine.
pub fn mm_to_m(a: &DAffine3) -> DAffine3 {
    DAffine3::from_mat3_translation(a.matrix3, a.translation / 1000.0)
}

/// The calibration chain of one rig.
#[derive(Clone, Debug)]
pub struct Chain {
    /// The rig settings.
    pub rig: RigConfig,
    /// Scan-pose joints (rad).
    pub scan_q: [f64; 6],
    /// `base_from_ee` at the scan pose (mm).
    pub base_from_ee_scan: DAffine3,
    /// `base_from_tissue` (mm).
    pub base_from_tissue: DAffine3,
    /// `ee_from_laser` (mm).
    pub ee_from_laser: DAffine3,
    /// Rotation of the laser frame in the tissue frame at the scan pose.
    tissue_from_laser_rot: DMat3,
    /// `ee_from_tcp` (mm): the tool offset rig.toml declares (`robot.tcp_offset`).
    pub ee_from_tcp: DAffine3,
}

/// The most joint motion (any joint, degrees) one move may need: more means another IK
/// branch, or an arm that is not where the session assumes.
pub const MAX_JOINT_STEP_DEG: f64 = 30.0;

/// A checked tool target.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Target {
    /// `base_from_ee` (mm).
    pub base_from_ee: DAffine3,
    /// The TCP pose `movel` is sent, `base_from_ee · ee_from_tcp`, as a UR pose (m,
    /// rotation vector).
    pub ur_pose: [f64; 6],
    /// The IK branch nearest the previous target (rad).
    pub q: [f64; 6],
    /// Beam tilt from the tissue's −z (rad).
    pub tilt_rad: f64,
}

impl Chain {
    /// Builds the chain from a validated rig config.
    pub fn new(rig: &RigConfig) -> Self {
        let scan_q = rig.robot.scan_joints_deg.map(f64::to_radians);
        let base_from_ee_scan = m_to_mm(&kinematics::forward(&scan_q));
        let ee_from_oct = rig.calibration.ee_from_oct.to_affine();
        let base_from_tissue = base_from_ee_scan * ee_from_oct * rig.calibration.oct_from_tissue.to_affine();
        let ee_from_laser = rig.ee_from_laser();
        let tissue_from_laser = base_from_tissue.inverse() * base_from_ee_scan * ee_from_laser;
        Chain {
            rig: rig.clone(),
            scan_q,
            base_from_ee_scan,
            base_from_tissue,
            ee_from_laser,
            tissue_from_laser_rot: tissue_from_laser.matrix3,
            ee_from_tcp: ur_pose_to_affine_mm(&rig.robot.tcp_offset),
        }
    }

    /// The flange pose (mm) of a robot state: `actual_TCP_pose · tcp_offset⁻¹`, with the
    /// controller's own reported offset.
    pub fn flange(&self, s: &crate::rtde::RobotState) -> DAffine3 {
        ur_pose_to_affine_mm(&s.tcp_pose) * ur_pose_to_affine_mm(&s.tcp_offset).inverse()
    }

    /// How far the beam of flange pose `a` is from that of `b` where it matters, at the
    /// focal point: the focal points' distance (mm) and the beams' angle (rad). A 0.1°
    /// flange rotation moves a focal point 150 mm away by 0.26 mm.
    pub fn aim_error(&self, a: &DAffine3, b: &DAffine3) -> (f64, f64) {
        let (fa, fb) = (*a * self.ee_from_laser, *b * self.ee_from_laser);
        let d = (fa.translation - fb.translation).length();
        let c = fa
            .matrix3
            .z_axis
            .normalize()
            .dot(fb.matrix3.z_axis.normalize())
            .clamp(-1.0, 1.0);
        (d, c.acos())
    }

    /// `base_from_ee` (mm) that puts the focal point at `aim_mm` (tissue frame) with the
    /// beam along the direction of tilts `(tilt_x, tilt_y)`.
    pub fn ee_for_shot(&self, aim_mm: [f64; 3], tilt_x_rad: f64, tilt_y_rad: f64) -> DAffine3 {
        let v = rats_engine::model::lti::beam_direction(tilt_x_rad as f32, tilt_y_rad as f32);
        // In f64 for the pose (the f32 helper fixes the convention; recompute exactly).
        let (sx, cx) = tilt_x_rad.sin_cos();
        let (sy, cy) = tilt_y_rad.sin_cos();
        let v64 = DVec3::new(-sy, sx * cy, -cx * cy);
        debug_assert!((v64 - DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64)).length() < 1e-5);
        let z_now = self.tissue_from_laser_rot.z_axis;
        let align = DQuat::from_rotation_arc(z_now.normalize(), -v64);
        let rot = DMat3::from_quat(align) * self.tissue_from_laser_rot;
        let tissue_from_laser = DAffine3::from_mat3_translation(rot, DVec3::from_array(aim_mm));
        self.base_from_tissue * tissue_from_laser * self.ee_from_laser.inverse()
    }

    /// `base_from_ee` (mm) of the scan pose moved by `offset_mm` in the tissue frame's
    /// plane: the pose that scans the OCT field centred that far from the calibrated
    /// scan's (`oct.fields_mm`).
    pub fn base_from_ee_field(&self, offset_mm: [f64; 2]) -> DAffine3 {
        let tissue_from_ee = self.base_from_tissue.inverse() * self.base_from_ee_scan;
        self.base_from_tissue * DAffine3::from_translation(DVec3::new(offset_mm[0], offset_mm[1], 0.0)) * tissue_from_ee
    }

    /// The beam in the tissue frame for a flange pose `base_from_ee` (mm): focal point and
    /// unit direction into the tissue.
    pub fn beam_in_tissue(&self, base_from_ee: &DAffine3) -> (DVec3, DVec3) {
        let tissue_from_laser = self.base_from_tissue.inverse() * *base_from_ee * self.ee_from_laser;
        (
            tissue_from_laser.translation,
            -tissue_from_laser.matrix3.z_axis.normalize(),
        )
    }

    /// Checks a flange pose before anything moves: finite, inside the workspace box, beam
    /// tilt within `robot.tilt_max_deg`, reachable by IK (branch nearest `q_prev`).
    pub fn check(&self, base_from_ee: &DAffine3, q_prev: &[f64; 6], what: &str) -> Result<Target> {
        let t = base_from_ee.translation;
        if !(base_from_ee.matrix3.is_finite() && t.is_finite()) {
            return Err(HwError::Refused(format!(
                "{what}: pose is not finite: {base_from_ee:?}"
            )));
        }
        // The whole tool, not only the flange: the flange, the OCT frame's origin (the
        // tool's tip), the focal point's mount (the laser frame's origin is the focal
        // point, in the tissue: not checked) and every `robot.tool_points_mm`.
        let (lo, hi) = (self.rig.robot.workspace_min_mm, self.rig.robot.workspace_max_mm);
        let oct = self.rig.calibration.ee_from_oct.to_affine().translation;
        let points = [("flange", DVec3::ZERO), ("tool tip (OCT frame origin)", oct)]
            .into_iter()
            .chain(
                self.rig
                    .robot
                    .tool_points_mm
                    .iter()
                    .map(|p| ("robot.tool_points_mm point", DVec3::from_array(*p))),
            );
        for (name, p) in points {
            let w = base_from_ee.transform_point3(p);
            if (0..3).any(|k| w[k] < lo[k] || w[k] > hi[k]) {
                return Err(HwError::Refused(format!(
                    "{what}: {name} at {:.3?} mm is outside the workspace box robot.workspace_min_mm {lo:?} .. workspace_max_mm {hi:?}",
                    w.to_array()
                )));
            }
        }
        let (_, dir) = self.beam_in_tissue(base_from_ee);
        let tilt = dir.dot(-DVec3::Z).clamp(-1.0, 1.0).acos();
        if tilt > self.rig.robot.tilt_max_deg.to_radians() + 1e-9 {
            return Err(HwError::Refused(format!(
                "{what}: beam tilt {:.3}° exceeds robot.tilt_max_deg = {}",
                tilt.to_degrees(),
                self.rig.robot.tilt_max_deg
            )));
        }
        let q = kinematics::inverse_nearest(&mm_to_m(base_from_ee), q_prev).ok_or_else(|| {
            HwError::Refused(format!(
                "{what}: flange pose at {:.3?} mm is unreachable (no UR5e IK solution away from singularities)",
                t.to_array()
            ))
        })?;
        // Away from the wrist (q5 = 0, π) and elbow (q3 = 0, π) singularities, where a
        // small Cartesian step needs large joint motion.
        let margin = self.rig.robot.singularity_margin_deg.to_radians().sin();
        for (name, j) in [("wrist (q5)", q[4]), ("elbow (q3)", q[2])] {
            if j.sin().abs() < margin {
                return Err(HwError::Refused(format!(
                    "{what}: the {name} joint at {:.2}° is within robot.singularity_margin_deg = {}° of a singularity",
                    j.to_degrees(),
                    self.rig.robot.singularity_margin_deg
                )));
            }
        }
        // The branch must be the one the arm is on: a `movel` to a target whose nearest
        // IK solution is far from the current joints would swing the arm (and so would a
        // first move from wherever the arm was left).
        let step = kinematics::joint_distance(&q, q_prev);
        if step > MAX_JOINT_STEP_DEG.to_radians() {
            return Err(HwError::Refused(format!(
                "{what}: the nearest IK solution is {:.1}° of joint motion from the arm's joints {:.3?} (at most {MAX_JOINT_STEP_DEG}°): move the arm to robot.scan_joints_deg first",
                step.to_degrees(),
                q_prev
            )));
        }
        Ok(Target {
            base_from_ee: *base_from_ee,
            ur_pose: affine_mm_to_ur_pose(&(*base_from_ee * self.ee_from_tcp)),
            q,
            tilt_rad: tilt,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rats_engine::see::geometry::Transform;

    fn rig() -> RigConfig {
        let mut r = RigConfig::default();
        r.calibration.ee_from_oct = Transform::from_affine(&DAffine3::from_translation(DVec3::new(0.0, 40.0, 120.0)));
        r.calibration.oct_from_laser = Transform::from_affine(
            &(DAffine3::from_translation(DVec3::new(1.0, -2.0, -5.0)) * DAffine3::from_rotation_x(0.01)),
        );
        r.calibration.oct_from_tissue = Transform::from_affine(&DAffine3::from_translation(DVec3::new(0.0, 0.0, -1.0)));
        r
    }

    #[test]
    fn scan_pose_looks_down_and_is_in_the_default_box() {
        let c = Chain::new(&rig());
        let z = c.base_from_ee_scan.matrix3.z_axis;
        assert!(z.z < -0.99, "flange z at the scan pose: {z:?}");
        c.check(&c.base_from_ee_scan, &c.scan_q, "scan pose").unwrap();
    }

    #[test]
    fn a_shot_pose_puts_the_focal_point_on_the_aim_along_the_beam() {
        let c = Chain::new(&rig());
        for (aim, tx, ty) in [([0.0, 0.0, 0.0], 0.0, 0.0), ([1.5, -2.0, -0.7], 0.1, -0.12)] {
            let ee = c.ee_for_shot(aim, tx, ty);
            let (o, d) = c.beam_in_tissue(&ee);
            assert!((o - DVec3::from_array(aim)).length() < 1e-9, "{o:?}");
            let v = rats_engine::model::lti::beam_direction(tx as f32, ty as f32);
            assert!((d - DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64)).length() < 1e-6);
            let t = c.check(&ee, &c.scan_q, "shot").unwrap();
            let back = ur_pose_to_affine_mm(&t.ur_pose);
            assert!(kinematics::pose_distance(&back, &ee).0 < 1e-9);
            // The IK branch chosen is the one the arm is on: near the scan joints.
            assert!(kinematics::joint_distance(&t.q, &c.scan_q) < 0.2, "{:?}", t.q);
        }
    }

    /// Near the wrist singularity (q5 → 0) a pose is refused, whatever IK finds.
    #[test]
    fn poses_near_a_singularity_are_refused() {
        let mut r = rig();
        let c = Chain::new(&r);
        let mut q = c.scan_q;
        q[4] = 2f64.to_radians();
        let ee = crate::chain::m_to_mm(&kinematics::forward(&q));
        r.robot.workspace_min_mm = [-5000.0; 3];
        r.robot.workspace_max_mm = [5000.0; 3];
        r.robot.tilt_max_deg = 180.0; // past the tilt check, to reach the singularity's
        let c = Chain::new(&r);
        let e = c.check(&ee, &q, "near").unwrap_err().to_string();
        assert!(e.contains("singularity") && e.contains("wrist"), "{e}");
        // 20° from it: accepted.
        q[4] = 20f64.to_radians();
        let ee = crate::chain::m_to_mm(&kinematics::forward(&q));
        c.check(&ee, &q, "clear").unwrap();
    }

    #[test]
    fn bad_poses_are_refused_with_the_reason() {
        let mut r = rig();
        r.robot.tilt_max_deg = 5.0;
        let c = Chain::new(&r);
        let e = c
            .check(&c.ee_for_shot([0.0; 3], 0.15, 0.0), &c.scan_q, "shot 3")
            .unwrap_err();
        assert!(
            e.to_string().contains("tilt") && e.to_string().contains("shot 3"),
            "{e}"
        );
        let far = c.ee_for_shot([900.0, 0.0, 0.0], 0.0, 0.0);
        let e = c.check(&far, &c.scan_q, "shot 4").unwrap_err();
        assert!(e.to_string().contains("workspace"), "{e}");
        let mut r2 = rig();
        r2.robot.workspace_min_mm = [-5000.0; 3];
        r2.robot.workspace_max_mm = [5000.0; 3];
        let c2 = Chain::new(&r2);
        let e = c2
            .check(&c2.ee_for_shot([0.0, 1500.0, 0.0], 0.0, 0.0), &c2.scan_q, "shot 5")
            .unwrap_err();
        assert!(e.to_string().contains("unreachable"), "{e}");
        // The tool: the flange is inside the box, a point of the tool 150 mm further is
        // not (the OCT frame put at the flange, so that only the tool point is outside).
        let mut r3 = rig();
        r3.calibration.ee_from_oct = Transform::IDENTITY;
        let ee = Chain::new(&r3).ee_for_shot([0.0; 3], 0.0, 0.0);
        let tip = ee.transform_point3(DVec3::new(0.0, 0.0, 150.0));
        let (flange, mid) = (ee.translation, (ee.translation.z + tip.z) / 2.0);
        assert!((flange.z - tip.z).abs() > 100.0, "the tool points down or up");
        r3.robot.workspace_min_mm = [-5000.0, -5000.0, if tip.z < flange.z { mid } else { -5000.0 }];
        r3.robot.workspace_max_mm = [5000.0, 5000.0, if tip.z < flange.z { 5000.0 } else { mid }];
        let c3 = Chain::new(&r3);
        c3.check(&ee, &c3.scan_q, "flange only").unwrap();
        r3.robot.tool_points_mm = vec![[0.0, 0.0, 150.0]];
        let c3 = Chain::new(&r3);
        let e = c3.check(&ee, &c3.scan_q, "shot 7").unwrap_err().to_string();
        assert!(e.contains("tool_points_mm") && e.contains("workspace"), "{e}");
        // An arm far from the plan's joints (another posture): refused, not swung.
        let far_q = [1.2, -1.0, 1.0, -1.5, -1.57, 0.0];
        let e = c
            .check(&c.ee_for_shot([0.0; 3], 0.0, 0.0), &far_q, "shot 8")
            .unwrap_err();
        assert!(e.to_string().contains("joint motion"), "{e}");
        let nan = c.ee_for_shot([f64::NAN, 0.0, 0.0], 0.0, 0.0);
        assert!(c
            .check(&nan, &c.scan_q, "shot 6")
            .unwrap_err()
            .to_string()
            .contains("not finite"));
    }
}
