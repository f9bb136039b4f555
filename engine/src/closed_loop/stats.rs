//! What planning cost over a run: trees, rescans, evaluations, time, and how long each
//! replan kept the rig waiting.

use crate::plan::Plan;
use serde::Serialize;

/// The loop's counts, summed over its trees.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PlanStats {
    /// Trees planned (a retry tree counts with the tree it retries).
    pub replans: usize,
    /// Rescans taken (the initial scan not counted).
    pub rescans: usize,
    /// Candidate evaluations.
    pub evaluations: u64,
    /// Candidates × their perturbation samples.
    pub sample_evaluations: u64,
    /// Candidates rejected because a sample crossed the constraint.
    pub rejected: u64,
    /// Seconds spent planning.
    pub plan_s: f64,
    /// Each replan's latency (s): from the scan it follows (or the last shot) to its plan,
    /// the rescan's registration, segmentation and calibration included, the scan's
    /// acquisition not.
    pub replan_s: Vec<f64>,
    /// Each stitched scan's summary (scans of several OCT fields only).
    pub scan_fields: Vec<crate::closed_loop::fields::FieldsSummary>,
}

impl PlanStats {
    /// Notes `scan` when it was stitched from several fields, measured against the
    /// world's truth (`truth` is asked only then).
    pub fn note_fields(
        &mut self,
        scan: &crate::closed_loop::world::Scan,
        truth: impl FnOnce() -> Option<crate::model::heightfield::Heightfield>,
    ) {
        if scan.stitch.is_some() {
            let t = truth();
            self.scan_fields
                .extend(crate::closed_loop::fields::FieldsSummary::of(scan, t.as_ref()));
        }
    }
}

/// Median, 95th percentile and maximum of a run's replan latencies, in ms
/// (`metrics.json`'s `replan_ms`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Latency {
    /// Median (the mean of the middle two of an even count).
    pub median: f64,
    /// 95th percentile, nearest rank (the smallest value at least 95 % of them do not exceed).
    pub p95: f64,
    /// Largest.
    pub max: f64,
    /// How many.
    pub count: usize,
}

impl Latency {
    /// The figures of latencies `seconds`; `None` for none.
    pub fn of(seconds: &[f64]) -> Option<Latency> {
        let mut ms: Vec<f64> = seconds.iter().map(|s| s * 1e3).collect();
        if ms.is_empty() {
            return None;
        }
        ms.sort_by(f64::total_cmp);
        let n = ms.len();
        let median = if n % 2 == 1 {
            ms[n / 2]
        } else {
            0.5 * (ms[n / 2 - 1] + ms[n / 2])
        };
        let rank = (0.95 * n as f64).ceil() as usize;
        Some(Latency {
            median,
            p95: ms[rank.clamp(1, n) - 1],
            max: ms[n - 1],
            count: n,
        })
    }
}

impl PlanStats {
    /// Counts one tree (a first tree or its retry).
    pub fn add_tree(&mut self, plan: &Plan) {
        self.evaluations += plan.evaluations;
        self.sample_evaluations += plan.sample_evaluations;
        self.rejected += plan.rejected;
        self.plan_s += plan.wall_s;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trees_add_up_and_a_replan_is_counted_apart_from_its_trees() {
        let plan = |e: u64, s: u64, r: u64, t: f64| Plan {
            shots: Vec::new(),
            root_cost: 1.0,
            best_cost: 1.0,
            nodes: 1,
            evaluations: e,
            sample_evaluations: s,
            rejected: r,
            rounds: 1,
            max_depth: 0,
            wall_s: t,
        };
        let mut st = PlanStats::default();
        st.add_tree(&plan(10, 40, 3, 0.5));
        st.add_tree(&plan(20, 80, 1, 0.25));
        assert_eq!((st.evaluations, st.sample_evaluations, st.rejected), (30, 120, 4));
        assert_eq!((st.plan_s, st.replans), (0.75, 0));
    }

    #[test]
    fn latencies_give_median_nearest_rank_p95_and_max_in_ms() {
        assert_eq!(Latency::of(&[]), None);
        let one = Latency::of(&[0.25]).unwrap();
        assert_eq!((one.median, one.p95, one.max, one.count), (250.0, 250.0, 250.0, 1));
        // 1..=20 ms, shuffled: median 10.5, p95 the 19th value, max 20.
        let s: Vec<f64> = (1..=20).map(|k| ((k * 7) % 20 + 1) as f64 * 1e-3).collect();
        let l = Latency::of(&s).unwrap();
        assert!(
            (l.median - 10.5).abs() < 1e-9 && (l.p95 - 19.0).abs() < 1e-9 && (l.max - 20.0).abs() < 1e-9,
            "{l:?}"
        );
        // 21 values: p95 is the 20th (ceil(19.95)), the median the 11th.
        let s: Vec<f64> = (1..=21).map(|k| k as f64 * 1e-3).collect();
        let l = Latency::of(&s).unwrap();
        assert!((l.median - 11.0).abs() < 1e-9 && (l.p95 - 20.0).abs() < 1e-9, "{l:?}");
    }
}
