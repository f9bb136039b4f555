//! Several OCT fields into one tissue heightfield: each field's surface on the planner's
//! grid (NaN outside the field), placed by the robot's pose, refined by registering the
//! fields' overlaps.
//!
//! The unknowns are a lateral shift and a height offset per field: the stitched surface
//! is `ẑ(x) = mean_k [z_k(x + d_k) + h_k]` over the fields that see `x`. They are found
//! by Gauss–Newton on the height differences of every pair of fields where both see the
//! cell, with a prior that keeps each shift near the robot's placement (sd `prior_mm`
//! laterally and in height): the prior is what fixes the whole mosaic's position, which
//! the overlaps alone cannot, and what keeps a shift that a flat overlap cannot show at
//! zero.

use crate::error::{EngineError, Result};
use crate::model::heightfield::{bilinear, Grid, Heightfield};
use nalgebra::{DMatrix, DVector};

/// What [`stitch`] found.
#[derive(Clone, Debug, PartialEq)]
pub struct Stitched {
    /// The stitched surface (NaN where no field sees the cell).
    pub surface: Heightfield,
    /// Per field: the lateral shift `(dx, dy)` and height offset `h` (mm) applied.
    pub shifts_mm: Vec<[f64; 3]>,
    /// RMS height difference between overlapping fields before and after (mm).
    pub overlap_rms_mm: [f64; 2],
    /// Overlapping cell pairs used.
    pub overlap_cells: usize,
}

/// `field` resampled at `x + d` (NaN outside it or where it is NaN), and its gradient there.
fn sample(grid: &Grid, field: &[f32], x: f64, y: f64) -> Option<(f64, [f64; 2])> {
    let [x0, y0, x1, y1] = grid.bounds_mm();
    let e = grid.spacing_mm;
    if x - e < x0 || x + e > x1 || y - e < y0 || y + e > y1 {
        return None;
    }
    let at = |x: f64, y: f64| bilinear(grid, field, x as f32, y as f32) as f64;
    let (z, zx0, zx1, zy0, zy1) = (at(x, y), at(x - e, y), at(x + e, y), at(x, y - e), at(x, y + e));
    if !(z.is_finite() && zx0.is_finite() && zx1.is_finite() && zy0.is_finite() && zy1.is_finite()) {
        return None;
    }
    Some((z, [(zx1 - zx0) / (2.0 * e), (zy1 - zy0) / (2.0 * e)]))
}

/// Stitches `fields` (each `grid.len()` heights, NaN outside the field) whose heights
/// carry noise of sd `height_sd_mm`, with a prior of sd `prior_mm` on each field's shift
/// (the robot's placement error).
pub fn stitch(grid: &Grid, fields: &[Vec<f32>], prior_mm: f64, height_sd_mm: f64) -> Result<Stitched> {
    let bad = |value: String, reason: &str| EngineError::InvalidField {
        path: "OCT fields".into(),
        field: "stitch".into(),
        value,
        reason: reason.into(),
    };
    if fields.is_empty() || fields.iter().any(|f| f.len() != grid.len()) {
        return Err(bad(
            format!("{} fields", fields.len()),
            "every field must hold one height per grid cell",
        ));
    }
    if !(prior_mm.is_finite() && prior_mm > 0.0 && height_sd_mm.is_finite() && height_sd_mm > 0.0) {
        return Err(bad(
            format!("prior {prior_mm} mm, height sd {height_sd_mm} mm"),
            "both sds must be positive",
        ));
    }
    let k = fields.len();
    let mut p = vec![[0.0f64; 3]; k];
    let cells: Vec<(f64, f64)> = (0..grid.ny)
        .flat_map(|iy| (0..grid.nx).map(move |ix| (ix, iy)))
        .map(|(ix, iy)| (grid.x_mm(ix), grid.y_mm(iy)))
        .collect();
    let rms = |p: &[[f64; 3]]| -> (f64, usize) {
        let (mut s, mut n) = (0.0, 0usize);
        for &(x, y) in &cells {
            let seen: Vec<f64> = (0..k)
                .filter_map(|f| sample(grid, &fields[f], x + p[f][0], y + p[f][1]).map(|(z, _)| z + p[f][2]))
                .collect();
            for i in 0..seen.len() {
                for j in i + 1..seen.len() {
                    s += (seen[i] - seen[j]).powi(2);
                    n += 1;
                }
            }
        }
        ((s / n.max(1) as f64).sqrt(), n)
    };
    let (before, pairs) = rms(&p);
    if k > 1 && pairs == 0 {
        return Err(bad(
            format!("{k} fields"),
            "no two fields overlap: place them with an overlap",
        ));
    }
    // Heights weighted by their noise, shifts by the prior: (σ_z / σ_prior)² on the diagonal.
    let w_prior = height_sd_mm / prior_mm;
    for _ in 0..6 {
        let n = 3 * k;
        let mut jtj = DMatrix::<f64>::zeros(n, n);
        let mut jtr = DVector::<f64>::zeros(n);
        for &(x, y) in &cells {
            let seen: Vec<(usize, f64, [f64; 2])> = (0..k)
                .filter_map(|f| sample(grid, &fields[f], x + p[f][0], y + p[f][1]).map(|(z, g)| (f, z + p[f][2], g)))
                .collect();
            for a in 0..seen.len() {
                for b in a + 1..seen.len() {
                    let ((i, zi, gi), (j, zj, gj)) = (seen[a], seen[b]);
                    let r = zi - zj;
                    let mut jac = [(0usize, 0.0f64); 6];
                    jac[0] = (3 * i, gi[0]);
                    jac[1] = (3 * i + 1, gi[1]);
                    jac[2] = (3 * i + 2, 1.0);
                    jac[3] = (3 * j, -gj[0]);
                    jac[4] = (3 * j + 1, -gj[1]);
                    jac[5] = (3 * j + 2, -1.0);
                    for (ra, va) in jac {
                        jtr[ra] += va * r;
                        for (rb, vb) in jac {
                            jtj[(ra, rb)] += va * vb;
                        }
                    }
                }
            }
        }
        for (f, pf) in p.iter().enumerate() {
            for (c, v) in pf.iter().enumerate() {
                let i = 3 * f + c;
                jtj[(i, i)] += w_prior * w_prior;
                jtr[i] += w_prior * w_prior * v;
            }
        }
        let Some(step) = jtj.lu().solve(&(-jtr)) else {
            break;
        };
        let mut largest = 0.0f64;
        for (f, pf) in p.iter_mut().enumerate() {
            for (c, v) in pf.iter_mut().enumerate() {
                *v += step[3 * f + c];
                largest = largest.max(step[3 * f + c].abs());
            }
        }
        if largest < 1e-6 {
            break;
        }
    }
    let (after, overlap_cells) = rms(&p);
    let z_mm = cells
        .iter()
        .map(|&(x, y)| {
            let seen: Vec<f64> = (0..k)
                .filter_map(|f| {
                    let at = bilinear(grid, &fields[f], (x + p[f][0]) as f32, (y + p[f][1]) as f32) as f64;
                    at.is_finite().then_some(at + p[f][2])
                })
                .collect();
            if seen.is_empty() {
                f32::NAN
            } else {
                (seen.iter().sum::<f64>() / seen.len() as f64) as f32
            }
        })
        .collect();
    Ok(Stitched {
        surface: Heightfield { grid: *grid, z_mm },
        shifts_mm: p,
        overlap_rms_mm: [before, after],
        overlap_cells,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::scene::uneven_surface;
    use crate::rng::rng_for;
    use rand::Rng as _;
    use rand_distr::{Distribution, Normal};

    /// A 13 × 10.5 mm surface with relief and two craters, seen as 2 × 2 fields of
    /// 7.168 mm overlapping by 1 mm, each landed off by the OCT's repositioning error
    /// (0.071 ± 0.009 mm in a random direction) and labelled as if it had not, with
    /// 5 µm of noise.
    fn mosaic(seed: u64) -> (Grid, Heightfield, Vec<Vec<f32>>, Vec<[f64; 2]>) {
        let grid = Grid::centered(261, 211, 0.05, [0.0, 0.0]);
        let mut rng = rng_for(seed, "stitch-test", 0);
        let relief = uneven_surface(grid, 0.15, 0.6, &mut rng_for(seed, "stitch-relief", 0));
        let truth = Heightfield::from_fn(grid, |x, y| {
            let crater =
                |cx: f64, cy: f64| -0.4 * (-((x - cx).powi(2) + (y - cy).powi(2)) / (2.0 * 0.5f64.powi(2))).exp();
            relief.sample(x, y) + (crater(-1.0, 0.5) + crater(2.0, -1.5)) as f32
        });
        let (half, step) = (0.5 * 7.168, 7.168 - 1.0);
        let noise = Normal::new(0.0, 0.005).unwrap();
        let mut fields = Vec::new();
        let mut offsets = Vec::new();
        for (cx, cy) in [(-0.5, -0.5), (0.5, -0.5), (-0.5, 0.5), (0.5, 0.5)] {
            let (cx, cy) = (cx * step, cy * step);
            let mag = 0.071 + 0.009 * Normal::new(0.0, 1.0).unwrap().sample(&mut rng);
            let a = rng.random::<f64>() * std::f64::consts::TAU;
            let d = [mag * a.cos(), mag * a.sin()];
            let f: Vec<f32> = (0..grid.ny)
                .flat_map(|iy| (0..grid.nx).map(move |ix| (ix, iy)))
                .map(|(ix, iy)| {
                    let (x, y) = (grid.x_mm(ix), grid.y_mm(iy));
                    if (x - cx).abs() > half || (y - cy).abs() > half {
                        f32::NAN
                    } else {
                        truth.sample(x + d[0], y + d[1]) + noise.sample(&mut rng) as f32
                    }
                })
                .collect();
            fields.push(f);
            offsets.push(d);
        }
        (grid, truth, fields, offsets)
    }

    /// RMS difference from the truth over the cells within 0.5 mm of a seam.
    fn seam_error(grid: &Grid, truth: &Heightfield, s: &Heightfield) -> f64 {
        let step = 7.168 - 1.0;
        let (mut sum, mut n) = (0.0, 0usize);
        for iy in 0..grid.ny {
            for ix in 0..grid.nx {
                let (x, y) = (grid.x_mm(ix), grid.y_mm(iy));
                let near = x.abs() < 0.5 + 0.5 || y.abs() < 0.5 + 0.5;
                let inside = x.abs() < 0.5 * step + 3.0 && y.abs() < 0.5 * step + 3.0;
                let z = s.z_mm[grid.index(ix, iy)];
                if near && inside && z.is_finite() {
                    sum += (z - truth.z_mm[grid.index(ix, iy)]).powi(2) as f64;
                    n += 1;
                }
            }
        }
        (sum / n as f64).sqrt()
    }

    #[test]
    fn fields_landed_off_by_the_repositioning_error_stitch_within_0_05_mm_at_the_seams() {
        for seed in 1..=3 {
            let (grid, truth, fields, offsets) = mosaic(seed);
            let s = stitch(&grid, &fields, 0.1, 0.005).unwrap();
            let naive = stitch(&grid, &fields, 1e-9, 0.005).unwrap();
            let (e, e0) = (
                seam_error(&grid, &truth, &s.surface),
                seam_error(&grid, &truth, &naive.surface),
            );
            eprintln!(
                "seed {seed}: seam RMS vs truth {e:.4} mm (placed by the robot alone {e0:.4}); overlap RMS {:.4} -> {:.4} mm",
                s.overlap_rms_mm[0], s.overlap_rms_mm[1]
            );
            assert!(e < 0.05 && e < e0, "seed {seed}: {e} mm (unregistered {e0} mm)");
            assert!(
                s.overlap_rms_mm[1] < 0.5 * s.overlap_rms_mm[0],
                "{:?}",
                s.overlap_rms_mm
            );
            // The shifts found undo the landing errors, up to their common part (which
            // no overlap shows).
            let mean = [0, 1].map(|c| offsets.iter().map(|o| o[c]).sum::<f64>() / 4.0);
            let found = [0, 1].map(|c| s.shifts_mm.iter().map(|p| p[c]).sum::<f64>() / 4.0);
            for (o, p) in offsets.iter().zip(&s.shifts_mm) {
                for c in 0..2 {
                    let (want, got) = (-(o[c] - mean[c]), p[c] - found[c]);
                    assert!(
                        (want - got).abs() < 0.01,
                        "seed {seed}: shift {got} mm, the landing error {want} mm"
                    );
                }
            }
        }
    }

    #[test]
    fn fields_that_do_not_overlap_or_do_not_fit_the_grid_are_errors() {
        let grid = Grid::centered(11, 11, 0.1, [0.0, 0.0]);
        let left: Vec<f32> = (0..grid.len())
            .map(|i| if i % 11 < 3 { 0.0 } else { f32::NAN })
            .collect();
        let right: Vec<f32> = (0..grid.len())
            .map(|i| if i % 11 > 7 { 0.0 } else { f32::NAN })
            .collect();
        let e = stitch(&grid, &[left.clone(), right], 0.1, 0.005)
            .unwrap_err()
            .to_string();
        assert!(e.contains("overlap"), "{e}");
        let e = stitch(&grid, &[left[..10].to_vec()], 0.1, 0.005)
            .unwrap_err()
            .to_string();
        assert!(e.contains("one height per grid cell"), "{e}");
    }
}
