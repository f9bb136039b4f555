// Structs, constants and helpers shared by the RATS kernels. Each struct has a Rust twin
// declared once (#[repr(C)], bytemuck::Pod, size checked at compile time) with the same
// field names: kernels::{GridInfo, Model, KernelShot, Candidate, Eval} in
// engine/src/model/kernels.rs and gpu::batch::RoundParams in engine/src/plan/gpu/batch.rs. Each
// function has a CPU twin of the same name in engine/src/model/kernels.rs, written to read like
// this file; the constants are the Rust constants of the same name there (a test checks).

// Rust twin: kernels::GridInfo (32 bytes).
struct GridInfo {
    nx: u32,
    ny: u32,
    spacing_mm: f32,
    origin_x_mm: f32,
    origin_y_mm: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

// Rust twin: kernels::Model (32 bytes).
struct Model {
    a_mm_per_j: f32,
    inv_two_sigma2: f32,
    p: f32,
    phi_j: f32,
    q_flat: f32,
    // 1: the incidence loss is on (Rust twin: kernels::Model::incidence).
    incidence: u32,
    // How the width grows with the shot's energy (Rust twin: kernels::Model::width_exp).
    width_exp: f32,
    _pad2: u32,
}

// Rust twin: kernels::KernelShot (32 bytes).
struct KernelShot {
    aim: vec3<f32>,
    energy_j: f32,
    dir: vec3<f32>,
    r_max2: f32,
}

// Rust twin: kernels::Candidate (64 bytes). valid = 0: the parent had no material left
// to aim at (the shot cuts nothing and is not counted). rng_key seeds its perturbation
// samples.
struct Candidate {
    shot: KernelShot,
    slot: u32,
    tilt_x_rad: f32,
    tilt_y_rad: f32,
    valid: u32,
    rng_key: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

// Rust twin: kernels::Robustness (48 bytes): the spread of the perturbation samples.
struct Robustness {
    samples: u32,
    inflation: f32,
    lateral_sd_mm: f32,
    ring_mm: f32,
    ring_sd_mm: f32,
    energy_sd_rel: f32,
    a_sd_rel: f32,
    sigma_sd_rel: f32,
    p_sd: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

// Rust twin: kernels::Eval (16 bytes). z_min_mm = Z_NONE when no cell changed.
struct Eval {
    delta_sum_sq: f32,
    z_min_mm: f32,
    feasible: u32,
    _pad: u32,
}

// Rust twin: gpu::batch::RoundParams (128 bytes): evaluate_shot's per-dispatch constants.
// robust.samples is the sample count actually evaluated (Robustness::sample_count).
struct RoundParams {
    grid: GridInfo,
    model: Model,
    lambda: f32,
    z_hi: f32,
    n_cands: u32,
    n_cells: u32,
    robust: Robustness,
}

// "No cell changed" value of Eval.z_min_mm. Rust twin: kernels::Z_NONE.
const Z_NONE: f32 = 3.0e38;
// The constraint where no structure lies (the host uploads -inf as this). Rust twin:
// kernels::NO_CONSTRAINT_MM.
const NO_CONSTRAINT_MM: f32 = -3.0e38;

// ---- the crater profile exp(-q^P) as short polynomials on the float's bits (accuracy
// and the reasons: engine/src/model/kernel_math.rs). CPU twins: kernel_math::{exp2_poly, log2_poly,
// profile}, the same operations in the same order.
const LN2: f32 = 0.6931472;
const LOG2E: f32 = 1.442695;
const SQRT_HALF_BITS: i32 = 0x3f3504f3;
const EXP2_LIMIT: f32 = 125.0;

fn exp2_poly(t_in: f32) -> f32 {
    let t = clamp(t_in, -EXP2_LIMIT, EXP2_LIMIT);
    let n = round(t);
    let g = (t - n) * LN2;
    let e = 1.0 + g * (1.0 + g * (1.0 / 2.0 + g * (1.0 / 6.0 + g * (1.0 / 24.0
        + g * (1.0 / 120.0 + g * (1.0 / 720.0 + g * (1.0 / 5040.0)))))));
    return bitcast<f32>(bitcast<u32>(e) + (bitcast<u32>(i32(n)) << 23u));
}

fn log2_poly(x: f32) -> f32 {
    let bits = bitcast<i32>(x);
    let e = (bits - SQRT_HALF_BITS) >> 23u;
    let m = bitcast<f32>(bits - (e << 23u));
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    let ln_m = 2.0 * t * (1.0 + t2 * (1.0 / 3.0 + t2 * (1.0 / 5.0 + t2 * (1.0 / 7.0 + t2 * (1.0 / 9.0)))));
    return f32(e) + ln_m * LOG2E;
}

fn profile(q: f32, p: f32, q_flat: f32) -> f32 {
    let s = exp2_poly(-LOG2E * exp2_poly(p * log2_poly(q)));
    if (q < q_flat) {
        return 1.0;
    }
    return s;
}

// CPU twin: kernels::crater_depth.
fn crater_depth(m: Model, r2: f32, energy_j: f32) -> f32 {
    let q = r2 * m.inv_two_sigma2;
    let shape = profile(q, m.p, m.q_flat);
    return m.a_mm_per_j * max(energy_j * shape - m.phi_j, 0.0);
}

// CPU twin: kernels::cost_term.
fn cost_term(z: f32, t: f32, lambda: f32) -> f32 {
    let e = z - t;
    var w = e;
    if (e < 0.0) {
        w = -lambda * e;
    }
    return w * w;
}

// The weight (u + lambda o) of one cell; CPU twin: the closure `w` in kernels::cost_delta.
fn cost_weight(z: f32, t: f32, lambda: f32) -> f32 {
    let e = z - t;
    if (e >= 0.0) {
        return e;
    }
    return -lambda * e;
}

// CPU twin: kernels::cost_delta.
fn cost_delta(z_new: f32, z: f32, t: f32, lambda: f32) -> f32 {
    let a = cost_weight(z_new, t, lambda);
    let b = cost_weight(z, t, lambda);
    return (a - b) * (a + b);
}

// Smallest |v . n| the incidence loss divides by. CPU twin: kernels::INCIDENCE_COS_MIN.
const INCIDENCE_COS_MIN: f32 = 1.0e-3;

// The beam-facing slope per axis. CPU twin: kernels::facing.
fn facing(dir: vec3<f32>) -> vec2<f32> {
    let vz = -min(dir.z, -1.0e-3);
    return vec2<f32>(dir.x / vz, dir.y / vz);
}

// The upwind choice of a cell's slope. CPU twin: kernels::upwind.
fn upwind(back: f32, fwd: f32, star: f32) -> f32 {
    var valley = fwd;
    if (abs(back - star) >= abs(fwd - star)) {
        valley = back;
    }
    let ridge = min(max(star, fwd), back);
    if (back <= fwd) {
        return valley;
    }
    return ridge;
}

// |v . n| of beam direction dir on a cell of slopes sl. CPU twin: kernels::incidence_cos.
fn incidence_cos(sl: vec4<f32>, dir: vec3<f32>, star: vec2<f32>) -> f32 {
    let gx = upwind(sl.x, sl.y, star.x);
    let gy = upwind(sl.z, sl.w, star.y);
    let d = (-dir.x * gx - dir.y * gy + dir.z) / sqrt(1.0 + gx * gx + gy * gy);
    return clamp(abs(d), INCIDENCE_COS_MIN, 1.0);
}

// CPU twin: kernels::cell_depth.
fn cell_depth(m: Model, r2: f32, energy_j: f32, vz: f32, c: f32) -> f32 {
    return crater_depth(m, r2, energy_j * c) * vz / c;
}

// Smallest ln(E/phi) the energy-dependent width is taken at. CPU twin:
// lti::WIDTH_LN_MIN.
const WIDTH_LN_MIN: f32 = 1.0e-3;

// The model that cuts a shot of beam energy energy_j: its width at that energy; m itself
// when m.width_exp is 0. CPU twin: kernels::Model::at_energy.
fn model_at(m: Model, energy_j: f32) -> Model {
    if (m.width_exp == 0.0) {
        return m;
    }
    var out = m;
    let l = max(log(energy_j / m.phi_j), WIDTH_LN_MIN);
    out.inv_two_sigma2 = m.inv_two_sigma2 * pow(l, -2.0 * m.width_exp);
    return out;
}

// CPU twin: kernels::cell_after_shot. `slope`: the cell's slopes (read when m.incidence).
fn cell_after_shot(m_base: Model, s: KernelShot, x: f32, y: f32, z: f32, slope: vec4<f32>) -> f32 {
    let m = model_at(m_base, s.energy_j);
    let w = vec3<f32>(x, y, z) - s.aim;
    let along = dot(w, s.dir);
    let r2 = max(dot(w, w) - along * along, 0.0);
    if (r2 >= s.r_max2) {
        return z;
    }
    if (m.incidence != 0u) {
        let c = incidence_cos(slope, s.dir, facing(s.dir));
        return z - cell_depth(m, r2, s.energy_j, abs(s.dir.z), c);
    }
    return z - crater_depth(m, r2, s.energy_j) * abs(s.dir.z);
}

// CPU twin: kernels::Footprint (capsule of cells a shot can touch).
struct Footprint {
    s0: vec2<f32>,
    d: vec2<f32>,
    radius: f32,
    iy0: i32,
    iy1: i32,
}

fn footprint_new(g: GridInfo, s: KernelShot, z_lo: f32, z_hi: f32) -> Footprint {
    var f: Footprint;
    f.iy0 = 0;
    f.iy1 = -1;
    if (s.r_max2 <= 0.0) {
        return f;
    }
    let vz = min(s.dir.z, -1e-3);
    let ta = (min(z_lo, s.aim.z) - s.aim.z) / vz;
    let tb = (max(z_hi, s.aim.z) - s.aim.z) / vz;
    let a = s.aim.xy + ta * s.dir.xy;
    let b = s.aim.xy + tb * s.dir.xy;
    f.radius = sqrt(s.r_max2) / -vz + 1e-3 * g.spacing_mm;
    let y_lo = min(a.y, b.y) - f.radius;
    let y_hi = max(a.y, b.y) + f.radius;
    let fy0 = max(ceil((y_lo - g.origin_y_mm) / g.spacing_mm), 0.0);
    let fy1 = min(floor((y_hi - g.origin_y_mm) / g.spacing_mm), f32(g.ny - 1u));
    f.s0 = a;
    f.d = b - a;
    if (fy1 >= fy0) {
        f.iy0 = i32(fy0);
        f.iy1 = i32(fy1);
    }
    return f;
}

// Column range of the row at height y; x > y means the row misses.
fn footprint_row(f: Footprint, g: GridInfo, y: f32) -> vec2<i32> {
    var l0 = 0.0;
    var l1 = 1.0;
    if (abs(f.d.y) > 1e-9) {
        let la = (y - f.radius - f.s0.y) / f.d.y;
        let lb = (y + f.radius - f.s0.y) / f.d.y;
        l0 = max(min(la, lb), 0.0);
        l1 = min(max(la, lb), 1.0);
        if (l1 < l0) {
            return vec2<i32>(1, 0);
        }
    } else if (abs(y - f.s0.y) > f.radius) {
        return vec2<i32>(1, 0);
    }
    let ya = f.s0.y + l0 * f.d.y;
    let yb = f.s0.y + l1 * f.d.y;
    var dy = 0.0;
    if ((ya - y) * (yb - y) > 0.0) {
        dy = min(abs(ya - y), abs(yb - y));
    }
    let w = sqrt(max(f.radius * f.radius - dy * dy, 0.0));
    let xa = f.s0.x + l0 * f.d.x;
    let xb = f.s0.x + l1 * f.d.x;
    let fx0 = max(ceil((min(xa, xb) - w - g.origin_x_mm) / g.spacing_mm), 0.0);
    let fx1 = min(floor((max(xa, xb) + w - g.origin_x_mm) / g.spacing_mm), f32(g.nx - 1u));
    if (fx1 < fx0) {
        return vec2<i32>(1, 0);
    }
    return vec2<i32>(i32(fx0), i32(fx1));
}

// ---- random numbers. CPU twins: hash_rng::{hash_u32, stream_key, Rng}.
fn hash_u32(x: u32) -> u32 {
    let s0 = x * 747796405u + 2891336453u;
    let word = ((s0 >> ((s0 >> 28u) + 4u)) ^ s0) * 277803737u;
    return (word >> 22u) ^ word;
}

fn stream_key(seed_lo: u32, seed_hi: u32, round: u32, stream: u32) -> u32 {
    return hash_u32(seed_lo ^ hash_u32(seed_hi ^ hash_u32(round ^ hash_u32(stream))));
}

struct Rng {
    key: u32,
    ctr: u32,
}

fn rng_from_key(key: u32) -> Rng {
    var r: Rng;
    r.key = key;
    r.ctr = 0u;
    return r;
}

fn rng_next(r: ptr<function, Rng>) -> u32 {
    (*r).ctr = (*r).ctr + 1u;
    return hash_u32((*r).key ^ hash_u32((*r).ctr * 0x9E3779B9u));
}

fn rng_uniform(r: ptr<function, Rng>) -> f32 {
    return f32(rng_next(r) >> 8u) * (1.0 / 16777216.0);
}

fn rng_normal(r: ptr<function, Rng>) -> f32 {
    let u0 = rng_uniform(r);
    let u1 = rng_uniform(r);
    let u2 = rng_uniform(r);
    let u3 = rng_uniform(r);
    return (u0 + u1 + u2 + u3 - 2.0) * 1.7320508;
}

// ---- perturbation samples. CPU twin: kernels::perturb.
struct Perturbed {
    shot: KernelShot,
    model: Model,
}

// The energy draw of sample 1 (CPU twin: `kernels::robust::HOT_DRAW`).
const HOT_DRAW: f32 = 1.5;

fn perturb(m: Model, s: KernelShot, r: Robustness, key: u32, k: u32) -> Perturbed {
    var out: Perturbed;
    out.shot = s;
    out.model = m;
    let n = r.samples;
    if (k == 0u || n <= 1u) {
        return out;
    }
    var g = rng_from_key(hash_u32(key ^ hash_u32(k * 0x85EBCA6Bu)));
    let kap = r.inflation;
    let n1 = rng_normal(&g);
    let n2 = rng_normal(&g);
    let n3 = rng_normal(&g);
    var n4 = rng_normal(&g);
    let n5 = rng_normal(&g);
    // Sample 1 always cuts deep (CPU twin: `kernels::robust::perturb`).
    if (k == 1u) {
        n4 = HOT_DRAW;
    }
    let n6 = rng_normal(&g);
    let n7 = rng_normal(&g);
    let u = rng_uniform(&g);
    let theta = 6.2831855 * (f32(k - 1u) + u) / f32(n - 1u);
    let ring = max(r.ring_mm + kap * r.ring_sd_mm * n3, 0.0);
    let dx = kap * r.lateral_sd_mm * n1 + ring * cos(theta);
    let dy = kap * r.lateral_sd_mm * n2 + ring * sin(theta);
    let energy = s.energy_j * max(1.0 + kap * r.energy_sd_rel * n4, 0.0);
    let a = max(m.a_mm_per_j * (1.0 + kap * r.a_sd_rel * n5), 0.25 * m.a_mm_per_j);
    let sig = clamp(1.0 + kap * r.sigma_sd_rel * n6, 0.5, 2.0);
    let p = clamp(m.p + kap * r.p_sd * n7, 1.0, 50.0);
    let inv_two_sigma2 = m.inv_two_sigma2 / (sig * sig);
    out.model.a_mm_per_j = a;
    out.model.inv_two_sigma2 = inv_two_sigma2;
    out.model.p = p;
    out.model.q_flat = exp2(-26.0 / p);
    var r_max2 = 0.0;
    if (energy > m.phi_j) {
        r_max2 = pow(log(energy / m.phi_j), 1.0 / p) / model_at(out.model, energy).inv_two_sigma2 * 1.0001;
    }
    out.shot.aim = vec3<f32>(s.aim.x + dx, s.aim.y + dy, s.aim.z);
    out.shot.energy_j = energy;
    out.shot.r_max2 = r_max2;
    return out;
}
