//! The worst-case allowance (`[constraint] plant_allowance`; unset, on wherever the
//! planner has not learned the rig: open-loop plans, feedforward, a loop without
//! self-calibration or robust samples, and every loop before its first calibrated rescan):
//! the planner predicts with the nominal model, the rig does not, so the planner is given
//! a constraint made safe against the worst case of its rig model (`[rig_model]`, never
//! the plant's own settings).

use crate::model::heightfield::Grid;
use crate::model::lti::Laser;
use crate::model::rig_model::RigModel;
use crate::see::oct;

/// The constraint the planner must respect so that the rig, not only the nominal model,
/// stays above `constraint` (SPEC §5's "never allowed"), from the planner's current
/// `surface` (a scan), under the rig model `rig`:
/// - **Lateral**: a shot lands off by the calibration error (magnitude `N(m_p, sd_p)`) and
///   the per-shot jitter, on a scan repositioned by `N(m_r, sd_r)`, and a crater with a
///   wider sigma reaches further (sd `sd_σ / σ` of the model's radius at `e_max`). The
///   independent spreads add in quadrature: the constraint is grey-dilated by
///   `m_p + m_r + 3 √(sd_p² + jitter² + sd_r² + (sd_σ/σ · radius)²)`; a tilted beam moves
///   the ablated surface by up to `tan(10°)` times the tissue above the constraint (the
///   largest such height on the grid).
/// - **Depth**: the rig cuts `(1 + δ)` times the nominal depth at worst,
///   `δ = 3 √((sd_A/A)² + (sd_E/(E − φ))²) + heat + drift` (the energy noise's worst duty
///   cycle; heat build-up and power drift at their stated bounds). Cutting nominally down
///   to `c'` from the scanned `z` keeps a `(1+δ)`-deep cut above `c` when
///   `c' = c + δ/(1+δ)·(z − c)`; recomputed from every new scan, the allowance shrinks as
///   the surface nears `c`.
/// - **Uncalibrated energy**: until the loop has measured the delivered energy
///   (`calibrated` false: feedforward, an open-loop plan, a loop before its first
///   calibrated rescan), it may be off by `u` (`uncalibrated_energy_error`). A shot of
///   energy `E` then cuts `A (E (1 + u) − φ)`: its nominal depth times `1 + u` plus `u A φ`
///   — near threshold a 25 % stronger beam cuts 5× the modelled depth. The deepest nominal
///   cut from `z` whose worst case stays above `c` is `(z − c − u A φ) / (1 + δ + u)`
///   (none where that is negative), and `c'` sits that far below `z`. (The loop's robust
///   samples also spread the energy by `u` until then, which covers shots that stack.)
/// - **Scan**: not here — the loop raises every planning constraint by the scan's own
///   error (`world::Scan::below_mm`).
///
/// An exact rig model ([`RigModel::exact`]) gives `constraint` unchanged. `-inf` stays
/// `-inf`.
pub fn worst_case_constraint(
    grid: &Grid,
    constraint: &[f32],
    surface: &[f32],
    rig: &RigModel,
    laser: &Laser,
    calibrated: bool,
) -> Vec<f32> {
    let lti = &laser.lti;
    let e = lti.e_max_j.max(lti.phi_j * 1.0001);
    let model_reach = lti.radius_mm(e);
    let var_lat = rig.pointing_mm[1].powi(2)
        + rig.pointing_jitter_mm.powi(2)
        + rig.reposition_mm[1].powi(2)
        + if lti.sigma_mm > 0.0 {
            (rig.shape_sd[1] / lti.sigma_mm * model_reach).powi(2)
        } else {
            0.0
        };
    let var_depth = if lti.a_mm_per_j > 0.0 {
        (rig.shape_sd[0] / lti.a_mm_per_j).powi(2)
    } else {
        0.0
    } + rig.shot_depth_noise_rel(laser).powi(2);
    let tilt_extra = if rig.tilt_shift {
        let above = constraint
            .iter()
            .zip(surface)
            .filter(|(c, _)| c.is_finite())
            .map(|(c, z)| (z - c).max(0.0) as f64)
            .fold(0.0, f64::max);
        10f64.to_radians().tan() * above
    } else {
        0.0
    };
    let r_lat = rig.pointing_mm[0] + rig.reposition_mm[0] + 3.0 * var_lat.sqrt() + tilt_extra;
    let delta = 3.0 * var_depth.sqrt() + rig.heat_depth_max + rig.drift_max_pct / 100.0;
    let grown = oct::segment::dilate(grid, constraint, r_lat);
    // Uncalibrated energy: a shot of energy E at (1 + u) E cuts A (E (1 + u) − φ), its
    // nominal depth times (1 + u) plus u A φ.
    let u = if calibrated { 0.0 } else { rig.uncalibrated_energy_error };
    let floor_mm = u * lti.a_mm_per_j * lti.phi_j;
    grown
        .iter()
        .zip(surface)
        .map(|(&c, &z)| {
            if c.is_finite() {
                let above = (z as f64 - c as f64).max(0.0);
                // The deepest nominal cut from z whose worst case stays above c.
                let nominal = (above - floor_mm).max(0.0) / (1.0 + delta + u);
                (c as f64 + (above - nominal)) as f32
            } else {
                c
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::test_scenario;

    #[test]
    fn worst_case_constraint_is_identity_for_an_exact_rig_and_covers_the_rig_model_otherwise() {
        let g = crate::model::heightfield::Grid::centered(21, 21, 0.1, [0.0, 0.0]);
        let mut c = vec![f32::NEG_INFINITY; g.len()];
        c[g.index(10, 10)] = -0.5;
        let z = vec![0.0f32; g.len()];
        let laser = test_scenario("").laser();
        assert_eq!(worst_case_constraint(&g, &c, &z, &RigModel::exact(), &laser, false), c);
        let w = worst_case_constraint(&g, &c, &z, &RigModel::default(), &laser, true);
        // Raised at the structure by δ/(1+δ) of the 0.5 mm above it.
        let up = w[g.index(10, 10)] + 0.5;
        assert!(up > 0.05 && up < 0.5, "{up}");
        // Grown by the pointing (0.161 mm) and repositioning (0.071 mm) means at least.
        assert!(w[g.index(12, 10)].is_finite() && w[g.index(10, 12)].is_finite());
        assert!(w[g.index(18, 10)] == f32::NEG_INFINITY, "but not unboundedly");
        // Wider stated bounds, a larger allowance.
        let hot = RigModel {
            heat_depth_max: 0.5,
            ..RigModel::default()
        };
        let w2 = worst_case_constraint(&g, &c, &z, &hot, &laser, true);
        assert!(w2[g.index(10, 10)] > w[g.index(10, 10)]);
        // Before the energy is measured: a nominal cut d from z, at 1.3 times the energy,
        // cuts d (1 + 0.3) + 0.3 A φ; with the relative bound, the worst case of the
        // deepest allowed cut lands exactly on the constraint.
        let before = worst_case_constraint(&g, &c, &z, &RigModel::default(), &laser, false);
        let d = -before[g.index(10, 10)] as f64;
        let rig = RigModel::default();
        let lti = laser.lti;
        let delta = {
            let share = (w[g.index(10, 10)] as f64 + 0.5) / 0.5;
            share / (1.0 - share)
        };
        let worst = d * (1.0 + delta + rig.uncalibrated_energy_error)
            + rig.uncalibrated_energy_error * lti.a_mm_per_j * lti.phi_j;
        assert!((worst - 0.5).abs() < 1e-3, "{worst}");
        assert!(
            before[g.index(10, 10)] > w[g.index(10, 10)],
            "shallower before calibration"
        );
    }
}
