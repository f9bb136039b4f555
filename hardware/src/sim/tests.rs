//! The simulated rig's OCT is `rats run`'s: one scan model for both simulated worlds.

use super::*;
use crate::rig_config::RigConfig;
use crate::sessions::{objective_mask, sim_rig_config};
use rats_engine::closed_loop::plant_world::{run_plant, PlantWorld, SimOct};
use rats_engine::closed_loop::world::{Scan, World};
use rats_engine::closed_loop::RunOptions;
use rats_engine::model::scene::Scene;
use rats_engine::plant::PlantParams;
use rats_engine::scenario::{Mode, ScanSource, Scenario, SurfaceSpec};

/// The simulated rig's state for a run of `sc` on `scene` with `params` and `seed`, as
/// `start_sim` builds it (without its servers), and its rig.toml.
fn sim_state(sc: &Scenario, scene: &Scene, params: &PlantParams, seed: u64) -> (SimState, RigConfig) {
    let rig = sim_rig_config(scene.grid(), std::path::Path::new("."), &sc.file.scan);
    let oct = SimOct::new(sc, &scene.z0, seed).unwrap();
    let mut st = SimState::new(run_plant(sc, &scene.z0, params, seed), oct, Chain::new(&rig), 0.0, 0.01);
    st.lesion = objective_mask(scene);
    (st, rig)
}

/// The `k`-th scan (from 0) of an uneven surface through `rats run`'s world and through
/// the simulated rig's rendering, B-scan extraction and tissue-frame resampling, with a
/// repositioning error of `reposition_mm` (speckle off: only geometry is compared).
fn both_worlds(reposition_mm: f64, k: usize) -> (Scan, Scan) {
    let mut sc = Scenario::resolve("square_well").unwrap();
    sc.file.scan.source = ScanSource::Oct;
    sc.file.scan.speckle_looks = 0.0;
    sc.file.surface = SurfaceSpec::Uneven {
        amplitude_mm: 0.3,
        correlation_mm: 0.8,
    };
    let seed = 3;
    let scene = sc.build_scene(seed).unwrap();
    let mut params = RunOptions::simulation(Mode::Feedback, false, seed).plant_params(&sc);
    params.reposition_mm = [reposition_mm, 0.0];
    let grid = *scene.grid();

    let mut world = PlantWorld::new(&sc, &scene.z0, &params, seed).unwrap();
    let engine = (0..=k).map(|_| world.scan(&grid).unwrap()).last().unwrap();

    let (mut st, rig) = sim_state(&sc, &scene, &params, seed);
    let spacing = rig.calibration.oct_spacing;
    let (nx, ny, nz) = (rig.oct.a_scans, rig.oct.b_scans, rig.oct.depth_px);
    let vol = (0..=k).map(|_| st.render(nx, ny, nz, spacing)).last().unwrap();
    let base_from_oct = st.arm_pose() * rig.calibration.ee_from_oct.to_affine();
    let oct_from_tissue = base_from_oct.inverse() * st.chain.base_from_tissue;
    let extract = rig.oct.extract_params();
    let through_rig = crate::bscan::scan_in_tissue(vol, &oct_from_tissue, &grid, &extract).unwrap();
    (engine, through_rig)
}

/// Median and 99th percentile of |a − b| over the cells neither scan is blind at.
fn difference(a: &Scan, b: &Scan) -> (f32, f32) {
    let mut d: Vec<f32> = (0..a.surface.z_mm.len())
        .filter(|&i| !a.blind[i] && !b.blind[i])
        .map(|i| (a.surface.z_mm[i] - b.surface.z_mm[i]).abs())
        .collect();
    assert!(d.len() > a.surface.z_mm.len() / 2, "{} cells seen", d.len());
    d.sort_by(f32::total_cmp);
    (d[d.len() / 2], d[d.len() * 99 / 100])
}

#[test]
fn the_simulated_rig_and_rats_runs_world_scan_the_same_tissue() {
    // Both worlds' second scan, landed 0.3 mm off: the same surface.
    let (engine, rig) = both_worlds(0.3, 1);
    let (median, p99) = difference(&engine, &rig);
    assert!(
        median < 0.01 && p99 < 0.04,
        "median {median} mm, 99th percentile {p99} mm"
    );
    // The landing error is visible: without it, the scans differ.
    let (unshifted, _) = both_worlds(0.0, 1);
    let (median, _) = difference(&engine, &unshifted);
    assert!(
        median > 0.02,
        "a 0.3 mm landing error changed the scan by a median {median} mm only"
    );
}

/// The simulated rig extracts its scans with the scenario's `[scan] extract_*`.
#[test]
fn the_simulated_rigs_extraction_is_the_scenarios() {
    let mut sc = Scenario::resolve("small_well").unwrap();
    sc.file.scan.extract_lateral_smooth = 2;
    sc.file.scan.extract_median_radius = 3;
    let grid = *sc.build_scene(1).unwrap().grid();
    let rig = sim_rig_config(&grid, std::path::Path::new("."), &sc.file.scan);
    assert_eq!((rig.oct.extract_lateral_smooth, rig.oct.extract_median_radius), (2, 3));
}

/// The camera stage on the simulated rig: the wrist camera's frame at the scan pose,
/// placed in the base frame with what the executor knows (the flange pose and rig.toml's
/// hand-eye), outlines the square well's 6 × 6 mm objective where it is on the tissue.
#[test]
fn the_sim_rigs_camera_shows_the_objective_where_the_rig_places_it() {
    let sc = Scenario::resolve("square_well").unwrap();
    let seed = 1;
    let scene = sc.build_scene(seed).unwrap();
    let params = RunOptions::simulation(Mode::Feedback, false, seed).plant_params(&sc);
    let (mut st, rig) = sim_state(&sc, &scene, &params, seed);
    let frame = st
        .camera_frame(&SimCamera::color_aligned(), 5)
        .expect("the sim rig has a camera hand-eye");
    let ee_from_camera = rig.calibration.ee_from_camera.expect("hand-eye").to_affine();
    let base_from_camera = st.arm_pose() * ee_from_camera;
    let roi = rats_engine::see::roi::select(
        &frame,
        &base_from_camera,
        &rats_engine::see::roi::Selection::Tint,
        7.168,
        1.0,
    )
    .unwrap();
    let tissue_from_base = st.chain.base_from_tissue.inverse();
    // Mean distance of the outline from the well's edge (tissue frame).
    let edge = |x: f64, y: f64| {
        let (dx, dy) = (x.abs() - 3.0, y.abs() - 3.0);
        if dx <= 0.0 && dy <= 0.0 {
            -dx.max(dy)
        } else {
            dx.max(0.0).hypot(dy.max(0.0))
        }
    };
    let d: Vec<f64> = roi
        .outline_mm
        .iter()
        .map(|p| {
            let t = tissue_from_base.transform_point3(*p);
            edge(t.x, t.y)
        })
        .collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    eprintln!(
        "camera at the scan pose: outline {mean:.3} mm from the well's edge on average, {} points",
        d.len()
    );
    assert!(
        mean < 0.5,
        "mean distance from the well's edge {mean} mm over {} points",
        d.len()
    );
    // One 7.168 mm field holds the 6 mm well, centred on it within a millimetre.
    assert_eq!(roi.fields.len(), 1);
    let c = tissue_from_base.transform_point3(roi.fields[0].center_mm);
    assert!(c.x.hypot(c.y) < 1.0, "field centre at {c}");
}
