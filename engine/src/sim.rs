//! Closed-loop simulated resection (SPEC §3, §6): plan, cut, (rescan), re-plan.
//!
//! - **Feedforward**: the planner's belief starts from the initial scan and is only ever
//!   advanced by the model's prediction of each shot.
//! - **Feedback**: after every `rescan_every` shots the plant is rescanned and the belief
//!   replaced by the scan; before stopping, a stale belief is refreshed by a last scan.
//!
//! Each tree's best path is executed for at most `horizon` shots (receding horizon). The
//! loop stops when the believed undercut reaches `stop_uc_pct`, when no sampled shot
//! lowers the cost (after one larger retry tree), or at the shot budget.

use crate::error::Result;
use crate::heightfield::Heightfield;
use crate::kernels::{self, GridInfo, Model};
use crate::metrics::{self, Metrics};
use crate::planner::{Evaluator, PlannedShot, Planner};
use crate::plant::{FiredShot, Plant, PlantParams};
use crate::rng::{derive_seed, rng_for};
use crate::scenario::{Mode, Scenario};
use crate::scene::Scene;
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

/// One executed shot as commanded, and what the plant did with it.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct ExecutedShot {
    /// The commanded shot.
    pub shot: PlannedShot,
    /// Commanded duty cycle (%).
    pub duty_pct: f64,
    /// What the plant did.
    pub fired: FiredShot,
}

/// Progress after each executed shot.
#[derive(Clone, Copy, Debug)]
pub struct Progress {
    /// Shots executed so far.
    pub shots: usize,
    /// The shot budget.
    pub max_shots: usize,
    /// Trees planned so far.
    pub replans: usize,
    /// Believed undercut (%).
    pub belief_uc_pct: f64,
}

/// Everything a run produced.
#[derive(Clone, Debug)]
pub struct RunResult {
    /// Executed shots in order.
    pub shots: Vec<ExecutedShot>,
    /// Trees planned.
    pub replans: usize,
    /// Rescans taken (feedback mode; the initial scan not counted).
    pub rescans: usize,
    /// Why the run ended.
    pub stop_reason: StopReason,
    /// Metrics of the true final surface.
    pub metrics: Metrics,
    /// Metrics of the planner's final belief.
    pub predicted: Metrics,
    /// Cells the planner's own predictions of the executed shots put below the constraint.
    pub predicted_violations: usize,
    /// Candidate evaluations over all trees.
    pub evaluations: u64,
    /// Seconds spent planning.
    pub plan_s: f64,
    /// Seconds of the whole run.
    pub wall_s: f64,
    /// The true final surface.
    pub final_surface: Heightfield,
    /// The planner's final belief.
    pub belief: Heightfield,
}

/// Runs the closed loop on `scene` (built from `scenario`) with backend `evaluator`.
pub fn run(scenario: &Scenario, scene: &Scene, opts: RunOptions, evaluator: &dyn Evaluator, progress: &mut dyn FnMut(Progress)) -> Result<RunResult> {
    let t0 = Instant::now();
    let f = &scenario.file;
    let laser = scenario.laser();
    let plant_params = if opts.ideal { PlantParams::ideal() } else { f.plant.clone() };
    let mut plant = Plant::new(scene.z0.clone(), plant_params, laser, rng_for(opts.seed, "plant", 0));
    let planner = Planner::new(scene, laser.lti_capped(), &f.planner, evaluator);
    let g = GridInfo::from(scene.grid());
    let model = Model::from(&laser.lti);
    let mut belief = plant.scan();
    let mut since_scan = 0usize;
    let mut shots: Vec<ExecutedShot> = Vec::new();
    let (mut replans, mut rescans, mut evaluations, mut plan_s) = (0usize, 0usize, 0u64, 0.0f64);
    let mut violated = vec![false; scene.grid().len()];
    let horizon = match opts.mode {
        Mode::Feedforward => f.planner.horizon,
        Mode::Feedback => f.planner.horizon.min(f.run.rescan_every),
    };
    let stop_reason = loop {
        if opts.mode == Mode::Feedback && since_scan >= f.run.rescan_every {
            belief = plant.scan();
            since_scan = 0;
            rescans += 1;
        }
        let uc = metrics::compute(scene, &belief.z_mm).undercut_pct;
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
        plan_s += plan.wall_s;
        if plan.shots.is_empty() && f.planner.stall_growth > 1 {
            plan = planner.plan_tree(&belief, f.planner.nodes * f.planner.stall_growth, derive_seed(opts.seed, "plan-retry", replans as u64));
            evaluations += plan.evaluations;
            plan_s += plan.wall_s;
        }
        replans += 1;
        if plan.shots.is_empty() {
            if opts.mode == Mode::Feedback && since_scan > 0 {
                since_scan = f.run.rescan_every;
                continue;
            }
            break StopReason::NoImprovingShot;
        }
        let k = horizon.min(plan.shots.len()).min(f.run.max_shots - shots.len());
        for shot in &plan.shots[..k] {
            let fired = plant.fire(shot);
            let (lo, hi) = belief.min_max();
            let before = belief.z_mm.clone();
            kernels::apply_shot(&g, &model, &mut belief.z_mm, &shot.kshot(&laser.lti), lo, hi);
            for i in 0..before.len() {
                if belief.z_mm[i] < before[i] && belief.z_mm[i] < scene.constraint[i] {
                    violated[i] = true;
                }
            }
            shots.push(ExecutedShot { shot: *shot, duty_pct: shot.duty_pct(), fired });
            since_scan += 1;
            progress(Progress { shots: shots.len(), max_shots: f.run.max_shots, replans, belief_uc_pct: uc });
        }
    };
    Ok(RunResult {
        metrics: metrics::compute(scene, &plant.surface.z_mm),
        predicted: metrics::compute(scene, &belief.z_mm),
        predicted_violations: violated.iter().filter(|&&v| v).count(),
        shots,
        replans,
        rescans,
        stop_reason,
        evaluations,
        plan_s,
        wall_s: t0.elapsed().as_secs_f64(),
        final_surface: plant.surface,
        belief,
    })
}
