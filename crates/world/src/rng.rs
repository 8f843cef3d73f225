//! The project's one source of randomness: a small deterministic generator
//! (xoshiro256** seeded by splitmix64) and splitmix64 itself, the stream of
//! the renderer's sensor noise. Written here rather than taken from a crate
//! so that a seed means the same scene in every future version of the
//! simulator.

/// Deterministic pseudo-random stream.
#[derive(Debug, Clone)]
pub struct Rng {
    s: [u64; 4],
}

/// splitmix64 as a stream: the seeder of [`Rng`], and on its own the
/// renderer's sensor noise, where one add and three multiplies per 64 bits
/// is what a frame's worth of deviates can afford.
#[derive(Debug, Clone)]
pub struct SplitMix(u64);

impl SplitMix {
    /// A stream from a seed.
    pub fn new(seed: u64) -> SplitMix {
        SplitMix(seed)
    }

    /// Next 64 random bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Two standard-normal deviates, approximated as sums of four uniform bytes
    /// each (Irwin–Hall): exact mean and variance, tails cut at ±3.45σ. Box–
    /// Muller would need a log, a root and a sine per pair, which costs more
    /// than the rest of a 64×64 frame.
    #[inline]
    pub fn normal_pair(&mut self) -> (f32, f32) {
        const LANES: u64 = 0x00ff_00ff_00ff_00ff;
        let v = self.next_u64();
        // Four 16-bit lanes, each the sum of two bytes.
        let s = (v & LANES) + ((v >> 8) & LANES);
        let a = (s & 0xffff) + ((s >> 16) & 0xffff);
        let b = ((s >> 32) & 0xffff) + (s >> 48);
        // Mean 4·127.5; variance 4·(256² − 1)/12.
        const MEAN: f32 = 510.0;
        const INV_STD: f32 = 1.0 / 147.804_6;
        // Through i32: the sums fit, and signed conversion is one
        // instruction where an unsigned 64-bit one is a branchy sequence.
        let (a, b) = (a as i32 as f32, b as i32 as f32);
        ((a - MEAN) * INV_STD, (b - MEAN) * INV_STD)
    }
}

impl Rng {
    /// A stream from a seed.
    pub fn new(seed: u64) -> Rng {
        let mut st = SplitMix::new(seed);
        Rng {
            s: [st.next_u64(), st.next_u64(), st.next_u64(), st.next_u64()],
        }
    }

    /// An independent stream derived from `seed` and a purpose tag, so that
    /// adding draws in one part of the simulator never shifts another.
    pub fn derive(seed: u64, tag: u64) -> Rng {
        Rng::new(SplitMix::new(seed ^ tag.wrapping_mul(0xD6E8_FEB8_6659_FD93)).next_u64())
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let result = self.s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = self.s[1] << 17;
        self.s[2] ^= self.s[0];
        self.s[3] ^= self.s[1];
        self.s[1] ^= self.s[2];
        self.s[0] ^= self.s[3];
        self.s[2] ^= t;
        self.s[3] = self.s[3].rotate_left(45);
        result
    }

    /// Uniform in `[0, 1)`.
    pub fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in `[lo, hi)`.
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform integer in `[0, n)`; `n` must be positive.
    pub fn below(&mut self, n: usize) -> usize {
        (((self.next_u64() >> 32) * n as u64) >> 32) as usize
    }

    /// Uniform integer in `[lo, hi]`.
    pub fn int_inclusive(&mut self, lo: i64, hi: i64) -> i64 {
        lo + self.below((hi - lo + 1) as usize) as i64
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f32) -> bool {
        self.unit() < p
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f32 {
        let u1 = self.unit().max(1e-7);
        let u2 = self.unit();
        (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
    }

    /// Fisher–Yates shuffle.
    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.below(i + 1);
            v.swap(i, j);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream_and_sane_ranges() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        for _ in 0..100 {
            assert_eq!(a.next_u64(), b.next_u64());
        }
        let mut r = Rng::new(1);
        let mut counts = [0usize; 4];
        let mut sum = 0.0;
        for _ in 0..4000 {
            counts[r.below(4)] += 1;
            let u = r.unit();
            assert!((0.0..1.0).contains(&u));
            sum += r.normal();
        }
        assert!(counts.iter().all(|&c| c > 800), "{counts:?}");
        assert!((sum / 4000.0f32).abs() < 0.1);
        assert_ne!(Rng::derive(1, 2).next_u64(), Rng::derive(1, 3).next_u64());
    }

    #[test]
    fn noise_has_unit_variance_and_zero_mean() {
        let mut r = SplitMix::new(42);
        let (mut s, mut s2) = (0.0f64, 0.0f64);
        let n = 200_000;
        for _ in 0..n / 2 {
            let (a, b) = r.normal_pair();
            for x in [a, b] {
                s += x as f64;
                s2 += (x as f64) * (x as f64);
            }
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.02, "var {var}");
    }
}
