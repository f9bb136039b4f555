//! The "See" commands end to end: `rats fit`, `rats calibrate`, `rats scan`, `rats roi`.

use crate::util::*;

#[test]
fn fit_prints_a_table_ii_from_crater_clouds_and_json() {
    let dir = tempfile::tempdir().unwrap();
    let lti = rats_engine::LtiParams::default();
    for (k, duty) in [(1u64, 50.0), (2, 70.0)] {
        let e = rats_engine::model::lti::energy_from_duty(duty).unwrap();
        let pts = rats_engine::see::fit::synth_crater(&lti, e, [0.1, -0.1], 1.1, 0.04, 0.02, k);
        let csv: String = std::iter::once("x,y,z\n".to_string())
            .chain(pts.iter().map(|p| format!("{},{},{}\n", p[0], p[1], p[2])))
            .collect();
        std::fs::write(dir.path().join(format!("pwm{duty:.0}_{k}.csv")), csv).unwrap();
    }
    let o = rats(&["fit", dir.path().to_str().unwrap(), "--p", "12.73"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = stdout(&o);
    assert!(
        s.contains("RMSE (SG)") && s.contains("average") && s.contains("std. dev."),
        "{s}"
    );
    let o = rats(&["fit", dir.path().to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows = v["craters"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for r in rows {
        let a = r["fixed"]["a_mm_per_j"].as_f64().unwrap();
        assert!((a / lti.a_mm_per_j - 1.0).abs() < 0.05, "{r}");
        assert!(r["fixed"]["rmse_mm"].as_f64().unwrap() < r["gaussian"]["rmse_mm"].as_f64().unwrap());
    }
    // No energy anywhere: a clear error naming the file.
    std::fs::write(dir.path().join("crater.csv"), "0,0,0\n").unwrap();
    let o = rats(&["fit", dir.path().join("crater.csv").to_str().unwrap()]);
    assert!(!o.status.success() && stderr(&o).contains("crater.csv") && stderr(&o).contains("--energy-j"));
}

#[test]
fn calibrate_laser_and_spacing_write_rig_toml_and_keep_other_sections() {
    let dir = tempfile::tempdir().unwrap();
    let rig = dir.path().join("rig.toml");
    std::fs::write(&rig, "[robot]\nhost = \"10.0.0.7\"\n").unwrap();
    // Centres on a known, slightly tilted axis through (0.2, -0.1, -1.0).
    let dir_v = [0.02f64, -0.01, 1.0];
    let csv: String = [-2.0f64, -1.0, 0.0, 1.0]
        .iter()
        .map(|s| format!("{},{},{}\n", 0.2 + s * dir_v[0], -0.1 + s * dir_v[1], -1.0 + s))
        .collect();
    std::fs::write(dir.path().join("craters.csv"), csv).unwrap();
    let o = rats(&[
        "calibrate",
        "laser",
        dir.path().join("craters.csv").to_str().unwrap(),
        "--focal-z-mm",
        "-1.0",
        "--rig",
        rig.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = rats(&["calibrate", "spacing", "--x", "250:3.5", "--rig", rig.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let cfg = rats_hardware::rig_config::RigConfig::load(&rig).unwrap();
    assert_eq!(cfg.robot.host, "10.0.0.7", "other sections are kept");
    let t = cfg.calibration.oct_from_laser.translation_mm;
    assert!(
        (t[0] - 0.2).abs() < 1e-9 && (t[1] + 0.1).abs() < 1e-9 && (t[2] + 1.0).abs() < 1e-9,
        "{t:?}"
    );
    assert!((cfg.calibration.oct_spacing.x_mm - 0.014).abs() < 1e-12);
    assert_eq!(cfg.calibration.focal_z_mm, Some(-1.0));
    // Too few poses for hand–eye: a clear error, rig.toml untouched.
    let poses = r#"{"sensor":"oct","poses":[{"base_from_ee":{"tcp_pose":[0.4,0,0.2,3.14,0,0]},
        "dot1_mm":[0,0,-1],"dot2_mm":[3,0,-1],"normal":[0,0,1]}]}"#;
    std::fs::write(dir.path().join("poses.json"), poses).unwrap();
    let before = std::fs::read_to_string(&rig).unwrap();
    let o = rats(&[
        "calibrate",
        "hand-eye",
        dir.path().join("poses.json").to_str().unwrap(),
        "--rig",
        rig.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("poses.json") && stderr(&o).contains("at least 3"),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read_to_string(&rig).unwrap(), before);
}

#[test]
fn scan_extract_turns_saved_bscans_into_a_surface() {
    use rats_engine::model::heightfield::{Grid, Heightfield};
    use rats_engine::see::oct::{ScannerParams, SimScanner};
    let dir = tempfile::tempdir().unwrap();
    let g = Grid::centered(20, 16, 0.1, [0.0, 0.0]);
    let tilt = Heightfield::from_fn(g, |x, _| (0.05 * x - 0.1) as f32);
    let vol = SimScanner::new(ScannerParams::covering(&g, 2, 0.0, 0.4, 1.2)).scan(&tilt, &[], 3);
    vol.save_bscans(&dir.path().join("bscans"), "Bscan").unwrap();
    let out = dir.path().join("out");
    let o = rats(&[
        "scan",
        "extract",
        dir.path().join("bscans").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("0 structure(s)"), "{}", stdout(&o));
    let z = Heightfield::read_npy_raw(&out.join("surface.npy")).unwrap();
    let mean = z.iter().map(|&v| v as f64).sum::<f64>() / z.len() as f64;
    assert!((mean + 0.1).abs() < 0.02, "mean height {mean}");
    let c = Heightfield::read_npy_raw(&out.join("constraint.npy")).unwrap();
    assert!(c.iter().all(|v| *v == f32::NEG_INFINITY));
}

#[test]
fn scan_extract_bounds_a_thin_structures_flanks_by_its_shadow_unless_told_not_to() {
    use rats_engine::model::heightfield::{Grid, Heightfield};
    use rats_engine::model::scene::Structure;
    use rats_engine::see::oct::{ScannerParams, SimScanner};
    let dir = tempfile::tempdir().unwrap();
    let g = Grid::centered(30, 30, 0.1, [0.0, 0.0]);
    let flat = Heightfield::from_fn(g, |_, _| 0.0);
    // A 0.8 mm ball 0.6 mm down: its top is seen only near the crown.
    let ball = Structure::Sphere {
        center_mm: [0.0, 0.0, -1.0],
        radius_mm: 0.4,
    };
    let vol = SimScanner::new(ScannerParams::covering(&g, 3, 0.0, 0.4, 2.6)).scan(&flat, &[ball], 4);
    let npy = dir.path().join("ball.npy");
    vol.save_npy(&npy).unwrap();
    let protected = |extra: &[&str]| {
        let out = dir.path().join(format!("out{}", extra.len()));
        let mut args = vec!["scan", "extract", npy.to_str().unwrap(), "--out", out.to_str().unwrap()];
        args.extend_from_slice(extra);
        let o = rats(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(stdout(&o).contains("1 structure(s)"), "{}", stdout(&o));
        let c = Heightfield::read_npy_raw(&out.join("constraint.npy")).unwrap();
        c.iter().filter(|v| v.is_finite()).count()
    };
    let (with, without) = (protected(&[]), protected(&["--no-shadow-bound"]));
    assert!(
        2 * with < without,
        "protected cells: {with} with the shadow bound, {without} without"
    );
}

#[test]
fn calibrate_hand_eye_recovers_the_transform_from_poses_json() {
    use glam::{DAffine3, DQuat, DVec3};
    let dir = tempfile::tempdir().unwrap();
    let x = DAffine3::from_rotation_translation(
        DQuat::from_euler(glam::EulerRot::XYZ, 0.1, -0.2, 1.2),
        DVec3::new(5.0, -40.0, 120.0),
    );
    let target = DAffine3::from_translation(DVec3::new(450.0, 20.0, 0.0));
    let mat = |a: &DAffine3| -> serde_json::Value {
        let m = a.matrix3;
        let t = a.translation;
        serde_json::json!({ "matrix": [
            [m.x_axis.x, m.y_axis.x, m.z_axis.x, t.x],
            [m.x_axis.y, m.y_axis.y, m.z_axis.y, t.y],
            [m.x_axis.z, m.y_axis.z, m.z_axis.z, t.z],
            [0.0, 0.0, 0.0, 1.0]] })
    };
    let poses: Vec<serde_json::Value> = (0..6)
        .map(|k| {
            let k = k as f64;
            let e = DAffine3::from_translation(DVec3::new(450.0 + 5.0 * k, 20.0, 150.0))
                * DAffine3::from_rotation_x(std::f64::consts::PI + 0.1 * k.sin())
                * DAffine3::from_rotation_y(0.15 * (k * 1.3).cos())
                * DAffine3::from_rotation_z(0.3 * k);
            let s = (e * x).inverse() * target;
            serde_json::json!({ "base_from_ee": mat(&e), "sensor_from_target": mat(&s) })
        })
        .collect();
    let p = dir.path().join("poses.json");
    std::fs::write(&p, serde_json::json!({ "sensor": "oct", "poses": poses }).to_string()).unwrap();
    let rig = dir.path().join("rig.toml");
    let o = rats(&[
        "calibrate",
        "hand-eye",
        p.to_str().unwrap(),
        "--rig",
        rig.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let got = rats_hardware::rig_config::RigConfig::load(&rig)
        .unwrap()
        .calibration
        .ee_from_oct
        .to_affine();
    assert!(got.abs_diff_eq(x, 1e-6), "{got:?} vs {x:?}");
}

#[test]
fn fit_reads_a_crater_from_an_oct_volume() {
    use rats_engine::model::heightfield::{Grid, Heightfield};
    use rats_engine::see::oct::{ScannerParams, SimScanner};
    let dir = tempfile::tempdir().unwrap();
    let lti = rats_engine::LtiParams::default();
    let e = rats_engine::model::lti::energy_from_duty(50.0).unwrap();
    // The crater on a fine grid (20 µm) so the rendered walls are the model's.
    let fine = Grid::centered(131, 131, 0.02, [0.0, 0.0]);
    let crater = Heightfield::from_fn(fine, |x, y| -lti.depth_mm(x.hypot(y), e) as f32);
    let g = Grid::centered(26, 26, 0.1, [0.0, 0.0]);
    let mut p = ScannerParams::covering(&g, 4, 0.0, 0.3, 3.0);
    p.speckle_looks = 4.0;
    let vol = SimScanner::new(p).scan(&crater, &[], 1);
    vol.save_npy(&dir.path().join("pwm50_1.npy")).unwrap();
    let o = rats(&["fit", dir.path().join("pwm50_1.npy").to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let f = &v["craters"][0]["free"];
    let (a, s) = (f["a_mm_per_j"].as_f64().unwrap(), f["sigma_mm"].as_f64().unwrap());
    // Depth (A) comes through the OCT path within 3 %; the extraction's lateral smoothing
    // pulls the near-vertical walls inward, so sigma comes out a few % small (and P high).
    assert!((a / lti.a_mm_per_j - 1.0).abs() < 0.03, "{f}");
    assert!(s < lti.sigma_mm && s > 0.93 * lti.sigma_mm, "{f}");
}

/// The camera stage without hardware: simulated frames → ROI → OCT fields, and what a
/// user gets for frames that do not fit together.
#[test]
fn roi_from_simulated_camera_frames_and_bad_frames() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("roi");
    let o = rats(&["roi", "--simulate", "--tilt-deg", "15", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("roi.json")).unwrap()).unwrap();
    // A 12 × 9 mm lesion needs 2 × 2 fields of 7.168 mm overlapping by 1 mm.
    assert_eq!(v["fields"].as_array().unwrap().len(), 4, "{v}");
    assert!(v["outline_mm"].as_array().unwrap().len() > 50);
    let n = &v["plane"]["normal"];
    let tilt = n[2].as_f64().unwrap().acos().to_degrees();
    assert!((tilt - 15.0).abs() < 0.5, "plane tilted {tilt}°");
    assert!(out.join("roi.png").exists() && out.join("camera-depth.png").exists());
    // The same frames with a polygon in pixels (the lesion's neighbourhood).
    let o = rats(&[
        "roi",
        "--depth",
        out.join("camera-depth.png").to_str().unwrap(),
        "--color",
        out.join("camera-color.png").to_str().unwrap(),
        "--intrinsics",
        out.join("camera-intrinsics.json").to_str().unwrap(),
        "--polygon",
        "600,330 680,330 680,390 600,390",
        "--out",
        dir.path().join("poly").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("ROI: 4800 pixels"), "{}", stdout(&o));
    // A colour frame of another size, and missing intrinsics: errors naming the file.
    let small = dir.path().join("small.png");
    std::fs::write(&small, []).unwrap();
    for (color, intr, want) in [
        (small.clone(), out.join("camera-intrinsics.json"), "small.png"),
        (out.join("camera-color.png"), dir.path().join("none.json"), "none.json"),
    ] {
        let o = rats(&[
            "roi",
            "--depth",
            out.join("camera-depth.png").to_str().unwrap(),
            "--color",
            color.to_str().unwrap(),
            "--intrinsics",
            intr.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(2));
        assert!(stderr(&o).contains(want), "{}", stderr(&o));
    }
}

/// `rats run --rig sim --start camera`: the wrist camera's frame → ROI → 2 × 2 OCT fields
/// of 4 mm over a 6 × 4 mm lesion → stitched scans → plan → cut → rescan; the stitch's
/// figures in metrics.json and the camera's picture beside them. The lab rig, which has
/// no camera driver, says what to do instead.
#[test]
fn run_on_the_simulated_rig_from_the_camera_stage() {
    let dir = tempfile::tempdir().unwrap();
    let sc = dir.path().join("wide.toml");
    std::fs::write(
        &sc,
        "name = \"wide\"\n[grid]\nsize_mm = [8.0, 6.0]\n[objective]\nkind = \"rect_well\"\nsize_mm = [6.0, 4.0]\ndepth_mm = 0.3\n\
         [planner]\nnodes = 200\n[run]\nmax_shots = 6\nrescan_every = 3\n",
    )
    .unwrap();
    let out = dir.path().join("out");
    let o = rats(&[
        "run",
        sc.to_str().unwrap(),
        "--rig",
        "sim",
        "--start",
        "camera",
        "--oct-field-mm",
        "4",
        "--backend",
        "cpu",
        "--json",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("4 OCT field(s)"), "{}", stderr(&o));
    let m: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let f = &m["oct_fields"];
    assert_eq!(f["fields"], 4, "{f}");
    assert!(f["scans"].as_u64().unwrap() >= 2, "{f}");
    let first = f["seam_rms_vs_truth_mm"]["first_scan"].as_f64().unwrap();
    assert!(first < 0.05, "first scan's seams {first} mm from the truth");
    assert_eq!(m["true_constraint_violations"], 0, "{m}");
    assert!(m["shots"].as_u64().unwrap() > 0);
    let roi: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("camera/roi.json")).unwrap()).unwrap();
    assert_eq!(roi["oct_fields_mm"].as_array().unwrap().len(), 4, "{roi}");
    assert!(out.join("camera/roi.png").exists() && out.join("camera/camera-depth.png").exists());
    // The same fields again from that roi.json (`--fields`, as a lab run takes `rats roi`'s).
    let roi_json = out.join("camera/roi.json");
    let o = rats(&[
        "run",
        sc.to_str().unwrap(),
        "--rig",
        "sim",
        "--fields",
        roi_json.to_str().unwrap(),
        "--oct-field-mm",
        "4",
        "--backend",
        "cpu",
        "--json",
        "--out",
        dir.path().join("again").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(m["oct_fields"]["fields"], 4, "{m}");
    // A roi.json without the rig's fields: an error naming the file and the field.
    let bare = dir.path().join("bare.json");
    std::fs::write(&bare, "{\"fields\": []}").unwrap();
    let o = rats(&[
        "run",
        sc.to_str().unwrap(),
        "--rig",
        "sim",
        "--fields",
        bare.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("bare.json") && stderr(&o).contains("oct_fields_mm"),
        "{}",
        stderr(&o)
    );
    // Fields too small for the lesion: more than rig.toml allows, refused before a scan.
    let o = rats(&[
        "run",
        sc.to_str().unwrap(),
        "--rig",
        "sim",
        "--start",
        "camera",
        "--oct-field-mm",
        "0.5",
        "--overlap-mm",
        "0.2",
        "--out",
        dir.path().join("tiny-fields").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("oct.fields_mm") && stderr(&o).contains("at most 64"),
        "{}",
        stderr(&o)
    );
    // The lab rig: no camera driver here, and the error says what to run instead.
    let o = rats(&["run", sc.to_str().unwrap(), "--rig", "lab", "--start", "camera"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("rats roi") && stderr(&o).contains("fields_mm"),
        "{}",
        stderr(&o)
    );
}
