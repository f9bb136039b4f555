//! The planner knows only what a lab could know: nothing it plans before its first rescan
//! depends on a `[plant]` field (the simulation's truth). Each field is changed on its own;
//! a feedforward run's shots and a feedback run's shots before its first rescan must stay
//! byte for byte the same. Fields that change the initial scan itself (what the lab sees)
//! are the exception.

use super::{simulate, RunOptions};
use crate::model::shot::Shot;
use crate::plan::CpuEvaluator;
use crate::plant::PlantParams;
use crate::scenario::{test_scenario, Mode, Scenario};

/// Every `[plant]` field with a changed value (valid, and different from the default).
/// [`every_plant_field_is_in_the_table`] keeps it complete.
const CHANGED: &[(&str, &str)] = &[
    ("bias", "\"none\""),
    ("energy_noise", "false"),
    ("crater", "\"model\""),
    ("shape_spread", "false"),
    ("shape_sd", "[0.09, 0.1, 3.0]"),
    ("crater_radius_mm", "1.0"),
    ("crater_wall", "0.3"),
    ("crater_floor", "0.2"),
    ("crater_a_mm_per_j", "0.42"),
    ("crater_radius_law", "\"quadratic\""),
    ("crater_edge_sharpness", "6.0"),
    ("threshold_j", "1.6"),
    ("crater_shielding_j", "10.0"),
    ("crater_sd", "[0.1, 0.1, 0.1]"),
    ("crater_ellipticity_sd", "0.15"),
    ("pointing_mm", "[0.32, 0.06]"),
    ("pointing_jitter_mm", "0.05"),
    ("tilt_shift", "false"),
    ("incidence", "false"),
    ("incidence_law", "\"cos_fluence\""),
    ("energy_scale", "0.8"),
    ("crater_width_scale", "1.25"),
    ("rayleigh_range_mm", "3.0"),
    ("focus_z_mm", "-1.0"),
    ("debris_loss_per_shot", "0.1"),
    ("clean_every", "2"),
    ("heat_gain", "1.0"),
    ("heat_diffusivity_mm2_per_s", "0.05"),
    ("heat_radius_mm", "0.8"),
    ("heat_window_s", "90.0"),
    ("shot_period_s", "1.0"),
    ("scan_duration_s", "5.0"),
    ("drift_sd_pct_per_min", "3.0"),
    ("drift_max_pct", "10.0"),
    // These change the initial scan itself: what the lab sees differs, so the plan may.
    ("speckle_sd_mm", "0.04"),
    ("reposition_mm", "[0.14, 0.02]"),
];

/// Fields of [`CHANGED`] that change the first scan.
const CHANGE_THE_SCAN: [&str; 2] = ["speckle_sd_mm", "reposition_mm"];

fn scenario(extra: &str, plant: &str) -> Scenario {
    test_scenario(&format!(
        "[[structures]]\nkind = \"sphere\"\ncenter_mm = [0.3, 0.0]\nradius_mm = 1.0\ntop_below_surface_mm = 0.5\n\
         [planner]\nnodes = 300\n[run]\nrescan_every = 4\nmax_shots = 4\n{extra}\n[plant]\n{plant}\n"
    ))
}

fn shots(sc: &Scenario, mode: Mode) -> Vec<Shot> {
    let scene = sc.build_scene(3).expect("scene");
    simulate(
        sc,
        &scene,
        RunOptions::simulation(mode, false, 3),
        &CpuEvaluator,
        &mut |_| {},
    )
    .expect("run")
    .shots
}

#[test]
fn every_plant_field_is_in_the_table() {
    let t = toml::Value::try_from(PlantParams::default()).expect("serialises");
    let fields: Vec<&String> = t.as_table().expect("a table").keys().collect();
    for f in &fields {
        assert!(
            CHANGED.iter().any(|(k, _)| k == f),
            "[plant] {f} is not in the leak test's table: add it with a changed value"
        );
    }
    for (k, _) in CHANGED {
        assert!(
            fields.iter().any(|f| f == k),
            "the table names {k}, which [plant] no longer has"
        );
    }
}

#[test]
fn nothing_planned_before_the_first_rescan_depends_on_the_plant() {
    for (extra, what) in [
        ("", "plant scans"),
        (
            "[scan]\nsource = \"oct\"\nascans_per_cell = 2\ndepth_mm = 2.2\n",
            "OCT scans",
        ),
    ] {
        let reference: Vec<Vec<Shot>> = [Mode::Feedforward, Mode::Feedback]
            .iter()
            .map(|&m| shots(&scenario(extra, ""), m))
            .collect();
        assert!(
            reference.iter().all(|s| s.len() == 4),
            "{what}: both runs fire their 4 shots"
        );
        for (field, value) in CHANGED {
            if CHANGE_THE_SCAN.contains(field) {
                continue;
            }
            let sc = scenario(extra, &format!("{field} = {value}"));
            for (k, mode) in [Mode::Feedforward, Mode::Feedback].into_iter().enumerate() {
                assert_eq!(
                    shots(&sc, mode),
                    reference[k],
                    "{what}, {mode:?}: [plant] {field} = {value} changed what the planner planned before it saw a rescan"
                );
            }
        }
    }
}

#[test]
fn the_plants_scan_settings_do_change_what_the_lab_sees() {
    // The exception is real: the first scan, and so the plan, follows these fields.
    for field in CHANGE_THE_SCAN {
        let (_, value) = CHANGED.iter().find(|(k, _)| *k == field).expect("in the table");
        let changed = shots(&scenario("", &format!("{field} = {value}")), Mode::Feedforward);
        assert_ne!(changed, shots(&scenario("", ""), Mode::Feedforward), "{field}");
    }
}
