//! `rats plan`: one tree from the initial surface, its shots and predicted metrics, and
//! (with `--out`) the executable plan file for `rats execute`.

use crate::backend::{self, BackendArg};
use crate::execute_cmd;
use anyhow::Result;
use clap::Args;
use rats_engine::closed_loop::metrics;
use rats_engine::plan::{self as planner, Planner};
use rats_engine::scenario::Scenario;
use serde_json::json;
use std::path::PathBuf;

/// `rats plan` arguments.
#[derive(Args)]
pub struct PlanArgs {
    /// Scenario TOML file or built-in name. Default: the embedded square_well.
    scenario: Option<String>,
    /// Seed of the tree.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Print JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Evaluation backend.
    #[arg(long, value_enum, default_value = "auto")]
    backend: BackendArg,
    /// Also write the executable plan file (for `rats execute`).
    #[arg(long, value_name = "PLAN.json")]
    out: Option<PathBuf>,
    #[command(flatten)]
    set: crate::set_arg::SetArgs,
}

/// `rats plan`.
pub fn cmd_plan(a: PlanArgs) -> Result<()> {
    let name = a.scenario.as_deref().unwrap_or("square_well");
    let sc = Scenario::resolve_with(name, &a.set.set)?;
    let backend = backend::open(a.backend)?;
    let scene = sc.build_scene(a.seed)?;
    let laser = sc.planner_laser();
    let evaluator = backend.evaluator();
    // A plan file is executed open loop, with no rescan to correct it: with
    // `[constraint] plant_allowance` it is planned against the constraint made safe for
    // its rig model's worst case (`[rig_model]`), as the closed loop plans; the file says
    // which.
    let robust = a.out.is_some() && sc.file.constraint.allowance(false);
    let mut plan_scene = scene.clone();
    if robust {
        let opts = rats_engine::closed_loop::RunOptions::simulation(sc.file.run.mode, false, a.seed);
        plan_scene.constraint = rats_engine::plan::allowance::worst_case_constraint(
            scene.grid(),
            &scene.constraint,
            &scene.z0.z_mm,
            &opts.rig_model(&sc),
            &laser,
            false,
        );
    }
    let planner = Planner::new(&plan_scene, &laser, &sc.file.planner, evaluator);
    let plan = planner.plan_tree(&scene.z0, sc.file.planner.nodes, a.seed);
    if let Some(p) = &a.out {
        execute_cmd::write_plan(p, name, a.seed, scene.grid(), &plan.shots, robust)?;
    }
    let z = planner::predict_surface(&scene.z0, &laser, &plan.shots)?;
    let pm = metrics::compute(&scene, &z.z_mm);
    let energies: Vec<f64> = plan.shots.iter().map(|s| laser.energy_j(s)).collect::<Result<_, _>>()?;
    if a.json {
        let shots: Vec<_> = plan
            .shots
            .iter()
            .zip(&energies)
            .map(|(s, e)| json!({"x_mm": s.x_mm, "y_mm": s.y_mm, "z_mm": s.z_mm, "tilt_x_rad": s.tilt_x_rad, "tilt_y_rad": s.tilt_y_rad, "duty_pct": s.duty_pct, "energy_j": e}))
            .collect();
        let v = json!({"scenario": sc.file.name, "seed": a.seed, "backend": evaluator.name(), "adapter": backend.adapter, "nodes": plan.nodes, "evaluations": plan.evaluations, "tree_ms": plan.wall_s * 1e3, "root_cost_mm": plan.root_cost, "best_cost_mm": plan.best_cost, "shots": shots, "predicted": pm});
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!(
        "{} shots planned ({} nodes, {} evaluations, {:.1} ms); cost {:.3} -> {:.3} mm",
        plan.shots.len(),
        plan.nodes,
        plan.evaluations,
        plan.wall_s * 1e3,
        plan.root_cost,
        plan.best_cost
    );
    println!(
        "{:>3} {:>9} {:>9} {:>11} {:>11} {:>8} {:>9}",
        "#", "x_mm", "y_mm", "tilt_x_rad", "tilt_y_rad", "duty_%", "energy_J"
    );
    for (i, (s, e)) in plan.shots.iter().zip(&energies).enumerate() {
        println!(
            "{:>3} {:>9.3} {:>9.3} {:>11.4} {:>11.4} {:>8.2} {:>9.3}",
            i + 1,
            s.x_mm,
            s.y_mm,
            s.tilt_x_rad,
            s.tilt_y_rad,
            s.duty_pct,
            e
        );
    }
    println!(
        "predicted: RMSE {:.3} mm, MAE {:.3} mm, %OC {:.1}, %UC {:.1}, IoU {:.1}%, violations {}",
        pm.rmse_mm,
        pm.mae_mm,
        pm.overcut_pct,
        pm.undercut_pct,
        100.0 * pm.iou,
        pm.constraint_violations
    );
    Ok(())
}
