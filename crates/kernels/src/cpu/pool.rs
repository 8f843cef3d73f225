//! The process-wide pool of scratch buffers, and zeroed output buffers.

use rayon::prelude::*;

/// A reusable f32 buffer from a process-wide pool. Every user overwrites the
/// whole buffer (im2col, GEMM without accumulation, transposes), so recycled
/// memory is handed out without re-zeroing: that memset was ~5% of a step.
pub(super) struct Scratch(pub(super) Vec<f32>);

pub(super) static POOL: std::sync::Mutex<Vec<Vec<f32>>> = std::sync::Mutex::new(Vec::new());

impl Scratch {
    pub(super) fn take(len: usize) -> Self {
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
pub(super) const POOL_BUFFERS: usize = 16;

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
