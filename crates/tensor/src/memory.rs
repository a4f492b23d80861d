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

/// With `LGAA_MEM_TRACE` set, prints `label` with the live and peak tensor bytes and the process's
/// resident set (Linux) to stderr: where a large run's memory goes, phase by phase.
pub fn trace(label: &str) {
    if std::env::var_os("LGAA_MEM_TRACE").is_none() {
        return;
    }
    let gib = |b: usize| b as f64 / (1u64 << 30) as f64;
    // statm's second field: resident pages.
    let rss = std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1)?.parse::<usize>().ok())
        .map_or("?".to_string(), |p| format!("{:.2}", gib(p * 4096)));
    eprintln!(
        "memory [{label}]: tensors {:.2} GiB, peak {:.2} GiB, resident {rss} GiB",
        gib(current_bytes()),
        gib(peak_bytes())
    );
}
