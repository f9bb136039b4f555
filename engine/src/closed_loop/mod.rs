//! The closed loop (SPEC §3, §6): scan, plan, cut, rescan, re-plan — written once, for
//! every [`World`] (the simulated plant of `rats run`, the rig of `rats run --rig`).
//!
//! - **Feedforward**: the planner's belief starts from the initial scan and is only ever
//!   advanced by the model's prediction of each shot.
//! - **Feedback**: after every `rescan_every` shots the world is rescanned and the belief
//!   replaced by the scan; before stopping, a stale belief is refreshed by a last scan.
//!   A plan whose tree accepted less than `rescan_below_accepted_share` of its candidates
//!   (the uncalibrated first plans near a structure: 1–25 in a million on
//!   subsurface_sphere) is followed by a rescan as soon as its shots are fired: its shots
//!   passed the robust check by their own draws' luck, so the loop calibrates before it
//!   plans more of them (docs/benchmarks.md, "Starved plans").
//! - **What the planner plans on** ([`frame::PlanningFrame`]): when the initial scan is an
//!   OCT volume the objective is laid on the scanned surface and the constraint comes from
//!   segmenting that scan; otherwise the scene's objective and constraint are used. With
//!   `[constraint] plant_allowance` (unset: on unless a simulated loop learns the rig —
//!   feedback, self-calibration and robust samples; always off with an ideal plant) the
//!   planner respects [`crate::plan::allowance::worst_case_constraint`] instead, recomputed from
//!   every new scan.
//! - **The belief** ([`belief::Belief`]): the latest scan, cut by the model's prediction
//!   of every shot since, and a lower bound of the true surface.
//! - Each tree's best path is executed for at most `horizon` shots (receding horizon).
//! - **Stop rules**: the believed undercut reaches `stop_uc_pct` (confirmed on a fresh
//!   scan in feedback mode), no sampled shot lowers the cost even in a tree
//!   `stall_growth` times larger (also confirmed on a fresh scan), or the shot budget.
//!
//! Metrics use the world's truth when it has one (simulations) and the planner's belief
//! otherwise (a real rig); the planner never sees the truth.
//!
//! Parts: [`config`] (every setting the loop reads, read once), [`frame`] (objective,
//! ROI, constraints), [`belief`], [`stats`] (planning counts), [`result`] (the run's
//! result and `metrics.json`), [`metrics`] (SPEC §5's resection metrics), [`selfcal`]
//! (learning the rig from rescans), and what the loop acts on: [`world::World`], with
//! [`plant_world::PlantWorld`] the simulated one.

pub mod belief;
pub mod config;
pub mod fields;
pub mod frame;
#[cfg(test)]
mod leak_tests;
pub mod metrics;
pub mod mismatch;
pub mod plant_world;
pub mod result;
pub mod selfcal;
pub mod stats;
pub mod world;

pub use result::{HistoryRow, RunResult, METRICS_SCHEMA};

use crate::closed_loop::plant_world::PlantWorld;
use crate::closed_loop::selfcal::SelfCal;
use crate::closed_loop::world::{LoopEvent, Scan, World};
use crate::error::Result;
use crate::model::heightfield::Heightfield;
use crate::model::kernels::{GridInfo, KernelShot, Model, Robustness};
use crate::model::lti::Laser;
use crate::model::rig_model::RigModel;
use crate::model::scene::Scene;
use crate::model::shot::Shot;
use crate::plan::uncertainty;
use crate::plan::{Evaluator, Plan, Planner};
use crate::plant::{Delivery, PlantParams};
use crate::scenario::{Mode, Scenario};
use belief::Belief;
use config::LoopConfig;
use frame::PlanningFrame;
use serde::Serialize;
use stats::PlanStats;
use std::time::Instant;

/// Why a run ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// The believed undercut fell to the scenario's stop value.
    TargetReached,
    /// No sampled shot lowered the cost, even in a larger retry tree.
    NoImprovingShot,
    /// The shot budget was spent.
    ShotBudget,
    /// A rescan showed the tissue cut clearly deeper than every robust sample of the
    /// step's shots allowed: the rig is outside its model ([`mismatch`]).
    ModelMismatch,
}

impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            StopReason::TargetReached => "target_reached",
            StopReason::NoImprovingShot => "no_improving_shot",
            StopReason::ShotBudget => "shot_budget",
            StopReason::ModelMismatch => "model_mismatch",
        })
    }
}

/// Options of one run.
#[derive(Clone, Copy, Debug)]
pub struct RunOptions {
    /// Feedforward or feedback.
    pub mode: Mode,
    /// Plant equals the model (every deviation off).
    pub ideal: bool,
    /// The run's seed.
    pub seed: u64,
    /// Let the loop learn the rig: where it calibrates itself from its rescans and plans
    /// against robust samples (feedback, `run.self_calibrate`, `planner.robust_samples > 1`),
    /// those samples replace the worst-case plant allowance. Simulations set it; a lab rig
    /// does not (what lets a learning loop drop the allowance was measured against the
    /// simulated plant).
    pub learn_rig: bool,
}

impl RunOptions {
    /// The rig model the loop plans against: the scenario's `[rig_model]`, or an exact rig
    /// with `ideal` (the plant is then the planner's model, and the planner is told so).
    pub fn rig_model(&self, sc: &Scenario) -> RigModel {
        if self.ideal {
            RigModel::exact()
        } else {
            sc.file.rig_model.clone()
        }
    }

    /// The options of a simulated run: the loop may learn the rig.
    pub fn simulation(mode: Mode, ideal: bool, seed: u64) -> Self {
        RunOptions {
            mode,
            ideal,
            seed,
            learn_rig: true,
        }
    }

    /// The plant a run simulates and plans against: the scenario's (its effective
    /// settings: `bias = "none"` switches the systematic effects off), or the ideal one.
    pub fn plant_params(&self, sc: &Scenario) -> PlantParams {
        if self.ideal {
            PlantParams::ideal()
        } else {
            sc.file.plant.effective()
        }
    }
}

/// Progress after each executed shot.
#[derive(Clone, Copy, Debug)]
pub struct Progress<'a> {
    /// Shots executed so far.
    pub shots: usize,
    /// The shot budget.
    pub max_shots: usize,
    /// Trees planned so far.
    pub replans: usize,
    /// Believed undercut before the shot's plan (%).
    pub belief_uc_pct: f64,
    /// The shot just executed.
    pub shot: &'a Shot,
    /// What reached the tissue, when the world knows it.
    pub delivery: Option<&'a Delivery>,
    /// True surface after it, when the world knows it.
    pub truth: Option<&'a Heightfield>,
    /// Planner's belief after it.
    pub belief: &'a Heightfield,
    /// Volumes after it.
    pub history: &'a HistoryRow,
    /// True when this shot is the first of a new plan.
    pub first_of_plan: bool,
}

/// Simulates a whole resection of `scene` (built from `scenario`) against the plant.
pub fn simulate(
    scenario: &Scenario,
    scene: &Scene,
    opts: RunOptions,
    evaluator: &dyn Evaluator,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunResult> {
    let mut world = PlantWorld::new(scenario, &scene.z0, &opts.plant_params(scenario), opts.seed)?;
    run(&mut world, scenario, scene, opts, evaluator, progress)
}

/// Runs the closed loop on `world`. `scene` (built from `scenario`) is the truth the
/// metrics are measured against, and what the planner plans on where the scans carry no
/// OCT volume (see the module docs).
pub fn run<W: World>(
    world: &mut W,
    scenario: &Scenario,
    scene: &Scene,
    opts: RunOptions,
    evaluator: &dyn Evaluator,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunResult, W::Error> {
    let t0 = Instant::now();
    let cfg = LoopConfig::new(scenario, *scene.grid(), opts);
    let first = world.scan(&cfg.grid)?;
    let mut st = State::new(&cfg, scenario, scene, &first, world.truth().as_ref())?;
    st.stats.note_fields(&first, || world.truth());
    world.note(&st.frame.event())?;
    let (mut since_scan, mut rescan_before_stopping) = (0usize, false);
    // The last plan was starved (`run.rescan_below_accepted_share`): rescan after its shots.
    let mut starved = false;
    let stop_reason = loop {
        // A replan's latency runs from here, or from the rescan's arrival.
        let mut step_t0 = Instant::now();
        if cfg.feedback() && (since_scan >= cfg.rescan_every || rescan_before_stopping || starved && since_scan > 0) {
            let scan = world.scan(&cfg.grid)?;
            step_t0 = Instant::now();
            st.stats.note_fields(&scan, || world.truth());
            let check = st.rescan(&cfg, &scan)?;
            (since_scan, rescan_before_stopping, starved) = (0, false, false);
            // Only where there is a structure the mismatch could endanger.
            let protects = st.plan_scene.constraint.iter().any(|c| c.is_finite());
            if cfg.stop_on_model_mismatch && protects && check.mismatch() {
                break StopReason::ModelMismatch;
            }
        }
        let (est, model_laser, robust) = cfg.knowledge(&st.cal);
        let planner = Planner::new(&st.plan_scene, &model_laser, &cfg.planner, evaluator).with_robustness(robust);
        let uc = metrics::compute(&st.plan_scene, &st.belief.surface.z_mm).undercut_pct;
        let plan = if uc <= cfg.stop_uc_pct {
            None
        } else if st.log.shots.len() >= cfg.max_shots {
            break StopReason::ShotBudget;
        } else {
            let plan = plan_with_retry(&cfg, &planner, &st.belief.surface, &mut st.stats);
            st.stats.replan_s.push(step_t0.elapsed().as_secs_f64());
            starved = plan.accepted_share() < cfg.rescan_below_accepted_share;
            world.note(&LoopEvent::Planned {
                replan: st.stats.replans,
                shots: plan.shots.len(),
                belief_uc_pct: uc,
                accepted_share: plan.accepted_share(),
            })?;
            Some(plan).filter(|p| !p.shots.is_empty())
        };
        let Some(plan) = plan else {
            // Done, or nothing helps: confirm on a fresh scan first.
            if cfg.feedback() && since_scan > 0 {
                rescan_before_stopping = true;
                continue;
            }
            break if uc <= cfg.stop_uc_pct {
                StopReason::TargetReached
            } else {
                StopReason::NoImprovingShot
            };
        };
        let k = cfg
            .horizon
            .min(plan.shots.len())
            .min(cfg.max_shots - st.log.shots.len());
        for (k_in_plan, shot) in plan.shots[..k].iter().enumerate() {
            // The planner chose where the beam should land; the rig is commanded that
            // point less the estimated offset.
            let commanded = est.commanded(shot);
            let delivery = world.fire(st.log.shots.len(), &commanded)?;
            let truth = world.truth();
            st.record_shot(
                &cfg,
                scene,
                (shot, &model_laser, robust),
                commanded,
                delivery,
                truth.as_ref(),
            )?;
            since_scan += 1;
            progress(st.progress(&cfg, uc, k_in_plan == 0, delivery.as_ref(), truth.as_ref()));
        }
    };
    let (truth, rig_truth) = (world.truth(), world.rig_truth());
    Ok(st.finish(&cfg, scene, stop_reason, truth, rig_truth, t0))
}

/// One tree from `surface`; when it finds no improving shot and `planner.stall_growth` is
/// above 1, one more tree that many times larger.
fn plan_with_retry(cfg: &LoopConfig, planner: &Planner, surface: &Heightfield, stats: &mut PlanStats) -> Plan {
    let nodes = cfg.planner.nodes;
    let mut plan = planner.plan_tree(surface, nodes, cfg.plan_seed(stats.replans, false));
    stats.add_tree(&plan);
    if plan.shots.is_empty() && cfg.planner.stall_growth > 1 {
        plan = planner.plan_tree(
            surface,
            nodes * cfg.planner.stall_growth,
            cfg.plan_seed(stats.replans, true),
        );
        stats.add_tree(&plan);
    }
    stats.replans += 1;
    plan
}

/// What the loop holds between its steps: what it has learned of the rig, the planning
/// frame, the belief and the scene it plans on, its counts, and what it executed.
struct State {
    cal: SelfCal,
    frame: PlanningFrame,
    belief: Belief,
    /// The scene the planner plans on now ([`PlanningFrame::scene`]).
    plan_scene: Scene,
    stats: PlanStats,
    log: Executed,
    /// The belief the current step (shots since the last scan) started from, and its
    /// shots as planned: what the next rescan is checked against.
    step_start: Heightfield,
    step_shots: Vec<mismatch::PlannedShot>,
    /// Every rescan's check.
    checks: Vec<mismatch::StepCheck>,
}

/// What the loop executed: the shots, what reached the tissue, the volumes after each.
struct Executed {
    /// The shots as commanded.
    shots: Vec<Shot>,
    /// The shots commanded since the last scan (for the self-calibration).
    since_scan: Vec<Shot>,
    deliveries: Vec<Delivery>,
    history: Vec<HistoryRow>,
    /// Cells the planner's own predictions of the executed shots put below the
    /// constraint it planned with.
    violated: Vec<bool>,
}

impl State {
    /// The state after the first scan.
    fn new(
        cfg: &LoopConfig,
        scenario: &Scenario,
        scene: &Scene,
        first: &Scan,
        truth: Option<&Heightfield>,
    ) -> Result<Self> {
        let mut cal = SelfCal::new(&cfg.rig);
        cal.forgetting = cfg.calibration_forgetting;
        let frame = PlanningFrame::from_first_scan(cfg, scenario, first)?;
        let belief = Belief::from_first_scan(cfg, &cal, first);
        let plan_scene = frame.scene(cfg, &cal, &belief);
        let log = Executed {
            shots: Vec::new(),
            since_scan: Vec::new(),
            deliveries: Vec::new(),
            history: vec![history_row(scene, 0, truth, &belief.surface.z_mm)],
            violated: vec![false; belief.surface.z_mm.len()],
        };
        Ok(State {
            step_start: belief.surface.clone(),
            cal,
            frame,
            belief,
            plan_scene,
            stats: PlanStats::default(),
            log,
            step_shots: Vec::new(),
            checks: Vec::new(),
        })
    }

    /// A rescan: the self-calibration learns from it, later OCT scans are segmented, the
    /// belief and the planning scene follow it; returns how it compares with what the
    /// step's robust samples allowed.
    fn rescan(&mut self, cfg: &LoopConfig, scan: &Scan) -> Result<mismatch::StepCheck> {
        if cfg.self_calibrate {
            self.cal.update(
                &self.belief.raw,
                &scan.surface,
                &self.log.since_scan,
                &cfg.laser,
                self.frame.noise_mm,
            );
        }
        self.stats.rescans += 1;
        self.frame.add_scan(cfg, self.stats.rescans, scan)?;
        self.belief.rescan(cfg, &self.cal, scan);
        self.plan_scene = self.frame.scene(cfg, &self.cal, &self.belief);
        self.log.since_scan.clear();
        let blind = self.belief.blind(cfg, &self.cal, scan);
        let check = mismatch::check_step(
            &self.step_start,
            &self.belief.surface,
            &blind,
            &self.step_shots,
            self.frame.noise_mm,
        );
        self.checks.push(check);
        self.step_start = self.belief.surface.clone();
        self.step_shots.clear();
        Ok(check)
    }

    /// Records `planned` (the shot, the laser as the planner modelled it and the robust
    /// spread it was accepted under), fired as `commanded`: the belief follows the model's
    /// prediction of it.
    fn record_shot(
        &mut self,
        cfg: &LoopConfig,
        scene: &Scene,
        planned: (&Shot, &Laser, Robustness),
        commanded: Shot,
        delivery: Option<Delivery>,
        truth: Option<&Heightfield>,
    ) -> Result<()> {
        let (shot, model_laser, robust) = planned;
        let (g, model) = (GridInfo::from(&cfg.grid), Model::of_laser(model_laser));
        let kshot = KernelShot::of(shot, model_laser)?;
        self.step_shots.push(mismatch::PlannedShot {
            shot: kshot,
            model,
            robust,
            index: self.log.shots.len() as u32,
        });
        let before = self.belief.apply_shot(&g, &model, &kshot);
        let after = &self.belief.surface.z_mm;
        for (i, ((&b, &a), &c)) in before.iter().zip(after).zip(&self.plan_scene.constraint).enumerate() {
            if a < b && a < c {
                self.log.violated[i] = true;
            }
        }
        let log = &mut self.log;
        log.shots.push(commanded);
        log.since_scan.push(commanded);
        log.deliveries.extend(delivery);
        log.history.push(history_row(scene, log.shots.len(), truth, after));
        Ok(())
    }

    /// The progress report after the latest shot.
    fn progress<'a>(
        &'a self,
        cfg: &LoopConfig,
        belief_uc_pct: f64,
        first_of_plan: bool,
        delivery: Option<&'a Delivery>,
        truth: Option<&'a Heightfield>,
    ) -> Progress<'a> {
        Progress {
            shots: self.log.shots.len(),
            max_shots: cfg.max_shots,
            replans: self.stats.replans,
            belief_uc_pct,
            shot: self.log.shots.last().expect("a shot was recorded"),
            delivery,
            truth,
            belief: &self.belief.surface,
            history: self.log.history.last().expect("a shot was recorded"),
            first_of_plan,
        }
    }

    /// The run's result.
    fn finish(
        self,
        cfg: &LoopConfig,
        scene: &Scene,
        stop_reason: StopReason,
        final_surface: Option<Heightfield>,
        rig_truth: Option<crate::closed_loop::world::RigTruth>,
        t0: Instant,
    ) -> RunResult {
        let estimate = cfg.estimate(&self.cal);
        let predicted = metrics::compute(scene, &self.belief.surface.z_mm);
        let robust = uncertainty::robustness(&cfg.rig, &cfg.laser, &estimate);
        let lateral_mm = uncertainty::lateral_reach_mm(&robust);
        let lti = &cfg.laser.lti;
        let r_tool_mm =
            lti.radius_mm(lti.phi_j + (cfg.laser.energy_ceiling_j() - lti.phi_j) / cfg.planner.energy_steps as f64);
        let (s, log) = (self.stats, self.log);
        let (plan_constraint_gap_mm, plan_constraint_uncovered) =
            metrics::constraint_gap(&scene.constraint, &self.plan_scene.constraint);
        RunResult {
            clearance_margin_mm: cfg.clearance_margin_mm(),
            plan_constraint_gap_mm,
            plan_constraint_uncovered,
            metrics: final_surface
                .as_ref()
                .map(|t| metrics::compute(scene, &t.z_mm))
                .unwrap_or(predicted),
            metrics_from_truth: final_surface.is_some(),
            predicted,
            predicted_violations: log.violated.iter().filter(|&&v| v).count(),
            plan_scene: self.plan_scene,
            shots: log.shots,
            deliveries: log.deliveries,
            history: log.history,
            replans: s.replans,
            rescans: s.rescans,
            stop_reason,
            evaluations: s.evaluations,
            sample_evaluations: s.sample_evaluations,
            rejected: s.rejected,
            plan_s: s.plan_s,
            replan_s: s.replan_s,
            scan_fields: s.scan_fields,
            wall_s: t0.elapsed().as_secs_f64(),
            final_surface,
            belief: self.belief.surface,
            estimate,
            rig_truth,
            calibration_steps: self.cal.steps,
            step_checks: self.checks,
            iou_ceiling: metrics::iou_ceiling(scene, r_tool_mm, lateral_mm),
            final_lateral_uncertainty_mm: lateral_mm,
        }
    }
}

/// Removed volume and IoU after shot `n`, in truth (where known) and as believed.
fn history_row(scene: &Scene, n: usize, truth: Option<&Heightfield>, belief: &[f32]) -> HistoryRow {
    let t = truth.map(|t| metrics::compute(scene, &t.z_mm));
    let b = metrics::compute(scene, belief);
    HistoryRow {
        shot: n,
        removed_volume_mm3: t.map(|t| t.removed_volume_mm3),
        predicted_removed_volume_mm3: b.removed_volume_mm3,
        iou: t.map(|t| t.iou),
        predicted_iou: b.iou,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::CpuEvaluator;
    use crate::scenario::test_scenario;

    /// `[planner]` lines for thin layers and the reference code's overcut weight: the
    /// settings of the ideal-plant tests' bounds.
    const THIN: &str = "max_shot_depth_mm = 0.5\nlambda = 2.0\n";

    fn quiet_run(sc: &Scenario, scene: &Scene, mode: Mode, ideal: bool, seed: u64) -> RunResult {
        simulate(
            sc,
            scene,
            RunOptions::simulation(mode, ideal, seed),
            &CpuEvaluator,
            &mut |_| {},
        )
        .unwrap()
    }

    #[test]
    fn ideal_feedforward_achieves_exactly_what_it_predicts() {
        // The planner's settings the bounds below were measured with (0.5 mm layers, λ 2:
        // the defaults until the planner's model carried the incidence loss). The 1.0 mm,
        // λ 3 defaults, chosen on the default plant, stall on this ideal plant's small
        // well at 28 % undercut (no shot lowers the cost): docs/robust-planning.md.
        let sc = test_scenario(&format!("[planner]\nnodes = 1500\n{THIN}[run]\nstop_uc_pct = 20.0\n"));
        let scene = sc.build_scene(2).unwrap();
        let r = quiet_run(&sc, &scene, Mode::Feedforward, true, 2);
        // The plant cuts with its own code (f64, exact profile), the planner's belief with
        // the kernels (f32, profile polynomial): equal to rounding, not bit for bit.
        let truth = r.final_surface.as_ref().expect("a simulation has a truth");
        let worst = truth
            .z_mm
            .iter()
            .zip(&r.belief.z_mm)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "{worst}");
        for (a, b) in [
            (r.metrics.iou, r.predicted.iou),
            (r.metrics.undercut_pct, r.predicted.undercut_pct),
            (r.metrics.overcut_pct, r.predicted.overcut_pct),
        ] {
            assert!((a - b).abs() < 1e-4, "{:?} vs {:?}", r.metrics, r.predicted);
        }
        // The run ends on the objective or when no shot lowers the cost, never on the shot
        // budget. Which of the two is a matter of the last hundredth of a percent here (this
        // seed stopped at 19.99 % before the kernels' profile polynomial, at 20.08 % after;
        // seeds 4 and 6 stall near 20.9 % either way), so the bound allows a stall near it.
        assert!(
            matches!(r.stop_reason, StopReason::TargetReached | StopReason::NoImprovingShot),
            "{:?}",
            r.stop_reason
        );
        assert!(r.metrics.undercut_pct <= 21.0 && r.metrics.iou > 0.6, "{:?}", r.metrics);
        if r.stop_reason == StopReason::TargetReached {
            assert!(r.metrics.undercut_pct <= 20.0);
        }
        assert_eq!(
            (r.rescans, r.predicted_violations, r.metrics.constraint_violations),
            (0, 0, 0)
        );
    }

    #[test]
    fn feedback_rescans_and_stops_on_a_fresh_scan() {
        let sc = test_scenario("[planner]\nnodes = 1000\n[run]\nrescan_every = 4\nstop_uc_pct = 30.0\n");
        let scene = sc.build_scene(4).unwrap();
        let mut seen = 0;
        let r = simulate(
            &sc,
            &scene,
            RunOptions::simulation(Mode::Feedback, false, 4),
            &CpuEvaluator,
            &mut |p| seen = p.shots,
        )
        .unwrap();
        assert_eq!(seen, r.shots.len());
        assert_eq!(r.deliveries.len(), r.shots.len(), "the plant reports every delivery");
        assert!(
            r.rescans >= r.shots.len() / 4,
            "{} rescans for {} shots",
            r.rescans,
            r.shots.len()
        );
        // Either stop is decided on a fresh scan. (Which one is a matter of the robust
        // spread: with heat build-up and drift in it, this seed's last tree found no shot
        // whose mean over the samples lowers the cost.)
        assert!(
            matches!(r.stop_reason, StopReason::TargetReached | StopReason::NoImprovingShot),
            "{:?}",
            r.stop_reason
        );
        assert!(
            r.replans > 1 && r.rescans > 1,
            "{} replans, {} rescans",
            r.replans,
            r.rescans
        );
        // The stop was decided on a scan of the true surface, so the belief it stopped on
        // is close to the truth: within 2 points of undercut (this seed: 31.6 % believed,
        // 32.1 % true). Where the run stops is the planner's business: with the offset
        // learned only once two steps have measured it (`selfcal::MIN_OFFSET_STEPS`) this
        // seed ends at 32 %, against its 30 % target (bound history: < 30 on the old
        // plant, < 32 until the offset waited for a second step).
        assert!(
            (r.metrics.undercut_pct - r.predicted.undercut_pct).abs() < 2.0 && r.metrics.undercut_pct < 35.0,
            "{:?} {:?}",
            r.metrics,
            r.predicted
        );
    }

    #[test]
    fn shot_budget_stops_the_run_and_says_so() {
        let sc = test_scenario("[planner]\nnodes = 500\n[run]\nmax_shots = 4\nstop_uc_pct = 0.0\n");
        let scene = sc.build_scene(1).unwrap();
        let r = quiet_run(&sc, &scene, Mode::Feedforward, false, 1);
        assert_eq!((r.shots.len(), r.stop_reason), (4, StopReason::ShotBudget));
    }

    #[test]
    fn when_nothing_helps_the_run_stops_with_no_improving_shot() {
        // Stop value 0 % on a well whose corners a round crater cannot clear without
        // overcutting: the planner must end, and say why, instead of looping.
        let sc = test_scenario(&format!(
            "[planner]\nnodes = 600\nstall_growth = 2\n{THIN}[run]\nstop_uc_pct = 0.0\nmax_shots = 400\n"
        ));
        let scene = sc.build_scene(1).unwrap();
        let r = quiet_run(&sc, &scene, Mode::Feedforward, true, 1);
        assert_eq!(r.stop_reason, StopReason::NoImprovingShot);
        assert!(
            r.shots.len() < 400 && r.metrics.undercut_pct < 21.0,
            "{} shots, {:?}",
            r.shots.len(),
            r.metrics
        );
    }

    #[test]
    fn same_seed_same_run() {
        let sc = test_scenario("[planner]\nnodes = 800\n[run]\nstop_uc_pct = 40.0\n");
        let scene = sc.build_scene(3).unwrap();
        let go = || {
            simulate(
                &sc,
                &scene,
                RunOptions::simulation(Mode::Feedback, false, 3),
                &CpuEvaluator,
                &mut |_| {},
            )
            .unwrap()
        };
        let (a, b) = (go(), go());
        assert_eq!(a.final_surface, b.final_surface);
        assert_eq!(a.shots, b.shots);
    }

    #[test]
    fn oct_scans_drive_the_loop_and_the_segmented_constraint_protects_the_sphere() {
        let sc = test_scenario(
            "[[structures]]\nkind = \"sphere\"\ncenter_mm = [0.0, 0.0]\nradius_mm = 1.0\ntop_below_surface_mm = 0.5\n\
             [planner]\nnodes = 400\n[run]\nrescan_every = 4\nmax_shots = 10\n\
             [scan]\nsource = \"oct\"\nascans_per_cell = 2\ndepth_mm = 2.2\n",
        );
        let scene = sc.build_scene(5).unwrap();
        let go = || quiet_run(&sc, &scene, Mode::Feedback, false, 5);
        let r = go();
        assert!(
            r.rescans >= 1 && !r.shots.is_empty(),
            "{} rescans, {} shots",
            r.rescans,
            r.shots.len()
        );
        // The planner's constraint came from the scan: finite over the sphere, never below
        // the true one there, and not the true field itself.
        let g = scene.grid();
        let centre = g.index(g.nx / 2, g.ny / 2);
        assert!(
            r.plan_constraint()[centre] >= scene.constraint[centre] - 0.02,
            "{} vs {}",
            r.plan_constraint()[centre],
            scene.constraint[centre]
        );
        assert_ne!(r.plan_constraint(), &scene.constraint[..]);
        assert_eq!(r.metrics.constraint_violations, 0);
        assert_eq!(r.final_surface, go().final_surface, "seeded");
    }

    /// Craters cut below the bottom of the scanned field (a 1.5 mm well, a scan reaching
    /// 1.25 mm below 0.3 mm above the highest initial height) are blind to the OCT, and the
    /// scan's fill from their neighbours reads them high. The loop keeps its model's
    /// prediction there. An ideal plant isolates that: the prediction is then exact. When the
    /// loop trusted the fill, the planner fired into the same cells again and again: 7.0 mm
    /// below the objective and %OC 144 on this case, against 0.88 mm and 17.6 with the
    /// prediction kept (the rest is walls the scan reads high).
    #[test]
    fn a_scan_that_cannot_see_the_floor_does_not_drill_through_it() {
        // Thin layers (THIN): a 1 mm layer alone reaches 1 mm below a cell's target.
        let sc = test_scenario(&format!(
            "[planner]\nnodes = 400\n{THIN}[run]\nrescan_every = 3\nmax_shots = 30\n\
             [scan]\nsource = \"oct\"\nascans_per_cell = 2\ndepth_mm = 1.25\n",
        ));
        let scene = sc.build_scene(5).unwrap();
        let r = quiet_run(&sc, &scene, Mode::Feedback, true, 5);
        let truth = r.final_surface.as_ref().expect("a simulation has a truth");
        let bottom = scene.z0.min_max().1 + 0.3 - 1.25;
        let below = truth.z_mm.iter().filter(|&&z| z < bottom).count();
        assert!(below > 300, "the case must cut below the field: {below} cells");
        let deepest = (0..truth.z_mm.len())
            .filter(|&i| scene.target[i] < scene.z0.z_mm[i])
            .map(|i| scene.target[i] - truth.z_mm[i])
            .fold(0.0f32, f32::max);
        assert!(deepest < 1.5, "cut {deepest:.2} mm below the objective");
        assert!(r.metrics.overcut_pct < 40.0, "%OC {:.1}", r.metrics.overcut_pct);
    }

    /// The planner cannot see the truth: the loop is handed a "truth" scene whose initial
    /// surface, objective, constraint and ROI are all wrong, in both scan modes, and plans
    /// exactly the same shots as with the real one (only the metrics change).
    #[test]
    fn the_planner_never_sees_the_true_surface_objective_or_constraint() {
        for extra in [
            "[run]\nrescan_every = 3\nmax_shots = 6\n",
            "[run]\nrescan_every = 3\nmax_shots = 4\n[scan]\nsource = \"oct\"\nascans_per_cell = 2\ndepth_mm = 2.2\n",
        ] {
            let sc = test_scenario(&format!(
                "[[structures]]\nkind = \"sphere\"\ncenter_mm = [1.0, 0.0]\nradius_mm = 0.8\ntop_below_surface_mm = 0.8\n\
                 [planner]\nnodes = 300\n{extra}"
            ));
            let scene = sc.build_scene(7).unwrap();
            let opts = RunOptions::simulation(Mode::Feedback, false, 7);
            let g = *scene.grid();
            let wrong = Scene {
                z0: Heightfield::from_fn(g, |x, y| (0.4 + 0.1 * x - 0.05 * y) as f32),
                target: scene.target.iter().map(|t| t - 0.7).collect(),
                constraint: vec![-0.3; g.len()],
                roi: vec![1.0; g.len()],
                outline_mm: vec![[9.0, 9.0]],
            };
            let go = |truth: &Scene| {
                let mut w = PlantWorld::new(&sc, &scene.z0, &opts.plant_params(&sc), 7).unwrap();
                run(&mut w, &sc, truth, opts, &CpuEvaluator, &mut |_| {}).unwrap()
            };
            let (a, b) = (go(&scene), go(&wrong));
            assert!(!a.shots.is_empty(), "{extra}");
            assert_eq!(a.shots, b.shots, "{extra}");
            assert_eq!(a.plan_scene.target, b.plan_scene.target, "{extra}");
            assert_eq!(a.plan_scene.constraint, b.plan_scene.constraint, "{extra}");
            assert_eq!(a.plan_scene.roi, b.plan_scene.roi, "{extra}");
            assert_ne!(a.metrics, b.metrics, "the metrics do use the truth");
            // And what it planned on is not the truth either: the scan's surface differs
            // from the true one (speckle, repositioning).
            assert_ne!(a.plan_scene.z0, scene.z0, "{extra}");
        }
    }

    /// What the loop asked of a world, in order.
    #[derive(Debug, PartialEq)]
    enum Asked {
        Scan,
        Fire,
        Plan { shots: usize, accepted_share: f64 },
    }

    /// The simulated plant, with every request recorded in order.
    struct Recording {
        inner: PlantWorld,
        asked: Vec<Asked>,
    }

    impl World for Recording {
        type Error = crate::EngineError;
        fn scan(&mut self, grid: &crate::model::heightfield::Grid) -> Result<crate::closed_loop::world::Scan> {
            self.asked.push(Asked::Scan);
            self.inner.scan(grid)
        }
        fn fire(&mut self, index: usize, shot: &Shot) -> Result<Option<Delivery>> {
            self.asked.push(Asked::Fire);
            self.inner.fire(index, shot)
        }
        fn truth(&self) -> Option<Heightfield> {
            self.inner.truth()
        }
        fn note(&mut self, event: &LoopEvent) -> Result<()> {
            if let LoopEvent::Planned {
                shots, accepted_share, ..
            } = *event
            {
                self.asked.push(Asked::Plan { shots, accepted_share });
            }
            Ok(())
        }
    }

    #[test]
    fn a_starved_plan_is_followed_by_a_rescan() {
        // A sphere under the tumour, so the robust check rejects candidates; the threshold
        // set high enough that plans of this small scene count as starved (the default,
        // 1e-3, is met by the uncalibrated first plans of subsurface_sphere: too slow a
        // scene for a debug test).
        let toml = |share: f64| {
            format!(
                "[[structures]]\nkind = \"sphere\"\ncenter_mm = [0.0, 0.0]\nradius_mm = 1.0\ntop_below_surface_mm = 0.6\n\
                 [planner]\nnodes = 400\n[run]\nrescan_every = 6\nmax_shots = 14\nstop_uc_pct = 0.0\n\
                 rescan_below_accepted_share = {share}\n"
            )
        };
        let go = |share: f64| {
            let sc = test_scenario(&toml(share));
            let scene = sc.build_scene(4).unwrap();
            let opts = RunOptions::simulation(Mode::Feedback, false, 4);
            let mut w = Recording {
                inner: PlantWorld::new(&sc, &scene.z0, &opts.plant_params(&sc), 4).unwrap(),
                asked: Vec::new(),
            };
            run(&mut w, &sc, &scene, opts, &CpuEvaluator, &mut |_| {}).unwrap();
            w.asked
        };
        let floor = 0.999;
        let asked = go(floor);
        let mut starved_with_shots = 0;
        for (i, a) in asked.iter().enumerate() {
            let Asked::Plan { shots, accepted_share } = *a else {
                continue;
            };
            let fired = asked[i + 1..].iter().take_while(|a| **a == Asked::Fire).count();
            let next = asked.get(i + 1 + fired);
            if accepted_share < floor && fired > 0 {
                starved_with_shots += 1;
                // Its shots, then a scan (or the end of the run at the shot budget).
                assert!(
                    matches!(next, Some(Asked::Scan) | None),
                    "plan {i} (share {accepted_share}, {shots} shots, {fired} fired) then {next:?}: {asked:?}"
                );
            }
        }
        assert!(starved_with_shots >= 2, "no starved plan to check: {asked:?}");
        // Off, the same scene rescans only every 6 shots: the rule is what made the scans.
        let scans = |a: &[Asked]| a.iter().filter(|a| **a == Asked::Scan).count();
        assert!(scans(&asked) > scans(&go(0.0)), "{asked:?}");
    }

    /// A world that counts what the loop asks of it: the loop, not the world, owns the
    /// rescan cadence and the stop rules.
    struct Counting {
        inner: PlantWorld,
        scans: usize,
        fired: Vec<usize>,
        events: Vec<LoopEvent>,
    }

    impl World for Counting {
        type Error = crate::EngineError;
        fn scan(&mut self, grid: &crate::model::heightfield::Grid) -> Result<crate::closed_loop::world::Scan> {
            self.scans += 1;
            self.inner.scan(grid)
        }
        fn fire(&mut self, index: usize, shot: &Shot) -> Result<Option<Delivery>> {
            self.fired.push(index);
            self.inner.fire(index, shot)
        }
        fn truth(&self) -> Option<Heightfield> {
            None
        }
        fn note(&mut self, event: &LoopEvent) -> Result<()> {
            self.events.push(event.clone());
            Ok(())
        }
    }

    #[test]
    fn a_world_without_truth_gets_belief_metrics_and_every_scan_and_shot_goes_through_it() {
        let sc = test_scenario("[planner]\nnodes = 600\n[run]\nrescan_every = 3\nstop_uc_pct = 30.0\n");
        let scene = sc.build_scene(2).unwrap();
        // A world without truth stands for a lab rig: the loop does not learn the rig there.
        let opts = RunOptions {
            learn_rig: false,
            ..RunOptions::simulation(Mode::Feedback, false, 2)
        };
        let mut w = Counting {
            inner: PlantWorld::new(&sc, &scene.z0, &opts.plant_params(&sc), 2).unwrap(),
            scans: 0,
            fired: Vec::new(),
            events: Vec::new(),
        };
        let r = run(&mut w, &sc, &scene, opts, &CpuEvaluator, &mut |_| {}).unwrap();
        assert!(!r.metrics_from_truth && r.final_surface.is_none());
        assert_eq!(r.metrics, r.predicted);
        assert_eq!(w.fired, (0..r.shots.len()).collect::<Vec<_>>());
        assert_eq!(w.scans, r.rescans + 1);
        assert!(r.history.iter().all(|h| h.iou.is_none()));
        let plans = w
            .events
            .iter()
            .filter(|e| matches!(e, LoopEvent::Planned { .. }))
            .count();
        assert_eq!(plans, r.replans);
        assert!(matches!(
            w.events[0],
            LoopEvent::Constraint {
                source: "declared structures on the first scan",
                ..
            }
        ));
    }
}
