//! Whether a shot can cross the constraint at all, without evaluating its crater: a cheap
//! test that lets a robust sample whose only role is feasibility skip
//! [`super::evaluate_shot`] when no constrained cell it can reach lies within a crater's
//! depth of its constraint.
//!
//! A cell's height drop under shot `s` is at most the flat core's depth `A (E − φ) |v_z|`:
//! the profile is at most 1, and the incidence loss only lowers it (a cell receives
//! `E c`, `c ≤ 1`, and drops `A (E c S − φ) |v_z| / c = A (E S − φ / c) |v_z|`,
//! [`super::cell_depth`]). A cell outside the crater (`r² ≥ r_max²`) does not move. So a
//! constrained cell whose clearance `z − c` exceeds that depth, or that lies outside the
//! crater, cannot end below its constraint; [`may_cross`] is false when every constrained
//! cell of the footprint is such a cell, and the shot's evaluation is then feasible, bit for
//! bit what [`super::evaluate_shot`] says (`clearance::tests`).

use super::{column_x, radial2, Footprint, GridInfo, KernelShot, Model, NO_CONSTRAINT_MM};

/// Relative and absolute slack on the depth bound (mm): the kernels' f32 rounding of the
/// depth and of `z − d` is far below both.
const SLACK_REL: f32 = 1e-3;
const SLACK_MM: f32 = 1e-5;

/// The cells shot `s` can reach (its footprint and that footprint's column range) and the
/// most any cell can drop under it, with slack; `None` when it reaches none.
fn reach(g: &GridInfo, m: &Model, s: &KernelShot, z_lo: f32, z_hi: f32) -> Option<(Footprint, (u32, u32), f32)> {
    let fp = Footprint::new(g, s, z_lo, z_hi)?;
    let (x0, x1) = fp.columns(g);
    let depth = m.a_mm_per_j * (s.energy_j - m.phi_j).max(0.0) * s.dir[2].abs();
    (x0 <= x1).then_some((fp, (x0, x1), depth * (1.0 + SLACK_REL) + SLACK_MM))
}

/// Whether shot `s` under model `m` may leave a constrained cell of `parent` below its
/// `constraint` (on a surface whose heights lie in `[z_lo, z_hi]`, as for
/// [`super::evaluate_shot`]). `false` means it cannot: its evaluation is feasible.
// The negated comparisons are the point: a NaN height or radius counts as close.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
pub fn may_cross(
    g: &GridInfo,
    m: &Model,
    parent: &[f32],
    constraint: &[f32],
    s: &KernelShot,
    z_lo: f32,
    z_hi: f32,
) -> bool {
    let Some((fp, (x0, x1), bound)) = reach(g, m, s, z_lo, z_hi) else {
        return false;
    };
    let nx = g.nx as usize;
    for iy in fp.iy0..=fp.iy1 {
        let y = g.origin_y_mm + iy as f32 * g.spacing_mm;
        let row = iy as usize * nx;
        let (cs, zs) = (
            &constraint[row + x0 as usize..=row + x1 as usize],
            &parent[row + x0 as usize..=row + x1 as usize],
        );
        // The whole row, then one test (no exit inside the row, so the loop vectorises).
        let mut close = false;
        for (j, (&c, &z)) in cs.iter().zip(zs).enumerate() {
            let x = column_x(g, x0 as i32 + j as i32);
            // `!(z - c > bound)`: a NaN height counts as close (the evaluation decides).
            close |= (c > NO_CONSTRAINT_MM) & !(z - c > bound) & !(radial2(s, x, y, z) >= s.r_max2);
        }
        if close {
            return true;
        }
    }
    false
}

/// Whether shot `s` under model `m` leaves a constrained cell of `parent` below its
/// `constraint`: exactly `evaluate_shot(..).feasible == 0` (`clearance::tests`), without
/// the cost. Only the cells [`may_cross`]'s bounds leave open are cut, each by
/// [`super::cell_after_shot`], the cell math every copy of the kernels computes bit for
/// bit (`kernels::exactness`). `slopes`: as for [`super::evaluate_shot`].
// `!(c > NO_CONSTRAINT_MM)`: a NaN constraint is no constraint, as in the kernels.
#[allow(clippy::too_many_arguments, clippy::neg_cmp_op_on_partial_ord)]
pub fn crosses(
    g: &GridInfo,
    m: &Model,
    parent: &[f32],
    constraint: &[f32],
    slopes: &[[f32; 4]],
    s: &KernelShot,
    z_lo: f32,
    z_hi: f32,
) -> bool {
    // The vectorised pass first: most samples end there.
    if !may_cross(g, m, parent, constraint, s, z_lo, z_hi) {
        return false;
    }
    let Some((fp, (x0, x1), bound)) = reach(g, m, s, z_lo, z_hi) else {
        return false;
    };
    let nx = g.nx as usize;
    for iy in fp.iy0..=fp.iy1 {
        let y = g.origin_y_mm + iy as f32 * g.spacing_mm;
        for ix in x0..=x1 {
            let i = iy as usize * nx + ix as usize;
            let (c, z) = (constraint[i], parent[i]);
            if !(c > NO_CONSTRAINT_MM) || z - c > bound {
                continue;
            }
            let slope = if m.incidence != 0 { slopes[i] } else { [0.0; 4] };
            let z_new = super::cell_after_shot(m, s, column_x(g, ix as i32), y, z, slope);
            if z_new < z && z_new < c {
                return true;
            }
        }
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::heightfield::Grid;
    use crate::model::kernels::{evaluate_shot, perturb, Robustness};
    use crate::model::lti::LtiParams;
    use crate::rng::rng_for;
    use rand::Rng as _;

    /// On sloped, constrained surfaces, with and without the incidence loss and the
    /// energy-dependent width, under robust samples of every spread: wherever `may_cross`
    /// says no, the full evaluation is feasible (and it does say no often); `crosses` is
    /// exactly the evaluation's infeasibility.
    #[test]
    fn a_shot_that_cannot_cross_evaluates_feasible() {
        let grid = Grid::centered(61, 61, 0.05, [0.0, 0.0]);
        let g = GridInfo::from(&grid);
        let mut rng = rng_for(7, "clearance", 0);
        let n = grid.len();
        let (mut skipped, mut infeasible, mut checked) = (0, 0, 0);
        for case in 0..6 {
            let lti = LtiParams {
                width_exp: if case % 3 == 2 { 0.3 } else { 0.0 },
                ..LtiParams::default()
            };
            let model = Model::from(&lti).with_incidence(case % 2 == 1);
            // A bowl with ripples; the constraint a random depth below it, on part of the grid.
            let z: Vec<f32> = (0..n)
                .map(|i| {
                    let (x, y) = (grid.x_mm(i % grid.nx), grid.y_mm(i / grid.nx));
                    (-0.3 * (1.0 - (x * x + y * y) / 4.0).max(0.0) + 0.05 * (7.0 * x).sin() * (5.0 * y).cos()) as f32
                })
                .collect();
            let c: Vec<f32> = (0..n)
                .map(|i| {
                    if rng.random_bool(0.6) {
                        z[i] - rng.random_range(0.0..1.2f32)
                    } else {
                        NO_CONSTRAINT_MM
                    }
                })
                .collect();
            let slopes = crate::model::kernels::surface_slopes(&g, &z);
            let (lo, hi) = z.iter().fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
            let zeros = vec![0f32; n];
            let robust = Robustness {
                samples: 16,
                inflation: 1.5,
                lateral_sd_mm: 0.05,
                ring_mm: 0.1,
                ring_sd_mm: 0.02,
                energy_sd_rel: 0.15,
                a_sd_rel: 0.1,
                sigma_sd_rel: 0.1,
                p_sd: 2.0,
                ..Robustness::nominal()
            };
            for _ in 0..400 {
                let aim = [rng.random_range(-1.6..1.6f32), rng.random_range(-1.6..1.6f32), 0.0];
                let tilt = [rng.random_range(-0.17..0.17f32), rng.random_range(-0.17..0.17f32)];
                let e = rng.random_range(1.5..5.5f32);
                let shot = KernelShot::new(&lti, aim, tilt, e);
                for k in 0..4u32 {
                    let (s, m) = perturb(&model, &shot, &robust, rng.random(), k);
                    let eval = evaluate_shot(&g, &m, &z, &zeros, &c, &zeros, &slopes, &s, lo, hi, 3.0);
                    checked += 1;
                    if !may_cross(&g, &m, &z, &c, &s, lo, hi) {
                        skipped += 1;
                        assert_eq!(eval.feasible, 1, "case {case} shot {s:?}");
                    }
                    assert_eq!(
                        crosses(&g, &m, &z, &c, &slopes, &s, lo, hi),
                        eval.feasible == 0,
                        "case {case} shot {s:?}"
                    );
                    infeasible += (eval.feasible == 0) as u32;
                }
            }
        }
        // Both verdicts occur, so the check is not vacuous either way.
        assert!(
            skipped > checked / 10 && infeasible > checked / 10,
            "{skipped} skipped, {infeasible} infeasible of {checked}"
        );
    }
}
