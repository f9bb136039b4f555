//! `rats roi`: the region of interest from an RGB-D frame, and the OCT scan poses that
//! cover it (`rats_engine::see::roi`).
//!
//! - `rats roi --depth D --color C --intrinsics I [--tcp-pose x,y,z,rx,ry,rz] [--config
//!   rig.toml] [--polygon "u,v u,v …"] [--overlap-mm 1] [--out DIR]` — writes `roi.json`
//!   (the tissue plane, the outline and each OCT field's pose, base frame) and `roi.png`
//!   (the colour frame with the outline and the fields drawn on it).
//! - `rats roi --simulate [--tilt-deg T] [--seed S] [--out DIR]` — first renders the
//!   simulated camera's frames of a 12 × 9 mm tinted lesion 300 mm below the camera into
//!   `DIR`, then runs on them: the stage end to end without hardware.

use anyhow::{bail, Context, Result};
use clap::Args;
use glam::{DAffine3, DVec3};
use rats_engine::see::camera::sim::{overhead, LesionScene, SimCamera};
use rats_engine::see::camera::RgbdFrame;
use rats_engine::see::roi::{self, Roi, Selection};
use rats_hardware::chain::ur_pose_to_affine_mm;
use rats_hardware::rig_config::RigConfig;
use serde_json::json;
use std::path::{Path, PathBuf};

/// `rats roi` arguments.
#[derive(Args)]
pub struct RoiArgs {
    /// Depth frame: 16-bit PNG or .npy (u2 depth units, or f4/f8 metres).
    #[arg(long, required_unless_present = "simulate")]
    depth: Option<PathBuf>,
    /// Colour frame aligned to the depth frame (PNG or JPEG).
    #[arg(long, required_unless_present = "simulate")]
    color: Option<PathBuf>,
    /// The aligned stream's intrinsics (rs2_intrinsics fields as JSON, with depth_scale).
    #[arg(long, required_unless_present = "simulate")]
    intrinsics: Option<PathBuf>,
    /// Metres per depth unit when the intrinsics file has no depth_scale.
    #[arg(long)]
    depth_scale: Option<f64>,
    /// The flange pose when the frame was taken: UR `actual_TCP_pose` (m, rotation vector).
    /// Without it the base frame is the camera's.
    #[arg(long, value_delimiter = ',', num_args = 6, allow_hyphen_values = true)]
    tcp_pose: Option<Vec<f64>>,
    /// rig.toml: the camera hand-eye (`calibration.ee_from_camera`), the OCT's field and
    /// hand-eye. Default: rig.toml's defaults (no camera hand-eye: identity).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The ROI as a polygon in image pixels, "u,v u,v …", instead of the tinted lesion.
    #[arg(long)]
    polygon: Option<String>,
    /// Overlap of neighbouring OCT fields (mm).
    #[arg(long, default_value_t = 1.0)]
    overlap_mm: f64,
    /// Depth of the tissue below the top of the OCT image at each scan pose (mm).
    #[arg(long, default_value_t = 1.0)]
    depth_below_top_mm: f64,
    /// Render the simulated camera's frames of a tinted 12 × 9 mm lesion first.
    #[arg(long)]
    simulate: bool,
    /// With --simulate: tissue tilt about the x axis (deg).
    #[arg(long, default_value_t = 10.0)]
    tilt_deg: f64,
    /// With --simulate: seed of the camera's noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output folder.
    #[arg(long, default_value = "rats-out/roi")]
    out: PathBuf,
}

/// Renders the simulated scene into `a.out`; returns the three files and the camera pose.
fn simulate(a: &RoiArgs) -> Result<([PathBuf; 3], DAffine3)> {
    let scene = LesionScene::new(a.tilt_deg, [12.0, 9.0]);
    let cam = SimCamera::color_aligned();
    let frame = scene.frame(&cam, 300.0, a.seed);
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    Ok((frame.save(&a.out, "camera", cam.depth_scale_m)?, overhead(300.0)))
}

fn parse_polygon(s: &str) -> Result<Vec<[f64; 2]>> {
    s.split_whitespace()
        .map(|p| {
            let v: Vec<f64> = p
                .split(',')
                .map(|x| x.trim().parse::<f64>())
                .collect::<Result<_, _>>()
                .ok()
                .unwrap_or_default();
            match v.as_slice() {
                [u, v] if u.is_finite() && v.is_finite() => Ok([*u, *v]),
                _ => bail!("--polygon: vertex {p:?} is not \"u,v\" in pixels"),
            }
        })
        .collect()
}

/// Draws a line of `c`, `2r + 1` pixels thick, from `a` to `b` (pixels) into `img`.
fn line(img: &mut image::RgbImage, a: (f64, f64), b: (f64, f64), c: [u8; 3], r: i64) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).clamp(1, 20_000);
    for k in 0..=n {
        let t = k as f64 / n as f64;
        let (x, y) = ((a.0 + (b.0 - a.0) * t) as i64, (a.1 + (b.1 - a.1) * t) as i64);
        for (dx, dy) in (-r..=r).flat_map(|dx| (-r..=r).map(move |dy| (dx, dy))) {
            let (px, py) = (x + dx, y + dy);
            if px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height() {
                img.put_pixel(px as u32, py as u32, image::Rgb(c));
            }
        }
    }
}

/// The colour frame around the ROI, enlarged to ~800 pixels wide, with the outline
/// (green) and the OCT fields (yellow) drawn on it.
fn picture(frame: &RgbdFrame, roi: &Roi, camera_from_base: &DAffine3, path: &Path) -> Result<()> {
    let project = |p: DVec3| frame.intrinsics.project(camera_from_base.transform_point3(p));
    let h = 0.5 * roi.field_mm;
    let squares: Vec<Vec<(f64, f64)>> = roi
        .fields
        .iter()
        .map(|f| {
            [(-h, -h), (h, -h), (h, h), (-h, h)]
                .iter()
                .map(|(s, t)| project(f.center_mm + f.axes[0] * *s + f.axes[1] * *t))
                .collect()
        })
        .collect();
    let outline: Vec<(f64, f64)> = roi.outline_mm.iter().map(|p| project(*p)).collect();
    // The crop: everything drawn, with half its size again as margin, inside the frame.
    let (mut lo, mut hi) = ((f64::INFINITY, f64::INFINITY), (f64::NEG_INFINITY, f64::NEG_INFINITY));
    for (u, v) in squares.iter().flatten().chain(&outline) {
        (lo, hi) = ((lo.0.min(*u), lo.1.min(*v)), (hi.0.max(*u), hi.1.max(*v)));
    }
    let (w, hgt) = (frame.color.width as f64, frame.color.height as f64);
    let m = 0.5 * (hi.0 - lo.0).max(hi.1 - lo.1).max(8.0);
    let (x0, y0) = (
        (lo.0 - m).clamp(0.0, w - 1.0).floor(),
        (lo.1 - m).clamp(0.0, hgt - 1.0).floor(),
    );
    let (x1, y1) = (
        (hi.0 + m).clamp(x0 + 1.0, w).ceil(),
        (hi.1 + m).clamp(y0 + 1.0, hgt).ceil(),
    );
    let scale = (800.0 / (x1 - x0)).floor().clamp(1.0, 16.0);
    let (cw, ch) = (((x1 - x0) * scale) as u32, ((y1 - y0) * scale) as u32);
    let mut img = image::RgbImage::from_fn(cw, ch, |x, y| {
        let (u, v) = (
            x0 as usize + (x as f64 / scale) as usize,
            y0 as usize + (y as f64 / scale) as usize,
        );
        image::Rgb(frame.color.rgb[v * frame.color.width as usize + u])
    });
    // Pixel centres are at integers: pixel u spans [u − 0.5, u + 0.5).
    let at = |(u, v): (f64, f64)| ((u + 0.5 - x0) * scale, (v + 0.5 - y0) * scale);
    for sq in &squares {
        for k in 0..4 {
            line(&mut img, at(sq[k]), at(sq[(k + 1) % 4]), [255, 220, 0], 1);
        }
    }
    for k in 0..outline.len() {
        line(
            &mut img,
            at(outline[k]),
            at(outline[(k + 1) % outline.len()]),
            [0, 255, 80],
            1,
        );
    }
    img.save(path).with_context(|| format!("writing {}", path.display()))
}

/// `rats roi`.
pub fn cmd_roi(a: RoiArgs) -> Result<()> {
    let rig = match &a.config {
        Some(p) => RigConfig::load(p)?,
        None => RigConfig::default(),
    };
    let ((depth, color, intrinsics), sim_pose) = if a.simulate {
        let ([d, c, i], pose) = simulate(&a)?;
        eprintln!("simulated camera frames written to {}", a.out.display());
        ((d, c, i), Some(pose))
    } else {
        let (Some(d), Some(c), Some(i)) = (a.depth.clone(), a.color.clone(), a.intrinsics.clone()) else {
            bail!("--depth, --color and --intrinsics are required without --simulate");
        };
        ((d, c, i), None)
    };
    let frame = RgbdFrame::load(&depth, &color, &intrinsics, a.depth_scale)?;
    let ee_from_camera = rig.calibration.ee_from_camera.map(|t| t.to_affine());
    let base_from_camera = match (&a.tcp_pose, sim_pose) {
        (_, Some(p)) => p,
        (Some(t), None) => {
            let ee = ur_pose_to_affine_mm(&[t[0], t[1], t[2], t[3], t[4], t[5]]);
            match ee_from_camera {
                Some(h) => ee * h,
                None => bail!(
                    "--tcp-pose needs the camera hand-eye: {} has no [calibration.ee_from_camera] (rats calibrate camera writes it)",
                    a.config.as_ref().map_or("the default rig.toml".into(), |p| p.display().to_string())
                ),
            }
        }
        (None, None) => {
            eprintln!("no --tcp-pose: the ROI is given in the camera's frame");
            DAffine3::IDENTITY
        }
    };
    let selection = match &a.polygon {
        Some(p) => Selection::Polygon(parse_polygon(p)?),
        None => Selection::Tint,
    };
    let field_mm = rats_hardware::camera_stage::field_side_mm(&rig);
    let roi = roi::select(&frame, &base_from_camera, &selection, field_mm, a.overlap_mm)
        .with_context(|| format!("choosing the ROI in {}", color.display()))?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    // With the flange pose, the fields the rig scans: along the tissue frame's axes,
    // relative to the calibrated scan pose (rig.toml's `oct.fields_mm`).
    let rig_fields = if a.tcp_pose.is_some() {
        let o = rats_hardware::camera_stage::StageOptions {
            overlap_mm: a.overlap_mm,
            ..Default::default()
        };
        Some(rats_hardware::camera_stage::rig_fields_over(&rig, &roi, &o)?)
    } else {
        None
    };
    let inputs = json!({
        "depth": depth, "color": color, "intrinsics": intrinsics,
        "selection": if a.polygon.is_some() { "polygon" } else { "tint" },
    });
    let (jp, pp) = write_roi(
        &a.out,
        &frame,
        &roi,
        &base_from_camera,
        &rig,
        inputs,
        a.depth_below_top_mm,
        rig_fields.as_deref(),
    )?;
    println!(
        "ROI: {} pixels, outline of {} points; tissue plane tilted {:.1}° from the camera axis (RMS {:.3} mm); {} OCT field(s) of {field_mm:.3} mm overlapping by {} mm",
        roi.mask.iter().filter(|m| **m).count(),
        roi.outline_mm.len(),
        roi.plane.normal.angle_between(-base_from_camera.transform_vector3(DVec3::Z)).to_degrees(),
        roi.plane.rms_mm,
        roi.fields.len(),
        a.overlap_mm
    );
    if let Some(f) = &rig_fields {
        println!(
            "rig.toml [oct] for these fields: fields_mm = {}",
            serde_json::to_string(f)?
        );
    }
    println!("wrote {} and {}", jp.display(), pp.display());
    Ok(())
}

/// Writes `roi.json` (the inputs named in `inputs`, the tissue plane, the outline, each
/// OCT field's pose and, when given, rig.toml's `oct.fields_mm`) and `roi.png` into `out`.
#[allow(clippy::too_many_arguments)]
pub fn write_roi(
    out: &Path,
    frame: &RgbdFrame,
    roi: &Roi,
    base_from_camera: &DAffine3,
    rig: &RigConfig,
    inputs: serde_json::Value,
    depth_below_top_mm: f64,
    rig_fields_mm: Option<&[[f64; 2]]>,
) -> Result<(PathBuf, PathBuf)> {
    let ee_from_oct = rig.calibration.ee_from_oct.to_affine();
    let fields: Vec<_> = roi
        .fields
        .iter()
        .map(|f| {
            let base_from_oct = f.base_from_oct(roi.plane.normal, depth_below_top_mm);
            let base_from_ee = base_from_oct * ee_from_oct.inverse();
            json!({
                "center_mm": f.center_mm.to_array(),
                "base_from_oct": rats_engine::see::geometry::Transform::from_affine(&base_from_oct),
                "base_from_ee": rats_engine::see::geometry::Transform::from_affine(&base_from_ee),
            })
        })
        .collect();
    let mut doc = inputs;
    doc["plane"] = json!({"point_mm": roi.plane.point.to_array(), "normal": roi.plane.normal.to_array(), "rms_mm": roi.plane.rms_mm});
    doc["mask_pixels"] = json!(roi.mask.iter().filter(|m| **m).count());
    doc["outline_mm"] = json!(roi.outline_mm.iter().map(|p| p.to_array()).collect::<Vec<_>>());
    doc["field_mm"] = json!(roi.field_mm);
    doc["overlap_mm"] = json!(roi.overlap_mm);
    doc["depth_below_top_mm"] = json!(depth_below_top_mm);
    doc["fields"] = json!(fields);
    if let Some(f) = rig_fields_mm {
        doc["oct_fields_mm"] = json!(f);
    }
    let jp = out.join("roi.json");
    std::fs::write(&jp, serde_json::to_string_pretty(&doc)?).with_context(|| format!("writing {}", jp.display()))?;
    let pp = out.join("roi.png");
    picture(frame, roi, &base_from_camera.inverse(), &pp)?;
    Ok((jp, pp))
}
