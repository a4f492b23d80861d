//! Which keys of a checkpoint file a model uses: the expected parameter names and shapes of a
//! model (built in the shape-only meta mode, so the paper-size priors cost no memory) matched
//! against a file's tensor list, whatever the file's naming (`lgaa inspect --model`).
//!
//! A model is made of components (a UNet, a VAE), each expected under a prefix of the model's own
//! checkpoint (`model.diffusion_model.`, `first_stage_model.`, …). For each component the file is
//! searched under every plausible prefix (the expected one, the other known ones, none) in both
//! namings (ldm, diffusers — [`crate::names`]); the reading that finds the most expected keys
//! wins. A Lightning `.ckpt` (`state_dict.` prefix) is unwrapped first.

use crate::checkpoint::TensorInfo;
use crate::names;
use crate::params::ParamStore;
use crate::unet::{UNet, UNetConfig};
use crate::vae::{VaeConfig, VaeDecoder, VaeEncoder};
use lgaa_tensor::{Error, Result};
use std::collections::{BTreeMap, BTreeSet};

/// How a file names the parameters of a component.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Naming {
    Ldm,
    Diffusers,
}

impl Naming {
    pub fn as_str(self) -> &'static str {
        match self {
            Naming::Ldm => "ldm",
            Naming::Diffusers => "diffusers",
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum ComponentKind {
    UNet(UNetConfig),
    Vae(VaeConfig),
}

/// One part of a model and the parameters it declares (ldm names, without prefix).
#[derive(Clone, Debug)]
pub struct Component {
    pub name: String,
    /// Where the model's own checkpoint keeps it (`model.diffusion_model`).
    pub prefix: String,
    /// Other prefixes it is found under in files of other origins.
    pub other_prefixes: Vec<String>,
    pub kind: ComponentKind,
    /// Name → shape, in ldm names without prefix.
    pub params: BTreeMap<String, Vec<usize>>,
}

const UNET_PREFIXES: &[&str] = &["model.diffusion_model", "unet", "diffusion_model", "model"];
const VAE_PREFIXES: &[&str] = &["first_stage_model", "vae_model", "vae"];

impl Component {
    /// A UNet component (its parameters declared by a meta build of `cfg`).
    pub fn unet(name: &str, prefix: &str, cfg: &UNetConfig) -> Result<Component> {
        let store = ParamStore::meta();
        UNet::new(cfg, &store.root())?;
        Ok(Component {
            name: name.into(),
            prefix: prefix.into(),
            other_prefixes: UNET_PREFIXES.iter().map(|s| s.to_string()).collect(),
            kind: ComponentKind::UNet(cfg.clone()),
            params: declared(&store)?,
        })
    }

    /// A VAE component (encoder, `quant_conv`, `post_quant_conv` and decoder).
    pub fn vae(name: &str, prefix: &str, cfg: &VaeConfig) -> Result<Component> {
        let store = ParamStore::meta();
        VaeEncoder::new(cfg, &store.root())?;
        VaeDecoder::new(cfg, &store.root())?;
        Ok(Component {
            name: name.into(),
            prefix: prefix.into(),
            other_prefixes: VAE_PREFIXES.iter().map(|s| s.to_string()).collect(),
            kind: ComponentKind::Vae(cfg.clone()),
            params: declared(&store)?,
        })
    }

    /// The ldm name (and, for diffusers' Linear VAE attention weights, the ldm shape) of a file key
    /// given without prefix; `None` when it does not map.
    fn map(&self, key: &str, shape: &[usize], naming: Naming) -> Option<(String, Vec<usize>)> {
        let name = match (naming, &self.kind) {
            (Naming::Ldm, _) => key.to_string(),
            (Naming::Diffusers, ComponentKind::UNet(cfg)) => {
                names::diffusers_to_ldm(key, cfg.num_res_blocks, |i| {
                    names::up_block_has_attention(cfg, i)
                })
                .ok()?
            }
            (Naming::Diffusers, ComponentKind::Vae(cfg)) => {
                names::diffusers_vae_to_ldm(key, cfg.ch_mult.len()).ok()?
            }
        };
        let mut shape = shape.to_vec();
        if naming == Naming::Diffusers
            && matches!(self.kind, ComponentKind::Vae(_))
            && name.contains(".attn_1.")
            && !name.contains(".attn_1.norm.")
            && name.ends_with(".weight")
            && shape.len() == 2
        {
            shape.extend([1, 1]);
        }
        Some((name, shape))
    }

    /// The name a model key has in a file with this prefix and naming.
    fn file_name(&self, name: &str, prefix: &str, naming: Naming) -> String {
        let bare = match (naming, &self.kind) {
            (Naming::Ldm, _) => Some(name.to_string()),
            (Naming::Diffusers, ComponentKind::UNet(cfg)) => {
                names::ldm_to_diffusers(name, cfg.num_res_blocks).ok()
            }
            (Naming::Diffusers, ComponentKind::Vae(cfg)) => {
                names::ldm_vae_to_diffusers(name, cfg.ch_mult.len()).ok()
            }
        }
        .unwrap_or_else(|| name.to_string());
        if prefix.is_empty() {
            bare
        } else {
            format!("{prefix}.{bare}")
        }
    }

    /// Top-level module names of the component (what a bare key must start with to be its).
    fn heads(&self) -> BTreeSet<&str> {
        self.params
            .keys()
            .map(|k| k.split('.').next().unwrap_or(""))
            .collect()
    }
}

fn declared(store: &ParamStore) -> Result<BTreeMap<String, Vec<usize>>> {
    Ok(store
        .params()?
        .into_iter()
        .map(|p| (p.name, p.shape))
        .collect())
}

/// The models `lgaa inspect --model` knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelKind {
    MvDream,
    ImageDream,
    IdArb,
    Vae,
}

impl ModelKind {
    pub fn parse(s: &str) -> Result<ModelKind> {
        Ok(match s {
            "mvdream" => ModelKind::MvDream,
            "imagedream" => ModelKind::ImageDream,
            "idarb" => ModelKind::IdArb,
            "vae" => ModelKind::Vae,
            _ => {
                return Err(Error::arg(
                    "model",
                    format!("`{s}`: expected mvdream, imagedream, idarb or vae"),
                ))
            }
        })
    }

    pub fn as_str(self) -> &'static str {
        match self {
            ModelKind::MvDream => "mvdream",
            ModelKind::ImageDream => "imagedream",
            ModelKind::IdArb => "idarb",
            ModelKind::Vae => "vae",
        }
    }

    /// The components of the model at paper size (`tiny = false`) or at the tiny test size.
    pub fn components(self, tiny: bool) -> Result<Vec<Component>> {
        let vae = if tiny {
            VaeConfig::tiny()
        } else {
            VaeConfig::paper()
        };
        let unet = |cfg: UNetConfig| Component::unet("unet", "model.diffusion_model", &cfg);
        Ok(match self {
            ModelKind::MvDream => vec![
                unet(if tiny {
                    UNetConfig::tiny()
                } else {
                    UNetConfig::paper()
                })?,
                Component::vae("vae", "first_stage_model", &vae)?,
            ],
            ModelKind::Vae => vec![Component::vae("vae", "", &vae)?],
            // ImageDream's own checkpoint keeps the VAE under `vae_model.` (its interface names).
            ModelKind::ImageDream => vec![
                unet(if tiny {
                    UNetConfig::imagedream_tiny()
                } else {
                    UNetConfig::imagedream()
                })?,
                Component::vae("vae", "vae_model", &vae)?,
            ],
            // IDArb ships a diffusers pipeline: `unet/…` and `vae/…` files (no prefix).
            ModelKind::IdArb => vec![
                Component::unet(
                    "unet",
                    "unet",
                    &if tiny {
                        UNetConfig::idarb_tiny()
                    } else {
                        UNetConfig::idarb()
                    },
                )?,
                Component::vae("vae", "vae", &vae)?,
            ],
        })
    }
}

/// A key of the model found in the file under another shape.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Misshaped {
    pub name: String,
    pub file_name: String,
    pub model_shape: Vec<usize>,
    pub file_shape: Vec<usize>,
}

/// A key of the model absent from the file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Missing {
    pub name: String,
    /// The name it would have in the file (its prefix and naming).
    pub file_name: String,
    pub shape: Vec<usize>,
}

/// How one component's keys were found in a file.
#[derive(Clone, Debug)]
pub struct ComponentMatch {
    pub component: String,
    /// Whether any of its keys is in the file (if not, the other fields are empty).
    pub present: bool,
    /// The prefix and naming the file uses for it.
    pub file_prefix: String,
    pub naming: Naming,
    pub expected: usize,
    /// (model name, file name).
    pub matching: Vec<(String, String)>,
    pub missing: Vec<Missing>,
    pub misshaped: Vec<Misshaped>,
    /// Keys under the component's prefix (or bare keys of its modules) that the model lacks.
    pub extra: Vec<TensorInfo>,
}

/// The result of [`match_keys`]: per component, and the file's keys no component claims.
#[derive(Clone, Debug)]
pub struct KeyReport {
    /// `state_dict.` when the file is a Lightning checkpoint, else empty.
    pub unwrapped: String,
    pub components: Vec<ComponentMatch>,
    pub other: Vec<TensorInfo>,
}

fn strip<'a>(key: &'a str, prefix: &str) -> Option<&'a str> {
    if prefix.is_empty() {
        Some(key)
    } else {
        key.strip_prefix(prefix)?.strip_prefix('.')
    }
}

/// Matches the tensors of a file against the components of a model.
pub fn match_keys(components: &[Component], file: &[TensorInfo]) -> KeyReport {
    let unwrapped = if file.iter().any(|t| t.name.starts_with("state_dict.")) {
        "state_dict."
    } else {
        ""
    };
    let file: Vec<TensorInfo> = file
        .iter()
        .filter_map(|t| {
            t.name.strip_prefix(unwrapped).map(|n| TensorInfo {
                name: n.to_string(),
                ..t.clone()
            })
        })
        .collect();
    let mut claimed: BTreeSet<String> = BTreeSet::new();
    let mut out = vec![];
    for c in components {
        let mut prefixes = vec![c.prefix.clone()];
        prefixes.extend(c.other_prefixes.iter().cloned());
        prefixes.push(String::new());
        let mut unique = BTreeSet::new();
        prefixes.retain(|p| unique.insert(p.clone()));
        // The reading (prefix, naming) that finds the most expected keys.
        let mut best: Option<(usize, String, Naming)> = None;
        for p in &prefixes {
            for naming in [Naming::Ldm, Naming::Diffusers] {
                let found: BTreeSet<String> = file
                    .iter()
                    .filter_map(|t| strip(&t.name, p))
                    .filter_map(|k| c.map(k, &[], naming))
                    .map(|(n, _)| n)
                    .filter(|n| c.params.contains_key(n))
                    .collect();
                if found.len() > best.as_ref().map_or(0, |b| b.0) {
                    best = Some((found.len(), p.clone(), naming));
                }
            }
        }
        let Some((_, prefix, naming)) = best else {
            out.push(ComponentMatch {
                component: c.name.clone(),
                present: false,
                file_prefix: String::new(),
                naming: Naming::Ldm,
                expected: c.params.len(),
                matching: vec![],
                missing: vec![],
                misshaped: vec![],
                extra: vec![],
            });
            continue;
        };
        let heads = c.heads();
        // model name → (file name, shape in ldm layout, shape in the file)
        let mut seen: BTreeMap<String, (String, Vec<usize>, Vec<usize>)> = BTreeMap::new();
        let mut extra = vec![];
        for t in &file {
            let Some(k) = strip(&t.name, &prefix) else {
                continue;
            };
            let mapped = c.map(k, &t.shape, naming);
            // A bare file key belongs to the component only if it names one of its modules.
            if prefix.is_empty()
                && !mapped
                    .as_ref()
                    .is_some_and(|(n, _)| heads.contains(n.split('.').next().unwrap_or("")))
            {
                continue;
            }
            claimed.insert(t.name.clone());
            match mapped {
                Some((n, shape)) if c.params.contains_key(&n) => {
                    seen.insert(n, (t.name.clone(), shape, t.shape.clone()));
                }
                _ => extra.push(t.clone()),
            }
        }
        let mut m = ComponentMatch {
            component: c.name.clone(),
            present: true,
            file_prefix: prefix.clone(),
            naming,
            expected: c.params.len(),
            matching: vec![],
            missing: vec![],
            misshaped: vec![],
            extra,
        };
        for (n, shape) in &c.params {
            match seen.get(n) {
                Some((f, s, _)) if s == shape => m.matching.push((n.clone(), f.clone())),
                Some((f, _, fs)) => m.misshaped.push(Misshaped {
                    name: n.clone(),
                    file_name: f.clone(),
                    model_shape: shape.clone(),
                    file_shape: fs.clone(),
                }),
                None => m.missing.push(Missing {
                    name: n.clone(),
                    file_name: c.file_name(n, &prefix, naming),
                    shape: shape.clone(),
                }),
            }
        }
        out.push(m);
    }
    let other = file
        .iter()
        .filter(|t| !claimed.contains(&t.name))
        .cloned()
        .collect();
    KeyReport {
        unwrapped: unwrapped.to_string(),
        components: out,
        other,
    }
}
