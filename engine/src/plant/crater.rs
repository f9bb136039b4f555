//! The plant's crater shapes: one shot's crater as a function of the cross-beam offset.
//!
//! The default family, [`CraterFamily::Tapered`], is not the planner's super-Gaussian. At
//! beam energy `E`, with the tissue's threshold `phi` (`plant.threshold_j`) and
//! `s = (phi/E)^2`:
//!
//! ```text
//! R(E) = R_hi (ln(E/phi) / ln(E_max/phi))^(1/(2 P_b))   edge: the beam's fluence = phi
//! w(E) = w_hi + (1 - w_hi) s          share of R taken by the wall
//! rho  = r_e / R(E)                   r_e: elliptical cross-beam radius, axes 1 ± e
//! S    = (1 - f rho^2) * T(rho)       f: floor bowing (crater_floor)
//! T    = 1 on the floor (rho <= 1 - w), (1 + cos(pi (rho - 1 + w) / w)) / 2 on the wall,
//!        0 beyond rho = 1
//! d    = S * A * max(0, E_cell - phi) along the beam
//! ```
//!
//! `E_cell` is the energy reaching that surface element (the beam's, less the incidence
//! loss). The raised cosine rounds both the rim and the foot of the wall; at low energy
//! (`s → 1`) the crater turns into a bowl, at high energy it is a wide floor with steep
//! walls. The radius is where a multimode beam's fluence profile (a super-Gaussian of
//! sharpness `P_b`) falls to the threshold, so it narrows near threshold only slowly; the
//! earlier law `R_hi (1 - s)` (`crater_radius_law = "quadratic"`) went to 0 there.
//!
//! The depth per joule falls with energy by plume shielding, `A(E) = A / (1 + E / E_s)`:
//! the ablation plume absorbs a share of the exposure that grows with its energy (Vogel &
//! Venugopalan 2003, §5). Without it no threshold near the paper's lets Table II's fits
//! (A 0.371 at 30 % duty, 0.272 at 70 %) be met by one constant A.
//!
//! Calibration (SPEC §3): the paper fitted its craters with P fixed at 12.727 and phi at
//! 1.939 J (Table II's A and sigma columns). The shipped `R_hi = 0.75 mm, w_hi = 0.06,
//! f = 0.10, A = 0.42 mm/J, P_b = 3, E_s = 25 J` (threshold 1.88 J, fixed first: see
//! `PlantParams::threshold_j`) were chosen by a grid search over these six, fitting each
//! nominal crater that way at 30, 50, 70 and 90 % duty and minimising the worst deviation
//! from Table II's per-duty means in units of its sds (0.048 mm/J, 0.054 mm): the fits give
//! A 0.338 / 0.325 / 0.310 / 0.296 and sigma 0.378 / 0.485 / 0.501 / 0.513, the worst
//! 0.79 sd (A at 70 %, whose Table II mean 0.272 is the lowest). Against the planner's
//! model the nominal crater is 14–40 % deeper on the axis at 2.2–3.5 J and 10 % shallower
//! at 10 J. `super::tests::fits_with_p_fixed_give_table_ii_per_duty_and_20_percent_duty_cuts`
//! checks all of it.

use super::params::{CraterFamily, CraterRadiusLaw};
use crate::model::lti::LtiParams;

/// One shot's crater: the family and its (per-shot drawn) parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CraterShape {
    /// The family.
    pub family: CraterFamily,
    /// `tapered`: axis depth per joule above threshold (mm/J).
    pub a_mm_per_j: f64,
    /// `tapered`: `R_hi` (mm).
    pub radius_hi_mm: f64,
    /// `tapered`: `w_hi`.
    pub wall: f64,
    /// `tapered`: floor bowing `f`.
    pub floor: f64,
    /// `tapered`: how `R` grows with energy.
    pub radius_law: CraterRadiusLaw,
    /// `tapered`, `fluence` law: the beam profile's sharpness `P_b`.
    pub edge_sharpness: f64,
    /// `tapered`, `fluence` law: the energy at which `R = R_hi` (the laser's largest, J).
    pub e_hi_j: f64,
    /// `tapered`: plume shielding energy `E_s` (J): the depth per joule is
    /// `A / (1 + E / E_s)`; 0 = none.
    pub shielding_j: f64,
    /// `model`: the super-Gaussian's parameters (phi included, for both families).
    pub lti: LtiParams,
    /// Footprint ellipticity `e` (axes `1 + e`, `1 - e`).
    pub ellipticity: f64,
    /// Orientation of the `1 + e` axis about the beam (rad).
    pub ellipse_angle_rad: f64,
}

impl CraterShape {
    /// `s = (phi/E)^2`, or `None` below threshold.
    fn s(&self, e_j: f64) -> Option<f64> {
        (e_j > self.lti.phi_j).then(|| (self.lti.phi_j / e_j).powi(2))
    }

    /// `tapered`: the radius `R(E)` where the depth reaches 0 (mm), given `s = (phi/E)^2`.
    ///
    /// `fluence`: a multimode beam's fluence across the spot is close to a super-Gaussian
    /// `F(r) = F0 exp(-(r/w)^(2 P_b))`; an element is cut where its fluence exceeds the
    /// threshold, so the edge is at `F(R) = phi`: `R = w ln(E/phi)^(1/(2 P_b))`, written
    /// with `R(E_max) = R_hi`. It narrows near threshold only as a power `1/(2 P_b)` of
    /// `ln(E/phi)`, as the paper's 20 % duty shots, which cut, require.
    fn radius_mm(&self, e_j: f64, s: f64) -> f64 {
        match self.radius_law {
            CraterRadiusLaw::Quadratic => self.radius_hi_mm * (1.0 - s),
            CraterRadiusLaw::Fluence => {
                let phi = self.lti.phi_j;
                let hi = (self.e_hi_j.max(phi * 1.01) / phi).ln();
                self.radius_hi_mm * ((e_j / phi).ln() / hi).powf(0.5 / self.edge_sharpness.max(0.1))
            }
        }
    }

    /// The largest cross-beam distance (mm) at which a shot of beam energy `e_j` cuts.
    pub fn reach_mm(&self, e_j: f64) -> f64 {
        let Some(s) = self.s(e_j) else { return 0.0 };
        let r = match self.family {
            CraterFamily::Tapered => self.radius_mm(e_j, s),
            CraterFamily::Model => self.lti.radius_mm(e_j),
        };
        r * (1.0 + self.ellipticity)
    }

    /// `tapered`: depth per joule above threshold at beam energy `e_j` (mm/J), less the
    /// plume's shielding.
    fn a_at(&self, e_j: f64) -> f64 {
        if self.shielding_j > 0.0 {
            self.a_mm_per_j / (1.0 + e_j / self.shielding_j)
        } else {
            self.a_mm_per_j
        }
    }

    /// The largest depth (mm) a shot of beam energy `e_j` cuts along the beam.
    pub fn max_depth_mm(&self, e_j: f64) -> f64 {
        match self.family {
            CraterFamily::Tapered => self.a_at(e_j) * (e_j - self.lti.phi_j).max(0.0),
            CraterFamily::Model => self.lti.center_depth_mm(e_j),
        }
    }

    /// Depth along the beam (mm) at cross-beam offset `(a, b)` (mm, in the beam's frame
    /// before the ellipse's rotation) of a shot of beam energy `e_beam_j`, where the
    /// surface element receives `e_cell_j`.
    pub fn depth_mm(&self, a: f64, b: f64, e_beam_j: f64, e_cell_j: f64) -> f64 {
        let Some(s) = self.s(e_beam_j) else { return 0.0 };
        let (c, sn) = (self.ellipse_angle_rad.cos(), self.ellipse_angle_rad.sin());
        let (u, v) = (c * a + sn * b, -sn * a + c * b);
        let r2 = (u / (1.0 + self.ellipticity)).powi(2) + (v / (1.0 - self.ellipticity)).powi(2);
        let phi = self.lti.phi_j;
        match self.family {
            CraterFamily::Tapered => {
                let big_r = self.radius_mm(e_beam_j, s);
                let rho = r2.sqrt() / big_r;
                if rho >= 1.0 {
                    return 0.0;
                }
                let w = self.wall + (1.0 - self.wall) * s;
                let taper = if rho <= 1.0 - w {
                    1.0
                } else {
                    0.5 * (1.0 + (std::f64::consts::PI * (rho - 1.0 + w) / w).cos())
                };
                (1.0 - self.floor * rho * rho) * taper * self.a_at(e_beam_j) * (e_cell_j - phi).max(0.0)
            }
            CraterFamily::Model => {
                let l = &self.lti;
                let sigma = l.sigma_at_mm(e_beam_j);
                let q = r2 / (2.0 * sigma * sigma);
                l.a_mm_per_j * (e_cell_j * (-q.powf(l.p)).exp() - phi).max(0.0)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tapered() -> CraterShape {
        CraterShape {
            family: CraterFamily::Tapered,
            a_mm_per_j: 0.34,
            radius_hi_mm: 0.75,
            wall: 0.2,
            floor: 0.1,
            radius_law: CraterRadiusLaw::Quadratic,
            edge_sharpness: 3.0,
            e_hi_j: 11.05,
            shielding_j: 0.0,
            lti: LtiParams::default(),
            ellipticity: 0.0,
            ellipse_angle_rad: 0.0,
        }
    }

    #[test]
    fn the_tapered_crater_has_a_rounded_rim_a_sloped_wall_and_narrows_at_low_energy() {
        let c = tapered();
        let e = 10.0;
        let d = |r: f64| c.depth_mm(r, 0.0, e, e);
        let axis = d(0.0);
        assert!((axis - 0.34 * (10.0 - 1.939)).abs() < 1e-12);
        // Monotone from the axis to the rim, and zero beyond the reach.
        let rs: Vec<f64> = (0..=100).map(|k| k as f64 * c.reach_mm(e) / 100.0).collect();
        assert!(rs.windows(2).all(|w| d(w[1]) <= d(w[0]) + 1e-12));
        assert_eq!(d(c.reach_mm(e) + 1e-9), 0.0);
        // Rounded rim: the slope vanishes as the wall meets the surface; sloped wall: the
        // depth halves well inside the rim.
        let rim = c.reach_mm(e);
        let slope_at_rim = (d(rim - 1e-3) - d(rim - 2e-3)).abs() / 1e-3;
        let mid_wall_slope = axis / (0.2 * rim);
        assert!(slope_at_rim < 0.05 * mid_wall_slope, "{slope_at_rim}");
        // Low energy: a narrower bowl than the planner's near-cylinder.
        let lo = 3.5;
        let model = LtiParams::default();
        assert!(c.reach_mm(lo) < 0.85 * model.radius_mm(lo), "{}", c.reach_mm(lo));
        assert!(c.reach_mm(10.0) > model.radius_mm(10.0), "wider at high energy");
        // A surface element receiving less energy is cut less.
        assert!(c.depth_mm(0.0, 0.0, e, 0.8 * e) < 0.8 * axis);
    }

    #[test]
    fn an_elliptical_footprint_reaches_further_along_its_long_axis() {
        let c = CraterShape {
            ellipticity: 0.1,
            ellipse_angle_rad: std::f64::consts::FRAC_PI_2,
            ..tapered()
        };
        let r = 0.95 * tapered().reach_mm(10.0);
        // Long axis along y (rotated by 90°).
        assert!(c.depth_mm(0.0, r, 10.0, 10.0) > 0.0);
        assert_eq!(c.depth_mm(r, 0.0, 10.0, 10.0), 0.0);
    }
}
