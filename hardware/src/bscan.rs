//! B-scans through the engine's OCT module (`rats_engine::see::oct`): the simulated scanner
//! renders a volume in the OCT frame, the vendor-style B-scan folder is written and read
//! back, and the extracted surface is carried from the OCT frame into the tissue frame.
//!
//! OCT frame (`rats_engine::rig`): A-scan `ix` of B-scan `iy` at
//! `x = (ix − (nx−1)/2)·dx`, `y = (iy − (ny−1)/2)·dy`, depth pixel 0 at `z = 0`, z up.

use crate::error::{HwError, Result};
use glam::DAffine3;
use rats_engine::closed_loop::fields::FieldScan;
use rats_engine::closed_loop::world::{OctScan, Scan};
use rats_engine::model::heightfield::{Grid, Heightfield};
use rats_engine::model::scene::Structure;
use rats_engine::see::geometry::OctSpacing;
use rats_engine::see::oct::{
    extract_surface_with, field_in_tissue, field_in_tissue_or, ExtractParams, LoadOptions, Resample, ScannerParams,
    SimScanner, Volume,
};
use std::path::Path;

/// The lateral grid of a volume's A-scans in the OCT frame (spacing: the finer of the
/// two lateral spacings, covering the field).
pub fn oct_grid(nx: usize, ny: usize, spacing: &OctSpacing) -> Grid {
    let s = spacing.x_mm.min(spacing.y_mm);
    let w = (nx as f64 - 1.0) * spacing.x_mm;
    let h = (ny as f64 - 1.0) * spacing.y_mm;
    Grid::centered(
        (w / s).round() as usize + 1,
        (h / s).round() as usize + 1,
        s,
        [0.0, 0.0],
    )
}

/// The simulated scanner of a volume of `nx × ny × nz` voxels of `spacing` in the OCT
/// frame (field centred on the axis, depth pixel 0 at z = 0), with the default speckle.
pub fn oct_scanner(nx: usize, ny: usize, nz: usize, spacing: OctSpacing) -> ScannerParams {
    ScannerParams {
        nx,
        ny,
        nz,
        spacing,
        center_mm: [0.0, 0.0],
        z_top_mm: 0.0,
        ..ScannerParams::default()
    }
}

/// Renders a C-scan of a surface given in the OCT frame (`surface_z(x, y)`, mm) and of
/// `structures` (OCT frame) with the engine's simulated scanner of `params`
/// ([`oct_scanner`]: depth attenuation, speckle, bright-topped structures with their
/// shadow), seeded.
pub fn render(
    params: ScannerParams,
    surface_z: &dyn Fn(f64, f64) -> f64,
    structures: &[Structure],
    seed: u64,
) -> Volume {
    let grid = oct_grid(params.nx, params.ny, &params.spacing);
    let hf = Heightfield::from_fn(grid, |x, y| surface_z(x, y) as f32);
    SimScanner::new(params).scan(&hf, structures, seed)
}

/// Loads a saved B-scan folder with the rig's spacing and the OCT frame's origin (what
/// the vendor software leaves: images only, no sidecar).
pub fn load(dir: &Path, spacing: OctSpacing) -> Result<Volume> {
    let v = Volume::load_with(
        dir,
        &LoadOptions {
            spacing: Some(spacing),
            origin_mm: None,
        },
    )?;
    let want = Volume::centered_origin(v.nx, v.ny, &spacing);
    if v.origin_mm != want {
        return Err(HwError::InvalidFile {
            path: dir.display().to_string(),
            field: "origin_mm".into(),
            value: format!("{:?}", v.origin_mm),
            reason: format!("a sidecar moved the volume off the OCT frame's origin {want:?}"),
        });
    }
    Ok(v)
}

/// A scan as the closed loop takes it: the surface of `vol` (OCT frame) on the tissue
/// grid, and the volume with its extraction for segmentation. The surface is extracted on
/// the A-scan grid, then carried into the tissue frame through `oct_from_tissue`
/// ([`rats_engine::see::oct::field_in_tissue`]); cells outside the scanned field are errors (a
/// scan with holes must not be planned on silently).
pub fn scan_in_tissue(vol: Volume, oct_from_tissue: &DAffine3, grid: &Grid, p: &ExtractParams) -> Result<Scan> {
    let f = field_on_grid(vol, oct_from_tissue, grid, p, false)?;
    Ok(Scan::from_bounds(
        Heightfield {
            grid: *grid,
            z_mm: f.surface,
        },
        &f.low,
        f.blind,
        vec![f.oct],
    ))
}

/// One field of a scan of several ([`rats_engine::closed_loop::fields::stitch_fields`]):
/// as [`scan_in_tissue`], but cells outside the field are NaN (surface, bound) and not
/// blind.
pub fn field_in_tissue_grid(
    vol: Volume,
    oct_from_tissue: &DAffine3,
    grid: &Grid,
    p: &ExtractParams,
) -> Result<FieldScan> {
    field_on_grid(vol, oct_from_tissue, grid, p, true)
}

fn field_on_grid(
    vol: Volume,
    oct_from_tissue: &DAffine3,
    grid: &Grid,
    p: &ExtractParams,
    partial: bool,
) -> Result<FieldScan> {
    let og = oct_grid(vol.nx, vol.ny, &vol.spacing);
    let extraction = extract_surface_with(&vol, &og, p, "OCT scan")?;
    let carry = |field: &[f32], how: Resample, outside: f32| {
        if partial {
            field_in_tissue_or(&og, field, oct_from_tissue, grid, how, outside, "OCT scan")
        } else {
            field_in_tissue(&og, field, oct_from_tissue, grid, how, "OCT scan")
        }
    };
    let surface = carry(&extraction.surface.z_mm, Resample::Bilinear, f32::NAN)?;
    let low = carry(&extraction.surface_low.z_mm, Resample::Lowest, f32::NAN)?;
    // Blind cells as -inf (which the frame change keeps) so that the lowest of the four
    // samples finds any blind A-scan cell a tissue cell lies among; outside the field, seen.
    let unseen: Vec<f32> = extraction
        .blind
        .iter()
        .map(|&b| if b { f32::NEG_INFINITY } else { 0.0 })
        .collect();
    let blind = carry(&unseen, Resample::Lowest, 0.0)?
        .iter()
        .map(|v| !v.is_finite())
        .collect();
    let oct = OctScan {
        volume: vol,
        extraction,
        grid: og,
        oct_from_tissue: Some(*oct_from_tissue),
    };
    Ok(FieldScan {
        surface,
        low,
        blind,
        oct,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    #[test]
    fn render_save_load_extract_recovers_the_surface_in_the_tissue_frame() {
        let sp = OctSpacing {
            x_mm: 0.1,
            y_mm: 0.1,
            z_mm: 0.01459,
        };
        let (nx, ny, nz) = (31, 21, 200);
        // Tissue frame: the OCT's field centre over (1, -0.5), the surface 1 mm down.
        let oct_from_tissue = DAffine3::from_translation(DVec3::new(-1.0, 0.5, -1.0));
        let truth = |x: f64, y: f64| 0.2 * (x * 1.3).sin() - 0.1 * y;
        let f = |x: f64, y: f64| {
            let t = oct_from_tissue.inverse().transform_point3(DVec3::new(x, y, 0.0));
            truth(t.x, t.y) - 1.0
        };
        let v = render(oct_scanner(nx, ny, nz, sp), &f, &[], 7);
        let dir = std::env::temp_dir().join(format!("rats-bscan-{}", std::process::id()));
        v.save_bscans(&dir, "scan").unwrap();
        std::fs::remove_file(dir.join("volume.toml")).unwrap();
        let back = load(&dir, sp).unwrap();
        assert_eq!((back.nx, back.ny, back.nz), (nx, ny, nz));
        let g = Grid::centered(20, 14, 0.1, [1.0, -0.5]);
        let hf = scan_in_tissue(back.clone(), &oct_from_tissue, &g, &ExtractParams::default())
            .unwrap()
            .surface;
        let rms = (hf
            .z_mm
            .iter()
            .enumerate()
            .map(|(i, z)| {
                let (x, y) = (g.x_mm(i % g.nx), g.y_mm(i / g.nx));
                (*z as f64 - truth(x, y)).powi(2)
            })
            .sum::<f64>()
            / g.len() as f64)
            .sqrt();
        assert!(rms < 0.03, "rms {rms}");
        let far = Grid::centered(20, 14, 0.1, [9.0, 0.0]);
        assert!(scan_in_tissue(back, &oct_from_tissue, &far, &ExtractParams::default())
            .err()
            .unwrap()
            .to_string()
            .contains("outside the scanned field"));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_crater_below_the_field_is_blind_in_the_tissue_frame() {
        let sp = OctSpacing {
            x_mm: 0.1,
            y_mm: 0.1,
            z_mm: 0.01459,
        };
        // A 2.9 mm deep field; the surface 1 mm down, a pit 0.5 mm across 4 mm deeper.
        let oct_from_tissue = DAffine3::from_translation(DVec3::new(-1.0, 0.5, -1.0));
        let pit = |x: f64, y: f64| (x - 1.0).powi(2) + (y + 0.5).powi(2) < 0.25 * 0.25;
        let f = |x: f64, y: f64| {
            let t = oct_from_tissue.inverse().transform_point3(DVec3::new(x, y, 0.0));
            if pit(t.x, t.y) {
                -5.0
            } else {
                -1.0
            }
        };
        let v = render(oct_scanner(31, 21, 200, sp), &f, &[], 3);
        let g = Grid::centered(20, 14, 0.1, [1.0, -0.5]);
        let scan = scan_in_tissue(v, &oct_from_tissue, &g, &ExtractParams::default()).unwrap();
        let at = |x: f64, y: f64| {
            g.index(
                ((x - g.origin_mm[0]) / 0.1).round() as usize,
                ((y - g.origin_mm[1]) / 0.1).round() as usize,
            )
        };
        assert!(scan.blind[at(1.0, -0.5)], "the pit's cell");
        for (i, &b) in scan.blind.iter().enumerate() {
            let (x, y) = (g.x_mm(i % g.nx), g.y_mm(i / g.nx));
            if (x - 1.0).powi(2) + (y + 0.5).powi(2) > 0.6 * 0.6 {
                assert!(!b, "cell ({x:.2}, {y:.2}) is seen");
            }
        }
        // The scan reads the pit high (a fill); its bound is at most the field's bottom.
        assert!(scan.surface.z_mm[at(1.0, -0.5)] > -2.0);
        assert!(scan.surface.z_mm[at(1.0, -0.5)] - scan.below_mm[at(1.0, -0.5)] <= -1.9);
    }
}
