//! What a run produced ([`RunResult`]) and its `metrics.json` object, whose schema is
//! `engine/schema/metrics.schema.json` (a test checks that the two agree).

use super::StopReason;
use crate::closed_loop::metrics::Metrics;
use crate::closed_loop::selfcal::StepFit;
use crate::closed_loop::world::RigTruth;
use crate::model::heightfield::Heightfield;
use crate::model::scene::Scene;
use crate::model::shot::Shot;
use crate::plan::uncertainty::RigEstimate;
use crate::plant::Delivery;
use crate::scenario::Mode;
use serde::Serialize;

/// The JSON Schema of `metrics.json` (draft 2020-12).
pub const METRICS_SCHEMA: &str = include_str!("../../schema/metrics.schema.json");

/// Removed volume and IoU after a shot, in truth (where known) and as the planner believes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct HistoryRow {
    /// Shots executed so far.
    pub shot: usize,
    /// True removed volume (mm³); `None` on a real rig.
    pub removed_volume_mm3: Option<f64>,
    /// Removed volume of the planner's belief (mm³).
    pub predicted_removed_volume_mm3: f64,
    /// True IoU; `None` on a real rig.
    pub iou: Option<f64>,
    /// Believed IoU.
    pub predicted_iou: f64,
}

/// Everything a run produced.
#[derive(Clone, Debug)]
pub struct RunResult {
    /// Executed shots in order.
    pub shots: Vec<Shot>,
    /// What reached the tissue, one per shot, when the world reports it (simulations);
    /// empty otherwise.
    pub deliveries: Vec<Delivery>,
    /// Volumes after every shot (row 0: before the first).
    pub history: Vec<HistoryRow>,
    /// Trees planned.
    pub replans: usize,
    /// Rescans taken (the initial scan not counted).
    pub rescans: usize,
    /// Why the run ended.
    pub stop_reason: StopReason,
    /// Metrics of the true final surface; of the belief when the world has no truth
    /// (see [`RunResult::metrics_from_truth`]).
    pub metrics: Metrics,
    /// Whether [`RunResult::metrics`] come from the truth.
    pub metrics_from_truth: bool,
    /// Metrics of the planner's final belief.
    pub predicted: Metrics,
    /// Cells the planner's own predictions of the executed shots put below the constraint
    /// it planned with.
    pub predicted_violations: usize,
    /// The scene the planner planned on (objective laid on the scan, planning constraint).
    pub plan_scene: Scene,
    /// Candidate evaluations over all trees.
    pub evaluations: u64,
    /// Candidates × their perturbation samples over all trees (what the device evaluates;
    /// the CPU twins skip the samples that cannot change a verdict).
    pub sample_evaluations: u64,
    /// Candidates rejected because a sample crossed the constraint, over all trees.
    pub rejected: u64,
    /// Seconds spent planning.
    pub plan_s: f64,
    /// Each replan's latency (s; [`crate::closed_loop::stats::PlanStats::replan_s`]).
    pub replan_s: Vec<f64>,
    /// Each scan stitched from several OCT fields (`metrics.json`'s `oct_fields`).
    pub scan_fields: Vec<crate::closed_loop::fields::FieldsSummary>,
    /// Seconds of the whole run.
    pub wall_s: f64,
    /// The true final surface, when the world knows it.
    pub final_surface: Option<Heightfield>,
    /// The planner's final belief.
    pub belief: Heightfield,
    /// What the loop learned of the rig by the end.
    pub estimate: RigEstimate,
    /// The rig's true offset and energy scale, where the world knows them.
    pub rig_truth: Option<RigTruth>,
    /// The self-calibration's steps.
    pub calibration_steps: Vec<StepFit>,
    /// The IoU a flat-topped tool of the smallest crater radius could reach without
    /// overcut, with the run's final lateral uncertainty (`metrics::iou_ceiling`).
    pub iou_ceiling: f64,
    /// That lateral uncertainty (mm).
    pub final_lateral_uncertainty_mm: f64,
    /// Every rescan compared with what its step's robust samples allowed.
    pub step_checks: Vec<crate::closed_loop::mismatch::StepCheck>,
    /// The clearance margin the constraint adds to a structure's top (mm).
    pub clearance_margin_mm: f64,
    /// The planning constraint's height above the true one where it is smallest (mm;
    /// [`crate::closed_loop::metrics::constraint_gap`]); `None` where they share no cell.
    pub plan_constraint_gap_mm: Option<f64>,
    /// Cells with a true constraint where the planner had none.
    pub plan_constraint_uncovered: usize,
}

impl RunResult {
    /// The constraint the planner planned with (worst-case and/or scan-derived).
    pub fn plan_constraint(&self) -> &[f32] {
        &self.plan_scene.constraint
    }

    /// The `metrics.json` object, a contract other tools read. Every field is documented
    /// in [`METRICS_SCHEMA`] (`engine/schema/metrics.schema.json`); the CLI adds
    /// `adapter`, and with `--rig` also `rig` and `log`.
    pub fn metrics_json(
        &self,
        scenario: &str,
        mode: Mode,
        seed: u64,
        ideal: bool,
        backend: &str,
        grid: &crate::model::heightfield::Grid,
    ) -> serde_json::Value {
        let m = &self.metrics;
        serde_json::json!({
            "scenario": scenario,
            "mode": mode.to_string(),
            "seed": seed,
            "ideal": ideal,
            "backend": backend,
            "shots": self.shots.len(),
            "replans": self.replans,
            "rescans": self.rescans,
            "stop_reason": self.stop_reason.to_string(),
            "metrics_from": if self.metrics_from_truth { "truth" } else { "belief" },
            "rmse_mm": m.rmse_mm,
            "mae_mm": m.mae_mm,
            "overcut_pct": m.overcut_pct,
            "undercut_pct": m.undercut_pct,
            "iou": m.iou,
            "objective_volume_mm3": m.objective_volume_mm3,
            "removed_volume_mm3": m.removed_volume_mm3,
            "collateral_mm3": m.collateral_mm3,
            "max_overcut_mm": m.max_overcut_mm,
            "min_clearance_mm": m.min_clearance_mm,
            "clearance_margin_mm": self.clearance_margin_mm,
            "plan_constraint_above_true_mm": self.plan_constraint_gap_mm,
            "plan_constraint_uncovered_cells": self.plan_constraint_uncovered,
            "predicted_iou": self.predicted.iou,
            "predicted_constraint_violations": self.predicted_violations,
            "true_constraint_violations": if self.metrics_from_truth { serde_json::json!(m.constraint_violations) } else { serde_json::Value::Null },
            "estimated_offset_mm": self.estimate.offset_mm,
            "estimated_offset_sd_mm": self.estimate.offset_sd_mm,
            "true_offset_mm": self.rig_truth.map(|t| t.offset_mm),
            "estimated_energy_scale": self.estimate.energy_scale,
            "estimated_energy_scale_sd": self.estimate.energy_scale_sd,
            "true_energy_scale": self.rig_truth.map(|t| t.energy_scale),
            "estimated_shape_scale": self.estimate.shape_scale,
            "calibration_steps": self.calibration_steps.len(),
            "iou_ceiling": self.iou_ceiling,
            "final_lateral_uncertainty_mm": self.final_lateral_uncertainty_mm,
            "mismatched_steps": self.step_checks.iter().filter(|c| c.mismatch()).count(),
            "worst_excess_mm": self.step_checks.iter().map(|c| c.worst_mm).fold(0.0, f64::max),
            "worst_beyond_share": self.step_checks.iter().map(|c| c.beyond_cells as f64 / c.cut_cells.max(1) as f64).fold(0.0, f64::max),
            "evaluations": self.evaluations,
            "sample_evaluations": self.sample_evaluations,
            "rejected_candidates": self.rejected,
            "rejected_share": (self.evaluations > 0).then(|| self.rejected as f64 / self.evaluations as f64),
            "evaluations_per_s": self.evaluations as f64 / self.plan_s.max(1e-9),
            "replan_ms": crate::closed_loop::stats::Latency::of(&self.replan_s),
            "oct_fields": crate::closed_loop::fields::oct_fields_json(&self.scan_fields),
            "wall_s": self.wall_s,
            "grid": grid,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::closed_loop::{simulate, RunOptions};
    use crate::plan::CpuEvaluator;
    use crate::scenario::test_scenario;

    /// The fields the CLI adds to the object (`adapter`; with `--rig`, `rig` and `log`).
    const ADDED_BY_THE_CLI: [&str; 3] = ["adapter", "rig", "log"];

    /// The schema documents every field `metrics_json` writes and nothing else, each with
    /// a description or a type, and requires every field but the CLI's. (The Python suite
    /// validates real `metrics.json` files against it with `jsonschema`.)
    #[test]
    fn metrics_json_writes_exactly_the_fields_of_its_schema() {
        let schema: serde_json::Value = serde_json::from_str(METRICS_SCHEMA).expect("the schema is JSON");
        let props = schema["properties"].as_object().expect("properties");
        let required: Vec<&str> = schema["required"]
            .as_array()
            .expect("required")
            .iter()
            .map(|v| v.as_str().expect("a name"))
            .collect();
        let sc = test_scenario("[planner]\nnodes = 200\n[run]\nmax_shots = 3\nrescan_every = 2\n");
        let scene = sc.build_scene(1).unwrap();
        let r = simulate(
            &sc,
            &scene,
            RunOptions::simulation(Mode::Feedback, false, 1),
            &CpuEvaluator,
            &mut |_| {},
        )
        .unwrap();
        let m = r.metrics_json("t", Mode::Feedback, 1, false, "cpu", scene.grid());
        let written: Vec<&str> = m.as_object().unwrap().keys().map(String::as_str).collect();
        for k in &written {
            assert!(
                props.contains_key(*k),
                "metrics.json writes `{k}`, which its schema does not document"
            );
            assert!(
                required.contains(k),
                "`{k}` is always written, so the schema must require it"
            );
        }
        for k in props.keys() {
            assert!(
                written.contains(&k.as_str()) || ADDED_BY_THE_CLI.contains(&k.as_str()),
                "the schema documents `{k}`, which metrics_json does not write"
            );
        }
        for (k, v) in m.as_object().unwrap() {
            let p = &props[k];
            let ok = match (p.get("type"), p.get("enum")) {
                (_, Some(e)) => e.as_array().unwrap().contains(v),
                (Some(t), _) => {
                    let types: Vec<&str> = match t {
                        serde_json::Value::String(s) => vec![s.as_str()],
                        a => a.as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect(),
                    };
                    types.iter().any(|t| match *t {
                        "string" => v.is_string(),
                        "integer" => v.is_u64() || v.is_i64(),
                        "number" => v.is_number(),
                        "boolean" => v.is_boolean(),
                        "null" => v.is_null(),
                        "array" => v.is_array(),
                        "object" => v.is_object(),
                        _ => false,
                    })
                }
                _ => true, // a `$ref` or `oneOf`: left to jsonschema in the Python suite
            };
            assert!(ok, "`{k}` = {v} does not match its schema {p}");
        }
    }
}
