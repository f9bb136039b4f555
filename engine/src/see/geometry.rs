//! The rig's geometry as `rig.toml` writes it, shared by See (calibration, OCT volumes)
//! and the hardware module (which owns the rest of `rig.toml`: `rats_hardware::rig_config`).
//!
//! Units follow SPEC §1: millimetres and radians. Transforms are named `a_from_b` and map
//! coordinates in frame b to frame a.
//!
//! Frames:
//! - `base`: the UR5e base frame (the robot's own, reported by RTDE, metres there).
//! - `ee`: the robot flange / tool flange (`actual_TCP_pose` with a zero TCP offset).
//! - `oct`: the OCT scanner's frame: x along A-scans within a B-scan, y across B-scans,
//!   **z up** (away from the tissue, the opposite of the axial depth direction), origin
//!   at the centre of the field of view at zero depth.
//! - `laser`: origin at the laser's focal point, +z pointing back along the beam towards
//!   the laser (so a vertical shot has the laser frame's z parallel to the tissue's z).
//! - `tissue`: the planner's frame (SPEC §1, the heightfield's x, y, z up), given in the
//!   OCT frame by `oct_from_tissue`.

use glam::{DAffine3, DMat3, DVec3};
use serde::{Deserialize, Serialize};

use crate::error::{EngineError, Result};

/// A rigid transform as written in `rig.toml`: a rotation matrix (rows) and a
/// translation in millimetres. `p_a = rotation · p_b + translation_mm`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Transform {
    /// Rotation matrix, row by row. Must be orthonormal with determinant +1.
    pub rotation: [[f64; 3]; 3],
    /// Translation in mm.
    pub translation_mm: [f64; 3],
}

impl Default for Transform {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Transform {
    /// The identity transform.
    pub const IDENTITY: Transform = Transform {
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        translation_mm: [0.0, 0.0, 0.0],
    };

    /// As a glam affine (mm).
    pub fn to_affine(&self) -> DAffine3 {
        let r = self.rotation;
        // glam matrices are column-major: column j = (r[0][j], r[1][j], r[2][j]).
        let m = DMat3::from_cols(
            DVec3::new(r[0][0], r[1][0], r[2][0]),
            DVec3::new(r[0][1], r[1][1], r[2][1]),
            DVec3::new(r[0][2], r[1][2], r[2][2]),
        );
        DAffine3::from_mat3_translation(m, DVec3::from_array(self.translation_mm))
    }

    /// From a glam affine (mm).
    pub fn from_affine(a: &DAffine3) -> Self {
        let m = a.matrix3;
        let mut rotation = [[0.0; 3]; 3];
        for (i, row) in rotation.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = m.col(j)[i];
            }
        }
        Transform {
            rotation,
            translation_mm: a.translation.to_array(),
        }
    }

    /// Checks the values are finite and the rotation is a proper rotation (orthonormal
    /// within 1e-6, determinant +1). `field` names the transform in errors.
    pub fn validate(&self, path: &str, field: &str) -> Result<()> {
        let bad = |reason: String, value: String| EngineError::InvalidField {
            path: path.to_string(),
            field: field.to_string(),
            value,
            reason,
        };
        if self
            .rotation
            .iter()
            .flatten()
            .chain(self.translation_mm.iter())
            .any(|v| !v.is_finite())
        {
            return Err(bad("every entry must be a finite number".into(), format!("{self:?}")));
        }
        let m = self.to_affine().matrix3;
        let err = (m.transpose() * m - DMat3::IDENTITY)
            .to_cols_array()
            .iter()
            .fold(0.0f64, |a, v| a.max(v.abs()));
        if err > 1e-6 || m.determinant() < 0.0 {
            return Err(bad(
                format!(
                    "`rotation` must be orthonormal with determinant +1 \
                     (max |RᵀR − I| = {err:.3e}, det = {:.6})",
                    m.determinant()
                ),
                format!("{:?}", self.rotation),
            ));
        }
        Ok(())
    }
}

/// OCT voxel spacing (SPEC §7 defaults).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OctSpacing {
    /// Spacing between A-scans within a B-scan (mm).
    pub x_mm: f64,
    /// Spacing between B-scans (mm).
    pub y_mm: f64,
    /// Axial spacing per pixel (mm).
    pub z_mm: f64,
}

impl Default for OctSpacing {
    fn default() -> Self {
        Self {
            x_mm: 0.014,
            y_mm: 0.028,
            z_mm: 0.01459,
        }
    }
}
