//! A shot's footprint: the grid cells it can touch, as a row range and one column
//! interval per row, so the kernels loop over those cells only. WGSL twin:
//! `footprint_new` and `footprint_row` in `shaders/common.wgsl`.

use super::{GridInfo, KernelShot};
use crate::model::kernel_math::{ceil_f32, floor_f32};

/// The cells a shot can touch on a surface whose heights lie in `[z_lo, z_hi]`.
///
/// A surface point at height `z` is at least `|v_z| h` from the beam axis, where `h` is its
/// lateral distance from the point where the axis crosses height `z`. Those crossing points
/// for `z` in `[z_lo, z_hi]` form a segment, so every cell the shot cuts lies within
/// `R = r_max / |v_z|` of that segment (a capsule). [`Footprint::row`] gives each row's
/// column interval of the capsule's conservative hull; `iy0..=iy1` its row range.
#[derive(Clone, Copy, Debug)]
pub struct Footprint {
    /// Segment start and direction (mm): `s(l) = s0 + l d`, `l` in [0, 1].
    s0: [f32; 2],
    d: [f32; 2],
    /// Capsule radius (mm), rounding margin included.
    radius: f32,
    /// Inclusive row range.
    pub iy0: u32,
    /// Inclusive row range.
    pub iy1: u32,
}

impl Footprint {
    /// The footprint of shot `s`, or `None` when it cuts nothing or misses the grid.
    #[inline(always)]
    pub fn new(g: &GridInfo, s: &KernelShot, z_lo: f32, z_hi: f32) -> Option<Footprint> {
        if s.r_max2 <= 0.0 {
            return None;
        }
        let vz = s.dir[2].min(-1e-3); // points into the tissue: v_z < 0
        let at = |z: f32| {
            let t = (z - s.aim[2]) / vz;
            [s.aim[0] + t * s.dir[0], s.aim[1] + t * s.dir[1]]
        };
        let (a, b) = (at(z_lo.min(s.aim[2])), at(z_hi.max(s.aim[2])));
        // A small margin for rounding; the exactness test checks it against a full-grid pass.
        let radius = s.r_max2.sqrt() / -vz + 1e-3 * g.spacing_mm;
        let y_lo = a[1].min(b[1]) - radius;
        let y_hi = a[1].max(b[1]) + radius;
        let fy0 = ceil_f32((y_lo - g.origin_y_mm) / g.spacing_mm).max(0.0);
        let fy1 = floor_f32((y_hi - g.origin_y_mm) / g.spacing_mm).min((g.ny - 1) as f32);
        if fy1 < fy0 {
            return None;
        }
        Some(Footprint {
            s0: a,
            d: [b[0] - a[0], b[1] - a[1]],
            radius,
            iy0: fy0 as u32,
            iy1: fy1 as u32,
        })
    }

    /// Inclusive column range of every row together (a conservative bound of
    /// [`Footprint::row`]'s; `x1 < x0` when it misses the grid).
    #[inline(always)]
    pub fn columns(&self, g: &GridInfo) -> (u32, u32) {
        let (xa, xb) = (self.s0[0], self.s0[0] + self.d[0]);
        let fx0 = ceil_f32((xa.min(xb) - self.radius - g.origin_x_mm) / g.spacing_mm).max(0.0);
        let fx1 = floor_f32((xa.max(xb) + self.radius - g.origin_x_mm) / g.spacing_mm).min((g.nx - 1) as f32);
        if fx1 < fx0 {
            (1, 0)
        } else {
            (fx0 as u32, fx1 as u32)
        }
    }

    /// Inclusive column range of row `iy` (at height `y`), or `None` when the row misses.
    #[inline(always)]
    pub fn row(&self, g: &GridInfo, y: f32) -> Option<(u32, u32)> {
        let (fx0, fx1, miss) = self.span(g, y);
        (!miss).then_some((fx0 as u32, fx1 as u32))
    }

    /// [`Footprint::row`] for the `R` rows `iy..iy + R` at once, lane by lane, so the rows
    /// run side by side in vector registers; `(1, 0)` where a row misses or lies past the
    /// footprint. (Loops, not `array::from_fn`: a closure does not inherit a caller's
    /// target features.)
    #[inline(always)]
    pub fn rows<const R: usize>(&self, g: &GridInfo, iy: u32) -> [(u32, u32); R] {
        let (mut fx0, mut fx1, mut miss) = ([0f32; R], [0f32; R], [false; R]);
        for k in 0..R {
            let y = g.origin_y_mm + (iy + k as u32) as f32 * g.spacing_mm;
            (fx0[k], fx1[k], miss[k]) = self.span(g, y);
            miss[k] |= iy + k as u32 > self.iy1;
        }
        let mut out = [(1u32, 0u32); R];
        for k in 0..R {
            if !miss[k] {
                out[k] = (fx0[k] as u32, fx1[k] as u32);
            }
        }
        out
    }

    /// Row `y`'s column range as floats and whether the row misses, without branches (the
    /// values of a missed row are meaningless).
    #[inline(always)]
    fn span(&self, g: &GridInfo, y: f32) -> (f32, f32, bool) {
        // Clip the segment to the part within `radius` of the row in y.
        let tilted = self.d[1].abs() > 1e-9;
        let la = (y - self.radius - self.s0[1]) / self.d[1];
        let lb = (y + self.radius - self.s0[1]) / self.d[1];
        let l0 = if tilted { la.min(lb).max(0.0) } else { 0.0 };
        let l1 = if tilted { la.max(lb).min(1.0) } else { 1.0 };
        let off = if tilted {
            l1 < l0
        } else {
            (y - self.s0[1]).abs() > self.radius
        };
        let (ya, yb) = (self.s0[1] + l0 * self.d[1], self.s0[1] + l1 * self.d[1]);
        let dy = if (ya - y) * (yb - y) <= 0.0 {
            0.0
        } else {
            (ya - y).abs().min((yb - y).abs())
        };
        let w = (self.radius * self.radius - dy * dy).max(0.0).sqrt();
        let (xa, xb) = (self.s0[0] + l0 * self.d[0], self.s0[0] + l1 * self.d[0]);
        let fx0 = ceil_f32((xa.min(xb) - w - g.origin_x_mm) / g.spacing_mm).max(0.0);
        let fx1 = floor_f32((xa.max(xb) + w - g.origin_x_mm) / g.spacing_mm).min((g.nx - 1) as f32);
        (fx0, fx1, off | (fx1 < fx0))
    }
}
