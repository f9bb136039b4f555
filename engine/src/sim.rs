//! Closed-loop simulated resection (SPEC §3, §6): plan, cut, (rescan), re-plan.
//!
//! - **Feedforward**: the planner's belief starts from the initial scan and is only ever
//!   advanced by the model's prediction of each shot.
//! - **Feedback**: after every `rescan_every` shots the plant is rescanned and the belief
//!   replaced by the scan; before stopping, a stale belief is refreshed by a last scan.
//!
//! - **Scans** (`[scan] source`): `plant` reads the plant's surface with speckle and
//!   repositioning error; `oct` renders a simulated OCT C-scan of the plant's surface and
//!   the true structures ([`crate::oct::SimScanner`]), extracts the surface from it, and
//!   segments the initial scan for the constraint the planner uses (the true constraint
//!   is kept for the metrics only).
//! - **Worst-case constraint** (`[constraint] plant_allowance`, on by default): the
//!   planner predicts with the nominal model, the plant does not; so the planner is given
//!   [`worst_case_constraint`], the constraint grown by the plant's lateral error bounds
//!   and raised by the share of the remaining material its depth error could take.
//!
//! Each tree's best path is executed for at most `horizon` shots (receding horizon). The
//! loop stops when the believed undercut reaches `stop_uc_pct`, when no sampled shot
//! lowers the cost (after one larger retry tree), or at the shot budget.

use crate::error::Result;
use crate::heightfield::Grid;
use crate::heightfield::Heightfield;
use crate::kernels::{self, GridInfo, Model};
use crate::metrics::{self, Metrics};
use crate::oct::{self, ExtractParams, ScannerParams, SegmentParams, SimScanner};
use crate::planner::{Evaluator, PlannedShot, Planner};
use crate::plant::{FiredShot, Plant, PlantParams};
use crate::rng::{derive_seed, rng_for};
use crate::scenario::{Laser, Mode, ScanSource, Scenario};
use crate::scene::{Scene, Structure};
use rand::Rng as _;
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
pub struct Progress<'a> {
    /// Shots executed so far.
    pub shots: usize,
    /// The shot budget.
    pub max_shots: usize,
    /// Trees planned so far.
    pub replans: usize,
    /// Believed undercut (%).
    pub belief_uc_pct: f64,
    /// The shot just executed.
    pub shot: &'a ExecutedShot,
    /// True surface after it.
    pub truth: &'a Heightfield,
    /// Planner's belief after it.
    pub belief: &'a Heightfield,
    /// Volumes after it.
    pub history: &'a HistoryRow,
    /// True when this shot is the first of a new plan.
    pub first_of_plan: bool,
}

/// Removed volume after a shot, in truth and as the planner believes it.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct HistoryRow {
    /// Shots executed so far.
    pub shot: usize,
    /// True removed volume (mm³).
    pub removed_volume_mm3: f64,
    /// Removed volume of the planner's belief (mm³).
    pub predicted_removed_volume_mm3: f64,
    /// True IoU.
    pub iou: f64,
    /// Believed IoU.
    pub predicted_iou: f64,
}

/// Everything a run produced.
#[derive(Clone, Debug)]
pub struct RunResult {
    /// Executed shots in order.
    pub shots: Vec<ExecutedShot>,
    /// Volumes after every shot (row 0: before the first).
    pub history: Vec<HistoryRow>,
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
    /// Cells the planner's own predictions of the executed shots put below the constraint
    /// it planned with.
    pub predicted_violations: usize,
    /// The constraint the planner planned with (worst-case and/or scan-derived).
    pub plan_constraint: Vec<f32>,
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

impl RunResult {
    /// The `metrics.json` object, a contract other tools read: `scenario, mode, seed,
    /// ideal, backend, shots, replans, rescans, stop_reason, rmse_mm, mae_mm, overcut_pct,
    /// undercut_pct, iou, objective_volume_mm3, removed_volume_mm3, predicted_iou,
    /// predicted_constraint_violations, true_constraint_violations, evaluations,
    /// evaluations_per_s, wall_s, grid`.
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
            "rmse_mm": m.rmse_mm,
            "mae_mm": m.mae_mm,
            "overcut_pct": m.overcut_pct,
            "undercut_pct": m.undercut_pct,
            "iou": m.iou,
            "objective_volume_mm3": m.objective_volume_mm3,
            "removed_volume_mm3": m.removed_volume_mm3,
            "predicted_iou": self.predicted.iou,
            "predicted_constraint_violations": self.predicted_violations,
            "true_constraint_violations": m.constraint_violations,
            "evaluations": self.evaluations,
            "evaluations_per_s": self.evaluations as f64 / self.plan_s.max(1e-9),
            "wall_s": self.wall_s,
            "grid": grid,
        })
    }
}

/// Runs the closed loop on `scene` (built from `scenario`) with backend `evaluator`.
pub fn run(
    scenario: &Scenario,
    scene: &Scene,
    opts: RunOptions,
    evaluator: &dyn Evaluator,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunResult> {
    let t0 = Instant::now();
    let f = &scenario.file;
    let laser = scenario.laser();
    let plant_params = if opts.ideal {
        PlantParams::ideal()
    } else {
        f.plant.clone()
    };
    let mut plant = Plant::new(
        scene.z0.clone(),
        plant_params.clone(),
        laser,
        rng_for(opts.seed, "plant", 0),
    );
    let structures = scenario.structures(&scene.z0)?;
    let mut eyes = Eyes::new(scenario, &scene.z0, &structures, &plant_params, opts.seed);
    let mut belief = eyes.scan(&mut plant)?;
    let base_constraint = match &eyes.oct {
        Some(o) => o.segment(scene.grid(), f.constraint.margin_mm, &plant_params, opts.seed)?,
        None => scene.constraint.clone(),
    };
    let plan_constraint = if f.constraint.plant_allowance && !opts.ideal {
        worst_case_constraint(scene.grid(), &base_constraint, &belief.z_mm, &plant_params, &laser)
    } else {
        base_constraint
    };
    let plan_scene = if eyes.oct.is_some() {
        scenario.planning_scene(scene, opts.seed, belief.clone(), plan_constraint)
    } else {
        Scene {
            constraint: plan_constraint,
            ..scene.clone()
        }
    };
    let plan_scene = &plan_scene;
    let planner = Planner::new(plan_scene, laser.lti_capped(), &f.planner, evaluator);
    let g = GridInfo::from(scene.grid());
    let model = Model::from(&laser.lti);
    let mut since_scan = 0usize;
    let mut shots: Vec<ExecutedShot> = Vec::new();
    let (mut replans, mut rescans, mut evaluations, mut plan_s) = (0usize, 0usize, 0u64, 0.0f64);
    let mut violated = vec![false; scene.grid().len()];
    let record = |n: usize, truth: &[f32], belief: &[f32]| {
        let (t, b) = (metrics::compute(scene, truth), metrics::compute(scene, belief));
        HistoryRow {
            shot: n,
            removed_volume_mm3: t.removed_volume_mm3,
            predicted_removed_volume_mm3: b.removed_volume_mm3,
            iou: t.iou,
            predicted_iou: b.iou,
        }
    };
    let mut history = vec![record(0, &plant.surface.z_mm, &belief.z_mm)];
    let horizon = match opts.mode {
        Mode::Feedforward => f.planner.horizon,
        Mode::Feedback => f.planner.horizon.min(f.run.rescan_every),
    };
    let stop_reason = loop {
        if opts.mode == Mode::Feedback && since_scan >= f.run.rescan_every {
            belief = eyes.scan(&mut plant)?;
            since_scan = 0;
            rescans += 1;
        }
        let uc = metrics::compute(plan_scene, &belief.z_mm).undercut_pct;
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
            plan = planner.plan_tree(
                &belief,
                f.planner.nodes * f.planner.stall_growth,
                derive_seed(opts.seed, "plan-retry", replans as u64),
            );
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
        for (k_in_plan, shot) in plan.shots[..k].iter().enumerate() {
            let fired = plant.fire(shot);
            let (lo, hi) = belief.min_max();
            let before = belief.z_mm.clone();
            kernels::apply_shot(&g, &model, &mut belief.z_mm, &shot.kshot(&laser.lti), lo, hi);
            for i in 0..before.len() {
                if belief.z_mm[i] < before[i] && belief.z_mm[i] < plan_scene.constraint[i] {
                    violated[i] = true;
                }
            }
            shots.push(ExecutedShot {
                shot: *shot,
                duty_pct: shot.duty_pct(),
                fired,
            });
            history.push(record(shots.len(), &plant.surface.z_mm, &belief.z_mm));
            since_scan += 1;
            progress(Progress {
                shots: shots.len(),
                max_shots: f.run.max_shots,
                replans,
                belief_uc_pct: uc,
                shot: shots.last().expect("just pushed"),
                truth: &plant.surface,
                belief: &belief,
                history: history.last().expect("just pushed"),
                first_of_plan: k_in_plan == 0,
            });
        }
    };
    Ok(RunResult {
        metrics: metrics::compute(scene, &plant.surface.z_mm),
        predicted: metrics::compute(scene, &belief.z_mm),
        predicted_violations: violated.iter().filter(|&&v| v).count(),
        plan_constraint: plan_scene.constraint.clone(),
        shots,
        history,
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

/// How the loop sees the tissue: the plant's own scan, or a simulated OCT.
struct Eyes<'a> {
    oct: Option<OctEyes<'a>>,
    scans: u64,
}

struct OctEyes<'a> {
    scanner: SimScanner,
    structures: &'a [Structure],
    grid: Grid,
    reposition_mm: [f64; 2],
    seed: u64,
    first: Option<oct::Volume>,
    first_surface: Option<oct::SurfaceExtraction>,
}

impl<'a> Eyes<'a> {
    fn new(sc: &Scenario, z0: &Heightfield, structures: &'a [Structure], plant: &PlantParams, seed: u64) -> Self {
        let s = &sc.file.scan;
        let grid = &z0.grid;
        let oct = (s.source == ScanSource::Oct).then(|| {
            // The field's top 0.3 mm above the highest initial surface (cuts only go down).
            let z_top = z0.min_max().1 as f64 + 0.3;
            let mut p = ScannerParams::covering(grid, s.ascans_per_cell, 0.0, z_top, s.depth_mm);
            p.speckle_looks = s.speckle_looks;
            OctEyes {
                scanner: SimScanner::new(p),
                structures,
                grid: *grid,
                reposition_mm: plant.reposition_mm,
                seed,
                first: None,
                first_surface: None,
            }
        });
        Eyes { oct, scans: 0 }
    }

    fn scan(&mut self, plant: &mut Plant) -> Result<Heightfield> {
        let k = self.scans;
        self.scans += 1;
        let Some(o) = &mut self.oct else {
            return Ok(plant.scan());
        };
        // Repositioning: the probe lands off by a random lateral vector; the volume is
        // labelled as if it had not.
        let mut rng = rng_for(o.seed, "oct-reposition", k);
        let [m, sd] = o.reposition_mm;
        let mag = if m > 0.0 || sd > 0.0 {
            (m + sd * rng.sample::<f64, _>(rand_distr::StandardNormal)).max(0.0)
        } else {
            0.0
        };
        let a = rng.random::<f64>() * std::f64::consts::TAU;
        let mut scanner = o.scanner.clone();
        let nominal = scanner.params.origin_mm();
        scanner.params.center_mm[0] += mag * a.cos();
        scanner.params.center_mm[1] += mag * a.sin();
        let mut vol = scanner.scan(&plant.surface, o.structures, derive_seed(o.seed, "oct-scan", k));
        vol.origin_mm = nominal;
        let ex = oct::extract_surface_with(&vol, &o.grid, &ExtractParams::default(), "simulated OCT scan")?;
        let surface = ex.surface.clone();
        if o.first.is_none() {
            o.first = Some(vol);
            o.first_surface = Some(ex);
        }
        Ok(surface)
    }
}

impl OctEyes<'_> {
    /// The constraint from segmenting the initial scan.
    fn segment(&self, grid: &Grid, margin_mm: f64, plant: &PlantParams, seed: u64) -> Result<Vec<f32>> {
        let (Some(vol), Some(ex)) = (&self.first, &self.first_surface) else {
            return Ok(vec![f32::NEG_INFINITY; grid.len()]);
        };
        let p = SegmentParams {
            margin_mm,
            lateral_allowance_mm: plant.reposition_mm[0] + 3.0 * plant.reposition_mm[1],
            seed: derive_seed(seed, "oct-segment", 0),
            ..Default::default()
        };
        Ok(oct::segment_structures(vol, ex, grid, &p)?.constraint)
    }
}

/// The constraint the planner must respect so that the plant, not only the nominal model,
/// stays above `constraint` (SPEC §3's plant against SPEC §5's "never allowed"):
/// - **Lateral**: a shot may land `pointing mean + 3 sd` off (plus `repositioning mean +
///   3 sd` of the scan it was planned on), and a crater with sigma `3 sd` wider reaches
///   `3 sd_sigma / sigma` of its radius further. The constraint is grey-dilated by the sum.
/// - **Depth**: the plant may cut `(1 + δ)` times the nominal depth, δ = `3 sd_A / A` (shape
///   spread) plus `3 sd_E / (E − φ)` (largest over Table I). Planning down to `c'` with
///   `c' − c = δ/(1+δ) (z − c')` keeps a `(1+δ)`-deep cut above `c` for material `z − c'`
///   ahead, with `z` the scanned surface; solved: `c' = c + δ/(1+δ)·(z − c)` after dilation.
/// - **Scan**: plus `3 ×` the scan's speckle sd (the belief may stand that much too high).
///
/// Where the plant's effects are switched off their terms are zero. `-inf` stays `-inf`.
pub fn worst_case_constraint(
    grid: &Grid,
    constraint: &[f32],
    surface: &[f32],
    plant: &PlantParams,
    laser: &Laser,
) -> Vec<f32> {
    let lti = &laser.lti;
    let mut r_lat =
        plant.pointing_mm[0] + 3.0 * plant.pointing_mm[1] + plant.reposition_mm[0] + 3.0 * plant.reposition_mm[1];
    let mut delta = 0.0;
    if plant.shape_spread && lti.sigma_mm > 0.0 && lti.a_mm_per_j > 0.0 {
        let e = lti.e_max_j.max(lti.phi_j * 1.0001);
        let reach = lti.sigma_mm * std::f64::consts::SQRT_2 * (e / lti.phi_j).ln().powf(0.5 / lti.p.max(1.0));
        r_lat += 3.0 * plant.shape_sd[1] / lti.sigma_mm * reach;
        delta += 3.0 * plant.shape_sd[0] / lti.a_mm_per_j;
    }
    if plant.energy_noise {
        let worst = crate::lti::TABLE_DUTY_PCT
            .iter()
            .filter_map(|&d| {
                let e = laser.energy_from_duty(d).ok()?;
                (e > lti.phi_j).then(|| 3.0 * laser.energy_sd_j(d) / (e - lti.phi_j))
            })
            .fold(0.0, f64::max);
        delta += worst;
    }
    let grown = oct::segment::dilate(grid, constraint, r_lat);
    let share = delta / (1.0 + delta);
    let eps = 3.0 * plant.speckle_sd_mm;
    grown
        .iter()
        .zip(surface)
        .map(|(&c, &z)| {
            if c.is_finite() {
                (c as f64 + share * (z as f64 - c as f64).max(0.0) + eps) as f32
            } else {
                c
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planner::CpuEvaluator;
    use crate::scenario::test_scenario;

    fn quiet_run(sc: &Scenario, scene: &Scene, mode: Mode, ideal: bool, seed: u64) -> RunResult {
        run(sc, scene, RunOptions { mode, ideal, seed }, &CpuEvaluator, &mut |_| {}).unwrap()
    }

    #[test]
    fn ideal_feedforward_achieves_exactly_what_it_predicts() {
        let sc = test_scenario("[planner]\nnodes = 1500\n[run]\nstop_uc_pct = 20.0\n");
        let scene = sc.build_scene(2).unwrap();
        let r = quiet_run(&sc, &scene, Mode::Feedforward, true, 2);
        assert_eq!(r.metrics, r.predicted);
        assert_eq!(r.final_surface, r.belief);
        assert_eq!(r.stop_reason, StopReason::TargetReached);
        assert!(r.metrics.undercut_pct <= 20.0 && r.metrics.iou > 0.6, "{:?}", r.metrics);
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
        let r = run(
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
        assert!(
            r.rescans >= r.shots.len() / 4,
            "{} rescans for {} shots",
            r.rescans,
            r.shots.len()
        );
        assert_eq!(r.stop_reason, StopReason::TargetReached);
        // The stop was decided on a scan of the true surface, so it is close to the truth.
        assert!(r.metrics.undercut_pct < 30.0, "{:?}", r.metrics);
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
            run(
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
        assert_eq!(
            a.shots.iter().map(|s| s.shot).collect::<Vec<_>>(),
            b.shots.iter().map(|s| s.shot).collect::<Vec<_>>()
        );
    }
}
