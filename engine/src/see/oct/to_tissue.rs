//! Fields measured in the OCT frame, carried onto the planner's tissue grid.
//!
//! An OCT volume's lateral grid is its A-scan grid in the OCT frame; the rig's calibration
//! (`oct_from_tissue`) places that frame over the tissue. Each tissue cell centre goes to
//! the OCT frame, the OCT-frame field is sampled there, and the point comes back to
//! tissue z. Cells outside the scanned field are errors ([`field_in_tissue`]: a scan with
//! holes must not be planned on silently), or a stated value where a scan is one of several
//! fields ([`field_in_tissue_or`]).

use crate::error::{EngineError, Result};
use crate::model::heightfield::Grid;
use glam::{DAffine3, DVec3};

/// How an OCT-frame field is sampled between its A-scans.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Resample {
    /// Bilinear: for surfaces.
    Bilinear,
    /// The highest of the four surrounding A-scans: for constraints, so that resampling
    /// never lowers a structure's protected height (`-inf` stays `-inf` only where all four
    /// are `-inf`).
    Highest,
    /// The lowest of the four: for lower bounds of a surface.
    Lowest,
}

/// `field` (one value per cell of `src`, OCT frame, heights along the OCT's z) on the
/// tissue grid `dst` through `oct_from_tissue`; `what` names the field in errors.
pub fn field_in_tissue(
    src: &Grid,
    field: &[f32],
    oct_from_tissue: &DAffine3,
    dst: &Grid,
    how: Resample,
    what: &str,
) -> Result<Vec<f32>> {
    resample(src, field, oct_from_tissue, dst, how, None, what)
}

/// As [`field_in_tissue`], but cells outside the scanned field get `outside` (NaN for a
/// surface, `-inf` for a constraint): one field of several ([`crate::see::stitch`]).
pub fn field_in_tissue_or(
    src: &Grid,
    field: &[f32],
    oct_from_tissue: &DAffine3,
    dst: &Grid,
    how: Resample,
    outside: f32,
    what: &str,
) -> Result<Vec<f32>> {
    resample(src, field, oct_from_tissue, dst, how, Some(outside), what)
}

fn resample(
    src: &Grid,
    field: &[f32],
    oct_from_tissue: &DAffine3,
    dst: &Grid,
    how: Resample,
    outside: Option<f32>,
    what: &str,
) -> Result<Vec<f32>> {
    if field.len() != src.len() {
        return Err(EngineError::GridMismatch(format!(
            "{what}: {} values for a {}×{} grid",
            field.len(),
            src.nx,
            src.ny
        )));
    }
    let tissue_from_oct = oct_from_tissue.inverse();
    let [x0, y0, x1, y1] = src.bounds_mm();
    let tol = 1e-6 + 0.01 * src.spacing_mm;
    let mut out = vec![0f32; dst.len()];
    for iy in 0..dst.ny {
        for ix in 0..dst.nx {
            let p = oct_from_tissue.transform_point3(DVec3::new(dst.x_mm(ix), dst.y_mm(iy), 0.0));
            if p.x < x0 - tol || p.x > x1 + tol || p.y < y0 - tol || p.y > y1 + tol {
                if let Some(v) = outside {
                    out[dst.index(ix, iy)] = v;
                    continue;
                }
                return Err(EngineError::OutsideScan(format!(
                    "{what}: tissue cell ({ix}, {iy}) at ({:.3}, {:.3}) mm lies outside the scanned field \
                     [{x0:.3}, {y0:.3}, {x1:.3}, {y1:.3}] mm (OCT frame)",
                    dst.x_mm(ix),
                    dst.y_mm(iy)
                )));
            }
            let z = sample(src, field, p.x, p.y, how);
            out[dst.index(ix, iy)] = if z.is_finite() {
                tissue_from_oct.transform_point3(DVec3::new(p.x, p.y, z as f64)).z as f32
            } else {
                z
            };
        }
    }
    Ok(out)
}

/// `field` (one value per cell of `src`) at `(x, y)` (mm, `src`'s frame), sampled `how`;
/// a point beyond the grid takes the nearest edge's values.
pub fn sample(src: &Grid, field: &[f32], x: f64, y: f64, how: Resample) -> f32 {
    match how {
        Resample::Bilinear => crate::model::heightfield::bilinear(src, field, x as f32, y as f32),
        Resample::Highest => around(src, field, x, y, f32::max),
        Resample::Lowest => around(src, field, x, y, f32::min),
    }
}

/// The (up to) four cells around `(x, y)` combined by `pick` (`f32::max` or `f32::min`).
fn around(g: &Grid, f: &[f32], x: f64, y: f64, pick: fn(f32, f32) -> f32) -> f32 {
    let fx = ((x - g.origin_mm[0]) / g.spacing_mm).clamp(0.0, (g.nx - 1) as f64);
    let fy = ((y - g.origin_mm[1]) / g.spacing_mm).clamp(0.0, (g.ny - 1) as f64);
    let (ix, iy) = (fx.floor() as usize, fy.floor() as usize);
    let mut best = f[g.index(ix, iy)];
    for (jx, jy) in [(ix + 1, iy), (ix, iy + 1), (ix + 1, iy + 1)] {
        if jx < g.nx && jy < g.ny {
            best = pick(best, f[g.index(jx, jy)]);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_translated_field_comes_back_shifted_and_constraints_never_drop() {
        let src = Grid::centered(21, 21, 0.1, [0.0, 0.0]);
        // OCT frame: the tissue origin sits at (0.5, -0.3, -1.0).
        let oct_from_tissue = DAffine3::from_translation(DVec3::new(0.5, -0.3, -1.0));
        let plane: Vec<f32> = (0..src.len()).map(|i| (0.1 * src.x_mm(i % 21)) as f32 - 1.0).collect();
        let dst = Grid::centered(8, 8, 0.1, [-0.5, 0.3]);
        let z = field_in_tissue(&src, &plane, &oct_from_tissue, &dst, Resample::Bilinear, "surface").unwrap();
        for iy in 0..8 {
            for ix in 0..8 {
                // Tissue x maps to OCT x + 0.5; the surface is 1 mm below the OCT origin.
                let want = 0.1 * (dst.x_mm(ix) + 0.5);
                assert!((z[dst.index(ix, iy)] as f64 - want).abs() < 1e-5);
            }
        }
        let mut c = vec![f32::NEG_INFINITY; src.len()];
        c[src.index(10, 10)] = -1.5;
        let t = field_in_tissue(&src, &c, &oct_from_tissue, &dst, Resample::Highest, "constraint").unwrap();
        let finite: Vec<f32> = t.iter().copied().filter(|v| v.is_finite()).collect();
        assert!(
            !finite.is_empty() && finite.iter().all(|&v| (v + 0.5).abs() < 1e-6),
            "{finite:?}"
        );
        let far = Grid::centered(8, 8, 0.1, [5.0, 0.0]);
        let e = field_in_tissue(&src, &plane, &oct_from_tissue, &far, Resample::Bilinear, "surface").unwrap_err();
        assert!(e.to_string().contains("outside the scanned field"), "{e}");
    }
}
