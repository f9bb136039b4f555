//! Self-calibration: the closed loop learns the rig from its own scans.
//!
//! After every rescan the loop fits one step: the new scan against the previous one with
//! the shots fired in between. The model of the step (tissue frame, `T` the true surface):
//!
//! - a scan is the truth seen from a displaced probe: `S_k(v) = T(v + d_k)` (the OCT's
//!   repositioning error `d_k` is new at every scan);
//! - a shot commanded at `p` lands at `p + o` (`o`: the session's pointing offset) and
//!   delivers `s` times its nominal energy (window transmission, defocus, power);
//!
//! so `S_k(v) = P(v + Δ_k)` where `P` is `S_{k-1}` cut by the shots landing at `p + b_k`
//! with energy `s E`, `Δ_k = d_k - d_{k-1}` and `b_k = o - d_{k-1}`. Levenberg–Marquardt
//! (`levenberg-marquardt`) fits `(Δ_k, b_k, ln s)` and gains on the crater model's A,
//! sigma and P ([`SHAPE_PRIOR_SD`]: A is held) over every cell, with each parameter's
//! prior as an extra residual (so a flat phantom that cannot separate `Δ` from `b` still
//! gets a sensible split), two passes with Huber weights (crater shapes vary shot to
//! shot). The covariance is the inverse of the normal matrix, scaled by the residuals'
//! reduced χ² when that exceeds 1.
//!
//! The steps combine: `D_k = Σ Δ` places every scan relative to the first; `c = b_k +
//! D_{k-1} = o - d_0` is the same every step (inverse-variance mean). The truth frame is
//! taken as the mean of the scans' positions (the repositioning error has zero mean), so
//! `d_0 ≈ -mean(D)`, `o ≈ c - mean(D)` and scan `k` sits at `d_k ≈ D_k - mean(D)`; an error
//! common to all `D` (a bad first split) cancels. The energy scale is the inverse-variance
//! mean of the steps' `ln s`.
//!
//! The step model is the planner's: where the rig model has `incidence`, a surface
//! element on a slope receives the beam's energy times `|v · n|` and recedes along its
//! normal (the law of SPEC §3 and of the plant's `cut`), in the planner's kernels as here
//! (`kernels::apply_shot_sloped`, each shot on the slopes of the surface it meets). So
//! the energy scale the fit reports is the rig's delivered energy, not a weak laser read
//! off the loss on a well's walls (which the model without incidence made 17–21 % low on
//! square_well).

use crate::model::heightfield::{bilinear, Heightfield};
use crate::model::kernels::{self, GridInfo, KernelShot, Model};
use crate::model::lti::Laser;
use crate::model::rig_model::RigModel;
use crate::model::shot::Shot;
use crate::plan::uncertainty::RigEstimate;
use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{storage::Owned, DVector, Dyn, U8};

/// Parameters of a step: `(Δx, Δy, bx, by, ln s, ln kA, ln kσ, ln kP)`.
const NP: usize = 8;
type Params = nalgebra::SVector<f64, NP>;
use serde::Serialize;

/// One fitted step.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct StepFit {
    /// Scan shift since the previous scan, `d_k - d_{k-1}` (mm).
    pub delta_mm: [f64; 2],
    /// Landing offset in the previous scan's frame, `o - d_{k-1}` (mm).
    pub b_mm: [f64; 2],
    /// Delivered over nominal energy as the planner's model reads it (its crater family,
    /// with the incidence loss where the rig model has it): the scale the planner uses.
    pub energy_scale: f64,
    /// The craters' shape over the model's: gains on A, sigma and P.
    pub shape_scale: [f64; 3],
    /// Sd of `delta_mm`, `b_mm` (per axis) and of `ln energy_scale` and the three
    /// `ln shape_scale`.
    pub sd: [f64; NP],
    /// RMS of the data residuals (mm).
    pub rms_mm: f64,
    /// Shots in the step.
    pub shots: usize,
}

/// The running self-calibration of one run.
#[derive(Clone, Debug)]
pub struct SelfCal {
    /// Per-axis sd of one scan's repositioning vector (mm).
    reposition_sd: f64,
    /// Per-axis sd of the pointing offset before any estimate (mm).
    offset_prior_sd: f64,
    /// The rig model's estimates before any step.
    prior: RigEstimate,
    /// Every scan's position relative to the first, `D_k` (mm); `D_0 = 0`.
    positions: Vec<[f64; 2]>,
    /// Inverse-variance sums for `c = o - d_0`: `Σ c/var`, `Σ 1/var` per axis.
    c_sum: [f64; 2],
    c_w: [f64; 2],
    /// Each step's own `c_k = b_k + D_{k-1}` (mm), for their scatter.
    c_steps: Vec<[f64; 2]>,
    /// Inverse-variance sums for `ln s`, `ln kA`, `ln kσ`, `ln kP`, each multiplied by
    /// [`SelfCal::forgetting`] before a step is added.
    ln_sum: [f64; 4],
    ln_w: [f64; 4],
    /// Sd of the prior of `ln kA`, `ln kσ`, `ln kP` before any step (0: held at 1).
    pub shape_prior_sd: [f64; 3],
    /// Weight each earlier step keeps in the crater's estimates (energy scale, shape
    /// gains) when a new step is added (`run.calibration_forgetting`; 1: none).
    /// The offset is the session's and is never forgotten.
    pub forgetting: f64,
    /// Whether the rig model has the incidence loss (`rig_model.incidence`): the step
    /// model then carries it, as the planner's does.
    incidence: bool,
    /// The fitted steps.
    pub steps: Vec<StepFit>,
}

impl SelfCal {
    /// Nothing learned yet; the priors come from the rig model `rig`.
    pub fn new(rig: &RigModel) -> Self {
        let per_axis = |m: f64, sd: f64| ((m * m + sd * sd) / 2.0).sqrt();
        SelfCal {
            reposition_sd: per_axis(rig.reposition_mm[0], rig.reposition_mm[1]),
            offset_prior_sd: per_axis(rig.pointing_mm[0], rig.pointing_mm[1]).max(0.02),
            prior: RigEstimate::prior(rig),
            positions: vec![[0.0; 2]],
            c_sum: [0.0; 2],
            c_w: [0.0; 2],
            c_steps: Vec::new(),
            ln_sum: [0.0; 4],
            ln_w: [0.0; 4],
            shape_prior_sd: SHAPE_PRIOR_SD,
            forgetting: 1.0,
            incidence: rig.incidence,
            steps: Vec::new(),
        }
    }

    fn mean_position(&self) -> [f64; 2] {
        let n = self.positions.len() as f64;
        let s = self.positions.iter().fold([0.0; 2], |a, p| [a[0] + p[0], a[1] + p[1]]);
        [s[0] / n, s[1] / n]
    }

    /// Where scan `k` (0 = the first) looks in the estimated truth frame, `d_k` (mm).
    pub fn scan_position(&self, k: usize) -> [f64; 2] {
        let m = self.mean_position();
        let d = self.positions.get(k).copied().unwrap_or(m);
        [d[0] - m[0], d[1] - m[1]]
    }

    /// Whether a step has been fitted: the loop has calibrated itself on the rig at least
    /// once.
    pub fn calibrated(&self) -> bool {
        !self.steps.is_empty()
    }

    /// The latest scan's position, `d_k` (mm).
    pub fn latest_position(&self) -> [f64; 2] {
        self.scan_position(self.positions.len() - 1)
    }

    /// Whether [`MIN_OFFSET_STEPS`] steps have measured the landing offset: before, the
    /// planner keeps the rig model's offset of unknown direction, and a step's prior on
    /// `b` is that one.
    fn offset_measured(&self) -> bool {
        self.c_steps.len() >= MIN_OFFSET_STEPS
    }

    /// The steps' own `c_k` about their mean: the sample variance (mm², mean of the two
    /// axes; 0 before two steps). The offset is known no better than the steps agree on it.
    /// This is the sd of one `c_k`, not of their mean: the `c_k` share the scan positions'
    /// errors (a step that misfits moves every later `D_k`) and each step's prior on `b` is
    /// the running estimate, so they are not independent draws. On
    /// `scenarios/vessel_mesh.toml` seeds 1–3 it gives the final offset sd 0.017 / 0.057 /
    /// 0.025 mm against errors of (0.011, 0.027) / (−0.006, 0.094) / (0.027, 0.010); the
    /// inverse-variance sd alone ended at 0.012 mm, 4–8 times too small.
    fn c_scatter(&self) -> f64 {
        let k = self.c_steps.len();
        if k < 2 {
            return 0.0;
        }
        let v: f64 = (0..2)
            .map(|a| {
                let m = self.c_steps.iter().map(|c| c[a]).sum::<f64>() / k as f64;
                self.c_steps.iter().map(|c| (c[a] - m).powi(2)).sum::<f64>() / (k - 1) as f64
            })
            .sum();
        0.5 * v
    }

    /// The estimates so far.
    pub fn estimate(&self) -> RigEstimate {
        let n = self.positions.len() as f64;
        let frame_sd = self.reposition_sd / n.sqrt();
        let (offset_mm, offset_sd_mm) = if self.offset_measured() {
            let m = self.mean_position();
            let c = [self.c_sum[0] / self.c_w[0], self.c_sum[1] / self.c_w[1]];
            let var_c = (0.5 * (1.0 / self.c_w[0] + 1.0 / self.c_w[1])).max(self.c_scatter());
            ([c[0] - m[0], c[1] - m[1]], Some((var_c + frame_sd * frame_sd).sqrt()))
        } else {
            ([0.0; 2], None)
        };
        let scale = |k: usize, prior: (f64, f64)| {
            if self.ln_w[k] > 0.0 {
                ((self.ln_sum[k] / self.ln_w[k]).exp(), (1.0 / self.ln_w[k]).sqrt())
            } else {
                prior
            }
        };
        let (energy_scale, energy_scale_sd) = scale(0, (self.prior.energy_scale, self.prior.energy_scale_sd));
        let mut shape_scale = [1.0; 3];
        let mut shape_scale_sd = [0.0; 3];
        for k in 0..3 {
            // Before the first step the planner knows the shape only by the rig model's own
            // spread (`RigModel::shape_sd`): no extra sd here.
            (shape_scale[k], shape_scale_sd[k]) = scale(k + 1, (1.0, 0.0));
        }
        RigEstimate {
            offset_mm,
            offset_sd_mm,
            energy_scale,
            energy_scale_sd,
            shape_scale,
            shape_scale_sd,
            frame_sd_mm: frame_sd,
        }
    }

    /// Fits the step from scan `prev` to scan `new` (raw, as the world returned them) with
    /// the commanded `shots` fired in between, and folds it into the estimates. `noise_mm`
    /// is the scans' per-cell noise sd. Returns the step, or `None` when nothing was fired
    /// or the fit failed (the estimates are unchanged then; only the scan is placed).
    pub fn update(
        &mut self,
        prev: &Heightfield,
        new: &Heightfield,
        shots: &[Shot],
        laser: &Laser,
        noise_mm: f64,
    ) -> Option<StepFit> {
        let last = *self.positions.last().unwrap_or(&[0.0; 2]);
        let est = self.estimate();
        // Priors of this step: b = c - D_{k-1}, with c's current estimate.
        let (c, c_sd) = if self.offset_measured() {
            let m = self.mean_position();
            (
                [est.offset_mm[0] + m[0], est.offset_mm[1] + m[1]],
                (0.5 * (1.0 / self.c_w[0] + 1.0 / self.c_w[1])).sqrt(),
            )
        } else {
            (
                [0.0; 2],
                (self.offset_prior_sd.powi(2) + self.reposition_sd.powi(2)).sqrt(),
            )
        };
        let step_shift_sd = (2.0f64).sqrt() * self.reposition_sd.max(1e-3);
        let prior = Prior {
            mean: [
                0.0,
                0.0,
                c[0] - last[0],
                c[1] - last[1],
                est.energy_scale.ln(),
                est.shape_scale[0].ln(),
                est.shape_scale[1].ln(),
                est.shape_scale[2].ln(),
            ],
            sd: [
                step_shift_sd,
                step_shift_sd,
                c_sd.max(1e-3),
                c_sd.max(1e-3),
                est.energy_scale_sd.max(0.01),
                self.shape_sd(0, est.shape_scale_sd[0]),
                self.shape_sd(1, est.shape_scale_sd[1]),
                self.shape_sd(2, est.shape_scale_sd[2]),
            ],
        };
        let fit = if shots.is_empty() {
            None
        } else {
            fit_step(prev, new, shots, laser, noise_mm.max(1e-3), &prior, self.incidence)
        };
        match fit {
            Some(f) => {
                let d = [last[0] + f.delta_mm[0], last[1] + f.delta_mm[1]];
                let ck = [f.b_mm[0] + last[0], f.b_mm[1] + last[1]];
                self.c_steps.push(ck);
                for (a, (&ck, &sd)) in ck.iter().zip(&f.sd[2..4]).enumerate() {
                    let w = 1.0 / (sd * sd).max(1e-8);
                    self.c_sum[a] += ck * w;
                    self.c_w[a] += w;
                }
                let scales = [f.energy_scale, f.shape_scale[0], f.shape_scale[1], f.shape_scale[2]];
                for (k, v) in scales.iter().enumerate() {
                    self.ln_sum[k] *= self.forgetting;
                    self.ln_w[k] *= self.forgetting;
                    if k > 0 && self.shape_prior_sd[k - 1] == 0.0 {
                        continue;
                    }
                    let w = 1.0 / (f.sd[4 + k] * f.sd[4 + k]).max(1e-8);
                    self.ln_sum[k] += v.ln() * w;
                    self.ln_w[k] += w;
                }
                self.positions.push(d);
                self.steps.push(f);
                Some(f)
            }
            None => {
                self.positions.push(last);
                None
            }
        }
    }
}

/// Sd of the prior of `ln kA`, `ln kσ`, `ln kP` before any step. The rig's craters need
/// not be the model's family (the default plant's are not), and near threshold their
/// width and profile differ most: sigma's 0.15 is Table II's crater-to-crater spread (11 %)
/// rounded up, P's 0.6 is Table II's (7.52 / 12.73). A is held at the model's (0): its gain
/// trades against the energy scale (`A s (E - φ/s)`) unless a step's shots span a wide
/// range of energies; with it free the energy scale came out 14–34 % low on tapered
/// craters at 20–80 % duty, with it held 0–3 % (`selfcal::tests`).
pub const SHAPE_PRIOR_SD: [f64; 3] = [0.0, 0.15, 0.6];

impl SelfCal {
    /// A step's prior sd of the `ln` shape gain `k`: [`SelfCal::shape_prior_sd`] before the
    /// first step, the running estimate's after (at least 0.01); a gain held at 1 (prior
    /// sd 0) is pinned.
    fn shape_sd(&self, k: usize, est_sd: f64) -> f64 {
        match self.shape_prior_sd[k] {
            0.0 => 1e-6,
            p if self.ln_w[k + 1] == 0.0 => p,
            _ => est_sd.max(0.01),
        }
    }
}

/// Steps that must have measured the landing offset before the planner aims by the
/// estimate (it keeps the rig model's offset of unknown direction until then): one step
/// cannot check itself, and its formal sd does not say how wrong it is. On
/// `scenarios/vessel_mesh.toml` seed 2 the first step (nine shots at 21 % duty on 0.15 mm
/// relief) reads the offset 0.15 mm wrong in x with a formal sd of 0.008 mm; the planner
/// aimed its next roughing shots by it, and with the later steps weighted a little
/// differently (a trial of a correlation-inflated step covariance) one of them, a
/// near-cylindrical 0.66 mm crater 1 mm deep, cut 0.32 mm into the vessel
/// (docs/robust-planning.md, "One step cannot check itself").
pub const MIN_OFFSET_STEPS: usize = 2;

/// Gaussian priors of a step's parameters (see [`NP`]).
#[derive(Clone, Copy)]
struct Prior {
    mean: [f64; NP],
    sd: [f64; NP],
}

/// The least-squares problem of one step.
struct Step<'a> {
    prev: &'a Heightfield,
    new: &'a Heightfield,
    shots: Vec<(Shot, f64)>,
    lti: crate::LtiParams,
    noise_mm: f64,
    prior: &'a Prior,
    /// The step model has the incidence loss.
    incidence: bool,
    /// Huber weights of the data residuals (1 on the first pass).
    weights: Vec<f64>,
    x: Params,
}

impl Step<'_> {
    fn predict(&self, x: &Params) -> Vec<f32> {
        let mut z = self.prev.z_mm.clone();
        let s = x[4].exp();
        let [ks, kp] = held_gains(&self.lti, [x[6], x[7]]);
        let lti = crate::LtiParams {
            a_mm_per_j: self.lti.a_mm_per_j * x[5].exp(),
            sigma_mm: self.lti.sigma_mm * ks.exp(),
            p: self.lti.p * kp.exp(),
            ..self.lti
        };
        let model = Model::from(&lti).with_incidence(self.incidence);
        let g = GridInfo::from(&self.prev.grid);
        let mut slopes = Vec::new();
        for (k, e) in &self.shots {
            let shot = KernelShot::new(
                &lti,
                [(k.x_mm + x[2]) as f32, (k.y_mm + x[3]) as f32, k.z_mm as f32],
                [k.tilt_x_rad as f32, k.tilt_y_rad as f32],
                (e * s) as f32,
            );
            let (lo, hi) = bounds(&z);
            kernels::apply_shot_sloped(&g, &model, &mut z, &shot, (lo, hi), &mut slopes);
        }
        z
    }

    /// The data residual of cell `(ix, iy)`: the new scan there against prediction `p`
    /// seen through the scan shift of `x`.
    #[inline]
    fn cell_residual(&self, x: &Params, p: &[f32], ix: usize, iy: usize) -> f64 {
        let g = &self.prev.grid;
        let (u, v) = (g.x_mm(ix) + x[0], g.y_mm(iy) + x[1]);
        let z = bilinear(g, p, u as f32, v as f32) as f64;
        (self.new.z_mm[g.index(ix, iy)] as f64 - z) / self.noise_mm
    }

    fn data_residuals(&self, x: &Params) -> Vec<f64> {
        let p = self.predict(x);
        let g = &self.prev.grid;
        let mut r = Vec::with_capacity(g.len());
        for iy in 0..g.ny {
            for ix in 0..g.nx {
                r.push(self.cell_residual(x, &p, ix, iy));
            }
        }
        r
    }

    /// Prior residual `k` of `x` (after the data residuals in [`Step::residuals_at`]).
    fn prior_residual(&self, x: &Params, k: usize) -> f64 {
        (x[k] - self.prior.mean[k]) / self.prior.sd[k]
    }

    fn residuals_at(&self, x: &Params) -> DVector<f64> {
        let d = self.data_residuals(x);
        let mut out: Vec<f64> = d.iter().zip(&self.weights).map(|(r, w)| r * w.sqrt()).collect();
        for k in 0..NP {
            out.push(self.prior_residual(x, k));
        }
        DVector::from_vec(out)
    }

    /// `residuals_at(a)` and `residuals_at(b)` for two parameter vectors with the same scan
    /// shift (`a[0..2] == b[0..2]`), computed only where they can differ: the data
    /// residuals read the two predictions through the same shift, so outside the cells
    /// within the bilinear stencil and the shift of where the predictions differ (bit for
    /// bit) both vectors hold the same value, and there both are left 0. Their difference
    /// is therefore the same bits as that of the full vectors; most of a crater
    /// parameter's Jacobian column is such cells.
    fn residual_pair_where_they_differ(&self, a: &Params, b: &Params) -> (DVector<f64>, DVector<f64>) {
        let g = &self.prev.grid;
        let n = g.len();
        let (mut ra, mut rb) = (DVector::zeros(n + NP), DVector::zeros(n + NP));
        for k in 0..NP {
            ra[n + k] = self.prior_residual(a, k);
            rb[n + k] = self.prior_residual(b, k);
        }
        let (pa, pb) = (self.predict(a), self.predict(b));
        let (mut x0, mut x1, mut y0, mut y1) = (usize::MAX, 0, usize::MAX, 0);
        for (i, (u, v)) in pa.iter().zip(&pb).enumerate() {
            if u.to_bits() != v.to_bits() {
                let (ix, iy) = (i % g.nx, i / g.nx);
                (x0, x1, y0, y1) = (x0.min(ix), x1.max(ix), y0.min(iy), y1.max(iy));
            }
        }
        if x0 > x1 {
            return (ra, rb);
        }
        // A residual at cell `i` reads the prediction at the two cells from `i + shift / h`
        // on (each axis; clamped at the edges): two cells of margin besides the shift.
        let margin = |d: f64| (d.abs() / g.spacing_mm).ceil() as usize + 2;
        let (mx, my) = (margin(a[0]), margin(a[1]));
        let (x0, x1) = (x0.saturating_sub(mx), (x1 + mx).min(g.nx - 1));
        let (y0, y1) = (y0.saturating_sub(my), (y1 + my).min(g.ny - 1));
        for iy in y0..=y1 {
            for ix in x0..=x1 {
                let i = g.index(ix, iy);
                let w = self.weights[i].sqrt();
                ra[i] = self.cell_residual(a, &pa, ix, iy) * w;
                rb[i] = self.cell_residual(b, &pb, ix, iy) * w;
            }
        }
        (ra, rb)
    }
}

impl LeastSquaresProblem<f64, Dyn, U8> for Step<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, U8>;
    type ParameterStorage = Owned<f64, U8>;
    fn set_params(&mut self, x: &Params) {
        self.x = *x;
    }
    fn params(&self) -> Params {
        self.x
    }
    fn residuals(&self) -> Option<DVector<f64>> {
        let r = self.residuals_at(&self.x);
        r.iter().all(|v| v.is_finite()).then_some(r)
    }
    fn jacobian(&self) -> Option<nalgebra::OMatrix<f64, Dyn, U8>> {
        use rayon::prelude::*;
        let n = self.weights.len() + NP;
        let mut j = nalgebra::OMatrix::<f64, Dyn, U8>::zeros(n);
        // Central differences; the 2 NP residual vectors are independent, so they are
        // computed in parallel (each column's arithmetic is the same on any thread count).
        // This is most of a rescan's cost: ~0.4 s of square_well's 0.4 s replans after a
        // rescan, against 10 ms for its tree. A crater parameter's column (k >= 2) is
        // computed only where its two predictions differ, the same bits as over every cell
        // (`residual_pair_where_they_differ`); the scan shift's columns move every cell.
        let cols: Vec<DVector<f64>> = (0..NP)
            .into_par_iter()
            .map(|k| {
                let h = if k >= 4 { 1e-4 } else { 2e-4 };
                let (mut a, mut b) = (self.x, self.x);
                a[k] += h;
                b[k] -= h;
                let (ra, rb) = if k < 2 {
                    rayon::join(|| self.residuals_at(&a), || self.residuals_at(&b))
                } else {
                    self.residual_pair_where_they_differ(&a, &b)
                };
                (ra - rb) / (2.0 * h)
            })
            .collect();
        for (k, col) in cols.iter().enumerate() {
            j.set_column(k, col);
        }
        j.iter().all(|v| v.is_finite()).then_some(j)
    }
}

/// `ln kσ` and `ln kP` held to a physical range: sigma in [σ/2, 2σ] (the robust samples'
/// range, `kernels::perturb`), P in [0.5, 100] (`LtiParams::validate`'s). On craters far
/// from the model's family a step can otherwise run a gain out of it and stay there (a
/// Gaussian-beam model on the default plant with 25 % more energy read σ × 0.39 and
/// P × 615, a flat-topped cylinder narrower than every crater the plant cut, which its
/// samples, clamped to P ≤ 50 and 2σ, no longer bracketed).
fn held_gains(lti: &crate::LtiParams, [ks, kp]: [f64; 2]) -> [f64; 2] {
    let [lo, hi] = crate::model::lti::P_RANGE;
    let (p_lo, p_hi) = (lti.p.min(lo), lti.p.max(hi));
    [
        ks.clamp(0.5f64.ln(), 2f64.ln()),
        kp.clamp((p_lo / lti.p).ln(), (p_hi / lti.p).ln()),
    ]
}

fn bounds(z: &[f32]) -> (f32, f32) {
    z.iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)))
}

/// Fits one step (see the module docs), with the incidence loss when `incidence`; `None`
/// when the fit does not converge to finite values.
fn fit_step(
    prev: &Heightfield,
    new: &Heightfield,
    shots: &[Shot],
    laser: &Laser,
    noise_mm: f64,
    prior: &Prior,
    incidence: bool,
) -> Option<StepFit> {
    let shots: Vec<(Shot, f64)> = shots
        .iter()
        .filter_map(|s| Some((*s, laser.energy_j(s).ok()?)))
        .collect();
    if shots.is_empty() || prev.grid != new.grid {
        return None;
    }
    let mut step = Step {
        prev,
        new,
        shots,
        lti: laser.lti,
        noise_mm,
        prior,
        incidence,
        weights: vec![1.0; prev.grid.len()],
        x: Params::from_column_slice(&prior.mean),
    };
    // Two passes: plain least squares, then Huber weights at 2 noise sd.
    for pass in 0..2 {
        if pass == 1 {
            let r = step.data_residuals(&step.x);
            step.weights = r
                .iter()
                .map(|v| {
                    let a = v.abs();
                    if a <= 2.0 {
                        1.0
                    } else {
                        2.0 / a
                    }
                })
                .collect();
        }
        let (s, report) = LevenbergMarquardt::new().with_patience(60).minimize(step);
        step = s;
        if !report.termination.was_successful() && !report.objective_function.is_finite() {
            return None;
        }
    }
    let mut x = step.x;
    if !x.iter().all(|v| v.is_finite()) {
        return None;
    }
    [x[6], x[7]] = held_gains(&laser.lti, [x[6], x[7]]);
    let j = step.jacobian()?;
    let data = step.data_residuals(&x);
    let n = data.len() as f64;
    let rss: f64 = data.iter().zip(&step.weights).map(|(r, w)| r * r * w).sum();
    let chi2 = (rss / (n - NP as f64).max(1.0)).max(1.0);
    let cov = (j.transpose() * &j).try_inverse()? * chi2;
    let sd = std::array::from_fn(|k| cov[(k, k)].max(0.0).sqrt());
    let rms_mm = (data.iter().map(|r| r * r).sum::<f64>() / n).sqrt() * noise_mm;
    Some(StepFit {
        delta_mm: [x[0], x[1]],
        b_mm: [x[2], x[3]],
        energy_scale: x[4].exp(),
        shape_scale: [x[5].exp(), x[6].exp(), x[7].exp()],
        sd,
        rms_mm,
        shots: step.shots.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::heightfield::Grid;
    use crate::plant::{Plant, PlantParams};
    use crate::rng::rng_for;

    /// The width and P gains a step may report stay in sigma ∈ [σ/2, 2σ], P ∈ [0.5, 100];
    /// inside that range they are the fit's own.
    #[test]
    fn the_shape_gains_are_held_to_a_physical_range() {
        let gauss = crate::LtiParams::default().gaussian();
        let [ks, kp] = held_gains(&gauss, [0.39f64.ln(), 615f64.ln()]);
        assert!((ks.exp() - 0.5).abs() < 1e-12 && (kp.exp() * gauss.p - 100.0).abs() < 1e-9);
        let paper = crate::LtiParams::default();
        let [ks, kp] = held_gains(&paper, [2.5f64.ln(), 0.01f64.ln()]);
        assert!((ks.exp() - 2.0).abs() < 1e-12 && (kp.exp() * paper.p - 0.5).abs() < 1e-9);
        let inside = [1.06f64.ln(), 0.25f64.ln()];
        assert_eq!(held_gains(&paper, inside), inside);
    }

    fn laser() -> Laser {
        Laser {
            lti: crate::LtiParams::default(),
            exposure_s: 1.5,
            incidence: false,
        }
    }

    fn shots(k: usize, n: usize) -> Vec<Shot> {
        (0..n)
            .map(|i| {
                let j = k * n + i;
                Shot {
                    x_mm: -2.0 + 0.9 * (j % 5) as f64,
                    y_mm: -2.0 + 0.9 * ((j / 5) % 5) as f64,
                    z_mm: 0.0,
                    tilt_x_rad: 0.0,
                    tilt_y_rad: 0.0,
                    duty_pct: 30.0 + 10.0 * (j % 4) as f64,
                }
            })
            .collect()
    }

    /// Six steps of nine shots (`shots`, duty cycles from `duty` when given) on a plant of
    /// `params` (surface and plant seeds `seeds`), calibrated from its rescans; asserts the
    /// energy scale within 5 % of the truth, and returns the estimate and the offset's
    /// error (mm).
    fn calibrated(params: PlantParams, seeds: [u64; 2], duty: Option<fn(usize) -> f64>) -> (RigEstimate, f64) {
        let (e, err, s_true) = calibrated_any(params, seeds, duty, 6);
        assert!(
            (e.energy_scale / s_true - 1.0).abs() < 0.05,
            "energy scale {} vs {s_true}",
            e.energy_scale
        );
        (e, err)
    }

    /// [`calibrated`] without the energy check, after `steps` steps: the estimate, the
    /// offset's error and the plant's true energy scale.
    fn calibrated_any(
        params: PlantParams,
        seeds: [u64; 2],
        duty: Option<fn(usize) -> f64>,
        steps: usize,
    ) -> (RigEstimate, f64, f64) {
        let g = Grid::centered(70, 70, 0.1, [0.0, 0.0]);
        let z0 = crate::model::scene::uneven_surface(g, 0.03, 0.8, &mut rng_for(seeds[0], "s", 0));
        let mut plant = Plant::new(z0, params.clone(), laser(), seeds[1]);
        let truth = plant.pointing_offset_mm();
        let mut cal = SelfCal::new(&RigModel {
            incidence: params.incidence,
            ..RigModel::default()
        });
        let mut prev = plant.scan();
        for k in 0..steps {
            let mut batch = shots(k, 9);
            if let Some(d) = duty {
                batch.iter_mut().enumerate().for_each(|(i, s)| s.duty_pct = d(i));
            }
            for s in &batch {
                plant.fire(s).unwrap();
            }
            let new = plant.scan();
            cal.update(&prev, &new, &batch, &laser(), params.speckle_sd_mm)
                .expect("fit");
            prev = new;
        }
        let e = cal.estimate();
        let err = ((e.offset_mm[0] - truth[0]).powi(2) + (e.offset_mm[1] - truth[1]).powi(2)).sqrt();
        (e, err, plant.energy_scale())
    }

    /// A crater parameter's residual pair, computed only where the predictions differ, has
    /// the same difference bit for bit as the full vectors (the Jacobian's columns), at a
    /// scan shift of several cells and with uneven Huber weights.
    #[test]
    fn a_crater_columns_residuals_are_the_full_ones_where_they_differ() {
        let g = Grid::centered(70, 70, 0.1, [0.0, 0.0]);
        let z0 = crate::model::scene::uneven_surface(g, 0.03, 0.8, &mut rng_for(5, "s", 0));
        let mut plant = Plant::new(z0, PlantParams::default(), laser(), 9);
        let prev = plant.scan();
        let batch = shots(0, 9);
        for s in &batch {
            plant.fire(s).unwrap();
        }
        let new = plant.scan();
        let prior = Prior {
            mean: [0.0; NP],
            sd: [0.1, 0.1, 0.2, 0.2, 0.2, 1e-6, 0.15, 0.6],
        };
        let step = Step {
            prev: &prev,
            new: &new,
            shots: batch.iter().map(|s| (*s, laser().energy_j(s).unwrap())).collect(),
            lti: laser().lti,
            noise_mm: 0.02,
            prior: &prior,
            incidence: true,
            weights: (0..g.len()).map(|i| 0.5 + (i % 7) as f64 / 7.0).collect(),
            x: Params::from_column_slice(&[0.23, -0.31, 0.05, -0.02, 0.03, 0.0, 0.1, -0.2]),
        };
        let mut nonzero = 0;
        for k in 2..NP {
            let (mut a, mut b) = (step.x, step.x);
            a[k] += 1e-4;
            b[k] -= 1e-4;
            let full = (step.residuals_at(&a) - step.residuals_at(&b)) / 2e-4;
            let (ra, rb) = step.residual_pair_where_they_differ(&a, &b);
            let part = (ra - rb) / 2e-4;
            assert!(
                full.iter().zip(part.iter()).all(|(u, v)| u.to_bits() == v.to_bits()),
                "column {k}"
            );
            nonzero += full.iter().filter(|v| **v != 0.0).count();
        }
        // Not vacuous: the columns have entries, and far fewer than every cell.
        assert!(nonzero > 100 && nonzero < 3 * g.len(), "{nonzero}");
    }

    /// A plant with a known pointing offset and debris, scanned with repositioning and
    /// speckle: the steps recover the offset and the energy scale.
    #[test]
    fn the_offset_and_energy_scale_are_recovered_from_rescans() {
        // The plant's heat build-up changes the cut with the surface's history, which the
        // step model does not carry, so it is off here; the crater is the model's family
        // (the next test takes the plant's own). The incidence loss is on: the step model
        // carries it.
        let params = PlantParams {
            shape_spread: false,
            rayleigh_range_mm: 0.0,
            crater: crate::plant::CraterFamily::Model,
            heat_gain: 0.0,
            ..PlantParams::default()
        };
        let (e, err) = calibrated(params, [3, 7], None);
        assert!(err < 0.05, "offset {:?} off by {err:.3} mm", e.offset_mm);
        assert!(e.offset_sd_mm.is_some_and(|sd| sd < 0.05), "{:?}", e.offset_sd_mm);
    }

    /// One step does not set the offset: the planner keeps the rig model's offset of
    /// unknown direction (no estimate, no sd) until a second step has measured it too.
    #[test]
    fn one_step_does_not_set_the_landing_offset() {
        let params = PlantParams {
            heat_gain: 0.0,
            ..PlantParams::default()
        };
        let (one, _, _) = calibrated_any(params.clone(), [3, 7], None, 1);
        assert_eq!((one.offset_mm, one.offset_sd_mm), ([0.0; 2], None));
        assert!(one.energy_scale != 1.0, "the step's energy scale is used at once");
        let (two, err, _) = calibrated_any(params, [3, 7], None, MIN_OFFSET_STEPS);
        assert!(
            two.offset_sd_mm.is_some() && err < 0.1,
            "{:?} off by {err:.3} mm",
            two.offset_mm
        );
    }

    /// Steps that disagree on `c` more than their formal sds allow widen the offset's sd
    /// to their scatter; steps that agree leave it at the formal sd and the frame term.
    #[test]
    fn the_offset_sd_is_no_smaller_than_the_steps_disagree() {
        let with_steps = |c_x: &[f64]| {
            let mut cal = SelfCal::new(&RigModel::default());
            for &c in c_x {
                let w = 1.0 / 0.001f64.powi(2);
                cal.c_steps.push([c, 0.0]);
                for a in 0..2 {
                    cal.c_sum[a] += [c, 0.0][a] * w;
                    cal.c_w[a] += w;
                }
                cal.positions.push([0.0; 2]);
                cal.steps.push(StepFit {
                    delta_mm: [0.0; 2],
                    b_mm: [c, 0.0],
                    energy_scale: 1.0,
                    shape_scale: [1.0; 3],
                    sd: [0.001; NP],
                    rms_mm: 0.02,
                    shots: 9,
                });
            }
            let e = cal.estimate();
            (e.offset_sd_mm.unwrap(), e.frame_sd_mm)
        };
        let (agree, frame) = with_steps(&[0.1, 0.1, 0.1]);
        let formal = (0.001f64.powi(2) / 3.0 + frame * frame).sqrt();
        assert!((agree - formal).abs() < 1e-9, "{agree} vs {formal}");
        // c_x = 0, 0.1, 0.2: sample variance 0.01 on x, 0 on y, 0.005 per axis.
        let (apart, frame) = with_steps(&[0.0, 0.1, 0.2]);
        assert!((apart - (0.005 + frame * frame).sqrt()).abs() < 1e-9, "{apart}");
    }

    /// A rig model and plant without the incidence loss (`--ideal`, `bias = "none"`, or
    /// `incidence = false`): the step model without it recovers the offset and the energy.
    #[test]
    fn without_incidence_the_offset_and_energy_scale_are_recovered() {
        let params = PlantParams {
            shape_spread: false,
            rayleigh_range_mm: 0.0,
            crater: crate::plant::CraterFamily::Model,
            heat_gain: 0.0,
            incidence: false,
            ..PlantParams::default()
        };
        let (e, err) = calibrated(params, [3, 7], None);
        assert!(err < 0.05, "offset {:?} off by {err:.3} mm", e.offset_mm);
    }

    /// A rig whose delivered energy drops mid-session (a window fouled at once): with
    /// forgetting the estimate follows it, without it the early steps hold it back.
    #[test]
    fn forgetting_follows_a_rig_whose_energy_changed() {
        let params = PlantParams {
            shape_spread: false,
            rayleigh_range_mm: 0.0,
            crater: crate::plant::CraterFamily::Model,
            heat_gain: 0.0,
            energy_noise: false,
            ..PlantParams::default()
        };
        let run = |forgetting: f64| {
            let g = Grid::centered(70, 70, 0.1, [0.0, 0.0]);
            let z0 = crate::model::scene::uneven_surface(g, 0.03, 0.8, &mut rng_for(4, "s", 0));
            let mut plant = Plant::new(z0, params.clone(), laser(), 9);
            let mut cal = SelfCal::new(&RigModel::default());
            cal.forgetting = forgetting;
            let mut prev = plant.scan();
            let (mut early, mut late) = (Vec::new(), Vec::new());
            for k in 0..10 {
                let batch = shots(k % 5, 9);
                let drop = if k < 4 { 1.0 } else { 0.75 };
                for s in &batch {
                    let d = plant.fire_with_energy(s, laser().energy_j(s).unwrap() * drop);
                    let ratio = d.delivered_j / laser().energy_j(s).unwrap();
                    if k < 4 {
                        early.push(ratio)
                    } else {
                        late.push(ratio)
                    }
                }
                let new = plant.scan();
                cal.update(&prev, &new, &batch, &laser(), params.speckle_sd_mm)
                    .expect("fit");
                prev = new;
            }
            let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
            (cal.estimate().energy_scale, mean(&early), mean(&late))
        };
        let (kept, early, late) = run(1.0);
        let (forgot, _, _) = run(0.5);
        assert!(late < 0.85 * early, "the drop is delivered: {early} then {late}");
        assert!(
            (forgot / late - 1.0).abs() < 0.05,
            "with forgetting the estimate {forgot} follows the late energy {late}"
        );
        assert!(
            (forgot - late).abs() < 0.5 * (kept - late).abs(),
            "without forgetting {kept} stays nearer the early {early} (late {late}, forgetting {forgot})"
        );
    }

    /// The default plant's tapered craters are not the model's super-Gaussian: near
    /// threshold they are bowls, and the tissue's threshold is lower than the model's. Read with the model's shape they look like a weak
    /// laser (the energy scale came out ~20 % low and the offset 0.16–0.22 mm off, seeds
    /// 1–3); with sigma and P fitted beside them both are recovered. The plant's incidence
    /// loss is on: over six sessions the offset's error is 0.018–0.050 mm (median 0.039).
    #[test]
    fn craters_unlike_the_models_are_learned_as_shape_not_as_energy_or_offset() {
        let params = PlantParams {
            heat_gain: 0.0,
            rayleigh_range_mm: 0.0,
            ..PlantParams::default()
        };
        assert_eq!(params.crater, crate::plant::CraterFamily::Tapered);
        let mut errs = Vec::new();
        for seeds in [[2, 2], [2, 3], [3, 4], [5, 6], [7, 8], [9, 1]] {
            let (e, err, s_true) = calibrated_any(params.clone(), seeds, Some(|i| 20.5 + 0.9 * (i % 6) as f64), 6);
            // The tissue's threshold (1.88 J) is below the model's 1.939 J and its depth
            // per joule higher at low energy: with A held, only the energy scale can carry
            // the deeper near-threshold cuts, so it reads high. A threshold or an
            // energy-dependent crater in the fit (issue 31) would separate them.
            assert!(e.energy_scale > s_true, "{seeds:?}: {} vs {s_true}", e.energy_scale);
            // Near threshold the bowl is far from the model's flat top: P comes down.
            assert!(e.shape_scale[2] < 0.5, "{seeds:?}: {:?}", e.shape_scale);
            assert_eq!(e.shape_scale[0], 1.0, "A is held at the model's");
            assert!(err < 0.06, "{seeds:?}: offset {:?} off by {err:.3} mm", e.offset_mm);
            errs.push(err);
        }
        errs.sort_by(f64::total_cmp);
        let median = 0.5 * (errs[2] + errs[3]);
        assert!(median < 0.05, "median offset error {median:.3} mm ({errs:?})");
    }
}
