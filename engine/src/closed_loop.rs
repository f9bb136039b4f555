//! The closed loop (SPEC §3, §6): scan, plan, cut, rescan, re-plan — written once, for
//! every [`World`] (the simulated plant of `rats run`, the rig of `rats run --rig`).
//!
//! - **Feedforward**: the planner's belief starts from the initial scan and is only ever
//!   advanced by the model's prediction of each shot.
//! - **Feedback**: after every `rescan_every` shots the world is rescanned and the belief
//!   replaced by the scan; before stopping, a stale belief is refreshed by a last scan.
//! - **What the planner plans on**: when the initial scan is an OCT volume the objective is
//!   laid on the scanned surface and the constraint comes from segmenting that scan;
//!   otherwise the scene's objective and constraint are used. With
//!   `[constraint] plant_allowance` (unset: on unless a simulated loop learns the rig —
//!   feedback, self-calibration and robust samples; always off with an ideal plant) the planner
//!   respects [`worst_case_constraint`] instead, recomputed from every new scan.
//! - Each tree's best path is executed for at most `horizon` shots (receding horizon).
//! - **Stop rules**: the believed undercut reaches `stop_uc_pct` (confirmed on a fresh
//!   scan in feedback mode), no sampled shot lowers the cost even in a tree
//!   `stall_growth` times larger (also confirmed on a fresh scan), or the shot budget.
//!
//! Metrics use the world's truth when it has one (simulations) and the planner's belief
//! otherwise (a real rig); the planner never sees the truth.

use crate::allowance::worst_case_constraint;
use crate::error::Result;
use crate::heightfield::Heightfield;
use crate::kernels::{self, GridInfo, KernelShot, Model};
use crate::metrics::{self, Metrics};
use crate::oct::SegmentParams;
use crate::planner::{Evaluator, Planner};
use crate::plant::{Delivery, PlantParams};
use crate::plant_world::PlantWorld;
use crate::rng::derive_seed;
use crate::scenario::{Mode, Scenario};
use crate::scene::Scene;
use crate::selfcal::{self, SelfCal, StepFit};
use crate::shot::Shot;
use crate::uncertainty::{self, RigEstimate};
use crate::world::{LoopEvent, RigTruth, World};
use serde::Serialize;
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
}

impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            StopReason::TargetReached => "target_reached",
            StopReason::NoImprovingShot => "no_improving_shot",
            StopReason::ShotBudget => "shot_budget",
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
}

impl RunOptions {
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

/// Removed volume and IoU after a shot, in truth (where known) and as the planner believes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct HistoryRow {
    /// Shots executed so far.
    pub shot: usize,
    /// True removed volume (mm³); `None` on a real rig.
    pub removed_volume_mm3: Option<f64>,
    /// Removed volume of the planner's belief (mm³).
    pub predicted_removed_volume_mm3: f64,
    /// True IoU; `None` on a real rig.
    pub iou: Option<f64>,
    /// Believed IoU.
    pub predicted_iou: f64,
}

/// Everything a run produced.
#[derive(Clone, Debug)]
pub struct RunResult {
    /// Executed shots in order.
    pub shots: Vec<Shot>,
    /// What reached the tissue, one per shot, when the world reports it (simulations);
    /// empty otherwise.
    pub deliveries: Vec<Delivery>,
    /// Volumes after every shot (row 0: before the first).
    pub history: Vec<HistoryRow>,
    /// Trees planned.
    pub replans: usize,
    /// Rescans taken (the initial scan not counted).
    pub rescans: usize,
    /// Why the run ended.
    pub stop_reason: StopReason,
    /// Metrics of the true final surface; of the belief when the world has no truth
    /// (see [`RunResult::metrics_from_truth`]).
    pub metrics: Metrics,
    /// Whether [`RunResult::metrics`] come from the truth.
    pub metrics_from_truth: bool,
    /// Metrics of the planner's final belief.
    pub predicted: Metrics,
    /// Cells the planner's own predictions of the executed shots put below the constraint
    /// it planned with.
    pub predicted_violations: usize,
    /// The scene the planner planned on (objective laid on the scan, planning constraint).
    pub plan_scene: Scene,
    /// Candidate evaluations over all trees.
    pub evaluations: u64,
    /// Candidates × their perturbation samples over all trees (what the device evaluates;
    /// the CPU twins skip the samples that cannot change a verdict).
    pub sample_evaluations: u64,
    /// Candidates rejected because a sample crossed the constraint, over all trees.
    pub rejected: u64,
    /// Seconds spent planning.
    pub plan_s: f64,
    /// Seconds of the whole run.
    pub wall_s: f64,
    /// The true final surface, when the world knows it.
    pub final_surface: Option<Heightfield>,
    /// The planner's final belief.
    pub belief: Heightfield,
    /// What the loop learned of the rig by the end.
    pub estimate: RigEstimate,
    /// The rig's true offset and energy scale, where the world knows them.
    pub rig_truth: Option<RigTruth>,
    /// The self-calibration's steps.
    pub calibration_steps: Vec<StepFit>,
    /// The IoU a flat-topped tool of the smallest crater radius could reach without
    /// overcut, with the run's final lateral uncertainty (`metrics::iou_ceiling`).
    pub iou_ceiling: f64,
    /// That lateral uncertainty (mm).
    pub final_lateral_uncertainty_mm: f64,
}

impl RunResult {
    /// The constraint the planner planned with (worst-case and/or scan-derived).
    pub fn plan_constraint(&self) -> &[f32] {
        &self.plan_scene.constraint
    }

    /// The `metrics.json` object, a contract other tools read: `scenario, mode, seed,
    /// ideal, backend, shots, replans, rescans, stop_reason, metrics_from, rmse_mm,
    /// mae_mm, overcut_pct, undercut_pct, iou, objective_volume_mm3, removed_volume_mm3,
    /// collateral_mm3, max_overcut_mm, predicted_iou, predicted_constraint_violations, true_constraint_violations,
    /// evaluations, sample_evaluations, rejected_candidates, evaluations_per_s, wall_s, grid`.
    pub fn metrics_json(
        &self,
        scenario: &str,
        mode: Mode,
        seed: u64,
        ideal: bool,
        backend: &str,
        grid: &crate::heightfield::Grid,
    ) -> serde_json::Value {
        let m = &self.metrics;
        serde_json::json!({
            "scenario": scenario,
            "mode": mode.to_string(),
            "seed": seed,
            "ideal": ideal,
            "backend": backend,
            "shots": self.shots.len(),
            "replans": self.replans,
            "rescans": self.rescans,
            "stop_reason": self.stop_reason.to_string(),
            "metrics_from": if self.metrics_from_truth { "truth" } else { "belief" },
            "rmse_mm": m.rmse_mm,
            "mae_mm": m.mae_mm,
            "overcut_pct": m.overcut_pct,
            "undercut_pct": m.undercut_pct,
            "iou": m.iou,
            "objective_volume_mm3": m.objective_volume_mm3,
            "removed_volume_mm3": m.removed_volume_mm3,
            "collateral_mm3": m.collateral_mm3,
            "max_overcut_mm": m.max_overcut_mm,
            "predicted_iou": self.predicted.iou,
            "predicted_constraint_violations": self.predicted_violations,
            "true_constraint_violations": if self.metrics_from_truth { serde_json::json!(m.constraint_violations) } else { serde_json::Value::Null },
            "estimated_offset_mm": self.estimate.offset_mm,
            "estimated_offset_sd_mm": self.estimate.offset_sd_mm,
            "true_offset_mm": self.rig_truth.map(|t| t.offset_mm),
            "estimated_energy_scale": self.estimate.delivered_energy_scale,
            "estimated_energy_scale_sd": self.estimate.delivered_energy_scale_sd,
            "planner_energy_scale": self.estimate.energy_scale,
            "planner_energy_scale_sd": self.estimate.energy_scale_sd,
            "true_energy_scale": self.rig_truth.map(|t| t.energy_scale),
            "estimated_shape_scale": self.estimate.shape_scale,
            "calibration_steps": self.calibration_steps.len(),
            "iou_ceiling": self.iou_ceiling,
            "final_lateral_uncertainty_mm": self.final_lateral_uncertainty_mm,
            "evaluations": self.evaluations,
            "sample_evaluations": self.sample_evaluations,
            "rejected_candidates": self.rejected,
            "evaluations_per_s": self.evaluations as f64 / self.plan_s.max(1e-9),
            "wall_s": self.wall_s,
            "grid": grid,
        })
    }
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
    let f = &scenario.file;
    let laser = scenario.laser();
    let plant_params = opts.plant_params(scenario);
    let grid = *scene.grid();
    let learn = f.run.self_calibrate;
    let mut cal = SelfCal::new(&plant_params);
    let first = world.scan(&grid)?;
    // What the planner plans on, never the truth: the objective laid on the first scan's
    // surface, the ROI drawn around it, and the constraint segmented from that scan (an
    // OCT volume) or, where the scan is a surface only, the scenario's structures as
    // declared placed on the scanned surface (a preoperative plan registered to the
    // scan). All in the first scan's frame, moved into the estimated truth frame at every
    // replan.
    let from_scan = first.oct.is_some();
    let gseed = scenario.geometry_seed(opts.seed);
    // The robust samples replace the worst-case box where the loop learns the rig, in
    // simulation: on a real rig (no truth) the box stays unless the scenario turns it off,
    // since what let the learning loop drop it was measured against the simulated plant.
    let learns = opts.mode == Mode::Feedback && learn && f.planner.robust_samples > 1 && world.truth().is_some();
    // The segmented constraint is grown laterally by the scan's repositioning error unless
    // the loop learns the rig: there every scan is placed by registration and the beam's
    // offset is learned against the first scan's frame, so where a shot lands relative to
    // the segmented structure is uncertain only by the offset estimate's sd, the per-shot
    // jitter and the frame's sd, which the robust samples draw (`uncertainty::robustness`).
    // Growing the constraint as well counted the same error twice (on the bearing's
    // flanks, slope ≈ 1, it raised the constraint by about the growth, 0.1–0.14 mm).
    let lateral_allowance_mm = if learns {
        0.0
    } else {
        plant_params.reposition_mm[0] + 3.0 * plant_params.reposition_mm[1]
    };
    let segment_params = |k: u64| SegmentParams {
        margin_mm: f.constraint.margin_mm,
        lateral_allowance_mm,
        shadow_bound: f.scan.shadow_bound,
        seed: derive_seed(opts.seed, "oct-segment", k),
        ..Default::default()
    };
    let (plan_z0, raw_target, outline, base_constraint, seg_allowance, source) = match &first.oct {
        Some(o) => {
            let (c, allowance) = o.constraint(&grid, &segment_params(0))?;
            let (t, outline) = scenario.objective_on(&first.surface, gseed);
            (first.surface.clone(), t, outline, c, allowance, "segmented first scan")
        }
        None => {
            let (t, outline) = scenario.objective_on(&first.surface, gseed);
            let c = scenario.constraint_on(&first.surface)?;
            (
                first.surface.clone(),
                t,
                outline,
                c,
                0.0,
                "declared structures on the first scan",
            )
        }
    };
    let raw_roi = scenario.roi_on(&first.surface, &raw_target, &base_constraint);
    world.note(&LoopEvent::Constraint {
        protected_cells: base_constraint.iter().filter(|c| c.is_finite()).count(),
        source,
    })?;
    let noise_mm = plant_params.speckle_sd_mm.max(if from_scan { 0.01 } else { 0.0 });
    let mut raw_prev = first.surface;
    let mut raw_below = first.below_mm;
    let allowance = f.constraint.allowance(learns) && !opts.ideal;
    // The scene the planner plans on, in the estimated truth frame: the first scan's
    // objective and constraint (OCT) moved by the first scan's estimated position, the
    // constraint (or its worst case against the plant) raised by the current scan's own
    // error (the true surface may lie that much below the belief).
    // Later OCT scans are segmented too (`scan.resegment`): where a structure is seen in
    // two scans its constraint is the lower of their upper bounds (a flank hidden under
    // thick tissue in the first scan shows once the tissue above it is cut); where only one
    // scan sees it, that one.
    let mut later_constraints: Vec<(usize, Vec<f32>, f64)> = Vec::new();
    let plan_scene_for = |cal: &SelfCal, later: &[(usize, Vec<f32>, f64)], belief: &Heightfield, below: &[f32]| {
        let pos = |k: usize| {
            if learn {
                cal.scan_position(k)
            } else {
                [0.0; 2]
            }
        };
        let d0 = pos(0);
        let z0 = selfcal::to_truth_frame(&plan_z0, d0);
        let target = selfcal::shift_values(&grid, &raw_target, d0);
        let roi = selfcal::shift_values(&grid, &raw_roi, d0);
        let mut base = selfcal::constraint_to_truth_frame(&grid, &base_constraint, d0);
        let mut a = seg_allowance as f32;
        for (k, ck, ak) in later {
            let ck = selfcal::constraint_to_truth_frame(&grid, ck, pos(*k));
            for (b, c) in base.iter_mut().zip(&ck) {
                *b = if b.is_finite() && c.is_finite() {
                    b.min(*c)
                } else {
                    b.max(*c)
                };
            }
            a = a.max(*ak as f32);
        }
        let mut c = if allowance {
            worst_case_constraint(&grid, &base, &belief.z_mm, &plant_params, &laser)
        } else {
            base
        };
        // The segmentation's allowance for its own error and the scan's error below the
        // belief are independent: they add in quadrature.
        for (c, b) in c.iter_mut().zip(below) {
            if c.is_finite() {
                *c += (a * a + b * b).sqrt() - a;
            }
        }
        Scene::new(z0, target, c, roi, outline.clone())
    };
    // The belief: the latest scan moved into the estimated truth frame.
    let scan_frame = |cal: &SelfCal| if learn { cal.latest_position() } else { [0.0; 2] };
    let belief_of = |cal: &SelfCal, raw: &Heightfield, below: &[f32]| {
        let d = scan_frame(cal);
        (selfcal::to_truth_frame(raw, d), selfcal::shift_values(&grid, below, d))
    };
    let (mut belief, scan_below) = belief_of(&cal, &raw_prev, &raw_below);
    // A lower bound of the true surface: at every scan the lower of the scan's own bound
    // and the model's prediction of the surface from the previous scan and the shots
    // since (an OCT misses pits narrower than its lateral resolution that the shots just
    // cut; the model does not). Cut with every shot like the belief.
    let mut low: Vec<f32> = belief.z_mm.iter().zip(&scan_below).map(|(z, b)| z - b).collect();
    let below_of = |belief: &Heightfield, low: &[f32]| -> Vec<f32> {
        belief.z_mm.iter().zip(low).map(|(z, l)| (z - l).max(0.0)).collect()
    };
    let mut below = below_of(&belief, &low);
    let mut plan_scene = plan_scene_for(&cal, &later_constraints, &belief, &below);
    let mut since_scan = 0usize;
    let mut commanded_since_scan: Vec<Shot> = Vec::new();
    let mut shots: Vec<Shot> = Vec::new();
    let mut deliveries: Vec<Delivery> = Vec::new();
    let (mut replans, mut rescans, mut evaluations, mut plan_s) = (0usize, 0usize, 0u64, 0.0f64);
    let (mut sample_evaluations, mut rejected) = (0u64, 0u64);
    let mut violated = vec![false; grid.len()];
    let record = |n: usize, truth: Option<&Heightfield>, belief: &[f32]| {
        let t = truth.map(|t| metrics::compute(scene, &t.z_mm));
        let b = metrics::compute(scene, belief);
        HistoryRow {
            shot: n,
            removed_volume_mm3: t.map(|t| t.removed_volume_mm3),
            predicted_removed_volume_mm3: b.removed_volume_mm3,
            iou: t.map(|t| t.iou),
            predicted_iou: b.iou,
        }
    };
    let mut history = vec![record(0, world.truth().as_ref(), &belief.z_mm)];
    let horizon = match opts.mode {
        Mode::Feedforward => f.planner.horizon,
        Mode::Feedback => f.planner.horizon.min(f.run.rescan_every),
    };
    let stop_reason = loop {
        if opts.mode == Mode::Feedback && since_scan >= f.run.rescan_every {
            let scan = world.scan(&grid)?;
            if learn {
                cal.update(&raw_prev, &scan.surface, &commanded_since_scan, &laser, noise_mm);
            }
            if let (Some(o), true) = (&scan.oct, f.scan.resegment) {
                let k = rescans + 1;
                let (c, a) = o.constraint(&grid, &segment_params(k as u64))?;
                later_constraints.push((k, c, a));
            }
            commanded_since_scan.clear();
            (raw_prev, raw_below) = (scan.surface, scan.below_mm);
            let (b, scan_below) = belief_of(&cal, &raw_prev, &raw_below);
            let predicted = std::mem::replace(&mut belief, b);
            let blind: Vec<f32> = scan.blind.iter().map(|&b| b as u8 as f32).collect();
            let blind = selfcal::shift_values(&grid, &blind, scan_frame(&cal));
            trust_model_where_blind(&mut belief.z_mm, &predicted.z_mm, &blind);
            for (((l, z), sb), p) in low.iter_mut().zip(&belief.z_mm).zip(&scan_below).zip(&predicted.z_mm) {
                *l = (z - sb).min(*p);
            }
            below = below_of(&belief, &low);
            since_scan = 0;
            rescans += 1;
            plan_scene = plan_scene_for(&cal, &later_constraints, &belief, &below);
        }
        let est = if learn {
            cal.estimate()
        } else {
            RigEstimate::prior(&plant_params)
        };
        let model_laser = est.laser(&laser, learn);
        let robust = uncertainty::robustness(&plant_params, &laser, &est);
        let planner = Planner::new(&plan_scene, &model_laser, &f.planner, evaluator).with_robustness(robust);
        let uc = metrics::compute(&plan_scene, &belief.z_mm).undercut_pct;
        if uc <= f.run.stop_uc_pct {
            if opts.mode == Mode::Feedback && since_scan > 0 {
                since_scan = f.run.rescan_every; // confirm with a fresh scan first
                continue;
            }
            break StopReason::TargetReached;
        }
        if shots.len() >= f.run.max_shots {
            break StopReason::ShotBudget;
        }
        let mut plan = planner.plan_tree(&belief, f.planner.nodes, derive_seed(opts.seed, "plan", replans as u64));
        evaluations += plan.evaluations;
        sample_evaluations += plan.sample_evaluations;
        rejected += plan.rejected;
        plan_s += plan.wall_s;
        if plan.shots.is_empty() && f.planner.stall_growth > 1 {
            plan = planner.plan_tree(
                &belief,
                f.planner.nodes * f.planner.stall_growth,
                derive_seed(opts.seed, "plan-retry", replans as u64),
            );
            evaluations += plan.evaluations;
            sample_evaluations += plan.sample_evaluations;
            rejected += plan.rejected;
            plan_s += plan.wall_s;
        }
        replans += 1;
        world.note(&LoopEvent::Planned {
            replan: replans,
            shots: plan.shots.len(),
            belief_uc_pct: uc,
        })?;
        if plan.shots.is_empty() {
            if opts.mode == Mode::Feedback && since_scan > 0 {
                since_scan = f.run.rescan_every;
                continue;
            }
            break StopReason::NoImprovingShot;
        }
        let g = GridInfo::from(&grid);
        let model = Model::from(&model_laser.lti);
        let k = horizon.min(plan.shots.len()).min(f.run.max_shots - shots.len());
        for (k_in_plan, shot) in plan.shots[..k].iter().enumerate() {
            // The planner chose where the beam should land; the rig is commanded that
            // point less the estimated offset.
            let commanded = est.commanded(shot);
            let delivery = world.fire(shots.len(), &commanded)?;
            commanded_since_scan.push(commanded);
            let (lo, hi) = belief.min_max();
            let before = belief.z_mm.clone();
            let kshot = KernelShot::of(shot, &model_laser)?;
            kernels::apply_shot(&g, &model, &mut belief.z_mm, &kshot, lo, hi);
            let (llo, lhi) = min_max(&low);
            kernels::apply_shot(&g, &model, &mut low, &kshot, llo, lhi);
            for i in 0..before.len() {
                if belief.z_mm[i] < before[i] && belief.z_mm[i] < plan_scene.constraint[i] {
                    violated[i] = true;
                }
            }
            shots.push(commanded);
            deliveries.extend(delivery);
            let truth = world.truth();
            history.push(record(shots.len(), truth.as_ref(), &belief.z_mm));
            since_scan += 1;
            progress(Progress {
                shots: shots.len(),
                max_shots: f.run.max_shots,
                replans,
                belief_uc_pct: uc,
                shot: &commanded,
                delivery: delivery.as_ref(),
                truth: truth.as_ref(),
                belief: &belief,
                history: history.last().expect("just pushed"),
                first_of_plan: k_in_plan == 0,
            });
        }
    };
    let final_surface = world.truth();
    let predicted = metrics::compute(scene, &belief.z_mm);
    let estimate = if learn {
        cal.estimate()
    } else {
        RigEstimate::prior(&plant_params)
    };
    let robust = uncertainty::robustness(&plant_params, &laser, &estimate);
    let lateral_mm = uncertainty::lateral_reach_mm(&robust);
    let r_tool_mm = laser
        .lti
        .radius_mm(laser.lti.phi_j + (laser.energy_ceiling_j() - laser.lti.phi_j) / f.planner.energy_steps as f64);
    Ok(RunResult {
        metrics: final_surface
            .as_ref()
            .map(|t| metrics::compute(scene, &t.z_mm))
            .unwrap_or(predicted),
        metrics_from_truth: final_surface.is_some(),
        predicted,
        predicted_violations: violated.iter().filter(|&&v| v).count(),
        plan_scene,
        shots,
        deliveries,
        history,
        replans,
        rescans,
        stop_reason,
        evaluations,
        sample_evaluations,
        rejected,
        plan_s,
        wall_s: t0.elapsed().as_secs_f64(),
        final_surface,
        belief,
        estimate,
        rig_truth: world.rig_truth(),
        calibration_steps: cal.steps.clone(),
        iou_ceiling: metrics::iou_ceiling(scene, r_tool_mm, lateral_mm),
        final_lateral_uncertainty_mm: lateral_mm,
    })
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
    use crate::planner::CpuEvaluator;
    use crate::scenario::test_scenario;

    fn quiet_run(sc: &Scenario, scene: &Scene, mode: Mode, ideal: bool, seed: u64) -> RunResult {
        simulate(sc, scene, RunOptions { mode, ideal, seed }, &CpuEvaluator, &mut |_| {}).unwrap()
    }

    #[test]
    fn ideal_feedforward_achieves_exactly_what_it_predicts() {
        let sc = test_scenario("[planner]\nnodes = 1500\n[run]\nstop_uc_pct = 20.0\n");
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
        let sc = test_scenario("[planner]\nnodes = 1000\n[run]\nrescan_every = 4\nstop_uc_pct = 25.0\n");
        let scene = sc.build_scene(4).unwrap();
        let mut seen = 0;
        let r = simulate(
            &sc,
            &scene,
            RunOptions {
                mode: Mode::Feedback,
                ideal: false,
                seed: 4,
            },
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
        // The stop was decided on a scan of the true surface, so it is close to the truth.
        // (Bound revisited when the plant got its own craters and the planner lost the true
        // objective: the objective is now laid on the noisy first scan and the craters'
        // sloped walls make the scan's registration error count; this seed's truth is
        // 30.4 % for a believed ≤ 25 %. It was < 30 on the old plant.)
        assert!(r.metrics.undercut_pct < 32.0, "{:?}", r.metrics);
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
        let sc = test_scenario("[planner]\nnodes = 600\nstall_growth = 2\n[run]\nstop_uc_pct = 0.0\nmax_shots = 400\n");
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
                RunOptions {
                    mode: Mode::Feedback,
                    ideal: false,
                    seed: 3,
                },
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
        let sc = test_scenario(
            "[planner]\nnodes = 400\n[run]\nrescan_every = 3\nmax_shots = 30\n\
             [scan]\nsource = \"oct\"\nascans_per_cell = 2\ndepth_mm = 1.25\n",
        );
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
            let opts = RunOptions {
                mode: Mode::Feedback,
                ideal: false,
                seed: 7,
            };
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
        fn scan(&mut self, grid: &crate::heightfield::Grid) -> Result<crate::world::Scan> {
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
        let opts = RunOptions {
            mode: Mode::Feedback,
            ideal: false,
            seed: 2,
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
