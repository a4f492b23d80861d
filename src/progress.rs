//! A one-line progress bar on stderr (items done, rate, ETA) for the commands that loop over
//! views or sampling steps, drawn for 4 items or more; redrawn in place on a terminal, one line per
//! ~10 % otherwise (logs).

use std::io::{IsTerminal, Write};
use std::time::Instant;

pub struct Progress {
    label: &'static str,
    unit: &'static str,
    total: usize,
    start: Instant,
    tty: bool,
    shown: bool,
    last_decile: usize,
}

impl Progress {
    /// `label [#####.....] done/total unit  rate unit/s  ETA`.
    pub fn new(label: &'static str, unit: &'static str, total: usize) -> Progress {
        Progress {
            label,
            unit,
            total,
            start: Instant::now(),
            tty: std::io::stderr().is_terminal(),
            shown: total >= 4,
            last_decile: 0,
        }
    }

    pub fn tick(&mut self, done: usize) {
        if !self.shown {
            return;
        }
        let decile = 10 * done / self.total;
        if !self.tty && decile == self.last_decile && done != self.total {
            return;
        }
        self.last_decile = decile;
        let secs = self.start.elapsed().as_secs_f64();
        let rate = done as f64 / secs.max(1e-9);
        let eta = (self.total - done) as f64 / rate.max(1e-9);
        const WIDTH: usize = 30;
        let filled = WIDTH * done / self.total;
        let bar: String = "#".repeat(filled) + &".".repeat(WIDTH - filled);
        let (label, unit) = (self.label, self.unit);
        let line = format!(
            "{label} [{bar}] {done}/{} {unit}  {rate:.2} {unit}/s  ETA {eta:.0}s",
            self.total
        );
        let mut e = std::io::stderr();
        let _ = if self.tty {
            write!(e, "\r{line}")
        } else {
            writeln!(e, "{line}")
        };
        let _ = e.flush();
    }

    pub fn finish(&self) {
        if self.shown && self.tty {
            eprintln!();
        }
    }
}
