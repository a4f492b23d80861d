//! `lgaa prep-shading --data DIR [...]`: recovers each instance's lighting for the deferred-shading
//! stage (see `lgaa_train::prep_shading`).

use lgaa_train::prep_shading::{prep_dataset, read_result, PrepShadingConfig};
use lgaa_train::Progress;

pub const USAGE: &str = "usage: lgaa prep-shading --data DIR [--objects ID,ID,… | --objects-file F]
    [--res 128] [--env-res 64] [--env-min 16] [--steps 200] [--batch-pixels 65536 (0: all)]
    [--lr 0.05] [--occlusion-weight 0.01]
    [--threshold 35] [--views V,V,…] [--mr-srgb] [--force]

Per instance: optimises an environment cube map and per-view occlusion / indirect-irradiance images
so that split-sum shading of the ground-truth G-buffers reproduces the ground-truth RGB; writes them
to <instance>/shading/ (folders) or <instance>.shading/ (tars), appends the PSNR to
DIR/shading_report.jsonl and lists the instances at or above --threshold dB in
DIR/shading_selected.txt. Instances already done are skipped (--force redoes them); a failing
instance is reported and the run goes on (exit status 1 at the end).";

fn list(v: &str) -> Vec<String> {
    v.split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(str::to_string)
        .collect()
}

pub fn main(args: &[String]) -> Result<(), String> {
    let mut cfg = PrepShadingConfig::default();
    let (mut data, mut ids) = (None, None);
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut value = |name: &str| {
            it.next()
                .cloned()
                .ok_or_else(|| format!("{name} needs a value\n{USAGE}"))
        };
        fn parse<T: std::str::FromStr>(name: &str, v: String) -> Result<T, String> {
            v.parse::<T>()
                .map_err(|_| format!("{name}: cannot parse `{v}`"))
        }
        match a.as_str() {
            "--data" => data = Some(std::path::PathBuf::from(value("--data")?)),
            "--objects" => ids = Some(list(&value("--objects")?)),
            "--objects-file" => {
                let p = value("--objects-file")?;
                let text =
                    std::fs::read_to_string(&p).map_err(|e| format!("{p}: cannot read: {e}"))?;
                ids = Some(text.lines().flat_map(list).collect());
            }
            "--res" => cfg.resolution = parse("--res", value("--res")?)?,
            "--env-res" => cfg.env_resolution = parse("--env-res", value("--env-res")?)?,
            "--env-min" => cfg.env_min_resolution = parse("--env-min", value("--env-min")?)?,
            "--steps" => cfg.steps = parse("--steps", value("--steps")?)?,
            "--batch-pixels" => {
                cfg.batch_pixels = parse("--batch-pixels", value("--batch-pixels")?)?
            }
            "--lr" => cfg.lr = parse("--lr", value("--lr")?)?,
            "--occlusion-weight" => {
                cfg.occlusion_weight = parse("--occlusion-weight", value("--occlusion-weight")?)?
            }
            "--threshold" => cfg.threshold_db = parse("--threshold", value("--threshold")?)?,
            "--views" => {
                cfg.views = list(&value("--views")?)
                    .into_iter()
                    .map(|v| parse("--views", v))
                    .collect::<Result<_, _>>()?
            }
            "--mr-srgb" => cfg.mr_srgb = true,
            "--force" => cfg.force = true,
            "-h" | "--help" => {
                println!("{USAGE}");
                return Ok(());
            }
            other => return Err(format!("unknown option `{other}`\n{USAGE}")),
        }
    }
    let data = data.ok_or_else(|| format!("--data is required\n{USAGE}"))?;
    let ids = match ids {
        Some(ids) => ids,
        None => {
            let index = data.join("index.json");
            let dc = lgaa_data::DatasetConfig {
                index: index.exists().then_some(index),
                ..lgaa_data::DatasetConfig::new(&data)
            };
            lgaa_data::Dataset::open(dc)
                .map_err(|e| e.to_string())?
                .ids()
                .to_vec()
        }
    };
    if ids.is_empty() {
        return Err(format!("{}: no instances to process", data.display()));
    }
    let todo = if cfg.force {
        ids.len()
    } else {
        ids.iter()
            .filter(|id| !matches!(read_result(&data, id), Ok(Some(_))))
            .count()
    };
    let mut bar = Progress::new("prep-shading", (todo * cfg.steps) as u64);
    let (mut last, mut current) = (0, String::new());
    let summary = prep_dataset(
        &data,
        &ids,
        &cfg,
        &mut |m| eprintln!("\rlgaa prep-shading: {m}"),
        &mut |id, s, skipped| {
            if !skipped {
                if current != id {
                    (last, current) = (0, id.to_string());
                }
                bar.inc(s.saturating_sub(last) as u64, id);
                last = s;
            }
        },
    )
    .map_err(|e| e.to_string())?;
    bar.finish("");
    eprintln!(
        "lgaa prep-shading: {} done, {} already done, {} failed; {} of {} at or above {} dB listed in {}",
        summary.done.len(),
        summary.skipped.len(),
        summary.failed.len(),
        summary.selected.len(),
        summary.done.len() + summary.skipped.len(),
        cfg.threshold_db,
        summary.selected_path.display()
    );
    if !summary.failed.is_empty() {
        return Err(format!(
            "{} instance(s) failed: {}",
            summary.failed.len(),
            summary
                .failed
                .iter()
                .map(|(id, _)| id.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    Ok(())
}
