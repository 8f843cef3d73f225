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
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                dst[i * ldd..i * ldd + n].fill(0.0);
            }
        }
        return Ok(());
    }
    if extent(m, n, ldd, 1) > dst.len()
        || extent(m, k, a.rs, a.cs) > a.data.len()
        || extent(k, n, b.rs, b.cs) > b.data.len()
        || n > ldd
    {
        return Err(KernelError::Internal("gemm operand out of bounds"));
    }
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the extent checks above guarantee that every element the GEMM
    // reads or writes lies inside the corresponding slice; `dst` is borrowed
    // mutably, so it cannot alias `a` or `b`; all strides fit in isize because
    // each extent is at most a slice length.
    crate::cpu::profile::time(2, || unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            ldd as isize,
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
