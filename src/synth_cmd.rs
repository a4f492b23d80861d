//! `lgaa synth --out DIR --objects N [--res 512] [--seed S] [--supersample K] [--tar] [--env FILE]`: writes a
//! synthetic dataset in the exact G-Objaverse layout (see `lgaa_data::synth`), split-sum shaded under
//! the built-in environment or `--env`, which is copied to `DIR/environment.exr`. `DIR` must be new
//! or empty; the set appears there only once complete, and Ctrl-C leaves nothing behind.

use lgaa_data::synth::{self, SynthConfig};

pub const USAGE: &str =
    "usage: lgaa synth --out DIR --objects N [--res 512] [--seed S] [--supersample K] [--tar] [--env FILE.hdr|.exr]";

pub fn main(args: &[String]) -> Result<(), String> {
    let mut out = None;
    let mut cfg = SynthConfig::new(0, 512, 0);
    let mut objects = None;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut value = |name: &str| {
            it.next()
                .cloned()
                .ok_or_else(|| format!("{name} needs a value\n{USAGE}"))
        };
        let number = |name: &str, v: String| {
            v.parse::<u64>()
                .map_err(|_| format!("{name}: expected a non-negative integer, got `{v}`"))
        };
        match a.as_str() {
            "--out" => out = Some(std::path::PathBuf::from(value("--out")?)),
            "--objects" => objects = Some(number("--objects", value("--objects")?)? as usize),
            "--res" => cfg.resolution = number("--res", value("--res")?)? as usize,
            "--seed" => cfg.seed = number("--seed", value("--seed")?)?,
            "--supersample" => {
                cfg.supersample = number("--supersample", value("--supersample")?)? as usize
            }
            "--tar" => cfg.tar = true,
            "--env" => cfg.environment = Some(value("--env")?.into()),
            other => return Err(format!("unknown option `{other}`\n{USAGE}")),
        }
    }
    let out = out.ok_or_else(|| format!("--out is required\n{USAGE}"))?;
    cfg.objects = objects.ok_or_else(|| format!("--objects is required\n{USAGE}"))?;
    if cfg.resolution == 0 || cfg.supersample == 0 {
        return Err("--res and --supersample must be positive".into());
    }
    // Ctrl-C stops after the current object and removes the partial dataset (it is written into a
    // hidden sibling folder and only renamed into place when complete).
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let s = stop.clone();
        let _ = ctrlc::set_handler(move || {
            eprintln!("\nlgaa synth: stopping (Ctrl-C)…");
            s.store(true, std::sync::atomic::Ordering::SeqCst);
        });
    }
    cfg.stop = Some(stop);
    let start = std::time::Instant::now();
    let n = cfg.objects;
    let summary = synth::write_dataset_with(&out, &cfg, &mut |i, id| {
        eprintln!(
            "lgaa synth: object {}/{n} {id} ({:.1} s)",
            i + 1,
            start.elapsed().as_secs_f64()
        );
    })
    .map_err(|e| e.to_string())?;
    eprintln!(
        "lgaa synth: wrote {} objects, index {}, captions {}",
        summary.ids.len(),
        summary.index.display(),
        summary.captions.display()
    );
    Ok(())
}
