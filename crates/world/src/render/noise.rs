//! Sensor noise and the 8-bit encoding.

use super::RenderOptions;
use super::shade::encode;
use crate::rng::SplitMix;

/// Linear RGB → sRGB 8-bit with sensor noise: one stream of deviates from
/// the seed, consumed channel by channel, row by row.
pub(super) struct Noise {
    std: f32,
    rng: SplitMix,
}

impl Noise {
    pub(super) fn new(opts: &RenderOptions) -> Noise {
        let std = if opts.noise_std.is_finite() && opts.noise_std > 0.0 {
            opts.noise_std
        } else {
            0.0
        };
        Noise {
            std,
            rng: SplitMix::new(opts.noise_seed),
        }
    }

    pub(super) fn encode(&mut self, lin: &[f32], out: &mut [u8]) {
        // Clamp, then round to nearest (ties to even) by the float-bits
        // trick: exact, and unlike a saturating cast it vectorises. NaN
        // clamps to 0.
        #[inline(always)]
        #[allow(clippy::manual_clamp)] // `clamp` would keep NaN; max/min map it to 0.
        fn quantise(v: f32) -> u8 {
            ((v.max(0.0).min(255.0) + 12_582_912.0).to_bits() & 0xff) as u8
        }
        if self.std == 0.0 {
            for (o, &v) in out.iter_mut().zip(lin) {
                *o = quantise(encode(v));
            }
            return;
        }
        // The generator is inherently sequential: draw a block of deviates
        // first, so the encoding loop over the block is free to vectorise.
        const BLOCK: usize = 64;
        let mut z = [0.0f32; BLOCK];
        for (out, inp) in out.chunks_mut(BLOCK).zip(lin.chunks(BLOCK)) {
            for p in z.chunks_exact_mut(2).take(inp.len().div_ceil(2)) {
                let (a, b) = self.rng.normal_pair();
                p[0] = self.std * a;
                p[1] = self.std * b;
            }
            for ((o, &v), &n) in out.iter_mut().zip(inp).zip(&z) {
                *o = quantise(encode(v) + n);
            }
        }
    }
}
