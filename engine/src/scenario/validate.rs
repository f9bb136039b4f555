//! Validation of a parsed scenario: every field's range, with errors that name the file,
//! the field and the value.

use super::{ObjectiveSpec, Scenario, StructureSpec, SurfaceSpec};
use crate::error::Result;

impl Scenario {
    pub(super) fn validate(&self) -> Result<()> {
        let f = &self.file;
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let g = &f.grid;
        if !pos(g.spacing_mm) || g.spacing_mm > 1.0 {
            return Err(self.invalid("grid.spacing_mm", g.spacing_mm, "must be in (0, 1] mm"));
        }
        for (k, v) in g.size_mm.iter().enumerate() {
            if !pos(*v) || v / g.spacing_mm < 4.0 || v / g.spacing_mm > 4096.0 {
                return Err(self.invalid(
                    &format!("grid.size_mm[{k}]"),
                    v,
                    "must span 4 to 4096 cells of grid.spacing_mm",
                ));
            }
        }
        if let SurfaceSpec::Uneven {
            amplitude_mm,
            correlation_mm,
        } = f.surface
        {
            if !(amplitude_mm.is_finite() && (0.0..=5.0).contains(&amplitude_mm)) {
                return Err(self.invalid("surface.amplitude_mm", amplitude_mm, "must be in [0, 5] mm"));
            }
            if !pos(correlation_mm) {
                return Err(self.invalid("surface.correlation_mm", correlation_mm, "must be > 0"));
            }
        }
        match &f.objective {
            ObjectiveSpec::RectWell { size_mm, depth_mm, .. } => {
                for (k, v) in size_mm.iter().enumerate() {
                    if !pos(*v) {
                        return Err(self.invalid(&format!("objective.size_mm[{k}]"), v, "must be > 0"));
                    }
                }
                if !pos(*depth_mm) {
                    return Err(self.invalid("objective.depth_mm", depth_mm, "must be > 0"));
                }
            }
            ObjectiveSpec::SplineTumour {
                mean_radius_mm,
                jitter,
                knots,
                depth_mm,
                ..
            } => {
                if !pos(*mean_radius_mm) {
                    return Err(self.invalid("objective.mean_radius_mm", mean_radius_mm, "must be > 0"));
                }
                if !(jitter.is_finite() && (0.0..0.9).contains(jitter)) {
                    return Err(self.invalid("objective.jitter", jitter, "must be in [0, 0.9)"));
                }
                if *knots < 3 || *knots > 10_000 {
                    return Err(self.invalid("objective.knots", knots, "must be in [3, 10000]"));
                }
                if !pos(*depth_mm) {
                    return Err(self.invalid("objective.depth_mm", depth_mm, "must be > 0"));
                }
            }
        }
        for (k, s) in f.structures.iter().enumerate() {
            if let StructureSpec::Sphere {
                center_mm,
                radius_mm,
                top_below_surface_mm,
            } = s
            {
                let field = format!("structures[{k}]");
                match (center_mm.len(), top_below_surface_mm) {
                    (3, None) | (2, Some(_)) => {}
                    (3, Some(v)) => {
                        return Err(self.invalid(
                            &format!("{field}.top_below_surface_mm"),
                            v,
                            "give either a 3-D center_mm or a 2-D center_mm with top_below_surface_mm, not both",
                        ))
                    }
                    _ => {
                        return Err(self.invalid(
                            &format!("{field}.center_mm"),
                            format!("{center_mm:?}"),
                            "must be [x, y, z], or [x, y] together with top_below_surface_mm",
                        ))
                    }
                }
                if center_mm.iter().any(|v| !v.is_finite()) {
                    return Err(self.invalid(
                        &format!("{field}.center_mm"),
                        format!("{center_mm:?}"),
                        "must be finite",
                    ));
                }
                if !pos(*radius_mm) {
                    return Err(self.invalid(&format!("{field}.radius_mm"), radius_mm, "must be > 0"));
                }
            }
        }
        if !(f.constraint.margin_mm.is_finite() && f.constraint.margin_mm >= 0.0) {
            return Err(self.invalid("constraint.margin_mm", f.constraint.margin_mm, "must be >= 0"));
        }
        if !(f.roi.margin_mm.is_finite() && f.roi.margin_mm >= 0.0) {
            return Err(self.invalid("roi.margin_mm", f.roi.margin_mm, "must be >= 0"));
        }
        if let Some(r) = f.roi.rect_mm {
            if !(r[0] < r[2] && r[1] < r[3]) {
                return Err(self.invalid(
                    "roi.rect_mm",
                    format!("{r:?}"),
                    "must be [xmin, ymin, xmax, ymax] with xmin < xmax and ymin < ymax",
                ));
            }
        }
        self.laser()
            .lti
            .validate()
            .map_err(|(fld, v, why)| self.invalid(&format!("laser.{fld}"), v, &why))?;
        if !(pos(f.laser.exposure_s) && f.laser.exposure_s <= 60.0) {
            return Err(self.invalid("laser.exposure_s", f.laser.exposure_s, "must be in (0, 60] s"));
        }
        f.planner
            .validate()
            .map_err(|(fld, v, why)| self.invalid(&format!("planner.{fld}"), v, &why))?;
        f.plant
            .validate()
            .map_err(|(fld, v, why)| self.invalid(&format!("plant.{fld}"), v, &why))?;
        f.rig_model
            .validate()
            .map_err(|(fld, v, why)| self.invalid(&format!("rig_model.{fld}"), v, &why))?;
        let sc = &f.scan;
        if sc.ascans_per_cell == 0 || sc.ascans_per_cell > 8 {
            return Err(self.invalid("scan.ascans_per_cell", sc.ascans_per_cell, "must be in [1, 8]"));
        }
        if !(sc.depth_mm.is_finite() && sc.depth_mm > 0.1 && sc.depth_mm <= 8.0) {
            return Err(self.invalid("scan.depth_mm", sc.depth_mm, "must be in (0.1, 8] mm"));
        }
        if sc.extract_lateral_smooth > 8 {
            return Err(self.invalid(
                "scan.extract_lateral_smooth",
                sc.extract_lateral_smooth,
                "must be in [0, 8]",
            ));
        }
        if sc.extract_median_radius > 8 {
            return Err(self.invalid(
                "scan.extract_median_radius",
                sc.extract_median_radius,
                "must be in [0, 8]",
            ));
        }
        if !(sc.speckle_looks.is_finite() && sc.speckle_looks >= 0.0) {
            return Err(self.invalid("scan.speckle_looks", sc.speckle_looks, "must be >= 0"));
        }
        let r = &f.run;
        if r.rescan_every == 0 {
            return Err(self.invalid("run.rescan_every", 0, "must be at least 1"));
        }
        if !(r.calibration_forgetting > 0.0 && r.calibration_forgetting <= 1.0) {
            return Err(self.invalid(
                "run.calibration_forgetting",
                r.calibration_forgetting,
                "must be in (0, 1]",
            ));
        }
        if !(r.stop_uc_pct.is_finite() && (0.0..=100.0).contains(&r.stop_uc_pct)) {
            return Err(self.invalid("run.stop_uc_pct", r.stop_uc_pct, "must be in [0, 100]"));
        }
        if !(0.0..=1.0).contains(&r.rescan_below_accepted_share) {
            return Err(self.invalid(
                "run.rescan_below_accepted_share",
                r.rescan_below_accepted_share,
                "must be in [0, 1]",
            ));
        }
        if r.max_shots == 0 || r.max_shots > 100_000 {
            return Err(self.invalid("run.max_shots", r.max_shots, "must be in [1, 100000]"));
        }
        Ok(())
    }
}
