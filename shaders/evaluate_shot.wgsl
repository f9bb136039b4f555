// Kernel evaluate_shot: one invocation per (candidate, perturbation sample), index
// c * samples + k: the cost change, feasibility and lowest new height over the sampled
// shot's footprint on its parent's surface (sample 0: the nominal model). A tree runs it
// as two passes over the same slots instead (evaluate_first, evaluate_rest), so that a
// candidate rejected by its first samples costs no more footprints.
// CPU twin: kernels::evaluate_sample (kernels::evaluate_shot for one shot and model).
// Shared structs and helpers: common.wgsl (prepended).

@group(0) @binding(0) var<uniform> params: RoundParams;
@group(0) @binding(1) var<storage, read> target_mm: array<f32>;
@group(0) @binding(2) var<storage, read> constraint_mm: array<f32>;
@group(0) @binding(3) var<storage, read> roi: array<f32>;
// Parent surfaces back to back, n_cells each; parent_lo[k] bounds parent k from below.
@group(0) @binding(4) var<storage, read> parents: array<f32>;
@group(0) @binding(5) var<storage, read> parent_lo: array<f32>;
@group(0) @binding(6) var<storage, read> cands: array<Candidate>;
@group(0) @binding(7) var<storage, read_write> evals: array<Eval>;
// The tree root's slopes (kernels::surface_slopes), read where the model has the
// incidence loss (one unread element otherwise).
@group(0) @binding(8) var<storage, read> slopes: array<vec4<f32>>;

@compute @workgroup_size(64)
fn evaluate_shot(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    let ns = max(params.robust.samples, 1u);
    if (t >= params.n_cands * ns) {
        return;
    }
    evals[t] = eval_sample(t / ns, t % ns);
}

// The samples a tree evaluates first: the nominal one and sample 1, whose energy draw is
// always the hot one (common.wgsl's HOT_DRAW): between them they reject most of the
// candidates a constrained tree rejects. CPU twin: plan::tree::FIRST_SAMPLES.
const FIRST_SAMPLES: u32 = 2u;

// A tree's first pass: samples 0 and 1 of every candidate, into the same slots as
// evaluate_shot's (c * samples + k).
@compute @workgroup_size(64)
fn evaluate_first(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    let ns = max(params.robust.samples, 1u);
    let f = min(ns, FIRST_SAMPLES);
    if (t >= params.n_cands * f) {
        return;
    }
    let ci = t / f;
    let k = t % f;
    evals[ci * ns + k] = eval_sample(ci, k);
}

// A tree's second pass: samples 2.. of the candidates both first samples left feasible.
// A candidate already rejected gets a copy of its infeasible sample in every other slot
// and costs nothing more: a candidate is feasible only if every sample is, and the tree's
// accept reads nothing else of a rejected one (CPU twin: grow.rs' evaluate_samples, which
// stops at the first infeasible sample).
@compute @workgroup_size(64)
fn evaluate_rest(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    let ns = max(params.robust.samples, 1u);
    if (ns <= FIRST_SAMPLES) {
        return;
    }
    let rest = ns - FIRST_SAMPLES;
    if (t >= params.n_cands * rest) {
        return;
    }
    let ci = t / rest;
    let slot = ci * ns + FIRST_SAMPLES + t % rest;
    let e0 = evals[ci * ns];
    if (e0.feasible == 0u) {
        evals[slot] = e0;
        return;
    }
    let e1 = evals[ci * ns + 1u];
    if (e1.feasible == 0u) {
        evals[slot] = e1;
        return;
    }
    evals[slot] = eval_sample(ci, FIRST_SAMPLES + t % rest);
}

// Candidate `ci` under perturbation sample `k`. CPU twin: kernels::evaluate_sample.
fn eval_sample(ci: u32, k: u32) -> Eval {
    let g = params.grid;
    let c = cands[ci];
    let pert = perturb(params.model, c.shot, params.robust, c.rng_key, k);
    let m = pert.model;
    let s = pert.shot;
    let base = c.slot * params.n_cells;
    var out: Eval;
    out.delta_sum_sq = 0.0;
    out.z_min_mm = Z_NONE;
    out.feasible = 1u;
    out._pad = 0u;
    // Partial sums by column offset in the footprint row (CPU twin: kernel_math::SLOTS).
    var acc: array<f32, 16>;
    for (var k = 0u; k < 16u; k = k + 1u) {
        acc[k] = 0.0;
    }
    let fp = footprint_new(g, s, parent_lo[c.slot], params.z_hi);
    for (var iy = fp.iy0; iy <= fp.iy1; iy = iy + 1) {
        let y = g.origin_y_mm + f32(iy) * g.spacing_mm;
        let cols = footprint_row(fp, g, y);
        let row = u32(iy) * g.nx;
        for (var ix = cols.x; ix <= cols.y; ix = ix + 1) {
            let i = row + u32(ix);
            let x = g.origin_x_mm + f32(ix) * g.spacing_mm;
            let z = parents[base + i];
            var sl = vec4<f32>(0.0);
            if (m.incidence != 0u) {
                sl = slopes[i];
            }
            let z_new = cell_after_shot(m, s, x, y, z, sl);
            if (z_new < z) {
                if (z_new < constraint_mm[i]) {
                    out.feasible = 0u;
                }
                out.z_min_mm = min(out.z_min_mm, z_new);
                let a = u32(ix - cols.x) % 16u;
                acc[a] = acc[a] + cost_delta(z_new, z, target_mm[i], params.lambda) * roi[i];
            }
        }
    }
    out.delta_sum_sq = reduce_slots(acc);
    return out;
}

// The partial sums' total in a fixed tree. CPU twin: kernel_math::reduce_slots.
fn reduce_slots(a: array<f32, 16>) -> f32 {
    var h: array<f32, 8>;
    for (var j = 0u; j < 8u; j = j + 1u) {
        h[j] = a[j] + a[j + 8u];
    }
    var q: array<f32, 4>;
    for (var j = 0u; j < 4u; j = j + 1u) {
        q[j] = h[j] + h[j + 4u];
    }
    return (q[0] + q[2]) + (q[1] + q[3]);
}
