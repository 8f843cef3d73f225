//! The stacked GEMM path: stride-1 "same" convolutions computed as `k`
//! accumulating GEMMs over row-stacked images, without an im2col.

use super::Act;
use super::Geom;
use super::grouped::PER_SAMPLE_MIN_P;
use super::im2col::shifted_plane;
use super::layout::{add_bias, ncp_to_rows, rows_to_ncp};
use super::plan::{Plan, sub};
use super::pool::{Scratch, zeroed};
use super::profile;
use crate::KernelError;
use crate::gemm::{MatRef, sgemm, sgemm_strided};
use rayon::prelude::*;

/// Whether a convolution is a stride-1 "same" convolution with an odd square
/// kernel (k3 s1 p1, ...) on images of at least 16 rows per padding row,
/// which [`stacked_fwd`] computes without an im2col. (On 8 × 8 images its
/// junk rows are an eighth of the work and its GEMMs are short; measured
/// slower there than im2col + GEMM, and faster from 16 × 16 up.)
pub(super) fn stacked_applies(g: &Geom) -> bool {
    g.h >= 16 * g.pad
        && g.stride == 1
        && g.dil == 1
        && g.kh == g.kw
        && g.kh % 2 == 1
        && g.kh > 1
        && g.pad == (g.kh - 1) / 2
        && g.oh == g.h
        && g.ow == g.w
}

/// The weight `[o, c, k, k]` of a stacked convolution as `k` matrices
/// `[o, c·k]` (one per kernel row `ki`, columns `(c, kj)`). `adjoint` stacks
/// instead the weight of the adjoint convolution (the image gradient of a
/// "same" convolution is the "same" convolution of the output gradient with
/// the kernel flipped and its channel axes swapped): `[c, o·k]` per `ki`.
pub(super) fn stack_weights(g: &Geom, w: &[f32], adjoint: bool) -> Vec<f32> {
    let (o, c, k) = (g.o, g.c, g.kh);
    let (rows, inner) = if adjoint { (c, o) } else { (o, c) };
    let mut w3 = vec![0f32; w.len()];
    for ki in 0..k {
        for r in 0..rows {
            for i in 0..inner {
                for kj in 0..k {
                    let src = if adjoint {
                        ((i * c + r) * k + (k - 1 - ki)) * k + (k - 1 - kj)
                    } else {
                        ((r * c + i) * k + ki) * k + kj
                    };
                    w3[(ki * rows + r) * inner * k + i * k + kj] = w[src];
                }
            }
        }
    }
    w3
}

/// A stride-1 "same" convolution (see [`stacked_applies`]) without im2col.
///
/// Each group's images are stacked row-wise into one tall plane per
/// channel, `pad` zero rows before, between and after the images, in `k`
/// copies shifted by each horizontal kernel offset (`[c·k, rows·w]`, a third
/// of a 3×3 column matrix). A vertical kernel offset `ki` is then a plain
/// offset of `ki` rows into that buffer, so the convolution is `k`
/// accumulating GEMMs (`K = c·k`) over strided views of it. Their output
/// has `pad` junk rows between images, skipped when it is laid out as
/// `[n, o, h, w]`. `w3` is [`stack_weights`]'s.
pub(super) fn stacked_fwd(
    g: &Geom,
    img: &[f32],
    w3: &[f32],
    bias: Option<&[f32]>,
    act: Option<Act>,
    extra: usize,
) -> Result<Vec<f32>, KernelError> {
    let plan = Plan::new(g);
    let (isz, osz) = (g.c * g.h * g.w, g.o * g.p());
    let mut out = zeroed(g.out_len(), extra);
    plan.pieces_mut(&mut out, osz)
        .into_par_iter()
        .zip(plan.pieces(img, isz))
        .try_for_each(|(o, x)| {
            stacked_fwd_group(&sub(g, x.len() / isz), x, w3, bias, o, plan.gemm_threads)?;
            if let Some(a) = act {
                profile::time(5, || a.apply(o));
            }
            Ok(())
        })?;
    Ok(out)
}

/// Stacks a group's images for [`stacked_fwd`]: `xs[(ci·k + kj)·lg ..]` is
/// channel `ci` of every image, shifted by kernel column `kj`, `pad` zero
/// rows before, between and after them (`lg = (n·(h + pad) + pad)·w`).
pub(super) fn stack_images(sg: &Geom, x: &[f32], xs: &mut [f32]) {
    let (n, c, h, wd, k, ph) = (sg.n, sg.c, sg.h, sg.w, sg.kh, sg.pad);
    let hw = h * wd;
    let lg = (n * (h + ph) + ph) * wd;
    profile::time(0, || {
        crate::ops::simd(
            #[inline(always)]
            || {
                for (r, dst) in xs[..c * k * lg].chunks_exact_mut(lg).enumerate() {
                    let (ci, kj) = (r / k, r % k);
                    for s in 0..n {
                        let at = (ph + s * (h + ph)) * wd;
                        dst[at - ph * wd..at].fill(0.0);
                        let plane = &x[(s * c + ci) * hw..(s * c + ci + 1) * hw];
                        let sx = kj as isize - ph as isize;
                        shifted_plane(&mut dst[at..at + hw], plane, h, wd, 0, sx);
                    }
                    dst[lg - ph * wd..].fill(0.0);
                }
            },
        )
    });
}

/// The weight gradient of a stacked convolution for one group, accumulated
/// (`acc`) into `dwt`, laid out `[k][c·k][o]` (kernel row, then (channel,
/// kernel column), then output channel; [`unstack_weight_grad`] reorders
/// it): per kernel row, `dwtᵀ (+)= dout_stacked · stacked_imagesᵀ`, the
/// output gradient laid out like [`stacked_fwd`]'s output with zero junk rows.
pub(super) fn stacked_bwd_weight_group(
    sg: &Geom,
    x: &[f32],
    dout: &[f32],
    dwt: &mut [f32],
    acc: bool,
    gemm_threads: usize,
) -> Result<(), KernelError> {
    let (n, c, h, wd, o, k, ph) = (sg.n, sg.c, sg.h, sg.w, sg.o, sg.kh, sg.pad);
    let hw = h * wd;
    let lg = (n * (h + ph) + ph) * wd;
    let kx = c * k;
    let nout = (n * (h + ph) - ph) * wd;
    let mut xb = Scratch::take(kx * lg);
    let xs = &mut xb.0[..kx * lg];
    stack_images(sg, x, xs);
    let mut db = Scratch::take(o * nout);
    let ds = &mut db.0[..o * nout];
    profile::time(3, || {
        ncp_to_rows(n, o, hw, (nout, (h + ph) * wd), dout, ds);
        // The junk rows between images.
        for row in ds.chunks_exact_mut(nout) {
            for s in 1..n {
                let at = s * (h + ph) * wd;
                row[at - ph * wd..at].fill(0.0);
            }
        }
    });
    for ki in 0..k {
        sgemm_strided(
            o,
            kx,
            nout,
            &mut dwt[ki * kx * o..(ki + 1) * kx * o],
            (1, o),
            acc,
            MatRef::rows(ds, nout),
            MatRef {
                data: &xs[ki * wd..],
                rs: 1,
                cs: lg,
            },
            gemm_threads,
        )?;
    }
    Ok(())
}

/// Reorders a stacked weight gradient `[o][k][c][k]` (rows as
/// [`stacked_bwd_weight_group`] accumulates them) into `[o][c][k][k]`.
pub(super) fn unstack_weight_grad(g: &Geom, dw: Vec<f32>) -> Vec<f32> {
    let (c, k) = (g.c, g.kh);
    let kk = c * k * k;
    let mut out = vec![0f32; dw.len()];
    for (src, dst) in dw.chunks_exact(kk).zip(out.chunks_exact_mut(kk)) {
        for ki in 0..k {
            for ci in 0..c {
                for kj in 0..k {
                    dst[(ci * k + ki) * k + kj] = src[(ki * c + ci) * k + kj];
                }
            }
        }
    }
    out
}

/// One group of [`stacked_fwd`].
pub(super) fn stacked_fwd_group(
    sg: &Geom,
    x: &[f32],
    w3: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    gemm_threads: usize,
) -> Result<(), KernelError> {
    let (n, c, h, wd, o, k, ph) = (sg.n, sg.c, sg.h, sg.w, sg.o, sg.kh, sg.pad);
    let hw = h * wd;
    let lg = (n * (h + ph) + ph) * wd;
    let kx = c * k;
    let mut xb = Scratch::take(kx * lg);
    let xs = &mut xb.0[..kx * lg];
    stack_images(sg, x, xs);
    let w_ki = |ki: usize| MatRef::rows(&w3[ki * o * kx..(ki + 1) * o * kx], kx);
    if hw >= PER_SAMPLE_MIN_P {
        // Per sample, straight into its `[o, h·w]` block of the output.
        for (s, os) in out.chunks_exact_mut(o * hw).enumerate() {
            for ki in 0..k {
                let at = ki * wd + s * (h + ph) * wd;
                let b = MatRef {
                    data: &xs[at..],
                    rs: lg,
                    cs: 1,
                };
                sgemm(o, hw, kx, os, hw, ki > 0, w_ki(ki), b, gemm_threads)?;
            }
        }
        if let Some(b) = bias {
            profile::time(4, || add_bias(o, hw, b, out));
        }
        return Ok(());
    }
    // Output row r (of the stacked layout) reads stacked rows r..r+k.
    let nout = (n * (h + ph) - ph) * wd;
    let mut tb = Scratch::take(o * nout);
    let tmp = &mut tb.0[..o * nout];
    for ki in 0..k {
        sgemm(
            o,
            nout,
            kx,
            tmp,
            nout,
            ki > 0,
            w_ki(ki),
            MatRef {
                data: &xs[ki * wd..],
                rs: lg,
                cs: 1,
            },
            gemm_threads,
        )?;
    }
    let layout = (nout, (h + ph) * wd);
    profile::time(3, || rows_to_ncp(n, o, hw, layout, tmp, bias, out));
    Ok(())
}
