//! Does the rig do what the rig model says it can? At every rescan the loop compares the
//! scan with what the robust samples allowed the step's shots to cut.
//!
//! The planner accepted each shot only if every one of its robust samples kept the cut
//! above the constraint; the samples span what the rig model (`[rig_model]`) and the
//! loop's estimates say the rig may do. If the rescan shows the tissue cut clearly deeper
//! than the deepest sample of the step's shots allowed, at more than a few cells, the
//! rig is outside its model (a dirtier window, a hotter laser, a wider crater than stated)
//! and the samples no longer bound the cut: the loop stops (`model_mismatch`) rather than
//! cut on near a structure with a model it has just seen fail.
//!
//! The envelope: the step's shots applied in order to the belief the step started from,
//! once per sample (each shot's draws keyed by its index in the run), and per cell the
//! lowest of the samples' surfaces. A cell is *beyond* it when the rescan's belief lies
//! more than [`TOLERANCE_SD`] scan-noise sd plus [`TOLERANCE_MM`] below it.

use crate::model::heightfield::Heightfield;
use crate::model::kernels::{self, GridInfo, KernelShot, Model, Robustness};

/// Scan-noise sd the rescan may read below the envelope before a cell counts as beyond.
pub const TOLERANCE_SD: f64 = 4.0;
/// And a fixed part (mm): the model's own discretisation and the craters' rims.
pub const TOLERANCE_MM: f64 = 0.03;
/// A step is a mismatch when at least this share of the cells its shots cut lie beyond
/// the envelope …
pub const BEYOND_SHARE: f64 = 0.05;
/// … and at least this many.
pub const BEYOND_CELLS: usize = 10;

/// One planned shot of a step, as the planner saw it.
#[derive(Clone, Copy, Debug)]
pub struct PlannedShot {
    /// The shot in the kernels' form (where the beam should land, the modelled energy).
    pub shot: KernelShot,
    /// The crater model it was planned with.
    pub model: Model,
    /// The robust spread it was accepted under.
    pub robust: Robustness,
    /// Its index among the run's shots (keys its sample draws).
    pub index: u32,
}

/// How a rescan compares with the step's envelope.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct StepCheck {
    /// Cells the step's samples cut (any sample lowered them by more than 0.01 mm).
    pub cut_cells: usize,
    /// Cells of those the rescan reads beyond the envelope.
    pub beyond_cells: usize,
    /// How far the rescan lies below the envelope at worst (mm; ≤ 0 when nowhere).
    pub worst_mm: f64,
}

impl StepCheck {
    /// Whether the step is outside the rig model.
    pub fn mismatch(&self) -> bool {
        self.beyond_cells >= BEYOND_CELLS && self.beyond_cells as f64 >= BEYOND_SHARE * self.cut_cells as f64
    }
}

/// Compares the rescan's belief `after` (blind cells excluded) with the envelope of
/// `shots` cut into `before` (both in the estimated truth frame), for scan noise
/// `noise_mm`.
pub fn check_step(
    before: &Heightfield,
    after: &Heightfield,
    blind: &[bool],
    shots: &[PlannedShot],
    noise_mm: f64,
) -> StepCheck {
    if shots.is_empty() {
        return StepCheck::default();
    }
    let g = GridInfo::from(&before.grid);
    let samples = shots.iter().map(|s| s.robust.sample_count()).max().unwrap_or(1);
    let mut envelope = before.z_mm.clone();
    let mut slopes = Vec::new();
    for k in 0..samples {
        let mut z = before.z_mm.clone();
        for s in shots {
            let (shot, model) = kernels::perturb(&s.model, &s.shot, &s.robust, key(s.index), k);
            let (lo, hi) = min_max(&z);
            kernels::apply_shot_sloped(&g, &model, &mut z, &shot, (lo, hi), &mut slopes);
        }
        for (e, v) in envelope.iter_mut().zip(&z) {
            *e = e.min(*v);
        }
    }
    let tol = (TOLERANCE_SD * noise_mm + TOLERANCE_MM) as f32;
    let mut out = StepCheck::default();
    for i in 0..envelope.len() {
        if blind.get(i).copied().unwrap_or(false) || before.z_mm[i] - envelope[i] <= 0.01 {
            continue;
        }
        out.cut_cells += 1;
        let below = (envelope[i] - after.z_mm[i]) as f64;
        out.worst_mm = out.worst_mm.max(below);
        if below > tol as f64 {
            out.beyond_cells += 1;
        }
    }
    out
}

/// The draws' key of the run's shot `index`.
fn key(index: u32) -> u32 {
    crate::model::hash_rng::hash_u32(index.wrapping_mul(0x9E37_79B9) ^ 0x5bd1_e995)
}

fn min_max(z: &[f32]) -> (f32, f32) {
    z.iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::heightfield::Grid;
    use crate::model::lti::LtiParams;

    fn step(energy_j: f32, robust: Robustness) -> (Heightfield, Vec<PlannedShot>) {
        let g = Grid::centered(41, 41, 0.1, [0.0, 0.0]);
        let flat = Heightfield::from_fn(g, |_, _| 0.0);
        let lti = LtiParams::default();
        let shots = (0..3)
            .map(|k| PlannedShot {
                shot: KernelShot::new(&lti, [-0.8 + 0.8 * k as f32, 0.0, 0.0], [0.0, 0.0], energy_j),
                model: Model::from(&lti),
                robust,
                index: k,
            })
            .collect();
        (flat, shots)
    }

    fn spread() -> Robustness {
        Robustness {
            samples: 8,
            inflation: 1.7,
            lateral_sd_mm: 0.03,
            energy_sd_rel: 0.05,
            a_sd_rel: 0.1,
            sigma_sd_rel: 0.1,
            ..Robustness::nominal()
        }
    }

    /// What the samples allowed passes; the same shots cut by a rig 40 % hotter than
    /// planned do not.
    #[test]
    fn a_rescan_within_the_samples_passes_and_a_much_deeper_cut_is_a_mismatch() {
        let (before, shots) = step(5.0, spread());
        let g = GridInfo::from(&before.grid);
        let cut = |e: f32| {
            let mut z = before.clone();
            for s in &shots {
                let hot = KernelShot::new(&LtiParams::default(), s.shot.aim, [0.0, 0.0], e);
                let (lo, hi) = min_max(&z.z_mm);
                kernels::apply_shot(&g, &s.model, &mut z.z_mm, &[], &hot, lo, hi);
            }
            z
        };
        let blind = vec![false; before.z_mm.len()];
        let nominal = check_step(&before, &cut(5.0), &blind, &shots, 0.02);
        assert!(nominal.cut_cells > 100 && !nominal.mismatch(), "{nominal:?}");
        assert_eq!(nominal.beyond_cells, 0);
        let hot = check_step(&before, &cut(7.0), &blind, &shots, 0.02);
        assert!(hot.mismatch(), "{hot:?}");
        assert!(hot.worst_mm > 0.3, "{hot:?}");
        // Blind cells are never counted: the scan does not see them.
        let all_blind = check_step(&before, &cut(7.0), &vec![true; blind.len()], &shots, 0.02);
        assert_eq!(all_blind, StepCheck::default());
    }

    /// The nominal model alone (no spread) still tolerates the scan's noise.
    #[test]
    fn scan_noise_alone_is_not_a_mismatch() {
        let (before, shots) = step(5.0, Robustness::nominal());
        let g = GridInfo::from(&before.grid);
        let mut after = before.clone();
        for s in &shots {
            let (lo, hi) = min_max(&after.z_mm);
            kernels::apply_shot(&g, &s.model, &mut after.z_mm, &[], &s.shot, lo, hi);
        }
        // Noise of 0.02 mm sd, at most 3 sd here.
        for (i, z) in after.z_mm.iter_mut().enumerate() {
            *z -= 0.06 * ((i * 7919 % 101) as f32 / 100.0);
        }
        let c = check_step(&before, &after, &vec![false; after.z_mm.len()], &shots, 0.02);
        assert!(!c.mismatch() && c.beyond_cells == 0, "{c:?}");
    }
}
