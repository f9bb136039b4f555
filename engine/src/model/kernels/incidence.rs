//! The incidence loss of the planner's crater model (SPEC §3): a surface element on a
//! slope receives the beam's energy times `|v · n|` and recedes along its normal. The
//! normal comes from the cell's one-sided slopes ([`surface_slopes`]), chosen upwind per
//! beam ([`upwind`]) as the plant's `normal_recession` law chooses them. The cell loops
//! of [`super::evaluate_shot`] and [`super::apply_shot`] call these; WGSL twins in
//! `shaders/common.wgsl`.

use super::{apply_shot, crater_depth, Footprint, GridInfo, KernelShot, Model, Z_NONE};

/// Smallest `|v · n|` the incidence loss divides by (a surface element seen edge-on).
/// WGSL twin: `INCIDENCE_COS_MIN` in `common.wgsl`.
pub const INCIDENCE_COS_MIN: f32 = 1.0e-3;

/// The one-sided slopes of surface `z` at every cell, `[(z − z_left)/h, (z_right − z)/h,
/// (z − z_down)/h, (z_up − z)/h]` (0 for a side past the grid's edge): what
/// [`incidence_cos`] chooses each cell's normal from. The kernels take them from the
/// surface a tree grows from (its root, the last scan's belief) and keep them for the
/// whole tree: a child's own new walls are not seen (the same approximation the loop's
/// self-calibration fits with, step by step).
pub fn surface_slopes(g: &GridInfo, z: &[f32]) -> Vec<[f32; 4]> {
    (0..z.len()).map(|i| cell_slopes(g, z, i)).collect()
}

/// [`surface_slopes`] of cell `i`.
#[inline(always)]
fn cell_slopes(g: &GridInfo, z: &[f32], i: usize) -> [f32; 4] {
    let (nx, ny, h) = (g.nx as usize, g.ny as usize, g.spacing_mm);
    let (ix, iy) = (i % nx, i / nx);
    let c = z[i];
    [
        if ix > 0 { (c - z[i - 1]) / h } else { 0.0 },
        if ix + 1 < nx { (z[i + 1] - c) / h } else { 0.0 },
        if iy > 0 { (c - z[i - nx]) / h } else { 0.0 },
        if iy + 1 < ny { (z[i + nx] - c) / h } else { 0.0 },
    ]
}

/// The beam-facing slope per axis of beam direction `dir` (the slope whose normal points
/// back along the beam). WGSL twin: `facing`.
#[inline(always)]
pub fn facing(dir: [f32; 3]) -> [f32; 2] {
    let vz = -dir[2].min(-1.0e-3);
    [dir[0] / vz, dir[1] / vz]
}

/// The upwind choice between a cell's backward and forward slope, as a receding front
/// chooses it (the plant's `normal_recession` law, SPEC §3): at a valley (`back <= fwd`)
/// the side farther from the beam-facing slope `star` (it cuts less), at a ridge the slope
/// in between nearest `star` (it cuts most). WGSL twin: `upwind`.
#[inline(always)]
pub fn upwind(back: f32, fwd: f32, star: f32) -> f32 {
    let valley = if (back - star).abs() >= (fwd - star).abs() {
        back
    } else {
        fwd
    };
    let ridge = star.max(fwd).min(back);
    if back <= fwd {
        valley
    } else {
        ridge
    }
}

/// `|v · n|` of beam direction `dir` on a cell of slopes `sl` ([`surface_slopes`]), in
/// `[INCIDENCE_COS_MIN, 1]`. WGSL twin: `incidence_cos`.
#[inline(always)]
pub fn incidence_cos(sl: [f32; 4], dir: [f32; 3], star: [f32; 2]) -> f32 {
    let gx = upwind(sl[0], sl[1], star[0]);
    let gy = upwind(sl[2], sl[3], star[1]);
    let dot = (-dir[0] * gx - dir[1] * gy + dir[2]) / (1.0 + gx * gx + gy * gy).sqrt();
    // A dot product of unit vectors, clamped to 1 against rounding: the loss never deepens
    // a cut (so the footprint's radius still bounds it).
    dot.abs().clamp(INCIDENCE_COS_MIN, 1.0)
}

/// The height drop of a cell at squared beam-radial distance `r2` under the incidence
/// loss: the element receives `E c` (`c = |v · n|`), recedes `A (E c S − φ)` along its
/// normal, which along the beam is that over `c`, and the height drops by the beam's
/// `|v_z|` of it (the lateral shift ignored, as without incidence). WGSL twin: `cell_depth`.
#[inline(always)]
pub fn cell_depth(m: &Model, r2: f32, energy_j: f32, vz: f32, c: f32) -> f32 {
    crater_depth(m, r2, energy_j * c) * vz / c
}

/// [`apply_shot`] with the slopes of `z` itself, as the surface stands before this shot
/// (the loop's belief, its self-calibration and its step check cut shot by shot; a tree
/// keeps its root's slopes). `scratch` holds the slopes between calls: only the rows the
/// shot's footprint covers are recomputed. Without the incidence loss, [`apply_shot`].
pub fn apply_shot_sloped(
    g: &GridInfo,
    m: &Model,
    z: &mut [f32],
    s: &KernelShot,
    (z_lo, z_hi): (f32, f32),
    scratch: &mut Vec<[f32; 4]>,
) -> f32 {
    if m.incidence == 0 {
        return apply_shot(g, m, z, &[], s, z_lo, z_hi);
    }
    let Some(fp) = Footprint::new(g, s, z_lo, z_hi) else {
        return Z_NONE;
    };
    scratch.resize(z.len(), [0.0; 4]);
    let (nx, ny) = (g.nx as usize, g.ny as usize);
    for iy in fp.iy0 as usize..=(fp.iy1 as usize).min(ny.saturating_sub(1)) {
        for i in iy * nx..(iy + 1) * nx {
            scratch[i] = cell_slopes(g, z, i);
        }
    }
    apply_shot(g, m, z, scratch, s, z_lo, z_hi)
}
