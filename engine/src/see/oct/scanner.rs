//! A simulated OCT scanner (SPEC §7): renders a C-scan of a heightfield and the subsurface
//! solids beneath it, so the whole loop (scan → surface → plan → cut) runs without hardware.
//!
//! Rendering model, per A-scan at lateral `(x, y)` (written down because the SPEC leaves
//! it open):
//! - the tissue surface `h = surface(x, y)` (bilinear, clamped at the grid's edge);
//! - above it, air: the noise floor `background`;
//! - below it, tissue backscatter `tissue_reflectivity · exp(-2 μ d)` at depth `d`
//!   (round trip, `μ = attenuation_per_mm`), so the signal sinks into the noise floor at
//!   the 2–4 mm penetration the paper reports;
//! - a subsurface solid (parry3d ray cast straight down, [`Structure::top_mm`]) is an
//!   opaque reflector like the paper's steel ball bearing: a bright shell of
//!   `structure_shell_mm` at its top, `structure_reflectivity · exp(-2 μ d)`, and a shadow
//!   (noise floor only) beneath;
//! - voxels straddling an interface get the covered fraction of the signal (partial volume),
//!   so interfaces are encoded below a pixel;
//! - fully developed speckle: every voxel's mean intensity is multiplied by an independent
//!   unit-mean exponential variate (a Gamma(L, 1/L) variate for `speckle_looks = L > 1`;
//!   `0` turns speckle off).
//!
//! Each B-scan draws from its own stream `rng_for(seed, "oct-scan", iy)`, so a scan does not
//! depend on the number of threads.

use crate::model::heightfield::{Grid, Heightfield};
use crate::model::scene::Structure;
use crate::rng::rng_for;
use crate::see::geometry::OctSpacing;
use crate::see::oct::volume::Volume;
use rand_distr::{Distribution, Exp1, Gamma};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Scanner geometry and tissue optics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScannerParams {
    /// A-scans per B-scan (x).
    pub nx: usize,
    /// B-scans (y).
    pub ny: usize,
    /// Depth pixels per A-scan.
    pub nz: usize,
    /// Voxel spacing (mm).
    pub spacing: OctSpacing,
    /// Lateral centre of the field in the tissue frame (mm).
    pub center_mm: [f64; 2],
    /// Height of depth pixel 0 in the tissue frame (mm).
    pub z_top_mm: f64,
    /// Attenuation coefficient μ (1/mm); intensity falls as `exp(-2 μ depth)`.
    pub attenuation_per_mm: f64,
    /// Mean intensity just below the tissue surface.
    pub tissue_reflectivity: f64,
    /// Mean intensity of a structure's top shell (before attenuation by the tissue above).
    pub structure_reflectivity: f64,
    /// Thickness of a structure's bright top shell (mm).
    pub structure_shell_mm: f64,
    /// Mean intensity of the noise floor.
    pub background: f64,
    /// Speckle looks L (1 = fully developed speckle; 0 = no speckle).
    pub speckle_looks: f64,
}

impl Default for ScannerParams {
    /// The paper's C-scan: 512 A-scans × 256 B-scans × 523 depth pixels at
    /// 14 µm × 28 µm × 14.59 µm (7.168 × 7.168 × 7.63 mm), the surface 1 mm below the top.
    fn default() -> Self {
        ScannerParams {
            nx: 512,
            ny: 256,
            nz: 523,
            spacing: OctSpacing::default(),
            center_mm: [0.0, 0.0],
            z_top_mm: 1.0,
            attenuation_per_mm: 0.5,
            tissue_reflectivity: 120.0,
            structure_reflectivity: 400.0,
            structure_shell_mm: 0.05,
            background: 8.0,
            speckle_looks: 1.0,
        }
    }
}

impl ScannerParams {
    /// A geometry covering `grid` (plus `pad_mm` each side) with `ascans_per_cell` A-scans
    /// per grid cell along x and y, the paper's axial pixel, and `depth_mm` of depth from
    /// `z_top_mm` down: the coarser, faster scan the closed-loop simulation uses.
    pub fn covering(grid: &Grid, ascans_per_cell: usize, pad_mm: f64, z_top_mm: f64, depth_mm: f64) -> Self {
        let k = ascans_per_cell.max(1);
        let pitch = grid.spacing_mm / k as f64;
        let span = |n: usize| (n as f64 - 1.0) * grid.spacing_mm + 2.0 * pad_mm;
        let [x0, y0, x1, y1] = grid.bounds_mm();
        let d = OctSpacing::default();
        ScannerParams {
            nx: (span(grid.nx) / pitch).round() as usize + 1,
            ny: (span(grid.ny) / pitch).round() as usize + 1,
            nz: (depth_mm / d.z_mm).ceil().max(2.0) as usize,
            spacing: OctSpacing {
                x_mm: pitch,
                y_mm: pitch,
                z_mm: d.z_mm,
            },
            center_mm: [0.5 * (x0 + x1), 0.5 * (y0 + y1)],
            z_top_mm,
            ..Default::default()
        }
    }

    /// Position of voxel (0, 0, 0) of the volumes this scanner renders.
    pub fn origin_mm(&self) -> [f64; 3] {
        [
            self.center_mm[0] - 0.5 * (self.nx as f64 - 1.0) * self.spacing.x_mm,
            self.center_mm[1] - 0.5 * (self.ny as f64 - 1.0) * self.spacing.y_mm,
            self.z_top_mm,
        ]
    }

    /// Checks the fields; the error is `(field, value, reason)`.
    pub fn validate(&self) -> Result<(), (String, String, String)> {
        let err = |f: &str, v: String, r: &str| Err((f.to_string(), v, r.to_string()));
        for (f, n) in [("nx", self.nx), ("ny", self.ny), ("nz", self.nz)] {
            if !(2..=4096).contains(&n) {
                return err(f, n.to_string(), "must be in [2, 4096]");
            }
        }
        if self.nx * self.ny * self.nz > 400_000_000 {
            return err(
                "nx·ny·nz",
                (self.nx * self.ny * self.nz).to_string(),
                "volume too large (> 4e8 voxels)",
            );
        }
        for (f, v) in [
            ("spacing.x_mm", self.spacing.x_mm),
            ("spacing.y_mm", self.spacing.y_mm),
            ("spacing.z_mm", self.spacing.z_mm),
        ] {
            if !(v.is_finite() && v > 0.0 && v < 10.0) {
                return err(f, v.to_string(), "must be in (0, 10) mm");
            }
        }
        for (f, v) in [
            ("attenuation_per_mm", self.attenuation_per_mm),
            ("tissue_reflectivity", self.tissue_reflectivity),
            ("structure_reflectivity", self.structure_reflectivity),
            ("structure_shell_mm", self.structure_shell_mm),
            ("background", self.background),
            ("speckle_looks", self.speckle_looks),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return err(f, v.to_string(), "must be finite and >= 0");
            }
        }
        if !(self.z_top_mm.is_finite() && self.center_mm.iter().all(|v| v.is_finite())) {
            return err("z_top_mm", self.z_top_mm.to_string(), "geometry must be finite");
        }
        Ok(())
    }
}

/// A seeded simulated OCT scanner.
#[derive(Clone, Debug)]
pub struct SimScanner {
    /// Geometry and optics.
    pub params: ScannerParams,
}

impl SimScanner {
    /// A scanner with the given parameters.
    pub fn new(params: ScannerParams) -> Self {
        SimScanner { params }
    }

    /// Renders a C-scan of `surface` with `structures` beneath it; the volume is placed in
    /// the tissue frame ([`ScannerParams::origin_mm`]).
    pub fn scan(&self, surface: &Heightfield, structures: &[Structure], seed: u64) -> Volume {
        let p = &self.params;
        let mut vol = Volume::zeros(p.nx, p.ny, p.nz, p.spacing, p.origin_mm());
        let (nx, nz) = (p.nx, p.nz);
        let sz = p.spacing.z_mm;
        let z_from = structures.iter().map(Structure::z_max_mm).fold(p.z_top_mm, f64::max) + 1.0;
        let mu2 = 2.0 * p.attenuation_per_mm;
        let gamma = (p.speckle_looks > 1.0)
            .then(|| Gamma::new(p.speckle_looks, 1.0 / p.speckle_looks).ok())
            .flatten();
        let vol_ref = &vol;
        let slabs: Vec<Vec<f32>> = (0..p.ny)
            .into_par_iter()
            .map(|iy| {
                let mut rng = rng_for(seed, "oct-scan", iy as u64);
                let mut out = vec![0.0f32; nz * nx];
                let y = vol_ref.y_mm(iy);
                for ix in 0..nx {
                    let x = vol_ref.x_mm(ix);
                    let h = surface.sample(x, y) as f64;
                    let top = structures
                        .iter()
                        .filter_map(|s| s.top_mm(x, y, z_from))
                        .fold(f64::NEG_INFINITY, f64::max);
                    for iz in 0..nz {
                        let zc = vol_ref.z_mm(iz as f64);
                        let (z_hi, z_lo) = (zc + 0.5 * sz, zc - 0.5 * sz);
                        // Fraction of the voxel inside [a, b] (heights, a < b).
                        let cover = |a: f64, b: f64| ((b.min(z_hi) - a.max(z_lo)) / sz).clamp(0.0, 1.0);
                        let depth = (h - zc).max(0.0);
                        let att = (-mu2 * depth).exp();
                        let mut mean = p.background;
                        if top.is_finite() && top < h {
                            let shell_lo = top - p.structure_shell_mm;
                            mean += att * p.tissue_reflectivity * cover(top, h);
                            mean += att * p.structure_reflectivity * cover(shell_lo, top);
                        } else {
                            mean += att * p.tissue_reflectivity * cover(f64::NEG_INFINITY, h);
                        }
                        let s = if p.speckle_looks <= 0.0 {
                            1.0
                        } else if let Some(g) = &gamma {
                            g.sample(&mut rng)
                        } else {
                            Exp1.sample(&mut rng)
                        };
                        out[iz * nx + ix] = (mean * s) as f32;
                    }
                }
                out
            })
            .collect();
        for (iy, s) in slabs.into_iter().enumerate() {
            let start = iy * nz * nx;
            vol.data[start..start + nz * nx].copy_from_slice(&s);
        }
        vol
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> ScannerParams {
        ScannerParams {
            nx: 40,
            ny: 30,
            nz: 120,
            spacing: OctSpacing {
                x_mm: 0.05,
                y_mm: 0.05,
                z_mm: 0.01459,
            },
            z_top_mm: 0.5,
            ..Default::default()
        }
    }

    #[test]
    fn scan_is_seeded_and_shows_surface_attenuation_and_shadow() {
        let g = Grid::centered(30, 30, 0.1, [0.0, 0.0]);
        let hf = Heightfield::flat(g, 0.0);
        let ball = Structure::Sphere {
            center_mm: [0.0, 0.0, -1.2],
            radius_mm: 0.6,
        };
        let sc = SimScanner::new(small());
        let a = sc.scan(&hf, std::slice::from_ref(&ball), 7);
        assert_eq!(a, sc.scan(&hf, std::slice::from_ref(&ball), 7));
        assert_ne!(a, sc.scan(&hf, std::slice::from_ref(&ball), 8));
        let noiseless = SimScanner::new(ScannerParams {
            speckle_looks: 0.0,
            ..small()
        })
        .scan(&hf, &[ball], 1);
        let iz_of = |z: f64| ((0.5 - z) / 0.01459).round() as usize;
        let (ix0, iy0) = (0, 0); // far from the ball
        let (ixc, iyc) = (20, 15); // x = 0.025, y = 0.025: over the ball
        assert!(
            (noiseless.at(ix0, iy0, iz_of(0.3)) - 8.0).abs() < 1e-4,
            "air is the noise floor"
        );
        let just_below = noiseless.at(ix0, iy0, iz_of(-0.05));
        let deeper = noiseless.at(ix0, iy0, iz_of(-0.55));
        assert!(
            just_below > 100.0 && deeper < 0.65 * just_below,
            "{just_below} {deeper}"
        );
        let shell = noiseless.at(ixc, iyc, iz_of(-0.62));
        assert!(shell > 2.0 * deeper, "bright shell {shell}");
        assert!(
            (noiseless.at(ixc, iyc, iz_of(-0.9)) - 8.0).abs() < 1e-3,
            "shadow below the ball"
        );
        // Speckle: unit-mean exponential, so the mean over air voxels is the floor.
        let air: Vec<f32> = (0..a.ny)
            .flat_map(|iy| (0..a.nx).map(move |ix| (ix, iy)))
            .map(|(ix, iy)| a.at(ix, iy, 2))
            .collect();
        let m = air.iter().sum::<f32>() / air.len() as f32;
        assert!((m - 8.0).abs() < 0.8, "{m}");
    }
}
