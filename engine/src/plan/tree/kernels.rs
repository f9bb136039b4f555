//! CPU twins of the round kernels of `shaders/tree.wgsl`, same names, written to read like
//! the shader: `draw_parents`, `materialize`, `aim_prefix`, `sample_shot`, `accept`,
//! `best_node` (the per-candidate `evaluate_shot` is [`crate::model::kernels::evaluate_shot`]).

use super::{Node, TreeInputs, TreeParams, TreeState, MAX_DEPTH};
use crate::model::hash_rng::stream_key;
use crate::model::hash_rng::Rng;
use crate::model::kernels::{self, combine_samples, floor_f32, Candidate, Eval, KernelShot, NO_DEPTH_CAP_MM};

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
    (floor_f32(w * p.weight_scale) as u32).max(1)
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
        let mut r = Rng::new(p.seed_lo, p.seed_hi, st.rounds, 0x4000_0000 | d as u32);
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
///
/// `from` = `(surface, k)`: the surface of the path's node at depth `k`, already built (the
/// CPU tree's surface cache); only the shots below it are applied. Applying the same shots
/// in the same order to the same heights gives the same bits, so the result is the one
/// built from the root.
pub fn materialize(
    inp: &TreeInputs,
    nodes: &[Node],
    slots: &[u32],
    paths: &[u32],
    s: usize,
    from: Option<(&[f32], usize)>,
    out: &mut [f32],
) {
    let p = &inp.params;
    let (base, k0) = from.unwrap_or((&inp.root, 0));
    out.copy_from_slice(base);
    let depth = nodes[slots[s] as usize].depth as usize;
    for k in k0..depth {
        let node = &nodes[paths[s * MAX_DEPTH + k] as usize];
        let parent_lo = nodes[node.parent as usize].z_lo;
        kernels::apply_shot(&p.grid, &p.model, out, &inp.slopes, &node.shot, parent_lo, p.z_hi);
    }
}

// ---------------------------------------------------------------------------------------
// Kernel 3: aim_prefix.

/// Material of one cell in integer units. WGSL twin: `material_units`.
#[inline(always)]
pub fn material_units(p: &TreeParams, z: f32, t: f32) -> u32 {
    floor_f32((z - t).max(0.0) * p.aim_scale) as u32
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
    let ix = (floor_f32(fx) as u32).min(g.nx - 2);
    let iy = (floor_f32(fy) as u32).min(g.ny - 2);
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
) -> Candidate {
    let p = &inp.params;
    let g = &p.grid;
    let d = k / p.per_draw as usize;
    let slot = slots[p.parents as usize + d] as usize;
    let invalid = invalid_candidate(slot as u32);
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
    let mut r = Rng::new(p.seed_lo, p.seed_hi, st.rounds, k as u32);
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
    let pair = (r.next_u32() % p.n_tilt_pairs) as usize;
    let dir = inp.dirs[pair];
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
        // At each probe the crater's depth is `A (E f - φ)` at most (`o[2] = 1 / f`).
        let mut e_cap = NO_DEPTH_CAP_MM; // as an energy (J), far above any laser's
        for o in &inp.probes {
            let at = bilin_at(p, ax + o[0], ay + o[1]);
            let cap = (bilin(p, surf, at) - bilin(p, &inp.constraint, at)) * dir[3];
            e_cap = e_cap.min((p.phi_j + cap.max(0.0) / p.cap_depth_factor * p.inv_a_j_per_mm) * o[2]);
        }
        let mut c = 0usize;
        while c < n_e && inp.energies[c][0] <= e_cap {
            c += 1;
        }
        ne = c.max(1);
    }
    // Energy: around the one that cuts exactly the remaining depth.
    // Roughing, then finishing: leave a thin last layer unless little remains.
    let cut = if path > 2.0 * p.finish_layer_mm {
        path - p.finish_layer_mm
    } else {
        path
    };
    let e_star = p.phi_j + cut * p.inv_a_j_per_mm;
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
        let q = floor_f32((e.clamp(e_lo, e_hi) - inp.energies[0][0]) * p.inv_energy_step + 0.5);
        (q as usize).min(ne - 1)
    };
    let [energy, r_max2] = inp.energies[idx];
    let shot = KernelShot {
        aim: [ax, ay, az],
        energy_j: energy,
        dir: [dir[0], dir[1], dir[2]],
        r_max2,
    };
    let key = stream_key(p.seed_lo, p.seed_hi, st.rounds, k as u32 | SAMPLE_STREAM);
    Candidate::new(slot as u32, shot, inp.tilts[pair], key)
}

/// The stream bit of a candidate's perturbation key (apart from the draw streams,
/// `0x4000_0000 | d`, and the candidate streams, `k`). WGSL twin: `SAMPLE_STREAM`.
pub const SAMPLE_STREAM: u32 = 0x8000_0000;

/// The candidate `sample_shot` writes when its parent has no material left: it cuts
/// nothing (`r_max2 = 0`) and is not counted.
fn invalid_candidate(slot: u32) -> Candidate {
    Candidate {
        shot: KernelShot {
            aim: [0.0; 3],
            energy_j: 0.0,
            dir: [0.0, 0.0, -1.0],
            r_max2: 0.0,
        },
        slot,
        tilt_x_rad: 0.0,
        tilt_y_rad: 0.0,
        valid: 0,
        rng_key: 0,
        _pad0: 0,
        _pad1: 0,
        _pad2: 0,
    }
}

// ---------------------------------------------------------------------------------------
// Kernel 6: accept.

/// Whether candidate `k` becomes a node (before the capacity check). WGSL twin: `takes`.
#[inline(always)]
fn takes(c: &Candidate, e: &Eval, parent: &Node) -> bool {
    c.valid != 0 && e.feasible != 0 && e.cuts() && (parent.depth as usize) < MAX_DEPTH
}

/// Kernel `accept` (one workgroup): feasible children that cut something join the tree in
/// candidate order, up to its capacity; counters, cost range and the stop flag follow.
pub fn accept(
    p: &TreeParams,
    st: &mut TreeState,
    nodes: &mut Vec<Node>,
    slots: &[u32],
    cands: &[Candidate],
    evals: &[Eval],
) {
    let n0 = st.n_nodes;
    let room = p.nodes_max - n0;
    let ns = p.samples.max(1) as usize;
    let (mut taken, mut valid, mut rejected) = (0u32, 0u32, 0u32);
    let (mut c_lo, mut c_hi) = (st.cost_min, st.cost_max);
    let mut depth = st.max_depth;
    for (k, c) in cands.iter().enumerate() {
        let e = &combine_samples(&evals[k * ns..(k + 1) * ns], p.cost_mean != 0);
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
            tilt_x_rad: c.tilt_x_rad,
            tilt_y_rad: c.tilt_y_rad,
            _pad0: 0,
            _pad1: 0,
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
        _pad0: 0,
        _pad1: 0,
    }
}
