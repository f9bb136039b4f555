//! Random numbers of the kernels: a counter-based hash (PCG output permutation of an LCG
//! step, Jarzynski & Olano 2020), keyed by (seed, round, stream) or by a candidate's key,
//! so every invocation draws the same numbers on either backend and in any order. WGSL
//! twins: `hash_u32`, `struct Rng`, `rng_*` in `shaders/common.wgsl` (`rng_new` in
//! `shaders/tree.wgsl`).

/// Hash of one u32. WGSL twin: `hash_u32`.
#[inline(always)]
pub fn hash_u32(x: u32) -> u32 {
    let state = x.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
    let word = ((state >> ((state >> 28) + 4)) ^ state).wrapping_mul(277_803_737);
    (word >> 22) ^ word
}

/// The key of stream `stream` of round `round` under seed `(seed_lo, seed_hi)`. WGSL twin:
/// `stream_key`.
#[inline(always)]
pub fn stream_key(seed_lo: u32, seed_hi: u32, round: u32, stream: u32) -> u32 {
    hash_u32(seed_lo ^ hash_u32(seed_hi ^ hash_u32(round ^ hash_u32(stream))))
}

/// A stream of random numbers. WGSL twin: `struct Rng`, `rng_new`, `rng_next`.
#[derive(Clone, Copy, Debug)]
pub struct Rng {
    key: u32,
    ctr: u32,
}

impl Rng {
    /// The stream `stream` of round `round` of the tree seeded by `(seed_lo, seed_hi)`.
    /// WGSL twin: `rng_new` in `tree.wgsl`.
    #[inline(always)]
    pub fn new(seed_lo: u32, seed_hi: u32, round: u32, stream: u32) -> Rng {
        Rng::from_key(stream_key(seed_lo, seed_hi, round, stream))
    }
    /// The stream of a key. WGSL twin: `rng_from_key`.
    #[inline(always)]
    pub fn from_key(key: u32) -> Rng {
        Rng { key, ctr: 0 }
    }
    /// Next 32 random bits.
    #[inline(always)]
    pub fn next_u32(&mut self) -> u32 {
        self.ctr = self.ctr.wrapping_add(1);
        hash_u32(self.key ^ hash_u32(self.ctr.wrapping_mul(0x9E37_79B9)))
    }
    /// Uniform in [0, 1) with 24 bits (exact in f32).
    #[inline(always)]
    pub fn uniform(&mut self) -> f32 {
        (self.next_u32() >> 8) as f32 * (1.0 / 16_777_216.0)
    }
    /// Approximately standard normal: the Irwin–Hall sum of four uniforms, rescaled. It
    /// needs only exact arithmetic, so both backends draw the same value.
    #[inline(always)]
    pub fn normal(&mut self) -> f32 {
        let s = self.uniform() + self.uniform() + self.uniform() + self.uniform();
        (s - 2.0) * 1.732_050_8
    }
}
