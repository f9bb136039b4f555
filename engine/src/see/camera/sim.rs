//! A simulated RGB-D camera: depth and colour of a tissue heightfield seen from a camera
//! pose, so that the camera stage runs without hardware.
//!
//! Assumptions, stated (Intel's published D435i figures where there are any):
//! - **Geometry**: a pinhole with the intrinsics given (default: the D435i depth stream at
//!   640 × 480, `fx = fy = 383` px, zero Brown–Conrady coefficients); colour is aligned to
//!   depth (as `rs2::align` delivers it), so both share those intrinsics.
//! - **Depth noise**: Gaussian, of RMS `z² · subpixel / (fx · baseline)` (Intel's stereo
//!   depth RMS-error formula; baseline 50 mm, subpixel 0.08), then quantised to the depth
//!   unit (`depth_scale`, 1 mm on a D435i). At 300 mm with the default intrinsics that is
//!   0.38 mm RMS, under the 1 mm unit: the quantisation dominates.
//! - **Holes**: pixels whose ray leaves the tissue field, or meets the surface at more than
//!   `max_incidence_deg` from its normal, have no depth (0), as stereo fails at grazing
//!   angles; colour is the background there.
//! - **Colour**: tissue pink, the lesion visibly tinted (the paper's "tinted lesion"),
//!   shaded by `0.5 + 0.5 cos(incidence)`, with Gaussian noise per channel.

use super::{ColorFrame, DepthFrame, Distortion, Intrinsics, RgbdFrame};
use crate::model::heightfield::Heightfield;
use crate::rng::rng_for;
use glam::{DAffine3, DVec3};
use rand_distr::{Distribution, Normal};

/// The simulated camera's parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct SimCamera {
    /// Intrinsics of the (aligned) stream.
    pub intrinsics: Intrinsics,
    /// Metres per depth unit.
    pub depth_scale_m: f64,
    /// Stereo baseline (mm).
    pub baseline_mm: f64,
    /// Stereo matching's RMS subpixel error (pixels).
    pub subpixel: f64,
    /// Largest angle between a ray and the surface normal that still gives depth (deg).
    pub max_incidence_deg: f64,
    /// Healthy tissue's colour.
    pub tissue_rgb: [u8; 3],
    /// The lesion's colour.
    pub lesion_rgb: [u8; 3],
    /// Where nothing is seen.
    pub background_rgb: [u8; 3],
    /// Colour noise per channel (sd, levels).
    pub color_noise_sd: f64,
}

impl Default for SimCamera {
    fn default() -> Self {
        SimCamera {
            intrinsics: Intrinsics {
                width: 640,
                height: 480,
                ppx: 319.5,
                ppy: 239.5,
                fx: 383.0,
                fy: 383.0,
                model: Distortion::BrownConrady,
                coeffs: [0.0; 5],
            },
            depth_scale_m: 0.001,
            baseline_mm: 50.0,
            subpixel: 0.08,
            max_incidence_deg: 80.0,
            tissue_rgb: [222, 160, 150],
            lesion_rgb: [150, 70, 110],
            background_rgb: [20, 20, 20],
            color_noise_sd: 3.0,
        }
    }
}

impl SimCamera {
    /// Depth noise RMS (mm) at depth `z_mm`.
    pub fn depth_rms_mm(&self, z_mm: f64) -> f64 {
        z_mm * z_mm * self.subpixel / (self.intrinsics.fx * self.baseline_mm)
    }

    /// Renders `surface` (tissue frame, mm) and the lesion (`lesion(x, y)`, tissue frame)
    /// from `tissue_from_camera` (the camera's pose in the tissue frame; camera frame as
    /// the SDK's: x right, y down, z forward), seeded.
    pub fn render(
        &self,
        surface: &Heightfield,
        lesion: &dyn Fn(f64, f64) -> bool,
        tissue_from_camera: &DAffine3,
        seed: u64,
    ) -> RgbdFrame {
        let i = &self.intrinsics;
        let (w, h) = (i.width as usize, i.height as usize);
        let mut depth_mm = vec![0.0f32; w * h];
        let mut rgb = vec![self.background_rgb; w * h];
        let origin = tissue_from_camera.translation;
        let camera_from_tissue = tissue_from_camera.inverse();
        let range = surface.min_max();
        let cos_max = self.max_incidence_deg.to_radians().cos();
        for v in 0..h {
            // Noise keyed by the row, so the frame does not depend on the thread count.
            let mut rng = rng_for(seed, "camera-row", v as u64);
            let unit = Normal::new(0.0, 1.0).expect("sd 1");
            for u in 0..w {
                let ray_cam = i.deproject(u as f64, v as f64, 1.0);
                let dir = tissue_from_camera.transform_vector3(ray_cam).normalize();
                let (n1, n2, n3) = (unit.sample(&mut rng), unit.sample(&mut rng), unit.sample(&mut rng));
                let n0 = unit.sample(&mut rng);
                let Some((hit, normal)) = intersect_within(surface, range, origin, dir) else {
                    continue;
                };
                let cos_inc = normal.dot(-dir).abs();
                let k = v * w + u;
                let shade = 0.5 + 0.5 * cos_inc;
                let base = if lesion(hit.x, hit.y) {
                    self.lesion_rgb
                } else {
                    self.tissue_rgb
                };
                let noise = [n1, n2, n3];
                rgb[k] = std::array::from_fn(|c| {
                    (base[c] as f64 * shade + self.color_noise_sd * noise[c])
                        .round()
                        .clamp(0.0, 255.0) as u8
                });
                if cos_inc < cos_max {
                    continue;
                }
                let z = camera_from_tissue.transform_point3(hit).z;
                let noisy = z + self.depth_rms_mm(z) * n0;
                let unit_mm = self.depth_scale_m * 1e3;
                let q = (noisy / unit_mm).round().clamp(0.0, u16::MAX as f64);
                depth_mm[k] = (q * unit_mm) as f32;
            }
        }
        RgbdFrame {
            intrinsics: *i,
            depth: DepthFrame {
                width: i.width,
                height: i.height,
                depth_mm,
            },
            color: ColorFrame {
                width: i.width,
                height: i.height,
                rgb,
            },
        }
    }
}

/// Where the ray `o + t d` (`t > 0`, tissue frame) first meets the heightfield inside its
/// grid, and the surface's unit normal there; `None` if it does not.
pub fn intersect(hf: &Heightfield, o: DVec3, d: DVec3) -> Option<(DVec3, DVec3)> {
    intersect_within(hf, hf.min_max(), o, d)
}

/// [`intersect`] with the heightfield's lowest and highest heights given.
fn intersect_within(hf: &Heightfield, (lo, hi): (f32, f32), o: DVec3, d: DVec3) -> Option<(DVec3, DVec3)> {
    let (lo, hi) = (lo as f64 - 1e-3, hi as f64 + 1e-3);
    if d.z.abs() < 1e-12 {
        return None;
    }
    // The stretch of the ray between the heightfield's lowest and highest points.
    let (ta, tb) = ((hi - o.z) / d.z, (lo - o.z) / d.z);
    let (t0, t1) = (ta.min(tb).max(0.0), ta.max(tb));
    if t1 <= t0 {
        return None;
    }
    let [x0, y0, x1, y1] = hf.grid.bounds_mm();
    let inside = |p: DVec3| p.x >= x0 && p.x <= x1 && p.y >= y0 && p.y <= y1;
    let g = |t: f64| {
        let p = o + d * t;
        p.z - hf.sample(p.x, p.y) as f64
    };
    let step = 0.5 * hf.grid.spacing_mm / d.truncate().length().max(1e-9).max(d.z.abs());
    let (mut a, mut ga) = (t0, g(t0));
    while a < t1 {
        let b = (a + step).min(t1);
        let gb = g(b);
        if ga > 0.0 && gb <= 0.0 {
            let (mut lo_t, mut hi_t) = (a, b);
            for _ in 0..40 {
                let m = 0.5 * (lo_t + hi_t);
                if g(m) > 0.0 {
                    lo_t = m;
                } else {
                    hi_t = m;
                }
            }
            let p = o + d * hi_t;
            if !inside(p) {
                return None;
            }
            let e = 0.5 * hf.grid.spacing_mm;
            let dzdx = (hf.sample(p.x + e, p.y) - hf.sample(p.x - e, p.y)) as f64 / (2.0 * e);
            let dzdy = (hf.sample(p.x, p.y + e) - hf.sample(p.x, p.y - e)) as f64 / (2.0 * e);
            return Some((p, DVec3::new(-dzdx, -dzdy, 1.0).normalize()));
        }
        (a, ga) = (b, gb);
    }
    None
}

impl SimCamera {
    /// The D435i's colour stream at 1280 × 720 (`fx = fy = 920` px, about its 69° field),
    /// depth aligned to it, the other assumptions the default's.
    pub fn color_aligned() -> Self {
        let mut c = SimCamera::default();
        let i = &mut c.intrinsics;
        (i.width, i.height, i.ppx, i.ppy, i.fx, i.fy) = (1280, 720, 639.5, 359.5, 920.0, 920.0);
        c
    }
}

/// The camera `distance_mm` above the origin, looking straight down: its pose in the
/// tissue frame (camera x along tissue x, camera y along −y).
pub fn overhead(distance_mm: f64) -> DAffine3 {
    DAffine3::from_translation(DVec3::new(0.0, 0.0, distance_mm)) * DAffine3::from_rotation_x(std::f64::consts::PI)
}

/// A scene for the camera stage: tissue a plane through the origin, tilted by `tilt_deg`
/// about the x axis, over 60 × 50 mm at 0.2 mm; an elliptic lesion of full axes
/// `lesion_mm` (in the plane, the first along x) centred on the origin.
#[derive(Clone, Debug)]
pub struct LesionScene {
    /// The tissue surface.
    pub surface: Heightfield,
    /// The plane's unit normal.
    pub normal: DVec3,
    /// The plane's in-plane axes.
    pub axes: [DVec3; 2],
    /// The lesion's full axes (mm).
    pub lesion_mm: [f64; 2],
}

impl LesionScene {
    /// The scene.
    pub fn new(tilt_deg: f64, lesion_mm: [f64; 2]) -> Self {
        let r = glam::DMat3::from_rotation_x(tilt_deg.to_radians());
        let n = r * DVec3::Z;
        let grid = crate::model::heightfield::Grid::centered(301, 251, 0.2, [0.0, 0.0]);
        LesionScene {
            surface: Heightfield::from_fn(grid, |x, y| (-(n.x * x + n.y * y) / n.z) as f32),
            normal: n,
            axes: [r * DVec3::X, r * DVec3::Y],
            lesion_mm,
        }
    }

    /// Whether the surface point above `(x, y)` is lesion.
    pub fn lesion(&self, x: f64, y: f64) -> bool {
        let n = self.normal;
        let p = DVec3::new(x, y, -(n.x * x + n.y * y) / n.z);
        let (s, t) = (p.dot(self.axes[0]), p.dot(self.axes[1]));
        (2.0 * s / self.lesion_mm[0]).powi(2) + (2.0 * t / self.lesion_mm[1]).powi(2) < 1.0
    }

    /// The frame `camera` takes from `overhead(distance_mm)`, seeded.
    pub fn frame(&self, camera: &SimCamera, distance_mm: f64, seed: u64) -> RgbdFrame {
        camera.render(&self.surface, &|x, y| self.lesion(x, y), &overhead(distance_mm), seed)
    }
}
