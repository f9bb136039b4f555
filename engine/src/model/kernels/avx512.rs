//! [`super::evaluate_shot`]'s AVX-512 copy: the crater profile evaluated on the crater
//! wall's cells only, packed 16 to a register.
//!
//! A candidate of `rats bench` covers ~15 footprint rows; their 16-cell windows hold ~244
//! lanes, of which ~136 lie inside the crater and ~36 of those in its flat core, where the
//! depth is one value and needs no polynomial. The other copies run the profile's
//! `log2`/`exp2` polynomials on every lane of a window that is not wholly flat. Here, a
//! first pass over up to [`BLOCK`] windows computes each cell's `r²`, its masks (inside
//! the crater, inside the flat core) by vector compares, and compresses the wall cells' `r²` into a queue (`vcompressps`); the second runs the
//! profile over the queue, 16 cells a register; the third expands the depths back into
//! their windows (`vexpandps`) and does the rest window by window, exactly as the other
//! copies do. Every cell's depth is computed by the same function on the same inputs, and
//! the cost change goes into the same partial sums in the same order, so the result is the
//! same bits as the baseline's
//! (`kernels::exactness::the_vector_copies_compute_the_same_bits_as_the_baseline`).

use super::{column_x, crater_depth, radial2, Eval, Footprint, GridInfo, KernelShot, Lanes, Model};
use crate::model::kernel_math::{window, SLOTS};
use std::arch::x86_64::{
    _mm512_cmp_ps_mask, _mm512_loadu_ps, _mm512_mask_blend_ps, _mm512_mask_cmp_ps_mask, _mm512_mask_sub_ps,
    _mm512_maskz_compress_ps, _mm512_maskz_expand_ps, _mm512_mul_ps, _mm512_set1_ps, _mm512_storeu_ps, _CMP_LT_OQ,
};

/// Cells of a window: one 512-bit register.
const W: usize = 16;
/// Windows gathered before the profile runs over their wall cells: nearly every footprint
/// of `rats bench` fits in one block, so its last register of wall cells is the only one
/// part-filled (8 windows: 1.19 M/s batch, 16: 1.49, 32: 1.49, medians of three alternating
/// runs on a noisy day).
const BLOCK: usize = 32;

/// The windows of one block: what the third pass needs of each.
struct Block {
    i0: [usize; BLOCK],
    a0: [usize; BLOCK],
    z: [[f32; W]; BLOCK],
    inside: [u16; BLOCK],
    wall: [u16; BLOCK],
    n: usize,
    /// The wall cells' `r²`, then their depths, in window order (one register of slack).
    queue: [f32; BLOCK * W + W],
    queued: usize,
    /// The flat core's depth, as `window_after_shot` computes it (the profile is exactly 1
    /// there, so `crater_depth` gives the same bits).
    flat_depth: f32,
}

/// The AVX-512 copy of [`super::evaluate_shot`].
///
/// # Safety
/// The CPU must have AVX-512 F, BW, DQ and VL, AVX2 and FMA
/// ([`crate::model::kernel_math::avx512`]).
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
pub(super) unsafe fn evaluate_shot_avx512(
    g: &GridInfo,
    m: &Model,
    parent: &[f32],
    target: &[f32],
    constraint: &[f32],
    roi: &[f32],
    s: &KernelShot,
    z_lo: f32,
    z_hi: f32,
    lambda: f32,
) -> Eval {
    let Some(fp) = Footprint::new(g, s, z_lo, z_hi) else {
        return Eval::NO_CUT;
    };
    let m = &m.at_energy(s.energy_j);
    let nx = g.nx as usize;
    let vz = s.dir[2].abs();
    let mut b = Block {
        i0: [0; BLOCK],
        a0: [0; BLOCK],
        z: [[0.0; W]; BLOCK],
        inside: [0; BLOCK],
        wall: [0; BLOCK],
        n: 0,
        queue: [0.0; BLOCK * W + W],
        queued: 0,
        flat_depth: m.a_mm_per_j * (s.energy_j * 1.0 - m.phi_j).max(0.0) * vz,
    };
    let mut acc = Lanes::<W>::new();
    let fields = (target, constraint, roi, lambda);
    for (iy, (ix0, ix1)) in (fp.iy0..=fp.iy1)
        .step_by(W)
        .flat_map(|iy| (iy..).zip(fp.rows::<W>(g, iy)))
    {
        let y = g.origin_y_mm + iy as f32 * g.spacing_mm;
        let mut ix = ix0 as usize;
        while ix <= ix1 as usize {
            let n = ix1 as usize + 1 - ix;
            let i0 = iy as usize * nx + ix;
            let zs = window::<W>(parent, i0, 0.0);
            // A loop, not an `array::from_fn` closure: a closure does not inherit this
            // function's target features, and the compiler left the profile's closure
            // uninlined and scalar (3× slower).
            let mut r2 = [0f32; W];
            for j in 0..W {
                r2[j] = radial2(s, column_x(g, (ix + j) as i32), y, zs[j]);
            }
            // The masks straight from vector compares: the same `r² < r_max²` and
            // `r² · inv_two_sigma2 < q_flat` as the other copies compute lane by lane
            // (false for NaN alike). Bool arrays turned into masks cost a tenth of the time.
            let lanes = if n >= W { u16::MAX } else { (1u16 << n) - 1 };
            // SAFETY: `r2` holds W = 16 floats.
            let r = unsafe { _mm512_loadu_ps(r2.as_ptr()) };
            let inside = _mm512_mask_cmp_ps_mask::<_CMP_LT_OQ>(lanes, r, _mm512_set1_ps(s.r_max2));
            let q = _mm512_mul_ps(r, _mm512_set1_ps(m.inv_two_sigma2));
            let flat = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(q, _mm512_set1_ps(m.q_flat));
            if inside != 0 {
                let wall = inside & !flat;
                let k = b.n;
                b.i0[k] = i0;
                b.a0[k] = (ix - ix0 as usize) % SLOTS;
                b.z[k] = zs;
                b.inside[k] = inside;
                b.wall[k] = wall;
                b.n += 1;
                // SAFETY: `queued + W <= queue.len()` (at most BLOCK windows of W cells).
                unsafe { _mm512_storeu_ps(b.queue.as_mut_ptr().add(b.queued), _mm512_maskz_compress_ps(wall, r)) };
                b.queued += wall.count_ones() as usize;
                if b.n == BLOCK {
                    run_block(m, s, vz, &mut b, &mut acc, fields);
                }
            }
            ix += W;
        }
    }
    run_block(m, s, vz, &mut b, &mut acc, fields);
    acc.eval()
}

/// Passes two and three over block `b`, which is then empty.
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
#[inline]
fn run_block(
    m: &Model,
    s: &KernelShot,
    vz: f32,
    b: &mut Block,
    acc: &mut Lanes<W>,
    fields: (&[f32], &[f32], &[f32], f32),
) {
    // Pass two: the wall cells' depths, a register at a time (the slack lanes' values are
    // computed and never read).
    let mut k = 0;
    while k < b.queued {
        let r2 = window::<W>(&b.queue, k, 0.0);
        let mut d = [0f32; W];
        for j in 0..W {
            d[j] = crater_depth(m, r2[j], s.energy_j) * vz;
        }
        b.queue[k..k + W].copy_from_slice(&d);
        k += W;
    }
    // Pass three: window by window, as `evaluate_shot_in` does.
    let mut at = 0;
    for w in 0..b.n {
        // The new heights: `z − d` inside the crater (`d` the wall's depth or the flat
        // core's), `z` outside, as a blend and a masked subtraction.
        let mut z_new = [0f32; W];
        // SAFETY: `at + W <= queue.len()` (at most BLOCK windows of W cells were queued);
        // `b.z[w]` and `z_new` hold W floats.
        unsafe {
            let depth = _mm512_maskz_expand_ps(b.wall[w], _mm512_loadu_ps(b.queue.as_ptr().add(at)));
            let d = _mm512_mask_blend_ps(b.wall[w], _mm512_set1_ps(b.flat_depth), depth);
            let z = _mm512_loadu_ps(b.z[w].as_ptr());
            _mm512_storeu_ps(z_new.as_mut_ptr(), _mm512_mask_sub_ps(z, b.inside[w], z, d));
        }
        at += b.wall[w].count_ones() as usize;
        acc.add(&z_new, &b.z[w], b.i0[w], b.a0[w], fields);
    }
    b.n = 0;
    b.queued = 0;
}
