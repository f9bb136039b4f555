//! The planner's belief about the tissue: the surface it plans from and a lower bound of
//! the true surface.
//!
//! - **From a scan**: the scan moved into the estimated truth frame.
//! - **After a rescan**: the new scan; on its blind cells (the surface lies below the
//!   scanned field and the scan's height there is a fill from the neighbours) the model's
//!   prediction from the previous scan and the shots since, where that lies lower.
//! - **After a shot**: the model's prediction of the shot, cut into both the surface and
//!   the lower bound.
//!
//! The lower bound is, at every scan, the lower of the scan's own bound and the model's
//! prediction (an OCT misses pits narrower than its lateral resolution that the shots just
//! cut; the model does not).

use super::config::LoopConfig;
use crate::closed_loop::selfcal::SelfCal;
use crate::closed_loop::world::Scan;
use crate::model::heightfield::Heightfield;
use crate::model::kernels::{self, GridInfo, KernelShot, Model};
use crate::see::frame;

/// The belief and the scan it rests on.
#[derive(Clone, Debug)]
pub struct Belief {
    /// The surface the planner plans from (estimated truth frame).
    pub surface: Heightfield,
    /// A lower bound of the true surface (estimated truth frame).
    pub low: Vec<f32>,
    /// Per cell, how far the true surface may lie below [`Belief::surface`] at the latest
    /// scan (mm, ≥ 0).
    pub below: Vec<f32>,
    /// The latest scan's surface as scanned (its own frame): what the self-calibration
    /// compares the next scan with.
    pub raw: Heightfield,
    /// The latest scan's own bound below its surface, as scanned.
    raw_below: Vec<f32>,
}

impl Belief {
    /// The belief of the first scan.
    pub fn from_first_scan(cfg: &LoopConfig, cal: &SelfCal, first: &Scan) -> Self {
        let d = cfg.latest_scan_position(cal);
        let surface = frame::surface_to_truth(&first.surface, d);
        let scan_below = frame::values_to_truth(&cfg.grid, &first.below_mm, d);
        let low: Vec<f32> = surface.z_mm.iter().zip(&scan_below).map(|(z, b)| z - b).collect();
        let below = below_of(&surface, &low);
        Belief {
            surface,
            low,
            below,
            raw: first.surface.clone(),
            raw_below: first.below_mm.clone(),
        }
    }

    /// Replaces the belief by a rescan (`cal` already updated with it).
    pub fn rescan(&mut self, cfg: &LoopConfig, cal: &SelfCal, scan: &Scan) {
        self.raw = scan.surface.clone();
        self.raw_below = scan.below_mm.clone();
        let d = cfg.latest_scan_position(cal);
        let predicted = std::mem::replace(&mut self.surface, frame::surface_to_truth(&self.raw, d));
        let scan_below = frame::values_to_truth(&cfg.grid, &self.raw_below, d);
        let blind: Vec<f32> = scan.blind.iter().map(|&b| b as u8 as f32).collect();
        let blind = frame::values_to_truth(&cfg.grid, &blind, d);
        trust_model_where_blind(&mut self.surface.z_mm, &predicted.z_mm, &blind);
        for (((l, z), sb), p) in self
            .low
            .iter_mut()
            .zip(&self.surface.z_mm)
            .zip(&scan_below)
            .zip(&predicted.z_mm)
        {
            *l = (z - sb).min(*p);
        }
        self.below = below_of(&self.surface, &self.low);
    }

    /// The scan's blind cells (`world::Scan::blind`) moved into the estimated truth frame
    /// like the belief.
    pub fn blind(&self, cfg: &LoopConfig, cal: &SelfCal, scan: &Scan) -> Vec<bool> {
        let w: Vec<f32> = scan.blind.iter().map(|&b| b as u8 as f32).collect();
        frame::values_to_truth(&cfg.grid, &w, cfg.latest_scan_position(cal))
            .iter()
            .map(|&v| v > 0.0)
            .collect()
    }

    /// Cuts the model's prediction of `shot` into the surface and the lower bound;
    /// returns the surface's heights before it.
    pub fn apply_shot(&mut self, g: &GridInfo, model: &Model, shot: &KernelShot) -> Vec<f32> {
        let (lo, hi) = self.surface.min_max();
        let before = self.surface.z_mm.clone();
        let mut slopes = Vec::new();
        kernels::apply_shot_sloped(g, model, &mut self.surface.z_mm, shot, (lo, hi), &mut slopes);
        let (llo, lhi) = min_max(&self.low);
        slopes.clear();
        kernels::apply_shot_sloped(g, model, &mut self.low, shot, (llo, lhi), &mut slopes);
        before
    }
}

fn below_of(surface: &Heightfield, low: &[f32]) -> Vec<f32> {
    surface.z_mm.iter().zip(low).map(|(z, l)| (z - l).max(0.0)).collect()
}

fn min_max(z: &[f32]) -> (f32, f32) {
    z.iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)))
}

/// Where the scan could not see, the model: on a blind cell (`world::Scan::blind`: its
/// surface lies below the scanned field, so the scan's height there is a fill from the
/// neighbours, and one that reads high) the belief keeps the model's prediction from the
/// previous scan and the shots since, where that lies lower. Otherwise a crater cut below
/// the field reads shallower than it is, is fired at again, and the next scan misses it
/// again (a vessel scene with 0.15 mm relief drilled one spot 4.3 mm past its objective).
/// `blind` is a weight per cell (> 0: blind).
fn trust_model_where_blind(belief: &mut [f32], predicted: &[f32], blind: &[f32]) {
    for ((z, &p), &b) in belief.iter_mut().zip(predicted).zip(blind) {
        if b > 0.0 {
            *z = z.min(p);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::closed_loop::RunOptions;
    use crate::model::shot::Shot;
    use crate::scenario::{test_scenario, Mode};

    fn setup() -> (LoopConfig, SelfCal, Heightfield) {
        let sc = test_scenario("");
        let scene = sc.build_scene(2).unwrap();
        let opts = RunOptions {
            mode: Mode::Feedback,
            ideal: true,
            seed: 2,
            learn_rig: true,
        };
        let cfg = LoopConfig::new(&sc, *scene.grid(), opts);
        let cal = SelfCal::new(&cfg.rig);
        (cfg, cal, scene.z0)
    }

    #[test]
    fn a_shot_cuts_the_belief_and_its_lower_bound_alike() {
        let (cfg, cal, z0) = setup();
        let mut b = Belief::from_first_scan(&cfg, &cal, &Scan::surface(z0.clone(), 0.05));
        assert!(b.below.iter().all(|&v| (v - 0.05).abs() < 1e-6));
        let shot = Shot {
            x_mm: 0.0,
            y_mm: 0.0,
            z_mm: 0.0,
            tilt_x_rad: 0.0,
            tilt_y_rad: 0.0,
            duty_pct: 60.0,
        };
        let k = KernelShot::of(&shot, &cfg.laser).unwrap();
        let (before, low_before) = (b.surface.clone(), b.low.clone());
        b.apply_shot(&GridInfo::from(&cfg.grid), &Model::from(&cfg.laser.lti), &k);
        let g = cfg.grid;
        let c = g.index(g.nx / 2, g.ny / 2);
        let cut = before.z_mm[c] - b.surface.z_mm[c];
        assert!(cut > 0.5, "a 60 % shot cuts well over 0.5 mm: {cut}");
        assert!((low_before[c] - b.low[c] - cut).abs() < 1e-4);
        assert_eq!(b.raw, z0, "the scan itself is kept as scanned");
    }

    #[test]
    fn a_rescan_replaces_the_belief_but_where_it_is_blind_the_lower_prediction_stays() {
        let (cfg, cal, z0) = setup();
        let mut b = Belief::from_first_scan(&cfg, &cal, &Scan::surface(z0.clone(), 0.0));
        let g = cfg.grid;
        let (pit, other) = (g.index(3, 3), g.index(8, 8));
        b.surface.z_mm[pit] -= 1.0; // the model says a crater was cut here
        b.low[pit] -= 1.0;
        let mut rescan = Scan::surface(z0.clone(), 0.02);
        rescan.surface.z_mm[other] += 0.3;
        rescan.blind[pit] = true;
        b.rescan(&cfg, &cal, &rescan);
        assert!(
            (b.surface.z_mm[pit] - (z0.z_mm[pit] - 1.0)).abs() < 1e-6,
            "blind: the model"
        );
        assert!(
            (b.surface.z_mm[other] - (z0.z_mm[other] + 0.3)).abs() < 1e-6,
            "seen: the scan"
        );
        // The lower bound is the lower of the scan's bound and the prediction.
        assert!((b.low[other] - z0.z_mm[other]).abs() < 1e-6);
        assert!((b.below[g.index(0, 0)] - 0.02).abs() < 1e-6);
        assert_eq!(b.raw, rescan.surface);
    }
}
