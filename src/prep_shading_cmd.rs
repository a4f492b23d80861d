//! `lgaa prep-shading --data DIR [...]`: recovers each instance's lighting for the deferred-shading
//! stage (see `lgaa_train::prep_shading`).

use lgaa_progress::Progress;
use lgaa_train::prep_shading::{prep_dataset, read_result, PrepShadingConfig};
use std::path::PathBuf;

/// `lgaa prep-shading`'s options.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Per instance: optimises an environment cube map and per-view occlusion / \
indirect-irradiance images so that split-sum shading of the ground-truth G-buffers reproduces the \
ground-truth RGB; writes them to <instance>/shading/ (folders) or <instance>.shading/ (tars), \
appends the PSNR to DIR/shading_report.jsonl and lists the instances at or above --threshold dB in \
DIR/shading_selected.txt. Instances already done are skipped (--force redoes them); a failing \
instance is reported and the run goes on (exit status 1 at the end)."
)]
pub struct PrepShadingArgs {
    /// The dataset (G-Objaverse layout, folders or tars)
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// Only these instances (comma-separated ids; default: the dataset's index)
    #[arg(long, value_name = "ID,ID,…", conflicts_with = "objects_file")]
    pub objects: Option<String>,
    /// Only the instances listed in this file (one or more per line, comma-separated)
    #[arg(long, value_name = "FILE")]
    pub objects_file: Option<PathBuf>,
    /// Resolution the views are read at
    #[arg(long, value_name = "PX", default_value_t = PrepShadingConfig::default().resolution)]
    pub res: usize,
    /// Face size of the recovered environment cube
    #[arg(long, value_name = "PX", default_value_t = PrepShadingConfig::default().env_resolution)]
    pub env_res: usize,
    /// Smallest face size of the prefiltered mip chain
    #[arg(long, value_name = "PX", default_value_t = PrepShadingConfig::default().env_min_resolution)]
    pub env_min: usize,
    /// Optimisation steps per instance
    #[arg(long, value_name = "N", default_value_t = PrepShadingConfig::default().steps)]
    pub steps: usize,
    /// Pixels per step (0: all)
    #[arg(long, value_name = "N", default_value_t = PrepShadingConfig::default().batch_pixels)]
    pub batch_pixels: usize,
    /// AdamW learning rate
    #[arg(long, value_name = "LR", default_value_t = PrepShadingConfig::default().lr)]
    pub lr: f64,
    /// Weight of the occlusion images' regulariser
    #[arg(long, value_name = "W", default_value_t = PrepShadingConfig::default().occlusion_weight)]
    pub occlusion_weight: f64,
    /// PSNR (dB) an instance needs to be listed in shading_selected.txt
    #[arg(long, value_name = "DB", default_value_t = PrepShadingConfig::default().threshold_db)]
    pub threshold: f64,
    /// Only these views (comma-separated indices; default: all)
    #[arg(long, value_name = "V,V,…", value_delimiter = ',')]
    pub views: Vec<usize>,
    /// Metallic/roughness PNGs are sRGB-encoded
    #[arg(long)]
    pub mr_srgb: bool,
    /// Redo instances already done
    #[arg(long)]
    pub force: bool,
}

fn list(v: &str) -> Vec<String> {
    v.split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(str::to_string)
        .collect()
}

pub fn main(a: PrepShadingArgs) -> Result<(), String> {
    let cfg = PrepShadingConfig {
        resolution: a.res,
        env_resolution: a.env_res,
        env_min_resolution: a.env_min,
        steps: a.steps,
        batch_pixels: a.batch_pixels,
        lr: a.lr,
        occlusion_weight: a.occlusion_weight,
        threshold_db: a.threshold,
        views: a.views,
        mr_srgb: a.mr_srgb,
        force: a.force,
    };
    let data = a.data;
    let ids = match (a.objects, a.objects_file) {
        (Some(o), _) => Some(list(&o)),
        (None, Some(p)) => {
            let text = std::fs::read_to_string(&p)
                .map_err(|e| format!("{}: cannot read: {e}", p.display()))?;
            Some(text.lines().flat_map(list).collect())
        }
        (None, None) => None,
    };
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
    let mut bar = Progress::new("prep-shading", (todo * cfg.steps) as u64).with_unit("steps");
    let (mut last, mut current) = (0, String::new());
    let summary = prep_dataset(
        &data,
        &ids,
        &cfg,
        &mut |m| tracing::info!("{m}"),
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
    tracing::info!(
        "{} done, {} already done, {} failed; {} of {} at or above {} dB listed in {}",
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
