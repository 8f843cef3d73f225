//! How a batch is cut into sample groups and spread over the threads.

use super::Geom;
use super::threads;

/// How a batch is cut into groups of consecutive samples. Each group's column
/// matrix is built, used and dropped while it is still in L2 (the whole-batch
/// column matrix was tens of MB, and both im2col and the GEMM then ran at
/// memory speed); groups are spread over the threads, each GEMM runs on one
/// thread, and a one-sample group needs no layout transposes at all.
///
/// The group count is a multiple of the thread count and the group sizes
/// differ by at most one sample, so every thread gets the same work: with
/// equal-sized groups a batch of 40 in groups of 8 left one of two threads
/// idle for a fifth of the pass (3 groups against 2).
#[derive(Debug, Clone)]
pub(super) struct Plan {
    /// The groups' sample ranges, in order, covering the batch.
    pub(super) groups: Vec<std::ops::Range<usize>>,
    /// Threads for each GEMM (1 when the groups themselves are parallel).
    pub(super) gemm_threads: usize,
}

impl Plan {
    pub(super) fn new(g: &Geom) -> Self {
        Self::sized(g, group_floats(), 64, 1024)
    }

    /// For weight gradients, whose GEMM reduces over the group's columns and
    /// re-reads / re-writes the whole weight gradient per group: larger
    /// groups (~2 MiB of column matrix) amortise that.
    pub(super) fn for_weight(g: &Geom) -> Self {
        Self::sized(g, 512 * 1024, 256, 4096)
    }

    /// Groups of at most about `floats` column-matrix elements (`lo..=hi`
    /// GEMM columns), as many as a multiple of the threads.
    pub(super) fn sized(g: &Geom, floats: usize, lo: usize, hi: usize) -> Self {
        Self::with_threads(g, floats, lo, hi, threads())
    }

    pub(super) fn with_threads(g: &Geom, floats: usize, lo: usize, hi: usize, t: usize) -> Self {
        let n = g.n.max(1);
        let cols = (floats / g.k().max(1)).clamp(lo, hi);
        let gs = cols.div_ceil(g.p().max(1)).clamp(1, n);
        // Fewer groups than threads (batch 1) threads the GEMMs instead.
        let count = n.div_ceil(gs).next_multiple_of(t).min(n);
        Self {
            groups: (0..count)
                .map(|i| i * n / count..(i + 1) * n / count)
                .collect(),
            gemm_threads: if count < t { t } else { 1 },
        }
    }

    /// Splits `v` (`unit` elements per sample) into the groups' pieces.
    pub(super) fn pieces<'a>(&self, v: &'a [f32], unit: usize) -> Vec<&'a [f32]> {
        self.groups
            .iter()
            .map(|r| &v[r.start * unit..r.end * unit])
            .collect()
    }

    /// [`Plan::pieces`] of a mutable buffer.
    pub(super) fn pieces_mut<'a>(&self, v: &'a mut [f32], unit: usize) -> Vec<&'a mut [f32]> {
        let mut out = Vec::with_capacity(self.groups.len());
        let mut rest = v;
        for r in &self.groups {
            let (head, tail) = std::mem::take(&mut rest).split_at_mut(r.len() * unit);
            out.push(head);
            rest = tail;
        }
        out
    }

    /// Splits the groups into one contiguous run per thread (fewer if there
    /// are fewer groups): each run is one thread's share of a
    /// weight-gradient pass.
    pub(super) fn runs(&self) -> Vec<std::ops::Range<usize>> {
        let groups = self.groups.len();
        let t = threads().min(groups).max(1);
        (0..t)
            .map(|r| r * groups / t..(r + 1) * groups / t)
            .collect()
    }
}

/// Column-matrix elements per sample group: `ASOR_KERNEL_GROUP_FLOATS`, else
/// 256 Ki (1 MiB, half an L2).
pub(super) fn group_floats() -> usize {
    static V: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *V.get_or_init(|| {
        std::env::var("ASOR_KERNEL_GROUP_FLOATS")
            .ok()
            .and_then(|v| v.parse().ok())
            .filter(|&v: &usize| v > 0)
            .unwrap_or(256 * 1024)
    })
}

/// The geometry of a group of `n` samples.
pub(super) fn sub(g: &Geom, n: usize) -> Geom {
    Geom { n, ..*g }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::Geom;

    fn geom(n: usize, c: usize, hw: usize, k: usize, stride: usize) -> Geom {
        let o = (hw + 2 - k) / stride + 1;
        Geom {
            n,
            c,
            h: hw,
            w: hw,
            o: 32,
            kh: k,
            kw: k,
            oh: o,
            ow: o,
            stride,
            pad: 1,
            dil: 1,
        }
    }

    #[test]
    fn plans_cover_the_batch_in_balanced_groups() {
        for n in [1, 2, 3, 5, 7, 13, 40, 56] {
            for (c, hw, k, s) in [
                (3, 64, 3, 2),
                (32, 32, 3, 1),
                (128, 8, 3, 1),
                (128, 8, 4, 2),
            ] {
                for t in [1, 2, 3, 4] {
                    let g = geom(n, c, hw, k, s);
                    let cap = (256 * 1024 / g.k()).clamp(64, 1024).div_ceil(g.p());
                    let plan = Plan::with_threads(&g, 256 * 1024, 64, 1024, t);
                    let gs = &plan.groups;
                    // Consecutive, non-empty, covering 0..n.
                    assert_eq!(gs[0].start, 0);
                    assert_eq!(gs.last().map(|r| r.end), Some(n));
                    assert!(gs.windows(2).all(|w| w[0].end == w[1].start));
                    assert!(gs.iter().all(|r| !r.is_empty() && r.len() <= cap.max(1)));
                    // Sizes differ by at most one; a multiple of the threads
                    // unless the batch is smaller than that.
                    let (lo, hi) = (
                        gs.iter().map(|r| r.len()).min().unwrap(),
                        gs.iter().map(|r| r.len()).max().unwrap(),
                    );
                    assert!(hi - lo <= 1, "{n} {c} {t}: {gs:?}");
                    assert!(
                        gs.len().is_multiple_of(t) || gs.len() == n,
                        "{n} {c} {t}: {gs:?}"
                    );
                    assert_eq!(plan.gemm_threads, if gs.len() < t { t } else { 1 });
                }
            }
        }
    }

    #[test]
    fn pieces_split_a_buffer_along_the_groups() {
        let plan = Plan::with_threads(&geom(7, 32, 32, 3, 1), 256 * 1024, 64, 1024, 2);
        let mut v: Vec<f32> = (0..7 * 3).map(|i| i as f32).collect();
        let starts: Vec<f32> = plan.pieces(&v, 3).iter().map(|p| p[0]).collect();
        let want: Vec<f32> = plan.groups.iter().map(|r| (r.start * 3) as f32).collect();
        assert_eq!(starts, want);
        let lens: Vec<usize> = plan.pieces_mut(&mut v, 3).iter().map(|p| p.len()).collect();
        assert_eq!(
            lens,
            plan.groups.iter().map(|r| 3 * r.len()).collect::<Vec<_>>()
        );
    }
}
