//! The camera stage: the wrist camera's RGB-D frame at the scan pose → the ROI
//! ([`rats_engine::see::roi`]) → the OCT fields that cover it, as the rig's
//! `oct.fields_mm` (each field scanned from the scan pose moved in the tissue plane,
//! [`crate::chain::Chain::base_from_ee_field`]).
//!
//! The fields tile the ROI's extent along the tissue frame's axes (the OCT's own axes at
//! the scan pose), grown by a margin for the craters that reach past the lesion's edge,
//! neighbours overlapping by a stated amount so the stitch can register them.

use crate::chain::Chain;
use crate::error::{HwError, Result};
use crate::rig_config::RigConfig;
use crate::sim::SimRig;
use glam::{DAffine3, DVec3};
use rats_engine::see::camera::sim::SimCamera;
use rats_engine::see::camera::RgbdFrame;
use rats_engine::see::roi::{self, OctField, Roi, Selection};

/// How the camera stage chooses the OCT fields.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StageOptions {
    /// Overlap of neighbouring OCT fields (mm).
    pub overlap_mm: f64,
    /// How far the fields reach past the ROI (mm): craters at the lesion's edge.
    pub margin_mm: f64,
}

impl Default for StageOptions {
    fn default() -> Self {
        StageOptions {
            overlap_mm: 1.0,
            margin_mm: 0.5,
        }
    }
}

/// What the camera stage found.
#[derive(Clone, Debug)]
pub struct CameraStage {
    /// The camera's frame.
    pub frame: RgbdFrame,
    /// Where the camera was (base frame, mm; the scan pose through rig.toml's hand-eye).
    pub base_from_camera: DAffine3,
    /// The ROI, its `fields` the OCT fields the rig scans (tissue axes).
    pub roi: Roi,
    /// The fields' centres relative to the scan pose's field centre (tissue frame, mm):
    /// `oct.fields_mm`.
    pub fields_mm: Vec<[f64; 2]>,
}

/// Side of the OCT's field (mm): the span of its A-scans and B-scans, the smaller.
pub fn field_side_mm(rig: &RigConfig) -> f64 {
    let s = &rig.calibration.oct_spacing;
    ((rig.oct.a_scans.max(1) - 1) as f64 * s.x_mm).min((rig.oct.b_scans.max(1) - 1) as f64 * s.y_mm)
}

/// Centres (relative to `centre`, per axis) of the fewest fields of side `field` that
/// overlap by `overlap` and cover `[lo, hi]`, centred on it.
fn tile(lo: f64, hi: f64, field: f64, overlap: f64) -> Vec<f64> {
    let span = hi - lo;
    let n = if span <= field {
        1
    } else {
        ((span - overlap) / (field - overlap)).ceil().max(1.0) as usize
    };
    let step = field - overlap;
    let mid = 0.5 * (lo + hi);
    (0..n)
        .map(|i| mid + (i as f64 - 0.5 * (n as f64 - 1.0)) * step)
        .collect()
}

/// The OCT fields (relative centres, tissue frame) that cover `outline_tissue` grown by
/// `margin_mm`, for fields of side `field_mm` centred at `scan_centre` at the scan pose.
pub fn fields_over(
    outline_tissue: &[[f64; 2]],
    scan_centre: [f64; 2],
    field_mm: f64,
    o: &StageOptions,
) -> Result<Vec<[f64; 2]>> {
    if outline_tissue.is_empty() {
        return Err(HwError::Refused("camera stage: the ROI has no outline".into()));
    }
    if !(field_mm > 0.0 && o.overlap_mm >= 0.0 && o.overlap_mm < field_mm && o.margin_mm >= 0.0) {
        return Err(HwError::Refused(format!(
            "camera stage: OCT field {field_mm} mm, overlap {} mm, margin {} mm: the overlap must be in [0, field) and the margin ≥ 0",
            o.overlap_mm, o.margin_mm
        )));
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in outline_tissue {
        for a in 0..2 {
            lo[a] = lo[a].min(p[a] - o.margin_mm);
            hi[a] = hi[a].max(p[a] + o.margin_mm);
        }
    }
    let xs = tile(lo[0], hi[0], field_mm, o.overlap_mm);
    let ys = tile(lo[1], hi[1], field_mm, o.overlap_mm);
    Ok(ys
        .iter()
        .flat_map(|y| xs.iter().map(move |x| [x - scan_centre[0], y - scan_centre[1]]))
        .collect())
}

/// The fields (`oct.fields_mm`) that cover `roi` (base frame) on the rig of `rig`: its
/// outline carried into the tissue frame, tiled with the OCT's field ([`fields_over`]).
pub fn rig_fields_over(rig: &RigConfig, roi: &Roi, o: &StageOptions) -> Result<Vec<[f64; 2]>> {
    let tissue_from_base = Chain::new(rig).base_from_tissue.inverse();
    let outline: Vec<[f64; 2]> = roi
        .outline_mm
        .iter()
        .map(|p| {
            let t = tissue_from_base.transform_point3(*p);
            [t.x, t.y]
        })
        .collect();
    let c0 = rig.calibration.oct_from_tissue.to_affine().inverse().translation;
    fields_over(&outline, [c0.x, c0.y], roi.field_mm, o)
}

/// The camera stage on the simulated rig `sim` (its arm at the scan pose): the wrist
/// camera's frame, the ROI of the tinted lesion, the OCT fields over it.
pub fn camera_stage(
    sim: &SimRig,
    rig: &RigConfig,
    camera: &SimCamera,
    o: &StageOptions,
    seed: u64,
) -> Result<CameraStage> {
    let ee_from_camera = rig.calibration.ee_from_camera.ok_or_else(|| {
        HwError::Refused(
            "camera stage: rig.toml has no [calibration.ee_from_camera] (rats calibrate camera writes it)".into(),
        )
    })?;
    let frame = sim
        .state
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .camera_frame(camera, seed)
        .ok_or_else(|| HwError::Refused("camera stage: the simulated rig has no camera".into()))?;
    let chain = Chain::new(rig);
    let base_from_camera = chain.base_from_ee_scan * ee_from_camera.to_affine();
    let field_mm = field_side_mm(rig);
    let mut roi = roi::select(&frame, &base_from_camera, &Selection::Tint, field_mm, o.overlap_mm)
        .map_err(|e| HwError::Refused(format!("camera stage: {e}")))?;
    let fields_mm = rig_fields_over(rig, &roi, o)?;
    let c0 = rig.calibration.oct_from_tissue.to_affine().inverse().translation;
    // The ROI's fields as the rig scans them, for its picture: on the tissue plane, along
    // the tissue's axes.
    let base_from_tissue = chain.base_from_tissue;
    roi.fields = fields_mm
        .iter()
        .map(|f| OctField {
            center_mm: base_from_tissue.transform_point3(DVec3::new(c0.x + f[0], c0.y + f[1], 0.0)),
            axes: [
                base_from_tissue.transform_vector3(DVec3::X),
                base_from_tissue.transform_vector3(DVec3::Y),
            ],
        })
        .collect();
    Ok(CameraStage {
        frame,
        base_from_camera,
        roi,
        fields_mm,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_cover_the_roi_and_its_margin_with_the_fewest_overlapping_fields() {
        let o = StageOptions::default();
        // A 12 × 9 mm rectangle about (1, -2): 13 × 10 mm with the margin → 2 × 2 fields
        // of 7.2 mm overlapping by 1 mm.
        let outline = [[-5.0, -6.5], [7.0, -6.5], [7.0, 2.5], [-5.0, 2.5]];
        let f = fields_over(&outline, [1.0, -2.0], 7.2, &o).unwrap();
        assert_eq!(f.len(), 4, "{f:?}");
        for p in outline {
            for (dx, dy) in [(-0.5, -0.5), (0.5, 0.5), (-0.5, 0.5), (0.5, -0.5)] {
                let q = [p[0] + dx, p[1] + dy];
                assert!(
                    f.iter()
                        .any(|c| (q[0] - 1.0 - c[0]).abs() <= 3.6 && (q[1] + 2.0 - c[1]).abs() <= 3.6),
                    "{q:?} in no field of {f:?}"
                );
            }
        }
        // Neighbours overlap by exactly 1 mm.
        let xs: Vec<f64> = f.iter().map(|c| c[0]).collect();
        assert!((xs[1] - xs[0] - 6.2).abs() < 1e-9, "{xs:?}");
        // A lesion smaller than a field: one field, at its centre.
        let one = fields_over(&[[0.0, 0.0], [2.0, 1.0]], [0.0, 0.0], 7.2, &o).unwrap();
        assert_eq!(one, vec![[1.0, 0.5]]);
        assert!(fields_over(&[], [0.0, 0.0], 7.2, &o).is_err());
        let bad = StageOptions { overlap_mm: 8.0, ..o };
        assert!(fields_over(&outline, [0.0, 0.0], 7.2, &bad)
            .unwrap_err()
            .to_string()
            .contains("overlap"));
    }
}
