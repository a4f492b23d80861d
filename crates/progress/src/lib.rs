//! `lgaa-progress`: the one progress bar of every command (training, synthetic data, prep-shading, generate,
//! render): an `indicatif` bar with rate and ETA on a terminal; plain lines when stderr is not a
//! terminal (CI logs), at most one every 5 s and always the last.
//!
//! Log lines (lgaa-train's `logging`) go through [`with_bars_suspended`], so a log event printed while
//! a bar is drawn appears above the bar instead of tearing it.

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::{IsTerminal, Write};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// Every terminal bar of the process lives in this one set, which log lines suspend.
fn bars() -> &'static MultiProgress {
    static BARS: OnceLock<MultiProgress> = OnceLock::new();
    BARS.get_or_init(|| MultiProgress::with_draw_target(ProgressDrawTarget::stderr_with_hz(10)))
}

/// Runs `f` (which writes to stderr) with the terminal bars cleared, then redraws them.
pub fn with_bars_suspended<R>(f: impl FnOnce() -> R) -> R {
    bars().suspend(f)
}

pub struct Progress {
    label: String,
    unit: String,
    total: u64,
    done: u64,
    /// Position at `start` (a resumed run counts its rate from there).
    start_done: u64,
    start: Instant,
    /// The terminal bar; `None` when stderr is not a terminal.
    bar: Option<ProgressBar>,
    /// Without a terminal: print plain lines (else nothing: for commands whose log lines already
    /// say how far they are).
    plain: bool,
    last: Option<Instant>,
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
        let label = label.into();
        let bar = std::io::stderr().is_terminal().then(|| {
            let b = bars().add(ProgressBar::new(total));
            b.set_prefix(label.clone());
            b
        });
        let mut p = Progress {
            label,
            unit: "it".into(),
            total,
            done: 0,
            start_done: 0,
            start: Instant::now(),
            bar,
            plain: true,
            last: None,
        };
        p.style();
        p
    }

    fn style(&mut self) {
        if let Some(b) = &self.bar {
            // `unit` is plain text in the template: escape the braces it cannot contain anyway.
            let unit = self.unit.replace(['{', '}'], "");
            let t = format!(
                "{{prefix}} [{{bar:24}}] {{pos}}/{{len}} {unit} {{per_sec}} ETA {{eta}} {{msg}}"
            );
            // The template is fixed above; a parse failure would be a bug in it, so fall back
            // to indicatif's default rather than fail a run over its progress bar.
            let style = ProgressStyle::with_template(&t)
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("#>.");
            b.set_style(style);
        }
    }

    /// What is counted (`views`, `objects`; default `it`), shown after the counts and in the rate.
    pub fn with_unit(mut self, unit: &str) -> Self {
        self.unit = unit.into();
        self.style();
        self
    }

    /// Start counting from `done` (a resumed run).
    pub fn with_position(mut self, done: u64) -> Self {
        self.done = done;
        self.start_done = done;
        if let Some(b) = &self.bar {
            b.set_position(done);
            b.reset_eta();
        }
        self
    }

    /// Without a terminal, print nothing (the command's log lines already report progress).
    pub fn without_plain_lines(mut self) -> Self {
        self.plain = false;
        self
    }

    /// The plain line: `label [####....] done/total unit rate unit/s ETA t msg`.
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
            "{} [{}{}] {}/{} {} {:.2} {}/s ETA {} {}",
            self.label,
            "#".repeat(fill.min(width)),
            ".".repeat(width - fill.min(width)),
            self.done,
            self.total,
            self.unit,
            rate,
            self.unit,
            hms(left),
            msg
        )
    }

    /// Advance by `n` with a message such as the current loss.
    pub fn inc(&mut self, n: u64, msg: &str) {
        self.done += n;
        if let Some(b) = &self.bar {
            b.set_message(msg.to_string());
            b.inc(n);
            return;
        }
        if !self.plain {
            return;
        }
        let now = Instant::now();
        if self.last.is_some_and(|t| now - t < Duration::from_secs(5)) && self.done < self.total {
            return;
        }
        self.last = Some(now);
        let line = self.line(msg);
        let mut e = std::io::stderr();
        let _ = writeln!(e, "{line}");
        let _ = e.flush();
    }

    /// Leaves the finished bar on screen (its last state), or prints the last plain line if the
    /// one of the last step did not already say it.
    pub fn finish(&mut self, msg: &str) {
        if let Some(b) = &self.bar {
            if !msg.is_empty() {
                b.set_message(msg.to_string());
            }
            b.finish();
            return;
        }
        if self.plain && self.done < self.total {
            let line = self.line(msg);
            let _ = writeln!(std::io::stderr(), "{line}");
        }
    }
}
