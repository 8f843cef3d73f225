//! Wall-clock accounting per kernel phase, on when `ASOR_KERNEL_PROFILE` is
//! set; the benchmark prints it. Costs two clock reads per phase.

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
