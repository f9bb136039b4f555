//! Scans of several OCT fields on the simulated rig: each field scanned from its own
//! pose (each landing off by its own repositioning draw), stitched into one surface on
//! the planner's grid; the seams measured against the plant's truth.

use rats_engine::scenario::Scenario;
use rats_hardware::camera_stage::{fields_over, StageOptions};
use rats_hardware::executor::Options;
use rats_hardware::log::read_log;
use rats_hardware::plan::Plan;
use rats_hardware::sessions::{connect_sim, execute_plan, start_sim, PlanJob, Session, SimRigSpec};
use std::collections::BTreeSet;

/// A 10 × 8 mm uneven patch (relief for the stitch to register on), an OCT field of
/// 5.5 mm: 2 × 2 fields overlapping by 1 mm cover it.
fn scenario() -> Scenario {
    Scenario::from_toml(
        "name = \"wide\"\n[grid]\nsize_mm = [10.0, 8.0]\n[surface]\nkind = \"uneven\"\namplitude_mm = 0.3\ncorrelation_mm = 0.8\n\
         [objective]\nkind = \"rect_well\"\nsize_mm = [6.0, 4.0]\ndepth_mm = 0.5\n[scan]\nsource = \"oct\"\n",
        "wide.toml",
        ".".into(),
    )
    .unwrap()
}

/// A plan of `n` shots at the well's centre, for a cut that crosses the seams.
fn plan(n: usize) -> Plan {
    let shots = (0..n)
        .map(|i| rats_engine::model::shot::Shot {
            x_mm: -1.5 + 1.0 * (i % 4) as f64,
            y_mm: -0.5 + 1.0 * (i / 4) as f64,
            z_mm: 0.0,
            tilt_x_rad: 0.0,
            tilt_y_rad: 0.0,
            duty_pct: 60.0,
        })
        .collect();
    Plan::new(Some("wide".into()), Some(1), Some([-5.0, -4.0, 5.0, 4.0]), shots)
}

/// Executes plan `p` and a final scan on `grid` through `dev`, logged to `log`.
fn execute(
    p: &Plan,
    grid: &rats_engine::model::heightfield::Grid,
    dev: rats_hardware::executor::Devices,
    rig: &rats_hardware::rig_config::RigConfig,
    log: &std::path::Path,
) -> rats_hardware::Result<rats_hardware::sessions::ExecReport> {
    let none = BTreeSet::new();
    let job = PlanJob {
        plan: p,
        source: "plan.json",
        already_fired: &none,
        resumed_from: None,
        final_scan_grid: Some(grid),
    };
    let session = Session {
        rig,
        log_path: log,
        opts: Options {
            time_scale: 0.01,
            ..Options::default()
        },
    };
    execute_plan(job, dev, session)
}

/// The plant's truth and the rig's scan after `shots` shots of [`plan`], with 2 × 2 OCT
/// fields of 5.5 mm (`fields`) or one field the size of the grid; the stitch's report.
fn scan_after(
    seed: u64,
    shots: usize,
    fields: bool,
) -> (
    rats_engine::model::heightfield::Heightfield,
    rats_engine::model::heightfield::Heightfield,
    Option<rats_engine::closed_loop::fields::StitchReport>,
) {
    let sc = scenario();
    let scene = sc.build_scene(seed).unwrap();
    let grid = *scene.grid();
    let dir = tempfile::tempdir().unwrap();
    let (mut sim, mut rig) = start_sim(SimRigSpec {
        oct_field_mm: fields.then_some(5.5),
        ..SimRigSpec::new(&sc, &scene, seed, 0.01, &dir.path().join("oct"))
    })
    .unwrap();
    if fields {
        let [x0, y0, x1, y1] = grid.bounds_mm();
        let c0 = rig.calibration.oct_from_tissue.to_affine().inverse().translation;
        let o = StageOptions {
            margin_mm: 0.0,
            ..StageOptions::default()
        };
        rig.oct.fields_mm = fields_over(&[[x0, y0], [x1, y1]], [c0.x, c0.y], 5.5, &o).unwrap();
        assert_eq!(rig.oct.fields_mm.len(), 4, "{:?}", rig.oct.fields_mm);
    }
    let dev = connect_sim(&mut sim, &rig).unwrap();
    let log = dir.path().join("s.mcap");
    let p = plan(shots);
    let r = execute(&p, &grid, dev, &rig, &log).unwrap();
    assert_eq!(r.fired, shots);
    let c = read_log(&log).unwrap();
    assert!(c.finished);
    assert_eq!(c.counts["/scan"], 1);
    assert_eq!(
        c.counts.get("/stitch").copied().unwrap_or(0),
        fields as usize,
        "one /stitch a stitched scan"
    );
    let truth = sim.state().plant.surface.clone();
    (r.final_scan.unwrap(), truth, r.stitch)
}

/// RMS of `scan − truth` over the cells `pick` chooses, and their count.
fn rms(
    scan: &rats_engine::model::heightfield::Heightfield,
    truth: &rats_engine::model::heightfield::Heightfield,
    pick: &dyn Fn(usize) -> bool,
) -> (f64, usize) {
    let d: Vec<f64> = (0..scan.z_mm.len())
        .filter(|&i| pick(i))
        .map(|i| ((scan.z_mm[i] - truth.z_mm[i]) as f64).powi(2))
        .collect();
    ((d.iter().sum::<f64>() / d.len().max(1) as f64).sqrt(), d.len())
}

/// On the uncut relief the seams (cells two or more fields saw) are within 0.05 mm of the
/// truth; after a cut across the seams they are as good as one large field on the same
/// cells (its own 0.07 mm landing error on the crater walls sets both).
#[test]
fn four_fields_stitch_into_one_surface_within_0_05_mm_of_the_truth_at_the_seams() {
    for seed in [1u64, 2] {
        for shots in [0usize, 8] {
            let (scan, truth, st) = scan_after(seed, shots, true);
            let st = st.expect("a scan of four fields is stitched");
            assert_eq!((st.fields, st.unseen_cells), (4, 0), "the fields cover the grid");
            let seams = |i: usize| st.coverage[i] >= 2;
            let (seam, n_seam) = rms(&scan, &truth, &seams);
            let (one_scan, one_truth, none) = scan_after(seed, shots, false);
            assert!(none.is_none());
            let (one, _) = rms(&one_scan, &one_truth, &seams);
            eprintln!(
                "seed {seed}, {shots} shots: seams RMS vs truth {seam:.4} mm over {n_seam} cells, one large field on them {one:.4} mm; \
                 overlap RMS between fields {:.4} → {:.4} mm",
                st.overlap_rms_mm[0], st.overlap_rms_mm[1]
            );
            assert!(n_seam > scan.z_mm.len() / 10, "{n_seam} seam cells");
            assert!(
                st.overlap_rms_mm[1] <= st.overlap_rms_mm[0] + 1e-6,
                "{:?}",
                st.overlap_rms_mm
            );
            if shots == 0 {
                assert!(seam < 0.05, "seam RMS vs truth {seam} mm on the uncut relief");
            } else {
                assert!(seam <= 1.1 * one, "seams {seam} mm, one field {one} mm");
            }
        }
    }
}

/// A field the arm cannot reach is refused before the arm moves there, naming the field;
/// fields that do not overlap are refused too.
#[test]
fn an_unreachable_field_is_refused_naming_it_and_so_are_fields_without_overlap() {
    let sc = scenario();
    let scene = sc.build_scene(1).unwrap();
    let grid = *scene.grid();
    let dir = tempfile::tempdir().unwrap();
    let (mut sim, mut rig) = start_sim(SimRigSpec {
        oct_field_mm: Some(5.5),
        ..SimRigSpec::new(&sc, &scene, 1, 0.01, &dir.path().join("oct"))
    })
    .unwrap();
    // A workspace box 20 mm about the tool at the scan pose; the second field 60 mm away.
    let chain = rats_hardware::chain::Chain::new(&rig);
    let flange = chain.base_from_ee_scan.translation;
    let tip = (chain.base_from_ee_scan * rig.calibration.ee_from_oct.to_affine()).translation;
    rig.robot.workspace_min_mm = (flange.min(tip) - 20.0).to_array();
    rig.robot.workspace_max_mm = (flange.max(tip) + 20.0).to_array();
    rig.oct.fields_mm = vec![[0.0, 0.0], [60.0, 0.0]];
    let dev = connect_sim(&mut sim, &rig).unwrap();
    let log = dir.path().join("s.mcap");
    let p = plan(0);
    let e = execute(&p, &grid, dev, &rig, &log).unwrap_err().to_string();
    assert!(e.contains("OCT field 2") && e.contains("60.00"), "{e}");
    assert!(sim.state().emissions.is_empty());
    // Fields that do not overlap cannot be registered: a clear error too.
    let (mut sim, mut rig) = start_sim(SimRigSpec {
        oct_field_mm: Some(5.5),
        ..SimRigSpec::new(&sc, &scene, 1, 0.01, &dir.path().join("oct2"))
    })
    .unwrap();
    rig.oct.fields_mm = vec![[-3.0, 0.0], [3.0, 0.0]];
    let dev = connect_sim(&mut sim, &rig).unwrap();
    let log = dir.path().join("s2.mcap");
    let e = execute(&p, &grid, dev, &rig, &log).unwrap_err().to_string();
    assert!(e.contains("no two fields overlap"), "{e}");
}
