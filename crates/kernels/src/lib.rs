//! Fast CPU kernels for candle, used by every ASOR network.
//!
//! * [`conv2d`] / [`conv_transpose2d`] (and the [`Conv2d`] / [`ConvTranspose2d`]
//!   layers) are candle custom ops with their own backward passes, built on
//!   im2col/col2im and the `gemm` crate. On any device other than the CPU, or
//!   for dtypes other than f32, they fall back to candle's own ops, so a model
//!   written against this crate runs unchanged (same weights, same results)
//!   on a GPU.
//! * [`conv2d_act`] / [`conv_transpose2d_act`] / [`batch_norm_act`] fuse a
//!   following leaky ReLU (or ReLU) into the op, [`conv2d_tanh`] /
//!   [`conv_transpose2d_tanh`] a tanh; [`leaky_relu`], [`tanh`], [`mse`], [`add`],
//!   [`batch_norm`] and the [`AdamW`] optimizer are fused, threaded versions
//!   of what showed up hot next to the convolutions.
//! * [`set_enabled`] switches the fast path off globally (the benchmark uses
//!   it to time stock candle with the very same network code).
//! * The thread count comes from `ASOR_KERNEL_THREADS`, else rayon's pool size
//!   (itself `RAYON_NUM_THREADS` or the number of cores).

use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

mod conv;
pub mod cpu;
mod gemm;
mod ops;
mod optim;

pub use conv::{
    Conv2d, ConvCfg, ConvTranspose2d, conv_transpose2d, conv_transpose2d_act,
    conv_transpose2d_tanh, conv2d, conv2d_act, conv2d_tanh,
};
pub use ops::{
    BatchStats, add, batch_norm, batch_norm_act, batch_norm_act_stats, leaky_relu, mse, tanh,
};
pub use optim::{AdamW, AdamWState};

/// Forward FLOPs of the [`Conv2d`] / [`ConvTranspose2d`] layers since the
/// last [`reset_forward_flops`], whichever path ran them: what a benchmark
/// divides by a step's time (backward ≈ twice the forward).
static FORWARD_FLOPS: AtomicU64 = AtomicU64::new(0);

fn count_flops(n: u64) {
    FORWARD_FLOPS.fetch_add(n, Ordering::Relaxed);
}

/// Forward FLOPs of the convolution layers counted since the last reset.
pub fn forward_flops() -> u64 {
    FORWARD_FLOPS.load(Ordering::Relaxed)
}

/// Resets [`forward_flops`].
pub fn reset_forward_flops() {
    FORWARD_FLOPS.store(0, Ordering::Relaxed);
}

/// Errors raised by the kernels (surfaced to candle as `candle_core::Error::Wrapped`).
#[derive(Debug, thiserror::Error)]
pub enum KernelError {
    /// A tensor has the wrong number of elements or dimensions.
    #[error("shape error: {0}")]
    Shape(&'static str),
    /// Invalid convolution hyper-parameters for the given shapes.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A broken internal invariant (a bug in this crate).
    #[error("internal error: {0}")]
    Internal(&'static str),
}

static ENABLED: AtomicBool = AtomicBool::new(true);

/// Turns the fast CPU kernels on or off for the whole process (default on).
/// Off, every function of this crate is plain candle.
pub fn set_enabled(on: bool) {
    ENABLED.store(on, Ordering::Relaxed);
}

/// Whether the fast CPU kernels are in use.
pub fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// Threads the kernels split their work into: `ASOR_KERNEL_THREADS` if set
/// to a positive integer, else the rayon pool's size.
pub fn num_threads() -> usize {
    static FROM_ENV: OnceLock<Option<usize>> = OnceLock::new();
    FROM_ENV
        .get_or_init(|| {
            std::env::var("ASOR_KERNEL_THREADS")
                .ok()
                .and_then(|v| v.parse().ok())
                .filter(|&n: &usize| n > 0)
        })
        .unwrap_or_else(rayon::current_num_threads)
}
