//! How the plant cuts one shot into the true heightfield — its own code, not the planner's
//! kernel (`kernels::apply_shot`).
//!
//! A surface point `q` at beam-radial offset `w` is ablated to depth `d(q)` along the beam
//! direction `v` (SPEC §2): it moves to `q + d v`. With `tilt_shift` the point lands
//! `d · (v_x, v_y)` away from its column; the new height of column `p` is that of the
//! original points landing on it: the roots `s` of `s = |v_xy| d(p - s u)` (`u` the unit
//! lateral direction of `v`), found by a scan over `[0, |v_xy| d_max]` and bisection; where
//! several land (steep walls), the highest, and never above the column's old height
//! (ablation removes material). Without it `q = p`, as the planner's model has it. A
//! heightfield holds one height per column, so material a tilted shot removes beneath an
//! overhanging rim is not represented: the column keeps its top, as an OCT would see it.
//!
//! With `incidence`, the energy reaching a surface element is the beam's times
//! `|v · n|` (`n` its unit normal): the fluence per unit *surface* area of a beam that
//! crosses the element at that angle.
//!
//! **`normal_recession` (the default).** Steady-state ablation removes material along the
//! element's normal, `d_n = A S (E |v·n| − φ)` (`S` the crater's profile). Moving every
//! point of a locally planar surface by `d_n` along `n` gives the same plane as moving it
//! by `d_n / |v·n|` along the beam, so the cut along the beam is
//! `A S (E − φ / |v·n|)`: a vertical beam on a slope of angle θ lowers the heightfield by
//! `A S (E − φ / cos θ)`, not `A S (E cos θ − φ)` — on a slope only the threshold's share
//! is lost. The slope is the surface's own at the grid's resolution (one cell, the scan's
//! lateral sampling): a wall does not tilt the floor beside it. One-sided differences are
//! chosen per axis as the upwind (Godunov) scheme of the receding front chooses them: at a
//! valley (backward slope below forward) the side that cuts less — a pit's bottom recedes
//! no faster than its walls allow, so near-threshold shots do not drill one-cell pits —
//! and at a ridge the slope in between that cuts most (the one facing the beam, if the
//! ridge spans it). This is the level-set scheme for a front moving along its normal
//! (Osher & Sethian 1988), taken dimension by dimension.
//!
//! **`cos_fluence` (earlier, kept for comparison).** The height falls by
//! `A S (E |v·n| − φ)` along the beam, `n` from central differences of the surface before
//! the shot over ±[`INCIDENCE_SCALE_MM`].

use super::crater::CraterShape;
use super::params::IncidenceLaw;
use crate::model::heightfield::Heightfield;

/// One shot as it reaches the tissue.
#[derive(Clone, Copy, Debug)]
pub struct Beam {
    /// A point on the beam axis (mm): the aim.
    pub aim_mm: [f64; 3],
    /// Unit direction into the tissue (`v_z < 0`).
    pub dir: [f64; 3],
    /// Energy of the beam (J), after every energy effect.
    pub energy_j: f64,
    /// Depth multiplier (heat build-up).
    pub depth_gain: f64,
}

/// Which geometric effects apply.
#[derive(Clone, Copy, Debug)]
pub struct CutEffects {
    /// Lateral shift of the ablated surface along a tilted beam.
    pub tilt_shift: bool,
    /// Energy falling with the cosine of the incidence angle.
    pub incidence: bool,
    /// How the incidence cuts.
    pub law: IncidenceLaw,
}

/// `cos_fluence` only: half-width (mm) of the central differences that give a surface
/// element's normal for the incidence loss: the radius of the 0.9 mm spot (SPEC §3). The heat of a 1.5 s
/// exposure spreads over the thermal diffusion length `sqrt(4 α t)` ≈ 0.9 mm (soft tissue,
/// α ≈ 1.4e-7 m²/s), so a feature much narrower than the spot neither gains nor loses
/// energy by its own walls. Differences over one grid cell made one-cell pits drill
/// themselves near threshold, where the cut is most sensitive to the incidence: a pit's
/// bottom read flat and took the full energy while its walls took less (60 shots at 21–32 %
/// duty left pits 0.67 mm below all eight neighbours;
/// `plant::tests::incidence_does_not_drill_one_cell_pits`).
pub const INCIDENCE_SCALE_MM: f64 = 0.45;

/// Steps of the root scan along the shift direction (then 20 bisections per root).
const SHIFT_SCAN_STEPS: usize = 12;

/// Cuts `beam` with crater `shape` into `surface`; returns the cells whose height fell.
pub fn cut(surface: &mut Heightfield, beam: &Beam, shape: &CraterShape, fx: CutEffects) -> usize {
    let e = beam.energy_j;
    let reach = shape.reach_mm(e);
    if reach <= 0.0 || beam.depth_gain <= 0.0 {
        return 0;
    }
    let v = beam.dir;
    let vz = v[2].min(-1e-3);
    let lat = (v[0] * v[0] + v[1] * v[1]).sqrt();
    let d_max = shape.max_depth_mm(e) * beam.depth_gain;
    let shift_max = if fx.tilt_shift { lat * d_max } else { 0.0 };
    let g = surface.grid;
    let before = surface.clone();
    let (lo, hi) = before.min_max();
    // The axis crosses heights lo and hi at these lateral points; every cut cell is within
    // reach / |v_z| (+ the shift) of the segment between them.
    let at = |z: f64| {
        let t = (z - beam.aim_mm[2]) / vz;
        [beam.aim_mm[0] + t * v[0], beam.aim_mm[1] + t * v[1]]
    };
    let (a, b) = (at(lo as f64), at(hi as f64));
    let pad = reach / -vz + shift_max + g.spacing_mm;
    let to_ix = |x: f64| ((x - g.origin_mm[0]) / g.spacing_mm).clamp(0.0, g.nx as f64 - 1.0);
    let to_iy = |y: f64| ((y - g.origin_mm[1]) / g.spacing_mm).clamp(0.0, g.ny as f64 - 1.0);
    let (ix0, ix1) = (
        to_ix(a[0].min(b[0]) - pad).ceil() as usize,
        to_ix(a[0].max(b[0]) + pad).floor() as usize,
    );
    let (iy0, iy1) = (
        to_iy(a[1].min(b[1]) - pad).ceil() as usize,
        to_iy(a[1].max(b[1]) + pad).floor() as usize,
    );
    // The beam's cross-section frame: e1 ⟂ v in the x-z plane, e2 = v × e1.
    let e1 = {
        let d = v[0];
        let w = [1.0 - d * v[0], -d * v[1], -d * v[2]];
        let n = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
        [w[0] / n, w[1] / n, w[2] / n]
    };
    let e2 = [
        v[1] * e1[2] - v[2] * e1[1],
        v[2] * e1[0] - v[0] * e1[2],
        v[0] * e1[1] - v[1] * e1[0],
    ];
    let hn = INCIDENCE_SCALE_MM.max(g.spacing_mm);
    let h1 = g.spacing_mm;
    let sample = |x: f64, y: f64| before.sample(x, y) as f64;
    // The beam-facing slope per axis (where n is along -v) and the upwind slope.
    let facing = [v[0] / -vz, v[1] / -vz];
    let upwind = |back: f64, fwd: f64, star: f64| {
        if back <= fwd {
            // Valley: the endpoint farther from the beam-facing slope (cuts less).
            if (back - star).abs() >= (fwd - star).abs() {
                back
            } else {
                fwd
            }
        } else {
            // Ridge: the slope in [fwd, back] nearest the beam-facing one (cuts most).
            star.clamp(fwd, back)
        }
    };
    // Depth along the beam of the original surface point above (x, y), at height z.
    let depth_at = |x: f64, y: f64, z: f64| {
        let w = [x - beam.aim_mm[0], y - beam.aim_mm[1], z - beam.aim_mm[2]];
        let ca = w[0] * e1[0] + w[1] * e1[1] + w[2] * e1[2];
        let cb = w[0] * e2[0] + w[1] * e2[1] + w[2] * e2[2];
        if ca * ca + cb * cb >= reach * reach {
            return 0.0;
        }
        let (gx, gy) = match (fx.incidence, fx.law) {
            (false, _) => return shape.depth_mm(ca, cb, e, e) * beam.depth_gain,
            (true, IncidenceLaw::CosFluence) => (
                (sample(x + hn, y) - sample(x - hn, y)) / (2.0 * hn),
                (sample(x, y + hn) - sample(x, y - hn)) / (2.0 * hn),
            ),
            (true, IncidenceLaw::NormalRecession) => {
                let c = sample(x, y);
                (
                    upwind((c - sample(x - h1, y)) / h1, (sample(x + h1, y) - c) / h1, facing[0]),
                    upwind((c - sample(x, y - h1)) / h1, (sample(x, y + h1) - c) / h1, facing[1]),
                )
            }
        };
        let cos_i = ((-v[0] * gx - v[1] * gy + v[2]) / (1.0 + gx * gx + gy * gy).sqrt()).abs();
        match fx.law {
            IncidenceLaw::CosFluence => shape.depth_mm(ca, cb, e, e * cos_i) * beam.depth_gain,
            // Along the normal d_n; along the beam d_n / |v·n| (bounded: d_n is 0 unless
            // E |v·n| > φ, so the quotient is below A S E).
            IncidenceLaw::NormalRecession => shape.depth_mm(ca, cb, e, e * cos_i) / cos_i.max(1e-6) * beam.depth_gain,
        }
    };
    let mut changed = 0;
    for iy in iy0..=iy1.max(iy0) {
        for ix in ix0..=ix1.max(ix0) {
            if ix >= g.nx || iy >= g.ny {
                continue;
            }
            let (x, y) = (g.x_mm(ix), g.y_mm(iy));
            let i = g.index(ix, iy);
            let old = before.z_mm[i] as f64;
            let new = if shift_max <= 0.0 || lat <= 1e-9 {
                old + depth_at(x, y, old) * vz
            } else {
                let u = [v[0] / lat, v[1] / lat];
                // Height after the shot of the original point at lateral shift s back along u.
                let origin = |s: f64| (x - s * u[0], y - s * u[1]);
                let f = |s: f64| {
                    let (qx, qy) = origin(s);
                    lat * depth_at(qx, qy, sample(qx, qy)) - s
                };
                let landed = |s: f64| {
                    let (qx, qy) = origin(s);
                    let zq = sample(qx, qy);
                    zq + depth_at(qx, qy, zq) * vz
                };
                let mut best = f64::NEG_INFINITY;
                let step = shift_max / SHIFT_SCAN_STEPS as f64;
                let mut s0 = 0.0;
                let mut f0 = f(0.0);
                if f0 <= 0.0 {
                    best = landed(0.0);
                }
                for k in 1..=SHIFT_SCAN_STEPS + 1 {
                    let s1 = k as f64 * step;
                    let f1 = f(s1);
                    if f0 > 0.0 && f1 <= 0.0 {
                        let (mut l, mut r) = (s0, s1);
                        for _ in 0..20 {
                            let m = 0.5 * (l + r);
                            if f(m) > 0.0 {
                                l = m
                            } else {
                                r = m
                            }
                        }
                        best = best.max(landed(0.5 * (l + r)));
                    }
                    (s0, f0) = (s1, f1);
                }
                if best.is_finite() {
                    best
                } else {
                    old
                }
            };
            if new < old {
                surface.z_mm[i] = new as f32;
                changed += 1;
            }
        }
    }
    changed
}
