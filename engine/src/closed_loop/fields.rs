//! A scan of several OCT fields: each field's surface on the planner's grid (NaN outside
//! it), stitched into one [`Scan`] ([`crate::see::stitch`]: the robot's placements refined
//! by registering the overlaps), each field's volume kept, moved by its refined shift,
//! for segmentation. Cells no field covers are filled from their neighbours and marked
//! [`Scan::unseen`]: the planner keeps off them.

use super::world::{OctScan, Scan};
use crate::error::{EngineError, Result};
use crate::model::heightfield::{Grid, Heightfield};
use crate::see::stitch::{stitch, Stitched};
use glam::{DAffine3, DVec3};
use serde::Serialize;

/// One OCT field of a scan, on the planner's grid.
pub struct FieldScan {
    /// The field's surface (tissue frame, mm; NaN outside the field).
    pub surface: Vec<f32>,
    /// Its lower bound (NaN outside the field).
    pub low: Vec<f32>,
    /// Its blind cells (false outside the field).
    pub blind: Vec<bool>,
    /// Its volume.
    pub oct: OctScan,
}

/// What stitching told about a scan of several fields.
#[derive(Clone, Debug, PartialEq)]
pub struct StitchReport {
    /// Fields stitched.
    pub fields: usize,
    /// Per field: lateral shift and height offset applied (mm).
    pub shifts_mm: Vec<[f64; 3]>,
    /// RMS height difference where fields overlap, before and after the registration (mm).
    pub overlap_rms_mm: [f64; 2],
    /// Cells seen by two fields or more.
    pub overlap_cells: usize,
    /// Cells no field saw.
    pub unseen_cells: usize,
    /// Per cell: how many fields saw it.
    pub coverage: Vec<u8>,
}

/// Stitches `fields` on `grid` into one scan; `prior_mm` is the sd of the robot's
/// placement of each field (the OCT's repositioning error), `height_sd_mm` the sd of a
/// scan's height noise.
pub fn stitch_fields(grid: &Grid, fields: Vec<FieldScan>, prior_mm: f64, height_sd_mm: f64) -> Result<Scan> {
    let n = grid.len();
    if fields
        .iter()
        .any(|f| f.surface.len() != n || f.low.len() != n || f.blind.len() != n)
    {
        return Err(EngineError::GridMismatch(format!(
            "OCT fields: every field must hold {n} cells of the {}×{} grid",
            grid.nx, grid.ny
        )));
    }
    let surfaces: Vec<Vec<f32>> = fields.iter().map(|f| f.surface.clone()).collect();
    let Stitched {
        surface,
        shifts_mm,
        overlap_rms_mm,
        overlap_cells,
    } = stitch(grid, &surfaces, prior_mm, height_sd_mm)?;
    let coverage: Vec<u8> = (0..n)
        .map(|i| fields.iter().filter(|f| f.surface[i].is_finite()).count().min(255) as u8)
        .collect();
    let unseen: Vec<bool> = surface.z_mm.iter().map(|z| !z.is_finite()).collect();
    let unseen_cells = unseen.iter().filter(|u| **u).count();
    if unseen_cells == n {
        return Err(EngineError::OutsideScan(
            "OCT fields: no field covers any cell of the planner's grid".into(),
        ));
    }
    let surface = Heightfield {
        grid: *grid,
        z_mm: fill_from_neighbours(grid, surface.z_mm),
    };
    // Each cell's bound: the widest any field that sees it gives (the shifts are a
    // fraction of a cell; the bound is a depth below that field's own surface).
    let mut below = vec![0f32; n];
    let mut blind = vec![false; n];
    for f in &fields {
        for i in 0..n {
            if f.surface[i].is_finite() {
                below[i] = below[i].max((f.surface[i] - f.low[i]).max(0.0));
                blind[i] |= f.blind[i];
            }
        }
    }
    let low: Vec<f32> = surface.z_mm.iter().zip(&below).map(|(z, b)| z - b).collect();
    // A field that imaged the tissue at x + d labelled it x: its volume sits at
    // `oct_from_tissue · T(d)`, and heights read h low sit h higher.
    let octs: Vec<OctScan> = fields
        .into_iter()
        .zip(&shifts_mm)
        .map(|(f, s)| {
            let mut o = f.oct;
            o.oct_from_tissue = o
                .oct_from_tissue
                .map(|t| t * DAffine3::from_translation(DVec3::new(s[0], s[1], -s[2])));
            o
        })
        .collect();
    let mut scan = Scan::from_bounds(surface, &low, blind, octs);
    scan.unseen = unseen;
    let report = StitchReport {
        fields: shifts_mm.len(),
        shifts_mm,
        overlap_rms_mm,
        overlap_cells,
        unseen_cells,
        coverage,
    };
    scan.stitch = Some(report);
    Ok(scan)
}

/// One stitched scan of a run, as `metrics.json`'s `oct_fields` reports it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FieldsSummary {
    /// Fields stitched.
    pub fields: usize,
    /// RMS height difference between overlapping fields before and after registration (mm).
    pub overlap_rms_mm: [f64; 2],
    /// Cells no field saw.
    pub unseen_cells: usize,
    /// RMS of the stitched surface minus the truth over the seams (the cells two or more
    /// fields saw), when the world knows its truth (mm).
    pub seam_rms_vs_truth_mm: Option<f64>,
    /// The same over the cells one field saw: what the scan's own error is away from the
    /// seams (mm).
    pub interior_rms_vs_truth_mm: Option<f64>,
}

impl FieldsSummary {
    /// The summary of `scan` (`None` unless it was stitched), measured against `truth`
    /// (the world's true surface when the scan was taken) where there is one.
    pub fn of(scan: &Scan, truth: Option<&Heightfield>) -> Option<Self> {
        let r = scan.stitch.as_ref()?;
        let rms = |pick: fn(u8) -> bool| {
            truth.and_then(|t| {
                let d: Vec<f64> = (0..r.coverage.len())
                    .filter(|&i| pick(r.coverage[i]))
                    .map(|i| (scan.surface.z_mm[i] as f64 - t.z_mm[i] as f64).powi(2))
                    .collect();
                (!d.is_empty()).then(|| (d.iter().sum::<f64>() / d.len() as f64).sqrt())
            })
        };
        Some(FieldsSummary {
            fields: r.fields,
            overlap_rms_mm: r.overlap_rms_mm,
            unseen_cells: r.unseen_cells,
            seam_rms_vs_truth_mm: rms(|c| c >= 2),
            interior_rms_vs_truth_mm: rms(|c| c == 1),
        })
    }
}

/// `metrics.json`'s `oct_fields`: null for a run whose scans were one field each;
/// else the fields per scan, the stitched scans, the cells no field saw, and over the
/// scans the RMS against the truth of the seams and of the cells one field saw (first
/// scan, median, largest; null without a truth) and the median RMS between overlapping
/// fields after registration.
pub fn oct_fields_json(s: &[FieldsSummary]) -> serde_json::Value {
    let Some(first) = s.first() else {
        return serde_json::Value::Null;
    };
    let median = |mut v: Vec<f64>| -> Option<f64> {
        v.sort_by(f64::total_cmp);
        (!v.is_empty()).then(|| v[v.len() / 2])
    };
    let over = |pick: fn(&FieldsSummary) -> Option<f64>| {
        let v: Vec<f64> = s.iter().filter_map(pick).collect();
        serde_json::json!({
            "first_scan": pick(first),
            "median": median(v.clone()),
            "max": v.iter().copied().reduce(f64::max),
        })
    };
    serde_json::json!({
        "fields": first.fields,
        "scans": s.len(),
        "unseen_cells": first.unseen_cells,
        "seam_rms_vs_truth_mm": over(|f| f.seam_rms_vs_truth_mm),
        "interior_rms_vs_truth_mm": over(|f| f.interior_rms_vs_truth_mm),
        "overlap_rms_after_mm_median": median(s.iter().map(|f| f.overlap_rms_mm[1]).collect()),
    })
}

/// `z` with every NaN cell given the mean of its finite 4-neighbours, pass after pass
/// (the nearest seen heights spread outwards); at least one cell must be finite.
fn fill_from_neighbours(grid: &Grid, mut z: Vec<f32>) -> Vec<f32> {
    loop {
        let mut next = z.clone();
        let mut left = 0usize;
        for iy in 0..grid.ny {
            for ix in 0..grid.nx {
                let i = grid.index(ix, iy);
                if z[i].is_finite() {
                    continue;
                }
                let (mut s, mut k) = (0.0f32, 0u32);
                let mut take = |jx: usize, jy: usize| {
                    let v = z[grid.index(jx, jy)];
                    if v.is_finite() {
                        s += v;
                        k += 1;
                    }
                };
                if ix > 0 {
                    take(ix - 1, iy);
                }
                if ix + 1 < grid.nx {
                    take(ix + 1, iy);
                }
                if iy > 0 {
                    take(ix, iy - 1);
                }
                if iy + 1 < grid.ny {
                    take(ix, iy + 1);
                }
                if k > 0 {
                    next[i] = s / k as f32;
                } else {
                    left += 1;
                }
            }
        }
        z = next;
        if left == 0 {
            return z;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holes_fill_from_the_nearest_seen_cells() {
        let g = Grid::centered(6, 4, 0.1, [0.0, 0.0]);
        let mut z = vec![f32::NAN; g.len()];
        z[g.index(0, 0)] = 1.0;
        z[g.index(5, 3)] = 3.0;
        let f = fill_from_neighbours(&g, z);
        assert!(f.iter().all(|v| v.is_finite() && (1.0..=3.0).contains(v)), "{f:?}");
        assert_eq!(f[g.index(1, 0)], 1.0);
        assert_eq!(f[g.index(4, 3)], 3.0);
    }
}
