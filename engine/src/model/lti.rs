//! The laser–tissue interaction (LTI) model of SPEC §2.
//!
//! Removed depth along the beam at beam-radial distance `r` for a shot of energy `E`:
//!
//! ```text
//! d(r) = A * max(0, E * exp(-(r^2 / (2 sigma^2))^P) - phi)
//! ```
//!
//! (the reference code's form; the paper's typeset exponent differs except at P = 1).
//! `P = 1` is the Gaussian baseline, `P > 1` the flat-bottomed super-Gaussian crater.

use crate::error::{EngineError, Result};
use crate::model::shot::Shot;
use serde::{Deserialize, Serialize};

/// Duty cycles of the paper's Table I (%).
pub const TABLE_DUTY_PCT: [f64; 9] = [20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0, 100.0];
/// Mean shot energy per 1.5 s exposure at each Table I duty cycle (J).
pub const TABLE_ENERGY_J: [f64; 9] = [1.91, 3.50, 5.11, 6.75, 7.68, 8.29, 9.31, 10.03, 11.05];
/// Standard deviation of the shot energy at each Table I duty cycle (J).
pub const TABLE_ENERGY_SD_J: [f64; 9] = [0.016, 0.014, 0.033, 0.030, 0.064, 0.034, 0.120, 0.103, 0.237];

/// The range of P a crater model may have (`LtiParams::validate`; the step fit holds its
/// learned P there too).
pub const P_RANGE: [f64; 2] = [0.5, 100.0];

/// Smallest `ln(E/phi)` the energy-dependent width ([`LtiParams::width_exp`]) is taken
/// at: a shot this close to threshold cuts a few micrometres, and the power stays finite.
pub const WIDTH_LN_MIN: f32 = 1.0e-3;

/// Parameters of the super-Gaussian crater model (SPEC §2, reference-code fit).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LtiParams {
    /// Amplitude A (mm of depth per J above threshold).
    pub a_mm_per_j: f64,
    /// Beam spread sigma (mm).
    pub sigma_mm: f64,
    /// Sharpness P (1 = Gaussian).
    pub p: f64,
    /// Ablation threshold phi (J).
    pub phi_j: f64,
    /// Largest energy the planner may ask for (J); capped at the Table I maximum.
    pub e_max_j: f64,
    /// How the crater's width grows with energy: `sigma(E) = sigma_mm ln(E/phi)^width_exp`
    /// (so `sigma_mm` is the width at `E = e phi`, ~5.3 J on the paper's tissue). 0: one
    /// width for every energy, the paper's model. A beam whose fluence profile is a
    /// super-Gaussian of sharpness `P_b` cuts to the radius where its fluence falls to the
    /// threshold, `∝ ln(E/phi)^(1/(2 P_b))`; the model's own profile already gives
    /// `ln(E/phi)^(1/(2P))`, so a crater edge of sharpness `P_b` is
    /// `width_exp = 1/(2 P_b) - 1/(2P)`. Self-calibration learns it from the rescans.
    pub width_exp: f64,
}

impl Default for LtiParams {
    fn default() -> Self {
        LtiParams {
            a_mm_per_j: 0.333885,
            sigma_mm: 0.483187,
            p: 12.72661,
            phi_j: 1.939,
            e_max_j: 11.071,
            width_exp: 0.0,
        }
    }
}

impl LtiParams {
    /// The Gaussian baseline (P = 1) with the other parameters unchanged.
    pub fn gaussian(self) -> Self {
        LtiParams { p: 1.0, ..self }
    }

    /// Removed depth along the beam (mm) at beam-radial distance `r_mm` for energy `e_j`.
    pub fn depth_mm(&self, r_mm: f64, e_j: f64) -> f64 {
        let sigma = self.sigma_at_mm(e_j);
        let q = (r_mm * r_mm) / (2.0 * sigma * sigma);
        self.a_mm_per_j * (e_j * (-q.powf(self.p)).exp() - self.phi_j).max(0.0)
    }

    /// Depth on the beam axis (mm): `A (E - phi)`, or 0 below threshold.
    pub fn center_depth_mm(&self, e_j: f64) -> f64 {
        self.a_mm_per_j * (e_j - self.phi_j).max(0.0)
    }

    /// Energy (J) whose on-axis depth is `depth_mm`.
    pub fn energy_for_depth(&self, depth_mm: f64) -> f64 {
        self.phi_j + depth_mm.max(0.0) / self.a_mm_per_j
    }

    /// The crater's width sigma (mm) of a shot of energy `e_j`: `sigma_mm` when
    /// `width_exp` is 0, else `sigma_mm ln(E/phi)^width_exp` (`ln(E/phi)` held at
    /// [`WIDTH_LN_MIN`] or above).
    pub fn sigma_at_mm(&self, e_j: f64) -> f64 {
        if self.width_exp == 0.0 {
            return self.sigma_mm;
        }
        let l = (e_j / self.phi_j).ln().max(WIDTH_LN_MIN as f64);
        self.sigma_mm * l.powf(self.width_exp)
    }

    /// Crater radius (mm): the beam-radial distance at which the depth reaches 0,
    /// `r = sigma(E) * sqrt(2 * ln(E/phi)^(1/P))`; 0 when `E <= phi`.
    pub fn radius_mm(&self, e_j: f64) -> f64 {
        if e_j <= self.phi_j {
            return 0.0;
        }
        self.sigma_at_mm(e_j) * (2.0 * (e_j / self.phi_j).ln().powf(1.0 / self.p)).sqrt()
    }

    /// Checks the parameters are physical; `field` prefixes the names in the message.
    pub fn validate(&self) -> std::result::Result<(), (String, String, String)> {
        let checks: [(&str, f64, bool, &str); 6] = [
            ("a_mm_per_j", self.a_mm_per_j, self.a_mm_per_j > 0.0, "must be > 0"),
            ("sigma_mm", self.sigma_mm, self.sigma_mm > 0.0, "must be > 0"),
            (
                "p",
                self.p,
                self.p >= P_RANGE[0] && self.p <= P_RANGE[1],
                "must be in [0.5, 100]",
            ),
            ("phi_j", self.phi_j, self.phi_j > 0.0, "must be > 0"),
            ("e_max_j", self.e_max_j, self.e_max_j > self.phi_j, "must exceed phi_j"),
            (
                "width_exp",
                self.width_exp,
                self.width_exp.abs() <= 1.0,
                "must be in [-1, 1]",
            ),
        ];
        for (name, v, ok, why) in checks {
            if !v.is_finite() || !ok {
                return Err((name.into(), v.to_string(), why.into()));
            }
        }
        Ok(())
    }
}

fn interp(xs: &[f64], ys: &[f64], x: f64) -> f64 {
    let n = xs.len();
    if x <= xs[0] {
        return ys[0];
    }
    if x >= xs[n - 1] {
        return ys[n - 1];
    }
    let k = xs.windows(2).position(|w| x <= w[1]).unwrap_or(n - 2);
    let t = (x - xs[k]) / (xs[k + 1] - xs[k]);
    ys[k] + t * (ys[k + 1] - ys[k])
}

/// Mean shot energy (J) for a duty cycle, by linear interpolation of Table I.
/// Between 0 % and 20 % the energy falls linearly to 0 (below threshold: nothing cuts).
pub fn energy_from_duty(duty_pct: f64) -> Result<f64> {
    if !(0.0..=100.0).contains(&duty_pct) || !duty_pct.is_finite() {
        return Err(EngineError::ShotOutOfRange(format!(
            "duty_pct = {duty_pct}: must be in [0, 100]"
        )));
    }
    if duty_pct < TABLE_DUTY_PCT[0] {
        return Ok(TABLE_ENERGY_J[0] * duty_pct / TABLE_DUTY_PCT[0]);
    }
    Ok(interp(&TABLE_DUTY_PCT, &TABLE_ENERGY_J, duty_pct))
}

/// The duty cycle (%) whose Table I energy is `energy_j` (inverse of
/// [`energy_from_duty`]; the table is strictly increasing).
pub fn duty_from_energy(energy_j: f64) -> Result<f64> {
    if !(0.0..=TABLE_ENERGY_J[8] + 1e-9).contains(&energy_j) {
        return Err(EngineError::ShotOutOfRange(format!(
            "energy_j = {energy_j}: must be in [0, {}] (Table I at 100 % duty)",
            TABLE_ENERGY_J[8]
        )));
    }
    if energy_j < TABLE_ENERGY_J[0] {
        return Ok(TABLE_DUTY_PCT[0] * energy_j / TABLE_ENERGY_J[0]);
    }
    Ok(interp(&TABLE_ENERGY_J, &TABLE_DUTY_PCT, energy_j))
}

/// Standard deviation of the shot energy (J) at a duty cycle (Table I, interpolated).
pub fn energy_sd_j(duty_pct: f64) -> f64 {
    interp(&TABLE_DUTY_PCT, &TABLE_ENERGY_SD_J, duty_pct)
}

/// Unit beam direction for tilts `(tilt_x, tilt_y)` (rad) from vertical, pointing into the
/// tissue: `v = (-sin ty, sin tx cos ty, -cos tx cos ty)` (reference code).
pub fn beam_direction(tilt_x_rad: f32, tilt_y_rad: f32) -> [f32; 3] {
    let (sx, cx) = tilt_x_rad.sin_cos();
    let (sy, cy) = tilt_y_rad.sin_cos();
    [-sy, sx * cy, -cx * cy]
}

/// The laser as the engine uses it: the crater model plus the duty ↔ energy map of
/// Table I scaled to the exposure.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Laser {
    /// Crater model.
    pub lti: LtiParams,
    /// Exposure (s).
    pub exposure_s: f64,
    /// The planner's crater model has the incidence loss (SPEC §3): a sloped surface
    /// element receives the beam's energy times `|v · n|` and recedes along its normal
    /// (`kernels::Model::incidence`). The scenario's nominal laser has it off; the closed
    /// loop turns it on where its rig model has `incidence`.
    pub incidence: bool,
}

impl Laser {
    fn scale(&self) -> f64 {
        self.exposure_s / 1.5
    }
    /// Mean energy (J) at a duty cycle.
    pub fn energy_from_duty(&self, duty_pct: f64) -> Result<f64> {
        Ok(energy_from_duty(duty_pct)? * self.scale())
    }
    /// Duty cycle (%) for an energy.
    pub fn duty_from_energy(&self, energy_j: f64) -> Result<f64> {
        duty_from_energy(energy_j / self.scale())
    }
    /// The duty cycle (%) of an energy the planner sampled in `(phi, ceiling]`: an f32
    /// energy can lie a rounding error above 100 % duty, so the duty is clamped to
    /// [0, 100].
    pub fn duty_for_planned_energy(&self, energy_j: f32) -> f64 {
        let e = (energy_j as f64 / self.scale()).clamp(0.0, TABLE_ENERGY_J[8]);
        duty_from_energy(e).unwrap_or(100.0)
    }
    /// The mean energy (J) a shot delivers: its duty cycle's Table I energy.
    pub fn energy_j(&self, shot: &Shot) -> Result<f64> {
        self.energy_from_duty(shot.duty_pct)
    }
    /// Energy sd (J) at a duty cycle.
    pub fn energy_sd_j(&self, duty_pct: f64) -> f64 {
        energy_sd_j(duty_pct) * self.scale()
    }
    /// Highest energy a shot may carry (J): `e_max_j`, capped at 100 % duty.
    pub fn energy_ceiling_j(&self) -> f64 {
        self.lti.e_max_j.min(TABLE_ENERGY_J[8] * self.scale())
    }
    /// The crater model with `e_max_j` capped at [`Self::energy_ceiling_j`]: what the
    /// planner samples energies under.
    pub fn lti_capped(&self) -> LtiParams {
        LtiParams {
            e_max_j: self.energy_ceiling_j(),
            ..self.lti
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // Hand-worked values for the reference parameters (A = 0.333885, sigma = 0.483187,
    // P = 12.72661, phi = 1.939):
    //   centre, E = 7.93 J:  d = A (E - phi) = 0.333885 * 5.991 = 2.000305 mm
    //   r = sigma (q = 1/2): (1/2)^P = 2^-12.72661 = 1.4737e-4 -> exp(-1.4737e-4)
    //        = 0.99985264, d = A (7.93 * 0.99985264 - 1.939) = 1.999915 mm
    //   r = sqrt(2) sigma (q = 1): exp(-1) = 0.36787944,
    //        d = A (7.93 * 0.36787944 - 1.939) = A (2.917284 - 1.939) = 0.326633 mm
    //   r = 1.2 sqrt(2) sigma (q = 1.44): 1.44^P = exp(12.72661 * 0.3646431) = 103.6..,
    //        exp(-103.6) ~ 0 -> d = 0 (below threshold)
    #[test]
    fn super_gaussian_depths_match_hand_values() {
        let m = LtiParams::default();
        let s = m.sigma_mm;
        assert!((m.depth_mm(0.0, 7.93) - 2.000305).abs() < 2e-6);
        assert!((m.depth_mm(s, 7.93) - 1.999915).abs() < 2e-6);
        assert!((m.depth_mm(2f64.sqrt() * s, 7.93) - 0.326633).abs() < 2e-6);
        assert_eq!(m.depth_mm(1.2 * 2f64.sqrt() * s, 7.93), 0.0);
        // Below threshold nothing cuts, anywhere.
        assert_eq!(m.depth_mm(0.0, 1.9), 0.0);
    }

    // Gaussian (P = 1), E = 11.05 J: centre d = A (11.05 - 1.939) = 3.042027 mm;
    // r = sigma: exp(-1/2) = 0.60653066, d = A (6.702164 - 1.939) = 1.590349 mm;
    // r = 2 sigma: exp(-2) = 0.13533528, d = A (1.495455 - 1.939) = 0 (below phi).
    #[test]
    fn gaussian_depths_match_hand_values() {
        let m = LtiParams::default().gaussian();
        let s = m.sigma_mm;
        assert!((m.depth_mm(0.0, 11.05) - 3.042027).abs() < 2e-6);
        assert!((m.depth_mm(s, 11.05) - 1.590349).abs() < 2e-6);
        assert_eq!(m.depth_mm(2.0 * s, 11.05), 0.0);
    }

    #[test]
    fn radius_is_where_depth_vanishes() {
        for m in [LtiParams::default(), LtiParams::default().gaussian()] {
            for e in [2.5, 5.0, 11.0] {
                let r = m.radius_mm(e);
                assert!(m.depth_mm(r * 0.999, e) > 0.0);
                assert!(m.depth_mm(r * 1.001, e) == 0.0);
            }
        }
        // Reference values: r(E_max = 11.071) = 0.6984 mm for the super-Gaussian.
        assert!((LtiParams::default().radius_mm(11.071) - 0.6984).abs() < 5e-4);
    }

    #[test]
    fn duty_table_interpolates_and_inverts() {
        assert!((energy_from_duty(55.0).unwrap() - (6.75 + 7.68) / 2.0).abs() < 1e-12);
        assert_eq!(energy_from_duty(100.0).unwrap(), 11.05);
        for d in [5.0, 20.0, 33.3, 62.0, 99.0] {
            let e = energy_from_duty(d).unwrap();
            assert!((duty_from_energy(e).unwrap() - d).abs() < 1e-9);
        }
        assert!(energy_from_duty(101.0).is_err());
        assert!(energy_from_duty(f64::NAN).is_err());
        assert!(duty_from_energy(12.0).is_err());
        assert!((energy_sd_j(85.0) - 0.1115).abs() < 1e-12);
    }

    #[test]
    fn planned_energies_round_trip_through_the_duty_cycle_bit_for_bit() {
        // The planner samples f32 energies; a shot carries the duty cycle; the model cuts
        // with the duty's energy again. The round trip must give back the same f32.
        for exposure_s in [1.5, 1.0, 2.0] {
            let laser = Laser {
                lti: LtiParams::default(),
                exposure_s,
                incidence: false,
            };
            let top = laser.energy_ceiling_j() as f32;
            for k in 0..=1000 {
                let e = 1.939f32 + (top - 1.939) * k as f32 / 1000.0;
                let duty = laser.duty_for_planned_energy(e);
                assert!((0.0..=100.0).contains(&duty), "{duty}");
                let back = laser.energy_from_duty(duty).unwrap() as f32;
                assert_eq!(back, e, "exposure {exposure_s} s, energy {e}");
            }
        }
    }

    #[test]
    fn beam_direction_is_unit_and_vertical_at_zero_tilt() {
        assert_eq!(beam_direction(0.0, 0.0), [0.0, 0.0, -1.0]);
        let v = beam_direction(0.1, -0.15);
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        assert!((n - 1.0).abs() < 1e-6);
        assert!(v[0] > 0.0 && v[1] > 0.0 && v[2] < 0.0);
    }
}
