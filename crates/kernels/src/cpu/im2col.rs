//! im2col and col2im: an image unfolded into its column matrix and folded
//! back (adding overlaps), with the stride-2 phase split that turns both
//! into plain shifted plane copies.

use super::Geom;
use super::pool::Scratch;

/// Unfolds the image into the column matrix `[c·kh·kw, n·oh·ow]` (sequential:
/// callers parallelise over sample groups). Compiled for the best vector ISA
/// the CPU has (the crate itself targets baseline x86-64).
pub fn im2col(g: &Geom, img: &[f32], col: &mut [f32]) {
    if phase_split_applies(g) {
        let mut phases = Scratch::take(g.n * g.c * 4 * g.p());
        return crate::ops::simd(
            #[inline(always)]
            || im2col_s2_impl(g, img, col, &mut phases.0),
        );
    }
    crate::ops::simd(
        #[inline(always)]
        || im2col_impl(g, img, col),
    )
}

/// Whether a stride-2 convolution's output is exactly half its input
/// (rounded up) on both axes, as for k3 s2 p1 and, on even sizes, k4 s2 p1
/// and k2 s2 p0: then each of the image's four pixel phases (even / odd rows
/// × even / odd columns) is a plane of the output's size, and every kernel
/// offset reads one phase plane shifted by at most a pixel or two.
pub(super) fn phase_split_applies(g: &Geom) -> bool {
    g.stride == 2 && g.dil == 1 && g.oh == g.h.div_ceil(2) && g.ow == g.w.div_ceil(2)
}

/// Where a plane shifted by `(sy, sx)` overlaps itself (see [`shifted_plane`]):
/// rows `ylo..yhi` and columns `lo..hi` of the destination are in range, and
/// destination `[a + s_lo, a + s_hi)` (`a = ylo·w`) is one run of the source
/// starting at `from`.
pub(super) struct Shift {
    pub(super) ylo: usize,
    pub(super) yhi: usize,
    pub(super) lo: usize,
    pub(super) hi: usize,
    pub(super) s_lo: usize,
    pub(super) s_hi: usize,
    pub(super) from: usize,
}

impl Shift {
    #[inline(always)]
    pub(super) fn new(h: usize, w: usize, sy: isize, sx: isize) -> Self {
        let (hi_, wi) = (h as isize, w as isize);
        let ylo = (-sy).clamp(0, hi_) as usize;
        let yhi = ((hi_ - sy).clamp(0, hi_) as usize).max(ylo);
        let lo = (-sx).clamp(0, wi) as usize;
        let hi = ((wi - sx).clamp(0, wi) as usize).max(lo);
        let src0 = (ylo as isize + sy) * wi + sx;
        let s_lo = ((-src0).max(0) as usize).min((yhi - ylo) * w);
        let s_hi = ((h * w) as isize - src0)
            .min(((yhi - ylo) * w) as isize)
            .max(0) as usize;
        let from = (src0 + s_lo as isize).max(0) as usize;
        Self {
            ylo,
            yhi,
            lo,
            hi,
            s_lo,
            s_hi: s_hi.max(s_lo),
            from,
        }
    }

    /// Zeroes the wrapped columns (outside `lo..hi`) of the in-range rows of `d`.
    #[inline(always)]
    pub(super) fn zero_wrapped(&self, d: &mut [f32], w: usize) {
        if self.lo > 0 || self.hi < w {
            for r in d[self.ylo * w..self.yhi * w].chunks_exact_mut(w) {
                r[..self.lo].fill(0.0);
                r[self.hi..].fill(0.0);
            }
        }
    }
}

/// For kernel offset `(ki, kj)` of a phase-split convolution: the pixel
/// phase it reads (`ry·2 + rx`) and its shift within that phase plane.
#[inline(always)]
pub(super) fn phase_tap(g: &Geom, ki: usize, kj: usize) -> (usize, isize, isize) {
    let ay = ki as isize - g.pad as isize;
    let ax = kj as isize - g.pad as isize;
    let phase = (ay.rem_euclid(2) * 2 + ax.rem_euclid(2)) as usize;
    (phase, ay.div_euclid(2), ax.div_euclid(2))
}

/// `d[oy·w + ox] = plane[(oy + sy)·w + ox + sx]` where that lies inside the
/// `h × w` plane, else 0: one long copy of the in-range part plus zeroing of
/// the out-of-plane rows and of the columns whose source wrapped to a
/// neighbouring row (instead of one short copy per row).
#[inline(always)]
pub(super) fn shifted_plane(
    d: &mut [f32],
    plane: &[f32],
    h: usize,
    w: usize,
    sy: isize,
    sx: isize,
) {
    let d = &mut d[..h * w];
    let t = Shift::new(h, w, sy, sx);
    let (a, b) = (t.ylo * w, t.yhi * w);
    d[..a].fill(0.0);
    d[b..].fill(0.0);
    if a == b {
        return;
    }
    if t.s_lo < t.s_hi {
        let run = t.s_hi - t.s_lo;
        d[a + t.s_lo..a + t.s_hi].copy_from_slice(&plane[t.from..t.from + run]);
    }
    d[a..a + t.s_lo].fill(0.0);
    d[a + t.s_hi..b].fill(0.0);
    t.zero_wrapped(d, w);
}

/// Splits every `h × w` plane of `img` (`[n·c]` planes) into its four pixel
/// phases, `phases[plane][ry·2 + rx]` being the `ph × pw` plane of pixels
/// `(2t + ry, 2u + rx)` (zero past the image's edge).
#[inline(always)]
pub(super) fn split_phases(
    img: &[f32],
    planes: usize,
    h: usize,
    w: usize,
    ph: usize,
    pw: usize,
    phases: &mut [f32],
) {
    let q = ph * pw;
    for (src, dst) in img
        .chunks_exact(h * w)
        .zip(phases.chunks_exact_mut(4 * q))
        .take(planes)
    {
        for t in 0..ph {
            for ry in 0..2 {
                let iy = 2 * t + ry;
                let (p0, rest) = dst[(2 * ry) * q..].split_at_mut(q);
                let (even, odd) = (
                    &mut p0[t * pw..(t + 1) * pw],
                    &mut rest[t * pw..(t + 1) * pw],
                );
                if iy >= h {
                    even.fill(0.0);
                    odd.fill(0.0);
                    continue;
                }
                let row = &src[iy * w..(iy + 1) * w];
                for ((e, o), pair) in even.iter_mut().zip(odd.iter_mut()).zip(row.chunks_exact(2)) {
                    *e = pair[0];
                    *o = pair[1];
                }
                if w % 2 == 1 {
                    even[pw - 1] = row[w - 1];
                    odd[pw - 1] = 0.0;
                }
            }
        }
    }
}

/// [`im2col`] of a stride-2 convolution through its phase planes (see
/// [`phase_split_applies`]): one shifted copy of a phase plane per kernel
/// offset and sample.
#[inline(always)]
pub(super) fn im2col_s2_impl(g: &Geom, img: &[f32], col: &mut [f32], phases: &mut [f32]) {
    let (np, p) = (g.np(), g.p());
    let phases = &mut phases[..g.n * g.c * 4 * p];
    split_phases(img, g.n * g.c, g.h, g.w, g.oh, g.ow, phases);
    for (row, dst) in col[..g.k() * np].chunks_exact_mut(np).enumerate() {
        let ci = row / (g.kh * g.kw);
        let ki = (row / g.kw) % g.kh;
        let kj = row % g.kw;
        let (phase, sy, sx) = phase_tap(g, ki, kj);
        for n in 0..g.n {
            let at = ((n * g.c + ci) * 4 + phase) * p;
            let d = &mut dst[n * p..(n + 1) * p];
            shifted_plane(d, &phases[at..at + p], g.oh, g.ow, sy, sx);
        }
    }
}

#[inline(always)]
pub(super) fn im2col_impl(g: &Geom, img: &[f32], col: &mut [f32]) {
    let np = g.np();
    let p = g.p();
    let hw = g.h * g.w;
    // "Same" stride-1 convolutions (k3 s1 p1, ...) keep the row length, so a
    // kernel offset is one constant shift of the whole plane.
    let same = g.stride == 1 && g.ow == g.w && g.oh == g.h;
    for (row, dst) in col[..g.k() * np].chunks_exact_mut(np).enumerate() {
        let ci = row / (g.kh * g.kw);
        let ki = (row / g.kw) % g.kh;
        let kj = row % g.kw;
        if same {
            let shift = (ki * g.dil) as isize - g.pad as isize;
            let xshift = (kj * g.dil) as isize - g.pad as isize;
            for n in 0..g.n {
                let plane = &img[(n * g.c + ci) * hw..(n * g.c + ci + 1) * hw];
                shifted_plane(&mut dst[n * p..(n + 1) * p], plane, g.h, g.w, shift, xshift);
            }
            continue;
        }
        let (lo, hi) = g.valid_range(kj, g.w, g.ow);
        for n in 0..g.n {
            let plane = &img[(n * g.c + ci) * hw..(n * g.c + ci + 1) * hw];
            for oy in 0..g.oh {
                let d = &mut dst[n * p + oy * g.ow..n * p + (oy + 1) * g.ow];
                let iy = (oy * g.stride + ki * g.dil) as isize - g.pad as isize;
                if iy < 0 || iy >= g.h as isize || lo >= hi {
                    d.fill(0.0);
                    continue;
                }
                let src = &plane[iy as usize * g.w..(iy as usize + 1) * g.w];
                d[..lo].fill(0.0);
                d[hi..].fill(0.0);
                let x0 = lo * g.stride + kj * g.dil - g.pad;
                gather(&mut d[lo..hi], &src[x0..], g.stride);
            }
        }
    }
}

/// `d[t] = src[t · s]`, with the common strides written so they vectorise.
#[inline(always)]
pub(super) fn gather(d: &mut [f32], src: &[f32], s: usize) {
    let n = d.len();
    if n == 0 {
        return;
    }
    match s {
        1 => d.copy_from_slice(&src[..n]),
        2 => {
            // Pairs cover all but the last element, which may be the final
            // column of the row (no partner).
            for (v, pair) in d[..n - 1].iter_mut().zip(src.chunks_exact(2)) {
                *v = pair[0];
            }
            d[n - 1] = src[2 * (n - 1)];
        }
        _ => {
            for (t, v) in d.iter_mut().enumerate() {
                *v = src[t * s];
            }
        }
    }
}

/// `d[t · s] += src[t]`, the adjoint of [`gather`].
#[inline(always)]
pub(super) fn scatter_add(d: &mut [f32], src: &[f32], s: usize) {
    let n = src.len();
    if n == 0 {
        return;
    }
    match s {
        1 => {
            for (dv, sv) in d[..n].iter_mut().zip(src) {
                *dv += *sv;
            }
        }
        2 => {
            for (pair, sv) in d.chunks_exact_mut(2).zip(&src[..n - 1]) {
                pair[0] += *sv;
            }
            d[2 * (n - 1)] += src[n - 1];
        }
        _ => {
            for (t, sv) in src.iter().enumerate() {
                d[t * s] += *sv;
            }
        }
    }
}

/// Folds the column matrix back onto the image, summing overlaps (the adjoint
/// of [`im2col`]). `img` is overwritten; `col` is scratch: the entries that
/// fall outside the image are zeroed on the way. Sequential and
/// ISA-dispatched, like [`im2col`].
pub fn col2im(g: &Geom, col: &mut [f32], img: &mut [f32]) {
    if phase_split_applies(g) {
        let mut tmp = Scratch::take(4 * g.p());
        return crate::ops::simd(
            #[inline(always)]
            || col2im_phases_impl(g, col, img, &mut tmp.0),
        );
    }
    if g.stride == 2 {
        let mut tmp = Scratch::take(2 * g.h * g.w.div_ceil(2));
        return crate::ops::simd(
            #[inline(always)]
            || col2im_s2_impl(g, col, img, &mut tmp.0),
        );
    }
    crate::ops::simd(
        #[inline(always)]
        || col2im_impl(g, col, img),
    )
}

/// The adjoint of [`shifted_plane`]: `plane[(oy + sy)·w + ox + sx] +=
/// d[oy·w + ox]` where that lies inside the plane. One long add over the
/// in-range rows, after zeroing `d`'s wrapped columns (which the long add
/// would otherwise fold onto a neighbouring row).
#[inline(always)]
pub(super) fn shifted_plane_add(
    plane: &mut [f32],
    d: &mut [f32],
    h: usize,
    w: usize,
    sy: isize,
    sx: isize,
) {
    let t = Shift::new(h, w, sy, sx);
    if t.ylo == t.yhi {
        return;
    }
    t.zero_wrapped(d, w);
    if t.s_lo < t.s_hi {
        let a = t.ylo * w;
        let dst = &mut plane[t.from..t.from + (t.s_hi - t.s_lo)];
        for (pv, dv) in dst.iter_mut().zip(&d[a + t.s_lo..a + t.s_hi]) {
            *pv += *dv;
        }
    }
}

/// [`col2im`] of a stride-2 convolution through its phase planes (the
/// adjoint of [`im2col_s2_impl`]): each kernel offset's block is added to
/// its phase plane, shifted, and the four phases are interleaved back.
#[inline(always)]
pub(super) fn col2im_phases_impl(g: &Geom, col: &mut [f32], img: &mut [f32], tmp: &mut [f32]) {
    let (np, p) = (g.np(), g.p());
    let (kk, pw) = (g.kh * g.kw, g.ow);
    let tmp = &mut tmp[..4 * p];
    for (plane_idx, plane) in img[..g.image_len()].chunks_exact_mut(g.h * g.w).enumerate() {
        tmp.fill(0.0);
        let (n, ci) = (plane_idx / g.c, plane_idx % g.c);
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let row = ci * kk + ki * g.kw + kj;
                let (phase, sy, sx) = phase_tap(g, ki, kj);
                let at = row * np + n * p;
                let plane = &mut tmp[phase * p..(phase + 1) * p];
                shifted_plane_add(plane, &mut col[at..at + p], g.oh, g.ow, sy, sx);
            }
        }
        for (iy, dst) in plane.chunks_exact_mut(g.w).enumerate() {
            let (t, ry) = (iy / 2, iy % 2);
            let even = &tmp[(2 * ry) * p + t * pw..(2 * ry) * p + (t + 1) * pw];
            let odd = &tmp[(2 * ry + 1) * p + t * pw..(2 * ry + 1) * p + (t + 1) * pw];
            for ((pair, &e), &o) in dst.chunks_exact_mut(2).zip(even).zip(odd) {
                pair[0] = e;
                pair[1] = o;
            }
            if g.w % 2 == 1 {
                dst[g.w - 1] = even[pw - 1];
            }
        }
    }
}

/// [`col2im`] for stride 2. A strided scatter-add (`row[2t + r] += v[t]`)
/// does not vectorise, so each plane is accumulated *phase-split*: image row
/// `iy` is kept as its even columns followed by its odd columns (`pw` each),
/// where every kernel offset's contribution is one contiguous add; the plane
/// is then interleaved back in one pass.
#[inline(always)]
pub(super) fn col2im_s2_impl(g: &Geom, col: &[f32], img: &mut [f32], tmp: &mut [f32]) {
    let np = g.np();
    let p = g.p();
    let hw = g.h * g.w;
    let kk = g.kh * g.kw;
    let pw = g.w.div_ceil(2);
    let tmp = &mut tmp[..2 * g.h * pw];
    for (plane_idx, plane) in img[..g.image_len()].chunks_exact_mut(hw).enumerate() {
        tmp.fill(0.0);
        let n = plane_idx / g.c;
        let ci = plane_idx % g.c;
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let row = ci * kk + ki * g.kw + kj;
                let (lo, hi) = g.valid_range(kj, g.w, g.ow);
                if lo >= hi {
                    continue;
                }
                // Image column (ox + q)·2 + r for output column ox.
                let off = (kj * g.dil) as isize - g.pad as isize;
                let (q, r) = (off.div_euclid(2), off.rem_euclid(2) as usize);
                let t0 = (lo as isize + q) as usize;
                let src_row = &col[row * np + n * p..row * np + (n + 1) * p];
                for oy in 0..g.oh {
                    let iy = (oy * 2 + ki * g.dil) as isize - g.pad as isize;
                    if iy < 0 || iy >= g.h as isize {
                        continue;
                    }
                    let s = &src_row[oy * g.ow + lo..oy * g.ow + hi];
                    let base = (iy as usize * 2 + r) * pw + t0;
                    for (d, v) in tmp[base..base + s.len()].iter_mut().zip(s) {
                        *d += *v;
                    }
                }
            }
        }
        for (dst, src) in plane.chunks_exact_mut(g.w).zip(tmp.chunks_exact(2 * pw)) {
            let (even, odd) = src.split_at(pw);
            let pairs = dst.chunks_exact_mut(2);
            for ((pair, &e), &o) in pairs.zip(even).zip(odd) {
                pair[0] = e;
                pair[1] = o;
            }
            if g.w % 2 == 1 {
                dst[g.w - 1] = even[pw - 1];
            }
        }
    }
}

#[inline(always)]
pub(super) fn col2im_impl(g: &Geom, col: &mut [f32], img: &mut [f32]) {
    let np = g.np();
    let p = g.p();
    let hw = g.h * g.w;
    let kk = g.kh * g.kw;
    // "Same" stride-1 convolutions: each kernel offset is one shifted plane.
    let same = g.stride == 1 && g.ow == g.w && g.oh == g.h;
    for (plane_idx, plane) in img[..g.image_len()].chunks_exact_mut(hw).enumerate() {
        plane.fill(0.0);
        let n = plane_idx / g.c;
        let ci = plane_idx % g.c;
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let row = ci * kk + ki * g.kw + kj;
                if same {
                    let at = row * np + n * p;
                    shifted_plane_add(
                        plane,
                        &mut col[at..at + p],
                        g.h,
                        g.w,
                        (ki * g.dil) as isize - g.pad as isize,
                        (kj * g.dil) as isize - g.pad as isize,
                    );
                    continue;
                }
                let (lo, hi) = g.valid_range(kj, g.w, g.ow);
                if lo >= hi {
                    continue;
                }
                let x0 = lo * g.stride + kj * g.dil - g.pad;
                let src_row = &col[row * np + n * p..row * np + (n + 1) * p];
                for oy in 0..g.oh {
                    let iy = (oy * g.stride + ki * g.dil) as isize - g.pad as isize;
                    if iy < 0 || iy >= g.h as isize {
                        continue;
                    }
                    let s = &src_row[oy * g.ow + lo..oy * g.ow + hi];
                    let d = &mut plane[iy as usize * g.w..(iy as usize + 1) * g.w];
                    scatter_add(&mut d[x0..], s, g.stride);
                }
            }
        }
    }
}
