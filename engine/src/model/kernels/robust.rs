//! Robust evaluation: the perturbation samples of a candidate ([`perturb`]), one sample's
//! evaluation ([`evaluate_sample`]) and a candidate's verdict from its samples
//! ([`combine_samples`]). WGSL twins in `shaders/common.wgsl` and `shaders/tree.wgsl`.

use super::{evaluate_shot, Candidate, Eval, GridInfo, KernelShot, Model};
use crate::model::hash_rng::{hash_u32, Rng};

/// How the planner's nominal model may differ from what the plant does to a shot: the
/// spread of the samples [`perturb`] draws (robust evaluation). WGSL twin: `struct
/// Robustness` in `shaders/common.wgsl`. Every normal draw is scaled by `inflation`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Robustness {
    /// Samples per candidate; sample 0 is the nominal model. 1 = nominal only.
    pub samples: u32,
    /// Scale of every normal draw (the risk level: ≈ how many sd the worst of the samples
    /// reaches, divided by the expected maximum of `samples` normal draws).
    pub inflation: f32,
    /// Lateral error sd per axis (mm): offset estimate, per-shot jitter, scan frame.
    pub lateral_sd_mm: f32,
    /// An offset of unknown direction (mm): its magnitude's mean (0 once it is estimated).
    pub ring_mm: f32,
    /// Sd of that magnitude (mm).
    pub ring_sd_mm: f32,
    /// Relative sd of the delivered energy (scale estimate, shot noise, window debris).
    pub energy_sd_rel: f32,
    /// Relative sd of A.
    pub a_sd_rel: f32,
    /// Relative sd of sigma.
    pub sigma_sd_rel: f32,
    /// Sd of P.
    pub p_sd: f32,
    /// Padding to the WGSL layout (no data).
    pub _pad0: u32,
    /// Padding.
    pub _pad1: u32,
    /// Padding.
    pub _pad2: u32,
}
const _: () = assert!(std::mem::size_of::<Robustness>() == 48);

impl Robustness {
    /// The nominal model only: one sample, no spread.
    pub fn nominal() -> Self {
        Robustness {
            samples: 1,
            inflation: 1.0,
            lateral_sd_mm: 0.0,
            ring_mm: 0.0,
            ring_sd_mm: 0.0,
            energy_sd_rel: 0.0,
            a_sd_rel: 0.0,
            sigma_sd_rel: 0.0,
            p_sd: 0.0,
            _pad0: 0,
            _pad1: 0,
            _pad2: 0,
        }
    }

    /// True when every spread is zero (more samples would all equal the nominal one).
    pub fn is_nominal(&self) -> bool {
        [
            self.lateral_sd_mm,
            self.ring_mm,
            self.ring_sd_mm,
            self.energy_sd_rel,
            self.a_sd_rel,
            self.sigma_sd_rel,
            self.p_sd,
        ]
        .iter()
        .all(|&v| v == 0.0)
    }

    /// Samples each candidate is evaluated under (1 when nominal).
    pub fn sample_count(&self) -> u32 {
        if self.is_nominal() {
            1
        } else {
            self.samples.max(1)
        }
    }
}

/// The energy draw of sample 1 (sd, before `inflation`): about the largest of 15 normal
/// draws. WGSL twin: `HOT_DRAW` in `shaders/common.wgsl`.
pub const HOT_DRAW: f32 = 1.5;

/// Sample `k` of the plant's perturbation of shot `s` under model `m`: the shot and the
/// crater model the plant might really apply. Sample 0 is the nominal model itself. The
/// others draw, from the candidate's key: a lateral shift (normal per axis, plus an
/// offset of unknown direction on a ring, its angles stratified over the samples), an
/// energy factor, A, sigma and P (clamped as the plant clamps them: A ≥ A/4, sigma in
/// [σ/2, 2σ], P in [1, 50]); sample 1's energy draw is [`HOT_DRAW`] instead.
/// WGSL twin: `perturb` in `shaders/common.wgsl`.
#[inline(always)]
pub fn perturb(m: &Model, s: &KernelShot, r: &Robustness, key: u32, k: u32) -> (KernelShot, Model) {
    let n = r.sample_count();
    if k == 0 || n <= 1 {
        return (*s, *m);
    }
    let mut g = Rng::from_key(hash_u32(key ^ hash_u32(k.wrapping_mul(0x85EB_CA6B))));
    let kap = r.inflation;
    let (n1, n2, n3) = (g.normal(), g.normal(), g.normal());
    let (n4, n5, n6, n7) = (g.normal(), g.normal(), g.normal(), g.normal());
    // Sample 1 always cuts deep: its energy draw is HOT_DRAW sd whatever the key, so no
    // candidate passes because its random draws happened to be mild (the tree keeps the
    // best-looking candidates, and mild draws look best). Energy, not A: near threshold,
    // where shots next to a structure are, depth `A (E − φ)` hangs on the energy.
    let n4 = if k == 1 { HOT_DRAW } else { n4 };
    let u = g.uniform();
    let theta = std::f32::consts::TAU * ((k - 1) as f32 + u) / (n - 1) as f32;
    let ring = (r.ring_mm + kap * r.ring_sd_mm * n3).max(0.0);
    let dx = kap * r.lateral_sd_mm * n1 + ring * theta.cos();
    let dy = kap * r.lateral_sd_mm * n2 + ring * theta.sin();
    let energy = s.energy_j * (1.0 + kap * r.energy_sd_rel * n4).max(0.0);
    let a = (m.a_mm_per_j * (1.0 + kap * r.a_sd_rel * n5)).max(0.25 * m.a_mm_per_j);
    let sig = (1.0 + kap * r.sigma_sd_rel * n6).clamp(0.5, 2.0);
    let p = (m.p + kap * r.p_sd * n7).clamp(1.0, 50.0);
    let inv_two_sigma2 = m.inv_two_sigma2 / (sig * sig);
    let model = Model {
        a_mm_per_j: a,
        inv_two_sigma2,
        p,
        phi_j: m.phi_j,
        q_flat: (-26.0 / p).exp2(),
        incidence: m.incidence,
        width_exp: m.width_exp,
        _pad2: 0,
    };
    // The sample's radius at its own energy (the kernels take the width there too).
    let r_max2 = if energy > m.phi_j {
        (energy / m.phi_j).ln().powf(1.0 / p) / model.at_energy(energy).inv_two_sigma2 * 1.0001
    } else {
        0.0
    };
    let shot = KernelShot {
        aim: [s.aim[0] + dx, s.aim[1] + dy, s.aim[2]],
        energy_j: energy,
        dir: s.dir,
        r_max2,
    };
    (shot, model)
}

/// Kernel `evaluate_shot`, robust form: candidate `c` under sample `k` of its
/// perturbations ([`perturb`]), on its parent's surface. Invocation `c * samples + k` of
/// the shader. The tree's `accept` combines a candidate's samples: feasible only if every
/// sample is, cost change the mean over the samples, lowest height the nominal sample's.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_sample(
    g: &GridInfo,
    m: &Model,
    r: &Robustness,
    parent: &[f32],
    target: &[f32],
    constraint: &[f32],
    roi: &[f32],
    slopes: &[[f32; 4]],
    c: &Candidate,
    k: u32,
    z_lo: f32,
    z_hi: f32,
    lambda: f32,
) -> Eval {
    let (shot, model) = perturb(m, &c.shot, r, c.rng_key, k);
    evaluate_shot(
        g, &model, parent, target, constraint, roi, slopes, &shot, z_lo, z_hi, lambda,
    )
}

/// A candidate's evaluation from its samples' (`evals[0]` the nominal one): feasible only
/// if every sample is, cost change the mean over the samples (summed in f32 in sample
/// order) when `mean`, else the nominal sample's; lowest new height the nominal
/// sample's. WGSL twin: `combine_samples` in `shaders/tree.wgsl`.
#[inline(always)]
pub fn combine_samples(evals: &[Eval], mean: bool) -> Eval {
    let mut out = evals[0];
    let mut sum = 0.0f32;
    for e in evals {
        sum += e.delta_sum_sq;
        out.feasible &= e.feasible;
    }
    if mean {
        out.delta_sum_sq = sum / evals.len() as f32;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::lti::LtiParams;

    /// Sample 1 cuts deep for every candidate: its energy sits at `HOT_DRAW` sd whatever
    /// the key, while its other draws and the other samples' follow the key.
    #[test]
    fn sample_one_draws_the_hot_energy_for_every_key() {
        let lti = LtiParams::default();
        let m = Model::from(&lti);
        let s = KernelShot::new(&lti, [0.0, 0.0, 0.0], [0.0, 0.0], 3.0);
        let r = Robustness {
            samples: 16,
            inflation: 1.7,
            energy_sd_rel: 0.1,
            a_sd_rel: 0.05,
            ..Robustness::nominal()
        };
        let hot_e = 3.0 * (1.0 + 1.7 * 0.1 * HOT_DRAW);
        let (mut others, mut a1) = (Vec::new(), Vec::new());
        for key in 0..200u32 {
            let key = key.wrapping_mul(0x9E37_79B9);
            let (shot, model) = perturb(&m, &s, &r, key, 1);
            assert!((shot.energy_j - hot_e).abs() < 1e-5, "key {key}: {}", shot.energy_j);
            a1.push(model.a_mm_per_j);
            others.push(perturb(&m, &s, &r, key, 2).0.energy_j);
        }
        // A random draw falls below the hot one most of the time (P(n < 1.5) ≈ 0.93).
        let below = others.iter().filter(|e| **e < hot_e).count();
        assert!(
            (150..200).contains(&below),
            "{below} of 200 random draws below the hot one"
        );
        let spread =
            a1.iter().fold(f32::NEG_INFINITY, |a, b| a.max(*b)) - a1.iter().fold(f32::INFINITY, |a, b| a.min(*b));
        assert!(
            spread > 0.01 * m.a_mm_per_j,
            "sample 1's A does not follow the key: {spread}"
        );
    }
}
