//! The plant: what really happens to the tissue (SPEC §3), for closed-loop simulation.
//!
//! The planner predicts with the nominal model (`kernels`); the plant is a separate model
//! of the rig and the tissue, written apart from the planner's kernels ([`cut`],
//! [`crater`]), so that a simulated run tests the planner against something it does not
//! contain. Every effect can be switched off in `[plant]`; [`PlantParams::ideal`] switches
//! all of them off (the plant then cuts the planner's crater), `bias = "none"` keeps only
//! zero-mean noise ([`PlantParams::effective`]).
//!
//! Effects and where their defaults come from (SPEC §3 unless said otherwise):
//! - **Energy noise**: normal with the Table I sd of the duty cycle.
//! - **Crater shape**: the [`crater`] module's tapered family, not the planner's
//!   super-Gaussian (chosen to follow Table II's fits, see there); per-shot spread of its
//!   `A`, radius and wall share (`crater_sd`, chosen so that the fitted super-Gaussian
//!   parameters spread about as Table II's do); a session ellipticity `N(0, 0.04)` in a
//!   random orientation (an assumption: a multimode fibre's spot is round to a few
//!   per cent). The `model` family draws A, sigma, P with the Table II sd, each truncated
//!   symmetrically (±2.5 sd, and for P no further than P − 1 below the mean) so that the
//!   spread has zero mean.
//! - **Pointing**: the session offset, magnitude `N(0.161, 0.031)` mm in a uniformly random
//!   direction, plus per-shot jitter of sd 0.015 mm per axis (the UR5e's ±0.03 mm read as
//!   2σ; an assumption).
//! - **Tilt shift**: the ablated surface moves along the tilted beam ([`cut`]).
//! - **Incidence**: the energy reaching a surface element falls with `cos` of the angle
//!   between the beam and its normal (the projected-area law of fluence).
//! - **Defocus**: at depth `dz` below the focal plane the beam radius grows to
//!   `w = w0 sqrt(1 + (dz/z_R)^2)`: the energy is scaled by `(w0/w)^2`, the crater's radius
//!   (`model`: sigma) by `w/w0`.
//! - **Debris**: the k-th shot since the last window cleaning passes `(1 - loss)^k`.
//! - **Heat build-up**: the residual temperature of earlier shot `j` at the new aim point,
//!   as a share of its peak, is that of a Gaussian heated zone of sd `s0` spreading by
//!   diffusion: `(E_j/E_max) (s0²/s²)^(3/2) exp(-r²/(2 s²))`, `s² = s0² + 2 α Δt`, with
//!   `α = 0.14 mm²/s` (water and soft tissue, ~1.4e-7 m²/s) and `s0 = 0.4 mm` (about the
//!   crater's radius; an assumption); `H` is their sum over the shots of the last
//!   `heat_window_s`, at most 1, and the crater is deepened by `1 + heat_gain H`. The gain
//!   0.5 is an assumption (preheating alone saves the sensible share of the ablation
//!   enthalpy, ~15 % for water at 80 K; heat-damaged tissue also absorbs more); the paper
//!   gives no figure. The time of a shot is its index times `shot_period_s` (3 s: the
//!   1.5 s exposure, the daemon's 0.2 s arming, ~1.3 s for the arm's move; an assumption)
//!   plus `scan_duration_s` (30 s; an assumption) per rescan.
//! - **Drift**: the delivered energy drifts by `rate × t`, at most `drift_max_pct` (5 %),
//!   with the session's rate `N(0, 0.5 %/min)` — both signs (an assumption: fibre lasers
//!   without power feedback drift by a few per cent over minutes as they warm).
//! - **Measurement**: a rescan is the true surface resampled at a lateral offset of length
//!   `N(0.071, 0.009)` mm in a random direction (OCT repositioning), plus normal speckle.
//!
//! Randomness ([`draws`]): every draw is keyed by `(seed, stream, index)` — shot index,
//! scan index, or 0 for the session — so feedforward and feedback runs on one seed see
//! the same plant at shot `k` (common random numbers).

pub mod crater;
pub mod cut;
pub mod draws;
mod params;

pub use params::{Bias, CraterFamily, CraterRadiusLaw, IncidenceLaw, PlantParams};

use crate::error::Result;
use crate::model::heightfield::Heightfield;
use crate::model::lti::{Laser, LtiParams};
use crate::model::shot::Shot;
use crater::CraterShape;
use cut::{Beam, CutEffects};
use draws::{Draws, Stream};
use serde::Serialize;

/// What reached the tissue when the plant fired a commanded shot.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Delivery {
    /// Where the beam axis really passed (mm).
    pub x_mm: f32,
    /// Where the beam axis really passed (mm).
    pub y_mm: f32,
    /// Energy that reached the tissue after noise, debris, defocus and drift (J).
    pub delivered_j: f64,
    /// Window transmission at this shot.
    pub transmission: f64,
    /// The crater's depth multiplier from heat build-up (1 = none).
    pub heat_gain: f64,
}

/// An earlier shot, for the heat build-up.
#[derive(Clone, Copy, Debug)]
struct Fired {
    t_s: f64,
    x_mm: f64,
    y_mm: f64,
    energy_j: f64,
}

/// The simulated tissue and rig.
pub struct Plant {
    params: PlantParams,
    laser: Laser,
    /// The true surface.
    pub surface: Heightfield,
    seed: u64,
    shots: u64,
    scans: u64,
    t_s: f64,
    since_clean: usize,
    offset_mm: [f64; 2],
    ellipse: (f64, f64),
    drift_per_s: f64,
    recent: Vec<Fired>,
    /// Sum of delivered / nominal energy over the shots fired, and their count.
    energy_ratio: (f64, usize),
}

impl Plant {
    /// A plant over the initial surface with `params` (their [`PlantParams::effective`]
    /// settings apply), drawing from `seed` (session draws: pointing offset, ellipticity,
    /// drift rate).
    pub fn new(z0: Heightfield, params: PlantParams, laser: Laser, seed: u64) -> Self {
        let params = params.effective();
        let mut d = Draws::new(seed, Stream::Session, 0);
        let offset_mm = lateral(&mut d, params.pointing_mm);
        let e = (d.normal() * params.crater_ellipticity_sd).abs().min(0.3);
        let angle = d.uniform() * std::f64::consts::PI;
        let rate = d.normal() * params.drift_sd_pct_per_min / 100.0 / 60.0;
        Plant {
            params,
            laser,
            surface: z0,
            seed,
            shots: 0,
            scans: 0,
            t_s: 0.0,
            since_clean: 0,
            offset_mm,
            ellipse: (e, angle),
            drift_per_s: rate,
            recent: Vec::new(),
            energy_ratio: (0.0, 0),
        }
    }

    /// The session's pointing offset (mm, tissue frame): where a beam aimed at `(x, y)`
    /// lands, less `(x, y)`, before the per-shot jitter.
    pub fn pointing_offset_mm(&self) -> [f64; 2] {
        self.offset_mm
    }

    /// The mean ratio of delivered to nominal energy over the shots fired so far (noise,
    /// window debris, defocus, drift); 1 before the first shot.
    pub fn energy_scale(&self) -> f64 {
        match self.energy_ratio {
            (_, 0) => 1.0,
            (sum, n) => sum / n as f64,
        }
    }

    /// The plant's clock (s): shots and rescans so far.
    pub fn time_s(&self) -> f64 {
        self.t_s
    }

    /// The energy drift's factor at the plant's current time.
    pub fn drift_factor(&self) -> f64 {
        let m = self.params.drift_max_pct / 100.0;
        1.0 + (self.drift_per_s * self.t_s).clamp(-m, m)
    }

    /// The plant's settings (the effective ones).
    pub fn params(&self) -> &PlantParams {
        &self.params
    }

    /// The laser the plant fires.
    pub fn laser(&self) -> &Laser {
        &self.laser
    }

    /// Fires one commanded shot into the true surface. An error only for a duty cycle
    /// outside [0, 100] (nothing is cut then).
    pub fn fire(&mut self, shot: &Shot) -> Result<Delivery> {
        let nominal = self.laser.energy_j(shot)?;
        Ok(self.fire_with_energy(shot, nominal))
    }

    /// This shot's crater shape (per-shot spread drawn from its index).
    fn shape(&self, index: u64) -> CraterShape {
        let p = &self.params;
        let mut s = CraterShape {
            family: p.crater,
            a_mm_per_j: p.crater_a_mm_per_j,
            radius_hi_mm: p.crater_radius_mm,
            wall: p.crater_wall,
            floor: p.crater_floor,
            radius_law: p.crater_radius_law,
            edge_sharpness: p.crater_edge_sharpness,
            e_hi_j: self.laser.lti.e_max_j,
            shielding_j: p.crater_shielding_j,
            lti: match p.crater {
                // The tissue's own threshold; the model family is the planner's.
                CraterFamily::Tapered => LtiParams {
                    phi_j: p.threshold_j,
                    ..self.laser.lti
                },
                CraterFamily::Model => self.laser.lti,
            },
            ellipticity: self.ellipse.0,
            ellipse_angle_rad: self.ellipse.1,
        };
        s.radius_hi_mm *= p.crater_width_scale;
        s.lti.sigma_mm *= p.crater_width_scale;
        if !p.shape_spread {
            return s;
        }
        let mut d = Draws::new(self.seed, Stream::ShotShape, index);
        match p.crater {
            CraterFamily::Tapered => {
                let sd = p.crater_sd;
                s.a_mm_per_j = d.normal_sym(s.a_mm_per_j, sd[0], 2.5);
                s.radius_hi_mm *= d.normal_sym(1.0, sd[1], 2.5);
                let w = p.crater_wall;
                // Symmetric about w_hi, and inside (0, 1].
                let lim = (2.5f64)
                    .min((w - 0.02) / sd[2].max(1e-12))
                    .min((1.0 - w) / sd[2].max(1e-12));
                s.wall = d.normal_sym(w, sd[2], lim.max(0.0));
            }
            CraterFamily::Model => {
                let sd = p.shape_sd;
                let l = &mut s.lti;
                l.a_mm_per_j = d.normal_sym(l.a_mm_per_j, sd[0], 2.5);
                l.sigma_mm = d.normal_sym(l.sigma_mm, sd[1], 2.5);
                let lim = (2.5f64).min((l.p - 1.0) / sd[2].max(1e-12));
                l.p = d.normal_sym(l.p, sd[2], lim.max(0.0));
            }
        }
        s
    }

    /// The residual heat `H` (0 to 1) of the shots of the last `heat_window_s` at `(x, y)`.
    fn heat(&self, x: f64, y: f64) -> f64 {
        let p = &self.params;
        let e_ref = self.laser.lti.e_max_j.max(1e-9);
        let s0 = p.heat_radius_mm * p.heat_radius_mm;
        let h: f64 = self
            .recent
            .iter()
            .map(|f| {
                let s2 = s0 + 2.0 * p.heat_diffusivity_mm2_per_s * (self.t_s - f.t_s).max(0.0);
                let r2 = (x - f.x_mm).powi(2) + (y - f.y_mm).powi(2);
                f.energy_j / e_ref * (s0 / s2).powf(1.5) * (-r2 / (2.0 * s2)).exp()
            })
            .sum();
        h.min(1.0)
    }

    /// Fires a shot whose nominal energy is `nominal_j` rather than its duty cycle's (an
    /// exposure cut short delivers less); the plant's effects apply on top.
    pub fn fire_with_energy(&mut self, shot: &Shot, nominal_j: f64) -> Delivery {
        let k = self.shots;
        let p = self.params.clone();
        let mut shape = self.shape(k);
        let duty = shot.duty_pct.clamp(0.0, 100.0);
        let mut e = if p.energy_noise {
            let mut d = Draws::new(self.seed, Stream::ShotEnergy, k);
            (nominal_j * p.energy_scale + self.laser.energy_sd_j(duty) * d.normal()).max(0.0)
        } else {
            nominal_j * p.energy_scale
        };
        let mut d = Draws::new(self.seed, Stream::ShotPointing, k);
        let j = p.pointing_jitter_mm;
        let (jx, jy) = (j * d.normal(), j * d.normal());
        let (x, y) = (shot.x_mm + self.offset_mm[0] + jx, shot.y_mm + self.offset_mm[1] + jy);
        if p.rayleigh_range_mm > 0.0 {
            let dz = p.focus_z_mm - self.surface.sample(x, y) as f64;
            let w_ratio = (1.0 + (dz / p.rayleigh_range_mm).powi(2)).sqrt();
            e /= w_ratio * w_ratio;
            shape.radius_hi_mm *= w_ratio;
            shape.lti.sigma_mm *= w_ratio;
        }
        let transmission = (1.0 - p.debris_loss_per_shot).powi(self.since_clean as i32);
        e *= transmission * self.drift_factor();
        self.since_clean += 1;
        if p.clean_every > 0 && self.since_clean >= p.clean_every {
            self.since_clean = 0;
        }
        let heat_gain = if p.heat_gain > 0.0 {
            let (t, window) = (self.t_s, p.heat_window_s);
            self.recent.retain(|f| t - f.t_s < window);
            1.0 + p.heat_gain * self.heat(x, y)
        } else {
            1.0
        };
        let dir = crate::model::lti::beam_direction(shot.tilt_x_rad as f32, shot.tilt_y_rad as f32);
        let beam = Beam {
            aim_mm: [x, y, shot.z_mm],
            dir: [dir[0] as f64, dir[1] as f64, dir[2] as f64],
            energy_j: e,
            depth_gain: heat_gain,
        };
        let fx = CutEffects {
            tilt_shift: p.tilt_shift,
            incidence: p.incidence,
            law: p.incidence_law,
        };
        cut::cut(&mut self.surface, &beam, &shape, fx);
        if p.heat_gain > 0.0 {
            self.recent.push(Fired {
                t_s: self.t_s,
                x_mm: x,
                y_mm: y,
                energy_j: e,
            });
        }
        if nominal_j > 0.0 {
            self.energy_ratio.0 += e / nominal_j;
            self.energy_ratio.1 += 1;
        }
        self.shots += 1;
        self.t_s += p.shot_period_s;
        Delivery {
            x_mm: x as f32,
            y_mm: y as f32,
            delivered_j: e,
            transmission,
            heat_gain,
        }
    }

    /// Lets `seconds` pass on the plant's clock (a rescan by another scanner).
    pub fn wait(&mut self, seconds: f64) {
        self.t_s += seconds.max(0.0);
    }

    /// Index of the next rescan, and counts it: its draws are keyed by it, and the clock
    /// advances by `scan_duration_s`.
    fn next_scan(&mut self) -> u64 {
        let k = self.scans;
        self.scans += 1;
        self.wait(self.params.scan_duration_s);
        k
    }

    /// Counts a rescan (its draws are keyed by its index, the clock advances by
    /// `scan_duration_s`) and draws where the probe landed: the lateral repositioning
    /// error `(dx, dy)` (mm) of `reposition_mm`, so that the scan at nominal `(x, y)` images
    /// the tissue at `(x + dx, y + dy)`. Every simulated scan draws it here, once.
    pub fn next_scan_offset(&mut self) -> (u64, [f64; 2]) {
        let k = self.next_scan();
        let d = lateral(
            &mut Draws::new(self.seed, Stream::ScanPosition, k),
            self.params.reposition_mm,
        );
        (k, d)
    }

    /// The plant's own rescan (`[scan] source = "plant"`): the true surface with the
    /// repositioning error ([`Plant::next_scan_offset`]) and speckle of sd `speckle_sd_mm`.
    pub fn scan(&mut self) -> Heightfield {
        let (k, [dx, dy]) = self.next_scan_offset();
        let sd = self.params.speckle_sd_mm;
        let g = self.surface.grid;
        let mut out = self.surface.clone();
        if dx != 0.0 || dy != 0.0 {
            for iy in 0..g.ny {
                for ix in 0..g.nx {
                    out.z_mm[g.index(ix, iy)] = self.surface.sample(g.x_mm(ix) + dx, g.y_mm(iy) + dy);
                }
            }
        }
        if sd > 0.0 {
            let mut d = Draws::new(self.seed, Stream::ScanSpeckle, k);
            for z in &mut out.z_mm {
                *z += (sd * d.normal()) as f32;
            }
        }
        out
    }
}

/// A lateral vector of magnitude `N(mean, sd)` (at least 0) in a uniformly random
/// direction; `(0, 0)` when both are 0.
fn lateral(d: &mut Draws, mean_sd: [f64; 2]) -> [f64; 2] {
    let mag = (mean_sd[0] + mean_sd[1] * d.normal()).max(0.0);
    let a = d.uniform() * std::f64::consts::TAU;
    if mean_sd[0] <= 0.0 && mean_sd[1] <= 0.0 {
        return [0.0, 0.0];
    }
    [mag * a.cos(), mag * a.sin()]
}

#[cfg(test)]
mod tests;
