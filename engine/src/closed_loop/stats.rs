//! What planning cost over a run: trees, rescans, evaluations, time.

use crate::planner::Plan;

/// The loop's counts, summed over its trees.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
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
}
