//! Which copy of the CPU kernels runs: the fastest on this machine, by measurement.
//!
//! The copies ([`KernelCopy`]) compute the same bits (`kernels::exactness`), so the choice
//! is a matter of speed alone, and a feature flag does not settle it: AVX-512's wider
//! registers can lose to AVX2 where a CPU splits them into halves or lowers its clock.
//! On first use the process times every copy this CPU can run on a fixed problem (a few
//! milliseconds: [`PROBE_SHOTS`] shots on a 96 × 96 grid, best of [`PROBE_ROUNDS`]
//! interleaved rounds) and keeps the fastest. `RATS_KERNEL_COPY=baseline|avx2|avx512`
//! chooses instead (a copy this CPU cannot run is refused, and the measurement decides).

use super::{apply_shot_with, evaluate_shot_with, GridInfo, KernelShot, Model, NO_CONSTRAINT_MM};
use crate::model::heightfield::Grid;
use crate::model::kernel_math::KernelCopy;
use crate::model::lti::LtiParams;
use std::sync::OnceLock;
use std::time::Instant;

/// Shots per timed round.
pub const PROBE_SHOTS: usize = 160;
/// Rounds; each copy's time is its fastest round.
pub const PROBE_ROUNDS: usize = 5;

/// How the running copy was chosen.
#[derive(Clone, Debug, PartialEq)]
pub struct CopyChoice {
    /// The copy that runs.
    pub chosen: KernelCopy,
    /// Why: `"measured"`, `"RATS_KERNEL_COPY"`, or a sentence on a refused request.
    pub how: String,
    /// Each copy this CPU runs with its fastest round (ns per shot: one evaluation, and an
    /// application every fourth shot).
    pub ns_per_shot: Vec<(KernelCopy, f64)>,
}

/// The copy this process runs (chosen on the first call).
#[inline(always)]
pub fn kernel_copy() -> KernelCopy {
    choice().chosen
}

/// The copy this process runs, described for benchmark reports (a figure says what
/// produced it), e.g. `"avx512, 16-cell windows, packed profile"`.
pub fn cpu_kernels() -> &'static str {
    kernel_copy().describe()
}

/// How [`kernel_copy`] was chosen, with the measurement.
pub fn choice() -> &'static CopyChoice {
    static CHOICE: OnceLock<CopyChoice> = OnceLock::new();
    CHOICE.get_or_init(|| choose(std::env::var("RATS_KERNEL_COPY").ok().as_deref(), measure()))
}

/// The copy to run given a `RATS_KERNEL_COPY` value and the measurement: the requested
/// copy where this CPU runs it, else the fastest measured (the first of equals).
pub fn choose(request: Option<&str>, ns_per_shot: Vec<(KernelCopy, f64)>) -> CopyChoice {
    let fastest = ns_per_shot
        .iter()
        .copied()
        .fold(None::<(KernelCopy, f64)>, |best, (c, t)| match best {
            Some((_, b)) if b <= t => best,
            _ => Some((c, t)),
        })
        .map_or(KernelCopy::Baseline, |(c, _)| c);
    let (chosen, how) = match request.filter(|r| !r.trim().is_empty()) {
        None => (fastest, "measured".to_string()),
        Some(r) => match KernelCopy::parse(r) {
            Some(c) if ns_per_shot.iter().any(|&(m, _)| m == c) => (c, "RATS_KERNEL_COPY".to_string()),
            Some(c) => (
                fastest,
                format!(
                    "RATS_KERNEL_COPY={} refused: this CPU cannot run it; measured",
                    c.name()
                ),
            ),
            None => (
                fastest,
                format!(
                    "RATS_KERNEL_COPY={r:?} refused: not one of {:?}; measured",
                    KernelCopy::ALL.map(KernelCopy::name)
                ),
            ),
        },
    };
    CopyChoice {
        chosen,
        how,
        ns_per_shot,
    }
}

/// Times every copy this CPU runs on the probe problem (ns per shot, fastest round).
pub fn measure() -> Vec<(KernelCopy, f64)> {
    let grid = Grid::centered(96, 96, 0.05, [0.0, 0.0]);
    let g = GridInfo::from(&grid);
    let lti = LtiParams::default();
    let m = Model::from(&lti);
    // A surface with relief, a 3 mm well, a structure under one side.
    let parent: Vec<f32> = (0..grid.len())
        .map(|i| {
            let (x, y) = (grid.x_mm(i % grid.nx), grid.y_mm(i / grid.nx));
            (0.08 * (3.0 * x).sin() * (2.0 * y).cos()) as f32
        })
        .collect();
    let target: Vec<f32> = (0..grid.len())
        .map(|i| {
            let (x, y) = (grid.x_mm(i % grid.nx), grid.y_mm(i / grid.nx));
            parent[i] - if x.abs() < 1.5 && y.abs() < 1.5 { 1.5 } else { 0.0 }
        })
        .collect();
    let constraint: Vec<f32> = (0..grid.len())
        .map(|i| {
            if grid.x_mm(i % grid.nx) > 1.0 {
                parent[i] - 1.2
            } else {
                NO_CONSTRAINT_MM
            }
        })
        .collect();
    let roi = vec![1.0f32; grid.len()];
    // Aims on a sunflower spiral over the well, energies across Table I, small tilts.
    let shots: Vec<KernelShot> = (0..PROBE_SHOTS)
        .map(|k| {
            let r = 1.6 * ((k as f32 + 0.5) / PROBE_SHOTS as f32).sqrt();
            let a = k as f32 * 2.399_963;
            let (x, y) = (r * a.cos(), r * a.sin());
            let tilt = [0.1 * (k as f32 * 0.7).sin(), 0.1 * (k as f32 * 1.3).cos()];
            let e = 2.0 + 9.0 * ((k * 37) % PROBE_SHOTS) as f32 / PROBE_SHOTS as f32;
            let z = crate::model::heightfield::bilinear(&grid, &parent, x, y);
            KernelShot::new(&lti, [x, y, z], tilt, e)
        })
        .collect();
    let copies: Vec<KernelCopy> = KernelCopy::ALL.into_iter().filter(|c| c.runs_here()).collect();
    let mut best = vec![f64::INFINITY; copies.len()];
    let mut z = parent.clone();
    for round in 0..PROBE_ROUNDS {
        // Interleaved, each round in another order, so that a burst of other work or a
        // clock change does not fall on one copy only.
        for j in 0..copies.len() {
            let k = (j + round) % copies.len();
            let c = copies[k];
            z.copy_from_slice(&parent);
            let t0 = Instant::now();
            for (n, s) in shots.iter().enumerate() {
                let e = evaluate_shot_with(c, &g, &m, &z, &target, &constraint, &roi, &[], s, -4.0, 1.0, 2.0);
                std::hint::black_box(e);
                if n % 4 == 0 {
                    std::hint::black_box(apply_shot_with(c, &g, &m, &mut z, &[], s, -4.0, 1.0));
                }
            }
            let ns = t0.elapsed().as_secs_f64() * 1e9 / PROBE_SHOTS as f64;
            best[k] = best[k].min(ns);
        }
    }
    copies.into_iter().zip(best).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fastest_measured_copy_is_chosen_unless_a_runnable_one_is_requested() {
        let m = vec![
            (KernelCopy::Baseline, 900.0),
            (KernelCopy::Avx2, 300.0),
            (KernelCopy::Avx512, 320.0),
        ];
        let c = choose(None, m.clone());
        assert_eq!((c.chosen, c.how.as_str()), (KernelCopy::Avx2, "measured"));
        let c = choose(Some("avx512"), m.clone());
        assert_eq!((c.chosen, c.how.as_str()), (KernelCopy::Avx512, "RATS_KERNEL_COPY"));
        let c = choose(Some(" baseline "), m.clone());
        assert_eq!(c.chosen, KernelCopy::Baseline);
        assert_eq!(
            choose(Some(""), m.clone()).chosen,
            KernelCopy::Avx2,
            "empty means unset"
        );
        // A copy this CPU did not run, or a name that is none, falls back to the measurement
        // and says so.
        let only_base = vec![(KernelCopy::Baseline, 900.0)];
        let c = choose(Some("avx512"), only_base);
        assert_eq!(c.chosen, KernelCopy::Baseline);
        assert!(c.how.contains("cannot run"), "{}", c.how);
        let c = choose(Some("sse9"), m);
        assert_eq!(c.chosen, KernelCopy::Avx2);
        assert!(c.how.contains("\"sse9\"") && c.how.contains("avx512"), "{}", c.how);
        assert_eq!(
            choose(None, vec![]).chosen,
            KernelCopy::Baseline,
            "nothing measured: the baseline"
        );
    }

    #[test]
    fn the_measurement_times_every_copy_this_cpu_runs() {
        let m = measure();
        let runs: Vec<KernelCopy> = KernelCopy::ALL.into_iter().filter(|c| c.runs_here()).collect();
        assert_eq!(m.iter().map(|&(c, _)| c).collect::<Vec<_>>(), runs);
        assert!(m.iter().all(|&(_, t)| t.is_finite() && t > 0.0), "{m:?}");
        let chosen = choice();
        assert!(chosen.chosen.runs_here(), "{chosen:?}");
    }
}
