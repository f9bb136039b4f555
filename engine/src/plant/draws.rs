//! The plant's random numbers, as common random numbers: every draw is keyed by
//! `(seed, stream, index)` with the counter-based hash of [`crate::model::hash_rng`] — the shot's
//! index for per-shot draws, the scan's index for per-scan draws, 0 for the session's —
//! never taken from a sequential stream. Two runs on one seed (feedforward and feedback)
//! therefore see the same energy noise, crater spread and pointing jitter at shot `k`, and
//! the same scan noise at scan `j`, however many scans or shots came between.

use crate::model::hash_rng;

/// What a draw is for; each purpose has its own stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Stream {
    /// Session: pointing offset, crater ellipticity, energy drift rate (index 0).
    Session = 1,
    /// Per shot: energy noise.
    ShotEnergy = 2,
    /// Per shot: crater shape spread.
    ShotShape = 3,
    /// Per shot: pointing jitter.
    ShotPointing = 4,
    /// Per scan: repositioning.
    ScanPosition = 5,
    /// Per scan: speckle, one value per cell in row-major order.
    ScanSpeckle = 6,
}

/// The draws of one `(seed, stream, index)`: uniform and normal numbers in a fixed order.
#[derive(Clone, Copy, Debug)]
pub struct Draws {
    rng: hash_rng::Rng,
}

impl Draws {
    /// The draws of `stream` at `index` under `seed`.
    pub fn new(seed: u64, stream: Stream, index: u64) -> Self {
        // The index's high half goes into the seed word, so no two (stream, index) pairs
        // share a key for indices up to 2^64.
        let lo = seed as u32 ^ (index >> 32) as u32;
        let hi = (seed >> 32) as u32;
        Draws {
            rng: hash_rng::Rng::new(lo, hi, index as u32, stream as u32),
        }
    }

    /// Uniform in [0, 1) with 53 bits.
    pub fn uniform(&mut self) -> f64 {
        let a = (self.rng.next_u32() >> 5) as u64; // 27 bits
        let b = (self.rng.next_u32() >> 6) as u64; // 26 bits
        ((a << 26) | b) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Standard normal (Box–Muller; one value per two uniforms, so the stream's order is
    /// fixed whatever the caller does with the value).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform(); // (0, 1]
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// `mean + sd · N(0, 1)`, truncated symmetrically to `mean ± limit · sd` so that the
    /// draw's mean stays `mean` (a one-sided clamp would bias it).
    pub fn normal_sym(&mut self, mean: f64, sd: f64, limit: f64) -> f64 {
        let z = self.normal().clamp(-limit, limit);
        mean + sd * z
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_keyed_and_look_normal() {
        let mut a = Draws::new(7, Stream::ShotEnergy, 3);
        let mut b = Draws::new(7, Stream::ShotEnergy, 3);
        assert_eq!(a.normal().to_bits(), b.normal().to_bits(), "same key, same draw");
        let other = [
            Draws::new(8, Stream::ShotEnergy, 3).normal(),
            Draws::new(7, Stream::ShotShape, 3).normal(),
            Draws::new(7, Stream::ShotEnergy, 4).normal(),
            Draws::new(7, Stream::ShotEnergy, 3 + (1 << 32)).normal(),
        ];
        let first = Draws::new(7, Stream::ShotEnergy, 3).normal();
        assert!(other.iter().all(|v| *v != first), "{other:?} vs {first}");
        // One normal per index over many indices: mean 0, sd 1, some tail beyond 3 sd.
        let v: Vec<f64> = (0..20_000)
            .map(|k| Draws::new(1, Stream::ShotPointing, k).normal())
            .collect();
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
        assert!(mean.abs() < 0.03 && (sd - 1.0).abs() < 0.03, "{mean} {sd}");
        assert!(v.iter().any(|x| x.abs() > 3.2), "Box–Muller has tails");
        let t: Vec<f64> = (0..20_000)
            .map(|k| Draws::new(1, Stream::Session, k).normal_sym(2.0, 0.5, 1.0))
            .collect();
        let tm = t.iter().sum::<f64>() / t.len() as f64;
        assert!(
            t.iter().all(|x| (1.5..=2.5).contains(x)) && (tm - 2.0).abs() < 0.01,
            "{tm}"
        );
    }
}
