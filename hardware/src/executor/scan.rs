//! The executor's OCT scan: move to the scan pose (or to each of `oct.fields_mm`'s
//! poses), capture, save, load the B-scans and carry the extracted surface into the
//! tissue frame; several fields are stitched into one surface (a child of `executor`, so
//! it shares the session's state).

use std::path::PathBuf;

use glam::DAffine3;
use rats_engine::closed_loop::fields::stitch_fields;
use rats_engine::model::heightfield::Grid;
use rats_engine::see::oct::Volume;
use serde_json::json;

use super::Executor;
use crate::chain::ur_pose_to_affine_mm;
use crate::error::{HwError, Result};
use crate::foxglove;
use crate::log::now_ns;
use rats_engine::closed_loop::world::Scan;

/// How the fields of one scan are stitched: the sd of the robot's placement of each
/// field (mm; the OCT's repositioning error) and of a scan's height noise (mm).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StitchPrior {
    /// Sd of each field's placement, per axis (mm).
    pub placement_mm: f64,
    /// Sd of the scans' height noise (mm).
    pub height_mm: f64,
}

impl Default for StitchPrior {
    /// The rig model's default repositioning error (0.071 ± 0.009 mm in magnitude: about
    /// 0.05 mm per axis) and 10 µm of height noise.
    fn default() -> Self {
        StitchPrior {
            placement_mm: 0.05,
            height_mm: 0.01,
        }
    }
}

impl Executor<'_> {
    /// Moves to the scan pose, captures, saves, loads the B-scans and extracts the surface
    /// onto `grid` (tissue frame); the volume comes with it for segmentation. With
    /// `oct.fields_mm`, every field is scanned in turn and the fields are stitched
    /// ([`stitch_fields`]; the report is logged on `/stitch` and kept in the scan's
    /// `stitch`).
    pub fn scan(&mut self, grid: &Grid) -> Result<Scan> {
        self.check_cancel()?;
        self.scans += 1;
        let name = format!("scan_{:04}", self.scans);
        let ep = self.rig.oct.extract_params();
        let fields = self.rig.oct.fields_mm.clone();
        let scan = if fields.is_empty() {
            let pose = self.chain.base_from_ee_scan;
            let (vol, oct_from_tissue, dir) = self.capture(&name, &pose, "scan pose")?;
            let dims = [vol.nx, vol.ny, vol.nz];
            let scan = crate::bscan::scan_in_tissue(vol, &oct_from_tissue, grid, &ep)?;
            scan.surface.check_finite(&format!("OCT scan {name}"))?;
            self.log.write(
                "/scan",
                &json!({"name": name, "dir": dir.display().to_string(), "grid": grid, "volume": dims, "z_mm": scan.surface.z_mm}),
            )?;
            scan
        } else {
            let mut parts = Vec::with_capacity(fields.len());
            let mut dirs = Vec::with_capacity(fields.len());
            for (k, off) in fields.iter().enumerate() {
                let field = format!("{name}_f{}", k + 1);
                let pose = self.chain.base_from_ee_field(*off);
                let what = format!("scan pose of OCT field {} at ({:.2}, {:.2}) mm", k + 1, off[0], off[1]);
                let (vol, oct_from_tissue, dir) = self.capture(&field, &pose, &what)?;
                parts.push(crate::bscan::field_in_tissue_grid(vol, &oct_from_tissue, grid, &ep)?);
                dirs.push(dir.display().to_string());
            }
            let p = self.stitch_prior;
            let scan = stitch_fields(grid, parts, p.placement_mm, p.height_mm)?;
            scan.surface.check_finite(&format!("OCT scan {name}"))?;
            if let Some(r) = &scan.stitch {
                self.log.write(
                    "/stitch",
                    &json!({"name": name, "fields": r.fields, "shifts_mm": r.shifts_mm,
                            "overlap_rms_mm": r.overlap_rms_mm, "overlap_cells": r.overlap_cells,
                            "unseen_cells": r.unseen_cells}),
                )?;
            }
            self.log.write(
                "/scan",
                &json!({"name": name, "dirs": dirs, "fields_mm": fields, "grid": grid, "z_mm": scan.surface.z_mm}),
            )?;
            scan
        };
        let t = now_ns();
        self.log
            .write_at("/scan_grid", t, &foxglove::grid(t, "tissue", &scan.surface))?;
        self.log.flush()?;
        Ok(scan)
    }

    /// One capture: moves to `pose` (checked as `what`), captures and saves as `name`,
    /// loads the B-scans; returns the volume, where the OCT really was over the tissue
    /// (`oct_from_tissue`, from the settled flange pose) and the folder.
    fn capture(&mut self, name: &str, pose: &DAffine3, what: &str) -> Result<(Volume, DAffine3, PathBuf)> {
        let q = self.q_prev;
        let target = self.chain.check(pose, &q, what)?;
        let settled = self.move_and_settle(&target, name)?;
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
        oct.set_sample_name(name)?;
        self.log
            .write("/command", &json!({"device": "oct", "line": "StartCapture VolumeScan"}))?;
        let r = oct.capture(capture_to, &self.opts.cancel);
        self.log.write("/reply", &json!({"device": "oct", "line": r.as_ref().map(|_| "CaptureComplete".to_string()).unwrap_or_else(|e| e.to_string())}))?;
        r?;
        self.log
            .write("/command", &json!({"device": "oct", "line": "SaveQueueImages"}))?;
        let r = oct.save(save_to, &self.opts.cancel);
        self.log.write("/reply", &json!({"device": "oct", "line": r.as_ref().map(|_| "SaveQueueImagesComplete".to_string()).unwrap_or_else(|e| e.to_string())}))?;
        r?;
        let dir = PathBuf::from(&o.save_dir).join(name);
        let vol = crate::bscan::load(&dir, self.rig.calibration.oct_spacing)?;
        // Where the OCT really was: the settled flange pose through the calibration.
        let base_from_oct = ur_pose_to_affine_mm(&settled.tcp_pose) * self.rig.calibration.ee_from_oct.to_affine();
        let oct_from_tissue = base_from_oct.inverse() * self.chain.base_from_tissue;
        Ok((vol, oct_from_tissue, dir))
    }
}
