//! The camera stage from Python: the simulated D435i's frames and the ROI with the OCT
//! fields that cover it (`rats_engine::see::camera`, `rats_engine::see::roi`).

use crate::convert::to_py;
use crate::RatsError;
use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rats_engine::see::camera::sim::{overhead, LesionScene, SimCamera};
use rats_engine::see::camera::{ColorFrame, DepthFrame, Intrinsics, RgbdFrame};
use rats_engine::see::geometry::Transform;
use rats_engine::see::roi::{select, Selection};
use serde_json::json;
use std::path::Path;

/// The simulated colour-aligned D435i 300 mm (`distance_mm`) above tissue tilted by
/// `tilt_deg`, with an elliptic tinted lesion of full axes `lesion_mm`: depth (mm, 0 = none),
/// colour, the intrinsics as JSON text, and the camera's pose in the tissue frame (4 × 4).
#[pyfunction]
#[pyo3(signature = (tilt_deg=10.0, lesion_mm=(12.0, 9.0), distance_mm=300.0, seed=1))]
pub fn simulate_camera<'py>(
    py: Python<'py>,
    tilt_deg: f64,
    lesion_mm: (f64, f64),
    distance_mm: f64,
    seed: u64,
) -> PyResult<Bound<'py, PyDict>> {
    if !(tilt_deg.abs() <= 60.0 && lesion_mm.0 > 0.0 && lesion_mm.1 > 0.0 && (100.0..=2000.0).contains(&distance_mm)) {
        return Err(PyValueError::new_err(format!(
            "tilt_deg {tilt_deg} (at most 60), lesion_mm {lesion_mm:?} (positive), distance_mm {distance_mm} (100 to 2000)"
        )));
    }
    let cam = SimCamera::color_aligned();
    let f = py.detach(|| LesionScene::new(tilt_deg, [lesion_mm.0, lesion_mm.1]).frame(&cam, distance_mm, seed));
    let (w, h) = (f.depth.width as usize, f.depth.height as usize);
    let i = &f.intrinsics;
    let intr = json!({"width": i.width, "height": i.height, "ppx": i.ppx, "ppy": i.ppy, "fx": i.fx, "fy": i.fy,
        "model": "Brown Conrady", "coeffs": i.coeffs, "depth_scale": cam.depth_scale_m});
    let d = PyDict::new(py);
    d.set_item("depth_mm", PyArray1::from_vec(py, f.depth.depth_mm).reshape([h, w])?)?;
    let rgb: Vec<u8> = f.color.rgb.into_iter().flatten().collect();
    d.set_item("color", PyArray1::from_vec(py, rgb).reshape([h, w, 3])?)?;
    d.set_item("intrinsics", intr.to_string())?;
    let m = overhead(distance_mm).to_cols_array();
    // Column-major 3 × 4 → row-major 4 × 4.
    let rows: Vec<f64> = (0..16)
        .map(|k| {
            let (r, c) = (k / 4, k % 4);
            if r == 3 {
                (c == 3) as u8 as f64
            } else {
                m[c * 3 + r]
            }
        })
        .collect();
    d.set_item("base_from_camera", PyArray1::from_vec(py, rows).reshape([4, 4])?)?;
    Ok(d)
}

/// The ROI of an aligned RGB-D frame and the OCT fields over it (see `rats roi`).
#[pyfunction]
#[pyo3(signature = (depth_mm, color, intrinsics, base_from_camera=None, polygon=None, field_mm=7.168, overlap_mm=1.0))]
#[allow(clippy::too_many_arguments)]
pub fn roi<'py>(
    py: Python<'py>,
    depth_mm: PyReadonlyArray2<'py, f32>,
    color: PyReadonlyArray3<'py, u8>,
    intrinsics: &str,
    base_from_camera: Option<PyReadonlyArray2<'py, f64>>,
    polygon: Option<Vec<(f64, f64)>>,
    field_mm: f64,
    overlap_mm: f64,
) -> PyResult<Bound<'py, PyAny>> {
    let (intr, _) =
        Intrinsics::from_json(intrinsics, Path::new("intrinsics")).map_err(|e| PyValueError::new_err(e.to_string()))?;
    let (h, w) = (depth_mm.shape()[0], depth_mm.shape()[1]);
    let cs = color.shape();
    if (h, w) != (intr.height as usize, intr.width as usize) || cs != [h, w, 3] {
        return Err(PyValueError::new_err(format!(
            "depth_mm {:?} and color {:?} must be (height, width) = ({}, {}) and (height, width, 3), as the intrinsics say",
            depth_mm.shape(),
            cs,
            intr.height,
            intr.width
        )));
    }
    let depth: Vec<f32> = depth_mm.as_array().iter().copied().collect();
    if let Some(k) = depth.iter().position(|d| !(d.is_finite() && *d >= 0.0)) {
        return Err(PyValueError::new_err(format!(
            "depth_mm[{}, {}] = {}: a depth is finite and not negative (0 = no depth)",
            k / w,
            k % w,
            depth[k]
        )));
    }
    let c: Vec<u8> = color.as_array().iter().copied().collect();
    let frame = RgbdFrame {
        intrinsics: intr,
        depth: DepthFrame {
            width: w as u32,
            height: h as u32,
            depth_mm: depth,
        },
        color: ColorFrame {
            width: w as u32,
            height: h as u32,
            rgb: c.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect(),
        },
    };
    let pose = match base_from_camera {
        None => Transform::default(),
        Some(m) => {
            if m.shape() != [4, 4] {
                return Err(PyValueError::new_err(format!(
                    "base_from_camera: a 4 × 4 matrix, got {:?}",
                    m.shape()
                )));
            }
            let a = m.as_array();
            let t = Transform {
                rotation: std::array::from_fn(|r| std::array::from_fn(|c| a[[r, c]])),
                translation_mm: std::array::from_fn(|r| a[[r, 3]]),
            };
            t.validate("base_from_camera", "rotation")
                .map_err(|e| PyValueError::new_err(e.to_string()))?;
            t
        }
    }
    .to_affine();
    let sel = match polygon {
        Some(p) => Selection::Polygon(p.into_iter().map(|(u, v)| [u, v]).collect()),
        None => Selection::Tint,
    };
    let r = py
        .detach(|| select(&frame, &pose, &sel, field_mm, overlap_mm))
        .map_err(|e| RatsError::new_err(e.to_string()))?;
    let v = json!({
        "plane": {"point_mm": r.plane.point.to_array(), "normal": r.plane.normal.to_array(), "rms_mm": r.plane.rms_mm},
        "outline_mm": r.outline_mm.iter().map(|p| p.to_array()).collect::<Vec<_>>(),
        "fields": r.fields.iter().map(|f| json!({"center_mm": f.center_mm.to_array(), "axes": [f.axes[0].to_array(), f.axes[1].to_array()]})).collect::<Vec<_>>(),
        "field_mm": r.field_mm,
        "overlap_mm": r.overlap_mm,
        "mask_pixels": r.mask.iter().filter(|m| **m).count(),
    });
    to_py(py, &v)
}
