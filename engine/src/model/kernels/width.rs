//! The crater's width at the shot's energy ([`crate::model::lti::LtiParams::width_exp`]):
//! `sigma(E) = sigma ln(E/phi)^width_exp`. Every kernel takes its shot's model here, once
//! per shot, by the beam's energy (not the energy a sloped cell receives); a robust
//! sample at its own drawn energy.

use super::Model;
use crate::model::lti::WIDTH_LN_MIN;

impl Model {
    /// The model that cuts a shot of beam energy `energy_j`: its
    /// `inv_two_sigma2 · max(ln(E/phi), WIDTH_LN_MIN)^(-2 width_exp)`; itself, bit for
    /// bit, when `width_exp` is 0. WGSL twin: `model_at` in `shaders/common.wgsl`.
    #[inline(always)]
    pub fn at_energy(&self, energy_j: f32) -> Model {
        if self.width_exp == 0.0 {
            return *self;
        }
        let l = (energy_j / self.phi_j).ln().max(WIDTH_LN_MIN);
        Model {
            inv_two_sigma2: self.inv_two_sigma2 * l.powf(-2.0 * self.width_exp),
            ..*self
        }
    }
}
