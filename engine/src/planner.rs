//! The sampling-based MPC tree of the paper's Alg. 1 (Wang 2024), batched.
//!
//! Each *round* draws `parents_per_round` parents from the tree (weighted by
//! `max((C_max - C)^power, 1e-6)`), samples `batch / parents_per_round` shots for each, and
//! hands the whole batch to an [`Evaluator`] (the CPU twins in parallel with rayon, or the
//! GPU backend). Every feasible child becomes a node. Nodes store only their shot, their
//! parent, their cost's sum of squares and a lower bound of their surface: a child differs
//! from its parent only inside the crater footprint, so its cost is its parent's plus the
//! footprint-local change the kernel computed. Parent surfaces are rebuilt on demand from
//! the nearest cached ancestor and discarded a few rounds after their last use, so memory
//! stays bounded by a few times `parents_per_round` surfaces, not by the node count.
//!
//! Determinism: all sampling happens from generators derived from `(seed, round, draw)`
//! before evaluation, evaluation is a pure function of its inputs, and children enter the
//! tree in candidate order — the plan is the same for any thread count.

use crate::heightfield::{bilinear, Grid, Heightfield};
use crate::kernels::{self, GridInfo, KShot, Model, ShotEval};
use crate::lti::{self, LtiParams};
use crate::rng::{derive_seed, rng_for, Rng};
use crate::scene::Scene;
use rand::{Rng as _, SeedableRng};
use rand_distr::StandardNormal;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::Arc;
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
    /// Overcut weight lambda ≥ 1 of the cost `sqrt(mean((u + lambda o)^2))`.
    pub lambda: f64,
    /// Exponent of the node weight `max((C_max - C)^power, 1e-6)`.
    pub node_weight_power: f64,
    /// Divide `C_max - C` by the tree's cost range `C_max - C_min` before raising it to
    /// `node_weight_power` (scale-free); `false` = the reference code's raw costs, under
    /// which every node sits at the 1e-6 floor once costs differ by less than ~0.1 mm.
    pub normalize_node_weight: bool,
    /// Largest tilt per axis (degrees).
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
    /// overcutting them; on wells of other sizes and depths than the shipped ones this
    /// raised IoU and lowered overcut (see the engine-core closing note). The reference
    /// code has no limit.
    pub max_shot_depth_mm: f64,
    /// Shots of the best path executed before re-planning (receding horizon).
    pub horizon: usize,
    /// When a tree finds no shot that lowers the cost, it is grown again with
    /// `nodes * stall_growth` nodes (once) before the planner gives up.
    pub stall_growth: usize,
    /// Evaluations allowed per tree, as a multiple of `nodes` (rejected candidates count).
    pub max_evaluations_factor: usize,
}

impl Default for PlannerParams {
    fn default() -> Self {
        PlannerParams {
            nodes: 10_000,
            batch: 512,
            parents_per_round: 16,
            lambda: 2.0,
            node_weight_power: 6.0,
            normalize_node_weight: true,
            tilt_max_deg: 10.0,
            tilt_steps: 20,
            energy_steps: 100,
            energy_spread_j: 0.5,
            energy_uniform_frac: 0.1,
            max_shot_depth_mm: 0.5,
            horizon: 3,
            stall_growth: 4,
            max_evaluations_factor: 20,
        }
    }
}

impl PlannerParams {
    /// Checks every field; the error is `(field, value, reason)`.
    pub fn validate(&self) -> Result<(), (String, String, String)> {
        let bad = |f: &str, v: String, r: &str| Err((f.to_string(), v, r.to_string()));
        if self.nodes < 2 {
            return bad("nodes", self.nodes.to_string(), "must be at least 2");
        }
        if self.batch == 0 || self.parents_per_round == 0 || self.parents_per_round > self.batch {
            return bad(
                "parents_per_round",
                self.parents_per_round.to_string(),
                "must be in [1, batch]",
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
        if self.tilt_steps == 0 {
            return bad("tilt_steps", "0".into(), "must be at least 1");
        }
        if self.energy_steps == 0 {
            return bad("energy_steps", "0".into(), "must be at least 1");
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
        if self.horizon == 0 {
            return bad("horizon", "0".into(), "must be at least 1");
        }
        if self.max_evaluations_factor == 0 {
            return bad("max_evaluations_factor", "0".into(), "must be at least 1");
        }
        Ok(())
    }
}

/// One planned shot: aim point on the surface, tilts and energy.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PlannedShot {
    /// Aim x (mm).
    pub x_mm: f32,
    /// Aim y (mm).
    pub y_mm: f32,
    /// Aim height: the surface the planner expected there (mm).
    pub z_mm: f32,
    /// Tilt about x (rad).
    pub tilt_x_rad: f32,
    /// Tilt about y (rad).
    pub tilt_y_rad: f32,
    /// Commanded energy (J).
    pub energy_j: f32,
}

impl PlannedShot {
    /// The kernel form of this shot under model `params`.
    pub fn kshot(&self, params: &LtiParams) -> KShot {
        KShot::new(
            params,
            [self.x_mm, self.y_mm, self.z_mm],
            [self.tilt_x_rad, self.tilt_y_rad],
            self.energy_j,
        )
    }
    /// Duty cycle (%) that delivers this energy (Table I).
    pub fn duty_pct(&self) -> f64 {
        lti::duty_from_energy(self.energy_j as f64).unwrap_or(f64::NAN)
    }
}

/// The read-only inputs of every kernel call of one tree.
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
}

/// One parent surface handed to an evaluator.
pub struct ParentView<'a> {
    /// Heights, full grid.
    pub z: &'a [f32],
    /// Lower bound of those heights.
    pub z_lo: f32,
}

/// A candidate: a shot on parent `slot` of the batch's parent list.
#[derive(Clone, Copy, Debug)]
pub struct Candidate {
    /// Index into the parent list.
    pub slot: u32,
    /// The shot.
    pub shot: KShot,
}

/// Evaluates batches of candidate shots. Implemented by the CPU twins ([`CpuEvaluator`]);
/// the GPU backend implements the same interface.
pub trait Evaluator: Sync {
    /// Short name of the backend (`cpu`, `gpu`).
    fn name(&self) -> &str;
    /// Evaluates every candidate; `out[i]` belongs to `cands[i]`.
    fn evaluate(&self, problem: &Problem, parents: &[ParentView], cands: &[Candidate]) -> Vec<ShotEval>;
}

/// The CPU backend: the kernel twins run in parallel over candidates with rayon.
#[derive(Clone, Copy, Debug, Default)]
pub struct CpuEvaluator;

impl Evaluator for CpuEvaluator {
    fn name(&self) -> &str {
        "cpu"
    }
    fn evaluate(&self, p: &Problem, parents: &[ParentView], cands: &[Candidate]) -> Vec<ShotEval> {
        cands
            .par_iter()
            .with_min_len(8)
            .map(|c| {
                let parent = &parents[c.slot as usize];
                kernels::evaluate_shot(
                    &p.grid,
                    &p.model,
                    parent.z,
                    p.target,
                    p.constraint,
                    p.roi,
                    &c.shot,
                    parent.z_lo,
                    p.z_hi,
                    p.lambda,
                )
            })
            .collect()
    }
}

#[derive(Clone, Copy, Debug)]
struct Node {
    parent: u32,
    depth: u32,
    shot: PlannedShot,
    sum_sq: f64,
    z_lo: f32,
}

/// A materialised surface and the remaining-material distribution of its aim points.
struct Surface {
    z: Vec<f32>,
    /// Running sum of the material above the objective over the tree's material cells
    /// (cells without material add a zero-width step and are never drawn).
    aim_cum: Vec<f64>,
}

impl Surface {
    /// `cells`: the only cells that can hold material above the objective (those where
    /// the root does; surfaces only ever move down).
    fn new(z: Vec<f32>, target: &[f32], cells: &[u32]) -> Self {
        let mut acc = 0.0f64;
        let aim_cum = cells
            .iter()
            .map(|&i| {
                acc += (z[i as usize] - target[i as usize]).max(0.0) as f64;
                acc
            })
            .collect();
        Surface { z, aim_cum }
    }
}

/// The result of one tree.
#[derive(Clone, Debug)]
pub struct Plan {
    /// The path root → lowest-cost node (empty when no shot lowers the cost).
    pub shots: Vec<PlannedShot>,
    /// Cost `C` of the root.
    pub root_cost: f64,
    /// Cost `C` of the chosen node.
    pub best_cost: f64,
    /// Nodes in the tree.
    pub nodes: usize,
    /// Candidates evaluated (rejected ones included).
    pub evaluations: u64,
    /// Candidates rejected for violating the constraint.
    pub rejected: u64,
    /// Rounds (batches).
    pub rounds: usize,
    /// Deepest node.
    pub max_depth: usize,
    /// Wall time of the tree (s).
    pub wall_s: f64,
}

/// Rounds a materialised parent surface stays cached after its last use.
const CACHE_ROUNDS: usize = 4;

/// Plans one tree from `surface` under `scene`.
pub struct Planner<'a> {
    scene: &'a Scene,
    lti: LtiParams,
    params: &'a PlannerParams,
    evaluator: &'a dyn Evaluator,
}

impl<'a> Planner<'a> {
    /// A planner for a scene, crater model, settings and backend.
    pub fn new(scene: &'a Scene, lti: LtiParams, params: &'a PlannerParams, evaluator: &'a dyn Evaluator) -> Self {
        Planner {
            scene,
            lti,
            params,
            evaluator,
        }
    }

    /// Builds one tree with `nodes` nodes from `surface`, seeded by `seed`.
    pub fn plan_tree(&self, surface: &Heightfield, nodes: usize, seed: u64) -> Plan {
        let t0 = Instant::now();
        let scene = self.scene;
        let grid = surface.grid;
        let n_roi = scene.roi_cells().max(1) as f64;
        let lambda = self.params.lambda as f32;
        let (root_lo, root_hi) = surface.min_max();
        let problem = Problem {
            grid: GridInfo::from(&grid),
            model: Model::from(&self.lti),
            target: &scene.target,
            constraint: &scene.constraint,
            roi: &scene.roi,
            lambda,
            z_hi: root_hi,
        };
        let root_sum = kernels::sum_cost(&surface.z_mm, &scene.target, &scene.roi, lambda);
        let root_shot = PlannedShot {
            x_mm: 0.0,
            y_mm: 0.0,
            z_mm: 0.0,
            tilt_x_rad: 0.0,
            tilt_y_rad: 0.0,
            energy_j: 0.0,
        };
        let mut tree = vec![Node {
            parent: u32::MAX,
            depth: 0,
            shot: root_shot,
            sum_sq: root_sum,
            z_lo: root_lo,
        }];
        let mut cache: HashMap<u32, Arc<Surface>> = HashMap::new();
        let mut last_used: HashMap<u32, usize> = HashMap::from([(0, 0)]);
        // Aims are drawn only inside the objective's footprint: "material above the
        // objective" elsewhere is scan noise on tissue that must stay, not tumour.
        let material_cells: Vec<u32> = (0..grid.len() as u32)
            .filter(|&i| {
                let i = i as usize;
                scene.target[i] < scene.z0.z_mm[i] && surface.z_mm[i] > scene.target[i]
            })
            .collect();
        cache.insert(
            0,
            Arc::new(Surface::new(surface.z_mm.clone(), &scene.target, &material_cells)),
        );
        let sampler = ShotSampler::new(&self.lti, self.params);
        let constraint = scene
            .constraint
            .iter()
            .any(|c| c.is_finite())
            .then_some(&scene.constraint[..]);
        let (mut evaluations, mut rejected, mut rounds) = (0u64, 0u64, 0usize);
        let max_evals = (nodes * self.params.max_evaluations_factor) as u64;
        let per_draw = (self.params.batch / self.params.parents_per_round).max(1);
        let (mut cost_max, mut cost_min) = (root_sum, root_sum);
        let mut weights: Vec<f64> = Vec::new();
        while tree.len() < nodes && evaluations < max_evals {
            let round_seed = derive_seed(seed, "round", rounds as u64);
            let mut rng = Rng::seed_from_u64(round_seed);
            // 1. Parent draws, weighted toward low cost.
            weights.clear();
            let c_max = (cost_max.max(0.0) / n_roi).sqrt();
            let c_min = (cost_min.max(0.0) / n_roi).sqrt();
            // Costs are normalised to the tree's range so the weighting does not depend on
            // the units or on how far the resection has come.
            let range = if self.params.normalize_node_weight {
                (c_max - c_min).max(1e-12)
            } else {
                1.0
            };
            let power = self.params.node_weight_power;
            let int_power = (power.fract() == 0.0 && power <= 64.0).then_some(power as i32);
            let mut acc = 0.0;
            for n in &tree {
                let c = (n.sum_sq.max(0.0) / n_roi).sqrt();
                let x = (c_max - c).max(0.0) / range;
                acc += match int_power {
                    Some(k) => x.powi(k),
                    None => x.powf(power),
                }
                .max(1e-6);
                weights.push(acc);
            }
            let draws: Vec<u32> = (0..self.params.parents_per_round)
                .map(|_| {
                    let u = rng.random::<f64>() * acc;
                    weights.partition_point(|&w| w <= u).min(tree.len() - 1) as u32
                })
                .collect();
            // 2. Materialise the distinct parents (from the nearest cached ancestor).
            let mut distinct: Vec<u32> = draws.clone();
            distinct.sort_unstable();
            distinct.dedup();
            let built: Vec<(u32, Arc<Surface>)> = distinct
                .par_iter()
                .map(|&id| (id, self.materialize(&tree, &cache, id, &problem, &material_cells)))
                .collect();
            // Keep what this round used; forget surfaces unused for CACHE_ROUNDS rounds. The
            // cache only saves work: a surface rebuilt from any ancestor is bit-identical.
            for (id, s) in &built {
                cache.insert(*id, s.clone());
                last_used.insert(*id, rounds);
            }
            last_used.retain(|id, r| *id == 0 || *r + CACHE_ROUNDS > rounds);
            cache.retain(|id, _| last_used.contains_key(id));
            let slot_of: HashMap<u32, u32> = built.iter().enumerate().map(|(k, (id, _))| (*id, k as u32)).collect();
            // 3. Sample shots per draw from per-draw generators (order-independent).
            let sampled: Vec<(u32, PlannedShot)> = draws
                .par_iter()
                .enumerate()
                .flat_map_iter(|(d, id)| {
                    let slot = slot_of[id];
                    let surf = &built[slot as usize].1;
                    let mut r = rng_for(round_seed, "draw", d as u64);
                    (0..per_draw)
                        .filter_map(|_| sampler.sample(&grid, surf, &material_cells, &scene.target, constraint, &mut r))
                        .map(move |shot| (slot, shot))
                        .collect::<Vec<_>>()
                })
                .collect();
            let cands: Vec<Candidate> = sampled
                .iter()
                .map(|&(slot, shot)| Candidate {
                    slot,
                    shot: shot.kshot(&self.lti),
                })
                .collect();
            // 4. Evaluate the batch.
            let views: Vec<ParentView> = built
                .iter()
                .map(|(id, s)| ParentView {
                    z: &s.z,
                    z_lo: tree[*id as usize].z_lo,
                })
                .collect();
            let evals = if cands.is_empty() {
                Vec::new()
            } else {
                self.evaluator.evaluate(&problem, &views, &cands)
            };
            evaluations += cands.len() as u64;
            rounds += 1;
            // 5. Feasible children join the tree in candidate order.
            for ((c, e), (_, shot)) in cands.iter().zip(&evals).zip(&sampled) {
                if tree.len() >= nodes {
                    break;
                }
                if e.feasible == 0 {
                    rejected += 1;
                    continue;
                }
                if !e.z_min_mm.is_finite() {
                    continue; // cut nothing
                }
                let pid = built[c.slot as usize].0;
                let p = tree[pid as usize];
                let sum_sq = p.sum_sq + e.delta_sum_sq;
                cost_max = cost_max.max(sum_sq);
                cost_min = cost_min.min(sum_sq);
                tree.push(Node {
                    parent: pid,
                    depth: p.depth + 1,
                    shot: *shot,
                    sum_sq,
                    z_lo: p.z_lo.min(e.z_min_mm),
                });
            }
            drop(views);
            if cands.is_empty() {
                break; // nothing left to aim at
            }
        }
        // Lowest cost; ties go to the earliest node.
        let mut best = 0usize;
        for (i, n) in tree.iter().enumerate() {
            if n.sum_sq < tree[best].sum_sq {
                best = i;
            }
        }
        let mut shots = Vec::new();
        let mut id = best as u32;
        while id != 0 {
            shots.push(tree[id as usize].shot);
            id = tree[id as usize].parent;
        }
        shots.reverse();
        Plan {
            shots,
            root_cost: (root_sum / n_roi).sqrt(),
            best_cost: (tree[best].sum_sq.max(0.0) / n_roi).sqrt(),
            nodes: tree.len(),
            evaluations,
            rejected,
            rounds,
            max_depth: tree.iter().map(|n| n.depth as usize).max().unwrap_or(0),
            wall_s: t0.elapsed().as_secs_f64(),
        }
    }

    /// Rebuilds node `id`'s surface: the nearest cached ancestor's surface with the
    /// remaining shots of the path applied by the `apply_shot` kernel.
    fn materialize(
        &self,
        tree: &[Node],
        cache: &HashMap<u32, Arc<Surface>>,
        id: u32,
        p: &Problem,
        cells: &[u32],
    ) -> Arc<Surface> {
        if let Some(s) = cache.get(&id) {
            return s.clone();
        }
        let mut path = Vec::new();
        let mut cur = id;
        while !cache.contains_key(&cur) {
            path.push(cur);
            cur = tree[cur as usize].parent;
        }
        let mut z = cache[&cur].z.clone();
        for &n in path.iter().rev() {
            let node = &tree[n as usize];
            let parent_lo = tree[node.parent as usize].z_lo;
            kernels::apply_shot(
                &p.grid,
                &p.model,
                &mut z,
                &node.shot.kshot(&self.lti),
                parent_lo,
                p.z_hi,
            );
        }
        Arc::new(Surface::new(z, p.target, cells))
    }

    /// Cost `C` of a surface under this planner's weighting.
    pub fn cost(&self, z: &[f32]) -> f64 {
        let s = kernels::sum_cost(z, &self.scene.target, &self.scene.roi, self.params.lambda as f32);
        (s / self.scene.roi_cells().max(1) as f64).sqrt()
    }
}

/// Draws candidate shots on a surface (SPEC §6 sampling choices).
struct ShotSampler {
    tilts: Vec<f32>,
    energies: Vec<f32>,
    spread: f64,
    uniform_frac: f64,
    lti: LtiParams,
    /// Lateral offsets (mm) of the points where a shot's depth is checked against the
    /// constraint before it is proposed: the aim and rings out to the largest crater radius.
    probes: Vec<[f32; 2]>,
}

impl ShotSampler {
    fn new(lti: &LtiParams, p: &PlannerParams) -> Self {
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
        let mut probes = vec![[0.0f32, 0.0]];
        for (ring, n) in [(0.5f32, 6usize), (0.8, 12), (1.0, 16)] {
            for k in 0..n {
                let a = std::f32::consts::TAU * (k as f32 + 0.5 * ring) / n as f32;
                probes.push([ring * r * a.cos(), ring * r * a.sin()]);
            }
        }
        ShotSampler {
            tilts,
            energies,
            spread: p.energy_spread_j,
            uniform_frac: p.energy_uniform_frac,
            lti: *lti,
            probes,
        }
    }

    /// One shot on `surf`, or `None` when no material is left above the objective.
    #[allow(clippy::too_many_arguments)]
    fn sample(
        &self,
        grid: &Grid,
        surf: &Surface,
        cells: &[u32],
        target: &[f32],
        constraint: Option<&[f32]>,
        rng: &mut Rng,
    ) -> Option<PlannedShot> {
        let total = *surf.aim_cum.last()?;
        // Aim cell weighted by the material left above the objective, jittered in the cell.
        let u = rng.random::<f64>() * total;
        if total <= 0.0 {
            return None;
        }
        let k = surf.aim_cum.partition_point(|&c| c <= u).min(cells.len() - 1);
        let cell = cells[k] as usize;
        let (ix, iy) = (cell % grid.nx, cell / grid.nx);
        let s = grid.spacing_mm;
        let x = (grid.x_mm(ix) + s * (rng.random::<f64>() - 0.5)) as f32;
        let y = (grid.y_mm(iy) + s * (rng.random::<f64>() - 0.5)) as f32;
        let tilt_x = self.tilts[rng.random_range(0..self.tilts.len())];
        let tilt_y = self.tilts[rng.random_range(0..self.tilts.len())];
        let v = lti::beam_direction(tilt_x, tilt_y);
        let vz = v[2].abs();
        // Project the objective point (x, y, t) back along the beam to the surface.
        let t0 = bilinear(grid, target, x, y);
        let (mut ax, mut ay) = (x, y);
        let mut path = 0.0f32;
        for _ in 0..4 {
            let zs = bilinear(grid, &surf.z, ax, ay);
            path = ((zs - t0) / vz).max(0.0);
            ax = x - path * v[0];
            ay = y - path * v[1];
        }
        let [xmin, ymin, xmax, ymax] = grid.bounds_mm();
        ax = ax.clamp(xmin as f32, xmax as f32);
        ay = ay.clamp(ymin as f32, ymax as f32);
        let az = bilinear(grid, &surf.z, ax, ay);
        // Energies that keep the crater above the constraint at every probe point.
        let mut ne = self.energies.len();
        if let Some(c) = constraint {
            let cap = self
                .probes
                .iter()
                .map(|o| {
                    let (px, py) = (ax + o[0], ay + o[1]);
                    (bilinear(grid, &surf.z, px, py) - bilinear(grid, c, px, py)) / vz
                })
                .fold(f32::INFINITY, f32::min);
            let e_cap = self.lti.energy_for_depth(cap.max(0.0) as f64) as f32;
            ne = self.energies.partition_point(|&e| e <= e_cap).max(1);
        }
        // Energy: around the one that cuts exactly the remaining depth.
        let e_star = self.lti.energy_for_depth(path as f64);
        let idx = if rng.random::<f64>() < self.uniform_frac {
            rng.random_range(0..ne)
        } else {
            let (lo, hi) = (self.energies[0] as f64, self.energies[ne - 1] as f64);
            let mut e = e_star;
            for _ in 0..8 {
                e = e_star + self.spread * rng.sample::<f64, _>(StandardNormal);
                if e >= lo && e <= hi {
                    break;
                }
            }
            let step = (self.energies[self.energies.len() - 1] as f64 - lo) / (self.energies.len().max(2) - 1) as f64;
            (((e.clamp(lo, hi) - lo) / step.max(1e-12)).round() as usize).min(ne - 1)
        };
        Some(PlannedShot {
            x_mm: ax,
            y_mm: ay,
            z_mm: az,
            tilt_x_rad: tilt_x,
            tilt_y_rad: tilt_y,
            energy_j: self.energies[idx],
        })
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
            kernels::apply_shot(&g, &m, &mut z, &s.kshot(&sc.laser().lti), lo, hi);
        }
        z
    }

    #[test]
    fn reported_best_cost_is_the_cost_of_replaying_the_path() {
        let (sc, scene) = small("");
        let planner = Planner::new(&scene, sc.laser().lti_capped(), &sc.file.planner, &CpuEvaluator);
        let plan = planner.plan_tree(&scene.z0, 1500, 3);
        assert!(!plan.shots.is_empty() && plan.best_cost < plan.root_cost);
        assert!(plan.nodes == 1500 && plan.evaluations >= 1500);
        let z = replay(&sc, &scene, &plan);
        let cost = planner.cost(&z);
        assert!((cost - plan.best_cost).abs() < 1e-9, "{cost} vs {}", plan.best_cost);
    }

    #[test]
    fn same_seed_same_plan_on_any_thread_count() {
        let (sc, scene) = small("");
        let planner = Planner::new(&scene, sc.laser().lti_capped(), &sc.file.planner, &CpuEvaluator);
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
        let planner = Planner::new(&scene, sc.laser().lti_capped(), &sc.file.planner, &CpuEvaluator);
        for seed in 0..3 {
            let plan = planner.plan_tree(&scene.z0, 1500, seed);
            assert!(!plan.shots.is_empty());
            let z = replay(&sc, &scene, &plan);
            assert_eq!(crate::metrics::violations(&scene, &z), 0, "seed {seed}");
        }
    }

    #[test]
    fn a_finished_surface_yields_an_empty_plan_not_a_hang() {
        let (sc, scene) = small("");
        let planner = Planner::new(&scene, sc.laser().lti_capped(), &sc.file.planner, &CpuEvaluator);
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
