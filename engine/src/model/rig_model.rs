//! The rig model: what the planner, the worst-case allowance and the self-calibration
//! assume about the rig (scenario table `[rig_model]`), kept apart from the plant (the
//! simulation's truth, `[plant]`), which nothing but the plant and the metrics reads.
//!
//! Every default is something a lab has before it cuts, or a stated bound for what it
//! cannot measure in advance:
//!
//! | field | default | where it comes from |
//! |---|---|---|
//! | `energy_noise` | Table I sd | measured: the paper's power-meter readings per duty cycle |
//! | `shape_sd` | `[0.048, 0.054, 7.52]` | measured: Table II's crater-to-crater sd of A (mm/J) and σ (mm) fitted at P = 12.727, and of the free P |
//! | `pointing_mm` | `[0.161, 0.031]` | measured: the paper's laser-to-OCT calibration error (magnitude; its direction is unknown) |
//! | `pointing_jitter_mm` | 0.015 | datasheet: the UR5e's ±0.03 mm repeatability read as 2 sd (assumption) |
//! | `reposition_mm` | `[0.071, 0.009]` | measured: the paper's OCT repositioning error (magnitude) |
//! | `speckle_sd_mm` | 0.02 | measurable: repeated OCT scans of a still phantom (assumption until measured) |
//! | `rayleigh_range_mm` | 13.5 | optics: a 5 mm beam focused by f = 75 mm to a 0.9 mm spot |
//! | `clean_every` | 5 | procedure: the lab cleans the window every 5 shots (the reference execution) |
//! | `debris_loss_max_per_shot` | 0.05 | **bound, assumption**: the window loses at most 5 % of its transmission per shot between cleanings |
//! | `heat_depth_max` | 0.10 | **bound, assumption**: heat left by earlier shots deepens a crater by at most 10 % |
//! | `drift_max_pct` | 5 | **bound, assumption**: the laser's power drifts by at most 5 % over a session |
//! | `uncalibrated_energy_error` | 0.3 | **bound, assumption**: before the loop has measured it, the delivered energy may be off Table I by up to 30 % (power meter, coupling, window) |
//! | `tilt_shift`, `incidence` | on | physics: a tilted beam moves the ablated surface along itself; fluence per unit area falls with the incidence angle |
//!
//! The loop learns the rest (the session's offset, the delivered energy's scale, the craters'
//! gains) from its own rescans (`selfcal`), and a loop whose scans fall outside what this
//! model allows stops (`closed_loop`, `stop_reason = "model_mismatch"`).

use crate::model::lti::{Laser, TABLE_DUTY_PCT};
use serde::{Deserialize, Serialize};

/// The rig as the planner models it (scenario table `[rig_model]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RigModel {
    /// Shot energy noise with the Table I sd of its duty cycle.
    pub energy_noise: bool,
    /// Crater-to-crater sd of `[A (mm/J), sigma (mm), P]` about the model's (Table II).
    pub shape_sd: [f64; 3],
    /// The laser-to-OCT calibration error: `[mean, sd]` of its magnitude (mm), in an
    /// unknown direction; `[0, 0]`: none.
    pub pointing_mm: [f64; 2],
    /// Per-shot pointing jitter: sd per axis (mm).
    pub pointing_jitter_mm: f64,
    /// OCT repositioning error: `[mean, sd]` of its magnitude (mm).
    pub reposition_mm: [f64; 2],
    /// OCT surface noise: sd per cell (mm).
    pub speckle_sd_mm: f64,
    /// Rayleigh range of the focused beam (mm); 0: no defocus.
    pub rayleigh_range_mm: f64,
    /// The window is cleaned every this many shots (0 = never).
    pub clean_every: usize,
    /// Bound: transmission lost per shot to debris on the window, at most.
    pub debris_loss_max_per_shot: f64,
    /// Bound: heat build-up deepens a crater by at most this share.
    pub heat_depth_max: f64,
    /// Bound: the laser's power drifts by at most this (%).
    pub drift_max_pct: f64,
    /// Bound: until the loop has measured it, the delivered energy may be off Table I by
    /// up to this share (a power meter's calibration, the fibre's coupling, the window).
    pub uncalibrated_energy_error: f64,
    /// A tilted beam moves the ablated surface along the beam.
    pub tilt_shift: bool,
    /// Fluence falls with the cosine of the incidence angle.
    pub incidence: bool,
}

impl Default for RigModel {
    fn default() -> Self {
        RigModel {
            energy_noise: true,
            shape_sd: [0.048, 0.054, 7.52],
            pointing_mm: [0.161, 0.031],
            pointing_jitter_mm: 0.015,
            reposition_mm: [0.071, 0.009],
            speckle_sd_mm: 0.02,
            rayleigh_range_mm: 13.5,
            clean_every: 5,
            debris_loss_max_per_shot: 0.05,
            heat_depth_max: 0.10,
            drift_max_pct: 5.0,
            uncalibrated_energy_error: 0.3,
            tilt_shift: true,
            incidence: true,
        }
    }
}

impl RigModel {
    /// A rig that is exactly the planner's model: no spread, no bound (with `--ideal`,
    /// whose plant is the model).
    pub fn exact() -> Self {
        RigModel {
            energy_noise: false,
            shape_sd: [0.0; 3],
            pointing_mm: [0.0; 2],
            pointing_jitter_mm: 0.0,
            reposition_mm: [0.0; 2],
            speckle_sd_mm: 0.0,
            rayleigh_range_mm: 0.0,
            clean_every: 5,
            debris_loss_max_per_shot: 0.0,
            heat_depth_max: 0.0,
            drift_max_pct: 0.0,
            uncalibrated_energy_error: 0.0,
            tilt_shift: false,
            incidence: false,
        }
    }

    /// Whether anything but the commanded energy moves the delivered energy.
    pub fn energy_effects(&self) -> bool {
        self.energy_noise
            || self.debris_loss_max_per_shot > 0.0
            || self.rayleigh_range_mm > 0.0
            || self.drift_max_pct > 0.0
    }

    /// The debris loss per shot the planner expects: the middle of `[0, bound]`.
    pub fn debris_loss_per_shot(&self) -> f64 {
        0.5 * self.debris_loss_max_per_shot
    }

    /// How far a scan may sit from where the probe was sent (mm): the repositioning
    /// error's mean magnitude plus 3 sd.
    pub fn reposition_bound_mm(&self) -> f64 {
        self.reposition_mm[0] + 3.0 * self.reposition_mm[1]
    }

    /// The window's mean transmission over a cleaning cycle at the expected debris loss
    /// (`(1 - loss)^k`, `k = 0 … clean_every - 1`; a window never cleaned counts one cycle
    /// of 5).
    pub fn mean_transmission(&self) -> f64 {
        let loss = self.debris_loss_per_shot();
        if loss <= 0.0 {
            return 1.0;
        }
        let n = if self.clean_every == 0 { 5 } else { self.clean_every };
        (0..n).map(|k| (1.0 - loss).powi(k as i32)).sum::<f64>() / n as f64
    }

    /// Relative sd of the window's transmission over a cleaning cycle at the bound
    /// (the widest the cycle can be); 0 when the window is never dirty.
    pub fn debris_cycle_sd(&self) -> f64 {
        let (loss, n) = (self.debris_loss_max_per_shot, self.clean_every);
        if loss <= 0.0 || n <= 1 {
            return 0.0;
        }
        let t: Vec<f64> = (0..n).map(|k| (1.0 - loss).powi(k as i32)).collect();
        let mean = t.iter().sum::<f64>() / n as f64;
        (t.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64).sqrt() / mean
    }

    /// The largest relative sd of a shot's energy over Table I's duty cycles (0 without
    /// energy noise).
    pub fn shot_noise_rel(&self, laser: &Laser) -> f64 {
        if !self.energy_noise {
            return 0.0;
        }
        TABLE_DUTY_PCT
            .iter()
            .filter_map(|&d| Some(laser.energy_sd_j(d) / laser.energy_from_duty(d).ok()?))
            .fold(0.0, f64::max)
    }

    /// The largest relative sd of a shot's depth above threshold from its energy noise,
    /// `sd_E / (E - φ)`, over Table I's duty cycles that cut.
    pub fn shot_depth_noise_rel(&self, laser: &Laser) -> f64 {
        if !self.energy_noise {
            return 0.0;
        }
        TABLE_DUTY_PCT
            .iter()
            .filter_map(|&d| {
                let e = laser.energy_from_duty(d).ok()?;
                (e > laser.lti.phi_j).then(|| laser.energy_sd_j(d) / (e - laser.lti.phi_j))
            })
            .fold(0.0, f64::max)
    }

    /// Checks every field; the error is `(field, value, reason)`.
    pub fn validate(&self) -> Result<(), (String, String, String)> {
        let err = |f: &str, v: String, r: &str| Err((f.to_string(), v, r.to_string()));
        let fine = |v: f64, lo: f64, hi: f64| v.is_finite() && (lo..=hi).contains(&v);
        for (k, (v, hi)) in self.shape_sd.iter().zip([1.0, 1.0, 50.0]).enumerate() {
            if !fine(*v, 0.0, hi) {
                return err(
                    &format!("shape_sd[{k}]"),
                    v.to_string(),
                    &format!("must be in [0, {hi}]"),
                );
            }
        }
        for (name, pair) in [("pointing_mm", self.pointing_mm), ("reposition_mm", self.reposition_mm)] {
            for (k, v) in pair.iter().enumerate() {
                if !fine(*v, 0.0, 5.0) {
                    return err(&format!("{name}[{k}]"), v.to_string(), "must be in [0, 5] mm");
                }
            }
        }
        let ranges: [(&str, f64, f64, f64); 7] = [
            ("uncalibrated_energy_error", self.uncalibrated_energy_error, 0.0, 1.0),
            ("pointing_jitter_mm", self.pointing_jitter_mm, 0.0, 1.0),
            ("speckle_sd_mm", self.speckle_sd_mm, 0.0, 1.0),
            ("rayleigh_range_mm", self.rayleigh_range_mm, 0.0, 1e4),
            ("debris_loss_max_per_shot", self.debris_loss_max_per_shot, 0.0, 0.5),
            ("heat_depth_max", self.heat_depth_max, 0.0, 2.0),
            ("drift_max_pct", self.drift_max_pct, 0.0, 50.0),
        ];
        for (name, v, lo, hi) in ranges {
            if !fine(v, lo, hi) {
                return err(name, v.to_string(), &format!("must be in [{lo}, {hi}]"));
            }
        }
        Ok(())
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
    fn the_expected_window_sits_midway_to_the_bound_and_its_cycle_spread_at_the_bound() {
        let m = RigModel::default();
        // 2.5 % per shot, cleaned every 5 shots: (1 + .975 + .951 + .927 + .904) / 5.
        assert!(
            (m.mean_transmission() - 0.9512).abs() < 1e-3,
            "{}",
            m.mean_transmission()
        );
        // At the 5 % bound: transmission 1 … 0.815.
        assert!((m.debris_cycle_sd() - 0.0725).abs() < 0.001, "{}", m.debris_cycle_sd());
        assert_eq!(RigModel::exact().mean_transmission(), 1.0);
        assert_eq!(RigModel::exact().debris_cycle_sd(), 0.0);
        assert!(!RigModel::exact().energy_effects() && m.energy_effects());
    }

    #[test]
    fn table_i_gives_the_shot_noise_and_an_exact_rig_has_none() {
        let m = RigModel::default();
        // Table I's largest relative sd: 100 % duty, 0.237 / 11.05.
        assert!((m.shot_noise_rel(&laser()) - 0.237 / 11.05).abs() < 1e-3);
        assert!(m.shot_depth_noise_rel(&laser()) > m.shot_noise_rel(&laser()));
        assert_eq!(RigModel::exact().shot_noise_rel(&laser()), 0.0);
    }

    #[test]
    fn bad_fields_are_named() {
        let m = RigModel {
            heat_depth_max: -0.1,
            ..RigModel::default()
        };
        assert_eq!(m.validate().unwrap_err().0, "heat_depth_max");
        let m = RigModel {
            reposition_mm: [0.07, f64::NAN],
            ..RigModel::default()
        };
        assert_eq!(m.validate().unwrap_err().0, "reposition_mm[1]");
        assert!(RigModel::default().validate().is_ok() && RigModel::exact().validate().is_ok());
    }
}
