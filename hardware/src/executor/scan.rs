//! The executor's OCT scan: move to the scan pose, capture, save, load the B-scans and
//! carry the extracted surface into the tissue frame (a child of `executor`, so it
//! shares the session's state).

use std::path::PathBuf;

use rats_engine::model::heightfield::Grid;
use serde_json::json;

use super::Executor;
use crate::chain::ur_pose_to_affine_mm;
use crate::error::{HwError, Result};
use crate::foxglove;
use crate::log::now_ns;
use rats_engine::closed_loop::world::Scan;

impl Executor<'_> {
    /// Moves to the scan pose, captures, saves, loads the B-scans and extracts the surface
    /// onto `grid` (tissue frame); the volume comes with it for segmentation.
    pub fn scan(&mut self, grid: &Grid) -> Result<Scan> {
        self.check_cancel()?;
        self.scans += 1;
        let name = format!("scan_{:04}", self.scans);
        let q = self.q_prev;
        let target = self.chain.check(&self.chain.base_from_ee_scan, &q, "scan pose")?;
        let settled = self.move_and_settle(&target, &name)?;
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
        oct.set_sample_name(&name)?;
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
        let dir = PathBuf::from(&o.save_dir).join(&name);
        let vol = crate::bscan::load(&dir, self.rig.calibration.oct_spacing)?;
        // Where the OCT really was: the settled flange pose through the calibration.
        let base_from_oct = ur_pose_to_affine_mm(&settled.tcp_pose) * self.rig.calibration.ee_from_oct.to_affine();
        let oct_from_tissue = base_from_oct.inverse() * self.chain.base_from_tissue;
        let ep = o.extract_params();
        let dims = [vol.nx, vol.ny, vol.nz];
        let scan = crate::bscan::scan_in_tissue(vol, &oct_from_tissue, grid, &ep)?;
        scan.surface.check_finite(&format!("OCT scan {name}"))?;
        self.log.write(
            "/scan",
            &json!({"name": name, "dir": dir.display().to_string(), "grid": grid, "volume": dims, "z_mm": scan.surface.z_mm}),
        )?;
        let t = now_ns();
        self.log
            .write_at("/scan_grid", t, &foxglove::grid(t, "tissue", &scan.surface))?;
        self.log.flush()?;
        Ok(scan)
    }
}
