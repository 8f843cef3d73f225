//! Layout transposes between `[n, c, p]` tensors and channel rows, the
//! bias add and the per-channel sum (the bias gradient).

use rayon::prelude::*;

/// `[n, c, p]` → `[c, n·p]`.
pub fn ncp_to_cnp(n: usize, c: usize, p: usize, src: &[f32], dst: &mut [f32]) {
    ncp_to_rows(n, c, p, (n * p, p), src, dst)
}

/// `[n, c, p]` into channel rows: plane `(b, ci)` goes to
/// `dst[ci·row + b·step ..][..p]` (`step ≥ p`; what lies between is not touched).
pub(super) fn ncp_to_rows(
    n: usize,
    c: usize,
    p: usize,
    (row, step): (usize, usize),
    src: &[f32],
    dst: &mut [f32],
) {
    for ci in 0..c {
        for b in 0..n {
            let at = ci * row + b * step;
            dst[at..at + p].copy_from_slice(&src[(b * c + ci) * p..(b * c + ci + 1) * p]);
        }
    }
}

/// `[c, n·p]` → `[n, c, p]`, adding `bias[c]` when given.
pub fn cnp_to_ncp(
    n: usize,
    c: usize,
    p: usize,
    src: &[f32],
    bias: Option<&[f32]>,
    dst: &mut [f32],
) {
    rows_to_ncp(n, c, p, (n * p, p), src, bias, dst)
}

/// The inverse of [`ncp_to_rows`], adding `bias[c]` when given.
pub(super) fn rows_to_ncp(
    n: usize,
    c: usize,
    p: usize,
    (row, step): (usize, usize),
    src: &[f32],
    bias: Option<&[f32]>,
    dst: &mut [f32],
) {
    for b in 0..n {
        for ci in 0..c {
            let at = ci * row + b * step;
            let s = &src[at..at + p];
            let d = &mut dst[(b * c + ci) * p..(b * c + ci + 1) * p];
            match bias {
                Some(bias) => {
                    let bv = bias[ci];
                    for (x, y) in d.iter_mut().zip(s) {
                        *x = *y + bv;
                    }
                }
                None => d.copy_from_slice(s),
            }
        }
    }
}

/// Adds `bias[c]` to every element of channel `c` of an `[n, c, p]` tensor.
pub fn add_bias(c: usize, p: usize, bias: &[f32], x: &mut [f32]) {
    for (i, plane) in x.chunks_exact_mut(p).enumerate() {
        let b = bias[i % c];
        plane.iter_mut().for_each(|v| *v += b);
    }
}

/// Per-channel sums of an `[n, c, p]` tensor (the bias gradient).
pub fn channel_sum(n: usize, c: usize, p: usize, x: &[f32]) -> Vec<f32> {
    (0..c)
        .into_par_iter()
        .map(|ci| {
            let mut acc = 0f64;
            for b in 0..n {
                // f64 accumulation: a batch of large planes sums 10^5+ terms.
                acc += x[(b * c + ci) * p..(b * c + ci + 1) * p]
                    .iter()
                    .map(|&v| v as f64)
                    .sum::<f64>();
            }
            acc as f32
        })
        .collect()
}
