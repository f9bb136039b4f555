//! `rats scan`: OCT volumes from the command line.
//!
//! - `rats scan simulate [--seed S] [--grid-spacing-mm G] [--out DIR] [--json]` — renders
//!   the paper's C-scan (512 × 256 × 523 at 14 × 28 × 14.59 µm, fully developed speckle)
//!   of a seeded smooth surface with the paper's 3.175 mm ball bearing 0.5 mm beneath it,
//!   extracts the surface, segments the bearing and reports the errors against the known
//!   truth: surface RMSE, bearing top, constraint vs true top + margin. `--out DIR` also
//!   writes the B-scans as .tif (as the vendor saves them) and the volume as .npy.
//! - `rats scan extract VOLUME [--grid-spacing-mm G] [--no-shadow-bound] [--out DIR]` —
//!   loads a B-scan folder or .npy, extracts the surface onto a grid over the field (OCT
//!   frame) and segments subsurface structures; writes `surface.npy` and `constraint.npy`
//!   (f32, rows = y).

use anyhow::Result;
use clap::{Args, Subcommand};
use rats_engine::model::heightfield::{Grid, Heightfield};
use rats_engine::model::scene::{constraint_from_structures, uneven_surface, Structure};
use rats_engine::rng::rng_for;
use rats_engine::see::oct::{self, ExtractParams, ScannerParams, SegmentParams, SimScanner, Volume};
use serde_json::json;
use std::path::PathBuf;

/// `rats scan` arguments.
#[derive(Args)]
pub struct ScanArgs {
    #[command(subcommand)]
    action: Action,
}

#[derive(Subcommand)]
enum Action {
    /// Simulate a paper-geometry C-scan with known truth and report extraction errors.
    Simulate {
        /// Seed (surface relief and speckle).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Pitch of the planner grid the surface is resampled onto (mm).
        #[arg(long, default_value_t = 0.1)]
        grid_spacing_mm: f64,
        /// RMS relief of the smooth surface (mm).
        #[arg(long, default_value_t = 0.05)]
        relief_mm: f64,
        /// Write the B-scans (.tif) and the volume (.npy) here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Extract the surface and constraint from a saved volume.
    Extract {
        /// A B-scan folder (.tif/.jpg) or a .npy volume.
        volume: PathBuf,
        /// Grid pitch (mm).
        #[arg(long, default_value_t = 0.1)]
        grid_spacing_mm: f64,
        /// Clearance margin (mm).
        #[arg(long, default_value_t = 0.2)]
        margin_mm: f64,
        /// Do not bound hidden flanks by the structure's shadow (for structures that let
        /// light through; see `[scan] shadow_bound` in scenarios/README.md).
        #[arg(long)]
        no_shadow_bound: bool,
        /// Output folder for surface.npy and constraint.npy.
        #[arg(long, default_value = ".")]
        out: PathBuf,
    },
}

fn grid_over(vol: &Volume, spacing: f64) -> Grid {
    let [x0, y0, x1, y1] = vol.bounds_mm();
    let nx = ((x1 - x0) / spacing).floor() as usize + 1;
    let ny = ((y1 - y0) / spacing).floor() as usize + 1;
    Grid::centered(nx.max(2), ny.max(2), spacing, [0.5 * (x0 + x1), 0.5 * (y0 + y1)])
}

/// Runs `rats scan`.
pub fn run(a: ScanArgs) -> Result<()> {
    match a.action {
        Action::Simulate {
            seed,
            grid_spacing_mm,
            relief_mm,
            out,
            json: as_json,
        } => {
            let sp = ScannerParams::default();
            let field = [
                (sp.nx - 1) as f64 * sp.spacing.x_mm,
                (sp.ny - 1) as f64 * sp.spacing.y_mm,
            ];
            let n = |f: f64| ((f - 0.3) / grid_spacing_mm).floor() as usize;
            let g = Grid::centered(n(field[0]), n(field[1]), grid_spacing_mm, [0.0, 0.0]);
            // The surface is defined a little beyond the field so the scan sees no edge.
            let big = Grid::centered(g.nx + 20, g.ny + 20, grid_spacing_mm, [0.0, 0.0]);
            let relief = uneven_surface(big, relief_mm, 1.5, &mut rng_for(seed, "surface", 0));
            let r = 3.175 / 2.0;
            let top = relief.sample(0.0, 0.0) as f64 - 0.5;
            let ball = Structure::Sphere {
                center_mm: [0.0, 0.0, top - r],
                radius_mm: r,
            };
            let scanner = SimScanner::new(sp);
            let smooth_vol = scanner.scan(&relief, &[], seed);
            let truth_smooth = Heightfield::from_fn(g, |x, y| relief.sample(x, y));
            let ex = oct::extract_surface_with(&smooth_vol, &g, &ExtractParams::default(), "simulated scan")?;
            let rmse = (ex
                .surface
                .z_mm
                .iter()
                .zip(&truth_smooth.z_mm)
                .map(|(a, b)| ((a - b) as f64).powi(2))
                .sum::<f64>()
                / g.len() as f64)
                .sqrt();
            let vol = scanner.scan(&relief, std::slice::from_ref(&ball), seed.wrapping_add(1));
            let ex2 = oct::extract_surface_with(&vol, &g, &ExtractParams::default(), "simulated scan")?;
            let p = SegmentParams {
                seed,
                ..Default::default()
            };
            let seg = oct::segment_structures(&vol, &ex2, &g, &p)?;
            let truth_c = constraint_from_structures(&g, std::slice::from_ref(&ball), p.margin_mm);
            let worst = seg
                .constraint
                .iter()
                .zip(&truth_c)
                .filter(|(_, t)| t.is_finite())
                .map(|(c, t)| (c - t) as f64)
                .fold(f64::INFINITY, f64::min);
            let found_top = seg.structures.first().map(|s| s.top_mm);
            let over: Vec<f64> = seg
                .constraint
                .iter()
                .zip(&truth_c)
                .filter(|(_, t)| t.is_finite())
                .map(|(c, t)| if c.is_finite() { (c - t) as f64 } else { 0.0 })
                .collect();
            let mean_excess = over.iter().sum::<f64>() / over.len().max(1) as f64;
            let extra_cells = seg
                .constraint
                .iter()
                .zip(&truth_c)
                .filter(|(c, t)| c.is_finite() && !t.is_finite())
                .count();
            if let Some(dir) = &out {
                vol.save_bscans(&dir.join("bscans"), "Bscan")?;
                vol.save_npy(&dir.join("volume.npy"))?;
            }
            if as_json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&json!({
                        "seed": seed,
                        "geometry": [vol.nx, vol.ny, vol.nz],
                        "spacing_mm": [vol.spacing.x_mm, vol.spacing.y_mm, vol.spacing.z_mm],
                        "grid": g,
                        "surface_rmse_mm": rmse,
                        "structures": seg.structures.len(),
                        "true_top_mm": top,
                        "found_top_mm": found_top,
                        "top_error_mm": found_top.map(|t| t - top),
                        "constraint_minus_true_min_mm": worst,
                        "allowance_mm": seg.allowance_mm,
                        "constraint_minus_true_mean_mm": mean_excess,
                        "constraint_cells_off_structure": extra_cells,
                        "dark_ascans": ex.dark_ascans,
                        "outliers": ex.outliers,
                    }))?
                );
            } else {
                println!(
                    "C-scan {}×{}×{} at {:.3}×{:.3}×{:.5} mm, seed {seed}",
                    vol.nx, vol.ny, vol.nz, vol.spacing.x_mm, vol.spacing.y_mm, vol.spacing.z_mm
                );
                println!(
                    "smooth surface: RMSE {rmse:.4} mm on a {}×{} grid at {grid_spacing_mm} mm",
                    g.nx, g.ny
                );
                match found_top {
                    Some(t) => println!(
                        "bearing: {} structure(s); top {t:.4} mm vs true {top:.4} mm (error {:+.4} mm)",
                        seg.structures.len(),
                        t - top
                    ),
                    None => println!("bearing: NOT found"),
                }
                println!(
                    "constraint − (true top + margin) over the true footprint: min {worst:+.4} mm, mean {mean_excess:+.4} mm (allowance {:.4} mm); {extra_cells} constrained cells off the structure",
                    seg.allowance_mm
                );
            }
            Ok(())
        }
        Action::Extract {
            volume,
            grid_spacing_mm,
            margin_mm,
            no_shadow_bound,
            out,
        } => {
            let vol = Volume::load(&volume)?;
            let g = grid_over(&vol, grid_spacing_mm);
            let src = volume.display().to_string();
            let ex = oct::extract_surface_with(&vol, &g, &ExtractParams::default(), &src)?;
            let p = SegmentParams {
                margin_mm,
                shadow_bound: !no_shadow_bound,
                ..Default::default()
            };
            let seg = oct::segment_structures(&vol, &ex, &g, &p)?;
            std::fs::create_dir_all(&out)?;
            ex.surface.write_npy(&out.join("surface.npy"))?;
            Heightfield {
                grid: g,
                z_mm: seg.constraint.clone(),
            }
            .write_npy(&out.join("constraint.npy"))?;
            println!(
                "{src}: {}×{}×{} voxels; surface on a {}×{} grid at {grid_spacing_mm} mm (origin {:?}); {} dark A-scans, {} outliers; {} structure(s){}",
                vol.nx,
                vol.ny,
                vol.nz,
                g.nx,
                g.ny,
                g.origin_mm,
                ex.dark_ascans,
                ex.outliers,
                seg.structures.len(),
                seg.structures
                    .first()
                    .map(|s| format!(", highest top {:.3} mm", s.top_mm))
                    .unwrap_or_default()
            );
            Ok(())
        }
    }
}
