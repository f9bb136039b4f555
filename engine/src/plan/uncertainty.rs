//! What the closed loop knows about the rig, and the spread of the robust planner's
//! perturbation samples that follows from it.
//!
//! The loop's model of the rig is the scenario's `[rig_model]` ([`RigModel`]: Table I
//! energy noise, Table II shape spread, the calibration and repositioning errors, per-shot
//! pointing jitter, stated bounds for debris, heat and drift), never the plant's own
//! settings, plus what it has learned from its own scans ([`RigEstimate`]): the session's
//! pointing offset and the delivered energy's scale, each with its sd. Before the first
//! estimate the offset is known only by its magnitude (`rig_model.pointing_mm`) in an
//! unknown direction: the samples put it on a ring.

use crate::model::kernels::Robustness;
use crate::model::lti::Laser;
use crate::model::rig_model::RigModel;
use crate::model::shot::Shot;

/// The loop's estimates of the rig (tissue frame of the planner).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigEstimate {
    /// The beam's lateral offset (mm): where a shot aimed at p lands, less p.
    pub offset_mm: [f64; 2],
    /// Sd of each component of `offset_mm`; `None` until the first estimate (the offset is
    /// then known only by its magnitude, in an unknown direction).
    pub offset_sd_mm: Option<f64>,
    /// Delivered energy over the nominal (window transmission, defocus, power drift) as the
    /// planner's crater model reads it (its family, with the incidence loss where the rig
    /// model has it: `selfcal`). The planner uses this.
    pub energy_scale: f64,
    /// Sd of `ln energy_scale` (about its relative sd).
    pub energy_scale_sd: f64,
    /// The craters' gains over the model's A, sigma and P (the rig's craters need not be
    /// the model's: see `selfcal`).
    pub shape_scale: [f64; 3],
    /// Sd of each `ln shape_scale`.
    pub shape_scale_sd: [f64; 3],
    /// Sd per axis of the current scan's lateral placement in the planner's frame (mm).
    pub frame_sd_mm: f64,
}

impl RigEstimate {
    /// What the loop knows before its first rescan: the offset's magnitude only; the
    /// energy scale of the rig model (the window's mean transmission over a cleaning cycle
    /// at the expected debris loss) with an sd of 5 % when the rig has any effect on the
    /// delivered energy (an assumption: the model's own error), 0 for an exact rig; the
    /// first scan placed within the OCT's repositioning error.
    pub fn prior(rig: &RigModel) -> Self {
        let [m, sd] = rig.reposition_mm;
        let energy_sd = if rig.energy_effects() { 0.05 } else { 0.0 };
        RigEstimate {
            offset_mm: [0.0; 2],
            offset_sd_mm: None,
            energy_scale: rig.mean_transmission(),
            energy_scale_sd: energy_sd,
            shape_scale: [1.0; 3],
            shape_scale_sd: [0.0; 3],
            frame_sd_mm: ((m * m + sd * sd) / 2.0).sqrt(),
        }
    }
}

impl RigEstimate {
    /// The laser as the planner models it with the estimated energy scale `s` folded into
    /// the crater model (`A s (E - φ/s) = A (s E - φ)`) and the crater's depth and width
    /// scales applied to A and sigma; the nominal laser when `learn` is off.
    pub fn laser(&self, nominal: &Laser, learn: bool) -> Laser {
        if !learn || (self.energy_scale, self.shape_scale) == (1.0, [1.0; 3]) {
            return *nominal;
        }
        let s = self.energy_scale;
        Laser {
            lti: crate::LtiParams {
                a_mm_per_j: nominal.lti.a_mm_per_j * s * self.shape_scale[0],
                phi_j: nominal.lti.phi_j / s,
                sigma_mm: nominal.lti.sigma_mm * self.shape_scale[1],
                p: nominal.lti.p * self.shape_scale[2],
                ..nominal.lti
            },
            ..*nominal
        }
    }

    /// The shot the rig is commanded so that the beam lands where `planned` aims: the aim
    /// less the estimated offset.
    pub fn commanded(&self, planned: &Shot) -> Shot {
        Shot {
            x_mm: planned.x_mm - self.offset_mm[0],
            y_mm: planned.y_mm - self.offset_mm[1],
            ..*planned
        }
    }
}

/// How far a shot may land from where the planner put it (mm): 3 sd of the lateral
/// spread plus the unknown-direction offset's mean and 3 sd.
pub fn lateral_reach_mm(r: &Robustness) -> f64 {
    3.0 * r.lateral_sd_mm as f64 + r.ring_mm as f64 + 3.0 * r.ring_sd_mm as f64
}

/// Lateral spreads below this (mm) are dropped from robust evaluation: a micrometre is a
/// hundredth of a grid cell and far below the crater model's own error, while any spread
/// at all makes every candidate cost `robust_samples` evaluations.
pub const NEGLIGIBLE_LATERAL_SD_MM: f64 = 1e-3;
/// Relative energy (and shape) spreads below this are dropped, for the same reason.
pub const NEGLIGIBLE_REL_SD: f64 = 1e-3;

/// The perturbation spread of robust evaluation under the rig model `rig` and the
/// estimates `est`. An exact rig gives the nominal model (no spread), also after the
/// loop has fitted its estimates (whose sds are then only the fit's rounding, well under
/// [`NEGLIGIBLE_LATERAL_SD_MM`] and [`NEGLIGIBLE_REL_SD`]).
pub fn robustness(rig: &RigModel, laser: &Laser, est: &RigEstimate) -> Robustness {
    let keep = |v: f64, floor: f64| if v < floor { 0.0 } else { v };
    let jitter = rig.pointing_jitter_mm;
    let (ring, ring_sd, offset_sd) = match est.offset_sd_mm {
        None => (rig.pointing_mm[0], rig.pointing_mm[1], 0.0),
        Some(sd) => (0.0, 0.0, sd),
    };
    let has_offset = rig.pointing_mm != [0.0, 0.0];
    let lateral = (jitter * jitter + offset_sd * offset_sd * has_offset as u8 as f64 + est.frame_sd_mm.powi(2)).sqrt();
    let shot_noise = rig.shot_noise_rel(laser);
    // How far the estimate moved from the rig model's own value counts as uncertainty too:
    // the fit reads a crater family unlike the model's as an energy scale (the default
    // plant's: ~0.8 against a true ~0.93 on subsurface_sphere), and a near-threshold
    // shot's depth hangs on it (`A (s E − φ)`), so the formal sd alone let such shots cut
    // 0.07–0.09 mm deeper than planned.
    let gap = (est.energy_scale / rig.mean_transmission()).ln().abs();
    // Power drift: bounded at `drift_max_pct`, taken as that bound's third as an sd (the
    // worst of the samples reaches about 3 sd).
    let drift = rig.drift_max_pct / 300.0;
    let energy =
        (est.energy_scale_sd.powi(2) + gap * gap + shot_noise.powi(2) + rig.debris_cycle_sd().powi(2) + drift * drift)
            .sqrt();
    let lti = &laser.lti;
    let (a, s, p) = (
        rig.shape_sd[0] / lti.a_mm_per_j,
        rig.shape_sd[1] / lti.sigma_mm,
        rig.shape_sd[2],
    );
    // The learned depth and width scales' own uncertainty adds to the per-shot spread.
    // The learned shape gains' own sd adds to the per-shot spread; so does heat build-up,
    // which deepens a crater by up to `heat_depth_max` (a share of A), taken as 3 sd like the
    // drift: the worst-case allowance covered both, the samples must too.
    // P's spread is the rig model's relative one (Table II's sd over its P) about the
    // model's P: a learned P far below the nominal one (the tapered craters of the default
    // plant read P ≈ 0.8 against 12.7) must not be spread by the nominal P's sd (7.5), which
    // made every other sample a flat-topped crater of the full radius.
    let sd = est.shape_scale_sd;
    let heat = rig.heat_depth_max / 3.0;
    let p_model = lti.p * est.shape_scale[2];
    // How far the learned width moved from the model's counts as width spread, as for the
    // energy scale: one gain serves every energy, and the default plant's craters narrow
    // toward threshold faster than the model's, so a gain learned on a step of
    // near-threshold shots is wrong for the roughing shots after it (vessel_mesh seed 2:
    // sigma x0.71 read from a first step at 21 % duty; the next step cut up to 0.89 mm
    // below every sample and the loop stopped on `model_mismatch`).
    let width_gap = est.shape_scale[1].ln().abs();
    let (a, s, p) = (
        a.hypot(sd[0]).hypot(heat),
        s.hypot(sd[1]).hypot(width_gap),
        p_model * (p / lti.p).hypot(sd[2]),
    );
    Robustness {
        lateral_sd_mm: keep(lateral, NEGLIGIBLE_LATERAL_SD_MM) as f32,
        ring_mm: if has_offset { ring as f32 } else { 0.0 },
        ring_sd_mm: if has_offset { ring_sd as f32 } else { 0.0 },
        energy_sd_rel: keep(energy, NEGLIGIBLE_REL_SD) as f32,
        a_sd_rel: keep(a, NEGLIGIBLE_REL_SD) as f32,
        sigma_sd_rel: keep(s, NEGLIGIBLE_REL_SD) as f32,
        p_sd: p as f32,
        ..Robustness::nominal()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn laser() -> Laser {
        Laser {
            lti: crate::LtiParams::default(),
            exposure_s: 1.5,
            incidence: false,
        }
    }

    #[test]
    fn an_exact_rig_gives_the_nominal_model_and_the_default_rig_model_a_spread() {
        let ideal = RigModel::exact();
        assert!(robustness(&ideal, &laser(), &RigEstimate::prior(&ideal)).is_nominal());
        // After a fit on an ideal plant the estimates carry only the fit's rounding (seen
        // on subsurface_sphere --ideal: offset sd 2.4e-4 mm, energy scale sd 1.1e-4).
        let fitted = RigEstimate {
            offset_sd_mm: Some(2.4e-4),
            energy_scale_sd: 1.1e-4,
            frame_sd_mm: 3e-4,
            ..RigEstimate::prior(&ideal)
        };
        assert!(robustness(&ideal, &laser(), &fitted).is_nominal());
        // A real uncertainty is kept, even on an otherwise ideal rig model.
        let unsure = RigEstimate {
            energy_scale_sd: 0.02,
            ..fitted
        };
        assert_eq!(robustness(&ideal, &laser(), &unsure).energy_sd_rel, 0.02);
        let p = RigModel::default();
        let r = robustness(&p, &laser(), &RigEstimate::prior(&p));
        assert!(!r.is_nominal());
        // Before the first estimate the offset is on a ring of the pointing magnitude.
        assert_eq!((r.ring_mm, r.ring_sd_mm), (0.161, 0.031));
        // Debris at its 5 %/shot bound, cleaned every 5 shots: transmission 1 … 0.815,
        // sd ≈ 7.25 % of the mean 0.905.
        assert!((p.debris_cycle_sd() - 0.0725).abs() < 0.001, "{}", p.debris_cycle_sd());
        let learned = RigEstimate {
            offset_sd_mm: Some(0.01),
            ..RigEstimate::prior(&p)
        };
        let r2 = robustness(&p, &laser(), &learned);
        assert_eq!(r2.ring_mm, 0.0);
        assert!(
            r2.lateral_sd_mm > r.lateral_sd_mm,
            "the offset's own sd joins the lateral term"
        );
    }

    /// An energy-scale estimate far from the rig model's own value widens the robust energy
    /// spread by that gap, however small the fit's formal sd: the gap is how wrong the
    /// model may be where the data are thin (near threshold).
    #[test]
    fn an_estimate_far_from_the_rig_model_widens_the_energy_spread_by_the_gap() {
        let p = RigModel::default();
        let prior = RigEstimate::prior(&p);
        let at_prior = RigEstimate {
            energy_scale_sd: 1e-3,
            ..prior
        };
        let moved = RigEstimate {
            energy_scale: 0.8 * prior.energy_scale,
            ..at_prior
        };
        let (a, b) = (
            robustness(&p, &laser(), &at_prior).energy_sd_rel as f64,
            robustness(&p, &laser(), &moved).energy_sd_rel as f64,
        );
        let gap = 0.8f64.ln().abs();
        assert!(((b * b - a * a).sqrt() - gap).abs() < 1e-3, "{a} -> {b}, gap {gap}");
    }

    /// The rig model's spread of P is relative to P: a learned P far below the nominal one
    /// gets the same relative spread, not the nominal P's absolute sd (which made every
    /// other sample of a P ≈ 0.8 model a flat-topped crater of the full radius).
    #[test]
    fn the_spread_of_p_follows_the_learned_p() {
        let p = RigModel::default();
        let prior = RigEstimate::prior(&p);
        let nominal = robustness(&p, &laser(), &prior).p_sd as f64;
        assert!((nominal - p.shape_sd[2]).abs() < 1e-4, "{nominal}");
        let learned = RigEstimate {
            shape_scale: [1.0, 1.0, 0.065],
            shape_scale_sd: [0.0, 0.0, 0.1],
            ..prior
        };
        let got = robustness(&p, &laser(), &learned).p_sd as f64;
        let model_p = laser().lti.p * 0.065;
        let want = model_p * (p.shape_sd[2] / laser().lti.p).hypot(0.1);
        assert!(
            (got - want).abs() < 1e-4 && got < 1.0,
            "{got} vs {want} (model P {model_p:.2})"
        );
    }
    /// A learned width gain far from 1 widens the samples' width spread by its gap: one
    /// gain serves every energy, so a width read on near-threshold shots (narrower than
    /// the model's on the default plant) must not narrow every later crater's samples.
    #[test]
    fn a_learned_width_far_from_the_models_widens_the_width_spread_by_the_gap() {
        let p = RigModel::default();
        let prior = RigEstimate::prior(&p);
        let learned = RigEstimate {
            shape_scale: [1.0, 0.71, 1.0],
            shape_scale_sd: [0.0, 0.01, 0.0],
            ..prior
        };
        let (a, b) = (
            robustness(
                &p,
                &laser(),
                &RigEstimate {
                    shape_scale: [1.0; 3],
                    ..learned
                },
            )
            .sigma_sd_rel as f64,
            robustness(&p, &laser(), &learned).sigma_sd_rel as f64,
        );
        let gap = 0.71f64.ln().abs();
        assert!(((b * b - a * a).sqrt() - gap).abs() < 1e-3, "{a} -> {b}, gap {gap}");
    }
}
