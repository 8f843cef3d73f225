//! Slice-level convolution kernels: im2col / col2im, layout transposes and
//! the three GEMM-based cores every convolution pass reduces to.
//!
//! Notation: a convolution maps an *image* `[n, c, h, w]` to an *output*
//! `[n, o, oh, ow]` with a weight `[o, c, kh, kw]`. A transposed convolution
//! is the adjoint of such a convolution (its input is the "output", its result
//! the "image", and its weight `[c_in, c_out, kh, kw]` is exactly the adjoint
//! convolution's `[o, c, kh, kw]`), so three cores cover all six passes:
//!
//! * [`conv_fwd`]: image → output (conv forward, transposed-conv input grad);
//! * [`conv_bwd_data`]: output → image (conv input grad, transposed-conv forward);
//! * [`conv_bwd_weight`]: (image, output grad) → weight grad (both weight grads).

use rayon::prelude::*;

use crate::KernelError;
use crate::gemm::{MatRef, sgemm, sgemm_strided};

/// Shapes of one convolution in the "image → output" direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Geom {
    /// Batch size.
    pub n: usize,
    /// Image channels.
    pub c: usize,
    /// Image height.
    pub h: usize,
    /// Image width.
    pub w: usize,
    /// Output channels.
    pub o: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Output height.
    pub oh: usize,
    /// Output width.
    pub ow: usize,
    /// Stride (both axes).
    pub stride: usize,
    /// Zero padding (both axes).
    pub pad: usize,
    /// Dilation (both axes).
    pub dil: usize,
}

impl Geom {
    /// Rows of the column matrix: `c · kh · kw`.
    pub fn k(&self) -> usize {
        self.c * self.kh * self.kw
    }
    /// Output positions per sample.
    pub fn p(&self) -> usize {
        self.oh * self.ow
    }
    /// Columns of the column matrix: `n · oh · ow`.
    pub fn np(&self) -> usize {
        self.n * self.p()
    }
    /// Elements in the image tensor.
    pub fn image_len(&self) -> usize {
        self.n * self.c * self.h * self.w
    }
    /// Elements in the output tensor.
    pub fn out_len(&self) -> usize {
        self.n * self.o * self.p()
    }
    /// Elements in the weight tensor.
    pub fn weight_len(&self) -> usize {
        self.o * self.k()
    }
    /// True for a 1×1, stride-1, unpadded convolution, where the column matrix
    /// is the image itself and im2col can be skipped.
    fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.pad == 0
    }

    /// Range of output columns `ow` whose input column `ow·s − p + j·d` lies in
    /// `[0, len)`, for kernel offset `j`.
    #[inline(always)]
    fn valid_range(&self, j: usize, len: usize, out: usize) -> (usize, usize) {
        let off = (j * self.dil) as isize - self.pad as isize;
        let s = self.stride as isize;
        // lo: smallest o with o*s + off >= 0
        let lo = if off >= 0 { 0 } else { ((-off) + s - 1) / s };
        // hi: one past the largest o with o*s + off <= len - 1
        let last = len as isize - 1 - off;
        let hi = if last < 0 { 0 } else { last / s + 1 };
        let lo = (lo as usize).min(out);
        let hi = (hi as usize).clamp(lo, out);
        (lo, hi)
    }
}

/// Wall-clock accounting per kernel phase, on when `ASOR_KERNEL_PROFILE` is
/// set; the benchmark prints it. Costs two clock reads per phase.
pub mod profile {
    use std::sync::OnceLock;
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::time::Instant;

    /// Phase names, in [`report`] order.
    /// The first six are summed over threads (they run inside parallel
    /// regions); the last three are wall time of whole ops (called from the
    /// thread that drives the graph), so step time minus them is the time
    /// spent in candle's own ops and autograd.
    pub const NAMES: [&str; 9] = [
        "im2col",
        "col2im",
        "gemm",
        "transpose",
        "bias+sum",
        "elementwise",
        "conv ops (wall)",
        "batch-norm ops (wall)",
        "adamw (wall)",
    ];
    static NS: [AtomicU64; 9] = [const { AtomicU64::new(0) }; 9];

    fn on() -> bool {
        static ON: OnceLock<bool> = OnceLock::new();
        *ON.get_or_init(|| std::env::var_os("ASOR_KERNEL_PROFILE").is_some())
    }

    /// Runs `f`, charging its time to phase `i` when profiling.
    pub fn time<T>(i: usize, f: impl FnOnce() -> T) -> T {
        if !on() {
            return f();
        }
        let t = Instant::now();
        let r = f();
        NS[i].fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
        r
    }

    /// Seconds per phase since the last call, and resets them.
    pub fn report() -> Vec<(&'static str, f64)> {
        NAMES
            .iter()
            .zip(&NS)
            .map(|(n, a)| (*n, a.swap(0, Ordering::Relaxed) as f64 * 1e-9))
            .collect()
    }
}

/// A reusable f32 buffer from a process-wide pool. Every user overwrites the
/// whole buffer (im2col, GEMM without accumulation, transposes), so recycled
/// memory is handed out without re-zeroing: that memset was ~5% of a step.
struct Scratch(Vec<f32>);

static POOL: std::sync::Mutex<Vec<Vec<f32>>> = std::sync::Mutex::new(Vec::new());

impl Scratch {
    fn take(len: usize) -> Self {
        let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
        // Smallest pooled buffer that is large enough, else a fresh one.
        let best = pool
            .iter()
            .enumerate()
            .filter(|(_, b)| b.len() >= len)
            .min_by_key(|(_, b)| b.len())
            .map(|(i, _)| i);
        match best {
            Some(i) => Scratch(pool.swap_remove(i)),
            None => Scratch(vec![0f32; len]),
        }
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
        let buf = std::mem::take(&mut self.0);
        // Enough buffers for every one live at once in a pass on each
        // thread (column matrix, transposed gradient, partial weight
        // gradient, col2im plane); when full, the smallest one goes, so the
        // large sizes a network needs stay pooled instead of being
        // re-allocated (and zeroed) on every call.
        if pool.len() < POOL_BUFFERS {
            pool.push(buf);
        } else if let Some((i, _)) = pool
            .iter()
            .enumerate()
            .min_by_key(|(_, b)| b.len())
            .filter(|(_, b)| b.len() < buf.len())
        {
            pool[i] = buf;
        }
    }
}

/// Buffers kept in the scratch pool.
const POOL_BUFFERS: usize = 16;

/// A zeroed buffer of `len` elements with room for `extra` more. Large ones
/// are zeroed by the worker threads (the caller is the one thread driving
/// candle's graph; a serial multi-MB memset there left the other cores idle).
pub(crate) fn zeroed(len: usize, extra: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(len + extra);
    if len < 1 << 16 {
        v.resize(len, 0.0);
    } else {
        v.par_extend(rayon::iter::repeat_n(0f32, len).with_min_len(1 << 14));
    }
    v
}

/// Kernel worker count: the crate's knob, at least 1.
fn threads() -> usize {
    crate::num_threads().max(1)
}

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
fn phase_split_applies(g: &Geom) -> bool {
    g.stride == 2 && g.dil == 1 && g.oh == g.h.div_ceil(2) && g.ow == g.w.div_ceil(2)
}

/// Where a plane shifted by `(sy, sx)` overlaps itself (see [`shifted_plane`]):
/// rows `ylo..yhi` and columns `lo..hi` of the destination are in range, and
/// destination `[a + s_lo, a + s_hi)` (`a = ylo·w`) is one run of the source
/// starting at `from`.
struct Shift {
    ylo: usize,
    yhi: usize,
    lo: usize,
    hi: usize,
    s_lo: usize,
    s_hi: usize,
    from: usize,
}

impl Shift {
    #[inline(always)]
    fn new(h: usize, w: usize, sy: isize, sx: isize) -> Self {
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
    fn zero_wrapped(&self, d: &mut [f32], w: usize) {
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
fn phase_tap(g: &Geom, ki: usize, kj: usize) -> (usize, isize, isize) {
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
fn shifted_plane(d: &mut [f32], plane: &[f32], h: usize, w: usize, sy: isize, sx: isize) {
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
fn split_phases(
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
fn im2col_s2_impl(g: &Geom, img: &[f32], col: &mut [f32], phases: &mut [f32]) {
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
fn im2col_impl(g: &Geom, img: &[f32], col: &mut [f32]) {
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
fn gather(d: &mut [f32], src: &[f32], s: usize) {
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
fn scatter_add(d: &mut [f32], src: &[f32], s: usize) {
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
fn shifted_plane_add(plane: &mut [f32], d: &mut [f32], h: usize, w: usize, sy: isize, sx: isize) {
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
fn col2im_phases_impl(g: &Geom, col: &mut [f32], img: &mut [f32], tmp: &mut [f32]) {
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
fn col2im_s2_impl(g: &Geom, col: &[f32], img: &mut [f32], tmp: &mut [f32]) {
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
fn col2im_impl(g: &Geom, col: &mut [f32], img: &mut [f32]) {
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

/// `[n, c, p]` → `[c, n·p]`.
pub fn ncp_to_cnp(n: usize, c: usize, p: usize, src: &[f32], dst: &mut [f32]) {
    ncp_to_rows(n, c, p, (n * p, p), src, dst)
}

/// `[n, c, p]` into channel rows: plane `(b, ci)` goes to
/// `dst[ci·row + b·step ..][..p]` (`step ≥ p`; what lies between is not touched).
fn ncp_to_rows(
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
fn rows_to_ncp(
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

fn check(len: usize, want: usize, what: &'static str) -> Result<(), KernelError> {
    if len != want {
        return Err(KernelError::Shape(what));
    }
    Ok(())
}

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
struct Plan {
    /// The groups' sample ranges, in order, covering the batch.
    groups: Vec<std::ops::Range<usize>>,
    /// Threads for each GEMM (1 when the groups themselves are parallel).
    gemm_threads: usize,
}

impl Plan {
    fn new(g: &Geom) -> Self {
        Self::sized(g, group_floats(), 64, 1024)
    }

    /// For weight gradients, whose GEMM reduces over the group's columns and
    /// re-reads / re-writes the whole weight gradient per group: larger
    /// groups (~2 MiB of column matrix) amortise that.
    fn for_weight(g: &Geom) -> Self {
        Self::sized(g, 512 * 1024, 256, 4096)
    }

    /// Groups of at most about `floats` column-matrix elements (`lo..=hi`
    /// GEMM columns), as many as a multiple of the threads.
    fn sized(g: &Geom, floats: usize, lo: usize, hi: usize) -> Self {
        Self::with_threads(g, floats, lo, hi, threads())
    }

    fn with_threads(g: &Geom, floats: usize, lo: usize, hi: usize, t: usize) -> Self {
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
    fn pieces<'a>(&self, v: &'a [f32], unit: usize) -> Vec<&'a [f32]> {
        self.groups
            .iter()
            .map(|r| &v[r.start * unit..r.end * unit])
            .collect()
    }

    /// [`Plan::pieces`] of a mutable buffer.
    fn pieces_mut<'a>(&self, v: &'a mut [f32], unit: usize) -> Vec<&'a mut [f32]> {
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
    fn runs(&self) -> Vec<std::ops::Range<usize>> {
        let groups = self.groups.len();
        let t = threads().min(groups).max(1);
        (0..t)
            .map(|r| r * groups / t..(r + 1) * groups / t)
            .collect()
    }
}

/// Column-matrix elements per sample group: `ASOR_KERNEL_GROUP_FLOATS`, else
/// 256 Ki (1 MiB, half an L2).
fn group_floats() -> usize {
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
fn sub(g: &Geom, n: usize) -> Geom {
    Geom { n, ..*g }
}

/// An activation fused into a convolution, applied to its output in place
/// while the output is still in cache.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Act {
    /// Leaky ReLU with this slope (0 is ReLU).
    Leaky(f32),
    /// Hyperbolic tangent.
    Tanh,
}

impl Act {
    /// Applies the activation to `x` in place.
    pub fn apply(self, x: &mut [f32]) {
        match self {
            Act::Leaky(a) => leaky_relu_inplace(x, a),
            Act::Tanh => x.iter_mut().for_each(|v| *v = v.tanh()),
        }
    }
}

/// Leaky ReLU in place (`slope` 0 is ReLU).
pub fn leaky_relu_inplace(x: &mut [f32], slope: f32) {
    crate::ops::simd(
        #[inline(always)]
        || leaky_relu_impl(x, slope),
    )
}

#[inline(always)]
fn leaky_relu_impl(x: &mut [f32], slope: f32) {
    for v in x.iter_mut() {
        if *v < 0.0 {
            *v *= slope;
        }
    }
}

/// `out = conv(img, w) (+ bias)`; `img` is `[n,c,h,w]`, `w` is `[o,c,kh,kw]`.
pub fn conv_fwd(
    g: &Geom,
    img: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
) -> Result<Vec<f32>, KernelError> {
    conv_fwd_act(g, img, w, bias, None)
}

/// [`conv_fwd`] followed by the activation `act` (if given), applied to each
/// group's output while it is still in cache.
pub fn conv_fwd_act(
    g: &Geom,
    img: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    act: Option<Act>,
) -> Result<Vec<f32>, KernelError> {
    check(img.len(), g.image_len(), "conv image")?;
    check(w.len(), g.weight_len(), "conv weight")?;
    if stacked_applies(g) {
        return stacked_fwd(g, img, &stack_weights(g, w, false), bias, act, 0);
    }
    let plan = Plan::new(g);
    let k = g.k();
    let (isz, osz) = (g.c * g.h * g.w, g.o * g.p());
    let mut out = zeroed(g.out_len(), 0);
    plan.pieces_mut(&mut out, osz)
        .into_par_iter()
        .zip(plan.pieces(img, isz))
        .try_for_each(|(o, x)| {
            let sg = sub(g, x.len() / isz);
            let mut col_buf = Scratch::take(k * sg.np());
            let col = group_col(&sg, x, &mut col_buf);
            fwd_gemm(&sg, col, w, bias, o, plan.gemm_threads)?;
            if let Some(a) = act {
                profile::time(5, || a.apply(o));
            }
            Ok(())
        })?;
    Ok(out)
}

/// Whether a convolution is a stride-1 "same" convolution with an odd square
/// kernel (k3 s1 p1, ...) on images of at least 16 rows per padding row,
/// which [`stacked_fwd`] computes without an im2col. (On 8 × 8 images its
/// junk rows are an eighth of the work and its GEMMs are short; measured
/// slower there than im2col + GEMM, and faster from 16 × 16 up.)
fn stacked_applies(g: &Geom) -> bool {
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
fn stack_weights(g: &Geom, w: &[f32], adjoint: bool) -> Vec<f32> {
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
fn stacked_fwd(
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
fn stack_images(sg: &Geom, x: &[f32], xs: &mut [f32]) {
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
fn stacked_bwd_weight_group(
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
fn unstack_weight_grad(g: &Geom, dw: Vec<f32>) -> Vec<f32> {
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
fn stacked_fwd_group(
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

/// Output positions per sample from which a group's GEMMs run one per
/// sample, straight between the NCHW tensor and the column matrix, instead
/// of one GEMM over the whole group plus a layout transpose: at 16 × 16 and
/// up a per-sample GEMM is wide enough, and the transpose was a pass over
/// the output (or its gradient) each time.
const PER_SAMPLE_MIN_P: usize = 256;

/// One group's `out[n, o, p] = w · col (+ bias)` from its column matrix: a
/// one-sample group straight into the output, a larger one through a
/// `[o, n·p]` buffer and a layout transpose (which adds the bias).
fn fwd_gemm(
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
fn bwd_data_group(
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

/// `img_grad = convᵀ(out_grad, w) (+ bias)`: the adjoint of [`conv_fwd`].
/// `bias` (length `c`) is only used by the transposed-convolution forward.
pub fn conv_bwd_data(
    g: &Geom,
    dout: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
) -> Result<Vec<f32>, KernelError> {
    conv_bwd_data_act(g, dout, w, bias, None)
}

/// [`conv_bwd_data`] followed by the activation `act` (if given): the fused
/// transposed-convolution forward.
pub fn conv_bwd_data_act(
    g: &Geom,
    dout: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    act: Option<Act>,
) -> Result<Vec<f32>, KernelError> {
    bwd_data(g, dout, w, bias, act, 0)
}

/// [`conv_bwd_data_act`] into a buffer with room for `extra` more elements.
fn bwd_data(
    g: &Geom,
    dout: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    act: Option<Act>,
    extra: usize,
) -> Result<Vec<f32>, KernelError> {
    check(dout.len(), g.out_len(), "conv output grad")?;
    check(w.len(), g.weight_len(), "conv weight")?;
    if stacked_applies(g) {
        // The adjoint of a "same" convolution is one too.
        let adj = Geom {
            c: g.o,
            o: g.c,
            ..*g
        };
        return stacked_fwd(&adj, dout, &stack_weights(g, w, true), bias, act, extra);
    }
    let plan = Plan::new(g);
    let (isz, osz) = (g.c * g.h * g.w, g.o * g.p());
    let mut img = zeroed(g.image_len(), extra);
    plan.pieces_mut(&mut img, isz)
        .into_par_iter()
        .zip(plan.pieces(dout, osz))
        .try_for_each(|(x, d)| {
            let sg = sub(g, d.len() / osz);
            bwd_data_group(&sg, d, w, x, plan.gemm_threads)?;
            if let Some(b) = bias {
                profile::time(4, || add_bias(g.c, g.h * g.w, b, x));
            }
            if let Some(a) = act {
                profile::time(5, || a.apply(x));
            }
            Ok(())
        })?;
    Ok(img)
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
fn bwd_weight_group(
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
fn reduce_transpose_ko(k: usize, o: usize, parts: &[Scratch]) -> Vec<f32> {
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
fn weight_partials<P, F>(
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
fn group_col<'a>(sg: &Geom, x: &'a [f32], buf: &'a mut Scratch) -> &'a [f32] {
    if sg.is_pointwise() && sg.n == 1 {
        return x;
    }
    let len = sg.k() * sg.np();
    let c = &mut buf.0[..len];
    profile::time(0, || im2col(sg, x, c));
    c
}

/// Weight gradient `[o, c, kh, kw]` of [`conv_fwd`] given the image and the output gradient.
pub fn conv_bwd_weight(g: &Geom, img: &[f32], dout: &[f32]) -> Result<Vec<f32>, KernelError> {
    Ok(
        conv_bwd(g, img, dout, &vec![0f32; g.weight_len()], false, true)?
            .1
            .unwrap_or_default(),
    )
}

/// Both gradients of [`conv_fwd`], sharing each group's transposed output
/// gradient and column matrix. Returns (image grad, weight grad).
#[allow(clippy::type_complexity)] // Two optional gradients.
pub fn conv_bwd(
    g: &Geom,
    img: &[f32],
    dout: &[f32],
    w: &[f32],
    need_dimg: bool,
    need_dw: bool,
) -> Result<(Option<Vec<f32>>, Option<Vec<f32>>), KernelError> {
    check(img.len(), g.image_len(), "conv image")?;
    check(dout.len(), g.out_len(), "conv output grad")?;
    check(w.len(), g.weight_len(), "conv weight")?;
    let plan = Plan::for_weight(g);
    let (isz, osz, wlen) = (g.c * g.h * g.w, g.o * g.p(), g.weight_len());
    // Room for the weight gradient, which the caller appends.
    let dimg = if need_dimg {
        Some(bwd_data(
            g,
            dout,
            w,
            None,
            None,
            if need_dw { wlen } else { 0 },
        )?)
    } else {
        None
    };
    let dw = if need_dw {
        let (xs, ds) = (plan.pieces(img, isz), plan.pieces(dout, osz));
        let stacked = stacked_applies(g);
        let runs = plan.runs();
        let pieces = vec![(); runs.len()];
        let parts = weight_partials(runs, pieces, wlen, |run, (), acc| {
            for (i, gi) in run.enumerate() {
                let (x, d) = (xs[gi], ds[gi]);
                let sg = sub(g, d.len() / osz);
                if stacked {
                    stacked_bwd_weight_group(&sg, x, d, acc, i > 0, plan.gemm_threads)?;
                    continue;
                }
                let mut buf = Scratch::take(sg.k() * sg.np());
                let col = group_col(&sg, x, &mut buf);
                bwd_weight_group(&sg, col, d, acc, i > 0, plan.gemm_threads)?;
            }
            Ok(())
        })?;
        let dw = profile::time(3, || reduce_transpose_ko(g.k(), g.o, &parts));
        Some(if stacked {
            unstack_weight_grad(g, dw)
        } else {
            dw
        })
    } else {
        None
    };
    Ok((dimg, dw))
}

/// Both gradients of a transposed convolution `out = conv_bwd_data(x, w)`
/// given the gradient `dimg` of its result; they share each group's
/// unfolding of `dimg`. Returns (x grad `[n, o, oh, ow]`, weight grad).
#[allow(clippy::type_complexity)] // Two optional gradients.
pub fn conv_t_bwd(
    g: &Geom,
    dimg: &[f32],
    x: &[f32],
    w: &[f32],
    need_dx: bool,
    need_dw: bool,
) -> Result<(Option<Vec<f32>>, Option<Vec<f32>>), KernelError> {
    check(dimg.len(), g.image_len(), "conv-transpose output grad")?;
    check(x.len(), g.out_len(), "conv-transpose input")?;
    check(w.len(), g.weight_len(), "conv-transpose weight")?;
    let plan = if need_dw {
        Plan::for_weight(g)
    } else {
        Plan::new(g)
    };
    let (k, p) = (g.k(), g.p());
    let (isz, osz, wlen) = (g.c * g.h * g.w, g.o * p, g.weight_len());
    let (dimgs, xs) = (plan.pieces(dimg, isz), plan.pieces(x, osz));
    let runs = plan.runs();
    let mut dx = if need_dx {
        zeroed(g.out_len(), if need_dw { wlen } else { 0 })
    } else {
        Vec::new()
    };
    // Each run's groups' slices of dx (none when dx is not wanted).
    let mut dx_groups = if need_dx {
        plan.pieces_mut(&mut dx, osz)
    } else {
        Vec::new()
    };
    let pieces: Vec<Vec<&mut [f32]>> = runs
        .iter()
        .map(|r| {
            let take = if need_dx { r.len() } else { 0 };
            dx_groups.drain(..take).collect()
        })
        .collect();
    let parts = weight_partials(
        runs,
        pieces,
        if need_dw { wlen } else { 0 },
        |run, mut dxr, acc| {
            for (i, gi) in run.enumerate() {
                let (di, xg) = (dimgs[gi], xs[gi]);
                let sg = sub(g, xg.len() / osz);
                let np = sg.np();
                let mut buf = Scratch::take(k * np);
                let col = group_col(&sg, di, &mut buf);
                if need_dw {
                    bwd_weight_group(&sg, col, xg, acc, i > 0, plan.gemm_threads)?;
                }
                if let Some(o) = dxr.get_mut(i) {
                    fwd_gemm(&sg, col, w, None, o, plan.gemm_threads)?;
                }
            }
            Ok(())
        },
    )?;
    let dw = if need_dw {
        Some(profile::time(3, || reduce_transpose_ko(g.k(), g.o, &parts)))
    } else {
        None
    };
    Ok((if need_dx { Some(dx) } else { None }, dw))
}

#[cfg(test)]
mod tests {
    use super::*;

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
