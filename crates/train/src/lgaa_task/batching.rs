//! The training data: the dataset a config opens, the prefetching loader of the current epoch, the
//! samples of a batch and each sample's timestep and noise.

use super::*;

/// The loader of the current training epoch and the last sample it gave.
pub(super) struct Prefetch {
    epoch: u64,
    loader: lgaa_data::Loader,
    /// The first position `last` can stand for (the search for it started there).
    from: usize,
    last: Option<(usize, Sample)>,
}

impl Drop for Prefetch {
    /// The epoch's skip count, when there were skips (an epoch ends or the run stops).
    fn drop(&mut self) {
        let r = self.loader.report();
        if r.skipped > 0 {
            tracing::info!(
                "epoch {}: skipped {} of {} training samples built (broken files; see the warnings)",
                self.epoch, r.skipped, r.seen
            );
        }
    }
}

impl LgaaTask {
    /// Samples of `epoch` skipped at positions before `cursor`, as far as this task has seen them.
    pub(super) fn skips_before(&self, epoch: u64, cursor: u64) -> usize {
        let cursor = cursor as usize;
        match &self.prefetch {
            Some(p) if p.epoch == epoch => {
                let r = p.loader.report();
                p.loader.skipped_before() + r.positions.iter().filter(|&&q| q < cursor).count()
            }
            _ => match self.resumed_skips {
                Some((e, n)) if e == epoch => n,
                _ => 0,
            },
        }
    }
    /// Training sample `index` of `epoch` from the prefetching loader: the first sample at or after
    /// position `index` of the epoch order that builds (a broken one is skipped with a warning and
    /// counted; too many stop the run), so the mapping depends only on the data and resuming
    /// reproduces it. Requests are sequential within an epoch; any other request restarts the
    /// loader at that position.
    pub(super) fn train_sample(&mut self, epoch: u64, index: u64) -> Result<Sample> {
        let index = index as usize;
        let usable = |p: &Prefetch| {
            // `last` answers every index in `from..=pos`; the loader goes on from `pos + 1`.
            p.epoch == epoch && p.from <= index
        };
        if !self.prefetch.as_ref().is_some_and(usable) {
            let order = lgaa_data::dataset::epoch_order(self.train_ids, self.cfg.run.seed, epoch);
            let config = lgaa_data::LoaderConfig {
                workers: self.cfg.data.workers,
                max_skip_fraction: self.cfg.data.max_skip_fraction,
                skipped_before: self.skips_before(epoch, index as u64),
                ..Default::default()
            };
            self.prefetch = Some(Prefetch {
                epoch,
                loader: lgaa_data::Loader::with_order(
                    self.dataset.clone(),
                    epoch,
                    order,
                    index,
                    config,
                ),
                from: index,
                last: None,
            });
        }
        let p = self.prefetch.as_mut().expect("set above");
        loop {
            if let Some((pos, s)) = &p.last {
                if *pos >= index {
                    return Ok(s.clone());
                }
                p.from = pos + 1;
            }
            match p.loader.next_with_position() {
                Some(Ok(ps)) => p.last = Some(ps),
                Some(Err(e)) => return Err(e),
                // Re-training an earlier sample in place of the broken tail would bias the epoch
                // silently; within the skip budget this is still an error that says what to do.
                None => {
                    return Err(Error::arg(
                        "lgaa-train",
                        format!(
                            "every training sample from position {index} to the end of epoch {epoch} failed to build \
                             (see the warnings for the files): fix or filter them out (data.filter)"
                        ),
                    ))
                }
            }
        }
    }

    pub(super) fn sample(&self, epoch: u64, index: u64, train: bool) -> Result<Sample> {
        let id = if train {
            lgaa_data::dataset::epoch_order(self.train_ids, self.cfg.run.seed, epoch)
                [index as usize]
        } else {
            self.train_ids + index as usize
        };
        self.dataset.sample(epoch, id)
    }

    /// The timestep and the noise seed of the sample in `slot` (its position in the epoch) at
    /// `step`: each sample of a batch, and of every accumulated batch, has its own.
    pub(super) fn sample_noise(&self, step: u64, slot: u64) -> (usize, u64) {
        let key = rng::bits(step, slot);
        let (t0, t1) = (self.cfg.loss.t_min, self.cfg.loss.t_max);
        let t = t0 + (rng::uniform(self.cfg.run.seed ^ 0x7157, key) * (t1 - t0) as f64) as usize;
        (t, rng::bits(self.cfg.run.seed ^ 0x9015e, key))
    }
}

/// The dataset a config trains on: `data.root` (written as a synthetic dataset first when it is
/// empty and `data.synth_objects > 0`), with the index, keep-list (stage 2: the prep-shading
/// selection), captions, resolution, background and augmentation of the config.
pub fn open_dataset(cfg: &TrainConfig) -> Result<Dataset> {
    open_dataset_with_stop(cfg, None)
}

/// [`open_dataset`], where a synthetic set being written stops (and leaves nothing behind) when
/// `stop` is set (Ctrl-C).
pub fn open_dataset_with_stop(
    cfg: &TrainConfig,
    stop: Option<Arc<std::sync::atomic::AtomicBool>>,
) -> Result<Dataset> {
    open_data(&cfg.data, cfg.run.seed, cfg.run.stage, stop)
}

/// [`open_dataset_with_stop`] from the parts of a config it reads: the `[data]` section, the run's
/// seed and its stage (2 reads the prep-shading keep-list).
pub fn open_data(
    data: &crate::config_lgaa::DataSection,
    seed: u64,
    stage: u64,
    stop: Option<Arc<std::sync::atomic::AtomicBool>>,
) -> Result<Dataset> {
    use lgaa_data::{Background, DatasetConfig, ViewConfig};
    use std::path::PathBuf;
    let root = PathBuf::from(&data.root);
    let has_data = std::fs::read_dir(&root)
        .map(|mut d| d.next().is_some())
        .unwrap_or(false);
    if !has_data {
        if data.synth_objects == 0 {
            return Err(Error::file(
                root.display(),
                "no dataset here (set data.synth_objects > 0 to create a synthetic one)",
            ));
        }
        tracing::info!(
            "writing a synthetic dataset of {} objects at {}² into {}",
            data.synth_objects,
            data.synth_resolution,
            root.display()
        );
        let mut sc =
            lgaa_data::synth::SynthConfig::new(data.synth_objects, data.synth_resolution, seed);
        sc.stop = stop;
        let mut bar = crate::Progress::new("synth", data.synth_objects as u64);
        lgaa_data::synth::write_dataset_with(&root, &sc, &mut |_, _| bar.inc(1, ""))?;
        bar.finish("");
    }
    let mut dc = DatasetConfig::new(&root);
    dc.index = opt(&data.index).or_else(|| Some(root.join("index.json")).filter(|p| p.exists()));
    dc.filter = opt(&data.filter);
    if stage == 2 {
        // Stage 2 trains on the instances whose lighting was recovered well enough.
        let selected =
            opt(&data.shading_selected).unwrap_or_else(|| root.join("shading_selected.txt"));
        if dc.filter.is_some() {
            return Err(Error::arg(
                "config",
                "run.stage = 2 uses data.shading_selected as its keep-list; leave data.filter empty",
            ));
        }
        if !selected.is_file() {
            return Err(Error::file(
                selected.display(),
                "stage 2 needs the instance list of `lgaa prep-shading --data DIR` (set data.shading_selected)",
            ));
        }
        dc.filter = Some(selected);
    }
    dc.captions = opt(&data.captions);
    dc.view = ViewConfig {
        resolution: data.resolution,
        mr_srgb: data.mr_srgb,
    };
    dc.background = match data.background.as_str() {
        "random" => Background::Random,
        "white" => Background::Fixed([1.0; 3]),
        other => {
            return Err(Error::arg(
                "config",
                format!("data.background = `{other}`: expected `random` or `white`"),
            ))
        }
    };
    dc.grid_distortion = (data.grid_distortion > 0.0).then_some(data.grid_distortion);
    dc.seed = seed;
    Dataset::open(dc)
}
