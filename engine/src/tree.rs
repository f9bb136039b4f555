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
//! 5. `evaluate_shot` ([`crate::kernels::evaluate_shot`]) — cost change, feasibility and
//!    lowest new height over the footprint.
//! 6. [`accept`] — feasible children join the tree in candidate order; counters, the cost
//!    range and the stop flag are updated.
//!
//! At the end [`best_node`] finds the lowest-cost node (ties to the earliest) and its path.
//!
//! Random numbers come from a counter-based hash keyed by `(seed, round, stream)` ([`Rng`]),
//! so each invocation draws the same numbers on either backend and in any order. Node costs
//! accumulate in f32 on both backends; weights and aim sums are integers. What can still
//! differ between backends is the last bit of the device's `exp`/`pow`/`sqrt` (and fused
//! multiply–adds the device compiler may form): a cost that lands on a quantisation or
//! ranking boundary can send the trees apart. The planner-parity tests therefore compare
//! plans where they agree and metrics within a stated tolerance where they need not.

use crate::heightfield::Grid;
use crate::kernels::{self, GridInfo, KShot, Model};
use crate::planner::PlannedShot;
use rayon::prelude::*;

/// Deepest node a tree may hold (the device keeps each slot's path in a fixed array).
pub const MAX_DEPTH: usize = 256;
/// Workgroup size of the single-workgroup kernels (`draw_parents`, `aim_prefix`, `accept`,
/// `best_node`); the CPU twins split their loops into the same chunks.
pub const WG: usize = 256;
/// "No cell changed" marker of `Eval.z_min_mm` (WGSL `Z_NONE`).
pub const Z_NONE: f32 = 3.0e38;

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
    /// Tilt values per axis.
    pub n_tilts: u32,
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
    /// Padding.
    pub _pad: [u32; 2],
}
const _: () = assert!(std::mem::size_of::<TreeParams>() == 192);

/// One node. WGSL twin: `struct Node` in `shaders/tree.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Node {
    /// The shot that made this node (zero for the root).
    pub shot: KShot,
    /// Parent node (`u32::MAX` for the root).
    pub parent: u32,
    /// Depth (root 0).
    pub depth: u32,
    /// The cost's sum of squares.
    pub sum_sq: f32,
    /// Lower bound of the node's surface.
    pub z_lo: f32,
    /// Tilt about x (rad).
    pub tilt_x: f32,
    /// Tilt about y (rad).
    pub tilt_y: f32,
    /// Padding.
    pub _pad: [u32; 2],
}
const _: () = assert!(std::mem::size_of::<Node>() == 64);

impl Node {
    /// The planned shot this node stands for.
    pub fn planned(&self) -> PlannedShot {
        PlannedShot {
            x_mm: self.shot.aim[0],
            y_mm: self.shot.aim[1],
            z_mm: self.shot.aim[2],
            tilt_x_rad: self.tilt_x,
            tilt_y_rad: self.tilt_y,
            energy_j: self.shot.energy_j,
        }
    }
}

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
    /// Padding.
    pub _pad: [u32; 2],
}
const _: () = assert!(std::mem::size_of::<TreeState>() == 48);

/// A candidate as `sample_shot` writes it. WGSL twin: `struct Candidate` in `common.wgsl`
/// (`slot`, then the tilts and a valid flag in its padding).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct TreeCandidate {
    /// The shot (`r_max2 = 0` for an invalid candidate: it cuts nothing).
    pub shot: KShot,
    /// Slot of the parent.
    pub slot: u32,
    /// Tilt about x (rad), as bits.
    pub tilt_x_bits: u32,
    /// Tilt about y (rad), as bits.
    pub tilt_y_bits: u32,
    /// 1 when a shot was drawn (0 when the parent has no material left).
    pub valid: u32,
}
const _: () = assert!(std::mem::size_of::<TreeCandidate>() == 48);

/// An evaluation as the kernels write it. WGSL twin: `struct Eval` in `common.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct TreeEval {
    /// Cost change.
    pub delta_sum_sq: f32,
    /// Lowest new height, or [`Z_NONE`].
    pub z_min_mm: f32,
    /// 1 = feasible.
    pub feasible: u32,
    /// Padding.
    pub _pad: u32,
}
const _: () = assert!(std::mem::size_of::<TreeEval>() == 16);

/// Everything one tree reads: the constants and the read-only tables.
pub struct TreeInputs {
    /// Constants.
    pub params: TreeParams,
    /// Objective heightfield.
    pub target: Vec<f32>,
    /// Constraint heightfield, `-inf` replaced by `-3e38` (kernels assume finite floats).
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
    pub tilts: Vec<f32>,
    /// Beam directions of every tilt pair `(ix, iy)` at `ix * n_tilts + iy`: `xyz` = unit
    /// direction, `w = 1 / |dir.z|`.
    pub dirs: Vec<[f32; 4]>,
    /// Energy values (J) and their squared crater radius: `(energy, r_max2)`.
    pub energies: Vec<[f32; 2]>,
    /// Constraint probe offsets (mm).
    pub probes: Vec<[f32; 2]>,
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

// ---------------------------------------------------------------------------------------
// Random numbers: a counter-based hash (PCG output permutation of an LCG step, Jarzynski &
// Olano 2020), keyed by (seed, round, stream). WGSL twin: `hash_u32`, `rng_*`.

/// Hash of one u32. WGSL twin: `hash_u32`.
#[inline(always)]
pub fn hash_u32(x: u32) -> u32 {
    let state = x.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
    let word = ((state >> ((state >> 28) + 4)) ^ state).wrapping_mul(277_803_737);
    (word >> 22) ^ word
}

/// A stream of random numbers. WGSL twin: `struct Rng`, `rng_new`, `rng_next`.
#[derive(Clone, Copy, Debug)]
pub struct Rng {
    key: u32,
    ctr: u32,
}

impl Rng {
    /// The stream `stream` of round `round` of the tree seeded by `(seed_lo, seed_hi)`.
    #[inline(always)]
    pub fn new(p: &TreeParams, round: u32, stream: u32) -> Rng {
        let key = hash_u32(p.seed_lo ^ hash_u32(p.seed_hi ^ hash_u32(round ^ hash_u32(stream))));
        Rng { key, ctr: 0 }
    }
    /// Next 32 random bits.
    #[inline(always)]
    pub fn next_u32(&mut self) -> u32 {
        self.ctr = self.ctr.wrapping_add(1);
        hash_u32(self.key ^ hash_u32(self.ctr.wrapping_mul(0x9E37_79B9)))
    }
    /// Uniform in [0, 1) with 24 bits (exact in f32).
    #[inline(always)]
    pub fn uniform(&mut self) -> f32 {
        (self.next_u32() >> 8) as f32 * (1.0 / 16_777_216.0)
    }
    /// Approximately standard normal: the Irwin–Hall sum of four uniforms, rescaled. It
    /// needs only exact arithmetic, so both backends draw the same value.
    #[inline(always)]
    pub fn normal(&mut self) -> f32 {
        let s = self.uniform() + self.uniform() + self.uniform() + self.uniform();
        (s - 2.0) * 1.732_050_8
    }
}

// ---------------------------------------------------------------------------------------
// Kernel 1: draw_parents.

/// RMS cost of a sum of squares.
#[inline(always)]
fn rms(p: &TreeParams, sum_sq: f32) -> f32 {
    (sum_sq.max(0.0) / p.n_roi).sqrt()
}

/// Integer weight of node `n` given the tree's cost range. WGSL twin: `node_weight`.
#[inline(always)]
pub fn node_weight(p: &TreeParams, n: &Node, c_max: f32, inv_range: f32) -> u32 {
    let x = (c_max - rms(p, n.sum_sq)).max(0.0) * inv_range;
    let w = if p.weight_int_power > 0 {
        let mut w = 1.0f32;
        for _ in 0..p.weight_int_power {
            w *= x;
        }
        w
    } else {
        x.powf(p.weight_power)
    };
    ((w * p.weight_scale).floor() as u32).max(1)
}

/// Kernel `draw_parents` (one workgroup): weights and their prefix sum, the round's draws,
/// the distinct parents (slots, ascending node id) with their paths and lower bounds.
///
/// Outputs: `wsum[0..n]` inclusive prefix of weights; `slots[0..P]` node id per slot and
/// `slots[P..2P]` slot per draw; `slot_lo[s]`; `paths[s * MAX_DEPTH..]` node ids root →
/// leaf (root excluded, length = the node's depth). Sets `state.n_slots`.
#[allow(clippy::too_many_arguments)]
pub fn draw_parents(
    p: &TreeParams,
    nodes: &[Node],
    st: &mut TreeState,
    wsum: &mut [u32],
    slots: &mut [u32],
    slot_lo: &mut [f32],
    paths: &mut [u32],
) {
    let n = st.n_nodes as usize;
    let c_max = rms(p, st.cost_max);
    let c_min = rms(p, st.cost_min);
    let range = if p.normalize != 0 {
        (c_max - c_min).max(1e-12)
    } else {
        1.0
    };
    let inv_range = 1.0 / range;
    // (The workgroup sums chunks and scans the partials; integers make that equal.)
    let mut acc = 0u32;
    for i in 0..n {
        acc = acc.wrapping_add(node_weight(p, &nodes[i], c_max, inv_range));
        wsum[i] = acc;
    }
    let total = acc;
    let np = p.parents as usize;
    let mut draws = [0u32; 64];
    for (d, out) in draws.iter_mut().enumerate().take(np) {
        let mut r = Rng::new(p, st.rounds, 0x4000_0000 | d as u32);
        let u = r.next_u32() % total.max(1);
        // First node whose inclusive prefix exceeds u.
        let (mut lo, mut hi) = (0usize, n - 1);
        while lo < hi {
            let mid = (lo + hi) / 2;
            if wsum[mid] > u {
                hi = mid;
            } else {
                lo = mid + 1;
            }
        }
        *out = lo as u32;
    }
    // Distinct parents, ascending (insertion sort of at most 64 draws).
    let mut sorted = draws;
    for i in 1..np {
        let v = sorted[i];
        let mut j = i;
        while j > 0 && sorted[j - 1] > v {
            sorted[j] = sorted[j - 1];
            j -= 1;
        }
        sorted[j] = v;
    }
    let mut n_slots = 0usize;
    for i in 0..np {
        if i == 0 || sorted[i] != sorted[i - 1] {
            slots[n_slots] = sorted[i];
            n_slots += 1;
        }
    }
    for d in 0..np {
        let mut s = 0usize;
        while slots[s] != draws[d] {
            s += 1;
        }
        slots[np + d] = s as u32;
    }
    for s in 0..n_slots {
        let id = slots[s];
        slot_lo[s] = nodes[id as usize].z_lo;
        let mut cur = id;
        let depth = nodes[id as usize].depth as usize;
        for k in (0..depth).rev() {
            paths[s * MAX_DEPTH + k] = cur;
            cur = nodes[cur as usize].parent;
        }
    }
    st.n_slots = n_slots as u32;
}

// ---------------------------------------------------------------------------------------
// Kernel 2: materialize.

/// Kernel `materialize`: slot `s`'s surface, the root with the path's shots applied. The
/// shader runs one invocation per cell and applies every path shot with `cell_after_shot`;
/// this twin applies each shot over its footprint with `apply_shot`, which changes exactly
/// the same cells to exactly the same heights (`kernels::exactness` checks footprints
/// against the full grid).
pub fn materialize(inp: &TreeInputs, nodes: &[Node], slots: &[u32], paths: &[u32], s: usize, out: &mut [f32]) {
    let p = &inp.params;
    out.copy_from_slice(&inp.root);
    let depth = nodes[slots[s] as usize].depth as usize;
    for k in 0..depth {
        let node = &nodes[paths[s * MAX_DEPTH + k] as usize];
        let parent_lo = nodes[node.parent as usize].z_lo;
        kernels::apply_shot(&p.grid, &p.model, out, &node.shot, parent_lo, p.z_hi);
    }
}

// ---------------------------------------------------------------------------------------
// Kernel 3: aim_prefix.

/// Material of one cell in integer units. WGSL twin: `material_units`.
#[inline(always)]
pub fn material_units(p: &TreeParams, z: f32, t: f32) -> u32 {
    ((z - t).max(0.0) * p.aim_scale).floor() as u32
}

/// Kernel `aim_prefix`: the inclusive prefix sum of material units over the material cells
/// of one slot's surface.
pub fn aim_prefix(inp: &TreeInputs, surface: &[f32], out: &mut [u32]) {
    let mut acc = 0u32;
    for (j, &c) in inp.material.iter().enumerate() {
        acc = acc.wrapping_add(material_units(&inp.params, surface[c as usize], inp.target[c as usize]));
        out[j] = acc;
    }
}

// ---------------------------------------------------------------------------------------
// Kernel 4: sample_shot.

/// Bilinear interpolation setup: the lower-left cell index and the fractions. WGSL twin:
/// `bilin_at` (the engine's `heightfield::bilinear`, with a reciprocal instead of a division
/// so that both backends round alike).
#[inline(always)]
pub fn bilin_at(p: &TreeParams, x: f32, y: f32) -> (usize, f32, f32) {
    let g = &p.grid;
    let fx = ((x - g.origin_x_mm) * p.inv_spacing).clamp(0.0, (g.nx - 1) as f32);
    let fy = ((y - g.origin_y_mm) * p.inv_spacing).clamp(0.0, (g.ny - 1) as f32);
    let ix = (fx.floor() as u32).min(g.nx - 2);
    let iy = (fy.floor() as u32).min(g.ny - 2);
    ((iy * g.nx + ix) as usize, fx - ix as f32, fy - iy as f32)
}

/// Bilinear mix of a field at a setup from [`bilin_at`]. WGSL twin: `bilin_mix`.
#[inline(always)]
pub fn bilin(p: &TreeParams, f: &[f32], at: (usize, f32, f32)) -> f32 {
    let (i, tx, ty) = at;
    let nx = p.grid.nx as usize;
    let (z00, z10, z01, z11) = (f[i], f[i + 1], f[i + nx], f[i + nx + 1]);
    let a = z00 + (z10 - z00) * tx;
    let b = z01 + (z11 - z01) * tx;
    a + (b - a) * ty
}

/// Kernel `sample_shot`: candidate `k` of the round (draw `k / per_draw`).
pub fn sample_shot(
    inp: &TreeInputs,
    st: &TreeState,
    slots: &[u32],
    surfaces: &[f32],
    aim_cum: &[u32],
    k: usize,
) -> TreeCandidate {
    let p = &inp.params;
    let g = &p.grid;
    let d = k / p.per_draw as usize;
    let slot = slots[p.parents as usize + d] as usize;
    let mut invalid = TreeCandidate::zeroed_with_slot(slot as u32);
    let nm = p.n_material as usize;
    if nm == 0 {
        return invalid;
    }
    let cum = &aim_cum[slot * nm..(slot + 1) * nm];
    let total = cum[nm - 1];
    if total == 0 {
        return invalid;
    }
    let surf = &surfaces[slot * p.n_cells as usize..(slot + 1) * p.n_cells as usize];
    let mut r = Rng::new(p, st.rounds, k as u32);
    // Aim cell weighted by the material above the objective, jittered within the cell.
    let u = r.next_u32() % total;
    let (mut lo, mut hi) = (0usize, nm - 1);
    while lo < hi {
        let mid = (lo + hi) / 2;
        if cum[mid] > u {
            hi = mid;
        } else {
            lo = mid + 1;
        }
    }
    let cell = inp.material[lo];
    let (ix, iy) = (cell % g.nx, cell / g.nx);
    let x = g.origin_x_mm + ix as f32 * g.spacing_mm + g.spacing_mm * (r.uniform() - 0.5);
    let y = g.origin_y_mm + iy as f32 * g.spacing_mm + g.spacing_mm * (r.uniform() - 0.5);
    let tx = r.next_u32() % p.n_tilts;
    let ty = r.next_u32() % p.n_tilts;
    let dir = inp.dirs[(tx * p.n_tilts + ty) as usize];
    // Project the objective point (x, y, t) back along the beam to the surface.
    let t0 = bilin(p, &inp.target, bilin_at(p, x, y));
    let (mut ax, mut ay) = (x, y);
    let mut path = 0.0f32;
    for _ in 0..4 {
        let zs = bilin(p, surf, bilin_at(p, ax, ay));
        path = ((zs - t0) * dir[3]).max(0.0);
        ax = x - path * dir[0];
        ay = y - path * dir[1];
    }
    ax = ax.clamp(p.x_min, p.x_max);
    ay = ay.clamp(p.y_min, p.y_max);
    let az = bilin(p, surf, bilin_at(p, ax, ay));
    // Energies that keep the crater above the constraint at every probe point.
    let n_e = p.n_energies as usize;
    let mut ne = n_e;
    if p.has_constraint != 0 {
        // 1 m: no cap (the kernels keep every float finite).
        let mut cap = 1000.0f32;
        for o in &inp.probes {
            let at = bilin_at(p, ax + o[0], ay + o[1]);
            cap = cap.min((bilin(p, surf, at) - bilin(p, &inp.constraint, at)) * dir[3]);
        }
        let e_cap = p.phi_j + cap.max(0.0) * p.inv_a_j_per_mm;
        let mut c = 0usize;
        while c < n_e && inp.energies[c][0] <= e_cap {
            c += 1;
        }
        ne = c.max(1);
    }
    // Energy: around the one that cuts exactly the remaining depth.
    let e_star = p.phi_j + path * p.inv_a_j_per_mm;
    let idx = if r.uniform() < p.uniform_frac {
        (r.next_u32() % ne as u32) as usize
    } else {
        let (e_lo, e_hi) = (inp.energies[0][0], inp.energies[ne - 1][0]);
        let mut e = e_star;
        for _ in 0..8 {
            e = e_star + p.spread_j * r.normal();
            if e >= e_lo && e <= e_hi {
                break;
            }
        }
        let q = ((e.clamp(e_lo, e_hi) - inp.energies[0][0]) * p.inv_energy_step + 0.5).floor();
        (q as usize).min(ne - 1)
    };
    let [energy, r_max2] = inp.energies[idx];
    invalid.shot = KShot {
        aim: [ax, ay, az],
        energy_j: energy,
        dir: [dir[0], dir[1], dir[2]],
        r_max2,
    };
    invalid.tilt_x_bits = inp.tilts[tx as usize].to_bits();
    invalid.tilt_y_bits = inp.tilts[ty as usize].to_bits();
    invalid.valid = 1;
    invalid
}

impl TreeCandidate {
    fn zeroed_with_slot(slot: u32) -> Self {
        TreeCandidate {
            shot: KShot {
                aim: [0.0; 3],
                energy_j: 0.0,
                dir: [0.0, 0.0, -1.0],
                r_max2: 0.0,
            },
            slot,
            tilt_x_bits: 0,
            tilt_y_bits: 0,
            valid: 0,
        }
    }
}

// ---------------------------------------------------------------------------------------
// Kernel 6: accept.

/// Whether candidate `k` becomes a node (before the capacity check). WGSL twin: `takes`.
#[inline(always)]
fn takes(c: &TreeCandidate, e: &TreeEval, parent: &Node) -> bool {
    c.valid != 0 && e.feasible != 0 && e.z_min_mm < Z_NONE && (parent.depth as usize) < MAX_DEPTH
}

/// Kernel `accept` (one workgroup): feasible children that cut something join the tree in
/// candidate order, up to its capacity; counters, cost range and the stop flag follow.
pub fn accept(
    p: &TreeParams,
    st: &mut TreeState,
    nodes: &mut Vec<Node>,
    slots: &[u32],
    cands: &[TreeCandidate],
    evals: &[TreeEval],
) {
    let n0 = st.n_nodes;
    let room = p.nodes_max - n0;
    let (mut taken, mut valid, mut rejected) = (0u32, 0u32, 0u32);
    let (mut c_lo, mut c_hi) = (st.cost_min, st.cost_max);
    let mut depth = st.max_depth;
    for (c, e) in cands.iter().zip(evals) {
        valid += c.valid;
        if c.valid != 0 && e.feasible == 0 {
            rejected += 1;
        }
        let pid = slots[c.slot as usize];
        let parent = nodes[pid as usize];
        if !takes(c, e, &parent) || taken >= room {
            continue;
        }
        let sum_sq = parent.sum_sq + e.delta_sum_sq;
        c_lo = c_lo.min(sum_sq);
        c_hi = c_hi.max(sum_sq);
        depth = depth.max(parent.depth + 1);
        nodes.push(Node {
            shot: c.shot,
            parent: pid,
            depth: parent.depth + 1,
            sum_sq,
            z_lo: parent.z_lo.min(e.z_min_mm),
            tilt_x: f32::from_bits(c.tilt_x_bits),
            tilt_y: f32::from_bits(c.tilt_y_bits),
            _pad: [0; 2],
        });
        taken += 1;
    }
    st.n_nodes = n0 + taken;
    st.evaluations += valid;
    st.rejected += rejected;
    st.rounds += 1;
    st.cost_min = c_lo;
    st.cost_max = c_hi;
    st.max_depth = depth;
    if valid == 0 || st.n_nodes >= p.nodes_max || st.evaluations >= p.max_evals {
        st.done = 1;
    }
}

/// Kernel `best_node`: the lowest-cost node (ties to the earliest).
pub fn best_node(nodes: &[Node], st: &mut TreeState) {
    let mut best = 0usize;
    for (i, n) in nodes.iter().enumerate().take(st.n_nodes as usize) {
        if n.sum_sq < nodes[best].sum_sq {
            best = i;
        }
    }
    st.best = best as u32;
}

/// The path root → `id` (root excluded).
pub fn path_to(nodes: &[Node], id: u32) -> Vec<Node> {
    let mut path = Vec::new();
    let mut cur = id;
    while cur != 0 {
        path.push(nodes[cur as usize]);
        cur = nodes[cur as usize].parent;
    }
    path.reverse();
    path
}

/// A fresh state for a tree whose root is `root`.
pub fn initial_state(root: &Node) -> TreeState {
    TreeState {
        n_nodes: 1,
        evaluations: 0,
        rejected: 0,
        rounds: 0,
        done: 0,
        n_slots: 0,
        max_depth: 0,
        best: 0,
        cost_min: root.sum_sq,
        cost_max: root.sum_sq,
        _pad: [0; 2],
    }
}

/// Grows a whole tree with the CPU twins (rayon over slots and candidates).
pub fn grow_tree_cpu(inp: &TreeInputs) -> TreeOutput {
    grow_tree_cpu_nodes(inp).0
}

/// [`grow_tree_cpu`], also returning every node (for the parity tests).
#[doc(hidden)]
pub fn grow_tree_cpu_nodes(inp: &TreeInputs) -> (TreeOutput, Vec<Node>) {
    grow_tree_cpu_from(inp, vec![inp.root_node], initial_state(&inp.root_node), usize::MAX)
}

/// Continues a tree from `nodes` and `st` for at most `max_rounds` rounds (for the
/// per-round parity tests: both backends start a round from the same bits).
#[doc(hidden)]
pub fn grow_tree_cpu_from(
    inp: &TreeInputs,
    mut nodes: Vec<Node>,
    mut st: TreeState,
    max_rounds: usize,
) -> (TreeOutput, Vec<Node>) {
    let p = &inp.params;
    let np = p.parents as usize;
    let n_cells = p.n_cells as usize;
    let nm = p.n_material as usize;
    let n_cands = np * p.per_draw as usize;
    nodes.reserve(p.nodes_max as usize - nodes.len());
    let mut ran = 0usize;
    let mut wsum = vec![0u32; p.nodes_max as usize];
    let mut slots = vec![0u32; 2 * np];
    let mut slot_lo = vec![0f32; np];
    let mut paths = vec![0u32; np * MAX_DEPTH];
    let mut surfaces = vec![0f32; np * n_cells];
    let mut aim_cum = vec![0u32; np * nm.max(1)];
    while st.done == 0 && ran < max_rounds {
        ran += 1;
        draw_parents(p, &nodes, &mut st, &mut wsum, &mut slots, &mut slot_lo, &mut paths);
        let ns = st.n_slots as usize;
        surfaces[..ns * n_cells]
            .par_chunks_mut(n_cells)
            .zip(aim_cum[..ns * nm.max(1)].par_chunks_mut(nm.max(1)))
            .enumerate()
            .for_each(|(s, (surf, cum))| {
                materialize(inp, &nodes, &slots, &paths, s, surf);
                if nm > 0 {
                    aim_prefix(inp, surf, cum);
                }
            });
        let cands: Vec<TreeCandidate> = (0..n_cands)
            .into_par_iter()
            .with_min_len(8)
            .map(|k| sample_shot(inp, &st, &slots, &surfaces, &aim_cum, k))
            .collect();
        let evals: Vec<TreeEval> = cands
            .par_iter()
            .with_min_len(8)
            .map(|c| {
                let surf = &surfaces[c.slot as usize * n_cells..(c.slot as usize + 1) * n_cells];
                let e = kernels::evaluate_shot(
                    &p.grid,
                    &p.model,
                    surf,
                    &inp.target,
                    &inp.constraint,
                    &inp.roi,
                    &c.shot,
                    slot_lo[c.slot as usize],
                    p.z_hi,
                    p.lambda,
                );
                TreeEval {
                    delta_sum_sq: e.delta_sum_sq,
                    z_min_mm: if e.z_min_mm.is_finite() { e.z_min_mm } else { Z_NONE },
                    feasible: e.feasible,
                    _pad: 0,
                }
            })
            .collect();
        accept(p, &mut st, &mut nodes, &slots, &cands, &evals);
    }
    best_node(&nodes, &mut st);
    let out = TreeOutput {
        state: st,
        path: path_to(&nodes, st.best),
        best: nodes[st.best as usize],
    };
    (out, nodes)
}

/// Builds a tree's inputs from the planner's problem.
#[allow(clippy::too_many_arguments)]
pub fn inputs(
    grid: &Grid,
    model: Model,
    lti: &crate::lti::LtiParams,
    target: &[f32],
    constraint: &[f32],
    roi: &[f32],
    root: &[f32],
    material: Vec<u32>,
    tilts: Vec<f32>,
    energies: &[f32],
    probes: Vec<[f32; 2]>,
    settings: &TreeSettings,
) -> TreeInputs {
    let (root_lo, root_hi) = root
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &z| (a.min(z), b.max(z)));
    let root_sum = kernels::sum_cost(root, target, roi, settings.lambda) as f32;
    let n_roi = roi.iter().filter(|&&w| w > 0.0).count().max(1) as f32;
    let nodes_max = settings.nodes.max(2) as u32;
    let max_mat = material
        .iter()
        .map(|&c| (root[c as usize] - target[c as usize]).max(0.0))
        .fold(1e-6f32, f32::max) as f64;
    let aim_scale = ((u32::MAX as f64 / 2.0) / (material.len().max(1) as f64 * max_mat)).min(1048576.0);
    let weight_scale = ((u32::MAX as f64 / 2.0) / nodes_max as f64 - 1.0).min(65536.0);
    let power = settings.node_weight_power;
    let int_power = if power.fract() == 0.0 && power <= 64.0 {
        power as u32
    } else {
        0
    };
    let nt = tilts.len();
    let mut dirs = Vec::with_capacity(nt * nt);
    for &tx in &tilts {
        for &ty in &tilts {
            let v = crate::lti::beam_direction(tx, ty);
            dirs.push([v[0], v[1], v[2], 1.0 / v[2].abs()]);
        }
    }
    let energies: Vec<[f32; 2]> = energies
        .iter()
        .map(|&e| [e, KShot::new(lti, [0.0; 3], [0.0, 0.0], e).r_max2])
        .collect();
    let [x_min, y_min, x_max, y_max] = grid.bounds_mm().map(|v| v as f32);
    let has_constraint = constraint.iter().any(|c| c.is_finite());
    let params = TreeParams {
        grid: GridInfo::from(grid),
        model,
        lambda: settings.lambda,
        z_hi: root_hi,
        n_cells: root.len() as u32,
        n_material: material.len() as u32,
        nodes_max,
        parents: settings.parents as u32,
        per_draw: settings.per_draw as u32,
        max_evals: settings.max_evals.min(u32::MAX as u64) as u32,
        seed_lo: settings.seed as u32,
        seed_hi: (settings.seed >> 32) as u32,
        weight_power: power as f32,
        weight_int_power: int_power,
        weight_scale: weight_scale as f32,
        aim_scale: aim_scale as f32,
        n_roi,
        normalize: settings.normalize as u32,
        n_tilts: nt as u32,
        n_energies: energies.len() as u32,
        n_probes: probes.len() as u32,
        has_constraint: has_constraint as u32,
        inv_a_j_per_mm: (1.0 / lti.a_mm_per_j) as f32,
        phi_j: lti.phi_j as f32,
        spread_j: settings.spread_j,
        uniform_frac: settings.uniform_frac,
        inv_spacing: (1.0 / grid.spacing_mm) as f32,
        x_min,
        y_min,
        x_max,
        y_max,
        inv_energy_step: if energies.len() > 1 {
            let step = (energies[energies.len() - 1][0] - energies[0][0]) / (energies.len() - 1) as f32;
            if step > 0.0 {
                1.0 / step
            } else {
                0.0
            }
        } else {
            0.0
        },
        _pad: [0; 2],
    };
    TreeInputs {
        params,
        target: target.to_vec(),
        constraint: constraint
            .iter()
            .map(|&c| if c.is_finite() { c } else { -3.0e38 })
            .collect(),
        roi: roi.to_vec(),
        root: root.to_vec(),
        root_node: Node {
            shot: KShot {
                aim: [0.0; 3],
                energy_j: 0.0,
                dir: [0.0, 0.0, -1.0],
                r_max2: 0.0,
            },
            parent: u32::MAX,
            depth: 0,
            sum_sq: root_sum,
            z_lo: root_lo,
            tilt_x: 0.0,
            tilt_y: 0.0,
            _pad: [0; 2],
        },
        material,
        tilts,
        dirs,
        energies,
        probes,
    }
}

/// The planner settings a tree needs.
#[derive(Clone, Copy, Debug)]
pub struct TreeSettings {
    /// Node capacity.
    pub nodes: usize,
    /// Parent draws per round (at most 64).
    pub parents: usize,
    /// Candidates per draw.
    pub per_draw: usize,
    /// Evaluations allowed.
    pub max_evals: u64,
    /// Seed.
    pub seed: u64,
    /// Overcut weight.
    pub lambda: f32,
    /// Node-weight exponent.
    pub node_weight_power: f64,
    /// Normalise weights to the cost range.
    pub normalize: bool,
    /// Energy spread (J).
    pub spread_j: f32,
    /// Uniform energy fraction.
    pub uniform_frac: f32,
}
