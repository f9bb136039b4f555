//! The shot: the one word for "fire the laser here, like this" shared by the planner, the
//! plant, plan files, the session log and the rig's executor.
//!
//! A shot (SPEC §2) aims the beam at the surface point `(x_mm, y_mm, z_mm)` of the tissue
//! frame, tilted from vertical by `tilt_x_rad` and `tilt_y_rad`, and fires for the laser's
//! exposure at `duty_pct`. What that delivers in joules depends on the laser (Table I and
//! the exposure), so the energy is [`crate::model::lti::Laser::energy_j`] of the shot, not a field
//! that could disagree with the duty cycle. The kernels take a shot in their own form
//! ([`crate::model::kernels::KernelShot`]: aim, beam direction, energy, crater radius); that
//! conversion happens at the kernel boundary only.
//!
//! This module is a leaf: it imports nothing from the crate.

use serde::{Deserialize, Serialize};

/// The largest angle between the beam and the vertical (rad): SPEC §2's 10° of total
/// tilt, `acos(cos tx · cos ty) ≤ 10°`.
pub const TILT_MAX_RAD: f64 = 10.0 * std::f64::consts::PI / 180.0;

/// One laser shot in the tissue frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shot {
    /// Aim point x (mm).
    pub x_mm: f64,
    /// Aim point y (mm).
    pub y_mm: f64,
    /// Aim point height: the surface the planner expected there (mm).
    pub z_mm: f64,
    /// Tilt about the x axis (rad).
    pub tilt_x_rad: f64,
    /// Tilt about the y axis (rad).
    pub tilt_y_rad: f64,
    /// Duty cycle of the PWM gating the laser (%, Table I).
    pub duty_pct: f64,
}

impl Shot {
    /// The angle between the beam and the vertical (rad), `acos(cos tx · cos ty)`.
    pub fn tilt_rad(&self) -> f64 {
        (self.tilt_x_rad.cos() * self.tilt_y_rad.cos()).clamp(-1.0, 1.0).acos()
    }

    /// The unit beam direction into the tissue (SPEC §2):
    /// `v = (-sin ty, sin tx cos ty, -cos tx cos ty)`.
    pub fn beam_direction(&self) -> [f64; 3] {
        let (sx, cx) = self.tilt_x_rad.sin_cos();
        let (sy, cy) = self.tilt_y_rad.sin_cos();
        [-sy, sx * cy, -cx * cy]
    }

    /// The aim point `[x, y, z]` (mm).
    pub fn aim_mm(&self) -> [f64; 3] {
        [self.x_mm, self.y_mm, self.z_mm]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shot(tx: f64, ty: f64) -> Shot {
        Shot {
            x_mm: 0.0,
            y_mm: 0.0,
            z_mm: 0.0,
            tilt_x_rad: tx,
            tilt_y_rad: ty,
            duty_pct: 50.0,
        }
    }

    #[test]
    fn total_tilt_combines_both_axes() {
        assert_eq!(shot(0.0, 0.0).tilt_rad(), 0.0);
        let t = 10f64.to_radians();
        assert!((shot(t, 0.0).tilt_rad() - t).abs() < 1e-12);
        // Two 10° axes make 14.1° from vertical: over the limit.
        let both = shot(t, t).tilt_rad();
        assert!(
            (both.to_degrees() - 14.106).abs() < 1e-3 && both > TILT_MAX_RAD,
            "{both}"
        );
    }

    #[test]
    fn beam_direction_is_a_unit_vector_into_the_tissue() {
        let v = shot(0.1, -0.15).beam_direction();
        assert!((v.iter().map(|c| c * c).sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(v[2] < 0.0);
        // Its angle from the downward vertical is the total tilt.
        assert!((v[2].abs().acos() - shot(0.1, -0.15).tilt_rad()).abs() < 1e-12);
    }
}
