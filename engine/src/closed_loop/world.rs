//! What a closed loop acts on: a [`World`] it can scan and fire shots into.
//!
//! The loop ([`crate::closed_loop::run`]) is written once. Two kinds of world implement
//! this trait:
//! - [`crate::closed_loop::plant_world::PlantWorld`]: the simulated plant, scanned directly (speckle,
//!   repositioning) or through a simulated OCT C-scan;
//! - the rig (`rats_hardware::closed_loop::RigWorld`): the executor driving the lab's
//!   devices, or their simulated twins over sockets and a pty.

use crate::error::{EngineError, Result};
use crate::model::heightfield::{Grid, Heightfield};
use crate::model::shot::Shot;
use crate::plant::{Delivery, Plant};
use crate::see::oct::{self, Resample, SegmentParams, SurfaceExtraction, Volume};
use glam::DAffine3;

/// Something a closed loop can scan and cut.
pub trait World {
    /// The world's error; engine errors (planning, segmentation) convert into it.
    type Error: From<EngineError>;

    /// Scans the tissue onto the planner's `grid` (tissue frame).
    fn scan(&mut self, grid: &Grid) -> Result<Scan, Self::Error>;

    /// Fires shot number `index` (counting the loop's shots from 0). Returns what reached
    /// the tissue when the world knows it (a simulation), `None` on a real rig.
    fn fire(&mut self, index: usize, shot: &Shot) -> Result<Option<Delivery>, Self::Error>;

    /// The true surface, where the world knows it (simulations); `None` on a real rig.
    /// Used for metrics only, never by the planner.
    fn truth(&self) -> Option<Heightfield>;

    /// The rig's true pointing offset and energy scale, where the world knows them (for the
    /// metrics only). Default: unknown.
    fn rig_truth(&self) -> Option<RigTruth> {
        None
    }

    /// Records a loop event (a rig writes it to its session log). Default: nothing.
    fn note(&mut self, _event: &LoopEvent) -> Result<(), Self::Error> {
        Ok(())
    }
}

/// What a simulated world knows of its rig, for comparison with the loop's estimates.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct RigTruth {
    /// The session's pointing offset (mm): where a beam aimed at p lands, less p, before
    /// the per-shot jitter.
    pub offset_mm: [f64; 2],
    /// The mean of delivered over nominal energy of the shots fired so far.
    pub energy_scale: f64,
}

impl RigTruth {
    /// What the simulated `plant` knows of its rig (both simulated worlds report this).
    pub fn of(plant: &Plant) -> Self {
        RigTruth {
            offset_mm: plant.pointing_offset_mm(),
            energy_scale: plant.energy_scale(),
        }
    }
}

/// What a scan gives the loop.
pub struct Scan {
    /// The tissue surface on the planner's grid (tissue frame, mm).
    pub surface: Heightfield,
    /// Per cell, how far below `surface` the true surface may lie (mm, ≥ 0): the scan's
    /// own error, which the planner must keep between its cuts and the constraint.
    pub below_mm: Vec<f32>,
    /// Per cell: the scan saw no surface there (it lies below the scanned field) and its
    /// height is a fill from the neighbours ([`crate::see::oct::SurfaceExtraction::blind`]).
    pub blind: Vec<bool>,
    /// The OCT volumes behind it, one per field, when the scan came from an OCT: the loop
    /// segments them for the structures it must protect.
    pub oct: Vec<OctScan>,
    /// Per cell: no OCT field covered it (a scan of several fields that do not reach the
    /// whole grid); its height is a fill, and the planner may not cut there.
    pub unseen: Vec<bool>,
    /// What stitching told, when the scan was made of several fields.
    pub stitch: Option<crate::closed_loop::fields::StitchReport>,
}

impl Scan {
    /// A scan of a surface only (no volume) whose cells may lie up to `below_mm` lower.
    pub fn surface(surface: Heightfield, below_mm: f32) -> Self {
        let n = surface.z_mm.len();
        Scan {
            surface,
            below_mm: vec![below_mm.max(0.0); n],
            blind: vec![false; n],
            oct: Vec::new(),
            unseen: vec![false; n],
            stitch: None,
        }
    }

    /// A scan from an OCT extraction's surface, lower bound and blind cells (same grid).
    pub fn from_bounds(surface: Heightfield, low: &[f32], blind: Vec<bool>, oct: Vec<OctScan>) -> Self {
        let below_mm = surface.z_mm.iter().zip(low).map(|(z, l)| (z - l).max(0.0)).collect();
        let unseen = vec![false; blind.len()];
        Scan {
            surface,
            below_mm,
            blind,
            oct,
            unseen,
            stitch: None,
        }
    }

    /// The constraint of the structures segmented in every OCT field of this scan, on the
    /// tissue grid `grid` (`-inf` where none; where fields overlap, the highest of their
    /// upper bounds), and the largest of their segmentation allowances (mm); `None` for a
    /// scan without a volume.
    pub fn constraint(&self, grid: &Grid, params: &SegmentParams) -> Result<Option<(Vec<f32>, f64)>> {
        let mut out: Option<(Vec<f32>, f64)> = None;
        for o in &self.oct {
            let (c, a) = o.constraint(grid, params)?;
            out = Some(match out {
                None => (c, a),
                Some((b, ab)) => (b.iter().zip(&c).map(|(x, y)| x.max(*y)).collect(), ab.max(a)),
            });
        }
        Ok(out)
    }
}

/// An OCT volume and its surface extraction, on the volume's own lateral grid.
pub struct OctScan {
    /// The volume.
    pub volume: Volume,
    /// The surface extracted from it, on `grid`.
    pub extraction: SurfaceExtraction,
    /// The lateral grid of `extraction`.
    pub grid: Grid,
    /// Where the volume's frame sits over the tissue; `None` when the volume is already
    /// labelled in the tissue frame and `grid` is the planner's grid.
    pub oct_from_tissue: Option<DAffine3>,
}

impl OctScan {
    /// The constraint of the structures segmented in this scan, on the tissue grid `grid`
    /// (`-inf` where none), and the allowance for the segmentation's own error it includes
    /// (`3 σ_top`, mm; `oct::Segmentation::allowance_mm`).
    pub fn constraint(&self, grid: &Grid, params: &SegmentParams) -> Result<(Vec<f32>, f64)> {
        let seg = oct::segment_structures(&self.volume, &self.extraction, &self.grid, params)?;
        let c = match &self.oct_from_tissue {
            None => seg.constraint,
            // -inf outside the field: another field of the scan covers those cells, or
            // none does and the planner keeps off them (`Scan::unseen`).
            Some(t) => oct::field_in_tissue_or(
                &self.grid,
                &seg.constraint,
                t,
                grid,
                Resample::Highest,
                f32::NEG_INFINITY,
                "segmented constraint",
            )?,
        };
        Ok((c, seg.allowance_mm))
    }
}

/// Events of the loop a world may record.
#[derive(Clone, Debug, PartialEq)]
pub enum LoopEvent {
    /// A tree was planned.
    Planned {
        /// Trees planned so far (this one included).
        replan: usize,
        /// Shots on its best path.
        shots: usize,
        /// The undercut the planner believed before it (%).
        belief_uc_pct: f64,
        /// The share of its candidates the robust check accepted ([`crate::plan::Plan::accepted_share`]).
        accepted_share: f64,
    },
    /// The constraint the planner respects was (re)computed.
    Constraint {
        /// Cells with a finite constraint.
        protected_cells: usize,
        /// Where it came from: `declared structures on the first scan` or `segmented first
        /// scan`.
        source: &'static str,
    },
}

impl LoopEvent {
    /// The event as a JSON object (for session logs).
    pub fn to_json(&self) -> serde_json::Value {
        match self {
            LoopEvent::Planned {
                replan,
                shots,
                belief_uc_pct,
                accepted_share,
            } => {
                serde_json::json!({"kind": "plan", "replan": replan, "shots": shots, "belief_uc_pct": belief_uc_pct, "accepted_share": accepted_share})
            }
            LoopEvent::Constraint {
                protected_cells,
                source,
            } => serde_json::json!({"kind": "constraint", "protected_cells": protected_cells, "source": source}),
        }
    }
}
