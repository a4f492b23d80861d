//! The dataset: which objects (an index file or a directory scan, an optional keep-list), their
//! captions, and the construction of one training [`Sample`] — 4 orthogonal input views plus 4 random
//! supervision views — deterministically from `(seed, epoch, index)` with the counter-based RNG.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use lgaa_tensor::{rng, Error, Result, Tensor};

use crate::augment::grid_distortion;
use crate::gobjaverse::{Object, View, ViewConfig, CAMPOS_DIR, DUPLICATE_VIEWS, VIEWS_PER_OBJECT};
use crate::image_ops::Image;

/// Input views per sample (one elevation ring, 90° apart).
pub const INPUT_VIEWS: usize = 4;
/// Random supervision views per sample.
pub const SUPERVISION_VIEWS: usize = 4;

/// Background of the composited RGB and albedo.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Background {
    /// A uniform random colour per sample (the paper).
    Random,
    /// A fixed colour (public loaders use white).
    Fixed([f32; 3]),
}

/// Everything that decides what the dataset yields.
#[derive(Clone, Debug)]
pub struct DatasetConfig {
    /// The G-Objaverse root (holding `<dir_id>/<instance_id>/` folders or `.tar`s).
    pub root: PathBuf,
    /// A JSON list of `"dir_id/instance_id"` (as `gobjaverse_280k.json`); `None` scans `root`.
    pub index: Option<PathBuf>,
    /// A keep-list of ids: a JSON list, or one id per line. `None` keeps all.
    pub filter: Option<PathBuf>,
    /// A JSON object id → caption (looked up by `dir_id/instance_id`, then by `instance_id`).
    pub captions: Option<PathBuf>,
    pub view: ViewConfig,
    pub background: Background,
    /// Strength of the random grid distortion of the input views (LGM: 0.5); `None` disables it.
    pub grid_distortion: Option<f64>,
    /// Probability that a sample's input views are distorted when enabled (LGM: 0.5).
    pub grid_distortion_prob: f64,
    pub seed: u64,
}

impl DatasetConfig {
    pub fn new(root: impl Into<PathBuf>) -> DatasetConfig {
        DatasetConfig {
            root: root.into(),
            index: None,
            filter: None,
            captions: None,
            view: ViewConfig::default(),
            background: Background::Random,
            grid_distortion: None,
            grid_distortion_prob: 0.5,
            seed: 0,
        }
    }
}

/// One training sample: views `0..4` are the input views (azimuths `i, i+90°, i+180°, i+270°` of the
/// 0–23 ring), views `4..8` the supervision views. RGB and albedo are composited on `background`.
#[derive(Clone, Debug)]
pub struct Sample {
    /// Position in the dataset's id list.
    pub index: usize,
    pub id: String,
    pub caption: Option<String>,
    pub background: [f32; 3],
    pub views: Vec<View>,
    /// The network's input images: the composited RGB of the 4 input views, grid-distorted when the
    /// augmentation fired (`distorted`), else equal to `views[i].rgb`.
    pub inputs: Vec<Image>,
    pub distorted: bool,
}

/// A per-view buffer of a [`Sample`], for stacking into tensors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Buffer {
    Input,
    Rgb,
    Alpha,
    Albedo,
    Metallic,
    Roughness,
    Normal,
    NormalMask,
    Depth,
    DepthMask,
}

impl Sample {
    /// The view indices (0–39), inputs first.
    pub fn view_indices(&self) -> Vec<usize> {
        self.views.iter().map(|v| v.index).collect()
    }

    /// Stacks one buffer over the views into a `[V, C, H, W]` f32 tensor (`Input` has 4 views, the
    /// others 8).
    pub fn tensor(&self, buffer: Buffer) -> Result<Tensor> {
        let imgs: Vec<&Image> = match buffer {
            Buffer::Input => self.inputs.iter().collect(),
            _ => self
                .views
                .iter()
                .map(|v| match buffer {
                    Buffer::Rgb => &v.rgb,
                    Buffer::Alpha => &v.alpha,
                    Buffer::Albedo => &v.albedo,
                    Buffer::Metallic => &v.metallic,
                    Buffer::Roughness => &v.roughness,
                    Buffer::Normal => &v.normal,
                    Buffer::NormalMask => &v.normal_mask,
                    Buffer::Depth => &v.depth,
                    Buffer::DepthMask => &v.depth_mask,
                    Buffer::Input => unreachable!("handled above"),
                })
                .collect(),
        };
        let first = imgs
            .first()
            .ok_or_else(|| Error::arg("Sample::tensor", "sample has no views"))?;
        let (c, h, w) = (first.channels, first.height, first.width);
        let mut data = Vec::with_capacity(imgs.len() * c * h * w);
        for img in &imgs {
            data.extend(img.to_chw());
        }
        Tensor::from_vec(data, &[imgs.len(), c, h, w])
    }
}

/// The RNG stream of one sample: a pure function of `(seed, epoch, index)`.
pub fn sample_seed(seed: u64, epoch: u64, index: usize) -> u64 {
    rng::bits(rng::bits(seed, epoch), index as u64)
}

/// The order in which an epoch visits the dataset: a Fisher–Yates shuffle driven by `(seed, epoch)`.
pub fn epoch_order(len: usize, seed: u64, epoch: u64) -> Vec<usize> {
    let stream = rng::bits(seed ^ 0x005E_ED0F_0DE5, epoch);
    let mut order: Vec<usize> = (0..len).collect();
    for i in (1..len).rev() {
        let j = (rng::bits(stream, i as u64) % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    order
}

/// The 8 view indices of a sample: `{i, i+6, i+12, i+18}` with `i` uniform in `0..6`, then 4
/// distinct views drawn from the other valid views (all of 0–39 except 24 and 39).
pub fn choose_views(stream: u64) -> Vec<usize> {
    let i = (rng::bits(stream, 0) % 6) as usize;
    let mut views: Vec<usize> = (0..INPUT_VIEWS).map(|k| i + 6 * k).collect();
    let mut pool: Vec<usize> = (0..VIEWS_PER_OBJECT)
        .filter(|v| !DUPLICATE_VIEWS.contains(v) && !views.contains(v))
        .collect();
    for k in 0..SUPERVISION_VIEWS {
        let j = k + (rng::bits(stream, 10 + k as u64) % (pool.len() - k) as u64) as usize;
        pool.swap(k, j);
        views.push(pool[k]);
    }
    views
}

/// The objects and captions of a dataset.
pub struct Dataset {
    pub config: DatasetConfig,
    ids: Vec<String>,
    captions: HashMap<String, String>,
}

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path)
        .map_err(|e| Error::file(path.display(), format!("cannot read: {e}")))
}

/// A JSON list of strings, or (when `lines_ok`) one entry per non-empty line.
fn read_id_list(path: &Path, lines_ok: bool) -> Result<Vec<String>> {
    let text = read_text(path)?;
    match serde_json::from_str::<serde_json::Value>(&text) {
        Ok(serde_json::Value::Array(items)) => items
            .iter()
            .enumerate()
            .map(|(i, v)| {
                v.as_str().map(str::to_string).ok_or_else(|| {
                    Error::file(
                        path.display(),
                        format!("entry {i}: expected a string \"dir_id/instance_id\", found {v}"),
                    )
                })
            })
            .collect(),
        Ok(other) if !lines_ok => Err(Error::file(
            path.display(),
            format!("expected a JSON list of ids, found {}", kind(&other)),
        )),
        Err(e) if !lines_ok => Err(Error::file(path.display(), format!("not valid JSON: {e}"))),
        _ => Ok(text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .map(str::to_string)
            .collect()),
    }
}

fn kind(v: &serde_json::Value) -> &'static str {
    match v {
        serde_json::Value::Object(_) => "an object",
        serde_json::Value::Array(_) => "a list",
        serde_json::Value::String(_) => "a string",
        _ => "a scalar",
    }
}

/// All `dir_id/instance_id` under `root` that hold a `campos_512_v4` folder or are a `.tar`, sorted.
pub fn scan(root: &Path) -> Result<Vec<String>> {
    let io = |p: &Path, e: std::io::Error| Error::file(p.display(), format!("cannot list: {e}"));
    let mut ids = Vec::new();
    for d in std::fs::read_dir(root).map_err(|e| io(root, e))? {
        let d = d.map_err(|e| io(root, e))?.path();
        if !d.is_dir() {
            continue;
        }
        let dir_id = d
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        for inst in std::fs::read_dir(&d).map_err(|e| io(&d, e))? {
            let p = inst.map_err(|e| io(&d, e))?.path();
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            if p.is_dir() && p.join(CAMPOS_DIR).is_dir() {
                ids.push(format!("{dir_id}/{name}"));
            } else if let Some(stem) = name.strip_suffix(".tar").filter(|_| p.is_file()) {
                ids.push(format!("{dir_id}/{stem}"));
            }
        }
    }
    ids.sort();
    ids.dedup();
    Ok(ids)
}

impl Dataset {
    /// Reads the index (or scans the root), applies the keep-list and loads the captions.
    pub fn open(config: DatasetConfig) -> Result<Dataset> {
        let mut ids = match &config.index {
            Some(p) => read_id_list(p, false)?,
            None => scan(&config.root)?,
        };
        if let Some(p) = &config.filter {
            let keep: HashSet<String> = read_id_list(p, true)?.into_iter().collect();
            ids.retain(|id| keep.contains(id));
        }
        let mut captions = HashMap::new();
        if let Some(p) = &config.captions {
            let v: serde_json::Value = serde_json::from_str(&read_text(p)?)
                .map_err(|e| Error::file(p.display(), format!("not valid JSON: {e}")))?;
            let obj = v.as_object().ok_or_else(|| {
                Error::file(
                    p.display(),
                    format!("expected a JSON object id → caption, found {}", kind(&v)),
                )
            })?;
            for (k, t) in obj {
                let t = t.as_str().ok_or_else(|| {
                    Error::file(
                        p.display(),
                        format!("caption of `{k}`: expected a string, found {t}"),
                    )
                })?;
                captions.insert(k.clone(), t.to_string());
            }
        }
        Ok(Dataset {
            config,
            ids,
            captions,
        })
    }

    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    pub fn ids(&self) -> &[String] {
        &self.ids
    }

    pub fn caption(&self, id: &str) -> Option<&str> {
        self.captions
            .get(id)
            .or_else(|| {
                id.rsplit('/')
                    .next()
                    .and_then(|inst| self.captions.get(inst))
            })
            .map(String::as_str)
    }

    /// Builds sample `index` (a position in [`Dataset::ids`]) for `epoch`. Any broken file is an
    /// error naming it; the loader turns that into a counted skip.
    pub fn sample(&self, epoch: u64, index: usize) -> Result<Sample> {
        let id = self.ids.get(index).ok_or_else(|| {
            Error::arg(
                "Dataset::sample",
                format!("index {index} out of range for {} objects", self.ids.len()),
            )
        })?;
        let stream = sample_seed(self.config.seed, epoch, index);
        let chosen = choose_views(stream);
        let object = Object::open(&self.config.root, id, &chosen)?;
        let background = match self.config.background {
            Background::Random => [0, 1, 2].map(|k| rng::uniform(stream, 100 + k) as f32),
            Background::Fixed(c) => c,
        };
        let mut views = Vec::with_capacity(chosen.len());
        for &v in &chosen {
            let mut view = object.read_view(v, &self.config.view)?;
            view.composite(background);
            views.push(view);
        }
        let distorted = self.config.grid_distortion.is_some()
            && rng::uniform(stream, 1) < self.config.grid_distortion_prob;
        let inputs = views[..INPUT_VIEWS]
            .iter()
            .enumerate()
            .map(|(k, v)| match self.config.grid_distortion {
                Some(strength) if distorted => {
                    grid_distortion(&v.rgb, strength, stream, 1000 + 100 * k as u64)
                }
                _ => v.rgb.clone(),
            })
            .collect();
        Ok(Sample {
            index,
            id: id.clone(),
            caption: self.caption(id).map(str::to_string),
            background,
            views,
            inputs,
            distorted,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chosen_views_are_orthogonal_inputs_and_distinct_valid_supervision() {
        for s in 0..200 {
            let v = choose_views(rng::bits(42, s));
            assert_eq!(v.len(), 8);
            assert!(
                v[0] < 6 && (1..4).all(|k| v[k] == v[0] + 6 * k),
                "inputs {v:?}"
            );
            let set: HashSet<_> = v.iter().collect();
            assert_eq!(set.len(), 8, "views must be distinct: {v:?}");
            assert!(
                v.iter().all(|x| *x < 40 && !DUPLICATE_VIEWS.contains(x)),
                "{v:?}"
            );
        }
    }

    #[test]
    fn epoch_order_is_a_permutation_that_depends_on_seed_and_epoch() {
        let a = epoch_order(50, 1, 0);
        let mut sorted = a.clone();
        sorted.sort();
        assert_eq!(sorted, (0..50).collect::<Vec<_>>());
        assert_eq!(a, epoch_order(50, 1, 0));
        assert_ne!(a, epoch_order(50, 1, 1));
        assert_ne!(a, epoch_order(50, 2, 0));
    }
}
