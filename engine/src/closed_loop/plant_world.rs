//! The simulated world of `rats run`: the plant ([`crate::plant::Plant`]) and how the loop
//! sees it.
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
use crate::rng::{derive_seed, rng_for};
use crate::scenario::{ScanSource, Scenario};
use crate::see::oct::{self, ExtractParams, ScannerParams, SimScanner};
use rand::Rng as _;

/// The plant and its scanner.
pub struct PlantWorld {
    /// The simulated tissue and rig.
    pub plant: Plant,
    oct: Option<SimOct>,
}

/// The simulated OCT of `[scan] source = "oct"`.
struct SimOct {
    scanner: SimScanner,
    extract: ExtractParams,
    structures: Vec<Structure>,
    reposition_mm: [f64; 2],
    seed: u64,
}

impl PlantWorld {
    /// The world of a run with `seed` on the initial surface `z0`: the plant with
    /// `plant_params`, seeded as every run seeds it, and the scenario's scanner.
    pub fn new(sc: &Scenario, z0: &Heightfield, plant_params: &PlantParams, seed: u64) -> Result<Self> {
        let plant = Plant::new(
            z0.clone(),
            plant_params.clone(),
            sc.laser(),
            derive_seed(seed, "plant", 0),
        );
        let s = &sc.file.scan;
        let oct = if s.source == ScanSource::Oct {
            // The field's top 0.3 mm above the highest initial surface (cuts only go down).
            let z_top = z0.min_max().1 as f64 + 0.3;
            let mut p = ScannerParams::covering(&z0.grid, s.ascans_per_cell, 0.0, z_top, s.depth_mm);
            p.speckle_looks = s.speckle_looks;
            Some(SimOct {
                scanner: SimScanner::new(p),
                extract: ExtractParams {
                    lateral_smooth: s.extract_lateral_smooth,
                    median_radius: s.extract_median_radius,
                    ..ExtractParams::default()
                },
                structures: sc.structures(z0)?,
                reposition_mm: plant_params.effective().reposition_mm,
                seed,
            })
        } else {
            None
        };
        Ok(PlantWorld { plant, oct })
    }
}

impl World for PlantWorld {
    type Error = EngineError;

    fn scan(&mut self, grid: &Grid) -> Result<Scan> {
        let Some(o) = &self.oct else {
            // The plant's scan: speckle of sd `speckle_sd_mm` per cell, so 3 sd of margin.
            let below = 3.0 * self.plant.params().speckle_sd_mm as f32;
            return Ok(Scan::surface(self.plant.scan(), below));
        };
        // Repositioning: the probe lands off by a random lateral vector; the volume is
        // labelled as if it had not. Keyed by the scan's index, like the plant's own scans.
        let k = self.plant.next_scan();
        let mut rng = rng_for(o.seed, "oct-reposition", k);
        let [m, sd] = o.reposition_mm;
        let mag = if m > 0.0 || sd > 0.0 {
            (m + sd * rng.sample::<f64, _>(rand_distr::StandardNormal)).max(0.0)
        } else {
            0.0
        };
        let a = rng.random::<f64>() * std::f64::consts::TAU;
        let mut scanner = o.scanner.clone();
        let nominal = scanner.params.origin_mm();
        scanner.params.center_mm[0] += mag * a.cos();
        scanner.params.center_mm[1] += mag * a.sin();
        let mut volume = scanner.scan(&self.plant.surface, &o.structures, derive_seed(o.seed, "oct-scan", k));
        volume.origin_mm = nominal;
        let extraction = oct::extract_surface_with(&volume, grid, &o.extract, "simulated OCT scan")?;
        let (surface, low) = (extraction.surface.clone(), extraction.surface_low.z_mm.clone());
        let blind = extraction.blind.clone();
        let oct = OctScan {
            volume,
            extraction,
            grid: *grid,
            oct_from_tissue: None,
        };
        Ok(Scan::from_bounds(surface, &low, blind, Some(oct)))
    }

    fn fire(&mut self, _index: usize, shot: &Shot) -> Result<Option<Delivery>> {
        self.plant.fire(shot).map(Some)
    }

    fn truth(&self) -> Option<Heightfield> {
        Some(self.plant.surface.clone())
    }

    fn rig_truth(&self) -> Option<RigTruth> {
        Some(RigTruth {
            offset_mm: self.plant.pointing_offset_mm(),
            energy_scale: self.plant.energy_scale(),
        })
    }
}
