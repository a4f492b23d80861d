//! Live and peak bytes of CPU tensor storage, for memory tests and the benchmarks. The counters are
//! process-wide: measure in a process (or test binary) that runs one measurement at a time.

use std::sync::atomic::{AtomicUsize, Ordering};

static CURRENT: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

pub(crate) fn on_alloc(bytes: usize) {
    let now = CURRENT.fetch_add(bytes, Ordering::Relaxed) + bytes;
    PEAK.fetch_max(now, Ordering::Relaxed);
}

pub(crate) fn on_free(bytes: usize) {
    CURRENT.fetch_sub(bytes, Ordering::Relaxed);
}

/// Bytes of CPU tensor storage alive now.
pub fn current_bytes() -> usize {
    CURRENT.load(Ordering::Relaxed)
}

/// Highest `current_bytes()` since the last `reset_peak`.
pub fn peak_bytes() -> usize {
    PEAK.load(Ordering::Relaxed)
}

/// Restart peak tracking from the current level.
pub fn reset_peak() {
    PEAK.store(CURRENT.load(Ordering::Relaxed), Ordering::Relaxed);
}

/// Scratch buffers that kernels allocate outside tensors (im2col columns, attention blocks) report
/// through this guard so that peaks include them.
pub struct ScratchGuard(usize);

impl ScratchGuard {
    pub fn new(bytes: usize) -> Self {
        on_alloc(bytes);
        ScratchGuard(bytes)
    }
}

impl Drop for ScratchGuard {
    fn drop(&mut self) {
        on_free(self.0);
    }
}
