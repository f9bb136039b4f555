//! The plant's settings: the scenario table `[plant]` (every field documented in
//! `scenarios/README.md`), with SPEC §3's defaults and, for the effects SPEC §3 does not
//! fix, defaults that are either read from the paper or stated as assumptions here.

use serde::{Deserialize, Serialize};

/// Which systematic effects the plant applies (`plant.bias`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Bias {
    /// The rig as configured: every effect switched on in `[plant]` applies.
    #[default]
    Rig,
    /// A control: the planner's own crater family with zero-mean noise only (energy noise,
    /// symmetric shape spread, pointing jitter, scan speckle and repositioning); no session
    /// pointing offset, debris, defocus, incidence loss, tilt shift, heat or drift.
    None,
}

/// The family of the plant's craters (`plant.crater`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CraterFamily {
    /// Not the planner's: a floor that bows down toward the centre, a raised-cosine wall
    /// (rounded at both rim and floor, sloped), a radius and wall share that depend on the
    /// energy as Table II's fits at 30–90 % duty do, and an elliptical footprint
    /// (see [`super::crater`]).
    #[default]
    Tapered,
    /// The planner's super-Gaussian (SPEC §2) with per-shot spread `shape_sd`.
    Model,
}

/// How the energy reaching a sloped surface element cuts it (`plant.incidence_law`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IncidenceLaw {
    /// Steady-state ablation along the surface normal: the fluence per unit surface area
    /// is `F |v·n|`, the element recedes along `n` by `A (E |v·n| − φ)`, which is
    /// `A (E − φ / |v·n|)` along the beam; the slope is the surface's own at the grid's
    /// resolution, with the upwind choice of a receding front (see [`super::cut`]).
    #[default]
    NormalRecession,
    /// The earlier law, kept for comparison: the height falls by `A (E cos θ − φ)` along
    /// the beam, the normal from central differences over ±0.45 mm.
    CosFluence,
}

/// How the tapered crater's radius grows with energy (`plant.crater_radius_law`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CraterRadiusLaw {
    /// The edge is where the beam's own fluence profile, a super-Gaussian of sharpness
    /// `crater_edge_sharpness`, falls to the threshold:
    /// `R(E) = R_hi (ln(E/φ) / ln(E_max/φ))^(1 / (2 P_b))`.
    #[default]
    Fluence,
    /// The earlier law, kept for comparison: `R(E) = R_hi (1 − (φ/E)²)`.
    Quadratic,
}

/// Plant settings (scenario table `[plant]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantParams {
    /// `rig` (every effect as configured) or `none` (zero-mean noise only).
    pub bias: Bias,
    /// Shot energy noise with the Table I sd of its duty cycle.
    pub energy_noise: bool,
    /// The crater family: `tapered` (the plant's own) or `model` (the planner's).
    pub crater: CraterFamily,
    /// Per-shot crater shape spread (either family).
    pub shape_spread: bool,
    /// Shape sd `[A (mm/J), sigma (mm), P]` of the `model` family (Table II).
    pub shape_sd: [f64; 3],
    /// `tapered`: the radius at the laser's largest energy, `R_hi` (mm) (see
    /// `crater_radius_law`).
    pub crater_radius_mm: f64,
    /// `tapered`: the wall's share of the radius at high energy, `w_hi`; at energy `E` it
    /// is `w_hi + (1 - w_hi) (phi/E)^2`.
    pub crater_wall: f64,
    /// `tapered`: how much shallower the floor is at the wall's foot than on the axis
    /// (share of the axis depth).
    pub crater_floor: f64,
    /// `tapered`: A (mm/J): the axis depth is `A (E - phi)`.
    pub crater_a_mm_per_j: f64,
    /// `tapered`: how the radius grows with energy (`fluence` or `quadratic`).
    pub crater_radius_law: CraterRadiusLaw,
    /// `tapered`, `fluence` radius law: sharpness `P_b` of the beam's fluence profile.
    pub crater_edge_sharpness: f64,
    /// `tapered`: the tissue's true ablation threshold (J). The planner's model has the
    /// paper's 1.939 J; the paper's 20 % duty shots (1.91 ± 0.016 J) cut, so the true one
    /// lies below them: 1.88 J is ~2 sd below their mean (about 97 % of them cut), the
    /// threshold nearest the paper's that lets them.
    pub threshold_j: f64,
    /// `tapered`: plume shielding `E_s` (J): the depth per joule above threshold is
    /// `A / (1 + E / E_s)` (0 = none).
    pub crater_shielding_j: f64,
    /// `tapered`: per-shot sd of `[A (mm/J), R_hi (share), w_hi]`.
    pub crater_sd: [f64; 3],
    /// Sd of the session's footprint ellipticity `e` (axes `1 ± e`, random orientation).
    pub crater_ellipticity_sd: f64,
    /// Session pointing offset: `[mean, sd]` of its magnitude (mm), drawn once per run in a
    /// random direction; `[0, 0]` = off.
    pub pointing_mm: [f64; 2],
    /// Per-shot pointing jitter: sd per axis (mm); 0 = off.
    pub pointing_jitter_mm: f64,
    /// A tilted beam moves the ablated surface along the beam: laterally by `d sin(tilt)`.
    pub tilt_shift: bool,
    /// Fluence falls with the cosine of the angle between the beam and the local surface
    /// normal.
    pub incidence: bool,
    /// How the incidence cuts: `normal_recession` (default) or `cos_fluence` (earlier).
    pub incidence_law: IncidenceLaw,
    /// Every shot delivers this times its duty cycle's Table I energy (a power meter off
    /// by this factor; a mis-specification case, 1 by default).
    pub energy_scale: f64,
    /// Every crater is this times as wide (R_hi of `tapered`, sigma of `model`; a
    /// mis-specification case, 1 by default).
    pub crater_width_scale: f64,
    /// Rayleigh range z_R (mm); 0 turns defocus off.
    pub rayleigh_range_mm: f64,
    /// Height of the focal plane (mm).
    pub focus_z_mm: f64,
    /// Fraction of transmission lost per shot to debris on the window.
    pub debris_loss_per_shot: f64,
    /// The window is cleaned every this many shots (0 = never).
    pub clean_every: usize,
    /// Heat build-up: a crater is deepened by `1 + heat_gain · H`, `H` (at most 1) the
    /// residual heat of earlier shots at its aim point; 0 = off.
    pub heat_gain: f64,
    /// Thermal diffusivity of the tissue (mm²/s).
    pub heat_diffusivity_mm2_per_s: f64,
    /// Sd of a shot's heated zone when it ends (mm).
    pub heat_radius_mm: f64,
    /// Earlier shots count for the heat only within this many seconds.
    pub heat_window_s: f64,
    /// Time from one shot's start to the next's (s): exposure, arming, the arm's move.
    pub shot_period_s: f64,
    /// Time a rescan takes (s).
    pub scan_duration_s: f64,
    /// Slow energy drift: sd of the session's drift rate (% per minute); 0 = off.
    pub drift_sd_pct_per_min: f64,
    /// The drift never exceeds this (%).
    pub drift_max_pct: f64,
    /// OCT speckle sd per cell (mm).
    pub speckle_sd_mm: f64,
    /// OCT repositioning error `[mean, sd]` of its magnitude (mm).
    pub reposition_mm: [f64; 2],
}

impl Default for PlantParams {
    fn default() -> Self {
        PlantParams {
            bias: Bias::Rig,
            energy_noise: true,
            crater: CraterFamily::Tapered,
            shape_spread: true,
            shape_sd: [0.048, 0.054, 7.52],
            crater_radius_mm: 0.75,
            crater_wall: 0.06,
            crater_floor: 0.10,
            crater_a_mm_per_j: 0.42,
            crater_radius_law: CraterRadiusLaw::Fluence,
            crater_edge_sharpness: 3.0,
            threshold_j: 1.88,
            crater_shielding_j: 25.0,
            crater_sd: [0.04, 0.06, 0.08],
            crater_ellipticity_sd: 0.04,
            pointing_mm: [0.161, 0.031],
            pointing_jitter_mm: 0.015,
            tilt_shift: true,
            incidence: true,
            incidence_law: IncidenceLaw::NormalRecession,
            energy_scale: 1.0,
            crater_width_scale: 1.0,
            rayleigh_range_mm: 13.5,
            focus_z_mm: 0.0,
            debris_loss_per_shot: 0.03,
            clean_every: 5,
            heat_gain: 0.5,
            heat_diffusivity_mm2_per_s: 0.14,
            heat_radius_mm: 0.4,
            heat_window_s: 30.0,
            shot_period_s: 3.0,
            scan_duration_s: 30.0,
            drift_sd_pct_per_min: 0.5,
            drift_max_pct: 5.0,
            speckle_sd_mm: 0.02,
            reposition_mm: [0.071, 0.009],
        }
    }
}

impl PlantParams {
    /// Every deviation off: the plant equals the planner's model. (`bias` is `rig`, so an
    /// effect switched on over these settings applies.)
    pub fn ideal() -> Self {
        PlantParams {
            bias: Bias::Rig,
            energy_noise: false,
            crater: CraterFamily::Model,
            shape_spread: false,
            shape_sd: [0.0; 3],
            crater_sd: [0.0; 3],
            crater_ellipticity_sd: 0.0,
            pointing_mm: [0.0, 0.0],
            pointing_jitter_mm: 0.0,
            tilt_shift: false,
            incidence: false,
            rayleigh_range_mm: 0.0,
            debris_loss_per_shot: 0.0,
            clean_every: 0,
            heat_gain: 0.0,
            drift_sd_pct_per_min: 0.0,
            speckle_sd_mm: 0.0,
            reposition_mm: [0.0, 0.0],
            ..PlantParams::default()
        }
    }

    /// The settings the plant really applies: with `bias = "none"`, every systematic
    /// effect off (see [`Bias::None`]); otherwise `self`.
    pub fn effective(&self) -> Self {
        match self.bias {
            Bias::Rig => self.clone(),
            Bias::None => PlantParams {
                crater: CraterFamily::Model,
                crater_ellipticity_sd: 0.0,
                pointing_mm: [0.0, 0.0],
                tilt_shift: false,
                incidence: false,
                rayleigh_range_mm: 0.0,
                debris_loss_per_shot: 0.0,
                heat_gain: 0.0,
                drift_sd_pct_per_min: 0.0,
                energy_scale: 1.0,
                crater_width_scale: 1.0,
                ..self.clone()
            },
        }
    }

    /// The most the heat build-up can deepen a crater, as a share (`heat_gain · H_max`):
    /// `H` is largest when every earlier shot of the window hit the same spot at the
    /// largest energy, one `shot_period_s` apart (rescans only add time).
    pub fn heat_bound(&self) -> f64 {
        if self.heat_gain <= 0.0 {
            return 0.0;
        }
        let s0 = self.heat_radius_mm * self.heat_radius_mm;
        let dt = self.shot_period_s.max(1e-3);
        let n = (self.heat_window_s / dt).ceil().min(100_000.0) as usize;
        let h: f64 = (1..=n)
            .map(|k| (s0 / (s0 + 2.0 * self.heat_diffusivity_mm2_per_s * k as f64 * dt)).powf(1.5))
            .sum();
        self.heat_gain * h.min(1.0)
    }

    /// Checks every field; the error is `(field, value, reason)`.
    pub fn validate(&self) -> Result<(), (String, String, String)> {
        let nonneg = |v: f64| v.is_finite() && v >= 0.0;
        let err = |f: &str, v: String, r: &str| Err((f.to_string(), v, r.to_string()));
        for (k, v) in self.shape_sd.iter().enumerate() {
            if !nonneg(*v) {
                return err(&format!("shape_sd[{k}]"), v.to_string(), "must be >= 0");
            }
        }
        for (k, (v, hi)) in self.crater_sd.iter().zip([0.2, 0.3, 0.3]).enumerate() {
            if !nonneg(*v) || *v > hi {
                return err(
                    &format!("crater_sd[{k}]"),
                    v.to_string(),
                    &format!("must be in [0, {hi}]"),
                );
            }
        }
        let ranges: [(&str, f64, f64, f64); 17] = [
            ("crater_edge_sharpness", self.crater_edge_sharpness, 0.5, 50.0),
            ("threshold_j", self.threshold_j, 0.1, 10.0),
            ("crater_shielding_j", self.crater_shielding_j, 0.0, 1000.0),
            ("energy_scale", self.energy_scale, 0.1, 10.0),
            ("crater_width_scale", self.crater_width_scale, 0.1, 10.0),
            ("crater_radius_mm", self.crater_radius_mm, 0.05, 5.0),
            ("crater_wall", self.crater_wall, 0.02, 1.0),
            ("crater_floor", self.crater_floor, 0.0, 0.5),
            ("crater_a_mm_per_j", self.crater_a_mm_per_j, 0.01, 5.0),
            ("crater_ellipticity_sd", self.crater_ellipticity_sd, 0.0, 0.2),
            ("pointing_jitter_mm", self.pointing_jitter_mm, 0.0, 1.0),
            ("heat_gain", self.heat_gain, 0.0, 2.0),
            ("shot_period_s", self.shot_period_s, 0.0, 3600.0),
            ("scan_duration_s", self.scan_duration_s, 0.0, 3600.0),
            ("drift_sd_pct_per_min", self.drift_sd_pct_per_min, 0.0, 10.0),
            ("drift_max_pct", self.drift_max_pct, 0.0, 50.0),
            ("speckle_sd_mm", self.speckle_sd_mm, 0.0, 1.0),
        ];
        for (name, v, lo, hi) in ranges {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                return err(name, v.to_string(), &format!("must be in [{lo}, {hi}]"));
            }
        }
        for (name, v) in [
            ("heat_diffusivity_mm2_per_s", self.heat_diffusivity_mm2_per_s),
            ("heat_radius_mm", self.heat_radius_mm),
            ("heat_window_s", self.heat_window_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return err(name, v.to_string(), "must be > 0");
            }
        }
        for (name, pair) in [("pointing_mm", self.pointing_mm), ("reposition_mm", self.reposition_mm)] {
            for (k, v) in pair.iter().enumerate() {
                if !nonneg(*v) || *v > 5.0 {
                    return err(&format!("{name}[{k}]"), v.to_string(), "must be in [0, 5] mm");
                }
            }
        }
        if !nonneg(self.rayleigh_range_mm) {
            return err(
                "rayleigh_range_mm",
                self.rayleigh_range_mm.to_string(),
                "must be >= 0 (0 = no defocus)",
            );
        }
        if !self.focus_z_mm.is_finite() {
            return err("focus_z_mm", self.focus_z_mm.to_string(), "must be finite");
        }
        if !(nonneg(self.debris_loss_per_shot) && self.debris_loss_per_shot < 1.0) {
            return err(
                "debris_loss_per_shot",
                self.debris_loss_per_shot.to_string(),
                "must be in [0, 1)",
            );
        }
        Ok(())
    }
}
