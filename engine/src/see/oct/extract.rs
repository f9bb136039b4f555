//! Surface extraction (SPEC §7): per A-scan, the first depth where the smoothed intensity
//! crosses a threshold, refined to the steepest rise nearby; then speckle-robust filtering
//! (median, outlier rejection), hole filling, and resampling onto the planner's grid.
//!
//! Choices, written down:
//! - Smoothing: a box filter of `axial_smooth_mm` along depth and of ±`lateral_smooth`
//!   A-scans / B-scans laterally.
//! - Threshold: Otsu's on the log of the smoothed intensities of the whole volume (the
//!   volume is air or deep noise on one side and tissue on the other), so no level is tuned
//!   to a scanner's gain.
//! - Refinement: the interface is where the smoothed profile rises fastest within one
//!   smoothing length of the first crossing (parabolic sub-pixel peak).
//! - Filtering: a `median_radius` lateral median of the height map; heights further than
//!   `outlier_k` robust standard deviations (1.4826 MAD) from it are dropped.
//! - A crossing counts only where the smoothed signal stays, over two smoothing lengths,
//!   6 sd above the mean of the below-threshold class (not a speckle blip; a scan of noise
//!   alone finds nothing).
//! - Holes (no crossing: dark A-scans, dropped outliers) are filled by repeated averaging
//!   of valid neighbours. A scan without a single valid A-scan is an error.
//! - Below the field: an A-scan that never reaches the threshold, from the top of the field
//!   to its bottom, sees no tissue at all. Cuts only go down, so its surface lies below the
//!   field (a crater deeper than the scan reaches). Its filled height is a guess from its
//!   neighbours, and one that reads high. So its cell is marked in
//!   [`SurfaceExtraction::blind`], and the cell's lower bound is at most the field's
//!   bottom.
//! - Resampling: each grid cell takes the mean of the A-scan heights inside its square
//!   footprint; a cell holding no A-scan is bilinearly interpolated; cells outside the
//!   scanned field take the nearest edge value and are counted in
//!   [`SurfaceExtraction::outside_cells`].

use crate::error::{EngineError, Result};
use crate::model::heightfield::{Grid, Heightfield};
use crate::see::oct::volume::Volume;
use serde::{Deserialize, Serialize};

/// Settings of [`extract_surface_with`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExtractParams {
    /// Axial box-filter length (mm).
    pub axial_smooth_mm: f64,
    /// Lateral box-filter half-width (A-scans and B-scans).
    pub lateral_smooth: usize,
    /// Half-width of the lateral median on the height map (A-scans).
    pub median_radius: usize,
    /// Outlier rejection in robust standard deviations.
    pub outlier_k: f64,
}

impl Default for ExtractParams {
    fn default() -> Self {
        ExtractParams {
            axial_smooth_mm: 0.06,
            lateral_smooth: 1,
            median_radius: 2,
            outlier_k: 4.0,
        }
    }
}

impl ExtractParams {
    /// The defaults with the lateral filters given: box half-width `lateral_smooth` and
    /// median half-width `median_radius` (A-scans), as `[scan] extract_*` and rig.toml's
    /// `oct.extract_*` set them.
    pub fn with_filters(lateral_smooth: usize, median_radius: usize) -> Self {
        ExtractParams {
            lateral_smooth,
            median_radius,
            ..ExtractParams::default()
        }
    }
}

/// A surface found in a volume.
#[derive(Clone, Debug)]
pub struct SurfaceExtraction {
    /// The surface on the requested grid (tissue frame, z up, mm).
    pub surface: Heightfield,
    /// A lower bound of the true height per cell of the grid (mm), never above `surface`:
    /// on smooth tissue the cell mean less 3 sd of that mean (a single crossing's sd from
    /// the raw crossings' spread about their median); beside a wall or in a pit (raw
    /// crossings within the filters' reach spread over more than 6 sd) the lowest raw
    /// crossing, since the filters read such cells high (see
    /// `oct::tests::walls_read_high_and_the_lower_bound_holds_outside_narrow_pits`); on a
    /// [`blind`](Self::blind) cell at most the field's bottom.
    pub surface_low: Heightfield,
    /// Height per A-scan after filtering and hole filling (mm), `[iy * nx + ix]`.
    pub ascan_z_mm: Vec<f32>,
    /// Depth pixel (fractional) of the surface per A-scan.
    pub ascan_iz: Vec<f32>,
    /// Per grid cell: an A-scan it takes its height from saw no tissue anywhere in the
    /// field, so the surface there lies below the field's bottom and the height is a fill
    /// from the neighbours (see the module docs). The closed loop trusts its model's
    /// prediction over such a cell's height when the prediction is lower.
    pub blind: Vec<bool>,
    /// A-scans without a crossing (dark) before filling.
    pub dark_ascans: usize,
    /// A-scans dropped as outliers before filling.
    pub outliers: usize,
    /// Grid cells outside the scanned field (given the nearest edge value).
    pub outside_cells: usize,
    /// The intensity threshold used (smoothed units).
    pub threshold: f32,
}

/// Scratch of [`box_line`]: the line's values and their running sums.
#[derive(Default)]
struct LineScratch {
    buf: Vec<f32>,
    prefix: Vec<f64>,
}

/// Box filter along a strided line, in place.
fn box_line(data: &mut [f32], start: usize, stride: usize, n: usize, half: usize, s: &mut LineScratch) {
    if half == 0 || n < 2 {
        return;
    }
    s.buf.clear();
    s.buf.extend((0..n).map(|k| data[start + k * stride]));
    s.prefix.clear();
    s.prefix.push(0.0);
    for k in 0..n {
        let p = s.prefix[k] + s.buf[k] as f64;
        s.prefix.push(p);
    }
    for k in 0..n {
        let lo = k.saturating_sub(half);
        let hi = (k + half + 1).min(n);
        data[start + k * stride] = ((s.prefix[hi] - s.prefix[lo]) / (hi - lo) as f64) as f32;
    }
}

/// The volume smoothed by a separable box filter (axial half-width `hz` pixels, lateral
/// half-widths `hx`, `hy`). The axial and x passes run per B-scan (y slab), the y pass
/// per depth, in parallel; every line's arithmetic is the serial one, so the result is
/// the same bits on any thread count.
pub fn smooth(vol: &Volume, hx: usize, hy: usize, hz: usize) -> Vec<f32> {
    use rayon::prelude::*;
    let (nx, ny, nz) = (vol.nx, vol.ny, vol.nz);
    let mut d = vol.data.clone();
    let slab = nz * nx;
    if slab == 0 {
        return d;
    }
    d.par_chunks_mut(slab).for_each_init(LineScratch::default, |s, b| {
        for ix in 0..nx {
            box_line(b, ix, nx, nz, hz, s);
        }
        for iz in 0..nz {
            box_line(b, iz * nx, 1, nx, hx, s);
        }
    });
    if hy == 0 || ny < 2 {
        return d;
    }
    // The y pass: each depth's (y, x) plane gathered, filtered along y, written back.
    let planes: Vec<Vec<f32>> = (0..nz)
        .into_par_iter()
        .map_init(LineScratch::default, |s, iz| {
            let mut plane: Vec<f32> = (0..ny * nx).map(|j| d[(j / nx) * slab + iz * nx + j % nx]).collect();
            for ix in 0..nx {
                box_line(&mut plane, ix, nx, ny, hy, s);
            }
            plane
        })
        .collect();
    for (iz, plane) in planes.iter().enumerate() {
        for (j, &v) in plane.iter().enumerate() {
            d[(j / nx) * slab + iz * nx + j % nx] = v;
        }
    }
    d
}

/// Otsu's threshold of `values` (computed on their log), returned in linear units.
/// The logs, their range and the histogram are computed in parallel: each is exact in any
/// order (per-value logs, min and max, integer counts), so the threshold is the same bits
/// on any thread count.
pub fn otsu_log(values: &[f32]) -> f32 {
    use rayon::prelude::*;
    let logs: Vec<f32> = values.par_iter().map(|&v| v.max(1e-6).ln()).collect();
    let (lo, hi) = logs
        .par_iter()
        .fold(|| (f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)))
        .reduce(
            || (f32::INFINITY, f32::NEG_INFINITY),
            |(a, b), (c, d)| (a.min(c), b.max(d)),
        );
    if hi <= lo {
        return hi.exp();
    }
    const BINS: usize = 512;
    let w = (hi - lo) / BINS as f32;
    let hist = logs
        .par_chunks(1 << 14)
        .map(|c| {
            let mut h = [0u64; BINS];
            for &v in c {
                h[(((v - lo) / w) as usize).min(BINS - 1)] += 1;
            }
            h
        })
        .reduce(
            || [0u64; BINS],
            |mut a, b| {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                a
            },
        );
    (lo + (otsu_bin(&hist, logs.len()) as f32 + 1.0) * w).exp()
}

/// Otsu's split of a histogram of `n` values: the last bin of the lower class.
fn otsu_bin(hist: &[u64], n: usize) -> usize {
    let total = n as f64;
    let sum_all: f64 = hist.iter().enumerate().map(|(i, &c)| i as f64 * c as f64).sum();
    let (mut w0, mut s0, mut best, mut best_k) = (0.0f64, 0.0f64, -1.0f64, 0usize);
    for (k, &c) in hist.iter().enumerate() {
        w0 += c as f64;
        s0 += k as f64 * c as f64;
        let w1 = total - w0;
        if w0 == 0.0 || w1 == 0.0 {
            continue;
        }
        let (m0, m1) = (s0 / w0, (sum_all - s0) / w1);
        let between = w0 * w1 * (m0 - m1) * (m0 - m1);
        if between > best {
            best = between;
            best_k = k;
        }
    }
    best_k
}

/// Where along a smoothed profile the signal rises fastest within `[lo, hi]` (pixels,
/// fractional, parabolic peak of the central difference).
pub fn steepest_rise(profile: &[f32], lo: usize, hi: usize) -> Option<f64> {
    let n = profile.len();
    if n < 3 {
        return None;
    }
    let (lo, hi) = (lo.max(1), hi.min(n - 2));
    if lo > hi {
        return None;
    }
    let g = |k: usize| (profile[k + 1] - profile[k - 1]) as f64;
    let (mut best, mut bk) = (f64::NEG_INFINITY, lo);
    for k in lo..=hi {
        if g(k) > best {
            best = g(k);
            bk = k;
        }
    }
    if best <= 0.0 {
        return None;
    }
    let mut off = 0.0;
    if bk > 1 && bk + 2 < n {
        let (a, b, c) = (g(bk - 1), g(bk), g(bk + 1));
        let den = a - 2.0 * b + c;
        if den < 0.0 {
            off = (0.5 * (a - c) / den).clamp(-0.5, 0.5);
        }
    }
    Some(bk as f64 + off)
}

fn median(v: &mut [f32]) -> f32 {
    let m = v.len() / 2;
    *v.select_nth_unstable_by(m, |a, b| a.total_cmp(b)).1
}

/// Fills NaN cells of a row-major map by repeated averaging of valid 8-neighbours.
pub fn fill_holes(map: &mut [f32], nx: usize, ny: usize) -> usize {
    let mut holes = map.iter().filter(|v| v.is_nan()).count();
    let filled = holes;
    while holes > 0 {
        let prev = map.to_vec();
        let mut changed = 0;
        for iy in 0..ny {
            for ix in 0..nx {
                if !prev[iy * nx + ix].is_nan() {
                    continue;
                }
                let (mut s, mut c) = (0.0f64, 0usize);
                for jy in iy.saturating_sub(1)..(iy + 2).min(ny) {
                    for jx in ix.saturating_sub(1)..(ix + 2).min(nx) {
                        let v = prev[jy * nx + jx];
                        if !v.is_nan() {
                            s += v as f64;
                            c += 1;
                        }
                    }
                }
                if c > 0 {
                    map[iy * nx + ix] = (s / c as f64) as f32;
                    changed += 1;
                }
            }
        }
        if changed == 0 {
            break;
        }
        holes -= changed;
    }
    filled
}

/// The surface of `vol` on `grid` with the default settings (see the module docs).
pub fn extract_surface(vol: &Volume, grid: &Grid) -> Result<Heightfield> {
    Ok(extract_surface_with(vol, grid, &ExtractParams::default(), "volume")?.surface)
}

/// The surface of `vol` on `grid`; `source` names the volume in errors.
pub fn extract_surface_with(vol: &Volume, grid: &Grid, p: &ExtractParams, source: &str) -> Result<SurfaceExtraction> {
    vol.validate(std::path::Path::new(source))?;
    if grid.nx < 2 || grid.ny < 2 {
        return Err(EngineError::GridMismatch(format!(
            "surface grid must be at least 2×2, got {}×{}",
            grid.nx, grid.ny
        )));
    }
    let (nx, ny, nz) = (vol.nx, vol.ny, vol.nz);
    let hz = ((p.axial_smooth_mm / vol.spacing.z_mm) / 2.0).round() as usize;
    let hl = p.lateral_smooth;
    let s = smooth(vol, hl.min(nx / 2), hl.min(ny / 2), hz);
    let threshold = otsu_log(&s);
    // Noise statistics of the class below the threshold: a crossing counts only where the
    // signal stays 6 sd above that class's mean for a smoothing length (not a speckle blip,
    // not a scan of noise alone).
    let (mut n0, mut s0, mut q0) = (0.0f64, 0.0f64, 0.0f64);
    for &v in s.iter().filter(|&&v| v < threshold) {
        n0 += 1.0;
        s0 += v as f64;
        q0 += (v as f64) * (v as f64);
    }
    let m0 = if n0 > 0.0 { s0 / n0 } else { 0.0 };
    let sd0 = if n0 > 1.0 {
        (q0 / n0 - m0 * m0).max(0.0).sqrt()
    } else {
        0.0
    };
    let sustained = (m0 + 6.0 * sd0) as f32;
    let window = (2 * hz).max(2);
    let mut iz_map = vec![f32::NAN; nx * ny];
    // A-scans that never reach the threshold: no tissue in the field (see the module docs).
    let mut below_field = vec![false; nx * ny];
    let mut prof = vec![0.0f32; nz];
    for iy in 0..ny {
        for ix in 0..nx {
            for (iz, v) in prof.iter_mut().enumerate() {
                *v = s[(iy * nz + iz) * nx + ix];
            }
            let first = prof.iter().position(|&v| v >= threshold);
            below_field[iy * nx + ix] = first.is_none();
            if let Some(k) = first {
                if k == 0 {
                    continue; // tissue touches the top of the field: no interface seen
                }
                let run = &prof[k..(k + window + 1).min(nz)];
                if run.iter().sum::<f32>() / (run.len() as f32) < sustained {
                    continue;
                }
                let lo = k.saturating_sub(window);
                if let Some(f) = steepest_rise(&prof, lo, k + window) {
                    iz_map[iy * nx + ix] = f as f32;
                }
            }
        }
    }
    let dark = iz_map.iter().filter(|v| v.is_nan()).count();
    if dark == iz_map.len() {
        return Err(EngineError::InvalidField {
            path: source.to_string(),
            field: "intensities".into(),
            value: format!("threshold {threshold:.3}"),
            reason: "no A-scan shows a tissue surface (all dark, or tissue fills the top of the field)".into(),
        });
    }
    // Median filter and outlier rejection.
    let r = p.median_radius;
    let mut med = vec![f32::NAN; nx * ny];
    let mut win = Vec::new();
    for iy in 0..ny {
        for ix in 0..nx {
            win.clear();
            for jy in iy.saturating_sub(r)..(iy + r + 1).min(ny) {
                for jx in ix.saturating_sub(r)..(ix + r + 1).min(nx) {
                    let v = iz_map[jy * nx + jx];
                    if !v.is_nan() {
                        win.push(v);
                    }
                }
            }
            if !win.is_empty() {
                med[iy * nx + ix] = median(&mut win);
            }
        }
    }
    let mut dev: Vec<f32> = iz_map
        .iter()
        .zip(&med)
        .filter(|(a, b)| !a.is_nan() && !b.is_nan())
        .map(|(a, b)| (a - b).abs())
        .collect();
    let mad = if dev.is_empty() { 0.0 } else { median(&mut dev) };
    let limit = (p.outlier_k as f32 * 1.4826 * mad).max(1.0);
    // A single crossing's noise sd (mm), from the deviations of the raw crossings from
    // their median; at least one axial pixel / √12 (the quantisation).
    let sigma_a = ((1.4826 * mad) as f64 * vol.spacing.z_mm).max(vol.spacing.z_mm / 12f64.sqrt()) as f32;
    // Every crossing, outliers too, for the per-cell lower bound at walls and pits: the one
    // A-scan that lands in a pit narrower than the median's window reads far below its
    // neighbours and is rejected from the surface as an outlier, but it is the truth there
    // (and a spurious deep crossing only makes the bound safer).
    let heights = |iz_map: &[f32]| -> Vec<f32> {
        iz_map
            .iter()
            .map(|&iz| {
                if iz.is_nan() {
                    f32::NAN
                } else {
                    vol.z_mm(iz as f64) as f32
                }
            })
            .collect()
    };
    let all_z = heights(&iz_map);
    let mut outliers = 0;
    for (v, m) in iz_map.iter_mut().zip(&med) {
        if !v.is_nan() && (m.is_nan() || (*v - m).abs() > limit) {
            *v = f32::NAN;
            outliers += 1;
        }
    }
    // The crossings that survived the outlier test.
    let raw_z = heights(&iz_map);
    // The filtered map: surviving A-scans, holes filled.
    let mut filt = iz_map;
    if filt.iter().all(|v| v.is_nan()) {
        return Err(EngineError::InvalidField {
            path: source.to_string(),
            field: "intensities".into(),
            value: format!("{dark} dark A-scans, {outliers} outliers"),
            reason: "no consistent tissue surface in the scan".into(),
        });
    }
    fill_holes(&mut filt, nx, ny);
    let ascan_z: Vec<f32> = filt.iter().map(|&iz| vol.z_mm(iz as f64) as f32).collect();
    // Resample onto the grid.
    let amap = Grid {
        nx,
        ny,
        spacing_mm: vol.spacing.x_mm,
        origin_mm: [vol.origin_mm[0], vol.origin_mm[1]],
    };
    let [bx0, by0, bx1, by1] = vol.bounds_mm();
    let mut z = Vec::with_capacity(grid.len());
    let mut z_low = Vec::with_capacity(grid.len());
    let mut blind = Vec::with_capacity(grid.len());
    let bottom = vol.z_mm((nz - 1) as f64) as f32;
    let mut outside = 0;
    let half = 0.5 * grid.spacing_mm;
    // How far (A-scans) the lateral box filter and the median reach beyond a cell.
    let reach = hl + r;
    for iy in 0..grid.ny {
        for ix in 0..grid.nx {
            let (x, y) = (grid.x_mm(ix), grid.y_mm(iy));
            if x < bx0 - 1e-9 || x > bx1 + 1e-9 || y < by0 - 1e-9 || y > by1 + 1e-9 {
                outside += 1;
            }
            let fx = |v: f64| (v - vol.origin_mm[0]) / vol.spacing.x_mm;
            let fy = |v: f64| (v - vol.origin_mm[1]) / vol.spacing.y_mm;
            let jx0 = fx(x - half).ceil().max(0.0) as usize;
            let jx1 = fx(x + half).ceil().min(nx as f64).max(0.0) as usize;
            let jy0 = fy(y - half).ceil().max(0.0) as usize;
            let jy1 = fy(y + half).ceil().min(ny as f64).max(0.0) as usize;
            let (mut sum, mut cnt, mut unseen) = (0.0f64, 0usize, false);
            for jy in jy0..jy1 {
                for jx in jx0..jx1 {
                    sum += ascan_z[jy * nx + jx] as f64;
                    cnt += 1;
                    unseen |= below_field[jy * nx + jx];
                }
            }
            let zc = if cnt > 0 {
                (sum / cnt as f64) as f32
            } else {
                bilinear_xy(&amap, vol.spacing.y_mm, &ascan_z, x, y)
            };
            // Lower bound: on smooth tissue the cell mean less 3 sd of a mean of `cnt`
            // crossings; where the surviving crossings within the filters' reach spread over
            // more than 6 single-A-scan sd (a wall), or any crossing there, a rejected one
            // included, lies that far below the cell's value (a pit narrower than the
            // median's window), the lowest crossing within reach.
            let (mut lo_raw, mut hi_raw, mut lo_all) = (f32::INFINITY, f32::NEG_INFINITY, f32::INFINITY);
            let (kx0, kx1) = (jx0.saturating_sub(reach), (jx1 + reach).min(nx));
            let (ky0, ky1) = (jy0.saturating_sub(reach), (jy1 + reach).min(ny));
            if cnt == 0 {
                // An interpolated cell: blind if one of the A-scans around it is.
                let k = reach.max(1);
                let (ax0, ax1) = (jx0.saturating_sub(k), (jx1 + k).min(nx));
                for jy in jy0.saturating_sub(k)..(jy1 + k).min(ny) {
                    unseen |= below_field[jy * nx + ax0..jy * nx + ax1].iter().any(|&b| b);
                }
            }
            for jy in ky0..ky1 {
                for jx in kx0..kx1 {
                    let v = raw_z[jy * nx + jx];
                    if !v.is_nan() {
                        lo_raw = lo_raw.min(v);
                        hi_raw = hi_raw.max(v);
                    }
                    lo_all = lo_all.min(all_z[jy * nx + jx]);
                }
            }
            let smooth = zc - 3.0 * sigma_a / (cnt.max(1) as f32).sqrt();
            let lo = if hi_raw - lo_raw > 6.0 * sigma_a || zc - lo_all > 6.0 * sigma_a {
                // A rejected crossing below every survivor is one A-scan's reading (the
                // bottom of a pit narrower than the median's window): less its own 3 sd.
                let pit = if lo_all < lo_raw {
                    lo_all - 3.0 * sigma_a
                } else {
                    lo_raw
                };
                pit.min(zc)
            } else {
                smooth.min(zc)
            };
            z.push(zc);
            z_low.push(if unseen { lo.min(bottom) } else { lo });
            blind.push(unseen);
        }
    }
    let surface = Heightfield { grid: *grid, z_mm: z };
    surface.check_finite(source)?;
    Ok(SurfaceExtraction {
        surface,
        surface_low: Heightfield {
            grid: *grid,
            z_mm: z_low,
        },
        ascan_z_mm: ascan_z,
        ascan_iz: filt,
        blind,
        dark_ascans: dark,
        outliers,
        outside_cells: outside,
        threshold,
    })
}

/// Bilinear interpolation on a map with different x and y pitch (clamped).
fn bilinear_xy(g: &Grid, sy: f64, z: &[f32], x: f64, y: f64) -> f32 {
    let fx = ((x - g.origin_mm[0]) / g.spacing_mm).clamp(0.0, (g.nx - 1) as f64);
    let fy = ((y - g.origin_mm[1]) / sy).clamp(0.0, (g.ny - 1) as f64);
    let ix = (fx.floor() as usize).min(g.nx.saturating_sub(2));
    let iy = (fy.floor() as usize).min(g.ny.saturating_sub(2));
    let (tx, ty) = (fx - ix as f64, fy - iy as f64);
    let at = |a: usize, b: usize| z[b.min(g.ny - 1) * g.nx + a.min(g.nx - 1)] as f64;
    let a = at(ix, iy) + (at(ix + 1, iy) - at(ix, iy)) * tx;
    let b = at(ix, iy + 1) + (at(ix + 1, iy + 1) - at(ix, iy + 1)) * tx;
    (a + (b - a) * ty) as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng as _;

    /// The serial filter [`smooth`] replaced: every line in turn, in place.
    fn smooth_serial(vol: &Volume, hx: usize, hy: usize, hz: usize) -> Vec<f32> {
        let (nx, ny, nz) = (vol.nx, vol.ny, vol.nz);
        let mut d = vol.data.clone();
        let mut s = LineScratch::default();
        for iy in 0..ny {
            for ix in 0..nx {
                box_line(&mut d, iy * nz * nx + ix, nx, nz, hz, &mut s);
            }
            for iz in 0..nz {
                box_line(&mut d, (iy * nz + iz) * nx, 1, nx, hx, &mut s);
            }
        }
        for iz in 0..nz {
            for ix in 0..nx {
                box_line(&mut d, iz * nx + ix, nz * nx, ny, hy, &mut s);
            }
        }
        d
    }

    #[test]
    fn otsu_separates_two_populations_and_is_the_serial_threshold() {
        let mut rng = crate::rng::rng_for(4, "otsu", 0);
        // Dark background (log-uniform around 0.05) and bright tissue (around 2), 200 k values.
        let v: Vec<f32> = (0..200_000)
            .map(|i| if i % 3 == 0 { 2.0 } else { 0.05 } * rng.random_range(0.6..1.6f32))
            .collect();
        let t = otsu_log(&v);
        assert!(t > 0.08 && t < 1.2, "{t}");
        // The serial threshold: logs, range and histogram in order.
        let logs: Vec<f32> = v.iter().map(|&x| x.max(1e-6).ln()).collect();
        let (lo, hi) = logs
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
        let w = (hi - lo) / 512.0;
        let mut hist = [0u64; 512];
        logs.iter().for_each(|&x| hist[(((x - lo) / w) as usize).min(511)] += 1);
        let best_k = otsu_bin(&hist, logs.len());
        assert_eq!(t.to_bits(), (lo + (best_k as f32 + 1.0) * w).exp().to_bits());
    }

    #[test]
    fn the_parallel_smoothing_is_the_serial_one_bit_for_bit() {
        let mut rng = crate::rng::rng_for(3, "smooth", 0);
        for (nx, ny, nz, h) in [(17, 11, 40, [2, 1, 3]), (5, 9, 7, [0, 4, 1]), (8, 1, 12, [1, 1, 0])] {
            let vol = Volume {
                nx,
                ny,
                nz,
                spacing: Default::default(),
                origin_mm: [0.0; 3],
                data: (0..nx * ny * nz).map(|_| rng.random_range(0.0..3.0f32)).collect(),
            };
            let want = smooth_serial(&vol, h[0], h[1], h[2]);
            let got = smooth(&vol, h[0], h[1], h[2]);
            assert!(
                want.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits()),
                "{nx}×{ny}×{nz} {h:?}"
            );
            assert_ne!(got, vol.data, "it filtered");
        }
    }
}
