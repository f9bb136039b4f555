//! One planning tree as a sequence of kernels: the CPU twins of `shaders/tree.wgsl`.
//!
//! A tree grows in rounds. Every round runs the same six kernels, on the device for the
//! GPU backend (the tree lives in device buffers; the host reads back a few bytes per
//! chunk of rounds and the best path at the end) and here for the CPU backend:
//!
//! 1. [`draw_parents`] — node weights `max(x^power, 1e-6)` with
//!    `x = (C_max − C) / (C_max − C_min)`, quantised to integers so that their prefix sum is
//!    exact and order-independent; `parents` weighted draws; the distinct parents become
//!    *slots*, each with its path from the root.
//! 2. [`materialize`] — each slot's surface: the root with the path's shots applied.
//! 3. [`aim_prefix`] — per slot, the integer prefix sum of the material left above the
//!    objective over the material cells (the aim distribution).
//! 4. [`sample_shot`] — one candidate per invocation: aim cell by material, jitter, tilts,
//!    projection back along the beam, the constraint probe cap on the energy, the energy
//!    draw.
//! 5. `evaluate_shot` ([`crate::model::kernels::evaluate_sample`]) — per candidate and
//!    perturbation sample: cost change, feasibility and lowest new height over the
//!    footprint. Both backends stop at a rejected candidate: the CPU at its first
//!    infeasible sample, the device in two passes (`evaluate_first`: the
//!    [`FIRST_SAMPLES`] of every candidate; `evaluate_rest`: the others, only for the
//!    candidates those left feasible).
//! 6. [`accept`] — each candidate's samples combined ([`crate::model::kernels::combine_samples`]:
//!    feasible only if every sample is, cost change the nominal sample's or their mean,
//!    `TreeParams::cost_mean`); feasible children join
//!    the tree in candidate order; counters, the cost range and the stop flag are updated.
//!
//! At the end [`best_node`] finds the lowest-cost node (ties to the earliest) and its path.
//!
//! Random numbers come from a counter-based hash keyed by `(seed, round, stream)` ([`crate::model::hash_rng::Rng`]),
//! so each invocation draws the same numbers on either backend and in any order. Node costs
//! accumulate in f32 on both backends; weights and aim sums are integers. What can still
//! differ between backends is the last bit of the device's `sqrt`, of the `log`/`pow` a
//! perturbation sample's crater radius takes, and the fused multiply–adds the device
//! compiler may form (the crater profile is the same polynomial on both,
//! [`crate::model::kernel_math`]): a cost that lands on a quantisation or
//! ranking boundary can send the trees apart. The planner-parity tests therefore compare
//! plans where they agree and metrics within a stated tolerance where they need not.

mod cache;
mod grow;
mod kernels;

pub use grow::{grow_tree_cpu, grow_tree_cpu_from, grow_tree_cpu_nodes, inputs, TreeSettings};
pub use kernels::{
    accept, aim_prefix, best_node, bilin, bilin_at, draw_parents, initial_state, material_units, materialize,
    node_weight, path_to, sample_shot, SAMPLE_STREAM,
};

use crate::model::kernels::{GridInfo, KernelShot, Model};

/// Samples the device evaluates for every candidate before the others (the nominal one and
/// sample 1, whose energy is always the hot draw): the other samples of a candidate either
/// rejected run no footprint. WGSL twin: `FIRST_SAMPLES` in `shaders/evaluate_shot.wgsl`.
pub const FIRST_SAMPLES: usize = 2;

/// Deepest node a tree may hold (the device keeps each slot's path in a fixed array).
pub const MAX_DEPTH: usize = 256;
/// Workgroup size of the single-workgroup kernels (`draw_parents`, `aim_prefix`, `accept`,
/// `best_node`); the CPU twins split their loops into the same chunks.
pub const WG: usize = 256;

/// Constants of one tree. WGSL twin: `struct TreeParams` in `shaders/tree.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct TreeParams {
    /// Grid.
    pub grid: GridInfo,
    /// Crater model.
    pub model: Model,
    /// Overcut weight.
    pub lambda: f32,
    /// Upper bound of every surface in the tree (the root's maximum).
    pub z_hi: f32,
    /// Cells per surface.
    pub n_cells: u32,
    /// Cells that can hold material above the objective.
    pub n_material: u32,
    /// Node capacity of the tree.
    pub nodes_max: u32,
    /// Parent draws per round.
    pub parents: u32,
    /// Candidates per draw.
    pub per_draw: u32,
    /// Evaluations allowed for the whole tree.
    pub max_evals: u32,
    /// Seed, low 32 bits.
    pub seed_lo: u32,
    /// Seed, high 32 bits.
    pub seed_hi: u32,
    /// Node-weight exponent.
    pub weight_power: f32,
    /// The exponent as an integer (repeated multiplication), or 0 to use `pow`.
    pub weight_int_power: u32,
    /// Integer units per unit of node weight (weights in [1, scale + 1]).
    pub weight_scale: f32,
    /// Integer units per mm of material above the objective.
    pub aim_scale: f32,
    /// ROI cells (for the RMS cost).
    pub n_roi: f32,
    /// 1 = divide `C_max − C` by the cost range.
    pub normalize: u32,
    /// Tilt pairs (total tilt within 10°).
    pub n_tilt_pairs: u32,
    /// Energy values.
    pub n_energies: u32,
    /// Constraint probe points.
    pub n_probes: u32,
    /// 1 when a constraint exists.
    pub has_constraint: u32,
    /// `1 / A` (J/mm), for the energy that cuts a given depth.
    pub inv_a_j_per_mm: f32,
    /// phi (J).
    pub phi_j: f32,
    /// Energy draw spread (J).
    pub spread_j: f32,
    /// Fraction of uniform energy draws.
    pub uniform_frac: f32,
    /// `1 / spacing` (1/mm).
    pub inv_spacing: f32,
    /// Grid bounds: x min (mm).
    pub x_min: f32,
    /// y min.
    pub y_min: f32,
    /// x max.
    pub x_max: f32,
    /// y max.
    pub y_max: f32,
    /// `1 / step` of the evenly spaced energy values (0 with a single value).
    pub inv_energy_step: f32,
    /// Perturbation samples per candidate ([`crate::model::kernels::Robustness::sample_count`]).
    pub samples: u32,
    /// The constraint probe cap divides the depth a shot may cut by this (≥ 1): the
    /// samples' worst depth per joule over the nominal one.
    pub cap_depth_factor: f32,
    /// Finishing layer (mm): a shot aims to leave this much above the objective unless
    /// less than twice it remains (then it aims for all of it).
    pub finish_layer_mm: f32,
    /// 1 = a candidate's cost change is the mean over its samples; 0 = the nominal
    /// sample's (the planner's `robust_cost`).
    pub cost_mean: u32,
    /// Padding to the WGSL layout (no data).
    pub _pad1: u32,
    /// Padding.
    pub _pad2: u32,
}
const _: () = assert!(std::mem::size_of::<TreeParams>() == 208);

/// One node. WGSL twin: `struct Node` in `shaders/tree.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Node {
    /// The shot that made this node (zero for the root).
    pub shot: KernelShot,
    /// Parent node (`u32::MAX` for the root).
    pub parent: u32,
    /// Depth (root 0).
    pub depth: u32,
    /// The cost's sum of squares.
    pub sum_sq: f32,
    /// Lower bound of the node's surface.
    pub z_lo: f32,
    /// Tilt about x (rad) of the shot that made this node.
    pub tilt_x_rad: f32,
    /// Tilt about y (rad).
    pub tilt_y_rad: f32,
    /// Padding to the WGSL layout (no data).
    pub _pad0: u32,
    /// Padding.
    pub _pad1: u32,
}
const _: () = assert!(std::mem::size_of::<Node>() == 64);

/// The tree's counters. WGSL twin: `struct TreeState` in `shaders/tree.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct TreeState {
    /// Nodes in the tree.
    pub n_nodes: u32,
    /// Candidates evaluated.
    pub evaluations: u32,
    /// Candidates rejected by the constraint.
    pub rejected: u32,
    /// Rounds run.
    pub rounds: u32,
    /// 1 once the tree is finished.
    pub done: u32,
    /// Distinct parents of the current round.
    pub n_slots: u32,
    /// Deepest node.
    pub max_depth: u32,
    /// Lowest-cost node (set by `best_node`).
    pub best: u32,
    /// Lowest sum of squares in the tree.
    pub cost_min: f32,
    /// Highest sum of squares in the tree.
    pub cost_max: f32,
    /// Padding to the WGSL layout (no data).
    pub _pad0: u32,
    /// Padding.
    pub _pad1: u32,
}
const _: () = assert!(std::mem::size_of::<TreeState>() == 48);

/// Everything one tree reads: the constants and the read-only tables.
#[derive(Clone)]
pub struct TreeInputs {
    /// Constants.
    pub params: TreeParams,
    /// Objective heightfield.
    pub target: Vec<f32>,
    /// Constraint heightfield, `-inf` replaced by [`crate::model::kernels::NO_CONSTRAINT_MM`].
    pub constraint: Vec<f32>,
    /// ROI mask.
    pub roi: Vec<f32>,
    /// Root surface.
    pub root: Vec<f32>,
    /// The root node (its cost and lower bound).
    pub root_node: Node,
    /// Cells that can hold material above the objective.
    pub material: Vec<u32>,
    /// Tilt values (rad).
    pub tilts: Vec<[f32; 2]>,
    /// Beam directions of every tilt pair, in `tilts` order: `xyz` = unit
    /// direction, `w = 1 / |dir.z|`.
    pub dirs: Vec<[f32; 4]>,
    /// Energy values (J) and their squared crater radius: `(energy, r_max2)`.
    pub energies: Vec<[f32; 2]>,
    /// Constraint probes: `[dx, dy, 1 / f, 0]`, offsets (mm) from the aim and the inverse
    /// of the least share `f` of the axis fluence a crater reaches there.
    pub probes: Vec<[f32; 4]>,
    /// The spread of the perturbation samples every candidate is evaluated under.
    pub robust: crate::model::kernels::Robustness,
    /// The root surface's slopes ([`crate::model::kernels::surface_slopes`]), which the
    /// incidence loss reads in every node (empty when the model has none).
    pub slopes: Vec<[f32; 4]>,
}

/// What one tree yields.
#[derive(Clone, Debug)]
pub struct TreeOutput {
    /// Final counters (`best` set).
    pub state: TreeState,
    /// The best node's path from the root, root excluded.
    pub path: Vec<Node>,
    /// The best node.
    pub best: Node,
}
