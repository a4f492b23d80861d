//! `lgaa synth --out DIR --objects N [--res 512] [--seed S] [--supersample K] [--tar] [--env FILE]`:
//! writes a
//! synthetic dataset in the exact G-Objaverse layout (see `lgaa_data::synth`), split-sum shaded under
//! the built-in environment or `--env`, which is copied to `DIR/environment.exr`. `DIR` must be new
//! or empty; the set appears there only once complete, and Ctrl-C leaves nothing behind.

use lgaa_data::synth::{self, SynthConfig};

/// `lgaa synth`'s options.
#[derive(clap::Args, Debug)]
pub struct SynthArgs {
    /// The dataset folder (must be new or empty)
    #[arg(long, value_name = "DIR")]
    pub out: std::path::PathBuf,
    /// Number of objects
    #[arg(long, value_name = "N")]
    pub objects: usize,
    /// Image width and height of every view
    #[arg(long, value_name = "PX", default_value_t = 512)]
    pub res: usize,
    /// The random seed of the objects and views
    #[arg(long, value_name = "S", default_value_t = 0)]
    pub seed: u64,
    /// Samples per pixel along each axis
    #[arg(long, value_name = "K", default_value_t = SynthConfig::new(0, 512, 0).supersample)]
    pub supersample: usize,
    /// One tar per object (G-Objaverse's archive layout) instead of folders
    #[arg(long)]
    pub tar: bool,
    /// Shade under this lat-long environment (.hdr or .exr) instead of the built-in one
    #[arg(long, value_name = "FILE.hdr|.exr")]
    pub env: Option<std::path::PathBuf>,
}

pub fn main(a: SynthArgs) -> Result<(), String> {
    let mut cfg = SynthConfig::new(a.objects, a.res, a.seed);
    cfg.supersample = a.supersample;
    cfg.tar = a.tar;
    cfg.environment = a.env;
    let out = a.out;
    if cfg.resolution == 0 || cfg.supersample == 0 {
        return Err("--res and --supersample must be positive".into());
    }
    // Ctrl-C stops after the current object and removes the partial dataset (it is written into a
    // hidden sibling folder and only renamed into place when complete).
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let s = stop.clone();
        let _ = ctrlc::set_handler(move || {
            tracing::info!("stopping (Ctrl-C)…");
            s.store(true, std::sync::atomic::Ordering::SeqCst);
        });
    }
    cfg.stop = Some(stop);
    let start = std::time::Instant::now();
    let n = cfg.objects;
    // Without a terminal the per-object log lines are the progress report (as in CI logs).
    let mut bar = lgaa_progress::Progress::new("synth", n as u64)
        .with_unit("objects")
        .without_plain_lines();
    let summary = synth::write_dataset_with(&out, &cfg, &mut |i, id| {
        tracing::info!(
            "object {}/{n} {id} ({:.1} s)",
            i + 1,
            start.elapsed().as_secs_f64()
        );
        bar.inc(1, id);
    })
    .map_err(|e| e.to_string())?;
    bar.finish("");
    tracing::info!(
        "wrote {} objects, index {}, captions {}",
        summary.ids.len(),
        summary.index.display(),
        summary.captions.display()
    );
    Ok(())
}
