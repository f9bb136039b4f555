//! The plant allowance (`[constraint] plant_allowance`; unset, on wherever the planner
//! cannot learn the rig: open-loop plans, feedforward, a loop without self-calibration or
//! robust samples): the planner predicts with the nominal model, the plant does not, so
//! the planner is given a constraint made safe against the plant's worst case.

use crate::heightfield::Grid;
use crate::lti::Laser;
use crate::oct;
use crate::plant::{CraterFamily, PlantParams};

/// The constraint the planner must respect so that the plant, not only the nominal model,
/// stays above `constraint` (SPEC §3's plant against SPEC §5's "never allowed"), from the
/// planner's current `surface` (a scan):
/// - **Lateral**: a shot lands off by the pointing error (magnitude `N(m_p, sd_p)`), on a
///   scan repositioned by `N(m_r, sd_r)`, and a crater with a wider sigma reaches further
///   (sd `sd_σ / σ` of its radius). The independent spreads add in quadrature: the
///   constraint is grey-dilated by `m_p + m_r + 3 √(sd_p² + sd_r² + (sd_σ/σ · radius)²)`.
/// - **Depth**: the plant cuts `(1 + δ)` times the nominal depth at worst,
///   `δ = 3 √((sd_A/A)² + max_duty (sd_E/(E − φ))²)`. Cutting nominally down to `c'` from
///   the scanned `z` keeps a `(1+δ)`-deep cut above `c` when `c' = c + δ/(1+δ)·(z − c)`;
///   recomputed from every new scan, the allowance shrinks as the surface nears `c`.
/// - **The plant's own crater and effects** (`plant::PlantParams`): a `tapered` crater
///   reaches `R_hi (1 + 3 sd_R)(1 + 3 sd_e)` at most, which may exceed the model's radius
///   at `e_max`: the excess is added to the lateral bound, and its `A` spread replaces the
///   model's in `δ` (an `A` above the model's adds its excess share); a tilted beam moves
///   the ablated surface by up to `tan(10°)` times the tissue above the constraint (the
///   largest such height on the grid); heat build-up deepens a crater by up to
///   `PlantParams::heat_bound` and drift scales the energy by up to `drift_max_pct`: both add to `δ`.
/// - **Scan**: not here — the loop raises every planning constraint by the scan's own
///   error (`world::Scan::below_mm`).
///
/// Where the plant's effects are switched off their terms are zero. `-inf` stays `-inf`.
pub fn worst_case_constraint(
    grid: &Grid,
    constraint: &[f32],
    surface: &[f32],
    plant: &PlantParams,
    laser: &Laser,
) -> Vec<f32> {
    let lti = &laser.lti;
    let (mut var_lat, mut var_depth) = (
        plant.pointing_mm[1].powi(2) + plant.pointing_jitter_mm.powi(2) + plant.reposition_mm[1].powi(2),
        0.0,
    );
    let e = lti.e_max_j.max(lti.phi_j * 1.0001);
    let model_reach = lti.radius_mm(e);
    let (mut lat_extra, mut depth_extra) = (0.0, 0.0);
    match plant.crater {
        CraterFamily::Model => {
            if plant.shape_spread && lti.sigma_mm > 0.0 && lti.a_mm_per_j > 0.0 {
                var_lat += (plant.shape_sd[1] / lti.sigma_mm * model_reach).powi(2);
                var_depth += (plant.shape_sd[0] / lti.a_mm_per_j).powi(2);
            }
        }
        CraterFamily::Tapered => {
            let spread = if plant.shape_spread { plant.crater_sd } else { [0.0; 3] };
            let reach = plant.crater_radius_mm * (1.0 + 3.0 * spread[1]) * (1.0 + 3.0 * plant.crater_ellipticity_sd);
            lat_extra += (reach - model_reach).max(0.0);
            var_depth += (spread[0] / lti.a_mm_per_j).powi(2);
            depth_extra += (plant.crater_a_mm_per_j / lti.a_mm_per_j - 1.0).max(0.0);
        }
    }
    if plant.tilt_shift {
        let above = constraint
            .iter()
            .zip(surface)
            .filter(|(c, _)| c.is_finite())
            .map(|(c, z)| (z - c).max(0.0) as f64)
            .fold(0.0, f64::max);
        lat_extra += 10f64.to_radians().tan() * above;
    }
    depth_extra += plant.heat_bound();
    if plant.drift_sd_pct_per_min > 0.0 {
        depth_extra += plant.drift_max_pct / 100.0;
    }
    if plant.energy_noise {
        let worst = crate::lti::TABLE_DUTY_PCT
            .iter()
            .filter_map(|&d| {
                let e = laser.energy_from_duty(d).ok()?;
                (e > lti.phi_j).then(|| laser.energy_sd_j(d) / (e - lti.phi_j))
            })
            .fold(0.0, f64::max);
        var_depth += worst * worst;
    }
    let r_lat = plant.pointing_mm[0] + plant.reposition_mm[0] + 3.0 * var_lat.sqrt() + lat_extra;
    let delta = 3.0 * var_depth.sqrt() + depth_extra;
    let grown = oct::segment::dilate(grid, constraint, r_lat);
    let share = delta / (1.0 + delta);
    grown
        .iter()
        .zip(surface)
        .map(|(&c, &z)| {
            if c.is_finite() {
                (c as f64 + share * (z as f64 - c as f64).max(0.0)) as f32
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
    fn worst_case_constraint_is_identity_for_an_ideal_plant_and_covers_the_plant_otherwise() {
        let g = crate::heightfield::Grid::centered(21, 21, 0.1, [0.0, 0.0]);
        let mut c = vec![f32::NEG_INFINITY; g.len()];
        c[g.index(10, 10)] = -0.5;
        let z = vec![0.0f32; g.len()];
        let laser = test_scenario("").laser();
        assert_eq!(worst_case_constraint(&g, &c, &z, &PlantParams::ideal(), &laser), c);
        let w = worst_case_constraint(&g, &c, &z, &PlantParams::default(), &laser);
        // Raised at the structure by δ/(1+δ) of the 0.5 mm above it.
        let up = w[g.index(10, 10)] + 0.5;
        assert!(up > 0.05 && up < 0.5, "{up}");
        // Grown by the pointing (0.161 mm) and repositioning (0.071 mm) means at least.
        assert!(w[g.index(12, 10)].is_finite() && w[g.index(10, 12)].is_finite());
        assert!(w[g.index(18, 10)] == f32::NEG_INFINITY, "but not unboundedly");
    }
}
