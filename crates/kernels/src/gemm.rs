//! A bounds-checked, safe wrapper around the `gemm` crate's strided f32 GEMM.
//!
//! The `gemm` crate's entry point takes raw pointers and strides, so it is
//! `unsafe`. This module is the only place in the crate that calls it: every
//! caller goes through [`sgemm`], which checks that each strided matrix lies
//! inside its slice before handing the pointers over.
#![allow(unsafe_code)] // Justified above: the `gemm` crate's API is raw-pointer based.

use crate::KernelError;

/// A read-only strided matrix view: element `(i, j)` is `data[i * rs + j * cs]`.
#[derive(Clone, Copy)]
pub(crate) struct MatRef<'a> {
    pub data: &'a [f32],
    pub rs: usize,
    pub cs: usize,
}

impl<'a> MatRef<'a> {
    /// A row-major matrix with `cols` columns.
    pub fn rows(data: &'a [f32], cols: usize) -> Self {
        Self {
            data,
            rs: cols,
            cs: 1,
        }
    }
    /// The transpose of a row-major matrix with `cols` columns.
    pub fn rows_t(data: &'a [f32], cols: usize) -> Self {
        Self {
            data,
            rs: 1,
            cs: cols,
        }
    }
}

/// Largest linear index touched by an `r × c` matrix with strides `(rs, cs)`.
fn extent(r: usize, c: usize, rs: usize, cs: usize) -> usize {
    if r == 0 || c == 0 {
        0
    } else {
        (r - 1) * rs + (c - 1) * cs + 1
    }
}

/// `dst[m × n] (+)= a[m × k] · b[k × n]`, with `dst` row-major (`ldd` elements per row).
///
/// `accumulate` adds to the existing contents instead of overwriting them.
/// `threads > 1` lets `gemm` split the work over the rayon pool.
#[allow(clippy::too_many_arguments)] // A GEMM is naturally this many numbers.
pub(crate) fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    ldd: usize,
    accumulate: bool,
    a: MatRef<'_>,
    b: MatRef<'_>,
    threads: usize,
) -> Result<(), KernelError> {
    if n > ldd {
        return Err(KernelError::Internal("gemm operand out of bounds"));
    }
    sgemm_strided(m, n, k, dst, (ldd, 1), accumulate, a, b, threads)
}

/// [`sgemm`] with an arbitrarily strided destination: element `(i, j)` is
/// `dst[i * rs + j * cs]` for `(rs, cs) = dst_strides`. The strides must not
/// make two elements alias (checked).
///
/// `gemm` vectorises along the destination's contiguous axis and packs the
/// operand that is not contiguous along it, so the caller picks the
/// destination layout that makes the small operand the packed one.
#[allow(clippy::too_many_arguments)] // A GEMM is naturally this many numbers.
pub(crate) fn sgemm_strided(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_strides: (usize, usize),
    accumulate: bool,
    a: MatRef<'_>,
    b: MatRef<'_>,
    threads: usize,
) -> Result<(), KernelError> {
    let (drs, dcs) = dst_strides;
    if m == 0 || n == 0 {
        return Ok(());
    }
    // No aliasing: one stride must step over a whole run of the other axis.
    let disjoint = match (m, n) {
        (1, 1) => true,
        (1, _) => dcs > 0,
        (_, 1) => drs > 0,
        _ => drs > 0 && dcs > 0 && (drs >= n * dcs || dcs >= m * drs),
    };
    if !disjoint || extent(m, n, drs, dcs) > dst.len() {
        return Err(KernelError::Internal("gemm destination out of bounds"));
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                for j in 0..n {
                    dst[i * drs + j * dcs] = 0.0;
                }
            }
        }
        return Ok(());
    }
    if extent(m, k, a.rs, a.cs) > a.data.len() || extent(k, n, b.rs, b.cs) > b.data.len() {
        return Err(KernelError::Internal("gemm operand out of bounds"));
    }
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the extent checks above guarantee that every element the GEMM
    // reads or writes lies inside the corresponding slice, and the disjointness
    // check that no two destination elements alias; `dst` is borrowed
    // mutably, so it cannot alias `a` or `b`; all strides fit in isize because
    // each extent is at most a slice length.
    crate::cpu::profile::time(2, || unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            dcs as isize,
            drs as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    });
    Ok(())
}
