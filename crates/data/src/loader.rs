//! A prefetching loader: worker threads build samples ahead of the training loop, memory stays
//! bounded, and the order is deterministic given `(seed, epoch)` whatever the worker count.
//!
//! Worker `w` of `W` builds the samples at positions `w, w + W, w + 2W, …` of the epoch order and
//! sends them into its own bounded channel of `capacity` samples; the consumer reads the channels
//! round-robin, so it sees exactly the epoch order. At most `W·(capacity + 1)` samples are alive
//! besides the one the caller holds.
//!
//! A sample that fails to build (missing view, truncated PNG, EXR without depth, bad camera, …) is
//! skipped: a warning naming the file goes to the warning sink, the skip is counted, and the loader
//! moves on. Once the epoch's skips exceed `max_skip_fraction` of the whole epoch, the iterator yields
//! an error and stops, so a broken dataset can neither crash a run nor be trained on silently. A
//! loader started mid-epoch (a resumed run) is told how many of the positions before its start
//! were skipped (`LoaderConfig::skipped_before`), so the budget runs out at the same sample as in
//! the uninterrupted run.

use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use lgaa_tensor::{Error, Result};

use crate::dataset::{epoch_order, Dataset, Sample};

/// Where skip warnings go.
pub type WarnSink = Arc<dyn Fn(&str) + Send + Sync>;

/// Loader settings.
#[derive(Clone)]
pub struct LoaderConfig {
    /// Worker threads (at least 1).
    pub workers: usize,
    /// Samples each worker may have finished ahead (at least 1).
    pub capacity: usize,
    /// The largest tolerated fraction of skipped samples in an epoch.
    pub max_skip_fraction: f64,
    /// Receives one line per skipped sample; defaults to stderr.
    pub warn: WarnSink,
    /// Samples of this epoch skipped before the start position (by the run that was resumed);
    /// they count against the budget.
    pub skipped_before: usize,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        LoaderConfig {
            workers: 2,
            capacity: 2,
            max_skip_fraction: 0.05,
            warn: Arc::new(|m| eprintln!("lgaa-data: warning: {m}")),
            skipped_before: 0,
        }
    }
}

/// What an epoch has skipped so far.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SkipReport {
    /// Samples handed out or skipped.
    pub seen: usize,
    pub skipped: usize,
    /// The epoch positions of the skipped samples, in order.
    pub positions: Vec<usize>,
    /// One line per skip: sample position, object id and the error (which names the file).
    pub warnings: Vec<String>,
}

/// A one-epoch iterator over samples in the `(seed, epoch)` order.
pub struct Loader {
    receivers: Vec<Receiver<(usize, Result<Sample>)>>,
    workers: Vec<JoinHandle<()>>,
    start: usize,
    next: usize,
    len: usize,
    max_skip_fraction: f64,
    skipped_before: usize,
    warn: WarnSink,
    report: Arc<Mutex<SkipReport>>,
    failed: bool,
    summarised: bool,
}

impl Loader {
    /// Starts the workers for `epoch`. The dataset's seed fixes the order and every sample.
    pub fn new(dataset: Arc<Dataset>, epoch: u64, config: LoaderConfig) -> Loader {
        let order = epoch_order(dataset.len(), dataset.config.seed, epoch);
        Loader::with_order(dataset, epoch, order, 0, config)
    }

    /// Starts the workers for the dataset indices `order` of `epoch`, from position `start` (a
    /// resumed epoch). Positions before `start` are neither built nor counted.
    pub fn with_order(
        dataset: Arc<Dataset>,
        epoch: u64,
        order: Vec<usize>,
        start: usize,
        config: LoaderConfig,
    ) -> Loader {
        let start = start.min(order.len());
        let order = Arc::new(order);
        let n_workers = config.workers.max(1).min((order.len() - start).max(1));
        let mut receivers = Vec::with_capacity(n_workers);
        let mut workers = Vec::with_capacity(n_workers);
        for w in 0..n_workers {
            let (tx, rx) = sync_channel(config.capacity.max(1));
            let (dataset, order) = (dataset.clone(), order.clone());
            workers.push(std::thread::spawn(move || {
                for pos in (start + w..order.len()).step_by(n_workers) {
                    let sample = dataset.sample(epoch, order[pos]);
                    // A closed channel means the loader was dropped: stop quietly.
                    if tx.send((pos, sample)).is_err() {
                        return;
                    }
                }
            }));
            receivers.push(rx);
        }
        Loader {
            receivers,
            workers,
            start,
            next: start,
            len: order.len(),
            max_skip_fraction: config.max_skip_fraction,
            skipped_before: config.skipped_before,
            warn: config.warn,
            report: Arc::new(Mutex::new(SkipReport::default())),
            failed: false,
            summarised: false,
        }
    }

    /// Samples in the epoch (including those that will be skipped).
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Skips so far.
    pub fn report(&self) -> SkipReport {
        self.report.lock().map(|r| r.clone()).unwrap_or_default()
    }

    /// Samples of the epoch skipped before this loader's start (see [`LoaderConfig::skipped_before`]).
    pub fn skipped_before(&self) -> usize {
        self.skipped_before
    }

    /// The budget is a fraction of the whole epoch, and counts the skips before the start too, so
    /// it does not depend on where a resumed run picked the epoch up.
    fn too_many(&self, skipped: usize) -> bool {
        (self.skipped_before + skipped) as f64 > self.max_skip_fraction * self.len as f64
    }
}

impl Iterator for Loader {
    type Item = Result<Sample>;

    fn next(&mut self) -> Option<Result<Sample>> {
        self.next_with_position().map(|r| r.map(|(_, s)| s))
    }
}

impl Loader {
    /// The next sample that builds, with its position in the epoch order.
    pub fn next_with_position(&mut self) -> Option<Result<(usize, Sample)>> {
        while !self.failed && self.next < self.len {
            let pos = self.next;
            self.next += 1;
            let rx = &self.receivers[(pos - self.start) % self.receivers.len()];
            let msg = rx.recv();
            let mut report = self.report.lock().unwrap_or_else(|p| p.into_inner());
            report.seen += 1;
            match msg {
                Ok((p, Ok(sample))) => {
                    debug_assert_eq!(p, pos, "workers send in their position order");
                    return Some(Ok((pos, sample)));
                }
                Ok((_, Err(e))) => {
                    report.skipped += 1;
                    report.positions.push(pos);
                    let line = format!("skipping sample at position {pos}: {e}");
                    (self.warn)(&line);
                    report.warnings.push(line);
                    if self.too_many(report.skipped) {
                        self.failed = true;
                        return Some(Err(Error::arg(
                            "Loader",
                            format!(
                                "{} of the epoch's {} samples skipped, more than the allowed fraction {} (first here: {})",
                                self.skipped_before + report.skipped, self.len, self.max_skip_fraction, report.warnings[0]
                            ),
                        )));
                    }
                }
                Err(_) => {
                    self.failed = true;
                    return Some(Err(Error::arg(
                        "Loader",
                        format!("worker for position {pos} stopped (it panicked)"),
                    )));
                }
            }
        }
        if !self.failed && !self.summarised {
            self.summarised = true;
            let report = self.report();
            if report.skipped > 0 {
                (self.warn)(&format!(
                    "epoch done: skipped {} of {} samples (allowed fraction {})",
                    self.skipped_before + report.skipped,
                    self.len,
                    self.max_skip_fraction
                ));
            }
        }
        None
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        // Closing the channels first unblocks workers waiting to send; then they can be joined.
        self.receivers.clear();
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}
