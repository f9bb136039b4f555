//! The RGB-D camera's frames as a RealSense user has them (the paper's rig carries a
//! D435i "for coarse scene reconstruction and ROI selection"): a depth frame, the colour
//! frame aligned to it, and the stream's intrinsics; `.ply` clouds are read by
//! [`crate::input::ply`].
//!
//! - **Depth**: a 16-bit PNG or a `.npy` of `u2` in depth units (the SDK's `z16`, times the
//!   depth scale, 0.001 m on a D435i; 0 = no depth), or a `.npy` of `f4`/`f8` in metres
//!   (0 = no depth). NaN, infinite or negative depths are errors naming the pixel.
//! - **Colour**: an 8- or 16-bit PNG or a JPEG, aligned to the depth frame (as
//!   `rs2::align` produces): the same size, the same intrinsics.
//! - **Intrinsics**: JSON with `rs2_intrinsics`' fields (`width`, `height`, `ppx`, `ppy`,
//!   `fx`, `fy`, `model`, `coeffs`), `model` as the SDK names it (`"Brown Conrady"`,
//!   `"distortion.inverse_brown_conrady"`, …) or as its enum value, and optionally
//!   `depth_scale` (m per depth unit). A pyrealsense2 user writes it with
//!   `json.dump({k: getattr(i, k) for k in ("width", "height", "ppx", "ppy", "fx", "fy",
//!   "coeffs")} | {"model": str(i.model), "depth_scale": s}, f)`.
//!
//! Camera frame: the SDK's (x right, y down, z forward along the optical axis), in
//! millimetres here as everywhere in the engine.

use crate::error::{EngineError, Result};
use crate::input::npy;
use glam::DVec3;
use serde::Deserialize;
use std::path::Path;

/// Largest camera frame side: 8192 pixels (a D435i streams at most 1920 × 1080 colour and
/// 1280 × 720 depth).
pub const MAX_FRAME_SIDE_PX: u32 = 8192;

/// Most bytes a frame's decoder may allocate: 512 MiB (8192² RGBA16).
const FRAME_DECODE_BYTES: u64 = 512 << 20;

/// The lens distortion models of `rs2_distortion`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Distortion {
    /// No distortion (`RS2_DISTORTION_NONE`).
    None,
    /// `RS2_DISTORTION_MODIFIED_BROWN_CONRADY`.
    ModifiedBrownConrady,
    /// `RS2_DISTORTION_INVERSE_BROWN_CONRADY`: the coefficients undistort, so deprojection
    /// applies them directly (the D4xx colour stream).
    InverseBrownConrady,
    /// `RS2_DISTORTION_FTHETA`.
    FTheta,
    /// `RS2_DISTORTION_BROWN_CONRADY` (the D4xx depth stream, coefficients zero).
    BrownConrady,
    /// `RS2_DISTORTION_KANNALA_BRANDT4`.
    KannalaBrandt4,
}

impl Distortion {
    /// The model a JSON value names: the SDK's enum value (0–5) or its name, with or
    /// without `distortion.`, in any case, with spaces, dashes or underscores.
    fn parse(v: &serde_json::Value) -> Option<Self> {
        use Distortion::*;
        const BY_VALUE: [Distortion; 6] = [
            None,
            ModifiedBrownConrady,
            InverseBrownConrady,
            FTheta,
            BrownConrady,
            KannalaBrandt4,
        ];
        if let Some(k) = v.as_u64() {
            return BY_VALUE.get(k as usize).copied();
        }
        let s: String = v
            .as_str()?
            .to_ascii_lowercase()
            .trim_start_matches("distortion.")
            .chars()
            .filter(|c| c.is_ascii_alphanumeric())
            .collect();
        Some(match s.as_str() {
            "none" => None,
            "modifiedbrownconrady" => ModifiedBrownConrady,
            "inversebrownconrady" => InverseBrownConrady,
            "ftheta" => FTheta,
            "brownconrady" => BrownConrady,
            "kannalabrandt4" => KannalaBrandt4,
            _ => return Option::None,
        })
    }
}

/// A stream's intrinsics (`rs2_intrinsics`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    /// Image width (pixels).
    pub width: u32,
    /// Image height (pixels).
    pub height: u32,
    /// Principal point, pixels from the left edge.
    pub ppx: f64,
    /// Principal point, pixels from the top edge.
    pub ppy: f64,
    /// Focal length in pixel widths.
    pub fx: f64,
    /// Focal length in pixel heights.
    pub fy: f64,
    /// Distortion model.
    pub model: Distortion,
    /// Brown–Conrady order: `k1, k2, p1, p2, k3`.
    pub coeffs: [f64; 5],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct IntrinsicsFile {
    width: u32,
    height: u32,
    ppx: f64,
    ppy: f64,
    fx: f64,
    fy: f64,
    model: serde_json::Value,
    coeffs: [f64; 5],
    depth_scale: Option<f64>,
}

impl Intrinsics {
    /// Reads an intrinsics JSON file: the intrinsics and its `depth_scale` (m per depth
    /// unit), if it has one.
    pub fn load(path: &Path) -> Result<(Intrinsics, Option<f64>)> {
        let text = crate::input::read_text(path, crate::input::MAX_CONFIG_BYTES, "a camera intrinsics file (JSON)")?;
        Self::from_json(&text, path)
    }

    /// [`Intrinsics::load`] of JSON `text`; `path` names its source in errors.
    pub fn from_json(text: &str, path: &Path) -> Result<(Intrinsics, Option<f64>)> {
        let f: IntrinsicsFile =
            serde_json::from_str(text).map_err(|e| EngineError::array(path, format!("camera intrinsics: {e}")))?;
        let model = Distortion::parse(&f.model).ok_or_else(|| {
            EngineError::field(
                path,
                "model",
                &f.model,
                "an rs2_distortion name (\"Brown Conrady\", \"Inverse Brown Conrady\", \"None\", …) or its value 0–5",
            )
        })?;
        let i = Intrinsics {
            width: f.width,
            height: f.height,
            ppx: f.ppx,
            ppy: f.ppy,
            fx: f.fx,
            fy: f.fy,
            model,
            coeffs: f.coeffs,
        };
        for (field, v) in [("width", i.width), ("height", i.height)] {
            if v == 0 || v > MAX_FRAME_SIDE_PX {
                return Err(EngineError::field(
                    path,
                    field,
                    v,
                    &format!("1 to {MAX_FRAME_SIDE_PX} pixels"),
                ));
            }
        }
        for (field, v) in [("fx", i.fx), ("fy", i.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(EngineError::field(path, field, v, "a focal length in pixels, positive"));
            }
        }
        for (field, v) in [("ppx", i.ppx), ("ppy", i.ppy)] {
            if !v.is_finite() {
                return Err(EngineError::field(path, field, v, "a finite pixel coordinate"));
            }
        }
        if let Some(k) = i.coeffs.iter().position(|c| !c.is_finite()) {
            return Err(EngineError::field(
                path,
                &format!("coeffs[{k}]"),
                i.coeffs[k],
                "a finite coefficient",
            ));
        }
        if let Some(s) = f.depth_scale {
            if !(s.is_finite() && s > 0.0 && s <= 1.0) {
                return Err(EngineError::field(
                    path,
                    "depth_scale",
                    s,
                    "metres per depth unit, in (0, 1]",
                ));
            }
        }
        if matches!(
            model,
            Distortion::FTheta | Distortion::KannalaBrandt4 | Distortion::ModifiedBrownConrady
        ) {
            return Err(EngineError::field(
                path,
                "model",
                &f.model,
                "this reader deprojects the D4xx models only: None, Brown Conrady, Inverse Brown Conrady",
            ));
        }
        Ok((i, f.depth_scale))
    }

    /// The camera-frame point (mm) that pixel `(u, v)` (pixel centres at integers, as the
    /// SDK's) sees at depth `depth_mm` along the optical axis: `rs2_deproject_pixel_to_point`.
    pub fn deproject(&self, u: f64, v: f64, depth_mm: f64) -> DVec3 {
        let (mut x, mut y) = ((u - self.ppx) / self.fx, (v - self.ppy) / self.fy);
        let [k1, k2, p1, p2, k3] = self.coeffs;
        match self.model {
            Distortion::InverseBrownConrady => {
                let r2 = x * x + y * y;
                let f = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
                let ux = x * f + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
                let uy = y * f + 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y);
                (x, y) = (ux, uy);
            }
            Distortion::BrownConrady => {
                // Undistort by fixed-point iteration (the SDK's ten steps).
                let (xd, yd) = (x, y);
                for _ in 0..10 {
                    let r2 = x * x + y * y;
                    let icdist = 1.0 / (1.0 + ((k3 * r2 + k2) * r2 + k1) * r2);
                    let dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
                    let dy = 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y);
                    x = (xd - dx) * icdist;
                    y = (yd - dy) * icdist;
                }
            }
            _ => {}
        }
        DVec3::new(x * depth_mm, y * depth_mm, depth_mm)
    }

    /// The pixel `(u, v)` a camera-frame point (mm, `z > 0`) projects to:
    /// `rs2_project_point_to_pixel`.
    pub fn project(&self, p: DVec3) -> (f64, f64) {
        let (mut x, mut y) = (p.x / p.z, p.y / p.z);
        let [k1, k2, p1, p2, k3] = self.coeffs;
        match self.model {
            Distortion::BrownConrady => {
                let r2 = x * x + y * y;
                let f = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
                let (xf, yf) = (x * f, y * f);
                x = xf + 2.0 * p1 * xf * yf + p2 * (r2 + 2.0 * xf * xf);
                y = yf + 2.0 * p2 * xf * yf + p1 * (r2 + 2.0 * yf * yf);
            }
            Distortion::InverseBrownConrady => {
                // Invert the deprojection's distortion by fixed-point iteration.
                let (xu, yu) = (x, y);
                for _ in 0..20 {
                    let r2 = x * x + y * y;
                    let f = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
                    let dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
                    let dy = 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y);
                    x = (xu - dx) / f;
                    y = (yu - dy) / f;
                }
            }
            _ => {}
        }
        (x * self.fx + self.ppx, y * self.fy + self.ppy)
    }
}

/// A depth frame: depth along the optical axis per pixel, row-major from the top-left,
/// millimetres; 0 where the camera measured nothing.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthFrame {
    /// Width (pixels).
    pub width: u32,
    /// Height (pixels).
    pub height: u32,
    /// Depth per pixel (mm), 0 = no depth.
    pub depth_mm: Vec<f32>,
}

/// A colour frame aligned to the depth frame: RGB per pixel, row-major from the top-left.
#[derive(Clone, Debug, PartialEq)]
pub struct ColorFrame {
    /// Width (pixels).
    pub width: u32,
    /// Height (pixels).
    pub height: u32,
    /// `[r, g, b]` per pixel.
    pub rgb: Vec<[u8; 3]>,
}

/// An aligned RGB-D frame and the intrinsics both share.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbdFrame {
    /// The intrinsics of the stream both frames are aligned to.
    pub intrinsics: Intrinsics,
    /// Depth.
    pub depth: DepthFrame,
    /// Colour.
    pub color: ColorFrame,
}

fn decode(path: &Path, what: &str) -> Result<image::DynamicImage> {
    let mut reader = image::ImageReader::open(path)
        .and_then(|r| r.with_guessed_format())
        .map_err(|e| EngineError::array(path, format!("cannot read {what}: {e}")))?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_FRAME_SIDE_PX);
    limits.max_image_height = Some(MAX_FRAME_SIDE_PX);
    limits.max_alloc = Some(FRAME_DECODE_BYTES);
    reader.limits(limits);
    reader
        .decode()
        .map_err(|e| EngineError::array(path, format!("cannot read {what}: {e}")))
}

/// What a depth `.npy` must be: 2-D `(height, width)`, `u2` depth units or `f4`/`f8` metres.
const NPY_DEPTH: npy::Expect = npy::Expect {
    what: "a depth frame (height, width)",
    ndim: 2,
    dtypes: &["u2", "f4", "f8"],
    max_elements: MAX_FRAME_SIDE_PX as u64 * MAX_FRAME_SIDE_PX as u64,
};

impl DepthFrame {
    /// Reads a depth frame (16-bit PNG or `.npy`, see the module docs); `depth_scale_m` is
    /// the metres per depth unit of integer frames.
    pub fn load(path: &Path, depth_scale_m: f64) -> Result<DepthFrame> {
        let is_npy = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("npy"));
        let (width, height, metres): (u32, u32, Vec<f64>) = if is_npy {
            let a = npy::read(path, &NPY_DEPTH, |v| v)?;
            let scale = if a.dtype.kind == 'u' { depth_scale_m } else { 1.0 };
            (
                a.shape[1] as u32,
                a.shape[0] as u32,
                a.data.iter().map(|v| v * scale).collect(),
            )
        } else {
            let img = decode(path, "a depth frame")?;
            if !matches!(img.color(), image::ColorType::L16) {
                return Err(EngineError::field(
                    path,
                    "pixel format",
                    format!("{:?}", img.color()),
                    "a depth frame is one 16-bit channel (the SDK's z16 saved as a 16-bit PNG)",
                ));
            }
            let (w, h) = (img.width(), img.height());
            let raw = img.into_luma16().into_raw();
            (w, h, raw.into_iter().map(|v| v as f64 * depth_scale_m).collect())
        };
        if let Some(k) = metres.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
            return Err(EngineError::field(
                path,
                &format!("pixel (row {}, column {})", k / width as usize, k % width as usize),
                metres[k],
                "a depth is finite and not negative (0 = no depth)",
            ));
        }
        Ok(DepthFrame {
            width,
            height,
            depth_mm: metres.into_iter().map(|m| (m * 1e3) as f32).collect(),
        })
    }
}

impl ColorFrame {
    /// Reads a colour frame (PNG or JPEG).
    pub fn load(path: &Path) -> Result<ColorFrame> {
        let img = decode(path, "a colour frame")?.into_rgb8();
        let (width, height) = (img.width(), img.height());
        let rgb = img.into_raw().chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        Ok(ColorFrame { width, height, rgb })
    }
}

impl RgbdFrame {
    /// Reads an aligned frame: depth, colour and intrinsics. The depth scale is the
    /// intrinsics file's `depth_scale`, else `depth_scale_m`; both frames must have the
    /// intrinsics' size.
    pub fn load(depth: &Path, color: &Path, intrinsics: &Path, depth_scale_m: Option<f64>) -> Result<RgbdFrame> {
        let (i, file_scale) = Intrinsics::load(intrinsics)?;
        let scale = file_scale.or(depth_scale_m).ok_or_else(|| {
            EngineError::field(
                intrinsics,
                "depth_scale",
                "missing",
                "the metres per depth unit (0.001 on a D435i): in this file or given with the frame",
            )
        })?;
        let d = DepthFrame::load(depth, scale)?;
        let c = ColorFrame::load(color)?;
        let want = format!("{} × {}", i.width, i.height);
        for (path, w, h) in [(depth, d.width, d.height), (color, c.width, c.height)] {
            if (w, h) != (i.width, i.height) {
                return Err(EngineError::field(
                    path,
                    "image size (width × height)",
                    format!("{w} × {h}"),
                    &format!(
                        "the intrinsics ({}) say {want}: frames must be aligned to that stream",
                        intrinsics.display()
                    ),
                ));
            }
        }
        Ok(RgbdFrame {
            intrinsics: i,
            depth: d,
            color: c,
        })
    }

    /// Writes the frame as a RealSense user's files: `STEM-depth.png` (16-bit, depth units
    /// of `depth_scale_m`), `STEM-color.png` and `STEM-intrinsics.json` (with
    /// `depth_scale`) in `dir`; returns their paths in that order.
    pub fn save(&self, dir: &Path, stem: &str, depth_scale_m: f64) -> Result<[std::path::PathBuf; 3]> {
        let paths = ["depth.png", "color.png", "intrinsics.json"].map(|s| dir.join(format!("{stem}-{s}")));
        let w = |p: &Path, e: String| EngineError::array(p, format!("cannot write: {e}"));
        let unit_mm = depth_scale_m * 1e3;
        let units: Vec<u16> = self
            .depth
            .depth_mm
            .iter()
            .map(|d| (*d as f64 / unit_mm).round().clamp(0.0, u16::MAX as f64) as u16)
            .collect();
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(self.depth.width, self.depth.height, units)
            .ok_or_else(|| w(&paths[0], "depth frame size".into()))?
            .save(&paths[0])
            .map_err(|e| w(&paths[0], e.to_string()))?;
        let rgb: Vec<u8> = self.color.rgb.iter().flatten().copied().collect();
        image::RgbImage::from_raw(self.color.width, self.color.height, rgb)
            .ok_or_else(|| w(&paths[1], "colour frame size".into()))?
            .save(&paths[1])
            .map_err(|e| w(&paths[1], e.to_string()))?;
        let i = &self.intrinsics;
        let model = match i.model {
            Distortion::None => "None",
            Distortion::ModifiedBrownConrady => "Modified Brown Conrady",
            Distortion::InverseBrownConrady => "Inverse Brown Conrady",
            Distortion::FTheta => "Ftheta",
            Distortion::BrownConrady => "Brown Conrady",
            Distortion::KannalaBrandt4 => "Kannala Brandt4",
        };
        let json = serde_json::json!({"width": i.width, "height": i.height, "ppx": i.ppx, "ppy": i.ppy, "fx": i.fx,
            "fy": i.fy, "model": model, "coeffs": i.coeffs, "depth_scale": depth_scale_m});
        std::fs::write(&paths[2], serde_json::to_string_pretty(&json).unwrap_or_default())
            .map_err(|e| w(&paths[2], e.to_string()))?;
        Ok(paths)
    }

    /// The frame's points in the camera frame (mm) with their colours, pixels without
    /// depth left out.
    pub fn points(&self) -> Vec<(DVec3, [u8; 3])> {
        let w = self.depth.width as usize;
        self.depth
            .depth_mm
            .iter()
            .enumerate()
            .filter(|(_, d)| **d > 0.0)
            .map(|(k, d)| {
                let (u, v) = ((k % w) as f64, (k / w) as f64);
                (self.intrinsics.deproject(u, v, *d as f64), self.color.rgb[k])
            })
            .collect()
    }
}

pub mod sim;
#[cfg(test)]
mod tests;
