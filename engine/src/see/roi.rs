//! The region of interest from the RGB-D camera, and the OCT fields that cover it: the
//! paper's coarse stage ("RGB-D camera for coarse scene reconstruction and ROI selection").
//!
//! 1. The frame's points go to the robot's base frame through `base_from_camera` (the
//!    flange pose times the camera hand–eye).
//! 2. The tissue surface is fitted as a plane (least squares on the points, twice: the
//!    second time without points more than 3 RMS off the first), so the method assumes
//!    tissue that is flat at the scale of the lesion (tilt is fine).
//! 3. The ROI is a pixel mask: the tinted lesion (pixels whose tint
//!    `(b − g) / (r + g + b)` is above Otsu's threshold over the frame, largest 4-connected
//!    component; the lesion is assumed bluer or more purple than the tissue around it) or
//!    a polygon the user gives in image pixels.
//! 4. The outline: every edge between a mask pixel and a non-mask pixel gives one point,
//!    where the ray through the edge's midpoint meets the fitted plane (sub-pixel, and
//!    free of the depth's quantisation); the points ordered by angle about their centroid
//!    (a star-shaped lesion is assumed for the order).
//! 5. OCT fields: squares of the OCT's field of view, normal to the plane, on a grid along
//!    the ROI's principal axes with the stated overlap; every square that holds a mask
//!    pixel's point is kept.

use super::camera::RgbdFrame;
use glam::{DAffine3, DMat3, DVec3};

/// How the ROI is chosen.
#[derive(Clone, Debug, PartialEq)]
pub enum Selection {
    /// The tinted lesion.
    Tint,
    /// A polygon in image pixels `(u, v)`.
    Polygon(Vec<[f64; 2]>),
}

/// The fitted tissue plane (base frame, mm).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plane {
    /// A point on it.
    pub point: DVec3,
    /// Its unit normal, towards the camera.
    pub normal: DVec3,
    /// RMS distance of the points used from it (mm).
    pub rms_mm: f64,
}

/// One OCT field over the ROI.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OctField {
    /// Centre of the field on the tissue plane (base frame, mm).
    pub center_mm: DVec3,
    /// The field's in-plane axes (unit, base frame): its x and y.
    pub axes: [DVec3; 2],
}

impl OctField {
    /// The OCT frame's pose in the base frame when the field is scanned with the tissue
    /// `depth_below_top_mm` below the top of the image (OCT frame: z up, away from the
    /// tissue; origin at the field's centre at zero depth).
    pub fn base_from_oct(&self, normal: DVec3, depth_below_top_mm: f64) -> DAffine3 {
        let r = DMat3::from_cols(self.axes[0], self.axes[1], normal);
        DAffine3::from_mat3_translation(r, self.center_mm + normal * depth_below_top_mm)
    }
}

/// What [`select`] found.
#[derive(Clone, Debug, PartialEq)]
pub struct Roi {
    /// The tissue plane.
    pub plane: Plane,
    /// The ROI's pixel mask (row-major, the frame's size).
    pub mask: Vec<bool>,
    /// Its outline on the plane (base frame, mm), ordered.
    pub outline_mm: Vec<DVec3>,
    /// The OCT fields covering it.
    pub fields: Vec<OctField>,
    /// Side of each field (mm).
    pub field_mm: f64,
    /// Overlap of neighbouring fields (mm).
    pub overlap_mm: f64,
}

/// Why no ROI could be chosen.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum RoiError {
    /// Too few pixels have depth to fit the tissue plane.
    #[error("only {0} pixels have depth: too few to fit the tissue surface")]
    TooFewPoints(usize),
    /// The selection holds no pixel.
    #[error("the ROI is empty: {0}")]
    Empty(String),
    /// A setting is out of range.
    #[error("{0}")]
    Setting(String),
}

/// Least-squares plane through `pts` (normal oriented towards `towards`).
fn fit_plane(pts: &[DVec3], towards: DVec3) -> Plane {
    let n = pts.len() as f64;
    let c = pts.iter().copied().sum::<DVec3>() / n;
    let mut m = DMat3::ZERO;
    for p in pts {
        let d = *p - c;
        m += DMat3::from_cols(d * d.x, d * d.y, d * d.z);
    }
    // The eigenvector of the smallest eigenvalue: inverse iteration on the covariance.
    let shift = m + DMat3::IDENTITY * (1e-9 * (m.x_axis.x + m.y_axis.y + m.z_axis.z) + 1e-12);
    let inv = shift.inverse();
    let mut v = DVec3::new(0.3, 0.2, 1.0).normalize();
    for _ in 0..50 {
        v = (inv * v).normalize();
    }
    if v.dot(towards - c) < 0.0 {
        v = -v;
    }
    let rms = (pts.iter().map(|p| (*p - c).dot(v).powi(2)).sum::<f64>() / n).sqrt();
    Plane {
        point: c,
        normal: v,
        rms_mm: rms,
    }
}

/// Otsu's threshold of `values` (256 bins over their range).
fn otsu(values: &[f64]) -> f64 {
    let (lo, hi) = values
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
    if hi <= lo {
        return hi;
    }
    let bin = |v: f64| (((v - lo) / (hi - lo)) * 255.0).round() as usize;
    let mut hist = [0u64; 256];
    for v in values {
        hist[bin(*v)] += 1;
    }
    let total = values.len() as f64;
    let sum: f64 = hist.iter().enumerate().map(|(i, c)| i as f64 * *c as f64).sum();
    let (mut w0, mut s0, mut best, mut at) = (0.0, 0.0, -1.0, 0);
    for (i, c) in hist.iter().enumerate() {
        w0 += *c as f64;
        s0 += i as f64 * *c as f64;
        let w1 = total - w0;
        if w0 == 0.0 || w1 == 0.0 {
            continue;
        }
        let between = w0 * w1 * (s0 / w0 - (sum - s0) / w1).powi(2);
        if between > best {
            (best, at) = (between, i);
        }
    }
    lo + (at as f64 + 0.5) / 255.0 * (hi - lo)
}

/// The largest 4-connected component of `mask` (`w` wide).
fn largest_component(mask: &[bool], w: usize) -> Vec<bool> {
    let mut label = vec![0u32; mask.len()];
    let (mut best, mut best_size, mut next) = (0u32, 0usize, 0u32);
    let mut stack = Vec::new();
    for s in 0..mask.len() {
        if !mask[s] || label[s] != 0 {
            continue;
        }
        next += 1;
        let mut size = 0;
        stack.push(s);
        label[s] = next;
        while let Some(k) = stack.pop() {
            size += 1;
            let (x, y) = (k % w, k / w);
            let mut visit = |j: usize| {
                if mask[j] && label[j] == 0 {
                    label[j] = next;
                    stack.push(j);
                }
            };
            if x > 0 {
                visit(k - 1);
            }
            if x + 1 < w {
                visit(k + 1);
            }
            if y > 0 {
                visit(k - w);
            }
            if k + w < mask.len() {
                visit(k + w);
            }
        }
        if size > best_size {
            (best, best_size) = (next, size);
        }
    }
    label.iter().map(|l| *l == best && best != 0).collect()
}

/// Whether `(u, v)` lies inside `poly` (even–odd rule).
fn inside_polygon(poly: &[[f64; 2]], u: f64, v: f64) -> bool {
    let mut inside = false;
    let n = poly.len();
    for i in 0..n {
        let ([x0, y0], [x1, y1]) = (poly[i], poly[(i + n - 1) % n]);
        if (y0 > v) != (y1 > v) && u < (x1 - x0) * (v - y0) / (y1 - y0) + x0 {
            inside = !inside;
        }
    }
    inside
}

/// Chooses the ROI in `frame` seen from `base_from_camera`, and the OCT fields of side
/// `field_mm` overlapping by `overlap_mm` that cover it.
pub fn select(
    frame: &RgbdFrame,
    base_from_camera: &DAffine3,
    selection: &Selection,
    field_mm: f64,
    overlap_mm: f64,
) -> Result<Roi, RoiError> {
    if !(field_mm > 0.0 && overlap_mm >= 0.0 && overlap_mm < field_mm) {
        return Err(RoiError::Setting(format!(
            "OCT field {field_mm} mm with overlap {overlap_mm} mm: the overlap must be at least 0 and less than the field"
        )));
    }
    let w = frame.depth.width as usize;
    let n = frame.depth.depth_mm.len();
    // 1–2: the points in the base frame and the tissue plane.
    let pts: Vec<DVec3> = frame
        .points()
        .into_iter()
        .map(|(p, _)| base_from_camera.transform_point3(p))
        .collect();
    if pts.len() < 100 {
        return Err(RoiError::TooFewPoints(pts.len()));
    }
    let eye = base_from_camera.translation;
    let first = fit_plane(&pts, eye);
    let kept: Vec<DVec3> = pts
        .iter()
        .copied()
        .filter(|p| (*p - first.point).dot(first.normal).abs() <= 3.0 * first.rms_mm.max(1e-6))
        .collect();
    let plane = if kept.len() >= 100 {
        fit_plane(&kept, eye)
    } else {
        first
    };
    // 3: the mask.
    let has_depth: Vec<bool> = frame.depth.depth_mm.iter().map(|d| *d > 0.0).collect();
    let mask = match selection {
        Selection::Tint => {
            let tint = |c: &[u8; 3]| {
                let s = c[0] as f64 + c[1] as f64 + c[2] as f64;
                (c[2] as f64 - c[1] as f64) / s.max(1.0)
            };
            let seen: Vec<f64> = (0..n)
                .filter(|k| has_depth[*k])
                .map(|k| tint(&frame.color.rgb[k]))
                .collect();
            let t = otsu(&seen);
            let raw: Vec<bool> = (0..n).map(|k| has_depth[k] && tint(&frame.color.rgb[k]) > t).collect();
            largest_component(&raw, w)
        }
        Selection::Polygon(poly) => {
            if poly.len() < 3 {
                return Err(RoiError::Empty(format!(
                    "a polygon needs 3 or more vertices, got {}",
                    poly.len()
                )));
            }
            (0..n)
                .map(|k| inside_polygon(poly, (k % w) as f64, (k / w) as f64))
                .collect()
        }
    };
    if !mask.iter().any(|m| *m) {
        return Err(RoiError::Empty("no pixel selected".into()));
    }
    // 4: the outline, where rays through the mask's edges meet the plane.
    let on_plane = |u: f64, v: f64| -> Option<DVec3> {
        let d = base_from_camera.transform_vector3(frame.intrinsics.deproject(u, v, 1.0));
        let denom = d.dot(plane.normal);
        (denom.abs() > 1e-12).then(|| eye + d * ((plane.point - eye).dot(plane.normal) / denom))
    };
    let mut outline = Vec::new();
    let h = n / w;
    for y in 0..h {
        for x in 0..w {
            let k = y * w + x;
            let m = mask[k];
            if x + 1 < w && mask[k + 1] != m {
                outline.extend(on_plane(x as f64 + 0.5, y as f64));
            }
            if y + 1 < h && mask[k + w] != m {
                outline.extend(on_plane(x as f64, y as f64 + 0.5));
            }
            // A mask pixel on the frame's border: its outer edge.
            if m && (x == 0 || y == 0 || x + 1 == w || y + 1 == h) {
                let (du, dv) = match (x == 0, x + 1 == w, y == 0) {
                    (true, _, _) => (-0.5, 0.0),
                    (_, true, _) => (0.5, 0.0),
                    (_, _, true) => (0.0, -0.5),
                    _ => (0.0, 0.5),
                };
                outline.extend(on_plane(x as f64 + du, y as f64 + dv));
            }
        }
    }
    let centroid = outline.iter().copied().sum::<DVec3>() / outline.len().max(1) as f64;
    // 5: in-plane axes along the ROI's principal directions.
    let interior: Vec<DVec3> = (0..n)
        .filter(|k| mask[*k])
        .filter_map(|k| on_plane((k % w) as f64, (k / w) as f64))
        .collect();
    let helper = if plane.normal.x.abs() < 0.9 { DVec3::X } else { DVec3::Y };
    let e1 = (helper - plane.normal * helper.dot(plane.normal)).normalize();
    let e2 = plane.normal.cross(e1);
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in &interior {
        let d = *p - centroid;
        let (a, b) = (d.dot(e1), d.dot(e2));
        (sxx, sxy, syy) = (sxx + a * a, sxy + a * b, syy + b * b);
    }
    let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let ax = e1 * angle.cos() + e2 * angle.sin();
    let ay = plane.normal.cross(ax);
    let coords: Vec<[f64; 2]> = interior
        .iter()
        .map(|p| [(*p - centroid).dot(ax), (*p - centroid).dot(ay)])
        .collect();
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for c in &coords {
        for i in 0..2 {
            lo[i] = lo[i].min(c[i]);
            hi[i] = hi[i].max(c[i]);
        }
    }
    let step = field_mm - overlap_mm;
    let mut fields = Vec::new();
    let counts: Vec<usize> = (0..2)
        .map(|i| (((hi[i] - lo[i]) - field_mm).max(0.0) / step).ceil() as usize + 1)
        .collect();
    for j in 0..counts[1] {
        for i in 0..counts[0] {
            // The grid of fields is centred on the ROI's extent.
            let c = [
                0.5 * (lo[0] + hi[0]) + (i as f64 - 0.5 * (counts[0] as f64 - 1.0)) * step,
                0.5 * (lo[1] + hi[1]) + (j as f64 - 0.5 * (counts[1] as f64 - 1.0)) * step,
            ];
            let holds = coords
                .iter()
                .any(|p| (p[0] - c[0]).abs() <= 0.5 * field_mm && (p[1] - c[1]).abs() <= 0.5 * field_mm);
            if holds {
                fields.push(OctField {
                    center_mm: centroid + ax * c[0] + ay * c[1],
                    axes: [ax, ay],
                });
            }
        }
    }
    outline.sort_by(|a, b| {
        let ang = |p: &DVec3| (*p - centroid).dot(ay).atan2((*p - centroid).dot(ax));
        ang(a).total_cmp(&ang(b))
    });
    Ok(Roi {
        plane,
        mask,
        outline_mm: outline,
        fields,
        field_mm,
        overlap_mm,
    })
}

#[cfg(test)]
mod tests;
