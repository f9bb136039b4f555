//! CPU twins of the per-candidate kernels and of the helpers in `shaders/common.wgsl`.
//!
//! Each function here is written to read like the WGSL function of the same name
//! (`shaders/common.wgsl`, `shaders/evaluate_shot.wgsl`): f32 arithmetic, the same loops
//! over the same cell indices. Every struct shared with WGSL is declared here once,
//! `#[repr(C)]` + `bytemuck::Pod` with only 4-byte fields, its fields named as in WGSL and
//! its size checked at compile time; the sentinels are named constants here and in
//! `common.wgsl`. The CPU backend runs these functions; there is no third copy of the
//! crater or cost math. The tree's round kernels and their twins are in [`crate::plan::tree`].
//!
//! Conventions (SPEC §1–2): z up, mm; a shot's beam axis passes through its aim point
//! with unit direction `dir` (pointing into the tissue). A surface point at beam-radial
//! distance `r` from that axis is removed to depth `d(r)` along the beam; its height
//! drops by `d(r) * |dir.z|` (the lateral shift, at most `d * sin(tilt)`, is ignored).

use crate::model::heightfield::Grid;
use crate::model::kernel_math::{avx2, avx512, profile, reduce_slots, window, KernelCopy, LANES, LANES_AVX2, SLOTS};
pub use crate::model::kernel_math::{ceil_f32, floor_f32};
#[cfg(target_arch = "x86_64")]
use crate::model::kernel_math::{with_avx2, with_avx512, LANES_AVX512};
use crate::model::lti::{Laser, LtiParams};
use crate::model::shot::Shot;

#[cfg(target_arch = "x86_64")]
mod avx512;
mod clearance;
pub mod copy;
mod footprint;
mod incidence;
mod robust;
mod width;
pub use clearance::{crosses, may_cross};
pub use footprint::Footprint;
pub use incidence::{apply_shot_sloped, cell_depth, facing, incidence_cos, surface_slopes, upwind, INCIDENCE_COS_MIN};
pub use robust::{combine_samples, evaluate_sample, perturb, Robustness};

/// "No cell changed" value of [`Eval::z_min_mm`]. WGSL twin: `Z_NONE` in `common.wgsl`.
pub const Z_NONE: f32 = 3.0e38;
/// A constraint height that nothing falls below: where there is no structure. The kernels
/// assume finite floats, so `-inf` goes to the device as this. WGSL twin:
/// `NO_CONSTRAINT_MM` in `common.wgsl`.
pub const NO_CONSTRAINT_MM: f32 = -3.0e38;
/// "No cap" on the depth a shot may cut before it meets the constraint (1 m, finite).
/// WGSL twin: `NO_DEPTH_CAP_MM` in `tree.wgsl`'s `sample_shot`.
pub const NO_DEPTH_CAP_MM: f32 = 1000.0;

/// The constraint field as the kernels take it: `-inf` (no structure) as
/// [`NO_CONSTRAINT_MM`].
pub fn kernel_constraint(constraint: &[f32]) -> Vec<f32> {
    constraint
        .iter()
        .map(|&c| if c.is_finite() { c } else { NO_CONSTRAINT_MM })
        .collect()
}

/// The grid as the kernels see it. WGSL twin: `struct GridInfo` in `shaders/common.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GridInfo {
    /// Cells along x.
    pub nx: u32,
    /// Cells along y.
    pub ny: u32,
    /// Cell pitch (mm).
    pub spacing_mm: f32,
    /// x of cell column 0 (mm).
    pub origin_x_mm: f32,
    /// y of cell row 0 (mm).
    pub origin_y_mm: f32,
    /// Padding to the WGSL layout (no data).
    pub _pad0: u32,
    /// Padding.
    pub _pad1: u32,
    /// Padding.
    pub _pad2: u32,
}
const _: () = assert!(std::mem::size_of::<GridInfo>() == 32);

impl From<&Grid> for GridInfo {
    fn from(g: &Grid) -> Self {
        GridInfo {
            nx: g.nx as u32,
            ny: g.ny as u32,
            spacing_mm: g.spacing_mm as f32,
            origin_x_mm: g.origin_mm[0] as f32,
            origin_y_mm: g.origin_mm[1] as f32,
            _pad0: 0,
            _pad1: 0,
            _pad2: 0,
        }
    }
}

/// Crater model constants. WGSL twin: `struct Model` in `shaders/common.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Model {
    /// A (mm/J).
    pub a_mm_per_j: f32,
    /// `1 / (2 sigma^2)` (1/mm²).
    pub inv_two_sigma2: f32,
    /// P.
    pub p: f32,
    /// phi (J).
    pub phi_j: f32,
    /// Below this `q = r² / (2 sigma²)`, `q^P < 2^-26` and `exp(-q^P)` rounds to 1 in f32:
    /// the kernel skips the transcendentals there.
    pub q_flat: f32,
    /// 1: the incidence loss (SPEC §3) is on: a surface element receives the beam's
    /// energy times `|v · n|` ([`incidence_cos`], `n` from the [`surface_slopes`] the
    /// kernels are given) and recedes along its normal; 0: every element receives the
    /// beam's energy (the bits of the model without incidence).
    pub incidence: u32,
    /// How the width grows with energy ([`LtiParams::width_exp`], [`Model::at_energy`]).
    pub width_exp: f32,
    /// Padding.
    pub _pad2: u32,
}
const _: () = assert!(std::mem::size_of::<Model>() == 32);

impl Model {
    /// This model with the incidence loss on or off.
    pub fn with_incidence(self, on: bool) -> Self {
        Model {
            incidence: on as u32,
            ..self
        }
    }

    /// The planner's model of `laser`: its crater model, the incidence loss as
    /// `laser.incidence` says.
    pub fn of_laser(laser: &Laser) -> Self {
        Model::from(&laser.lti).with_incidence(laser.incidence)
    }
}

impl From<&LtiParams> for Model {
    fn from(m: &LtiParams) -> Self {
        Model {
            a_mm_per_j: m.a_mm_per_j as f32,
            inv_two_sigma2: (1.0 / (2.0 * m.sigma_mm * m.sigma_mm)) as f32,
            p: m.p as f32,
            phi_j: m.phi_j as f32,
            q_flat: (2f64.powi(-26).powf(1.0 / m.p)) as f32,
            incidence: 0,
            width_exp: m.width_exp as f32,
            _pad2: 0,
        }
    }
}

/// A shot in the kernels' form: aim, energy, beam direction and crater radius. WGSL twin:
/// `struct KernelShot` in `shaders/common.wgsl`. Built from a [`Shot`] at the kernel
/// boundary ([`KernelShot::of`]) or from the planner's sampled values ([`KernelShot::new`]).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct KernelShot {
    /// Aim point on the surface (mm).
    pub aim: [f32; 3],
    /// Energy (J).
    pub energy_j: f32,
    /// Unit beam direction into the tissue.
    pub dir: [f32; 3],
    /// Squared crater radius (mm²): cells at `r² >= r_max2` are untouched.
    pub r_max2: f32,
}
const _: () = assert!(std::mem::size_of::<KernelShot>() == 32);

impl KernelShot {
    /// A kernel shot from its aim, tilts (rad) and energy under crater model `params`.
    pub fn new(params: &LtiParams, aim: [f32; 3], tilt_rad: [f32; 2], energy_j: f32) -> Self {
        let r = params.radius_mm(energy_j as f64) as f32;
        // A hair above the exact radius so that rounding never drops a cutting cell; the
        // crater formula itself gives 0 there.
        KernelShot {
            aim,
            energy_j,
            dir: crate::model::lti::beam_direction(tilt_rad[0], tilt_rad[1]),
            r_max2: r * r * 1.0001,
        }
    }

    /// A shot as the nominal model of `laser` cuts it (energy: the shot's duty cycle).
    pub fn of(shot: &Shot, laser: &Laser) -> crate::Result<Self> {
        let e = laser.energy_j(shot)?;
        Ok(Self::new(
            &laser.lti,
            [shot.x_mm as f32, shot.y_mm as f32, shot.z_mm as f32],
            [shot.tilt_x_rad as f32, shot.tilt_y_rad as f32],
            e as f32,
        ))
    }
}

/// A candidate: a shot on parent `slot` of a round's parent surfaces. WGSL twin: `struct
/// Candidate` in `shaders/common.wgsl`. The tree's `sample_shot` writes them; `valid` is 0
/// when the parent had no material left to aim at (such a candidate cuts nothing).
/// `rng_key` seeds the candidate's sampled plant perturbations (see [`perturb`]).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Candidate {
    /// The shot.
    pub shot: KernelShot,
    /// Index of the parent surface.
    pub slot: u32,
    /// Tilt about x (rad), kept for the shot the node stands for.
    pub tilt_x_rad: f32,
    /// Tilt about y (rad).
    pub tilt_y_rad: f32,
    /// 1 when a shot was drawn.
    pub valid: u32,
    /// Key of the candidate's perturbation samples.
    pub rng_key: u32,
    /// Padding to the WGSL layout (no data).
    pub _pad0: u32,
    /// Padding.
    pub _pad1: u32,
    /// Padding.
    pub _pad2: u32,
}
const _: () = assert!(std::mem::size_of::<Candidate>() == 64);

impl Candidate {
    /// A valid candidate on parent `slot` whose perturbations are keyed by `rng_key`.
    pub fn new(slot: u32, shot: KernelShot, tilt_rad: [f32; 2], rng_key: u32) -> Self {
        Candidate {
            shot,
            slot,
            tilt_x_rad: tilt_rad[0],
            tilt_y_rad: tilt_rad[1],
            valid: 1,
            rng_key,
            _pad0: 0,
            _pad1: 0,
            _pad2: 0,
        }
    }
}

/// What evaluating one candidate yields. WGSL twin: `struct Eval` in
/// `shaders/common.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Eval {
    /// Change of the cost's sum of squares, `Σ_roi (term_child - term_parent)`, summed in
    /// f32 into [`SLOTS`] partial sums by column offset as the shader does.
    pub delta_sum_sq: f32,
    /// Lowest new height over the changed cells, or [`Z_NONE`] when nothing changed.
    pub z_min_mm: f32,
    /// 1 when no changed cell falls below the constraint, else 0.
    pub feasible: u32,
    /// Padding to the WGSL layout (no data).
    pub _pad: u32,
}
const _: () = assert!(std::mem::size_of::<Eval>() == 16);

impl Eval {
    /// A shot that changes no cell.
    pub const NO_CUT: Eval = Eval {
        delta_sum_sq: 0.0,
        z_min_mm: Z_NONE,
        feasible: 1,
        _pad: 0,
    };

    /// True when the shot changed at least one cell.
    pub fn cuts(&self) -> bool {
        self.z_min_mm < Z_NONE
    }
}

/// Depth removed along the beam at squared beam-radial distance `r2` (mm²). The profile
/// `exp(-q^P)` is [`crate::model::kernel_math::profile`]'s polynomial form (within 5e-7 of the exact
/// formula: the depth within `A · E · 5e-7`).
#[inline(always)]
pub fn crater_depth(m: &Model, r2: f32, energy_j: f32) -> f32 {
    let q = r2 * m.inv_two_sigma2;
    let shape = profile(q, m.p, m.q_flat);
    m.a_mm_per_j * (energy_j * shape - m.phi_j).max(0.0)
}

/// One cell's cost term `(u + lambda o)^2` for height `z` and target `t`.
#[inline(always)]
pub fn cost_term(z: f32, t: f32, lambda: f32) -> f32 {
    let e = z - t;
    let w = if e >= 0.0 { e } else { -lambda * e };
    w * w
}

/// Change of one cell's cost term when its height goes from `z` to `z_new`, written as
/// `(w_new − w)(w_new + w)` so that f32 keeps the precision of the difference instead of
/// cancelling two large squares.
#[inline(always)]
pub fn cost_delta(z_new: f32, z: f32, t: f32, lambda: f32) -> f32 {
    let w = |z: f32| {
        let e = z - t;
        if e >= 0.0 {
            e
        } else {
            -lambda * e
        }
    };
    let (a, b) = (w(z_new), w(z));
    (a - b) * (a + b)
}

/// Squared distance (mm²) of the surface point `(x, y, z)` from shot `s`'s beam axis.
#[inline(always)]
fn radial2(s: &KernelShot, x: f32, y: f32, z: f32) -> f32 {
    let wx = x - s.aim[0];
    let wy = y - s.aim[1];
    let wz = z - s.aim[2];
    let along = wx * s.dir[0] + wy * s.dir[1] + wz * s.dir[2];
    (wx * wx + wy * wy + wz * wz - along * along).max(0.0)
}

/// New height of the surface point `(x, y, z)` after shot `s`; `z` itself when the point
/// lies outside the crater. `slope`: the point's [`surface_slopes`] entry, read only when
/// `m.incidence` is 1.
#[inline(always)]
pub fn cell_after_shot(m: &Model, s: &KernelShot, x: f32, y: f32, z: f32, slope: [f32; 4]) -> f32 {
    let m = &m.at_energy(s.energy_j);
    let r2 = radial2(s, x, y, z);
    if r2 >= s.r_max2 {
        return z;
    }
    if m.incidence != 0 {
        let c = incidence_cos(slope, s.dir, facing(s.dir));
        return z - cell_depth(m, r2, s.energy_j, s.dir[2].abs(), c);
    }
    z - crater_depth(m, r2, s.energy_j) * s.dir[2].abs()
}

/// x (mm) of column `ix`, as the shader computes it.
#[inline(always)]
fn column_x(g: &GridInfo, ix: i32) -> f32 {
    g.origin_x_mm + ix as f32 * g.spacing_mm
}

/// [`cell_after_shot`] over one window of a footprint row (columns `ix..ix + L`, the
/// first `n` live, starting at cell `i0`): the new heights, the others' heights unchanged;
/// `None` when no live cell lies inside the crater (the window is skipped: nothing changes
/// there). Where every cell inside the crater is in its flat core (`q < q_flat`) and there
/// is no incidence loss, the depth is the same for all and the profile is not evaluated —
/// the same bits as `cell_after_shot` either way. `slopes` is read only when
/// `m.incidence` is 1.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn window_after_shot<const L: usize>(
    g: &GridInfo,
    m: &Model,
    s: &KernelShot,
    ix: usize,
    y: f32,
    zs: &[f32; L],
    n: usize,
    (slopes, i0): (&[[f32; 4]], usize),
) -> Option<[f32; L]> {
    let r2: [f32; L] = std::array::from_fn(|j| radial2(s, column_x(g, (ix + j) as i32), y, zs[j]));
    let inside: [bool; L] = std::array::from_fn(|j| (j < n) & (r2[j] < s.r_max2));
    if !inside.iter().any(|&b| b) {
        return None;
    }
    let vz = s.dir[2].abs();
    let mut out = *zs;
    if m.incidence != 0 {
        let star = facing(s.dir);
        let sl = window4::<L>(slopes, i0);
        for j in 0..L {
            let c = incidence_cos(sl[j], s.dir, star);
            let cut = zs[j] - cell_depth(m, r2[j], s.energy_j, vz, c);
            out[j] = if inside[j] { cut } else { zs[j] };
        }
        return Some(out);
    }
    let flat = (0..L).all(|j| !inside[j] | (r2[j] * m.inv_two_sigma2 < m.q_flat));
    if flat {
        let d = m.a_mm_per_j * (s.energy_j * 1.0 - m.phi_j).max(0.0) * vz;
        for j in 0..L {
            out[j] = if inside[j] { zs[j] - d } else { zs[j] };
        }
    } else {
        for j in 0..L {
            let cut = zs[j] - crater_depth(m, r2[j], s.energy_j) * vz;
            out[j] = if inside[j] { cut } else { zs[j] };
        }
    }
    Some(out)
}

/// `f[i0..i0 + L]` of a slope field, flat (`[0; 4]`) past its end.
#[inline(always)]
fn window4<const L: usize>(f: &[[f32; 4]], i0: usize) -> [[f32; 4]; L] {
    match f.get(i0..i0 + L) {
        Some(w) => w.try_into().unwrap_or([[0.0; 4]; L]),
        None => std::array::from_fn(|j| f.get(i0 + j).copied().unwrap_or([0.0; 4])),
    }
}

/// Kernel `evaluate_shot`: the cost change, feasibility and lowest new height of one
/// candidate shot on its parent's surface, computed over the shot's footprint only.
///
/// `target`, `constraint` and `roi` are full-grid fields (`constraint` is
/// [`NO_CONSTRAINT_MM`] or `-inf` where no structure lies; `roi` is 1 inside the region of
/// interest, 0 outside). The cost change is summed in f32 into [`SLOTS`] partial sums by
/// the cell's column offset in its footprint row, rows in order, then the sums in a fixed
/// tree ([`reduce_slots`]), as the shader sums it; an unchanged cell adds exactly `+0`, so
/// summing every footprint cell equals summing the changed ones.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_shot(
    g: &GridInfo,
    m: &Model,
    parent: &[f32],
    target: &[f32],
    constraint: &[f32],
    roi: &[f32],
    slopes: &[[f32; 4]],
    s: &KernelShot,
    z_lo: f32,
    z_hi: f32,
    lambda: f32,
) -> Eval {
    evaluate_shot_with(
        copy::kernel_copy(),
        g,
        m,
        parent,
        target,
        constraint,
        roi,
        slopes,
        s,
        z_lo,
        z_hi,
        lambda,
    )
}

/// [`evaluate_shot`] in copy `c` (the baseline where this CPU cannot run `c`).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(crate) fn evaluate_shot_with(
    c: KernelCopy,
    g: &GridInfo,
    m: &Model,
    parent: &[f32],
    target: &[f32],
    constraint: &[f32],
    roi: &[f32],
    slopes: &[[f32; 4]],
    s: &KernelShot,
    z_lo: f32,
    z_hi: f32,
    lambda: f32,
) -> Eval {
    #[cfg(target_arch = "x86_64")]
    match c {
        // The packed-profile copy has no incidence loss; with it, the common body
        // compiled for AVX-512.
        KernelCopy::Avx512 if avx512() && m.incidence == 0 => {
            // SAFETY: `avx512()` found AVX-512 F/BW/DQ/VL, AVX2 and FMA on this CPU.
            return unsafe {
                avx512::evaluate_shot_avx512(g, m, parent, target, constraint, roi, s, z_lo, z_hi, lambda)
            };
        }
        KernelCopy::Avx512 if avx512() => {
            // SAFETY: `avx512()` found AVX-512 F/BW/DQ/VL, AVX2 and FMA on this CPU.
            return unsafe {
                with_avx512(|| {
                    evaluate_shot_in::<LANES_AVX512>(
                        g, m, parent, target, constraint, roi, slopes, s, z_lo, z_hi, lambda,
                    )
                })
            };
        }
        KernelCopy::Avx2 if avx2() => {
            // SAFETY: `avx2()` found AVX2 and FMA on this CPU.
            return unsafe {
                with_avx2(|| {
                    evaluate_shot_in::<LANES_AVX2>(g, m, parent, target, constraint, roi, slopes, s, z_lo, z_hi, lambda)
                })
            };
        }
        _ => {}
    }
    let _ = c;
    evaluate_shot_in::<LANES>(g, m, parent, target, constraint, roi, slopes, s, z_lo, z_hi, lambda)
}

/// [`evaluate_shot`]'s body over windows of `L` cells.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn evaluate_shot_in<const L: usize>(
    g: &GridInfo,
    m: &Model,
    parent: &[f32],
    target: &[f32],
    constraint: &[f32],
    roi: &[f32],
    slopes: &[[f32; 4]],
    s: &KernelShot,
    z_lo: f32,
    z_hi: f32,
    lambda: f32,
) -> Eval {
    let Some(fp) = Footprint::new(g, s, z_lo, z_hi) else {
        return Eval::NO_CUT;
    };
    let m = &m.at_energy(s.energy_j);
    let nx = g.nx as usize;
    let mut acc = Lanes::<L>::new();
    for iy in fp.iy0..=fp.iy1 {
        let y = g.origin_y_mm + iy as f32 * g.spacing_mm;
        let Some((ix0, ix1)) = fp.row(g, y) else { continue };
        let mut ix = ix0 as usize;
        while ix <= ix1 as usize {
            let n = ix1 as usize + 1 - ix;
            let i0 = iy as usize * nx + ix;
            let zs = window::<L>(parent, i0, 0.0);
            if let Some(z_new) = window_after_shot::<L>(g, m, s, ix, y, &zs, n, (slopes, i0)) {
                let fields = (target, constraint, roi, lambda);
                acc.add(&z_new, &zs, i0, (ix - ix0 as usize) % SLOTS, fields);
            }
            ix += L;
        }
    }
    acc.eval()
}

/// What a footprint's windows of `L` cells accumulate, lane by lane.
pub(crate) struct Lanes<const L: usize> {
    crossed: [bool; L],
    low: [f32; L],
    sums: [f32; SLOTS],
}

impl<const L: usize> Lanes<L> {
    #[inline(always)]
    pub(crate) fn new() -> Self {
        Lanes {
            crossed: [false; L],
            low: [Z_NONE; L],
            sums: [0.0; SLOTS],
        }
    }

    /// Adds the window at cell `i0` whose heights go from `zs` to `z_new`, its first cell
    /// at column offset `a0` (mod [`SLOTS`]) in its footprint row. `fields`: target,
    /// constraint, ROI weights, lambda.
    #[inline(always)]
    pub(crate) fn add(
        &mut self,
        z_new: &[f32; L],
        zs: &[f32; L],
        i0: usize,
        a0: usize,
        (target, constraint, roi, lambda): (&[f32], &[f32], &[f32], f32),
    ) {
        let ts = window::<L>(target, i0, 0.0);
        let cs = window::<L>(constraint, i0, NO_CONSTRAINT_MM);
        let ws = window::<L>(roi, i0, 0.0);
        let mut terms = [0f32; L];
        for j in 0..L {
            let changed = z_new[j] < zs[j];
            self.crossed[j] |= changed & (z_new[j] < cs[j]);
            let l = if changed { z_new[j] } else { Z_NONE };
            self.low[j] = if l < self.low[j] { l } else { self.low[j] };
            terms[j] = cost_delta(z_new[j], zs[j], ts[j], lambda) * ws[j];
        }
        // Into the partial sums by column offset (`SLOTS`); the lanes past the row's end
        // add exactly +0 (their height is unchanged), as skipped windows would.
        for j in 0..L {
            self.sums[(a0 + j) % SLOTS] += terms[j];
        }
    }

    /// The footprint's result.
    #[inline(always)]
    pub(crate) fn eval(&self) -> Eval {
        Eval {
            delta_sum_sq: reduce_slots(&self.sums),
            z_min_mm: self.low.iter().fold(Z_NONE, |a, &b| a.min(b)),
            feasible: (!self.crossed.iter().any(|&c| c)) as u32,
            _pad: 0,
        }
    }
}

/// Kernel `apply_shot`: cuts shot `s` into `z` in place (the same cell math as
/// [`evaluate_shot`], so a child surface rebuilt by applying its path equals, bit for bit,
/// the surface its evaluation saw). Returns the lowest new height ([`Z_NONE`] if none
/// changed). A cell outside the crater is written back unchanged (its new height is its
/// height, bit for bit), which keeps the row loop branch-free.
///
/// `slopes`: the [`surface_slopes`] the cut's incidence loss reads (only when
/// `m.incidence` is 1; pass `&[]` otherwise).
pub fn apply_shot(
    g: &GridInfo,
    m: &Model,
    z: &mut [f32],
    slopes: &[[f32; 4]],
    s: &KernelShot,
    z_lo: f32,
    z_hi: f32,
) -> f32 {
    apply_shot_with(copy::kernel_copy(), g, m, z, slopes, s, z_lo, z_hi)
}

/// [`apply_shot`] in copy `c` (the baseline where this CPU cannot run `c`).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn apply_shot_with(
    c: KernelCopy,
    g: &GridInfo,
    m: &Model,
    z: &mut [f32],
    slopes: &[[f32; 4]],
    s: &KernelShot,
    z_lo: f32,
    z_hi: f32,
) -> f32 {
    #[cfg(target_arch = "x86_64")]
    match c {
        KernelCopy::Avx512 if avx512() => {
            // SAFETY: `avx512()` found AVX-512 F/BW/DQ/VL, AVX2 and FMA on this CPU.
            return unsafe { with_avx512(|| apply_shot_in::<LANES_AVX512>(g, m, z, slopes, s, z_lo, z_hi)) };
        }
        KernelCopy::Avx2 if avx2() => {
            // SAFETY: `avx2()` found AVX2 and FMA on this CPU.
            return unsafe { with_avx2(|| apply_shot_in::<LANES_AVX2>(g, m, z, slopes, s, z_lo, z_hi)) };
        }
        _ => {}
    }
    let _ = c;
    apply_shot_in::<LANES>(g, m, z, slopes, s, z_lo, z_hi)
}

/// [`apply_shot`]'s body over windows of `L` cells.
#[inline(always)]
fn apply_shot_in<const L: usize>(
    g: &GridInfo,
    m: &Model,
    z: &mut [f32],
    slopes: &[[f32; 4]],
    s: &KernelShot,
    z_lo: f32,
    z_hi: f32,
) -> f32 {
    let Some(fp) = Footprint::new(g, s, z_lo, z_hi) else {
        return Z_NONE;
    };
    let m = &m.at_energy(s.energy_j);
    let mut low = [Z_NONE; L];
    let nx = g.nx as usize;
    for iy in fp.iy0..=fp.iy1 {
        let y = g.origin_y_mm + iy as f32 * g.spacing_mm;
        let Some((ix0, ix1)) = fp.row(g, y) else { continue };
        let mut ix = ix0 as usize;
        while ix <= ix1 as usize {
            let n = ix1 as usize + 1 - ix;
            let i0 = iy as usize * nx + ix;
            let zs = window::<L>(z, i0, 0.0);
            let Some(cut) = window_after_shot::<L>(g, m, s, ix, y, &zs, n, (slopes, i0)) else {
                ix += L;
                continue;
            };
            for j in 0..L {
                let l = if cut[j] < zs[j] { cut[j] } else { Z_NONE };
                low[j] = if l < low[j] { l } else { low[j] };
            }
            match z.get_mut(i0..i0 + L) {
                Some(w) => w.copy_from_slice(&cut),
                None => z[i0..i0 + n].copy_from_slice(&cut[..n]),
            }
            ix += L;
        }
    }
    low.iter().fold(Z_NONE, |a, &b| a.min(b))
}

/// Kernel `sum_cost`: the full-grid sum of squares `Σ_roi (u + lambda o)^2` in f64.
pub fn sum_cost(z: &[f32], target: &[f32], roi: &[f32], lambda: f32) -> f64 {
    z.iter()
        .zip(target)
        .zip(roi)
        .map(|((&z, &t), &w)| (cost_term(z, t, lambda) * w) as f64)
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::heightfield::Grid;

    fn setup() -> (GridInfo, Model, LtiParams) {
        let g = Grid::centered(81, 81, 0.05, [0.0, 0.0]);
        let p = LtiParams::default();
        ((&g).into(), (&p).into(), p)
    }

    #[test]
    fn vertical_shot_on_flat_surface_is_the_formula() {
        let (g, m, p) = setup();
        let mut z = vec![0.0f32; 81 * 81];
        let s = KernelShot::new(&p, [0.0, 0.0, 0.0], [0.0, 0.0], 7.93);
        apply_shot(&g, &m, &mut z, &[], &s, 0.0, 0.0);
        for (ix, iy) in [(40, 40), (45, 40), (40, 52), (50, 50), (54, 40)] {
            let x = g.origin_x_mm as f64 + ix as f64 * 0.05;
            let y = g.origin_y_mm as f64 + iy as f64 * 0.05;
            let want = -p.depth_mm((x * x + y * y).sqrt(), 7.93);
            let got = z[iy * 81 + ix] as f64;
            assert!((got - want).abs() < 2e-5, "cell ({ix},{iy}): {got} vs {want}");
        }
    }

    /// With an energy-dependent width the kernels cut `LtiParams::depth_mm` at each
    /// energy: a low-energy crater narrower, a high-energy one wider than at `E = e phi`,
    /// where the width is `sigma_mm` whatever the exponent.
    #[test]
    fn an_energy_dependent_width_is_cut_as_the_formula_says() {
        let (g, _, p0) = setup();
        let p = LtiParams { width_exp: 0.15, ..p0 };
        let m = Model::from(&p);
        for e in [2.1, p.phi_j * std::f64::consts::E, 10.5] {
            let mut z = vec![0.0f32; 81 * 81];
            let s = KernelShot::new(&p, [0.0, 0.0, 0.0], [0.0, 0.0], e as f32);
            apply_shot(&g, &m, &mut z, &[], &s, 0.0, 0.0);
            let mut cut = 0;
            for iy in 0..81 {
                for ix in 0..81 {
                    let x = g.origin_x_mm as f64 + ix as f64 * 0.05;
                    let y = g.origin_y_mm as f64 + iy as f64 * 0.05;
                    let want = -p.depth_mm((x * x + y * y).sqrt(), e);
                    let got = z[iy * 81 + ix] as f64;
                    assert!((got - want).abs() < 2e-5, "E {e}: cell ({ix},{iy}): {got} vs {want}");
                    cut += (got < 0.0) as usize;
                }
            }
            let r0 = p0.radius_mm(e);
            let r = p.radius_mm(e);
            let ratio = (e / p.phi_j).ln().powf(0.15);
            assert!((r / r0 - ratio).abs() < 1e-9, "E {e}: radius {r} vs {r0} x {ratio}");
            // The cut area follows the radius (within a ring of cells).
            let area = cut as f64 * 0.05 * 0.05;
            let disc = std::f64::consts::PI * r * r;
            assert!(
                (area - disc).abs() < 2.0 * std::f64::consts::PI * r * 0.05,
                "E {e}: area {area} vs {disc}"
            );
        }
        assert!(p.radius_mm(2.1) < 0.8 * p0.radius_mm(2.1));
        assert!(p.radius_mm(10.5) > 1.05 * p0.radius_mm(10.5));
    }

    #[test]
    fn tilted_shot_is_deeper_along_its_axis_than_a_vertical_one_is_wide() {
        let (g, m, p) = setup();
        let mut z = vec![0.0f32; 81 * 81];
        let tilt = 0.17f32;
        let s = KernelShot::new(&p, [0.0, 0.0, 0.0], [0.0, tilt], 7.93);
        apply_shot(&g, &m, &mut z, &[], &s, 0.0, 0.0);
        // Height drop at the aim = d(0) * cos(tilt).
        let c = z[40 * 81 + 40] as f64;
        assert!((c + p.depth_mm(0.0, 7.93) * (tilt as f64).cos()).abs() < 1e-5);
        // Footprint is stretched along x by 1/cos(tilt): a cell at x = 0.70 mm is cut,
        // although it lies beyond the vertical crater radius (0.693 mm at this energy).
        let r_vertical = p.radius_mm(7.93);
        assert!(r_vertical < 0.70 && 0.70 < r_vertical / (tilt as f64).cos());
        let ix = ((0.70 - g.origin_x_mm as f64) / 0.05).round() as usize;
        assert!(z[40 * 81 + ix] < 0.0);
    }

    /// The incidence loss: a vertical beam on a plane of slope 0.5 cuts each cell as the
    /// model does with the energy times `cos` of the incidence angle (`1/sqrt(1.25)`),
    /// divided by `cos` (recession along the normal); on a flat surface a vertical beam
    /// cuts as without the loss, and a tilted one as with `|v_z|` of its energy.
    #[test]
    fn the_incidence_loss_cuts_a_sloped_plane_with_the_projected_energy() {
        let (g, m, p) = setup();
        let on = m.with_incidence(true);
        let n = (g.nx * g.ny) as usize;
        let shot = KernelShot::new(&p, [0.0, 0.0, 0.0], [0.0, 0.0], 6.0);
        let (mut a, mut b) = (vec![0.0f32; n], vec![0.0f32; n]);
        apply_shot(&g, &on, &mut a, &surface_slopes(&g, &vec![0.0; n]), &shot, 0.0, 0.0);
        apply_shot(&g, &m, &mut b, &[], &shot, 0.0, 0.0);
        assert_eq!(a, b, "a vertical beam on a flat surface");
        assert!(a.iter().any(|&z| z < -0.5));
        let x = |i: usize| g.origin_x_mm + (i % g.nx as usize) as f32 * g.spacing_mm;
        let y = |i: usize| g.origin_y_mm + (i / g.nx as usize) as f32 * g.spacing_mm;
        let plane: Vec<f32> = (0..n).map(|i| 0.5 * x(i)).collect();
        let mut z = plane.clone();
        let mut scratch = Vec::new();
        apply_shot_sloped(&g, &on, &mut z, &shot, (-1.0, 1.0), &mut scratch);
        let cos = 1.0 / 1.25f32.sqrt();
        let slanted = KernelShot {
            energy_j: shot.energy_j * cos,
            ..shot
        };
        let mut cut = 0;
        for i in 0..n {
            let z0 = plane[i];
            let want = z0 + (cell_after_shot(&m, &slanted, x(i), y(i), z0, [0.0; 4]) - z0) / cos;
            assert!((z[i] - want).abs() < 1e-5, "cell {i}: {} vs {want}", z[i]);
            cut += usize::from(want < z0);
        }
        assert!(cut > 50, "{cut} cells cut");
        // A 0.17 rad tilt on the flat: the energy's |v_z| share, then |v_z| of the depth
        // along the beam over |v_z|: A (E cos t − φ) in height at the aim.
        let tilted = KernelShot::new(&p, [0.0, 0.0, 0.0], [0.0, 0.17], 6.0);
        let mut t = vec![0.0f32; n];
        apply_shot(&g, &on, &mut t, &surface_slopes(&g, &vec![0.0; n]), &tilted, 0.0, 0.0);
        let want = -p.a_mm_per_j * (6.0 * 0.17f64.cos() - p.phi_j);
        assert!(
            (t[40 * 81 + 40] as f64 - want).abs() < 1e-5,
            "{} vs {want}",
            t[40 * 81 + 40]
        );
    }
}

#[cfg(test)]
mod exactness {
    //! The footprint-local evaluation must equal a naive recomputation over the whole grid.
    use super::*;
    use crate::model::heightfield::Grid;
    use crate::model::scene;
    use crate::rng::rng_for;
    use rand::Rng as _;

    /// Naive reference: apply the crater to a full copy, checking every cell.
    #[allow(clippy::too_many_arguments)]
    fn naive(
        g: &GridInfo,
        m: &Model,
        parent: &[f32],
        target: &[f32],
        constraint: &[f32],
        roi: &[f32],
        slopes: &[[f32; 4]],
        s: &KernelShot,
        lambda: f32,
    ) -> (f64, bool, Vec<f32>) {
        let mut child = parent.to_vec();
        for iy in 0..g.ny as usize {
            for ix in 0..g.nx as usize {
                let i = iy * g.nx as usize + ix;
                let x = g.origin_x_mm + ix as f32 * g.spacing_mm;
                let y = g.origin_y_mm + iy as f32 * g.spacing_mm;
                child[i] = cell_after_shot(m, s, x, y, parent[i], slopes.get(i).copied().unwrap_or([0.0; 4]));
            }
        }
        let feasible = child
            .iter()
            .zip(parent)
            .zip(constraint)
            .all(|((&c, &p), &k)| c >= p || c >= k);
        (sum_cost(&child, target, roi, lambda), feasible, child)
    }

    #[test]
    fn footprint_local_cost_equals_full_grid_recomputation() {
        let grid = Grid::centered(72, 64, 0.1, [0.3, -0.2]);
        let g = GridInfo::from(&grid);
        let lti = crate::model::lti::LtiParams::default();
        let mut rng = rng_for(11, "exactness", 0);
        // A rough parent: uneven relief plus overlapping craters of random tilt.
        let mut parent = scene::uneven_surface(grid, 0.15, 0.8, &mut rng).z_mm;
        let m = Model::from(&lti);
        let [x0, y0, x1, y1] = grid.bounds_mm().map(|v| v as f32);
        for _ in 0..40 {
            let s = KernelShot::new(
                &lti,
                [rng.random_range(x0..x1), rng.random_range(y0..y1), 0.0],
                [rng.random_range(-0.17..0.17), rng.random_range(-0.17..0.17)],
                rng.random_range(2.0..11.0),
            );
            let (lo, hi) = parent
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &z| (a.min(z), b.max(z)));
            apply_shot(&g, &m, &mut parent, &[], &s, lo, hi);
        }
        let (lo, hi) = parent
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &z| (a.min(z), b.max(z)));
        let target: Vec<f32> = parent
            .iter()
            .enumerate()
            .map(|(i, &z)| if (i / 72) % 9 < 6 { z - 1.2 } else { z })
            .collect();
        let constraint: Vec<f32> = parent
            .iter()
            .enumerate()
            .map(|(i, &z)| if i % 72 > 50 { z - 0.6 } else { f32::NEG_INFINITY })
            .collect();
        let roi: Vec<f32> = (0..parent.len()).map(|i| if i % 72 > 3 { 1.0 } else { 0.0 }).collect();
        let parent_sum = sum_cost(&parent, &target, &roi, 2.0);
        let slopes = surface_slopes(&g, &parent);
        let (mut infeasible, mut tilted, mut edge, mut lessened) = (0, 0, 0, 0);
        for k in 0..3000 {
            // Every other candidate with the incidence loss.
            let m = m.with_incidence(k % 2 == 1);
            // Aim anywhere, including past the grid edges; tilts up to the 10° limit.
            let aim = [
                rng.random_range(x0 - 0.5..x1 + 0.5),
                rng.random_range(y0 - 0.5..y1 + 0.5),
            ];
            let z_aim = crate::model::heightfield::bilinear(&grid, &parent, aim[0], aim[1]);
            let tilt = if k % 4 == 0 {
                [0.0, 0.0]
            } else {
                [rng.random_range(-0.1745..0.1745), rng.random_range(-0.1745..0.1745)]
            };
            let s = KernelShot::new(&lti, [aim[0], aim[1], z_aim], tilt, rng.random_range(1.5..11.05));
            let fast = evaluate_shot(&g, &m, &parent, &target, &constraint, &roi, &slopes, &s, lo, hi, 2.0);
            let (child_sum, feasible, child) = naive(&g, &m, &parent, &target, &constraint, &roi, &slopes, &s, 2.0);
            if m.incidence != 0 {
                // The loss only lessens a cut, and on this relief it does.
                let plain = naive(
                    &g,
                    &m.with_incidence(false),
                    &parent,
                    &target,
                    &constraint,
                    &roi,
                    &[],
                    &s,
                    2.0,
                )
                .2;
                assert!(
                    child.iter().zip(&plain).all(|(a, b)| *a >= b - 1e-6),
                    "candidate {k}: deeper with incidence"
                );
                lessened += child.iter().zip(&plain).any(|(a, b)| a > b) as usize;
            }
            // The kernel sums the change in f32 (as the shader does): within f32 rounding
            // of the exact change, which a missed or extra footprint cell would exceed.
            let w = |z: f32, t: f32| {
                let e = z as f64 - t as f64;
                if e >= 0.0 {
                    e
                } else {
                    -2.0 * e
                }
            };
            let terms: Vec<f64> = (0..child.len())
                .map(|i| (w(child[i], target[i]).powi(2) - w(parent[i], target[i]).powi(2)) * roi[i] as f64)
                .collect();
            let exact: f64 = terms.iter().sum();
            let changed = (0..child.len()).filter(|&i| child[i] != parent[i]).count() as f64;
            let mass: f64 = (0..child.len())
                .filter(|&i| child[i] != parent[i])
                .map(|i| (w(child[i], target[i]).powi(2) + w(parent[i], target[i]).powi(2)) * roi[i] as f64)
                .sum();
            assert!((child_sum - parent_sum - exact).abs() <= 1e-6 * child_sum.max(1.0));
            // f32 terms and sequential f32 accumulation: within the classic bound
            // n·ε·Σ|terms| (ε = 2^-24). A missed cell also fails the bit-exact surface check.
            assert!(
                (fast.delta_sum_sq as f64 - exact).abs() <= (changed + 2.0) * 6e-8 * mass + 1e-7,
                "candidate {k}: {} vs {exact}",
                fast.delta_sum_sq
            );
            assert_eq!(fast.feasible == 1, feasible, "candidate {k}: feasibility");
            let changed_min = child
                .iter()
                .zip(&parent)
                .filter(|(c, p)| c < p)
                .map(|(c, _)| *c)
                .fold(Z_NONE, f32::min);
            assert_eq!(fast.z_min_mm, changed_min, "candidate {k}: lowest new height");
            // apply_shot rebuilds exactly the child the evaluation saw.
            let mut rebuilt = parent.clone();
            apply_shot(&g, &m, &mut rebuilt, &slopes, &s, lo, hi);
            assert_eq!(rebuilt, child, "candidate {k}: apply_shot");
            infeasible += (!feasible) as usize;
            tilted += (tilt != [0.0, 0.0]) as usize;
            edge += (aim[0] < x0 + 0.7 || aim[0] > x1 - 0.7 || aim[1] < y0 + 0.7 || aim[1] > y1 - 0.7) as usize;
        }
        // The sample really covered the cases it claims to.
        assert!(
            infeasible > 100 && tilted > 2000 && edge > 300 && lessened > 1000,
            "infeasible {infeasible}, tilted {tilted}, edge {edge}, lessened by incidence {lessened}"
        );
    }

    /// The AVX-512 and AVX2 copies and the baseline's 4- and 16-cell windows compute the
    /// same bits: the window width and the instruction set change no plan. Fails where an
    /// x86-64 CPU lacks AVX2 or AVX-512, so the check never passes vacuously
    /// (`RATS_NO_AVX2=1` / `RATS_NO_AVX512=1` let it compare the copies that run there).
    #[test]
    fn the_vector_copies_compute_the_same_bits_as_the_baseline() {
        let flag = |k: &str| std::env::var(k).as_deref() == Ok("1");
        #[cfg(target_arch = "x86_64")]
        {
            assert!(
                avx2() || flag("RATS_NO_AVX2"),
                "this CPU has no AVX2 + FMA, so the AVX2 copies cannot be checked here (RATS_NO_AVX2=1 checks the others)"
            );
            assert!(
                avx512() || flag("RATS_NO_AVX512"),
                "this CPU has no AVX-512 (F, BW, DQ, VL), so the AVX-512 copies cannot be checked here (RATS_NO_AVX512=1 checks the others)"
            );
        }
        let grid = Grid::centered(64, 60, 0.1, [0.0, 0.0]);
        let g = GridInfo::from(&grid);
        let mut rng = rng_for(5, "avx2-bits", 0);
        let parent0 = scene::uneven_surface(grid, 0.2, 0.6, &mut rng).z_mm;
        let target: Vec<f32> = parent0.iter().map(|z| z - 0.8).collect();
        let constraint: Vec<f32> = parent0
            .iter()
            .enumerate()
            .map(|(i, &z)| if i % 64 > 40 { z - 0.3 } else { NO_CONSTRAINT_MM })
            .collect();
        let roi: Vec<f32> = (0..parent0.len()).map(|i| ((i % 64) > 5) as u32 as f32).collect();
        let (lo, hi) = (-2.0, 0.5);
        let [x0, y0, x1, y1] = grid.bounds_mm().map(|v| v as f32);
        let (mut cut, mut infeasible, mut big) = (0, 0, 0);
        for (p, incidence, width_exp) in [
            (1.0f32, false, 0.0),
            (12.7, false, 0.0),
            (12.7, true, 0.0),
            (12.7, false, 0.13),
            (6.0, true, -0.2),
        ] {
            let lti = LtiParams {
                p: p as f64,
                width_exp,
                ..LtiParams::default()
            };
            let m = Model::from(&lti).with_incidence(incidence);
            let mut parent = parent0.clone();
            let mut slopes = surface_slopes(&g, &parent);
            for k in 0..1500 {
                let aim = [
                    rng.random_range(x0 - 0.5..x1 + 0.5),
                    rng.random_range(y0 - 0.5..y1 + 0.5),
                ];
                let tilt = [rng.random_range(-0.1745..0.1745), rng.random_range(-0.1745..0.1745)];
                let z = crate::model::heightfield::bilinear(&grid, &parent, aim[0], aim[1]);
                let s = KernelShot::new(&lti, [aim[0], aim[1], z], tilt, rng.random_range(1.5..11.0));
                macro_rules! eval {
                    ($l:expr) => {
                        evaluate_shot_in::<{ $l }>(
                            &g,
                            &m,
                            &parent,
                            &target,
                            &constraint,
                            &roi,
                            &slopes,
                            &s,
                            lo,
                            hi,
                            2.0,
                        )
                    };
                }
                let e = eval!(LANES);
                let mut copies = vec![
                    eval!(16),
                    evaluate_shot(&g, &m, &parent, &target, &constraint, &roi, &slopes, &s, lo, hi, 2.0),
                ];
                #[cfg(target_arch = "x86_64")]
                {
                    if avx2() {
                        // SAFETY: checked just above.
                        copies.push(unsafe { with_avx2(|| eval!(LANES_AVX2)) });
                    }
                    if avx512() && !incidence {
                        // SAFETY: checked just above.
                        copies.push(unsafe {
                            avx512::evaluate_shot_avx512(&g, &m, &parent, &target, &constraint, &roi, &s, lo, hi, 2.0)
                        });
                    }
                    if avx512() {
                        // SAFETY: checked just above.
                        copies.push(unsafe { with_avx512(|| eval!(LANES_AVX512)) });
                    }
                }
                for base in copies {
                    assert_eq!(
                        bytemuck::bytes_of(&e),
                        bytemuck::bytes_of(&base),
                        "P {p}, candidate {k}: {e:?} vs {base:?}"
                    );
                }
                let mut a = parent.clone();
                let low = apply_shot_in::<LANES>(&g, &m, &mut a, &slopes, &s, lo, hi);
                let mut applied = vec![];
                let mut b = parent.clone();
                applied.push((apply_shot(&g, &m, &mut b, &slopes, &s, lo, hi), b));
                #[cfg(target_arch = "x86_64")]
                {
                    if avx2() {
                        let mut b = parent.clone();
                        // SAFETY: checked just above.
                        let l =
                            unsafe { with_avx2(|| apply_shot_in::<LANES_AVX2>(&g, &m, &mut b, &slopes, &s, lo, hi)) };
                        applied.push((l, b));
                    }
                    if avx512() {
                        let mut b = parent.clone();
                        // SAFETY: checked just above.
                        let l = unsafe {
                            with_avx512(|| apply_shot_in::<LANES_AVX512>(&g, &m, &mut b, &slopes, &s, lo, hi))
                        };
                        applied.push((l, b));
                    }
                }
                for (l, b) in applied {
                    assert_eq!(low.to_bits(), l.to_bits());
                    assert!(
                        a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
                        "P {p}, candidate {k}: apply_shot"
                    );
                }
                cut += e.cuts() as usize;
                infeasible += (e.feasible == 0) as usize;
                // Footprints of more 16-cell windows than the AVX-512 copy gathers at once
                // (its `BLOCK`, 32), so its blocks also run part-way through a footprint.
                let windows = Footprint::new(&g, &s, lo, hi).map_or(0, |fp| {
                    let rows = (fp.iy0..=fp.iy1).filter_map(|iy| fp.row(&g, g.origin_y_mm + iy as f32 * g.spacing_mm));
                    rows.map(|(a, b)| (b - a) as usize / 16 + 1).sum::<usize>()
                });
                big += (windows > 32) as usize;
                if k % 50 == 0 {
                    parent = a; // the surface gains relief as the test goes
                    slopes = surface_slopes(&g, &parent);
                }
            }
        }
        assert!(
            cut > 1500 && infeasible > 100 && big > 50,
            "cut {cut}, infeasible {infeasible}, footprints over 32 windows {big}"
        );
    }
}
