//! The im2col GEMM path of one sample group: the group's column matrix and
//! its GEMMs, one per sample from [`PER_SAMPLE_MIN_P`] output positions up,
//! else one over the group and a layout transpose; the weight gradient's
//! per-thread partials and their reduction.

use super::Geom;
use super::im2col::{col2im, im2col};
use super::layout::{add_bias, cnp_to_ncp, ncp_to_cnp};
use super::pool::Scratch;
use super::profile;
use crate::KernelError;
use crate::gemm::{MatRef, sgemm, sgemm_strided};
use rayon::prelude::*;

/// Output positions per sample from which a group's GEMMs run one per
/// sample, straight between the NCHW tensor and the column matrix, instead
/// of one GEMM over the whole group plus a layout transpose: at 16 × 16 and
/// up a per-sample GEMM is wide enough, and the transpose was a pass over
/// the output (or its gradient) each time.
pub(super) const PER_SAMPLE_MIN_P: usize = 256;

/// One group's `out[n, o, p] = w · col (+ bias)` from its column matrix: a
/// one-sample group straight into the output, a larger one through a
/// `[o, n·p]` buffer and a layout transpose (which adds the bias).
pub(super) fn fwd_gemm(
    sg: &Geom,
    col: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    gemm_threads: usize,
) -> Result<(), KernelError> {
    let (k, p, np) = (sg.k(), sg.p(), sg.np());
    if sg.n == 1 || p >= PER_SAMPLE_MIN_P {
        // One GEMM per sample, each into its own `[o, p]` block of the output.
        for (s, o) in out.chunks_exact_mut(sg.o * p).enumerate() {
            sgemm(
                sg.o,
                p,
                k,
                o,
                p,
                false,
                MatRef::rows(w, k),
                MatRef {
                    data: &col[s * p..],
                    rs: np,
                    cs: 1,
                },
                gemm_threads,
            )?;
        }
        if let Some(b) = bias {
            profile::time(4, || add_bias(sg.o, p, b, out));
        }
        return Ok(());
    }
    let mut tmp_buf = Scratch::take(sg.o * np);
    let tmp = &mut tmp_buf.0[..sg.o * np];
    sgemm(
        sg.o,
        np,
        k,
        tmp,
        np,
        false,
        MatRef::rows(w, k),
        MatRef::rows(col, np),
        gemm_threads,
    )?;
    profile::time(3, || cnp_to_ncp(sg.n, sg.o, p, tmp, bias, out));
    Ok(())
}

/// `dimg[c·kh·kw, np] = wᵀ · dout_t` for one group, then col2im into `x`.
pub(super) fn bwd_data_group(
    sg: &Geom,
    dout: &[f32],
    w: &[f32],
    x: &mut [f32],
    gemm_threads: usize,
) -> Result<(), KernelError> {
    let (k, p, np) = (sg.k(), sg.p(), sg.np());
    if sg.is_pointwise() && sg.n == 1 {
        // The image gradient is the column-matrix gradient itself.
        return sgemm(
            sg.c,
            p,
            sg.o,
            x,
            p,
            false,
            MatRef::rows_t(w, k),
            MatRef::rows(dout, p),
            gemm_threads,
        );
    }
    let mut col_buf = Scratch::take(k * np);
    let dcol = &mut col_buf.0[..k * np];
    if sg.n == 1 || p >= PER_SAMPLE_MIN_P {
        // One GEMM per sample, each from its own `[o, p]` block of the output
        // gradient into its columns of the column-matrix gradient.
        for (s, d) in dout.chunks_exact(sg.o * p).enumerate() {
            sgemm(
                k,
                p,
                sg.o,
                &mut dcol[s * p..],
                np,
                false,
                MatRef::rows_t(w, k),
                MatRef::rows(d, p),
                gemm_threads,
            )?;
        }
    } else {
        let mut dt_buf = Scratch::take(sg.o * np);
        let dt = &mut dt_buf.0[..sg.o * np];
        profile::time(3, || ncp_to_cnp(sg.n, sg.o, p, dout, dt));
        sgemm(
            k,
            np,
            sg.o,
            dcol,
            np,
            false,
            MatRef::rows_t(w, k),
            MatRef::rows(dt, np),
            gemm_threads,
        )?;
    }
    profile::time(1, || col2im(sg, dcol, x));
    Ok(())
}

/// `dwᵀ (+)= (dout_t · colᵀ)ᵀ` for one group; `col` is the group's column
/// matrix and `dwt` the weight gradient transposed, `[c·kh·kw, o]`.
///
/// Both operands of this GEMM are contiguous along the reduction axis (the
/// group's output positions), so `gemm` must repack one of them. It packs the
/// operand that is not contiguous along the destination's fast axis; writing
/// `dwᵀ` (fast along `o`) makes that the small `o × np` output gradient
/// instead of the `k × np` column matrix (`k` = 8·`o` in a k4 s2 encoder
/// layer). The caller transposes the (small) result once at the end.
pub(super) fn bwd_weight_group(
    sg: &Geom,
    col: &[f32],
    dout: &[f32],
    dwt: &mut [f32],
    acc: bool,
    gemm_threads: usize,
) -> Result<(), KernelError> {
    let (k, p, np) = (sg.k(), sg.p(), sg.np());
    let mut dt_buf = Scratch::take(sg.o * np);
    let dt: &[f32] = if sg.n == 1 {
        dout
    } else {
        let d = &mut dt_buf.0[..sg.o * np];
        profile::time(3, || ncp_to_cnp(sg.n, sg.o, p, dout, d));
        d
    };
    sgemm_strided(
        sg.o,
        k,
        np,
        dwt,
        (1, sg.o),
        acc,
        MatRef::rows(dt, np),
        MatRef::rows_t(col, np),
        gemm_threads,
    )
}

/// `dw[o, k] = Σ_parts part[k, o]`: sums the per-run partial weight
/// gradients (each `[k, o]`) and transposes, in one pass, in parallel over
/// rows of `dw`, tiled so both sides stay in cache.
pub(super) fn reduce_transpose_ko(k: usize, o: usize, parts: &[Scratch]) -> Vec<f32> {
    const T: usize = 16;
    let mut dst = vec![0f32; k * o];
    if parts.is_empty() {
        return dst;
    }
    dst.par_chunks_mut(T * k)
        .enumerate()
        .for_each(|(ob, rows)| {
            let o0 = ob * T;
            let on = rows.len() / k;
            for k0 in (0..k).step_by(T) {
                let kn = T.min(k - k0);
                for (pi, part) in parts.iter().enumerate() {
                    let src = &part.0[..k * o];
                    for ki in k0..k0 + kn {
                        let s = &src[ki * o + o0..ki * o + o0 + on];
                        for (oi, &v) in s.iter().enumerate() {
                            let d = &mut rows[oi * k + ki];
                            *d = if pi == 0 { v } else { *d + v };
                        }
                    }
                }
            }
        });
    dst
}

/// Runs `f(run, piece, acc)` for each run in parallel, each accumulating into
/// its own pooled `[k, o]` partial weight gradient of `wlen` elements (which
/// `f` must overwrite on its first group); returns the partials.
pub(super) fn weight_partials<P, F>(
    runs: Vec<std::ops::Range<usize>>,
    pieces: Vec<P>,
    wlen: usize,
    f: F,
) -> Result<Vec<Scratch>, KernelError>
where
    P: Send,
    F: Fn(std::ops::Range<usize>, P, &mut [f32]) -> Result<(), KernelError> + Sync,
{
    runs.into_par_iter()
        .zip(pieces)
        .map(|(run, piece)| {
            let mut acc = Scratch::take(wlen);
            f(run, piece, &mut acc.0[..wlen])?;
            Ok(acc)
        })
        .collect()
}

/// The group's column matrix: the image itself for a one-sample pointwise
/// convolution, else unfolded into `buf`.
pub(super) fn group_col<'a>(sg: &Geom, x: &'a [f32], buf: &'a mut Scratch) -> &'a [f32] {
    if sg.is_pointwise() && sg.n == 1 {
        return x;
    }
    let len = sg.k() * sg.np();
    let c = &mut buf.0[..len];
    profile::time(0, || im2col(sg, x, c));
    c
}
