//! OCT (SPEC §7): volumes and their files, a simulated scanner, surface extraction and
//! subsurface segmentation. The "See" half of the loop.
//!
//! ```no_run
//! use rats_engine::see::oct::{extract_surface, segment_structures, ScannerParams, SimScanner, Volume};
//! # fn main() -> rats_engine::Result<()> {
//! let vol = Volume::load(std::path::Path::new("scan_folder"))?; // .tif / .jpg B-scans, or a .npy
//! # Ok(()) }
//! ```

pub mod extract;
pub mod scanner;
pub mod segment;
pub mod to_tissue;
pub mod volume;

pub use extract::{extract_surface, extract_surface_with, ExtractParams, SurfaceExtraction};
pub use scanner::{ScannerParams, SimScanner};
pub use segment::{segment_structures, SegmentParams, Segmentation, SegmentedStructure};
pub use to_tissue::{field_in_tissue, field_in_tissue_or, Resample};
pub use volume::{LoadOptions, Volume, VolumeMeta};

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::heightfield::{Grid, Heightfield};
    use crate::model::scene::{constraint_from_structures, uneven_surface, Structure};
    use crate::rng::rng_for;

    fn rmse(a: &[f32], b: &[f32]) -> f64 {
        (a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
    }

    #[test]
    fn smooth_surface_is_recovered_within_0_03_mm_at_full_speckle() {
        for seed in [1u64, 2] {
            let g = Grid::centered(40, 40, 0.1, [0.3, -0.2]);
            let truth = uneven_surface(g, 0.08, 1.0, &mut rng_for(seed, "surface", 0));
            let sp = ScannerParams::covering(&g, 2, 0.2, 0.6, 2.0);
            let vol = SimScanner::new(sp).scan(&truth, &[], seed);
            let got = extract_surface(&vol, &g).unwrap();
            let e = rmse(&got.z_mm, &truth.z_mm);
            assert!(e <= 0.03, "seed {seed}: RMSE {e}");
            // A tilted plane and an offset field come back too.
            let tilt = Heightfield::from_fn(g, |x, y| (0.1 * x - 0.05 * y - 0.2) as f32);
            let vol = SimScanner::new(ScannerParams::covering(&g, 2, 0.2, 0.6, 2.0)).scan(&tilt, &[], seed);
            let e = rmse(&extract_surface(&vol, &g).unwrap().z_mm, &tilt.z_mm);
            assert!(e <= 0.03, "tilted: {e}");
        }
    }

    /// A surface cut by overlapping flat-topped craters (steep walls), scanned at 3 A-scans
    /// per cell and extracted: with the default 3-A-scan box filter, cells beside a wall
    /// read high by 0.1–0.2 mm on average; without it (the closed loop's setting) by a
    /// third of that; and the per-cell lower bound lies below the truth at all but the
    /// narrowest pits (≥ 97 % of cells; the loop bounds those with the model's prediction).
    #[test]
    fn walls_read_high_and_the_lower_bound_holds_outside_narrow_pits() {
        use crate::model::kernels::{apply_shot, GridInfo, KernelShot, Model};
        use rand::Rng as _;
        let g = Grid::centered(50, 50, 0.1, [0.0, 0.0]);
        let mut rng = rng_for(4, "walls", 0);
        let mut truth = uneven_surface(g, 0.05, 1.0, &mut rng);
        let lti = crate::model::lti::LtiParams::default();
        let (gi, m) = (GridInfo::from(&g), Model::from(&lti));
        for _ in 0..25 {
            let s = KernelShot::new(
                &lti,
                [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0), 0.0],
                [0.0, 0.0],
                rng.random_range(2.5..5.0),
            );
            apply_shot(&gi, &m, &mut truth.z_mm, &[], &s, -5.0, 1.0);
        }
        let run = |lateral_smooth: usize, median_radius: usize| {
            let (mut wall_cells, mut wall_bias, mut above, mut n) = (0usize, 0.0f64, 0usize, 0usize);
            for seed in [1u64, 2] {
                let sp = ScannerParams::covering(&g, 3, 0.0, 0.3, 4.0);
                let vol = SimScanner::new(sp).scan(&truth, &[], seed);
                let ep = ExtractParams {
                    lateral_smooth,
                    median_radius,
                    ..ExtractParams::default()
                };
                let ex = extract_surface_with(&vol, &g, &ep, "t").unwrap();
                for iy in 1..g.ny - 1 {
                    for ix in 1..g.nx - 1 {
                        let i = g.index(ix, iy);
                        let t = truth.z_mm[i];
                        assert!(ex.surface_low.z_mm[i] <= ex.surface.z_mm[i]);
                        n += 1;
                        above += (ex.surface_low.z_mm[i] > t + 0.005) as usize;
                        // Beside a wall: a neighbour 0.2 mm higher than the cell.
                        if [i - 1, i + 1, i - g.nx, i + g.nx]
                            .iter()
                            .any(|&j| truth.z_mm[j] > t + 0.2)
                        {
                            wall_cells += 1;
                            wall_bias += (ex.surface.z_mm[i] - t) as f64;
                        }
                    }
                }
            }
            assert!(wall_cells > 100, "the case must have walls ({wall_cells})");
            (wall_bias / wall_cells as f64, above as f64 / n as f64)
        };
        let (bias_default, _) = run(1, 2);
        let (bias_loop, above_loop) = run(0, 1);
        assert!(bias_default > 0.1, "the box filter reads walls high: {bias_default}");
        assert!(
            bias_loop < bias_default / 2.0 && bias_loop > 0.0,
            "{bias_loop} vs {bias_default}"
        );
        assert!(
            above_loop < 0.03,
            "the lower bound lies above the truth at {:.1} % of cells",
            100.0 * above_loop
        );
    }

    /// A crater cut below the bottom of the scanned field: its A-scans see no tissue, the
    /// fill from the neighbours reads it high, so its cells are marked blind and their
    /// lower bound is at most the field's bottom; cells the scan sees are not blind.
    #[test]
    fn a_crater_below_the_field_is_blind_and_bounded_by_the_field_bottom() {
        let g = Grid::centered(40, 40, 0.1, [0.0, 0.0]);
        let mut truth = uneven_surface(g, 0.05, 1.0, &mut rng_for(3, "surface", 0));
        // A pit 0.5 mm across and 3 mm deep in the middle; the field reaches 1.5 mm down.
        let r2 = |x: f64, y: f64| x * x + y * y;
        for iy in 0..g.ny {
            for ix in 0..g.nx {
                if r2(g.x_mm(ix), g.y_mm(iy)) < 0.25 * 0.25 {
                    truth.z_mm[g.index(ix, iy)] = -3.0;
                }
            }
        }
        let sp = ScannerParams::covering(&g, 3, 0.0, 0.3, 1.8);
        let vol = SimScanner::new(sp).scan(&truth, &[], 1);
        let bottom = vol.z_mm((vol.nz - 1) as f64) as f32;
        assert!(
            bottom > -3.0 && bottom < -1.0,
            "the pit must lie below the field: {bottom}"
        );
        let ep = ExtractParams {
            lateral_smooth: 0,
            median_radius: 1,
            ..ExtractParams::default()
        };
        let ex = extract_surface_with(&vol, &g, &ep, "t").unwrap();
        let centre = g.index(g.nx / 2, g.ny / 2);
        assert!(
            ex.surface.z_mm[centre] > bottom,
            "the fill reads high: {}",
            ex.surface.z_mm[centre]
        );
        assert!(ex.blind[centre]);
        assert!(
            ex.surface_low.z_mm[centre] <= bottom,
            "{} vs {bottom}",
            ex.surface_low.z_mm[centre]
        );
        for iy in 0..g.ny {
            for ix in 0..g.nx {
                let i = g.index(ix, iy);
                if r2(g.x_mm(ix), g.y_mm(iy)) > 0.5 * 0.5 {
                    assert!(!ex.blind[i], "cell ({ix}, {iy}) is seen");
                }
                assert!(ex.surface_low.z_mm[i] <= ex.surface.z_mm[i]);
            }
        }
        // On a grid finer than the A-scans (cells holding none are interpolated) too.
        let fine = Grid::centered(60, 60, 0.02, [0.0, 0.0]);
        let ex = extract_surface_with(&vol, &fine, &ep, "t").unwrap();
        let centre = fine.index(fine.nx / 2, fine.ny / 2);
        assert!(ex.blind[centre] && ex.surface_low.z_mm[centre] <= bottom);
        assert!(!ex.blind[fine.index(2, 2)], "a corner 0.8 mm away is seen");
    }

    /// One-cell pits 0.06–0.12 mm deeper than their neighbours, seen by the closed loop's
    /// scan (3 A-scans per cell, no box filter) without speckle, so that only the pits'
    /// geometry is in play: only the A-scan at a pit's centre reads its depth, the median
    /// rejects it as an outlier and the cell's surface reads high; the lower bound keeps the
    /// rejected crossing and lies at or below the truth there. (With full speckle a single
    /// crossing's sd is ~0.02 mm and a pit this shallow is within the noise.)
    #[test]
    fn a_pit_one_cell_wide_reads_high_but_the_lower_bound_holds_there() {
        let g = Grid::centered(30, 30, 0.1, [0.0, 0.0]);
        let mut truth = uneven_surface(g, 0.05, 1.0, &mut rng_for(7, "surface", 0));
        let pits: Vec<(usize, f32)> = (0..6)
            .map(|k| (g.index(6 + 3 * k, 8 + 2 * k), 0.06 + 0.012 * k as f32))
            .collect();
        for &(i, d) in &pits {
            truth.z_mm[i] -= d;
        }
        let mut sp = ScannerParams::covering(&g, 3, 0.0, 0.3, 2.0);
        sp.speckle_looks = 0.0;
        let vol = SimScanner::new(sp).scan(&truth, &[], 1);
        let ep = ExtractParams {
            lateral_smooth: 0,
            median_radius: 1,
            ..ExtractParams::default()
        };
        let ex = extract_surface_with(&vol, &g, &ep, "pits").unwrap();
        assert!(
            ex.outliers >= pits.len(),
            "the pits' centres are outliers ({})",
            ex.outliers
        );
        for &(i, d) in &pits {
            let (t, s, lo) = (truth.z_mm[i], ex.surface.z_mm[i], ex.surface_low.z_mm[i]);
            assert!(s > t + d / 4.0, "a {d} mm pit reads high: surface {s}, truth {t}");
            assert!(lo <= t + 0.002, "a {d} mm pit: lower bound {lo} above the truth {t}");
        }
    }

    #[test]
    fn dark_and_blank_scans_are_errors() {
        let g = Grid::centered(10, 10, 0.1, [0.0, 0.0]);
        let sp = ScannerParams::covering(&g, 1, 0.0, 0.5, 1.0);
        // No tissue in the field: every A-scan is noise.
        let high = Heightfield::flat(g, -20.0); // far below the field: noise only
        let vol = SimScanner::new(sp.clone()).scan(&high, &[], 1);
        let e = extract_surface(&vol, &g).unwrap_err().to_string();
        assert!(e.contains("no A-scan shows a tissue surface"), "{e}");
        let blank = Volume::zeros(sp.nx, sp.ny, sp.nz, sp.spacing, sp.origin_mm());
        let e = extract_surface(&blank, &g).unwrap_err().to_string();
        assert!(e.contains("blank"), "{e}");
    }

    #[test]
    fn sphere_is_segmented_and_the_constraint_covers_its_top() {
        let g = Grid::centered(50, 50, 0.1, [0.0, 0.0]);
        let z0 = uneven_surface(g, 0.05, 1.5, &mut rng_for(3, "surface", 0));
        let r = 1.5875;
        let top = z0.sample(0.0, 0.0) as f64 - 0.5;
        let ball = Structure::Sphere {
            center_mm: [0.0, 0.0, top - r],
            radius_mm: r,
        };
        let sp = ScannerParams::covering(&g, 2, 0.2, 0.6, 2.8);
        let vol = SimScanner::new(sp).scan(&z0, std::slice::from_ref(&ball), 3);
        let surf = extract_surface_with(&vol, &g, &ExtractParams::default(), "sim").unwrap();
        let p = SegmentParams::default();
        let seg = segment_structures(&vol, &surf, &g, &p).unwrap();
        assert_eq!(
            seg.structures.len(),
            1,
            "{:?}",
            seg.structures.iter().map(|s| s.voxels).collect::<Vec<_>>()
        );
        let s = &seg.structures[0];
        assert!((s.top_mm - top).abs() <= 0.05, "top {} vs {top}", s.top_mm);
        let truth = constraint_from_structures(&g, &[ball], p.margin_mm);
        let mut worst = f64::INFINITY;
        for (c, t) in seg.constraint.iter().zip(&truth) {
            if t.is_finite() {
                worst = worst.min((c - t) as f64);
            }
        }
        let bad: Vec<(f64, f32, f32)> = (0..g.len())
            .filter(|&i| truth[i].is_finite() && seg.constraint[i] < truth[i] - 0.02)
            .map(|i| {
                (
                    (g.x_mm(i % g.nx).powi(2) + g.y_mm(i / g.nx).powi(2)).sqrt(),
                    truth[i],
                    seg.constraint[i],
                )
            })
            .collect();
        assert!(
            worst >= -0.02,
            "constraint below truth by {worst} at {} cells (radius, truth, got): {:?}",
            bad.len(),
            &bad[..bad.len().min(8)]
        );
        // Not wildly above it over the cap either (the allowance is small).
        let centre = g.index(25, 25);
        assert!(
            seg.constraint[centre] - truth[centre] < 0.1,
            "{}",
            seg.constraint[centre] - truth[centre]
        );
        // Without a structure: nothing segmented, no constraint.
        let vol = SimScanner::new(ScannerParams::covering(&g, 2, 0.2, 0.6, 2.8)).scan(&z0, &[], 3);
        let surf = extract_surface_with(&vol, &g, &ExtractParams::default(), "sim").unwrap();
        let seg = segment_structures(&vol, &surf, &g, &p).unwrap();
        assert!(seg.structures.is_empty() && seg.constraint.iter().all(|c| *c == f32::NEG_INFINITY));
    }

    #[test]
    fn the_shadow_bounds_a_thin_structures_hidden_flanks_and_the_constraint_still_covers_it() {
        // A 0.8 mm ball 0.6 mm down: its top is seen only where its slope is gentle, so
        // the tangent plane alone protects a wide cone of tissue beside it (633 cells
        // against 52 true ones when written); its shadow confines that to the ball and the
        // constraint's growth (112).
        let g = Grid::centered(40, 40, 0.1, [0.0, 0.0]);
        let z0 = uneven_surface(g, 0.05, 1.5, &mut rng_for(5, "surface", 0));
        let (r, top) = (0.4, z0.sample(0.0, 0.0) as f64 - 0.6);
        let ball = Structure::Sphere {
            center_mm: [0.0, 0.0, top - r],
            radius_mm: r,
        };
        let vol =
            SimScanner::new(ScannerParams::covering(&g, 3, 0.2, 0.6, 2.8)).scan(&z0, std::slice::from_ref(&ball), 5);
        let surf = extract_surface_with(&vol, &g, &ExtractParams::default(), "sim").unwrap();
        let truth = constraint_from_structures(&g, std::slice::from_ref(&ball), 0.2);
        let true_cells = truth.iter().filter(|t| t.is_finite()).count();
        let run = |shadow_bound: bool| {
            let p = SegmentParams {
                shadow_bound,
                ..SegmentParams::default()
            };
            let seg = segment_structures(&vol, &surf, &g, &p).unwrap();
            assert_eq!(seg.structures.len(), 1, "shadow_bound {shadow_bound}");
            let worst = (0..g.len())
                .filter(|&i| truth[i].is_finite())
                .map(|i| (seg.constraint[i] - truth[i]) as f64)
                .fold(f64::INFINITY, f64::min);
            let protected = seg.constraint.iter().filter(|c| c.is_finite()).count();
            (worst, protected)
        };
        let (worst_on, on) = run(true);
        let (worst_off, off) = run(false);
        assert!(
            worst_on >= -0.02 && worst_off >= -0.02,
            "below the truth by {worst_on} / {worst_off}"
        );
        assert!(
            off > 8 * true_cells && on < 3 * true_cells,
            "protected cells: {on} with the shadow bound, {off} without, {true_cells} true"
        );
    }
}
