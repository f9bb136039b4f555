//! The sampling-based MPC tree of the paper's Alg. 1 (Wang 2024), batched.
//!
//! Each *round* draws `parents_per_round` parents from the tree (weighted by
//! `max(((C_max - C)/(C_max - C_min))^power, 1e-6)`), samples `batch / parents_per_round`
//! shots for each and evaluates the whole batch; every feasible child that cuts something
//! becomes a node. Nodes store only their shot, their parent, their cost's sum of squares and
//! a lower bound of their surface: a child differs from its parent only inside the crater
//! footprint, so its cost is its parent's plus the footprint-local change the kernel
//! computed. A round's parent surfaces are rebuilt from the root by applying their paths,
//! so memory is bounded by `parents_per_round` surfaces, not by the node count.
//!
//! The round itself is a sequence of kernels ([`crate::plan::tree`], `shaders/tree.wgsl`): the
//! [`Evaluator`] grows the whole tree — the CPU backend with the CPU twins, the GPU backend
//! on the device with one readback per chunk of rounds. [`Planner::plan_tree`] prepares the
//! inputs (material cells, sampling tables) and turns the best path into a [`Plan`] of
//! [`Shot`]s (the duty cycle of each node's energy under the scenario's laser).
//!
//! Determinism: every random number comes from a counter-based hash of
//! `(seed, round, stream)`, weights and aim sums are integers, and children enter the tree in
//! candidate order — the plan is the same for any thread count.

pub mod allowance;
pub mod backend;
pub mod gpu;
pub mod tree;
pub mod uncertainty;

use crate::model::heightfield::Heightfield;
use crate::model::kernels::{self, Candidate, Eval, GridInfo, Model};
use crate::model::lti::{Laser, LtiParams};
use crate::model::scene::Scene;
use crate::model::shot::Shot;
use crate::plan::tree::{TreeInputs, TreeOutput, TreeSettings};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Planner settings (scenario table `[planner]`). Defaults follow the reference code's
/// sampling choices where it has them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerParams {
    /// Nodes per tree, k_F.
    pub nodes: usize,
    /// Candidates evaluated per round.
    pub batch: usize,
    /// Parent draws per round (each gets `batch / parents_per_round` shots).
    pub parents_per_round: usize,
    /// Overcut weight lambda ≥ 1 of the cost `sqrt(mean((u + lambda o)^2))`. 3 (the
    /// reference code's is 2): chosen with `max_shot_depth_mm = 1.0` once the planner's
    /// model carried the incidence loss, by paired seeds on square_well and six scenes it
    /// was not tuned on (docs/robust-planning.md, "The incidence loss in the planner").
    pub lambda: f64,
    /// The cells the cost is taken over: `grid` (every cell, so a crater that reaches past
    /// the ROI pays for the healthy tissue it removes there, as in the reference code's
    /// whole-field norm) or `roi` (the metrics' region only; cuts outside it are free).
    pub cost_cells: CostCells,
    /// Exponent of the node weight `max((C_max - C)^power, 1e-6)`.
    pub node_weight_power: f64,
    /// Divide `C_max - C` by the tree's cost range `C_max - C_min` before raising it to
    /// `node_weight_power` (scale-free; on the reference code's whole-field L2 cost its raw
    /// weights are this distribution up to the floor); `false` = raw weights on this
    /// engine's per-cell RMS cost, under which every node sits at the 1e-6 floor once
    /// costs differ by less than ~0.1 mm.
    pub normalize_node_weight: bool,
    /// Largest tilt per axis (degrees); pairs whose total angle from the vertical exceeds
    /// SPEC §2's 10° are never sampled.
    pub tilt_max_deg: f64,
    /// Tilt values per axis, evenly spaced on `[-tilt_max, tilt_max]`.
    pub tilt_steps: usize,
    /// Energy values, evenly spaced on `(phi, E_max]`.
    pub energy_steps: usize,
    /// Standard deviation (J) of the energy draw around the energy that cuts exactly the
    /// remaining depth at the aim point.
    pub energy_spread_j: f64,
    /// Fraction of energy draws taken uniformly from the energy values instead.
    pub energy_uniform_frac: f64,
    /// Deepest cut a single shot may aim for on its axis (mm); 0 = no limit. Thin layers
    /// let later shots fill the cusps between earlier craters instead of leaving them or
    /// overcutting them; with a model that knows its energy (the incidence loss in the
    /// kernels), 0.5 mm made square_well's 200 shots too few (IoU 0.47), 1.0 mm reached its
    /// target (docs/robust-planning.md). The reference code has no limit.
    pub max_shot_depth_mm: f64,
    /// Finishing layer (mm): a shot's energy is drawn around the one that leaves this much
    /// above the objective at its aim, unless less than twice it remains (then around the
    /// one that cuts all of it) — roughing passes, then a thin finishing pass whose crater
    /// overlaps overcut little. 0 = always aim for the whole remaining depth.
    pub finish_layer_mm: f64,
    /// Shots of the best path executed before re-planning (receding horizon).
    pub horizon: usize,
    /// When a tree finds no shot that lowers the cost, it is grown again with
    /// `nodes * stall_growth` nodes (once) before the planner gives up.
    pub stall_growth: usize,
    /// Evaluations allowed per tree, as a multiple of `nodes` (rejected candidates count).
    pub max_evaluations_factor: usize,
    /// Robust evaluation: each candidate is evaluated under this many samples of the
    /// plant's possible deviation from the nominal model (sample 0 is the nominal model);
    /// it is feasible only if none of them crosses the constraint, and its cost change
    /// comes from them as `robust_cost` says. 1 = the nominal model only. The spread comes
    /// from the closed loop's current uncertainty (`kernels::Robustness`).
    pub robust_samples: usize,
    /// The risk measure of a candidate's cost change over its samples: `nominal` (the
    /// nominal model's; the samples then decide feasibility only: the CPU twins skip
    /// every sample whose footprint holds no constrained cell, since it cannot cross,
    /// and a scene without a constraint takes one sample on both backends) or
    /// `mean` (the expected change under the plant's possible deviations). `nominal` is
    /// the default: on square_well and subsurface_sphere (seeds 1–10) it cut more with
    /// the same safety and planned 3× faster where there is no structure (README,
    /// "Robust cost").
    pub robust_cost: RobustCost,
    /// Scale of every normal draw of the samples: the worst of `robust_samples` draws then
    /// reaches about `inflation ×` their expected maximum in sd (see `scenarios/README.md`).
    pub robust_inflation: f64,
}

impl Default for PlannerParams {
    fn default() -> Self {
        PlannerParams {
            nodes: 10_000,
            batch: 512,
            parents_per_round: 16,
            lambda: 3.0,
            cost_cells: CostCells::Grid,
            node_weight_power: 6.0,
            normalize_node_weight: true,
            tilt_max_deg: 10.0,
            tilt_steps: 20,
            energy_steps: 100,
            energy_spread_j: 0.5,
            energy_uniform_frac: 0.1,
            max_shot_depth_mm: 1.0,
            finish_layer_mm: 0.0,
            horizon: 3,
            stall_growth: 4,
            max_evaluations_factor: 20,
            robust_samples: 16,
            robust_cost: RobustCost::Nominal,
            robust_inflation: 1.7,
        }
    }
}

/// The cells the planner's cost is taken over ([`PlannerParams::cost_cells`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CostCells {
    /// Every cell of the grid.
    Grid,
    /// The region of interest only.
    Roi,
}

/// How a candidate's cost change comes from its robust samples
/// ([`PlannerParams::robust_cost`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RobustCost {
    /// The mean over the samples.
    Mean,
    /// The nominal sample's (sample 0); the others decide feasibility only.
    Nominal,
}

/// Named sets of planner defaults (`[planner] preset = "…"`); fields set beside `preset`
/// override it.
pub const PRESETS: [&str; 2] = ["default", "reference"];

impl PlannerParams {
    /// The defaults of a named preset, or `None` for an unknown name:
    ///
    /// - `default`: this engine's choices ([`PlannerParams::default`]);
    /// - `reference`: mirrors the reference code (SPEC §6) — the cost over the whole grid
    ///   (`cost_cells = "grid"`, as this engine's default too); node weights
    ///   `max((C_max - C)^6, 1e-6)` on the reference's whole-field L2 cost, which is the
    ///   range-normalised weight of this engine (`normalize_node_weight = true`: every
    ///   ratio between two nodes' weights is the same, only the floor differs, 1e-6 of raw
    ///   cost against 1/65 536 of the best node's weight; raw weights on this engine's
    ///   per-cell RMS would put nearly every node at the floor, a uniform draw the
    ///   reference never makes); 10 000 samples per search with rejected ones counted
    ///   (`nodes = 10000`, `max_evaluations_factor = 1`); lambda = 2; no per-shot depth cap, so the
    ///   energies are its 100 values on `(phi, E_max]` with Table I's maximum energy; no
    ///   finishing layer; the whole best branch executed (`horizon` = `nodes`; feedback
    ///   still rescans every `rescan_every` shots); no regrown tree; the nominal model only
    ///   (`robust_samples = 1`). Batched evaluation stays (it does not change what a
    ///   search finds, only how fast).
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "default" => Some(PlannerParams::default()),
            "reference" => Some(PlannerParams {
                nodes: 10_000,
                max_evaluations_factor: 1,
                lambda: 2.0,
                cost_cells: CostCells::Grid,
                node_weight_power: 6.0,
                normalize_node_weight: true,
                max_shot_depth_mm: 0.0,
                finish_layer_mm: 0.0,
                horizon: 10_000,
                stall_growth: 1,
                robust_samples: 1,
                ..PlannerParams::default()
            }),
            _ => None,
        }
    }
}

/// Most nodes a tree may hold, a regrown one (`nodes × stall_growth`) included: 4 million
/// (64 bytes each on both backends, ~270 MB with the draw weights). The default tree has
/// 10 000; a scenario asking for more than this ceiling would fail an allocation mid-run.
pub const MAX_TREE_NODES: usize = 4_000_000;

/// Most candidates per round: 65 536 (the GPU benchmarks go to 64k; a batch holds a shot
/// and a cost per candidate).
pub const MAX_BATCH: usize = 65_536;

/// Most tilt values per axis: 1024 (the round builds the `tilt_steps²` beam directions).
pub const MAX_TILT_STEPS: usize = 1024;

/// Most energy values: 100 000 (a table of that length; the default is 100).
pub const MAX_ENERGY_STEPS: usize = 100_000;

impl PlannerParams {
    /// Checks every field; the error is `(field, value, reason)`.
    pub fn validate(&self) -> Result<(), (String, String, String)> {
        let bad = |f: &str, v: String, r: &str| Err((f.to_string(), v, r.to_string()));
        if self.nodes < 2 || self.nodes > MAX_TREE_NODES {
            return bad(
                "nodes",
                self.nodes.to_string(),
                &format!("must be in [2, {MAX_TREE_NODES}]"),
            );
        }
        if self.nodes.saturating_mul(self.stall_growth) > MAX_TREE_NODES {
            return bad(
                "stall_growth",
                self.stall_growth.to_string(),
                &format!(
                    "nodes × stall_growth ({} × {}, the regrown tree) must be at most {MAX_TREE_NODES}",
                    self.nodes, self.stall_growth
                ),
            );
        }
        if self.batch > MAX_BATCH {
            return bad("batch", self.batch.to_string(), &format!("must be in [1, {MAX_BATCH}]"));
        }
        if self.batch == 0 || self.parents_per_round == 0 || self.parents_per_round > self.batch.min(64) {
            return bad(
                "parents_per_round",
                self.parents_per_round.to_string(),
                "must be in [1, min(batch, 64)]",
            );
        }
        if !(self.lambda >= 1.0 && self.lambda.is_finite()) {
            return bad("lambda", self.lambda.to_string(), "must be >= 1");
        }
        if !(self.node_weight_power > 0.0 && self.node_weight_power.is_finite()) {
            return bad("node_weight_power", self.node_weight_power.to_string(), "must be > 0");
        }
        if !(self.tilt_max_deg >= 0.0 && self.tilt_max_deg <= 10.0) {
            return bad(
                "tilt_max_deg",
                self.tilt_max_deg.to_string(),
                "must be in [0, 10] (the rig's tilt limit)",
            );
        }
        if self.tilt_steps == 0 || self.tilt_steps > MAX_TILT_STEPS {
            return bad(
                "tilt_steps",
                self.tilt_steps.to_string(),
                &format!("must be in [1, {MAX_TILT_STEPS}]"),
            );
        }
        if self.energy_steps == 0 || self.energy_steps > MAX_ENERGY_STEPS {
            return bad(
                "energy_steps",
                self.energy_steps.to_string(),
                &format!("must be in [1, {MAX_ENERGY_STEPS}]"),
            );
        }
        if !(self.energy_spread_j > 0.0 && self.energy_spread_j.is_finite()) {
            return bad("energy_spread_j", self.energy_spread_j.to_string(), "must be > 0");
        }
        if !(0.0..=1.0).contains(&self.energy_uniform_frac) {
            return bad(
                "energy_uniform_frac",
                self.energy_uniform_frac.to_string(),
                "must be in [0, 1]",
            );
        }
        if !(self.finish_layer_mm.is_finite() && (0.0..=5.0).contains(&self.finish_layer_mm)) {
            return bad(
                "finish_layer_mm",
                self.finish_layer_mm.to_string(),
                "must be in [0, 5] mm",
            );
        }
        if self.horizon == 0 {
            return bad("horizon", "0".into(), "must be at least 1");
        }
        if self.max_evaluations_factor == 0 || self.max_evaluations_factor > 10_000 {
            return bad(
                "max_evaluations_factor",
                self.max_evaluations_factor.to_string(),
                "must be in [1, 10000]",
            );
        }
        if self.robust_samples == 0 || self.robust_samples > 256 {
            return bad("robust_samples", self.robust_samples.to_string(), "must be in [1, 256]");
        }
        if !(self.robust_inflation.is_finite() && (0.0..=10.0).contains(&self.robust_inflation)) {
            return bad(
                "robust_inflation",
                self.robust_inflation.to_string(),
                "must be in [0, 10]",
            );
        }
        Ok(())
    }
}

/// The read-only inputs of one batch of `evaluate_shot` calls (the batch path: benchmarks
/// and the per-kernel parity tests; trees go through [`Evaluator::grow_tree`]).
pub struct Problem<'a> {
    /// Grid.
    pub grid: GridInfo,
    /// Crater model constants.
    pub model: Model,
    /// Objective heightfield.
    pub target: &'a [f32],
    /// Constraint heightfield.
    pub constraint: &'a [f32],
    /// ROI mask.
    pub roi: &'a [f32],
    /// Overcut weight.
    pub lambda: f32,
    /// Upper bound of every surface in the tree (the root's maximum).
    pub z_hi: f32,
    /// The perturbation samples every candidate is evaluated under.
    pub robust: kernels::Robustness,
    /// The slopes the incidence loss reads ([`kernels::surface_slopes`]; empty when the
    /// model has none).
    pub slopes: &'a [[f32; 4]],
}

/// One parent surface handed to an evaluator.
pub struct ParentView<'a> {
    /// Heights, full grid.
    pub z: &'a [f32],
    /// Lower bound of those heights.
    pub z_lo: f32,
}

/// Evaluates batches of candidate shots. Implemented by the CPU twins ([`CpuEvaluator`]);
/// the GPU backend implements the same interface.
pub trait Evaluator: Sync {
    /// Short name of the backend (`cpu`, `gpu`).
    fn name(&self) -> &str;
    /// Evaluates every candidate under every perturbation sample of `problem.robust`:
    /// `out[i * samples + k]` belongs to `cands[i]`, sample `k`.
    fn evaluate(&self, problem: &Problem, parents: &[ParentView], cands: &[Candidate]) -> Vec<Eval>;
    /// Grows a whole tree (the round kernels of [`crate::plan::tree`]); the CPU twins by default.
    fn grow_tree(&self, inputs: &TreeInputs) -> TreeOutput {
        tree::grow_tree_cpu(inputs)
    }
}

/// The CPU backend: the kernel twins run in parallel over candidates with rayon.
#[derive(Clone, Copy, Debug, Default)]
pub struct CpuEvaluator;

impl Evaluator for CpuEvaluator {
    fn name(&self) -> &str {
        "cpu"
    }
    fn evaluate(&self, p: &Problem, parents: &[ParentView], cands: &[Candidate]) -> Vec<Eval> {
        let ns = p.robust.sample_count() as usize;
        (0..cands.len() * ns)
            .into_par_iter()
            .with_min_len(8)
            .map(|t| {
                let c = &cands[t / ns];
                let parent = &parents[c.slot as usize];
                kernels::evaluate_sample(
                    &p.grid,
                    &p.model,
                    &p.robust,
                    parent.z,
                    p.target,
                    p.constraint,
                    p.roi,
                    p.slopes,
                    c,
                    (t % ns) as u32,
                    parent.z_lo,
                    p.z_hi,
                    p.lambda,
                )
            })
            .collect()
    }
}

/// The result of one tree.
#[derive(Clone, Debug)]
pub struct Plan {
    /// The path root → lowest-cost node (empty when no shot lowers the cost).
    pub shots: Vec<Shot>,
    /// Cost `C` of the root.
    pub root_cost: f64,
    /// Cost `C` of the chosen node.
    pub best_cost: f64,
    /// Nodes in the tree.
    pub nodes: usize,
    /// Candidates evaluated (rejected ones included).
    pub evaluations: u64,
    /// Candidates × their perturbation samples (what the device evaluates; the CPU twins
    /// skip the samples that cannot change a verdict).
    pub sample_evaluations: u64,
    /// Candidates rejected for violating the constraint.
    pub rejected: u64,
    /// Rounds (batches).
    pub rounds: usize,
    /// Deepest node.
    pub max_depth: usize,
    /// Wall time of the tree (s).
    pub wall_s: f64,
}

impl Plan {
    /// The share of the evaluated candidates the robust check accepted (1 when the tree
    /// evaluated none).
    pub fn accepted_share(&self) -> f64 {
        match self.evaluations {
            0 => 1.0,
            n => n.saturating_sub(self.rejected) as f64 / n as f64,
        }
    }
}

/// The model's prediction of `shots` fired in order on `surface` with `laser`: the
/// surface after the last one (what `rats plan` reports as the plan's predicted metrics).
pub fn predict_surface(surface: &Heightfield, laser: &Laser, shots: &[Shot]) -> crate::Result<Heightfield> {
    let mut z = surface.clone();
    let g = GridInfo::from(&surface.grid);
    let model = Model::of_laser(laser);
    // The slopes of the surface the plan starts from, as the tree that chose it saw them.
    let slopes = if laser.incidence {
        kernels::surface_slopes(&g, &surface.z_mm)
    } else {
        Vec::new()
    };
    for s in shots {
        let (lo, hi) = z.min_max();
        kernels::apply_shot(
            &g,
            &model,
            &mut z.z_mm,
            &slopes,
            &kernels::KernelShot::of(s, laser)?,
            lo,
            hi,
        );
    }
    Ok(z)
}

/// Plans one tree from `surface` under `scene`.
pub struct Planner<'a> {
    scene: &'a Scene,
    laser: Laser,
    /// The crater model energies are sampled under (`e_max_j` capped at 100 % duty).
    lti: LtiParams,
    params: &'a PlannerParams,
    evaluator: &'a dyn Evaluator,
    robust: kernels::Robustness,
    /// Where the cost is taken (1) or not (0): the ROI, or every cell
    /// ([`PlannerParams::cost_cells`]).
    cost_mask: Vec<f32>,
}

impl<'a> Planner<'a> {
    /// A planner for a scene, laser, settings and backend.
    pub fn new(scene: &'a Scene, laser: &Laser, params: &'a PlannerParams, evaluator: &'a dyn Evaluator) -> Self {
        Planner {
            scene,
            laser: *laser,
            lti: laser.lti_capped(),
            params,
            evaluator,
            robust: kernels::Robustness::nominal(),
            cost_mask: match params.cost_cells {
                CostCells::Grid => vec![1.0; scene.roi.len()],
                CostCells::Roi => scene.roi.clone(),
            },
        }
    }

    fn cost_cells(&self) -> usize {
        self.cost_mask.iter().filter(|&&w| w > 0.0).count().max(1)
    }

    /// Evaluates candidates robustly: under `robust`'s spread, with the scenario's
    /// `robust_samples` and `robust_inflation`.
    pub fn with_robustness(mut self, robust: kernels::Robustness) -> Self {
        self.robust = kernels::Robustness {
            samples: self.params.robust_samples as u32,
            inflation: self.params.robust_inflation as f32,
            ..robust
        };
        self
    }

    /// Builds one tree with `nodes` nodes from `surface`, seeded by `seed`.
    pub fn plan_tree(&self, surface: &Heightfield, nodes: usize, seed: u64) -> Plan {
        let t0 = Instant::now();
        let inputs = self.tree_inputs(surface, nodes, seed);
        let out = self.evaluator.grow_tree(&inputs);
        let scene = self.scene;
        let n_roi = self.cost_cells() as f64;
        let root_sum = kernels::sum_cost(&surface.z_mm, &scene.target, &self.cost_mask, self.params.lambda as f32);
        let st = out.state;
        Plan {
            shots: out.path.iter().map(|n| self.shot_of(n)).collect(),
            root_cost: (root_sum / n_roi).sqrt(),
            best_cost: (out.best.sum_sq.max(0.0) as f64 / n_roi).sqrt(),
            nodes: st.n_nodes as usize,
            evaluations: st.evaluations as u64,
            sample_evaluations: st.evaluations as u64 * inputs.params.samples as u64,
            rejected: st.rejected as u64,
            rounds: st.rounds as usize,
            max_depth: st.max_depth as usize,
            wall_s: t0.elapsed().as_secs_f64(),
        }
    }

    /// The inputs of the tree [`Planner::plan_tree`] grows: constants and sampling tables.
    pub fn tree_inputs(&self, surface: &Heightfield, nodes: usize, seed: u64) -> TreeInputs {
        let scene = self.scene;
        let grid = surface.grid;
        // Aims are drawn only inside the objective's footprint: "material above the
        // objective" elsewhere is scan noise on tissue that must stay, not tumour.
        let material: Vec<u32> = (0..grid.len() as u32)
            .filter(|&i| {
                let i = i as usize;
                scene.target[i] < scene.z0.z_mm[i] && surface.z_mm[i] > scene.target[i]
            })
            .collect();
        let sampler = ShotSampler::new(&self.lti, self.params, &self.robust);
        let settings = TreeSettings {
            nodes,
            parents: self.params.parents_per_round,
            per_draw: (self.params.batch / self.params.parents_per_round).max(1),
            max_evals: (nodes * self.params.max_evaluations_factor) as u64,
            seed,
            lambda: self.params.lambda as f32,
            node_weight_power: self.params.node_weight_power,
            normalize: self.params.normalize_node_weight,
            spread_j: self.params.energy_spread_j as f32,
            uniform_frac: self.params.energy_uniform_frac as f32,
            robust: self.robust,
            finish_layer_mm: self.params.finish_layer_mm as f32,
            cost_mean: self.params.robust_cost == RobustCost::Mean,
        };
        tree::inputs(
            &grid,
            Model::from(&self.lti).with_incidence(self.laser.incidence),
            &self.lti,
            &scene.target,
            &scene.constraint,
            &self.cost_mask,
            &surface.z_mm,
            material,
            sampler.tilts,
            &sampler.energies,
            sampler.probes,
            &settings,
        )
    }

    /// The shot a tree node stands for.
    fn shot_of(&self, n: &tree::Node) -> Shot {
        Shot {
            x_mm: n.shot.aim[0] as f64,
            y_mm: n.shot.aim[1] as f64,
            z_mm: n.shot.aim[2] as f64,
            tilt_x_rad: n.tilt_x_rad as f64,
            tilt_y_rad: n.tilt_y_rad as f64,
            duty_pct: self.laser.duty_for_planned_energy(n.shot.energy_j),
        }
    }

    /// Cost `C` of a surface under this planner's weighting.
    pub fn cost(&self, z: &[f32]) -> f64 {
        let s = kernels::sum_cost(z, &self.scene.target, &self.cost_mask, self.params.lambda as f32);
        (s / self.cost_cells() as f64).sqrt()
    }
}

/// `1 / f` of a probe point the crater cannot reach at any energy.
const PROBE_UNREACHED: f32 = 1e6;

/// The sampling tables of a tree (SPEC §6 sampling choices): tilt values, energy values
/// and the constraint probe offsets. The sampling itself is the `sample_shot` kernel.
struct ShotSampler {
    tilts: Vec<f32>,
    energies: Vec<f32>,
    /// The points where a shot's depth is checked against the constraint before it is
    /// proposed: the aim and rings out to the largest crater radius, each `[dx, dy,
    /// 1 / f, 0]` with `f` the least share of the axis depth the crater can reach there
    /// (see [`probe_depth_share`]).
    probes: Vec<[f32; 4]>,
}

/// The least share of the crater's axis fluence `exp(-(r² / 2σ²)^P)` that a point
/// `d_mm` from the aim can receive under the planner's spread: the point comes
/// `cos(tilt)` closer to a tilted beam's axis, the robust samples may land the shot up to
/// about 2 sd nearer (`robust`'s lateral spread and unknown-direction offset), and its
/// sigma and P lie within 2 sd of the model's, each taken at its deepest for that distance.
/// The sampler caps a shot's energy so that `A (E f - φ)` stays above the constraint at the
/// point; the feasibility test of every sample (`evaluate_shot`) remains the safety check,
/// so this only keeps the sampler from proposing shots that test would reject, or from
/// withholding shots whose crater flank stays clear of a structure near the aim.
fn probe_depth_share(lti: &LtiParams, robust: &kernels::Robustness, tilt_max_rad: f64, d_mm: f64) -> f64 {
    let k = if robust.samples > 1 {
        2.0 * robust.inflation as f64
    } else {
        0.0
    };
    let reach = k * robust.lateral_sd_mm as f64 + robust.ring_mm as f64 + k * robust.ring_sd_mm as f64;
    let r = (d_mm * tilt_max_rad.cos() - reach).max(0.0);
    let sigma = lti.sigma_mm * (1.0 + k * robust.sigma_sd_rel as f64);
    let q = r * r / (2.0 * sigma * sigma);
    let p_sd = k * robust.p_sd as f64;
    let p = if q < 1.0 { lti.p + p_sd } else { (lti.p - p_sd).max(0.1) };
    (-q.powf(p)).exp()
}

impl ShotSampler {
    fn new(lti: &LtiParams, p: &PlannerParams, robust: &kernels::Robustness) -> Self {
        let tmax = p.tilt_max_deg.to_radians();
        let tilts = if p.tilt_steps == 1 {
            vec![0.0]
        } else {
            (0..p.tilt_steps)
                .map(|k| (-tmax + 2.0 * tmax * k as f64 / (p.tilt_steps - 1) as f64) as f32)
                .collect()
        };
        let mut hi = lti.e_max_j;
        if p.max_shot_depth_mm > 0.0 {
            hi = hi.min(lti.energy_for_depth(p.max_shot_depth_mm));
        }
        let lo = lti.phi_j;
        let energies = (1..=p.energy_steps)
            .map(|k| (lo + (hi - lo) * k as f64 / p.energy_steps as f64) as f32)
            .collect();
        let r = lti.radius_mm(lti.e_max_j) as f32;
        let mut probes = vec![[0.0f32, 0.0, 1.0, 0.0]];
        for (ring, n) in [(0.5f32, 6usize), (0.8, 12), (1.0, 16)] {
            let f = probe_depth_share(lti, robust, tmax, (ring * r) as f64);
            // A point the crater cannot reach caps nothing (finite, for the WGSL twin).
            let inv_f = (1.0 / f).min(PROBE_UNREACHED as f64) as f32;
            for k in 0..n {
                let a = std::f32::consts::TAU * (k as f32 + 0.5 * ring) / n as f32;
                probes.push([ring * r * a.cos(), ring * r * a.sin(), inv_f, 0.0]);
            }
        }
        ShotSampler {
            tilts,
            energies,
            probes,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::Scenario;

    fn small(structures: &str) -> (Scenario, Scene) {
        let text = format!(
            r#"
name = "small"
[grid]
size_mm = [6.0, 6.0]
[surface]
kind = "uneven"
amplitude_mm = 0.05
correlation_mm = 1.0
[objective]
kind = "rect_well"
size_mm = [3.0, 2.5]
depth_mm = 1.5
{structures}
[planner]
nodes = 1500
"#
        );
        let sc = Scenario::from_toml(&text, "small.toml", ".".into()).unwrap();
        let scene = sc.build_scene(5).unwrap();
        (sc, scene)
    }

    fn replay(sc: &Scenario, scene: &Scene, plan: &Plan) -> Vec<f32> {
        let g = GridInfo::from(scene.grid());
        let m = Model::from(&sc.laser().lti);
        let mut z = scene.z0.z_mm.clone();
        for s in &plan.shots {
            let (lo, hi) = z
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
            let k = kernels::KernelShot::of(s, &sc.laser()).unwrap();
            kernels::apply_shot(&g, &m, &mut z, &[], &k, lo, hi);
        }
        z
    }

    /// Under the nominal cost the samples only decide feasibility, so a scene without a
    /// constraint is planned with one sample, and that tree is the tree all 16 samples
    /// grow; under the mean cost every sample counts.
    #[test]
    fn without_a_constraint_the_nominal_cost_takes_one_sample_and_the_same_tree() {
        let (sc, scene) = small("");
        let spread = kernels::Robustness {
            samples: 16,
            inflation: 1.7,
            lateral_sd_mm: 0.05,
            energy_sd_rel: 0.05,
            sigma_sd_rel: 0.1,
            p_sd: 0.5,
            ..kernels::Robustness::nominal()
        };
        let mut params = sc.file.planner.clone();
        params.robust_cost = RobustCost::Nominal;
        let planner = Planner::new(&scene, &sc.laser(), &params, &CpuEvaluator).with_robustness(spread);
        let one = planner.tree_inputs(&scene.z0, params.nodes, 3);
        assert_eq!((one.params.samples, one.robust.sample_count()), (1, 1));
        let mut all = one.clone();
        (all.params.samples, all.robust) = (16, spread);
        let (a, na) = tree::grow_tree_cpu_nodes(&one);
        let (b, nb) = tree::grow_tree_cpu_nodes(&all);
        assert_eq!(
            (a.state.n_nodes, a.state.evaluations),
            (b.state.n_nodes, b.state.evaluations)
        );
        assert!(na.len() > 100 && na == nb, "the trees differ");
        params.robust_cost = RobustCost::Mean;
        let planner = Planner::new(&scene, &sc.laser(), &params, &CpuEvaluator).with_robustness(spread);
        assert_eq!(planner.tree_inputs(&scene.z0, params.nodes, 3).params.samples, 16);
    }

    /// The sampler's energy cap at a probe point, `(φ + cap / A) / f`, never lets the
    /// model's crater reach deeper than `cap` there (vertical beam, nominal model), for a
    /// Gaussian and a flat-topped profile; the robust spread and the tilt only lower `f`.
    #[test]
    fn the_probe_energy_cap_keeps_the_crater_within_the_depth_at_the_probe() {
        let nominal = kernels::Robustness::nominal();
        let spread = kernels::Robustness {
            samples: 16,
            inflation: 1.7,
            lateral_sd_mm: 0.05,
            sigma_sd_rel: 0.1,
            p_sd: 0.5,
            ..nominal
        };
        for lti in [LtiParams::default(), LtiParams::default().gaussian()] {
            let mut last = 1.0;
            for k in 0..=40 {
                let d = 0.025 * k as f64;
                let f = probe_depth_share(&lti, &nominal, 0.0, d);
                assert!(f <= last + 1e-12, "share rises with distance at {d} mm (P {})", lti.p);
                last = f;
                for cap in [0.0, 0.05, 0.2, 0.6] {
                    let e = (lti.phi_j + cap / lti.a_mm_per_j) / f.max(1e-6);
                    let depth = lti.depth_mm(d, e);
                    assert!(
                        depth <= cap + 1e-6,
                        "P {}: {depth} mm at {d} mm under a cap of {cap}",
                        lti.p
                    );
                }
                let tilted = probe_depth_share(&lti, &nominal, 10f64.to_radians(), d);
                let robust = probe_depth_share(&lti, &spread, 0.0, d);
                assert!(tilted >= f - 1e-12 && robust >= f - 1e-12, "{d}: {f} {tilted} {robust}");
            }
            assert_eq!(probe_depth_share(&lti, &spread, 0.0, 0.0), 1.0);
        }
    }

    #[test]
    fn reported_best_cost_is_the_cost_of_replaying_the_path() {
        let (sc, scene) = small("");
        let planner = Planner::new(&scene, &sc.laser(), &sc.file.planner, &CpuEvaluator);
        let plan = planner.plan_tree(&scene.z0, 1500, 3);
        assert!(!plan.shots.is_empty() && plan.best_cost < plan.root_cost);
        assert!(plan.nodes == 1500 && plan.evaluations >= 1500);
        let z = replay(&sc, &scene, &plan);
        let cost = planner.cost(&z);
        // Node costs accumulate in f32 along the path (on both backends).
        assert!(
            (cost - plan.best_cost).abs() < 1e-5 * cost,
            "{cost} vs {}",
            plan.best_cost
        );
    }

    #[test]
    fn the_cost_sees_healthy_tissue_cut_outside_the_roi_unless_told_roi_only() {
        let (sc, scene) = small("");
        // A cut 0.3 mm deep on cells outside the ROI (healthy tissue no metric sees).
        let outside: Vec<usize> = (0..scene.roi.len()).filter(|&i| scene.roi[i] == 0.0).collect();
        assert!(!outside.is_empty());
        let mut z = scene.z0.z_mm.clone();
        for &i in &outside {
            z[i] -= 0.3;
        }
        let grid = Planner::new(&scene, &sc.laser(), &sc.file.planner, &CpuEvaluator);
        assert!(grid.cost(&z) > grid.cost(&scene.z0.z_mm) + 0.1);
        let roi_only = PlannerParams {
            cost_cells: CostCells::Roi,
            ..sc.file.planner.clone()
        };
        let roi = Planner::new(&scene, &sc.laser(), &roi_only, &CpuEvaluator);
        assert_eq!(roi.cost(&z), roi.cost(&scene.z0.z_mm));
    }

    #[test]
    fn same_seed_same_plan_on_any_thread_count() {
        let (sc, scene) = small("");
        let planner = Planner::new(&scene, &sc.laser(), &sc.file.planner, &CpuEvaluator);
        let plan_on = |threads: usize, seed: u64| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| planner.plan_tree(&scene.z0, 1500, seed))
        };
        let a = plan_on(1, 9);
        let b = plan_on(2, 9);
        let c = plan_on(3, 9);
        assert_eq!(a.shots, b.shots);
        assert_eq!(a.shots, c.shots);
        assert_eq!(a.best_cost.to_bits(), c.best_cost.to_bits());
        assert_ne!(a.shots, plan_on(2, 10).shots, "another seed, another plan");
    }

    #[test]
    fn constrained_plans_never_cross_the_constraint() {
        let sphere =
            "[[structures]]\nkind = \"sphere\"\ncenter_mm = [0.3, 0.0]\nradius_mm = 1.2\ntop_below_surface_mm = 0.4\n";
        let (sc, scene) = small(sphere);
        assert!(scene.constraint.iter().any(|c| c.is_finite()));
        let planner = Planner::new(&scene, &sc.laser(), &sc.file.planner, &CpuEvaluator);
        for seed in 0..3 {
            let plan = planner.plan_tree(&scene.z0, 1500, seed);
            assert!(!plan.shots.is_empty());
            let z = replay(&sc, &scene, &plan);
            assert_eq!(crate::closed_loop::metrics::violations(&scene, &z), 0, "seed {seed}");
        }
    }

    #[test]
    fn no_planned_shot_tilts_more_than_10_degrees_in_total() {
        let (sc, scene) = small("");
        let planner = Planner::new(&scene, &sc.laser(), &sc.file.planner, &CpuEvaluator);
        let inp = planner.tree_inputs(&scene.z0, 1500, 1);
        // 20 × 20 per-axis values, of which the corners beyond 10° in total are dropped.
        assert!(inp.tilts.len() < 400 && inp.tilts.len() > 250, "{}", inp.tilts.len());
        let mut tilted = 0;
        for seed in 0..4 {
            for s in planner.plan_tree(&scene.z0, 1500, seed).shots {
                assert!(s.tilt_rad() <= crate::model::shot::TILT_MAX_RAD + 1e-6, "{s:?}");
                tilted += (s.tilt_rad() > 0.12) as usize;
            }
        }
        assert!(tilted > 0, "the search uses large combined tilts too");
    }

    #[test]
    fn a_finished_surface_yields_an_empty_plan_not_a_hang() {
        let (sc, scene) = small("");
        let planner = Planner::new(&scene, &sc.laser(), &sc.file.planner, &CpuEvaluator);
        let done = Heightfield {
            grid: *scene.grid(),
            z_mm: scene.target.clone(),
        };
        let plan = planner.plan_tree(&done, 1500, 1);
        assert!(plan.shots.is_empty());
        assert_eq!(plan.best_cost, 0.0);
    }

    #[test]
    fn invalid_settings_are_rejected_with_the_field() {
        let p = PlannerParams {
            lambda: 0.5,
            ..Default::default()
        };
        assert_eq!(p.validate().unwrap_err().0, "lambda");
        let p = PlannerParams {
            parents_per_round: 0,
            ..Default::default()
        };
        assert_eq!(p.validate().unwrap_err().0, "parents_per_round");
    }
}
