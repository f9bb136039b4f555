//! The simulated world of `rats run`: the plant ([`crate::plant::Plant`]) and how the loop
//! sees it, and the simulated OCT that both simulated worlds scan with ([`SimOct`]: this
//! one and the simulated rig of `rats-hardware`).
//!
//! Scans (`[scan] source`):
//! - `plant`: the plant's surface with speckle and repositioning error ([`Plant::scan`]);
//! - `oct`: a simulated OCT C-scan of the plant's surface and the true structures
//!   ([`crate::see::oct::SimScanner`]), repositioned by the plant's repositioning error and
//!   labelled as if it had not been, then extracted; the loop segments the first one.

use crate::closed_loop::world::{OctScan, RigTruth, Scan, World};
use crate::error::{EngineError, Result};
use crate::model::heightfield::{Grid, Heightfield};
use crate::model::scene::Structure;
use crate::model::shot::Shot;
use crate::plant::{Delivery, Plant, PlantParams};
use crate::rng::derive_seed;
use crate::scenario::{ScanSource, Scenario};
use crate::see::oct::{self, ExtractParams, ScannerParams, SimScanner};

/// The plant of a run with `seed` on the initial surface `z0`, with `params`, seeded as
/// every simulated world of that run seeds it.
pub fn run_plant(sc: &Scenario, z0: &Heightfield, params: &PlantParams, seed: u64) -> Plant {
    Plant::new(z0.clone(), params.clone(), sc.laser(), derive_seed(seed, "plant", 0))
}

/// The simulated OCT of a run, one model for every simulated world: it images the
/// plant's true surface and the scenario's true structures; each scan lands off by the
/// plant's repositioning draw ([`Plant::next_scan_offset`]) and is labelled as if it had
/// not; its speckle is `[scan] speckle_looks`, seeded per scan; its surface is extracted
/// with `[scan] extract_lateral_smooth` and `extract_median_radius`. A world adds only its
/// geometry (this crate's: a field over the scenario grid; the simulated rig's: the field
/// its rig.toml describes, seen from the arm's actual pose).
#[derive(Clone, Debug)]
pub struct SimOct {
    /// The true subsurface structures (tissue frame).
    pub structures: Vec<Structure>,
    /// Speckle looks (`ScannerParams::speckle_looks`).
    pub speckle_looks: f64,
    /// How the loop extracts a surface from a scan.
    pub extract: ExtractParams,
    seed: u64,
}

/// One scan's draws: its index on the plant's clock, where the probe landed, and the seed
/// of its speckle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScanDraw {
    /// The scan's index (the plant counts every scan).
    pub index: u64,
    /// The probe's lateral landing error (mm, tissue frame): nominal `(x, y)` images the
    /// tissue at `(x + dx, y + dy)`.
    pub offset_mm: [f64; 2],
    /// Seed of the scan's speckle.
    pub speckle_seed: u64,
}

impl SimOct {
    /// The simulated OCT of a run of `sc` with `seed` on the initial surface `z0`.
    pub fn new(sc: &Scenario, z0: &Heightfield, seed: u64) -> Result<Self> {
        let s = &sc.file.scan;
        Ok(SimOct {
            structures: sc.structures(z0)?,
            speckle_looks: s.speckle_looks,
            extract: ExtractParams::with_filters(s.extract_lateral_smooth, s.extract_median_radius),
            seed,
        })
    }

    /// Counts a scan on `plant`'s clock and draws where it lands and its speckle.
    pub fn next_scan(&self, plant: &mut Plant) -> ScanDraw {
        let (index, offset_mm) = plant.next_scan_offset();
        ScanDraw {
            index,
            offset_mm,
            speckle_seed: derive_seed(self.seed, "oct-scan", index),
        }
    }
}

/// The plant and its scanner.
pub struct PlantWorld {
    /// The simulated tissue and rig.
    pub plant: Plant,
    oct: Option<(SimOct, SimScanner)>,
}

impl PlantWorld {
    /// The world of a run with `seed` on the initial surface `z0`: the plant with
    /// `plant_params` ([`run_plant`]) and the scenario's scanner.
    pub fn new(sc: &Scenario, z0: &Heightfield, plant_params: &PlantParams, seed: u64) -> Result<Self> {
        let plant = run_plant(sc, z0, plant_params, seed);
        let s = &sc.file.scan;
        let oct = if s.source == ScanSource::Oct {
            let model = SimOct::new(sc, z0, seed)?;
            // The field's top 0.3 mm above the highest initial surface (cuts only go down).
            let z_top = z0.min_max().1 as f64 + 0.3;
            let mut p = ScannerParams::covering(&z0.grid, s.ascans_per_cell, 0.0, z_top, s.depth_mm);
            p.speckle_looks = model.speckle_looks;
            Some((model, SimScanner::new(p)))
        } else {
            None
        };
        Ok(PlantWorld { plant, oct })
    }
}

impl World for PlantWorld {
    type Error = EngineError;

    fn scan(&mut self, grid: &Grid) -> Result<Scan> {
        let Some((model, scanner)) = &self.oct else {
            // The plant's scan: speckle of sd `speckle_sd_mm` per cell, so 3 sd of margin.
            let below = 3.0 * self.plant.params().speckle_sd_mm as f32;
            return Ok(Scan::surface(self.plant.scan(), below));
        };
        // The probe lands off by the draw; the volume is labelled as if it had not.
        let draw = model.next_scan(&mut self.plant);
        let mut scanner = scanner.clone();
        let nominal = scanner.params.origin_mm();
        scanner.params.center_mm[0] += draw.offset_mm[0];
        scanner.params.center_mm[1] += draw.offset_mm[1];
        let mut volume = scanner.scan(&self.plant.surface, &model.structures, draw.speckle_seed);
        volume.origin_mm = nominal;
        let extraction = oct::extract_surface_with(&volume, grid, &model.extract, "simulated OCT scan")?;
        let (surface, low) = (extraction.surface.clone(), extraction.surface_low.z_mm.clone());
        let blind = extraction.blind.clone();
        let oct = OctScan {
            volume,
            extraction,
            grid: *grid,
            oct_from_tissue: None,
        };
        Ok(Scan::from_bounds(surface, &low, blind, vec![oct]))
    }

    fn fire(&mut self, _index: usize, shot: &Shot) -> Result<Option<Delivery>> {
        self.plant.fire(shot).map(Some)
    }

    fn truth(&self) -> Option<Heightfield> {
        Some(self.plant.surface.clone())
    }

    fn rig_truth(&self) -> Option<RigTruth> {
        Some(RigTruth::of(&self.plant))
    }
}
