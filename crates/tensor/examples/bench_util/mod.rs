//! Timing helpers shared by the benchmark examples (not an example itself: no `main.rs`).

use std::time::Instant;

/// CPU seconds (user + system, all threads) this process has used; NaN where /proc is missing.
/// Reported next to wall time because on a shared machine other processes inflate wall time but
/// not the work done.
pub fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the parenthesised command name; utime and stime are the 12th and 13th.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<f64> = rest
        .split_whitespace()
        .skip(11)
        .take(2)
        .filter_map(|v| v.parse().ok())
        .collect();
    if f.len() == 2 {
        (f[0] + f[1]) / 100.0 // USER_HZ is 100 on Linux
    } else {
        f64::NAN
    }
}

/// Runs `f` once to warm up, then `reps` times: (best wall ms, median wall ms, mean CPU ms).
pub fn time(reps: usize, mut f: impl FnMut()) -> (f64, f64, f64) {
    f();
    let c0 = cpu_seconds();
    let mut ts: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    let cpu = (cpu_seconds() - c0) * 1e3 / reps as f64;
    ts.sort_by(|a, b| a.total_cmp(b));
    (ts[0], ts[reps / 2], cpu)
}
