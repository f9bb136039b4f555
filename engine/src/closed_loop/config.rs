//! The loop's configuration: every scenario field and option the loop reads, read once.

use super::RunOptions;
use crate::closed_loop::selfcal::SelfCal;
use crate::model::heightfield::Grid;
use crate::model::kernels::Robustness;
use crate::model::lti::Laser;
use crate::model::rig_model::RigModel;
use crate::plan::uncertainty::{self, RigEstimate};
use crate::plan::PlannerParams;
use crate::rng::derive_seed;
use crate::scenario::{Mode, Scenario};
use crate::see::oct::SegmentParams;

/// What one run of the loop does, decided before its first scan.
#[derive(Clone, Debug)]
pub struct LoopConfig {
    /// The run's options.
    pub opts: RunOptions,
    /// The planner's grid (the scene's).
    pub grid: Grid,
    /// The laser as commanded (Table I, the nominal crater model).
    pub laser: Laser,
    /// The rig model the loop plans against ([`RunOptions::rig_model`]); never the plant.
    pub rig: RigModel,
    /// The planner's settings.
    pub planner: PlannerParams,
    /// Self-calibration (`run.self_calibrate`): estimate the beam's offset, the energy
    /// scale and the scans' placement from the rescans.
    pub self_calibrate: bool,
    /// `run.calibration_forgetting` ([`SelfCal::forgetting`](super::selfcal::SelfCal)).
    pub calibration_forgetting: f64,
    /// The loop learns the rig and plans against robust samples of what it still does not
    /// know, in place of the worst-case plant allowance: feedback, self-calibration,
    /// `planner.robust_samples > 1`, and [`RunOptions::learn_rig`].
    pub learns: bool,
    /// The planner's constraint is the plant's worst case (`constraint.plant_allowance`,
    /// by default on unless the loop learns; never with an ideal plant).
    pub allowance: bool,
    /// Shots executed from each tree's best path.
    pub horizon: usize,
    /// Feedback: rescan after this many shots.
    pub rescan_every: usize,
    /// Stop when the believed undercut is at most this (%).
    pub stop_uc_pct: f64,
    /// The shot budget.
    pub max_shots: usize,
    /// Segment every later OCT scan too (`scan.resegment`).
    pub resegment: bool,
    /// A learning loop keeps the allowance until its first calibrated rescan.
    pub allowance_until_calibrated: bool,
    /// Stop on a step the robust samples did not cover (`run.stop_on_model_mismatch`).
    pub stop_on_model_mismatch: bool,
    /// Rescan after a plan whose tree accepted less than this share of its candidates
    /// (`run.rescan_below_accepted_share`).
    pub rescan_below_accepted_share: f64,
    /// Segmentation settings, but for the seed (see [`LoopConfig::segment_params`]).
    segment: SegmentParams,
}

impl LoopConfig {
    /// The configuration of a run of `scenario` on `grid` with `opts`.
    pub fn new(scenario: &Scenario, grid: Grid, opts: RunOptions) -> Self {
        let f = &scenario.file;
        let rig = opts.rig_model(scenario);
        let self_calibrate = f.run.self_calibrate;
        let learns = opts.mode == Mode::Feedback && self_calibrate && f.planner.robust_samples > 1 && opts.learn_rig;
        // The segmented constraint is grown laterally by the scan's repositioning error
        // unless the loop learns the rig: there every scan is placed by registration and the
        // beam's offset is learned against the first scan's frame, so where a shot lands
        // relative to the segmented structure is uncertain only by the offset estimate's sd,
        // the per-shot jitter and the frame's sd, which the robust samples draw
        // (`uncertainty::robustness`). Growing the constraint as well counted the same error
        // twice (on the bearing's flanks, slope ≈ 1, it raised the constraint by about the
        // growth, 0.1–0.14 mm).
        let lateral_allowance_mm = if learns { 0.0 } else { rig.reposition_bound_mm() };
        let horizon = match opts.mode {
            Mode::Feedforward => f.planner.horizon,
            Mode::Feedback => f.planner.horizon.min(f.run.rescan_every),
        };
        LoopConfig {
            grid,
            laser: scenario.laser(),
            planner: f.planner.clone(),
            self_calibrate,
            calibration_forgetting: f.run.calibration_forgetting,
            learns,
            allowance: f.constraint.allowance(learns) && !opts.ideal,
            horizon,
            rescan_every: f.run.rescan_every,
            stop_uc_pct: f.run.stop_uc_pct,
            max_shots: f.run.max_shots,
            resegment: f.scan.resegment,
            allowance_until_calibrated: f.constraint.allowance_until_calibrated
                && f.constraint.plant_allowance != Some(false)
                && !opts.ideal,
            stop_on_model_mismatch: f.run.stop_on_model_mismatch,
            rescan_below_accepted_share: f.run.rescan_below_accepted_share,
            segment: SegmentParams {
                margin_mm: f.constraint.margin_mm,
                lateral_allowance_mm,
                shadow_bound: f.scan.shadow_bound,
                ..Default::default()
            },
            rig,
            opts,
        }
    }

    /// The clearance margin the constraint adds to a structure's top (`constraint.margin_mm`).
    pub fn clearance_margin_mm(&self) -> f64 {
        self.segment.margin_mm
    }

    /// Feedback mode.
    pub fn feedback(&self) -> bool {
        self.opts.mode == Mode::Feedback
    }

    /// Whether the planner plans against the worst case now: always where the loop does
    /// not learn the rig (unless the scenario says otherwise), and before its first
    /// calibrated rescan where it does.
    pub fn allowance_now(&self, cal: &SelfCal) -> bool {
        self.allowance || (self.learns && self.allowance_until_calibrated && !cal.calibrated())
    }

    /// The settings that segment scan `k` (0: the first scan).
    pub fn segment_params(&self, k: u64) -> SegmentParams {
        SegmentParams {
            seed: derive_seed(self.opts.seed, "oct-segment", k),
            ..self.segment.clone()
        }
    }

    /// What the loop knows of the rig now: the self-calibration's estimate, or the rig
    /// model's prior when the loop does not calibrate itself.
    pub fn estimate(&self, cal: &SelfCal) -> RigEstimate {
        if self.self_calibrate {
            cal.estimate()
        } else {
            RigEstimate::prior(&self.rig)
        }
    }

    /// What the planner plans with now: the rig estimate, the laser as the planner models
    /// it (the estimate folded in where the loop calibrates itself), and the spread of the
    /// robust samples.
    pub fn knowledge(&self, cal: &SelfCal) -> (RigEstimate, Laser, Robustness) {
        let est = self.estimate(cal);
        // The planner's model and the self-calibration's step model are one: both carry
        // the incidence loss where the rig model has it, so the fitted energy scale is the
        // delivered energy the planner's kernels expect (before, a model without incidence
        // read the walls' loss as a weak laser: 0.69 against a delivered 0.98–1.03 on
        // vessel_mesh, and the loop planned near structures at the larger of two fits).
        let model_laser = crate::model::lti::Laser {
            incidence: self.rig.incidence,
            ..est.laser(&self.laser, self.self_calibrate)
        };
        let mut robust = Robustness {
            samples: self.planner.robust_samples as u32,
            inflation: self.planner.robust_inflation as f32,
            ..uncertainty::robustness(&self.rig, &self.laser, &est)
        };
        // Until the loop has measured the delivered energy it may be off Table I by up to
        // `uncalibrated_energy_error` (a bound of the rig model): the samples spread it so
        // that their largest of K (about +1.8 sd at K = 16) reaches it. Only feasibility
        // reads the samples; the cost stays the nominal model's.
        if !(self.self_calibrate && cal.calibrated()) {
            let u = (self.rig.uncalibrated_energy_error / 1.8) as f32;
            robust.energy_sd_rel = robust.energy_sd_rel.max(u);
        }
        (est, model_laser, robust)
    }

    /// Where scan `k` sat over the tissue, as the loop estimates it (mm); `[0, 0]`
    /// without self-calibration.
    pub fn scan_position(&self, cal: &SelfCal, k: usize) -> [f64; 2] {
        if self.self_calibrate {
            cal.scan_position(k)
        } else {
            [0.0; 2]
        }
    }

    /// Where the latest scan sat over the tissue, as the loop estimates it (mm).
    pub fn latest_scan_position(&self, cal: &SelfCal) -> [f64; 2] {
        if self.self_calibrate {
            cal.latest_position()
        } else {
            [0.0; 2]
        }
    }

    /// The planning tree's seed for replan `replan` (`retry`: the larger tree regrown when
    /// the first found no improving shot).
    pub fn plan_seed(&self, replan: usize, retry: bool) -> u64 {
        derive_seed(self.opts.seed, if retry { "plan-retry" } else { "plan" }, replan as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::test_scenario;

    fn opts(mode: Mode, learn_rig: bool) -> RunOptions {
        RunOptions {
            mode,
            ideal: false,
            seed: 1,
            learn_rig,
        }
    }

    #[test]
    fn only_a_feedback_loop_that_calibrates_itself_with_robust_samples_and_is_told_to_learns() {
        let sc = test_scenario("[planner]\nrobust_samples = 8\n");
        let g = *sc.build_scene(1).unwrap().grid();
        let c = LoopConfig::new(&sc, g, opts(Mode::Feedback, true));
        assert!(c.learns && !c.allowance);
        assert_eq!(c.segment_params(0).lateral_allowance_mm, 0.0);
        for (mode, learn_rig) in [(Mode::Feedforward, true), (Mode::Feedback, false)] {
            let c = LoopConfig::new(&sc, g, opts(mode, learn_rig));
            assert!(!c.learns && c.allowance, "{mode:?} {learn_rig}");
            // The scan's repositioning error (0.071 + 3 · 0.009 mm) grows the constraint.
            assert!((c.segment_params(0).lateral_allowance_mm - 0.098).abs() < 1e-9);
        }
        let sc = test_scenario("[planner]\nrobust_samples = 1\n");
        assert!(!LoopConfig::new(&sc, g, opts(Mode::Feedback, true)).learns);
        let sc = test_scenario("[planner]\nrobust_samples = 8\n[run]\nself_calibrate = false\n");
        assert!(!LoopConfig::new(&sc, g, opts(Mode::Feedback, true)).learns);
    }

    #[test]
    fn a_feedback_horizon_never_outlasts_the_rescan_cadence_and_segment_seeds_differ_per_scan() {
        let sc = test_scenario("[planner]\nhorizon = 12\n[run]\nrescan_every = 5\n");
        let g = *sc.build_scene(1).unwrap().grid();
        assert_eq!(LoopConfig::new(&sc, g, opts(Mode::Feedback, true)).horizon, 5);
        let ff = LoopConfig::new(&sc, g, opts(Mode::Feedforward, true));
        assert_eq!(ff.horizon, 12);
        assert_ne!(ff.segment_params(0).seed, ff.segment_params(1).seed);
        assert_ne!(ff.plan_seed(3, false), ff.plan_seed(3, true));
    }
}
