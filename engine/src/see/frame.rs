//! Frame changes of the planner's fields: a scan's surface, bounds and constraint moved
//! from the frame the scan was taken in into the estimated truth frame (the first scan's
//! frame, corrected by the self-calibration's estimate of where each scan sat).
//!
//! A probe that sat `d` off sees `S(v) = T(v + d)`; the field in the truth frame is
//! `T(x) = S(x − d)`, sampled as [`crate::see::oct::to_tissue`] samples an OCT field on the
//! tissue grid: bilinear for surfaces and per-cell values, the highest of the four
//! surrounding cells for constraints (resampling never lowers a protected height). Points
//! beyond the grid take the nearest edge cell's value (a scan's shift is a fraction of a
//! millimetre, well inside the margin around the ROI).

use crate::model::heightfield::{Grid, Heightfield};
use crate::see::oct::{self, Resample};

/// `field` (one value per cell of `grid`) seen from a probe at `d` (mm), in the truth
/// frame, sampled `how`.
pub fn to_truth(grid: &Grid, field: &[f32], d: [f64; 2], how: Resample) -> Vec<f32> {
    if d == [0.0, 0.0] {
        return field.to_vec();
    }
    let mut out = vec![0f32; grid.len()];
    for iy in 0..grid.ny {
        for ix in 0..grid.nx {
            out[grid.index(ix, iy)] =
                oct::to_tissue::sample(grid, field, grid.x_mm(ix) - d[0], grid.y_mm(iy) - d[1], how);
        }
    }
    out
}

/// A scanned surface in the truth frame.
pub fn surface_to_truth(surface: &Heightfield, d: [f64; 2]) -> Heightfield {
    Heightfield {
        grid: surface.grid,
        z_mm: to_truth(&surface.grid, &surface.z_mm, d, Resample::Bilinear),
    }
}

/// Per-cell values (a scan's bound below its surface, a blind mask as weights, the
/// objective, the ROI) in the truth frame.
pub fn values_to_truth(grid: &Grid, values: &[f32], d: [f64; 2]) -> Vec<f32> {
    to_truth(grid, values, d, Resample::Bilinear)
}

/// A constraint in the truth frame: the highest of the four cells around each source
/// point (`-inf` only where all four are).
pub fn constraint_to_truth(grid: &Grid, constraint: &[f32], d: [f64; 2]) -> Vec<f32> {
    to_truth(grid, constraint, d, Resample::Highest)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moving_a_field_into_the_truth_frame_undoes_the_probe_shift() {
        let g = Grid::centered(40, 40, 0.1, [0.0, 0.0]);
        let t = Heightfield::from_fn(g, |x, y| (0.2 * x - 0.1 * y) as f32);
        let d = [0.15, -0.05];
        // The probe at d sees S(v) = T(v + d).
        let s = Heightfield::from_fn(g, |x, y| (0.2 * (x + d[0]) - 0.1 * (y + d[1])) as f32);
        let back = surface_to_truth(&s, d);
        for iy in 5..35 {
            for ix in 5..35 {
                let i = g.index(ix, iy);
                assert!((back.z_mm[i] - t.z_mm[i]).abs() < 1e-5);
            }
        }
        assert_eq!(surface_to_truth(&s, [0.0, 0.0]), s, "no shift, no resampling");
    }

    #[test]
    fn a_moved_constraint_never_drops_and_stays_unbounded_only_where_all_neighbours_are() {
        let g = Grid::centered(11, 11, 0.1, [0.0, 0.0]);
        let mut c = vec![f32::NEG_INFINITY; g.len()];
        c[g.index(5, 5)] = -0.5;
        // Half a cell: the structure's cell is a neighbour of two target cells.
        let moved = constraint_to_truth(&g, &c, [0.05, 0.0]);
        let finite: Vec<usize> = (0..g.len()).filter(|&i| moved[i].is_finite()).collect();
        assert!(
            finite.contains(&g.index(5, 5)) && finite.contains(&g.index(6, 5)),
            "{finite:?}"
        );
        assert!(finite.iter().all(|&i| moved[i] == -0.5));
        // A bilinear move of the same field would smear -inf over the cells around it.
        let v = values_to_truth(&g, &[1.0; 121], [0.05, 0.05]);
        assert!(v.iter().all(|&x| (x - 1.0).abs() < 1e-6));
    }
}
