//! A progress bar on stderr with rate and ETA, redrawn at most 10 times a second; plain lines
//! when stderr is not a terminal (CI logs), at most one every 5 s.

use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

pub struct Progress {
    label: String,
    total: u64,
    done: u64,
    /// Position at `start` (a resumed run counts its rate from there).
    start_done: u64,
    start: Instant,
    last: Option<Instant>,
    tty: bool,
}

fn hms(s: f64) -> String {
    if !s.is_finite() {
        return "?".into();
    }
    let s = s.round() as u64;
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, s / 60 % 60)
    } else if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{s}s")
    }
}

impl Progress {
    pub fn new(label: impl Into<String>, total: u64) -> Self {
        Progress {
            label: label.into(),
            total,
            done: 0,
            start_done: 0,
            start: Instant::now(),
            last: None,
            tty: std::io::stderr().is_terminal(),
        }
    }

    /// Start counting from `done` (a resumed run).
    pub fn with_position(mut self, done: u64) -> Self {
        self.done = done;
        self.start_done = done;
        self
    }

    pub fn line(&self, msg: &str) -> String {
        let elapsed = self.start.elapsed().as_secs_f64();
        let rate = (self.done - self.start_done) as f64 / elapsed.max(1e-9);
        let left = self.total.saturating_sub(self.done) as f64 / rate;
        let frac = if self.total == 0 {
            1.0
        } else {
            self.done as f64 / self.total as f64
        };
        let width = 24;
        let fill = (frac * width as f64).round() as usize;
        format!(
            "{} [{}{}] {}/{} {:.2} it/s ETA {} {}",
            self.label,
            "#".repeat(fill.min(width)),
            ".".repeat(width - fill.min(width)),
            self.done,
            self.total,
            rate,
            hms(left),
            msg
        )
    }

    /// Advance by `n` and redraw (rate-limited) with a message such as the current loss.
    pub fn inc(&mut self, n: u64, msg: &str) {
        self.done += n;
        let now = Instant::now();
        let every = if self.tty {
            Duration::from_millis(100)
        } else {
            Duration::from_secs(5)
        };
        if self.last.is_some_and(|t| now - t < every) && self.done < self.total {
            return;
        }
        self.last = Some(now);
        let line = self.line(msg);
        let mut e = std::io::stderr();
        if self.tty {
            let _ = write!(e, "\r\x1b[2K{line}");
        } else {
            let _ = writeln!(e, "{line}");
        }
        let _ = e.flush();
    }

    pub fn finish(&mut self, msg: &str) {
        let line = self.line(msg);
        let mut e = std::io::stderr();
        let _ = if self.tty {
            writeln!(e, "\r\x1b[2K{line}")
        } else {
            writeln!(e, "{line}")
        };
    }
}
