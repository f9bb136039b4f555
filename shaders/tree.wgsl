// Kernels of one planning tree, run round after round on the device; the tree itself
// (nodes, counters) lives in device buffers. CPU twins: engine/src/plan/tree/kernels.rs, same
// names; the structs' Rust twins are in engine/src/plan/tree/mod.rs; the binding table is
// gpu::layout::TreeBinding (a test checks it against the declarations below).
// Shared structs and helpers: common.wgsl (prepended). The per-candidate evaluation is
// evaluate_shot.wgsl, dispatched between sample_shot and accept on the same buffers.

// Rust twins: tree::MAX_DEPTH, tree::WG, kernels::NO_DEPTH_CAP_MM.
const MAX_DEPTH: u32 = 256u;
const WG: u32 = 256u;
// "No cap" on the depth sample_shot lets a shot cut before it meets the constraint (1 m).
const NO_DEPTH_CAP_MM: f32 = 1000.0;

// Rust twin: tree::TreeParams (208 bytes).
struct TreeParams {
    grid: GridInfo,
    model: Model,
    lambda: f32,
    z_hi: f32,
    n_cells: u32,
    n_material: u32,
    nodes_max: u32,
    parents: u32,
    per_draw: u32,
    max_evals: u32,
    seed_lo: u32,
    seed_hi: u32,
    weight_power: f32,
    weight_int_power: u32,
    weight_scale: f32,
    aim_scale: f32,
    n_roi: f32,
    normalize: u32,
    n_tilt_pairs: u32,
    n_energies: u32,
    n_probes: u32,
    has_constraint: u32,
    inv_a_j_per_mm: f32,
    phi_j: f32,
    spread_j: f32,
    uniform_frac: f32,
    inv_spacing: f32,
    x_min: f32,
    y_min: f32,
    x_max: f32,
    y_max: f32,
    inv_energy_step: f32,
    samples: u32,
    cap_depth_factor: f32,
    finish_layer_mm: f32,
    cost_mean: u32,
    _pad1: u32,
    _pad2: u32,
}

// Rust twin: tree::Node (64 bytes).
struct Node {
    shot: KernelShot,
    parent: u32,
    depth: u32,
    sum_sq: f32,
    z_lo: f32,
    tilt_x_rad: f32,
    tilt_y_rad: f32,
    _pad0: u32,
    _pad1: u32,
}

// Rust twin: tree::TreeState (48 bytes).
struct TreeState {
    n_nodes: u32,
    evaluations: u32,
    rejected: u32,
    rounds: u32,
    done: u32,
    n_slots: u32,
    max_depth: u32,
    best: u32,
    cost_min: f32,
    cost_max: f32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> tp: TreeParams;
@group(0) @binding(1) var<storage, read> target_mm: array<f32>;
@group(0) @binding(2) var<storage, read> constraint_mm: array<f32>;
@group(0) @binding(3) var<storage, read> root: array<f32>;
@group(0) @binding(4) var<storage, read> material: array<u32>;
// The tilt pairs within 10° of total tilt, and their beam directions (w = 1 / |dir.z|).
@group(0) @binding(5) var<storage, read> tilts: array<vec2<f32>>;
@group(0) @binding(6) var<storage, read> dirs: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read> energies: array<vec2<f32>>;
@group(0) @binding(8) var<storage, read> probes: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> nodes: array<Node>;
@group(0) @binding(10) var<storage, read_write> state: TreeState;
@group(0) @binding(11) var<storage, read_write> wsum: array<u32>;
// slots[0..P]: node id per slot; slots[P..2P]: slot per draw.
@group(0) @binding(12) var<storage, read_write> slots: array<u32>;
@group(0) @binding(13) var<storage, read_write> slot_lo: array<f32>;
@group(0) @binding(14) var<storage, read_write> paths: array<u32>;
@group(0) @binding(15) var<storage, read_write> surfaces: array<f32>;
@group(0) @binding(16) var<storage, read_write> aim_cum: array<u32>;
@group(0) @binding(17) var<storage, read_write> cands: array<Candidate>;
@group(0) @binding(18) var<storage, read> evals: array<Eval>;
// best_path[0..depth]: the best node's path, root excluded; best_path[MAX_DEPTH]: the node.
@group(0) @binding(19) var<storage, read_write> best_path: array<Node>;
// The root's slopes (kernels::surface_slopes), read where the model has the incidence
// loss (one unread element otherwise).
@group(0) @binding(20) var<storage, read> slopes: array<vec4<f32>>;

var<workgroup> wg_flag: u32;
var<workgroup> wg_count: u32;
var<workgroup> wg_total: u32;
var<workgroup> part: array<u32, 256>;
var<workgroup> part_b: array<u32, 256>;
var<workgroup> part_c: array<u32, 256>;
var<workgroup> part_lo: array<f32, 256>;
var<workgroup> part_hi: array<f32, 256>;
var<workgroup> draws_wg: array<u32, 64>;
var<workgroup> slots_wg: array<u32, 64>;

// Exclusive prefix sum of part[0..WG] in place, by one invocation; returns the total.
// The chunked workgroup scans (node weights, aim sums, accepted children) end with it.
// CPU twins: the sequential integer prefix sums in tree.rs (integers: same result).
fn scan_part() -> u32 {
    var run = 0u;
    for (var k = 0u; k < WG; k = k + 1u) {
        let v = part[k];
        part[k] = run;
        run = run + v;
    }
    return run;
}

// ---- random numbers (the rest in common.wgsl). CPU twin: hash_rng::Rng::new.
fn rng_new(round: u32, stream: u32) -> Rng {
    return rng_from_key(stream_key(tp.seed_lo, tp.seed_hi, round, stream));
}

// The stream bit of a candidate's perturbation key. Rust twin: tree::SAMPLE_STREAM.
const SAMPLE_STREAM: u32 = 0x80000000u;

// ---- kernel 1: draw_parents. CPU twin: tree::draw_parents.
fn rms(sum_sq: f32) -> f32 {
    return sqrt(max(sum_sq, 0.0) / tp.n_roi);
}

fn node_weight(n: Node, c_max: f32, inv_range: f32) -> u32 {
    let x = max(c_max - rms(n.sum_sq), 0.0) * inv_range;
    var w = 1.0;
    if (tp.weight_int_power > 0u) {
        for (var k = 0u; k < tp.weight_int_power; k = k + 1u) {
            w = w * x;
        }
    } else {
        w = pow(x, tp.weight_power);
    }
    return max(u32(floor(w * tp.weight_scale)), 1u);
}

@compute @workgroup_size(256)
fn draw_parents(@builtin(local_invocation_index) t: u32) {
    if (t == 0u) {
        wg_flag = state.done;
        wg_count = state.n_nodes;
    }
    if (workgroupUniformLoad(&wg_flag) != 0u) {
        return;
    }
    let n = workgroupUniformLoad(&wg_count);
    let c_max = rms(state.cost_max);
    let c_min = rms(state.cost_min);
    var range = 1.0;
    if (tp.normalize != 0u) {
        range = max(c_max - c_min, 1e-12);
    }
    let inv_range = 1.0 / range;
    // Chunk sums, their exclusive scan, then each chunk's inclusive prefix.
    let ch = (n + WG - 1u) / WG;
    let i0 = min(t * ch, n);
    let i1 = min(i0 + ch, n);
    var acc = 0u;
    for (var i = i0; i < i1; i = i + 1u) {
        acc = acc + node_weight(nodes[i], c_max, inv_range);
    }
    part[t] = acc;
    workgroupBarrier();
    if (t == 0u) {
        wg_count = scan_part();
    }
    workgroupBarrier();
    var run = part[t];
    for (var i = i0; i < i1; i = i + 1u) {
        run = run + node_weight(nodes[i], c_max, inv_range);
        wsum[i] = run;
    }
    storageBarrier();
    let total = workgroupUniformLoad(&wg_count);
    if (t < tp.parents) {
        var r = rng_new(state.rounds, 0x40000000u | t);
        let u = rng_next(&r) % max(total, 1u);
        var lo = 0u;
        var hi = n - 1u;
        while (lo < hi) {
            let mid = (lo + hi) / 2u;
            if (wsum[mid] > u) {
                hi = mid;
            } else {
                lo = mid + 1u;
            }
        }
        draws_wg[t] = lo;
    }
    workgroupBarrier();
    if (t == 0u) {
        let np = tp.parents;
        var sorted: array<u32, 64>;
        for (var i = 0u; i < np; i = i + 1u) {
            sorted[i] = draws_wg[i];
        }
        for (var i = 1u; i < np; i = i + 1u) {
            let v = sorted[i];
            var j = i;
            while (j > 0u && sorted[j - 1u] > v) {
                sorted[j] = sorted[j - 1u];
                j = j - 1u;
            }
            sorted[j] = v;
        }
        var ns = 0u;
        for (var i = 0u; i < np; i = i + 1u) {
            if (i == 0u || sorted[i] != sorted[i - 1u]) {
                slots_wg[ns] = sorted[i];
                slots[ns] = sorted[i];
                ns = ns + 1u;
            }
        }
        for (var d = 0u; d < np; d = d + 1u) {
            var s = 0u;
            while (slots_wg[s] != draws_wg[d]) {
                s = s + 1u;
            }
            slots[np + d] = s;
        }
        state.n_slots = ns;
        wg_count = ns;
    }
    let ns = workgroupUniformLoad(&wg_count);
    if (t < ns) {
        let id = slots_wg[t];
        slot_lo[t] = nodes[id].z_lo;
        var cur = id;
        let depth = nodes[id].depth;
        for (var k = depth; k > 0u; k = k - 1u) {
            paths[t * MAX_DEPTH + k - 1u] = cur;
            cur = nodes[cur].parent;
        }
    }
}

// ---- kernel 2: materialize, one invocation per (cell, slot). CPU twin: tree::materialize.
@compute @workgroup_size(64)
fn materialize(@builtin(global_invocation_id) gid: vec3<u32>) {
    let s = gid.y;
    let i = gid.x;
    if (state.done != 0u || s >= state.n_slots || i >= tp.n_cells) {
        return;
    }
    let g = tp.grid;
    let x = g.origin_x_mm + f32(i % g.nx) * g.spacing_mm;
    let y = g.origin_y_mm + f32(i / g.nx) * g.spacing_mm;
    var z = root[i];
    let depth = nodes[slots[s]].depth;
    var sl = vec4<f32>(0.0);
    if (tp.model.incidence != 0u) {
        sl = slopes[i];
    }
    for (var k = 0u; k < depth; k = k + 1u) {
        z = cell_after_shot(tp.model, nodes[paths[s * MAX_DEPTH + k]].shot, x, y, z, sl);
    }
    surfaces[s * tp.n_cells + i] = z;
}

// ---- kernel 3: aim_prefix, one workgroup per slot. CPU twin: tree::aim_prefix.
fn material_units(z: f32, t: f32) -> u32 {
    return u32(floor(max(z - t, 0.0) * tp.aim_scale));
}

@compute @workgroup_size(256)
fn aim_prefix(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    if (t == 0u) {
        wg_flag = state.done;
        wg_count = state.n_slots;
    }
    let done = workgroupUniformLoad(&wg_flag);
    let ns = workgroupUniformLoad(&wg_count);
    if (done != 0u || wid.x >= ns) {
        return;
    }
    let s = wid.x;
    let nm = tp.n_material;
    let base = s * tp.n_cells;
    let ch = (nm + WG - 1u) / WG;
    let j0 = min(t * ch, nm);
    let j1 = min(j0 + ch, nm);
    var acc = 0u;
    for (var j = j0; j < j1; j = j + 1u) {
        let c = material[j];
        acc = acc + material_units(surfaces[base + c], target_mm[c]);
    }
    part[t] = acc;
    workgroupBarrier();
    if (t == 0u) {
        scan_part();
    }
    workgroupBarrier();
    var run = part[t];
    for (var j = j0; j < j1; j = j + 1u) {
        let c = material[j];
        run = run + material_units(surfaces[base + c], target_mm[c]);
        aim_cum[s * nm + j] = run;
    }
}

// ---- kernel 4: sample_shot, one invocation per candidate. CPU twin: tree::sample_shot.
struct Bilin {
    i: u32,
    tx: f32,
    ty: f32,
}

fn bilin_at(x: f32, y: f32) -> Bilin {
    let g = tp.grid;
    let fx = clamp((x - g.origin_x_mm) * tp.inv_spacing, 0.0, f32(g.nx - 1u));
    let fy = clamp((y - g.origin_y_mm) * tp.inv_spacing, 0.0, f32(g.ny - 1u));
    let ix = min(u32(floor(fx)), g.nx - 2u);
    let iy = min(u32(floor(fy)), g.ny - 2u);
    var b: Bilin;
    b.i = iy * g.nx + ix;
    b.tx = fx - f32(ix);
    b.ty = fy - f32(iy);
    return b;
}

fn bilin_mix(z00: f32, z10: f32, z01: f32, z11: f32, b: Bilin) -> f32 {
    let a = z00 + (z10 - z00) * b.tx;
    let c = z01 + (z11 - z01) * b.tx;
    return a + (c - a) * b.ty;
}

fn surface_at(base: u32, b: Bilin) -> f32 {
    let i = base + b.i;
    let nx = tp.grid.nx;
    return bilin_mix(surfaces[i], surfaces[i + 1u], surfaces[i + nx], surfaces[i + nx + 1u], b);
}

fn target_at(b: Bilin) -> f32 {
    let i = b.i;
    let nx = tp.grid.nx;
    return bilin_mix(target_mm[i], target_mm[i + 1u], target_mm[i + nx], target_mm[i + nx + 1u], b);
}

fn constraint_at(b: Bilin) -> f32 {
    let i = b.i;
    let nx = tp.grid.nx;
    return bilin_mix(constraint_mm[i], constraint_mm[i + 1u], constraint_mm[i + nx], constraint_mm[i + nx + 1u], b);
}

@compute @workgroup_size(64)
fn sample_shot(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let k = gid.x + gid.y * nwg.x * 64u;
    if (k >= tp.parents * tp.per_draw || state.done != 0u) {
        return;
    }
    let g = tp.grid;
    let d = k / tp.per_draw;
    let slot = slots[tp.parents + d];
    var c: Candidate;
    c.shot.aim = vec3<f32>(0.0, 0.0, 0.0);
    c.shot.energy_j = 0.0;
    c.shot.dir = vec3<f32>(0.0, 0.0, -1.0);
    c.shot.r_max2 = 0.0;
    c.slot = slot;
    c.tilt_x_rad = 0.0;
    c.tilt_y_rad = 0.0;
    c.valid = 0u;
    c.rng_key = 0u;
    c._pad0 = 0u;
    c._pad1 = 0u;
    c._pad2 = 0u;
    let nm = tp.n_material;
    if (nm == 0u) {
        cands[k] = c;
        return;
    }
    let total = aim_cum[slot * nm + nm - 1u];
    if (total == 0u) {
        cands[k] = c;
        return;
    }
    let base = slot * tp.n_cells;
    var r = rng_new(state.rounds, k);
    let u = rng_next(&r) % total;
    var lo = 0u;
    var hi = nm - 1u;
    while (lo < hi) {
        let mid = (lo + hi) / 2u;
        if (aim_cum[slot * nm + mid] > u) {
            hi = mid;
        } else {
            lo = mid + 1u;
        }
    }
    let cell = material[lo];
    let ux = rng_uniform(&r);
    let x = g.origin_x_mm + f32(cell % g.nx) * g.spacing_mm + g.spacing_mm * (ux - 0.5);
    let uy = rng_uniform(&r);
    let y = g.origin_y_mm + f32(cell / g.nx) * g.spacing_mm + g.spacing_mm * (uy - 0.5);
    let pair = rng_next(&r) % tp.n_tilt_pairs;
    let dir = dirs[pair];
    let t0 = target_at(bilin_at(x, y));
    var ax = x;
    var ay = y;
    var path = 0.0;
    for (var it = 0; it < 4; it = it + 1) {
        let zs = surface_at(base, bilin_at(ax, ay));
        path = max((zs - t0) * dir.w, 0.0);
        ax = x - path * dir.x;
        ay = y - path * dir.y;
    }
    ax = clamp(ax, tp.x_min, tp.x_max);
    ay = clamp(ay, tp.y_min, tp.y_max);
    let az = surface_at(base, bilin_at(ax, ay));
    let n_e = tp.n_energies;
    var ne = n_e;
    if (tp.has_constraint != 0u) {
        // At each probe the crater's depth is `A (E f - phi)` at most (`o.z = 1 / f`).
        var e_cap = NO_DEPTH_CAP_MM;
        for (var q = 0u; q < tp.n_probes; q = q + 1u) {
            let o = probes[q];
            let b = bilin_at(ax + o.x, ay + o.y);
            let cap = (surface_at(base, b) - constraint_at(b)) * dir.w;
            e_cap = min(e_cap, (tp.phi_j + max(cap, 0.0) / tp.cap_depth_factor * tp.inv_a_j_per_mm) * o.z);
        }
        var cnt = 0u;
        while (cnt < n_e && energies[cnt].x <= e_cap) {
            cnt = cnt + 1u;
        }
        ne = max(cnt, 1u);
    }
    // Roughing, then finishing: leave a thin last layer unless little remains.
    var cut = path;
    if (path > 2.0 * tp.finish_layer_mm) {
        cut = path - tp.finish_layer_mm;
    }
    let e_star = tp.phi_j + cut * tp.inv_a_j_per_mm;
    var idx = 0u;
    if (rng_uniform(&r) < tp.uniform_frac) {
        idx = rng_next(&r) % ne;
    } else {
        let e_lo = energies[0].x;
        let e_hi = energies[ne - 1u].x;
        var e = e_star;
        for (var it = 0; it < 8; it = it + 1) {
            e = e_star + tp.spread_j * rng_normal(&r);
            if (e >= e_lo && e <= e_hi) {
                break;
            }
        }
        let qf = floor((clamp(e, e_lo, e_hi) - e_lo) * tp.inv_energy_step + 0.5);
        idx = min(u32(qf), ne - 1u);
    }
    let en = energies[idx];
    c.shot.aim = vec3<f32>(ax, ay, az);
    c.shot.energy_j = en.x;
    c.shot.dir = dir.xyz;
    c.shot.r_max2 = en.y;
    c.tilt_x_rad = tilts[pair].x;
    c.tilt_y_rad = tilts[pair].y;
    c.valid = 1u;
    c.rng_key = stream_key(tp.seed_lo, tp.seed_hi, state.rounds, k | SAMPLE_STREAM);
    cands[k] = c;
}

// ---- kernel 6: accept (one workgroup). CPU twin: tree::accept.
// A candidate's samples combined: feasible only if every sample is, cost change their
// mean (tp.cost_mean = 1) or the nominal sample's, lowest height the nominal sample's.
// CPU twin: kernels::combine_samples.
fn combine_samples(c: u32) -> Eval {
    let ns = max(tp.samples, 1u);
    var out = evals[c * ns];
    var sum = 0.0;
    for (var k = 0u; k < ns; k = k + 1u) {
        let e = evals[c * ns + k];
        sum = sum + e.delta_sum_sq;
        out.feasible = out.feasible & e.feasible;
    }
    if (tp.cost_mean != 0u) {
        out.delta_sum_sq = sum / f32(ns);
    }
    return out;
}

fn takes(c: Candidate, e: Eval, parent: Node) -> bool {
    return c.valid != 0u && e.feasible != 0u && e.z_min_mm < Z_NONE && parent.depth < MAX_DEPTH;
}

@compute @workgroup_size(256)
fn accept(@builtin(local_invocation_index) t: u32) {
    if (t == 0u) {
        wg_flag = state.done;
        wg_count = state.n_nodes;
    }
    if (workgroupUniformLoad(&wg_flag) != 0u) {
        return;
    }
    let n0 = workgroupUniformLoad(&wg_count);
    let room = tp.nodes_max - n0;
    let nc = tp.parents * tp.per_draw;
    let ch = (nc + WG - 1u) / WG;
    let k0 = min(t * ch, nc);
    let k1 = min(k0 + ch, nc);
    var cnt = 0u;
    var valid = 0u;
    var rej = 0u;
    for (var k = k0; k < k1; k = k + 1u) {
        let c = cands[k];
        let e = combine_samples(k);
        valid = valid + c.valid;
        if (c.valid != 0u && e.feasible == 0u) {
            rej = rej + 1u;
        }
        if (takes(c, e, nodes[slots[c.slot]])) {
            cnt = cnt + 1u;
        }
    }
    part[t] = cnt;
    part_b[t] = valid;
    part_c[t] = rej;
    workgroupBarrier();
    if (t == 0u) {
        wg_total = scan_part();
    }
    workgroupBarrier();
    var rank = part[t];
    var lo = state.cost_min;
    var hi = state.cost_max;
    var dmax = 0u;
    for (var k = k0; k < k1; k = k + 1u) {
        let c = cands[k];
        let e = combine_samples(k);
        let pid = slots[c.slot];
        let parent = nodes[pid];
        if (!takes(c, e, parent)) {
            continue;
        }
        if (rank < room) {
            var n: Node;
            n.shot = c.shot;
            n.parent = pid;
            n.depth = parent.depth + 1u;
            n.sum_sq = parent.sum_sq + e.delta_sum_sq;
            n.z_lo = min(parent.z_lo, e.z_min_mm);
            n.tilt_x_rad = c.tilt_x_rad;
            n.tilt_y_rad = c.tilt_y_rad;
            n._pad0 = 0u;
            n._pad1 = 0u;
            nodes[n0 + rank] = n;
            lo = min(lo, n.sum_sq);
            hi = max(hi, n.sum_sq);
            dmax = max(dmax, n.depth);
        }
        rank = rank + 1u;
    }
    part_lo[t] = lo;
    part_hi[t] = hi;
    workgroupBarrier();
    // part_b/part_c reused for depth after their sums are taken.
    if (t == 0u) {
        var total_valid = 0u;
        var total_rej = 0u;
        var c_lo = state.cost_min;
        var c_hi = state.cost_max;
        for (var k = 0u; k < WG; k = k + 1u) {
            total_valid = total_valid + part_b[k];
            total_rej = total_rej + part_c[k];
            c_lo = min(c_lo, part_lo[k]);
            c_hi = max(c_hi, part_hi[k]);
        }
        wg_count = total_valid;
        state.evaluations = state.evaluations + total_valid;
        state.rejected = state.rejected + total_rej;
        state.cost_min = c_lo;
        state.cost_max = c_hi;
        state.rounds = state.rounds + 1u;
    }
    workgroupBarrier();
    part_b[t] = dmax;
    workgroupBarrier();
    if (t == 0u) {
        var d = state.max_depth;
        for (var k = 0u; k < WG; k = k + 1u) {
            d = max(d, part_b[k]);
        }
        state.max_depth = d;
        let taken = min(wg_total, room);
        state.n_nodes = n0 + taken;
        if (wg_count == 0u || state.n_nodes >= tp.nodes_max || state.evaluations >= tp.max_evals) {
            state.done = 1u;
        }
    }
}

// ---- kernel 7: best_node (one workgroup): lowest cost, ties to the earliest, and its
// path. CPU twins: tree::best_node, tree::path_to.
var<workgroup> part_idx: array<u32, 256>;

@compute @workgroup_size(256)
fn best_node(@builtin(local_invocation_index) t: u32) {
    if (t == 0u) {
        wg_count = state.n_nodes;
    }
    let n = workgroupUniformLoad(&wg_count);
    let ch = (n + WG - 1u) / WG;
    let i0 = min(t * ch, n);
    let i1 = min(i0 + ch, n);
    var best = 0u;
    var best_sum = nodes[0].sum_sq;
    for (var i = i0; i < i1; i = i + 1u) {
        let v = nodes[i].sum_sq;
        if (v < best_sum) {
            best = i;
            best_sum = v;
        }
    }
    part_idx[t] = best;
    part_lo[t] = best_sum;
    workgroupBarrier();
    if (t == 0u) {
        var b = 0u;
        var b_sum = nodes[0].sum_sq;
        for (var k = 0u; k < WG; k = k + 1u) {
            if (part_lo[k] < b_sum) {
                b = part_idx[k];
                b_sum = part_lo[k];
            }
        }
        state.best = b;
        let node = nodes[b];
        best_path[MAX_DEPTH] = node;
        var cur = b;
        for (var k = node.depth; k > 0u; k = k - 1u) {
            best_path[k - 1u] = nodes[cur];
            cur = nodes[cur].parent;
        }
    }
}
