//! Subsurface segmentation (SPEC §7): RANSAC plane for the top surface, DBSCAN on the
//! bright voxels beneath it, each cluster's top surface interpolated and raised by the
//! clearance margin into the constraint heightfield.
//!
//! Choices, written down:
//! - **Analysis blocks.** A-scans are averaged in lateral blocks of about `block_mm`
//!   (speckle reduction, and a point count DBSCAN can handle at the paper's resolution),
//!   each widened by one A-scan and B-scan per side so that at least 3 × 3 looks are
//!   averaged whatever the pitch.
//! - **Bright.** Tissue backscatter falls with depth, so brightness is judged against the
//!   tissue at the same depth below the surface: a block voxel is bright when it exceeds
//!   the median of all blocks at that depth by `bright_k` robust standard deviations
//!   (1.4826 MAD). A structure covers a minority of the field at any depth, so the median
//!   is the tissue's. Voxels less than `skip_mm` below the extracted surface or the RANSAC
//!   plane are not candidates (the surface's own bright layer).
//! - **Clusters.** DBSCAN (`petal-clustering`) with `eps_mm` and `min_points` (SPEC §7:
//!   0.3 mm, 15) on the bright voxels, axially decimated to about the block size.
//! - **Top surface.** Per block of a cluster, the steepest rise of the block's smoothed
//!   profile within one block height of its topmost bright voxel (sub-pixel); tops that
//!   disagree with their neighbours by more than 4 robust sd are dropped.
//! - **Interpolant.** Sibson's C1 natural-neighbour interpolation (the `spade` crate,
//!   gradients estimated from the triangulation) of the top points; a C1 interpolant like
//!   the paper's Clough–Tocher, from a well-kept crate.
//! - **Uncertainty allowance.** The constraint is raised by `3 σ_top` (σ_top: robust sd of
//!   the top points about their neighbourhood median, i.e. the measurement's own noise) and
//!   grown laterally (grey dilation) by `lateral_allowance_mm` plus one block, so the
//!   segmented footprint covers the true one and a lateral registration error of that
//!   size cannot expose the structure. It is part of the result, not hidden in the margin.
//! - **Hidden flanks.** A steep flank reflects too little to be seen (a ball's sides). Beyond
//!   the visible footprint the top is extrapolated along the tangent plane of the nearest
//!   visible top point (a least-squares plane through the top points within `eps_mm`) —
//!   an upper bound for a convex structure — for at most `extend_mm`
//!   and not below the bottom of the scanned field. This over-covers the flank (the safe
//!   side) rather than leave a hidden flank unprotected.
//! - **Shadow bound** (`shadow_bound`, on by default). An opaque structure (the paper's
//!   steel bearing; a blood vessel attenuates as strongly) shadows everything beneath
//!   its surface, its dim hidden flank too. So where the A-scans above a hidden cell show
//!   tissue, and nothing bright or dark, down to some depth, the structure lies below it:
//!   the extrapolated top is lowered to that depth, and a cell whose A-scans show tissue
//!   to the field's bottom is not protected. Besides a thin vessel the tangent plane alone
//!   protected about 1 mm of healthy tissue each side. Judged against the tissue's median
//!   at the same depth and the noise floor of the air above the surface; where the two
//!   are no longer 8 noise sd apart the column ends (the bound stays there). A structure
//!   that lets light through (no shadow) needs it off.

use crate::error::{EngineError, Result};
use crate::model::heightfield::Grid;
use crate::rng::rng_for;
use crate::see::oct::extract::{steepest_rise, SurfaceExtraction};
use crate::see::oct::volume::Volume;
use ndarray::Array2;
use petal_clustering::{Dbscan, Fit};
use petal_neighbors::distance::Euclidean;
use rand::Rng as _;
use serde::{Deserialize, Serialize};
use spade::{DelaunayTriangulation, HasPosition, Point2, Triangulation};

/// Settings of [`segment_structures`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SegmentParams {
    /// Lateral analysis block (mm).
    pub block_mm: f64,
    /// Candidates start this far below the surface (mm).
    pub skip_mm: f64,
    /// Brightness threshold in robust sd above the tissue at the same depth.
    pub bright_k: f64,
    /// DBSCAN neighbourhood radius (mm).
    pub eps_mm: f64,
    /// DBSCAN minimum points.
    pub min_points: usize,
    /// RANSAC iterations.
    pub ransac_iters: usize,
    /// RANSAC inlier distance (mm).
    pub ransac_tol_mm: f64,
    /// Clearance margin added to the structure's top (mm).
    pub margin_mm: f64,
    /// Lateral uncertainty the constraint is grown by (mm), e.g. the scan's repositioning
    /// error.
    pub lateral_allowance_mm: f64,
    /// How far beyond the visible footprint the top is extrapolated (mm).
    pub extend_mm: f64,
    /// Bound a hidden flank by the depth down to which tissue is seen in the A-scans
    /// above it (an opaque structure shadows everything beneath its surface). Off for
    /// structures that do not shadow.
    pub shadow_bound: bool,
    /// Seed of the RANSAC sampling.
    pub seed: u64,
}

impl Default for SegmentParams {
    fn default() -> Self {
        SegmentParams {
            block_mm: 0.05,
            skip_mm: 0.1,
            bright_k: 6.0,
            eps_mm: 0.3,
            min_points: 15,
            ransac_iters: 200,
            ransac_tol_mm: 0.1,
            margin_mm: 0.2,
            lateral_allowance_mm: 0.1,
            extend_mm: 1.0,
            shadow_bound: true,
            seed: 0,
        }
    }
}

/// One segmented structure.
#[derive(Clone, Debug)]
pub struct SegmentedStructure {
    /// Bright voxels in the cluster.
    pub voxels: usize,
    /// Top-surface points `[x, y, z]` (mm).
    pub top_points: Vec<[f64; 3]>,
    /// Highest top point (mm).
    pub top_mm: f64,
    /// Robust sd of the top points about their neighbourhood (mm).
    pub top_sd_mm: f64,
}

/// The result of [`segment_structures`].
#[derive(Clone, Debug)]
pub struct Segmentation {
    /// RANSAC plane of the top surface: `z = a x + b y + c`, `[a, b, c]`.
    pub plane: [f64; 3],
    /// Structures found (largest first).
    pub structures: Vec<SegmentedStructure>,
    /// Constraint heightfield on the grid (`-inf` off-structure).
    pub constraint: Vec<f32>,
    /// The height allowance added besides the margin (mm): 3 σ_top of the noisiest
    /// structure.
    pub allowance_mm: f64,
    /// Bright voxels found (all clusters and noise).
    pub bright_voxels: usize,
    /// Height of the bottom of the scanned field, where extrapolation stops (mm).
    pub floor_z_mm: f64,
}

struct TopPoint {
    pos: Point2<f64>,
    z: f64,
}
impl HasPosition for TopPoint {
    type Scalar = f64;
    fn position(&self) -> Point2<f64> {
        self.pos
    }
}

/// Least-squares plane `z = a x + b y + c` through points.
fn lsq_plane(pts: &[[f64; 3]]) -> Option<[f64; 3]> {
    let n = pts.len() as f64;
    if pts.len() < 3 {
        return None;
    }
    let m = pts
        .iter()
        .fold([0.0; 3], |a, p| [a[0] + p[0] / n, a[1] + p[1] / n, a[2] + p[2] / n]);
    let (mut sxx, mut sxy, mut syy, mut sxz, mut syz) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for p in pts {
        let (x, y, z) = (p[0] - m[0], p[1] - m[1], p[2] - m[2]);
        sxx += x * x;
        sxy += x * y;
        syy += y * y;
        sxz += x * z;
        syz += y * z;
    }
    let det = sxx * syy - sxy * sxy;
    if det.abs() < 1e-18 {
        return None;
    }
    let a = (sxz * syy - syz * sxy) / det;
    let b = (syz * sxx - sxz * sxy) / det;
    Some([a, b, m[2] - a * m[0] - b * m[1]])
}

/// RANSAC plane through points, refitted by least squares on the inliers.
pub fn ransac_plane(pts: &[[f64; 3]], iters: usize, tol_mm: f64, seed: u64) -> Option<[f64; 3]> {
    if pts.len() < 3 {
        return None;
    }
    let mut rng = rng_for(seed, "oct-ransac", 0);
    let (mut best, mut best_n) = (None, 0usize);
    for _ in 0..iters.max(1) {
        let s: Vec<[f64; 3]> = (0..3).map(|_| pts[rng.random_range(0..pts.len())]).collect();
        let Some(pl) = lsq_plane(&s) else { continue };
        let n = pts
            .iter()
            .filter(|p| (p[2] - (pl[0] * p[0] + pl[1] * p[1] + pl[2])).abs() < tol_mm)
            .count();
        if n > best_n {
            best_n = n;
            best = Some(pl);
        }
    }
    let pl = best.or_else(|| lsq_plane(pts))?;
    let inl: Vec<[f64; 3]> = pts
        .iter()
        .copied()
        .filter(|p| (p[2] - (pl[0] * p[0] + pl[1] * p[1] + pl[2])).abs() < tol_mm)
        .collect();
    lsq_plane(&inl).or(Some(pl))
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let m = v.len() / 2;
    *v.select_nth_unstable_by(m, |a, b| a.total_cmp(b)).1
}

/// Segments the structures beneath the surface of `vol` and builds the constraint on
/// `grid` (see the module docs). `surf` is [`crate::see::oct::extract_surface_with`]'s result
/// for the same volume.
pub fn segment_structures(
    vol: &Volume,
    surf: &SurfaceExtraction,
    grid: &Grid,
    p: &SegmentParams,
) -> Result<Segmentation> {
    let (nx, ny, nz) = (vol.nx, vol.ny, vol.nz);
    if surf.ascan_z_mm.len() != nx * ny {
        return Err(EngineError::GridMismatch(format!(
            "surface has {} A-scans, volume {}",
            surf.ascan_z_mm.len(),
            nx * ny
        )));
    }
    // RANSAC plane on (a subsample of) the A-scan surface points.
    let stride = ((nx * ny) / 4000).max(1);
    let spts: Vec<[f64; 3]> = (0..nx * ny)
        .step_by(stride)
        .map(|i| [vol.x_mm(i % nx), vol.y_mm(i / nx), surf.ascan_z_mm[i] as f64])
        .collect();
    let plane = ransac_plane(&spts, p.ransac_iters, p.ransac_tol_mm, p.seed).ok_or_else(|| {
        EngineError::GridMismatch("cannot fit a plane to the scanned surface (collinear A-scans)".into())
    })?;
    // Blocks.
    let bx = ((p.block_mm / vol.spacing.x_mm).round() as usize).clamp(1, nx);
    let by = ((p.block_mm / vol.spacing.y_mm).round() as usize).clamp(1, ny);
    let (mx, my) = (nx.div_ceil(bx), ny.div_ceil(by));
    let hz = ((0.06 / vol.spacing.z_mm) / 2.0).round() as usize;
    let bz = ((p.block_mm / vol.spacing.z_mm).round() as usize).max(1);
    let mut prof = vec![0.0f32; mx * my * nz];
    let mut btop = vec![0.0f64; mx * my]; // surface depth pixel of the block (deepest of plane/surface)
    let mut bxy = vec![[0.0f64; 2]; mx * my];
    // Block by block, in parallel: each block writes only its own profile, top and centre,
    // with the serial arithmetic (each depth's sum over the block's A-scans in the same
    // (y, x) order), so the same bits on any thread count.
    use rayon::prelude::*;
    prof.par_chunks_mut(nz.max(1))
        .zip(btop.par_iter_mut().zip(bxy.par_iter_mut()))
        .enumerate()
        .for_each(|(b, (line, (top, xy)))| {
            let (jx, jy) = (b % mx, b / mx);
            let (ix0, ix1) = (jx * bx, ((jx + 1) * bx).min(nx));
            let (iy0, iy1) = (jy * by, ((jy + 1) * by).min(ny));
            let cnt = ((ix1 - ix0) * (iy1 - iy0)) as f32;
            // Intensities: the block widened by one A-scan / B-scan each side (at least
            // 3 × 3 looks averaged against speckle, whatever the pitch). Depth in the middle
            // loop, so the A-scans of a B-scan row are read in memory order.
            let (wx0, wx1) = (ix0.saturating_sub(1), (ix1 + 1).min(nx));
            let (wy0, wy1) = (iy0.saturating_sub(1), (iy1 + 1).min(ny));
            let wcnt = ((wx1 - wx0) * (wy1 - wy0)) as f32;
            for iy in wy0..wy1 {
                for (iz, v) in line.iter_mut().enumerate() {
                    for ix in wx0..wx1 {
                        *v += vol.at(ix, iy, iz) / wcnt;
                    }
                }
            }
            let (mut sx, mut sy, mut siz) = (0.0, 0.0, f64::NEG_INFINITY);
            for iy in iy0..iy1 {
                for ix in ix0..ix1 {
                    let (x, y) = (vol.x_mm(ix), vol.y_mm(iy));
                    sx += x;
                    sy += y;
                    let zs = (surf.ascan_z_mm[iy * nx + ix] as f64).min(plane[0] * x + plane[1] * y + plane[2]);
                    siz = siz.max((vol.origin_mm[2] - zs) / vol.spacing.z_mm);
                }
            }
            *xy = [sx / cnt as f64, sy / cnt as f64];
            *top = siz;
            // Axial box smoothing of the block profile.
            let src = line.to_vec();
            let mut pre = vec![0.0f64; nz + 1];
            for k in 0..nz {
                pre[k + 1] = pre[k] + src[k] as f64;
            }
            for (k, v) in line.iter_mut().enumerate() {
                let (lo, hi) = (k.saturating_sub(hz), (k + hz + 1).min(nz));
                *v = ((pre[hi] - pre[lo]) / (hi - lo) as f64) as f32;
            }
        });
    // Depth-wise tissue statistics (depth below the block's surface, in pixels).
    let skip_px = (p.skip_mm / vol.spacing.z_mm).ceil() as i64;
    let mut by_depth: Vec<Vec<f64>> = vec![Vec::new(); nz];
    for b in 0..mx * my {
        let top = btop[b].ceil() as i64;
        for iz in (top + skip_px).max(0) as usize..nz {
            by_depth[(iz as i64 - top) as usize].push(prof[b * nz + iz] as f64);
        }
    }
    let stats: Vec<(f64, f64)> = by_depth
        .into_iter()
        .map(|mut v| {
            if v.len() < 8 {
                return (f64::INFINITY, 0.0);
            }
            let m = median(&mut v);
            let mut dev: Vec<f64> = v.iter().map(|x| (x - m).abs()).collect();
            (m, 1.4826 * median(&mut dev))
        })
        .collect();
    // Nothing below the scanned field is seen.
    let floor_z = vol.z_mm(nz as f64 - 1.0);
    let clear = if p.shadow_bound {
        clear_heights(
            vol,
            &prof,
            &btop,
            &stats,
            [mx, my],
            [skip_px.max(0) as usize, hz, bz],
            p.bright_k,
        )
    } else {
        None
    };
    // Bright voxels, axially decimated.
    let mut pts: Vec<[f64; 3]> = Vec::new();
    let mut pblock: Vec<(usize, usize)> = Vec::new();
    for b in 0..mx * my {
        let top = btop[b].ceil() as i64;
        let mut iz = (top + skip_px).max(0) as usize;
        while iz < nz {
            let (m, sd) = stats[(iz as i64 - top) as usize];
            let v = prof[b * nz + iz] as f64;
            if v > m + p.bright_k * sd.max(1e-6) {
                pts.push([bxy[b][0], bxy[b][1], vol.z_mm(iz as f64)]);
                pblock.push((b, iz));
                iz += bz;
            } else {
                iz += 1;
            }
        }
    }
    let bright_voxels = pts.len();
    let mut structures = Vec::new();
    if !pts.is_empty() {
        let arr = Array2::from_shape_vec((pts.len(), 3), pts.iter().flatten().copied().collect())
            .map_err(|e| EngineError::GridMismatch(e.to_string()))?;
        let (clusters, _noise) = Dbscan::new(p.eps_mm, p.min_points, Euclidean::default()).fit(&arr, None);
        let mut cl: Vec<Vec<usize>> = clusters.into_values().collect();
        cl.sort_by_key(|c| std::cmp::Reverse((c.len(), c.iter().min().copied().unwrap_or(0))));
        for members in cl {
            // Topmost bright voxel per block, refined to the steepest rise.
            let mut top_iz: std::collections::BTreeMap<usize, usize> = Default::default();
            for &i in &members {
                let (b, iz) = pblock[i];
                let e = top_iz.entry(b).or_insert(iz);
                *e = (*e).min(iz);
            }
            let mut tops: Vec<(usize, [f64; 3])> = Vec::new();
            for (&b, &iz) in &top_iz {
                let line = &prof[b * nz..(b + 1) * nz];
                let lo = iz.saturating_sub(2 * bz).max(btop[b].ceil() as usize + 1);
                if let Some(f) = steepest_rise(line, lo, iz + bz) {
                    tops.push((b, [bxy[b][0], bxy[b][1], vol.z_mm(f)]));
                }
            }
            // Neighbourhood consistency: drop tops far from their neighbours' median.
            let at: std::collections::HashMap<usize, f64> = tops.iter().map(|(b, t)| (*b, t[2])).collect();
            let resid: Vec<f64> = tops
                .iter()
                .map(|(b, t)| {
                    let (jx, jy) = ((b % mx) as i64, (b / mx) as i64);
                    let mut nb: Vec<f64> = Vec::new();
                    for dy in -2..=2i64 {
                        for dx in -2..=2i64 {
                            if (dx, dy) == (0, 0) || jx + dx < 0 || jy + dy < 0 || jx + dx >= mx as i64 {
                                continue;
                            }
                            if let Some(z) = at.get(&(((jy + dy) * mx as i64 + jx + dx) as usize)) {
                                nb.push(*z);
                            }
                        }
                    }
                    if nb.len() < 3 {
                        f64::NAN
                    } else {
                        t[2] - median(&mut nb)
                    }
                })
                .collect();
            let mut absr: Vec<f64> = resid.iter().filter(|r| r.is_finite()).map(|r| r.abs()).collect();
            let sd = 1.4826 * median(&mut absr);
            let keep: Vec<[f64; 3]> = tops
                .iter()
                .zip(&resid)
                .filter(|(_, r)| r.is_finite() && r.abs() <= 4.0 * sd.max(vol.spacing.z_mm))
                .map(|((_, t), _)| *t)
                .collect();
            if keep.len() < 3 {
                continue;
            }
            let top_mm = keep.iter().map(|t| t[2]).fold(f64::NEG_INFINITY, f64::max);
            structures.push(SegmentedStructure {
                voxels: members.len(),
                top_points: keep,
                top_mm,
                top_sd_mm: sd,
            });
        }
    }
    let allowance_mm = 3.0 * structures.iter().map(|s| s.top_sd_mm).fold(0.0, f64::max);
    let mut constraint = vec![f32::NEG_INFINITY; grid.len()];
    for s in &structures {
        let mut tri: DelaunayTriangulation<TopPoint> = DelaunayTriangulation::new();
        for t in &s.top_points {
            tri.insert(TopPoint {
                pos: Point2::new(t[0], t[1]),
                z: t[2],
            })
            .map_err(|e| EngineError::GridMismatch(format!("cannot triangulate the structure's top: {e:?}")))?;
        }
        let nn = tri.natural_neighbor();
        let grads = nn.estimate_gradients(|v| v.data().z);
        let mut c = vec![f32::NEG_INFINITY; grid.len()];
        for iy in 0..grid.ny {
            for ix in 0..grid.nx {
                let q = Point2::new(grid.x_mm(ix), grid.y_mm(iy));
                let z = if let Some(z) = nn.interpolate_gradient(|v| v.data().z, &grads, 1.0, q) {
                    // The C1 interpolant may undershoot between points; never below the
                    // C0 natural-neighbour value.
                    let z0 = nn.interpolate(|v| v.data().z, q).unwrap_or(z);
                    z.max(z0)
                } else {
                    // Outside the visible footprint: the tangent plane of the nearest
                    // visible top point (an upper bound on a convex structure's hidden
                    // flank), down to what the scan can see, at most `extend_mm` out.
                    let Some(v) = tri.nearest_neighbor(q) else { continue };
                    let pv = v.position();
                    // Tangent plane from a least-squares plane through the top points
                    // within eps of the nearest one (robust to a single noisy point).
                    let near: Vec<[f64; 3]> = s
                        .top_points
                        .iter()
                        .filter(|t| (t[0] - pv.x).hypot(t[1] - pv.y) <= p.eps_mm)
                        .copied()
                        .collect();
                    let g = lsq_plane(&near).map_or_else(|| grads(v), |pl| [pl[0], pl[1]]);
                    let d = ((q.x - pv.x).powi(2) + (q.y - pv.y).powi(2)).sqrt();
                    let z = v.data().z + g[0] * (q.x - pv.x) + g[1] * (q.y - pv.y);
                    if d > p.extend_mm || z < floor_z {
                        continue;
                    }
                    let z = z.min(v.data().z);
                    // Tissue seen down to `cz` above this cell: the structure lies lower.
                    match &clear {
                        Some(cl) => match cell_clear(cl, vol, [bx, by, mx], q.x, q.y, grid.spacing_mm) {
                            Some(cz) if cz <= floor_z => continue,
                            Some(cz) => z.min(cz),
                            None => z,
                        },
                        None => z,
                    }
                };
                c[grid.index(ix, iy)] = (z + p.margin_mm + allowance_mm) as f32;
            }
        }
        let r = p.lateral_allowance_mm + p.block_mm.max(vol.spacing.x_mm.max(vol.spacing.y_mm));
        let grown = dilate(grid, &c, r);
        for (a, b) in constraint.iter_mut().zip(grown) {
            *a = a.max(b);
        }
    }
    Ok(Segmentation {
        plane,
        structures,
        constraint,
        allowance_mm,
        bright_voxels,
        floor_z_mm: floor_z,
    })
}

/// Per analysis block, the height down to which the block's A-scans show tissue and
/// nothing else (`None` when the air above the surface gives no noise floor to judge by).
/// `px`: the skipped layer under the surface, the axial smoothing half-width and the block
/// height, in depth pixels.
///
/// From the block's surface down, the column ends at the first bright pixel (the
/// tissue's median at that depth plus `bright_k` robust sd: a structure's top), at the
/// start of the first run of dark pixels (below halfway from the noise floor to the
/// tissue's median; a run of a smoothing width and a block height, since a shadow stays
/// dark, so speckle does not end it), or where tissue and noise floor are no longer 8
/// noise sd apart. The height returned lies a smoothing half-width, a block height (a top
/// reflection too dim to be bright, above its shadow) and a pixel above that pixel: an
/// opaque structure in the block lies below it; the surface itself where the column ends
/// at once (the skipped layer under the surface is not looked at). `-inf` where tissue is
/// seen down to the field's bottom.
fn clear_heights(
    vol: &Volume,
    prof: &[f32],
    btop: &[f64],
    stats: &[(f64, f64)],
    [mx, my]: [usize; 2],
    px: [usize; 3],
    bright_k: f64,
) -> Option<Vec<f64>> {
    let nz = vol.nz;
    let [skip_px, hz, bz] = px;
    // A shadow is dark to the field's bottom: a run of this many dark pixels, not one.
    let run = 2 * hz + 1 + bz;
    // The noise floor: smoothed air, at least a smoothing width and the skip above the surface.
    let mut air: Vec<f64> = Vec::new();
    for b in 0..mx * my {
        let top = btop[b].floor() as i64 - (skip_px + 2 * hz) as i64;
        for iz in 0..top.clamp(0, nz as i64) as usize {
            air.push(prof[b * nz + iz] as f64);
        }
    }
    if air.len() < 64 {
        return None;
    }
    let bg = median(&mut air);
    let mut dev: Vec<f64> = air.iter().map(|x| (x - bg).abs()).collect();
    let bg_sd = (1.4826 * median(&mut dev)).max(1e-6);
    Some(
        (0..mx * my)
            .map(|b| {
                let top = btop[b].ceil() as i64;
                let start = (top + skip_px as i64).max(0) as usize;
                let mut iz = start;
                let mut dark = 0usize;
                while iz < nz {
                    let (m, sd) = stats[(iz as i64 - top) as usize];
                    let v = prof[b * nz + iz] as f64;
                    if !(m.is_finite() && m - bg > 8.0 * bg_sd) || v > m + bright_k * sd {
                        break;
                    }
                    dark = if v < 0.5 * (bg + m) { dark + 1 } else { 0 };
                    if dark >= run {
                        iz -= run - 1;
                        break;
                    }
                    iz += 1;
                }
                if iz >= nz {
                    f64::NEG_INFINITY
                } else if iz <= start + hz {
                    // Dark or bright from the first pixel looked at: the structure may lie
                    // anywhere below the surface, within the skipped layer too.
                    vol.z_mm(btop[b])
                } else {
                    vol.z_mm(iz as f64 - (hz + bz) as f64 - 1.0)
                }
            })
            .collect(),
    )
}

/// The least tight of the clear heights of the blocks under the grid cell centred at
/// `(x, y)` of pitch `cell_mm` (`None` when no A-scan lies under it).
fn cell_clear(clear: &[f64], vol: &Volume, [bx, by, mx]: [usize; 3], x: f64, y: f64, cell_mm: f64) -> Option<f64> {
    let h = 0.5 * cell_mm;
    let span = |c: f64, o: f64, s: f64, n: usize| {
        let lo = ((c - h - o) / s).ceil().max(0.0) as usize;
        let hi = (((c + h - o) / s).floor() as i64).min(n as i64 - 1);
        (lo, hi)
    };
    let (ix0, ix1) = span(x, vol.origin_mm[0], vol.spacing.x_mm, vol.nx);
    let (iy0, iy1) = span(y, vol.origin_mm[1], vol.spacing.y_mm, vol.ny);
    let mut best: Option<f64> = None;
    for iy in iy0 as i64..=iy1 {
        for ix in ix0 as i64..=ix1 {
            let c = clear[(iy as usize / by) * mx + ix as usize / bx];
            best = Some(best.map_or(c, |b: f64| b.max(c)));
        }
    }
    best
}

/// Grey dilation: each cell takes the largest value within `radius_mm` (`-inf` ignored).
pub fn dilate(grid: &Grid, c: &[f32], radius_mm: f64) -> Vec<f32> {
    let r = (radius_mm / grid.spacing_mm).floor() as i64;
    let r2 = (radius_mm / grid.spacing_mm).powi(2) + 1e-9;
    let (nx, ny) = (grid.nx as i64, grid.ny as i64);
    let mut out = c.to_vec();
    for iy in 0..ny {
        for ix in 0..nx {
            let mut m = f32::NEG_INFINITY;
            for dy in -r..=r {
                for dx in -r..=r {
                    let (jx, jy) = (ix + dx, iy + dy);
                    if jx >= 0 && jy >= 0 && jx < nx && jy < ny && ((dx * dx + dy * dy) as f64) <= r2 {
                        m = m.max(c[(jy * nx + jx) as usize]);
                    }
                }
            }
            out[(iy * nx + ix) as usize] = m;
        }
    }
    out
}
