use super::*;
use crate::model::heightfield::Heightfield;
use glam::DAffine3;

fn dir() -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("rats-camera-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A D435i-like colour stream at 640 × 480 (inverse Brown–Conrady, small coefficients).
const D435I_COLOR: &str = r#"{"width": 640, "height": 480, "ppx": 321.6, "ppy": 243.2, "fx": 615.1, "fy": 615.4,
  "model": "distortion.inverse_brown_conrady", "coeffs": [0.02, -0.05, 0.001, -0.0005, 0.01], "depth_scale": 0.001}"#;

fn write_frames(
    name: &str,
    w: u32,
    h: u32,
    depth_units: impl Fn(u32, u32) -> u16,
) -> (std::path::PathBuf, std::path::PathBuf) {
    let d = dir();
    let depth = d.join(format!("{name}-depth.png"));
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(w, h, |x, y| image::Luma([depth_units(x, y)]))
        .save(&depth)
        .unwrap();
    let color = d.join(format!("{name}-color.png"));
    image::RgbImage::from_fn(w, h, |x, _| image::Rgb([(x % 256) as u8, 100, 50]))
        .save(&color)
        .unwrap();
    (depth, color)
}

#[test]
fn deprojection_and_projection_invert_each_other_for_the_d4xx_models() {
    let (mut i, _) = {
        let p = dir().join("c.json");
        std::fs::write(&p, D435I_COLOR).unwrap();
        Intrinsics::load(&p).unwrap()
    };
    for model in [
        Distortion::InverseBrownConrady,
        Distortion::BrownConrady,
        Distortion::None,
    ] {
        i.model = model;
        for (u, v) in [(0.0, 0.0), (321.6, 243.2), (639.0, 10.0), (100.5, 470.25)] {
            let p = i.deproject(u, v, 350.0);
            assert!((p.z - 350.0).abs() < 1e-12);
            let (u2, v2) = i.project(p);
            assert!(
                (u2 - u).abs() < 1e-3 && (v2 - v).abs() < 1e-3,
                "{model:?}: ({u}, {v}) -> ({u2}, {v2})"
            );
        }
    }
    // The principal point looks along the axis; a pixel fx to the right, 45° off it (no
    // distortion).
    i.model = Distortion::None;
    let p = i.deproject(i.ppx + i.fx, i.ppy, 200.0);
    assert!((p - DVec3::new(200.0, 0.0, 200.0)).length() < 1e-9);
}

#[test]
fn an_aligned_frame_reads_in_millimetres_with_its_colour() {
    let d = dir();
    let intr = d.join("i.json");
    std::fs::write(&intr, D435I_COLOR).unwrap();
    let (depth, color) = write_frames("ok", 640, 480, |x, _| if x == 0 { 0 } else { 400 });
    let f = RgbdFrame::load(&depth, &color, &intr, None).unwrap();
    assert_eq!(f.depth.depth_mm[1], 400.0);
    assert_eq!(f.depth.depth_mm[0], 0.0);
    assert_eq!(f.color.rgb[3], [3, 100, 50]);
    let pts = f.points();
    assert_eq!(pts.len(), 639 * 480, "pixels without depth are left out");
    assert!(pts.iter().all(|(p, _)| (p.z - 400.0).abs() < 1e-3));
    // The same depth as a .npy of u2 units and of f4 metres.
    let units: Vec<u8> = (0..640 * 480)
        .flat_map(|k| (if k % 640 == 0 { 0u16 } else { 400 }).to_le_bytes())
        .collect();
    let npy_u = d.join("depth-u2.npy");
    std::fs::write(&npy_u, npy::encode("<u2", false, &[480, 640], &units)).unwrap();
    assert_eq!(DepthFrame::load(&npy_u, 0.001).unwrap(), f.depth);
    let metres: Vec<u8> = (0..640 * 480)
        .flat_map(|k| (if k % 640 == 0 { 0.0f32 } else { 0.4 }).to_le_bytes())
        .collect();
    let npy_f = d.join("depth-f4.npy");
    std::fs::write(&npy_f, npy::encode("<f4", false, &[480, 640], &metres)).unwrap();
    let back = DepthFrame::load(&npy_f, 123.0).unwrap();
    assert!(back
        .depth_mm
        .iter()
        .zip(&f.depth.depth_mm)
        .all(|(a, b)| (a - b).abs() < 1e-3));
}

#[test]
fn bad_frames_and_intrinsics_are_errors_naming_the_file() {
    let d = dir();
    let intr = d.join("i2.json");
    std::fs::write(&intr, D435I_COLOR).unwrap();
    // Wrong size.
    let (depth, color) = write_frames("small", 320, 240, |_, _| 500);
    let e = RgbdFrame::load(&depth, &color, &intr, None).unwrap_err().to_string();
    assert!(
        e.contains("small-depth.png") && e.contains("320 × 240") && e.contains("640 × 480"),
        "{e}"
    );
    // NaN depth in a float frame.
    let mut m = [0.3f32; 4 * 3];
    m[5] = f32::NAN;
    let bytes: Vec<u8> = m.iter().flat_map(|v| v.to_le_bytes()).collect();
    let nan = d.join("nan.npy");
    std::fs::write(&nan, npy::encode("<f4", false, &[3, 4], &bytes)).unwrap();
    let e = DepthFrame::load(&nan, 0.001).unwrap_err().to_string();
    assert!(
        e.contains("nan.npy") && e.contains("row 1, column 1") && e.contains("NaN"),
        "{e}"
    );
    // An 8-bit image is not a depth frame.
    let eight = d.join("eight.png");
    image::GrayImage::from_fn(4, 3, |_, _| image::Luma([7]))
        .save(&eight)
        .unwrap();
    let e = DepthFrame::load(&eight, 0.001).unwrap_err().to_string();
    assert!(e.contains("eight.png") && e.contains("16-bit"), "{e}");
    // Missing intrinsics: the file, a field, the depth scale.
    let e = RgbdFrame::load(&depth, &color, &d.join("none.json"), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("none.json"), "{e}");
    let no_fx = d.join("no_fx.json");
    std::fs::write(&no_fx, D435I_COLOR.replace("\"fx\": 615.1, ", "")).unwrap();
    let e = Intrinsics::load(&no_fx).unwrap_err().to_string();
    assert!(e.contains("no_fx.json") && e.contains("fx"), "{e}");
    let no_scale = d.join("no_scale.json");
    std::fs::write(&no_scale, D435I_COLOR.replace(", \"depth_scale\": 0.001", "")).unwrap();
    let e = RgbdFrame::load(&depth, &color, &no_scale, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("no_scale.json") && e.contains("depth_scale"), "{e}");
    for (text, field) in [
        (D435I_COLOR.replace("615.1", "-1"), "fx"),
        (
            D435I_COLOR.replace("\"distortion.inverse_brown_conrady\"", "\"pinhole9\""),
            "model",
        ),
        (
            D435I_COLOR.replace("\"distortion.inverse_brown_conrady\"", "3"),
            "model",
        ),
        (D435I_COLOR.replace("640", "0"), "width"),
        (D435I_COLOR.replace("0.001}", "2.0}"), "depth_scale"),
        (D435I_COLOR.replace("}", ", \"fov\": 69}"), "fov"),
    ] {
        let p = d.join(format!("bad-{field}.json"));
        std::fs::write(&p, text).unwrap();
        let e = Intrinsics::load(&p).unwrap_err().to_string();
        assert!(
            e.contains(&format!("bad-{field}.json")) && e.contains(field),
            "{field}: {e}"
        );
    }
}

#[test]
fn the_sdks_model_names_and_values_are_read() {
    for (v, want) in [
        (serde_json::json!("Brown Conrady"), Distortion::BrownConrady),
        (serde_json::json!("distortion.brown_conrady"), Distortion::BrownConrady),
        (
            serde_json::json!("Inverse Brown Conrady"),
            Distortion::InverseBrownConrady,
        ),
        (serde_json::json!(2), Distortion::InverseBrownConrady),
        (serde_json::json!(0), Distortion::None),
        (serde_json::json!("KANNALA_BRANDT4"), Distortion::KannalaBrandt4),
    ] {
        assert_eq!(Distortion::parse(&v), Some(want), "{v}");
    }
    assert_eq!(Distortion::parse(&serde_json::json!(6)), None);
}

/// A camera 300 mm above flat tissue, looking straight down, its 160 × 120 pixels
/// spanning ~30 × 22 mm; a 4 mm lesion disc at (2, −1).
fn overhead() -> (sim::SimCamera, Heightfield, DAffine3) {
    let cam = sim::SimCamera {
        intrinsics: Intrinsics {
            width: 160,
            height: 120,
            ppx: 79.5,
            ppy: 59.5,
            fx: 1600.0,
            fy: 1600.0,
            model: Distortion::BrownConrady,
            coeffs: [0.0; 5],
        },
        ..Default::default()
    };
    let grid = crate::model::heightfield::Grid::centered(201, 161, 0.1, [0.0, 0.0]);
    let surface = Heightfield::flat(grid, 0.0);
    let pose =
        DAffine3::from_translation(DVec3::new(0.0, 0.0, 300.0)) * DAffine3::from_rotation_x(std::f64::consts::PI);
    (cam, surface, pose)
}

fn lesion(x: f64, y: f64) -> bool {
    (x - 2.0).hypot(y + 1.0) < 4.0
}

#[test]
fn the_simulated_camera_sees_the_tissue_at_its_distance_and_the_lesion_where_it_is() {
    let (cam, surface, pose) = overhead();
    let f = cam.render(&surface, &lesion, &pose, 7);
    let w = f.depth.width as usize;
    let centre = f.depth.depth_mm[60 * w + 80];
    assert!((centre - 300.0).abs() <= 1.0, "{centre}");
    // 20 × 16 mm of tissue in a ~30 × 22 mm view: the rest has no depth.
    let seen = f.depth.depth_mm.iter().filter(|d| **d > 0.0).count();
    let expect = (20.0 * 16.0) / ((300.0 / 1600.0f64).powi(2));
    assert!(
        (seen as f64 - expect).abs() < 0.05 * expect,
        "{seen} pixels with depth, ~{expect} expected"
    );
    assert_eq!(f.depth.depth_mm[0], 0.0);
    // Every lesion-coloured pixel deprojects into the disc (a pixel is 0.19 mm wide).
    let tinted: Vec<DVec3> = f
        .points()
        .into_iter()
        .filter(|(_, c)| c[0] < 180)
        .map(|(p, _)| pose.transform_point3(p))
        .collect();
    assert!(tinted.len() > 1000, "{} tinted points", tinted.len());
    for p in &tinted {
        assert!((p.x - 2.0).hypot(p.y + 1.0) < 4.0 + 0.4, "{p}");
        assert!(p.z.abs() <= 1.0, "{p}: depth quantised to 1 mm");
    }
    // Stated noise: 300² · 0.08 / (1600 · 50) mm.
    assert!((cam.depth_rms_mm(300.0) - 0.09).abs() < 1e-9);
}

#[test]
fn a_simulated_frame_saved_as_a_realsense_user_would_reads_back_the_same() {
    let (cam, surface, pose) = overhead();
    let f = cam.render(&surface, &lesion, &pose, 8);
    let d = dir();
    let [depth, color, intr] = f.save(&d, "sim", cam.depth_scale_m).unwrap();
    let back = RgbdFrame::load(&depth, &color, &intr, None).unwrap();
    assert_eq!(back.color, f.color);
    assert_eq!(back.intrinsics, f.intrinsics);
    assert!(back
        .depth
        .depth_mm
        .iter()
        .zip(&f.depth.depth_mm)
        .all(|(a, b)| (a - b).abs() < 1e-3));
    // Same seed, same frame.
    assert_eq!(cam.render(&surface, &lesion, &pose, 8), f);
}
