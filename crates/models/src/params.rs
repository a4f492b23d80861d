//! The parameter store: models are built by walking a prefix path with PyTorch's module names
//! (`vb.pp("input_blocks").pp(1).pp(0)` → `input_blocks.1.0.…`), so a checkpoint loads with no
//! renaming table, and layouts are PyTorch's (Linear `[out, in]`, conv `[out, in/groups, kh, kw]`).
//!
//! - Sources: tensors from files ([`ParamStore::from_tensors`], [`ParamStore::load`]), random init
//!   from a seed ([`ParamStore::random`]) or shapes only ([`ParamStore::meta`], which allocates
//!   nothing: every parameter is a stride-0 view of one zero, so the 865 M-parameter UNet can be
//!   listed on any machine).
//! - Frozen parameters become [`Var::constant`] (gradients flow around them), trainable ones
//!   [`Var::param`]. Loaded f16/bf16 weights are converted to the compute dtype, except where
//!   [`ParamStore::with_frozen_dtype`] asks to hold frozen weights in f16/bf16: then every frozen
//!   weight matrix or kernel (declared with [`VarBuilder::get_weight`]: linear, conv and projection
//!   weights, all but a sliver of the bytes) is stored in that type and widened to the compute
//!   dtype inside each matmul/conv that reads it ([`lgaa_tensor::DType::mixed_with`]), so the
//!   arithmetic stays f32 and only the storage halves. Biases, norms, embeddings and trainable
//!   parameters stay in the compute dtype.
//! - Problems do not stop the build: missing, mis-shaped and unusable keys are collected and, with
//!   the keys of the source that no parameter used, reported together by [`ParamStore::finish`].
//! - Random init is a pure function of (seed, parameter name): the order in which a model asks for
//!   its parameters does not change their values.
//! - Asking twice for a name returns the same `Var` (shared weights, e.g. the LGAA Wrapper reusing
//!   the prior's frozen blocks), and rebuilding a model from the same store returns the current
//!   values with the same identities (so gradients found by id stay valid after
//!   [`ParamStore::set_value`]).

use lgaa_autodiff::Var;
use lgaa_tensor::{safetensors, DType, Device, Error, Result, Tensor};
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::sync::{Arc, Mutex, MutexGuard};

/// How a parameter is initialised when it is not loaded.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    Const(f64),
    Normal { mean: f64, std: f64 },
    Uniform { lo: f64, hi: f64 },
}

impl Init {
    pub const ZEROS: Init = Init::Const(0.0);
    pub const ONES: Init = Init::Const(1.0);

    /// PyTorch's default for Linear and conv weights and biases (kaiming-uniform with a = √5):
    /// uniform in ±1/√fan_in.
    pub fn torch_default(fan_in: usize) -> Init {
        let b = 1.0 / (fan_in.max(1) as f64).sqrt();
        Init::Uniform { lo: -b, hi: b }
    }
}

/// One parameter as the model declared it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ParamInfo {
    pub name: String,
    pub shape: Vec<usize>,
    pub trainable: bool,
}

/// Which keys of the source may stay unused by the model.
#[derive(Clone, Debug, Default)]
pub enum Unused {
    /// Every source key must be used.
    #[default]
    Deny,
    /// Unused keys are fine (e.g. a full `.ckpt` of which one sub-model is built).
    Allow,
    /// Unused keys are fine when they start with one of these prefixes (`cond_stage_model.`,
    /// schedule buffers such as `betas`, `alphas_cumprod`, …).
    AllowPrefixes(Vec<String>),
    /// Unused keys are fine unless they start with one of these prefixes (a file loaded for one
    /// sub-model, whose every key must be used, next to a full checkpoint).
    AllowExcept(Vec<String>),
}

impl Unused {
    fn allows(&self, key: &str) -> bool {
        match self {
            Unused::Deny => false,
            Unused::Allow => true,
            Unused::AllowPrefixes(p) => p.iter().any(|p| key.starts_with(p.as_str())),
            Unused::AllowExcept(p) => !p.iter().any(|p| key.starts_with(p.as_str())),
        }
    }
}

/// Which parameters [`ParamStore::save`] writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Selection {
    All,
    Trainable,
    Frozen,
}

enum Source {
    Random {
        seed: u64,
    },
    Meta,
    /// Later layers win; `seed` initialises parameters declared `init_missing`.
    Tensors {
        layers: Vec<(String, BTreeMap<String, Tensor>)>,
        seed: u64,
    },
}

struct Entry {
    info: ParamInfo,
    var: Var,
}

struct Inner {
    source: Source,
    dtype: DType,
    /// Storage type of frozen weights (`None`: the compute dtype).
    frozen_dtype: Option<DType>,
    device: Device,
    /// In declaration order.
    entries: Vec<Entry>,
    index: BTreeMap<String, usize>,
    used: BTreeSet<String>,
    missing: Vec<(String, Vec<usize>)>,
    /// (parameter name, what is wrong).
    misshaped: Vec<(String, String)>,
    /// The name a parameter has in the file, where the file was renamed on load (diffusers → ldm).
    source_names: Option<SourceNames>,
}

/// Maps a parameter name of the store to its name in the original file.
pub type SourceNames = Arc<dyn Fn(&str) -> Option<String> + Send + Sync>;

/// A shared handle to the parameters of one model (or of several that share weights).
#[derive(Clone)]
pub struct ParamStore(Arc<Mutex<Inner>>);

/// A position in the module tree of a [`ParamStore`]; cheap to clone.
#[derive(Clone)]
pub struct VarBuilder {
    store: ParamStore,
    path: String,
    trainable: bool,
    init_missing: bool,
    /// `(this builder's path, another path)`: parameters not in the source start as copies of the
    /// already declared parameter at the same relative path under the other one.
    init_from: Option<(String, String)>,
}

/// A stable 64-bit hash (FNV-1a, then SplitMix's finaliser) of a parameter name, so per-parameter
/// seeds do not depend on the Rust version or on build order.
pub fn name_seed(seed: u64, name: &str) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in name.as_bytes() {
        h ^= *b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    lgaa_tensor::rng::mix64(h ^ lgaa_tensor::rng::mix64(seed))
}

fn shown(shape: &[usize]) -> String {
    format!("{shape:?}")
}

/// `Err` listing at most this many names per category (the count is always given).
const LIST_LIMIT: usize = 40;

fn list_block(out: &mut String, title: &str, items: &[String]) {
    if items.is_empty() {
        return;
    }
    out.push_str(&format!("\n  {} {title}:", items.len()));
    for it in items.iter().take(LIST_LIMIT) {
        out.push_str("\n    ");
        out.push_str(it);
    }
    if items.len() > LIST_LIMIT {
        out.push_str(&format!("\n    … and {} more", items.len() - LIST_LIMIT));
    }
}

impl ParamStore {
    fn new(source: Source, dtype: DType, device: Device) -> Result<ParamStore> {
        if !dtype.is_float() {
            return Err(Error::dtype("ParamStore", dtype));
        }
        Ok(ParamStore(Arc::new(Mutex::new(Inner {
            source,
            dtype,
            frozen_dtype: None,
            device,
            entries: vec![],
            index: BTreeMap::new(),
            used: BTreeSet::new(),
            missing: vec![],
            misshaped: vec![],
            source_names: None,
        }))))
    }

    /// Every parameter initialised from `seed` and its name (f32, CPU).
    pub fn random(seed: u64) -> ParamStore {
        ParamStore::new(Source::Random { seed }, DType::F32, Device::Cpu).unwrap()
        // invariant: f32 is a float dtype
    }

    /// Shapes only: no parameter memory is allocated (listing keys, counting parameters).
    pub fn meta() -> ParamStore {
        ParamStore::new(Source::Meta, DType::F32, Device::Cpu).unwrap() // invariant: f32 is a float dtype
    }

    /// Parameters from `tensors` (named as the model names them); `origin` names the source in
    /// errors (usually the file).
    pub fn from_tensors(
        tensors: BTreeMap<String, Tensor>,
        origin: impl Into<String>,
    ) -> ParamStore {
        ParamStore::new(
            Source::Tensors {
                layers: vec![(origin.into(), tensors)],
                seed: 0,
            },
            DType::F32,
            Device::Cpu,
        )
        .unwrap() // invariant: f32
    }

    /// Parameters from a `.safetensors`, `.pt`/`.pth`/`.ckpt` (PyTorch zip) or `.bin` file.
    pub fn load(path: impl AsRef<Path>) -> Result<ParamStore> {
        let path = path.as_ref();
        Ok(ParamStore::from_tensors(
            load_tensors(path)?,
            path.display().to_string(),
        ))
    }

    /// Compute dtype (f32 by default; f64 for finite-difference checks) and device of every
    /// parameter created from now on.
    pub fn with_dtype(self, dtype: DType, device: Device) -> Result<ParamStore> {
        if !dtype.is_float() {
            return Err(Error::dtype("ParamStore::with_dtype", dtype));
        }
        {
            let mut g = self.lock()?;
            g.dtype = dtype;
            g.device = device;
        }
        Ok(self)
    }

    /// Holds frozen weights ([`VarBuilder::get_weight`]) created from now on in `dtype` (f16 or
    /// bf16; the compute dtype is the default). The ops widen them where they are used.
    pub fn with_frozen_dtype(self, dtype: DType) -> Result<ParamStore> {
        {
            let mut g = self.lock()?;
            g.frozen_dtype = match dtype {
                DType::F16 | DType::BF16 => Some(dtype),
                d if d == g.dtype => None,
                d => {
                    return Err(Error::arg(
                        "ParamStore::with_frozen_dtype",
                        format!(
                        "frozen weights can be held in f16, bf16 or the compute dtype {}, not {d}",
                        g.dtype
                    ),
                    ))
                }
            };
        }
        Ok(self)
    }

    /// The storage type of frozen weights (the compute dtype unless
    /// [`ParamStore::with_frozen_dtype`] chose f16/bf16).
    pub fn frozen_dtype(&self) -> Result<DType> {
        let g = self.lock()?;
        Ok(g.frozen_dtype.unwrap_or(g.dtype))
    }

    /// Bytes held by the declared parameters' values (shared storage counted once per parameter;
    /// broadcast placeholders count as their one element).
    pub fn value_bytes(&self) -> Result<(usize, usize)> {
        let g = self.lock()?;
        let (mut frozen, mut trainable) = (0, 0);
        for e in &g.entries {
            let v = e.var.value();
            let n = if v.layout().strides().contains(&0) {
                1
            } else {
                v.numel()
            };
            let b = n * v.dtype().size_in_bytes();
            if e.info.trainable {
                trainable += b;
            } else {
                frozen += b;
            }
        }
        Ok((frozen, trainable))
    }

    /// Adds tensors that take precedence over the earlier sources (a trained LGAA checkpoint on top
    /// of the prior's weights). Only for stores built with [`ParamStore::from_tensors`].
    pub fn overlay(
        self,
        tensors: BTreeMap<String, Tensor>,
        origin: impl Into<String>,
    ) -> Result<ParamStore> {
        {
            let mut g = self.lock()?;
            match &mut g.source {
                Source::Tensors { layers, .. } => layers.push((origin.into(), tensors)),
                _ => {
                    return Err(Error::arg(
                        "ParamStore::overlay",
                        "the store does not load tensors (random or meta)",
                    ))
                }
            }
        }
        Ok(self)
    }

    /// For tensors renamed on load (a diffusers file mapped to ldm names, [`crate::names`]): `f`
    /// gives the file's name of a parameter, and [`ParamStore::finish`] shows it next to the
    /// model's name (`input_blocks.1.0.in_layers.2.weight [file: down_blocks.0.resnets.0.conv1.weight]`).
    pub fn with_source_names(
        self,
        f: impl Fn(&str) -> Option<String> + Send + Sync + 'static,
    ) -> Result<ParamStore> {
        self.lock()?.source_names = Some(Arc::new(f));
        Ok(self)
    }

    /// Seed for parameters declared with [`VarBuilder::init_missing`] in a store that loads tensors.
    pub fn with_init_seed(self, seed: u64) -> Result<ParamStore> {
        {
            let mut g = self.lock()?;
            if let Source::Tensors { seed: s, .. } = &mut g.source {
                *s = seed;
            }
        }
        Ok(self)
    }

    fn lock(&self) -> Result<MutexGuard<'_, Inner>> {
        self.0
            .lock()
            .map_err(|_| Error::arg("ParamStore", "the store's lock was poisoned by a panic"))
    }

    /// The root of the module tree; parameters are trainable unless marked [`VarBuilder::frozen`].
    pub fn root(&self) -> VarBuilder {
        VarBuilder {
            store: self.clone(),
            path: String::new(),
            trainable: true,
            init_missing: false,
            init_from: None,
        }
    }

    /// Builds a model and checks the load in one step: the recommended way to load.
    pub fn build<M>(&self, unused: &Unused, f: impl FnOnce(VarBuilder) -> Result<M>) -> Result<M> {
        let m = f(self.root())?;
        self.finish(unused)?;
        Ok(m)
    }

    /// Checks that every parameter was found with its shape and that every source key was used
    /// (unless `unused` allows it); all problems are reported in one error.
    pub fn finish(&self, unused: &Unused) -> Result<()> {
        let g = self.lock()?;
        let Source::Tensors { layers, .. } = &g.source else {
            return Ok(());
        };
        let origin = layers
            .iter()
            .map(|(o, _)| o.as_str())
            .collect::<Vec<_>>()
            .join(" + ");
        let named = |n: &str| match g.source_names.as_ref().and_then(|f| f(n)) {
            Some(s) if s != n => format!("{n} [file: {s}]"),
            _ => n.to_string(),
        };
        let missing: Vec<String> = g
            .missing
            .iter()
            .map(|(n, s)| format!("{} (expected {})", named(n), shown(s)))
            .collect();
        let misshaped: Vec<String> = g
            .misshaped
            .iter()
            .map(|(n, d)| format!("{}: {d}", named(n)))
            .collect();
        let mut unexpected: Vec<String> = vec![];
        for (_, t) in layers {
            for (k, v) in t {
                if !g.used.contains(k) && !unused.allows(k) && !g.index.contains_key(k) {
                    unexpected.push(format!("{} {}", named(k), shown(v.shape())));
                }
            }
        }
        unexpected.sort();
        unexpected.dedup();
        if missing.is_empty() && unexpected.is_empty() && misshaped.is_empty() {
            return Ok(());
        }
        let mut d = format!(
            "the checkpoint does not match the model ({} missing, {} mis-shaped or unusable, {} unexpected):",
            missing.len(),
            misshaped.len(),
            unexpected.len()
        );
        list_block(&mut d, "missing keys", &missing);
        list_block(&mut d, "mis-shaped or unusable keys", &misshaped);
        list_block(
            &mut d,
            "unexpected keys (pass Unused::AllowPrefixes to ignore them)",
            &unexpected,
        );
        Err(Error::file(origin, d))
    }

    /// Every declared parameter, in declaration order.
    pub fn params(&self) -> Result<Vec<ParamInfo>> {
        Ok(self
            .lock()?
            .entries
            .iter()
            .map(|e| e.info.clone())
            .collect())
    }

    /// Total element count of the declared parameters.
    pub fn num_params(&self) -> Result<usize> {
        Ok(self
            .lock()?
            .entries
            .iter()
            .map(|e| e.info.shape.iter().product::<usize>())
            .sum())
    }

    /// The trainable parameters (name, tracked leaf), in declaration order: what an optimizer steps.
    pub fn trainable(&self) -> Result<Vec<(String, Var)>> {
        Ok(self
            .lock()?
            .entries
            .iter()
            .filter(|e| e.info.trainable)
            .map(|e| (e.info.name.clone(), e.var.clone()))
            .collect())
    }

    /// The parameter named `name`.
    pub fn get(&self, name: &str) -> Result<Var> {
        let g = self.lock()?;
        g.index
            .get(name)
            .map(|&i| g.entries[i].var.clone())
            .ok_or_else(|| Error::arg("ParamStore::get", format!("no parameter `{name}`")))
    }

    /// Replaces a parameter's value, keeping its identity; models rebuilt from the store see it.
    pub fn set_value(&self, name: &str, value: Tensor) -> Result<()> {
        let mut g = self.lock()?;
        let i = *g
            .index
            .get(name)
            .ok_or_else(|| Error::arg("ParamStore::set_value", format!("no parameter `{name}`")))?;
        g.entries[i].var.set_value(value)
    }

    /// Writes the selected parameters to a safetensors file under their PyTorch names.
    pub fn save(&self, path: impl AsRef<Path>, which: Selection) -> Result<()> {
        let g = self.lock()?;
        if matches!(g.source, Source::Meta) {
            return Err(Error::arg(
                "ParamStore::save",
                "a meta store holds no values",
            ));
        }
        let sel: Vec<(&str, &Tensor)> = g
            .entries
            .iter()
            .filter(|e| match which {
                Selection::All => true,
                Selection::Trainable => e.info.trainable,
                Selection::Frozen => !e.info.trainable,
            })
            .map(|e| (e.info.name.as_str(), e.var.value()))
            .collect();
        safetensors::save(path, &sel, &BTreeMap::new())
    }
}

impl Inner {
    // The one place every parameter is made; each argument is one of its independent properties.
    #[allow(clippy::too_many_arguments)]
    fn create(
        &mut self,
        name: &str,
        shape: &[usize],
        init: Init,
        trainable: bool,
        init_missing: bool,
        copy_of: Option<Tensor>,
        weight: bool,
    ) -> Result<Var> {
        let (dtype, device) = (self.dtype, self.device.clone());
        // What the value is held in: frozen weights may be f16/bf16.
        let held = match self.frozen_dtype {
            Some(h) if !trainable && weight => h,
            _ => dtype,
        };
        let from_init = |seed: u64| -> Result<Tensor> {
            if let Some(t) = &copy_of {
                // Shares the storage where the type agrees: optimizers copy a shared parameter
                // before writing it.
                return t.to_dtype(held);
            }
            let s = name_seed(seed, name);
            match init {
                Init::Const(c) => Tensor::full(c, shape, dtype, &device),
                Init::Normal { mean, std } => Tensor::randn(s, mean, std, shape, dtype, &device),
                Init::Uniform { lo, hi } => Tensor::rand(s, lo, hi, shape, dtype, &device),
            }
        };
        // Stand-in for a missing or unusable key: allocation-free (the store reports it in finish).
        let placeholder =
            || -> Result<Tensor> { Tensor::zeros(&[], dtype, &device)?.broadcast_to(shape) };
        let mut converted = false;
        let value = match &self.source {
            Source::Meta => placeholder()?,
            Source::Random { seed } => from_init(*seed)?.to_dtype(held)?,
            Source::Tensors { layers, seed } => match layers
                .iter()
                .rev()
                .find_map(|(o, t)| t.get(name).map(|t| (o, t)))
            {
                Some((origin, t)) => {
                    self.used.insert(name.to_string());
                    if t.shape() != shape {
                        self.misshaped.push((
                            name.to_string(),
                            format!(
                                "model expects {}, {origin} has {}",
                                shown(shape),
                                shown(t.shape())
                            ),
                        ));
                        placeholder()?
                    } else if !t.dtype().is_float() {
                        self.misshaped.push((
                            name.to_string(),
                            format!("{origin} stores it as {}, not a float dtype", t.dtype()),
                        ));
                        placeholder()?
                    } else {
                        let v = t.to_dtype(held)?.to_device(&device)?;
                        if v.dtype() != t.dtype() || !v.device().same(t.device()) {
                            converted = true;
                        }
                        v
                    }
                }
                None if init_missing => from_init(*seed)?.to_dtype(held)?,
                None => {
                    self.missing.push((name.to_string(), shape.to_vec()));
                    placeholder()?
                }
            },
        };
        if converted {
            // The file's copy is no longer needed: the parameter holds its own (converted) one.
            if let Source::Tensors { layers, .. } = &mut self.source {
                for (_, t) in layers.iter_mut() {
                    t.remove(name);
                }
            }
        }
        Ok(if trainable {
            Var::param(value)
        } else {
            Var::constant(value)
        })
    }
}

impl VarBuilder {
    /// The child module `name` (a field name or a `Sequential` / `ModuleList` index).
    pub fn pp(&self, name: impl std::fmt::Display) -> VarBuilder {
        let path = if self.path.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.path)
        };
        VarBuilder {
            path,
            ..self.clone()
        }
    }

    /// Parameters under this builder are frozen (untracked constants).
    pub fn frozen(&self) -> VarBuilder {
        VarBuilder {
            trainable: false,
            ..self.clone()
        }
    }

    /// Parameters under this builder are trainable (tracked leaves).
    pub fn trainable(&self) -> VarBuilder {
        VarBuilder {
            trainable: true,
            ..self.clone()
        }
    }

    /// Parameters under this builder that the source does not hold start as copies of the
    /// parameters at the same relative path under `from` (already declared, e.g. the frozen
    /// prior's blocks): trainable clones of pretrained layers (the LGAA "w/o Wrapper" ablation).
    /// Implies [`VarBuilder::init_missing`].
    pub fn init_from(&self, from: &str) -> VarBuilder {
        VarBuilder {
            init_missing: true,
            init_from: Some((self.path.clone(), from.to_string())),
            ..self.clone()
        }
    }

    /// Parameters under this builder are initialised when the source does not hold them (the new
    /// layers of an adapter built over a pretrained checkpoint) instead of being reported missing.
    pub fn init_missing(&self) -> VarBuilder {
        VarBuilder {
            init_missing: true,
            ..self.clone()
        }
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    pub fn is_trainable(&self) -> bool {
        self.trainable
    }

    pub fn store(&self) -> &ParamStore {
        &self.store
    }

    pub fn dtype(&self) -> Result<DType> {
        Ok(self.store.lock()?.dtype)
    }

    /// The parameter `<path>.<name>` of shape `shape`.
    pub fn get(&self, shape: &[usize], name: &str, init: Init) -> Result<Var> {
        self.declare(shape, name, init, false)
    }

    /// A weight matrix or kernel that only matmul/conv read (linear, conv and projection weights):
    /// where frozen, it may be held in f16/bf16 ([`ParamStore::with_frozen_dtype`]).
    pub fn get_weight(&self, shape: &[usize], name: &str, init: Init) -> Result<Var> {
        self.declare(shape, name, init, true)
    }

    fn declare(&self, shape: &[usize], name: &str, init: Init, weight: bool) -> Result<Var> {
        let full = self.pp(name).path;
        let mut g = self.store.lock()?;
        if let Some(&i) = g.index.get(&full) {
            let e = &g.entries[i];
            if e.info.shape != shape {
                return Err(Error::shape(
                    "VarBuilder::get",
                    format!(
                        "`{full}` was declared as {} and is now asked for as {}",
                        shown(&e.info.shape),
                        shown(shape)
                    ),
                ));
            }
            return Ok(e.var.clone());
        }
        let copy_of = match &self.init_from {
            Some((here, from)) => {
                let rel = full
                    .strip_prefix(here.as_str())
                    .unwrap_or(&full)
                    .trim_start_matches('.');
                let src = match (from.is_empty(), rel.is_empty()) {
                    (true, _) => rel.to_string(),
                    (false, true) => from.clone(),
                    (false, false) => format!("{from}.{rel}"),
                };
                let i = *g.index.get(&src).ok_or_else(|| {
                    Error::arg(
                        "VarBuilder::init_from",
                        format!("`{full}` is to start as a copy of `{src}`, which is not declared"),
                    )
                })?;
                let e = &g.entries[i];
                if e.info.shape != shape {
                    return Err(Error::shape(
                        "VarBuilder::init_from",
                        format!(
                            "`{full}` {} cannot copy `{src}` {}",
                            shown(shape),
                            shown(&e.info.shape)
                        ),
                    ));
                }
                Some(e.var.value().clone())
            }
            None => None,
        };
        let var = g.create(
            &full,
            shape,
            init,
            self.trainable,
            self.init_missing,
            copy_of,
            weight,
        )?;
        let i = g.entries.len();
        g.entries.push(Entry {
            info: ParamInfo {
                name: full.clone(),
                shape: shape.to_vec(),
                trainable: self.trainable,
            },
            var: var.clone(),
        });
        g.index.insert(full, i);
        Ok(var)
    }
}

/// Reads every tensor of a checkpoint file, choosing the format by extension: `.safetensors`,
/// or a PyTorch zip (`.pt`, `.pth`, `.ckpt`, `.bin`).
pub fn load_tensors(path: &Path) -> Result<BTreeMap<String, Tensor>> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    match ext.as_str() {
        "safetensors" => Ok(safetensors::load(path)?.tensors),
        "pt" | "pth" | "ckpt" | "bin" => crate::checkpoint::load_torch(path),
        _ => Err(Error::file(
            path.display(),
            "unknown checkpoint format (expected .safetensors, .pt, .pth, .ckpt or .bin)",
        )),
    }
}

/// The tensors of a checkpoint file (name, stored dtype, shape) without reading their data: the
/// safetensors JSON header, or the pickle of a PyTorch zip. Safetensors files list in name order,
/// PyTorch files in file order.
pub fn list_tensors(path: &Path) -> Result<Vec<crate::checkpoint::TensorInfo>> {
    Ok(list_file(path)?.tensors)
}

/// The tensors of a checkpoint file (as [`list_tensors`]) and, for PyTorch pickles, the objects of
/// unknown classes that were skipped.
pub fn list_file(path: &Path) -> Result<crate::checkpoint::Listing> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    match ext.as_str() {
        "safetensors" => Ok(crate::checkpoint::Listing {
            tensors: list_safetensors(path)?,
            ignored: vec![],
        }),
        "pt" | "pth" | "ckpt" | "bin" => crate::checkpoint::list_torch_objects(path),
        _ => Err(Error::file(
            path.display(),
            "unknown checkpoint format (expected .safetensors, .pt, .pth, .ckpt or .bin)",
        )),
    }
}

fn list_safetensors(path: &Path) -> Result<Vec<crate::checkpoint::TensorInfo>> {
    use std::io::Read;
    let shown = path.display().to_string();
    let bad = |d: String| Error::file(&shown, d);
    let io = |e: std::io::Error| Error::Io {
        context: format!("reading {shown}"),
        source: e,
    };
    let mut f = std::fs::File::open(path).map_err(io)?;
    let size = f.metadata().map_err(io)?.len();
    let mut len = [0u8; 8];
    f.read_exact(&mut len)
        .map_err(|_| bad(format!("not a safetensors file: {size} bytes")))?;
    let hlen = u64::from_le_bytes(len);
    if hlen > size.saturating_sub(8) || hlen > 100 << 20 {
        return Err(bad(format!(
            "header length {hlen} exceeds the file size {size}"
        )));
    }
    let mut header = vec![0u8; hlen as usize];
    f.read_exact(&mut header).map_err(io)?;
    let header: serde_json::Value =
        serde_json::from_slice(&header).map_err(|e| bad(format!("header is not JSON: {e}")))?;
    let obj = header
        .as_object()
        .ok_or_else(|| bad("header is not a JSON object".into()))?;
    let mut out = vec![];
    for (name, info) in obj {
        if name == "__metadata__" {
            continue;
        }
        let dtype = info
            .get("dtype")
            .and_then(|d| d.as_str())
            .ok_or_else(|| bad(format!("tensor `{name}`: no dtype")))?;
        let shape: Vec<usize> = info
            .get("shape")
            .and_then(|s| s.as_array())
            .and_then(|a| {
                a.iter()
                    .map(|v| v.as_u64().and_then(|x| usize::try_from(x).ok()))
                    .collect()
            })
            .filter(|s: &Vec<usize>| {
                s.iter()
                    .try_fold(1usize, |n, &d| n.checked_mul(d))
                    .is_some()
            })
            .ok_or_else(|| bad(format!("tensor `{name}`: bad shape")))?;
        // Only the header is read, but its offsets must still lie in the file.
        let data = size.saturating_sub(8 + hlen);
        let in_file = info
            .get("data_offsets")
            .and_then(|o| o.as_array())
            .and_then(|o| Some((o.first()?.as_u64()?, o.get(1)?.as_u64()?, o.len())))
            .is_some_and(|(b, e, n)| n == 2 && b <= e && e <= data);
        if !in_file {
            return Err(bad(format!(
                "tensor `{name}`: data_offsets missing or past the {data} data bytes of the file"
            )));
        }
        out.push(crate::checkpoint::TensorInfo {
            name: name.clone(),
            dtype: dtype.to_ascii_lowercase(),
            shape,
        });
    }
    Ok(out)
}

/// Every tensor renamed `<prefix>.<name>` (the inverse of [`strip_prefix`] with a trailing dot):
/// places a stand-alone UNet or VAE file where a model expects it (e.g. `model.diffusion_model`).
pub fn add_prefix(tensors: BTreeMap<String, Tensor>, prefix: &str) -> BTreeMap<String, Tensor> {
    if prefix.is_empty() {
        return tensors;
    }
    tensors
        .into_iter()
        .map(|(k, v)| (format!("{prefix}.{k}"), v))
        .collect()
}

/// Keeps the tensors whose names start with `prefix`, with the prefix removed
/// (`model.diffusion_model.` of an MVDream checkpoint, `first_stage_model.` for its VAE).
pub fn strip_prefix(tensors: &BTreeMap<String, Tensor>, prefix: &str) -> BTreeMap<String, Tensor> {
    tensors
        .iter()
        .filter_map(|(k, v)| k.strip_prefix(prefix).map(|k| (k.to_string(), v.clone())))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn toy(vb: &VarBuilder) -> Result<(Var, Var, Var)> {
        let a = vb
            .pp("lin")
            .get(&[3, 2], "weight", Init::torch_default(2))?;
        let b = vb.pp("lin").get(&[3], "bias", Init::ZEROS)?;
        let c = vb.pp("norm").frozen().get(&[3], "weight", Init::ONES)?;
        Ok((a, b, c))
    }

    #[test]
    fn random_init_depends_on_name_not_order() {
        let s1 = ParamStore::random(5);
        let r = s1.root();
        let w1 = r
            .pp("x")
            .get(
                &[4, 4],
                "weight",
                Init::Normal {
                    mean: 0.0,
                    std: 1.0,
                },
            )
            .unwrap();
        let v1 = r
            .pp("y")
            .get(
                &[4, 4],
                "weight",
                Init::Normal {
                    mean: 0.0,
                    std: 1.0,
                },
            )
            .unwrap();
        let s2 = ParamStore::random(5);
        let r2 = s2.root();
        let v2 = r2
            .pp("y")
            .get(
                &[4, 4],
                "weight",
                Init::Normal {
                    mean: 0.0,
                    std: 1.0,
                },
            )
            .unwrap();
        let w2 = r2
            .pp("x")
            .get(
                &[4, 4],
                "weight",
                Init::Normal {
                    mean: 0.0,
                    std: 1.0,
                },
            )
            .unwrap();
        assert_eq!(
            w1.value().to_vec::<f32>().unwrap(),
            w2.value().to_vec::<f32>().unwrap()
        );
        assert_eq!(
            v1.value().to_vec::<f32>().unwrap(),
            v2.value().to_vec::<f32>().unwrap()
        );
        assert_ne!(
            w1.value().to_vec::<f32>().unwrap(),
            v1.value().to_vec::<f32>().unwrap()
        );
        let b = (1.0f32 / 2f32.sqrt()) + 1e-6;
        let (a, _, c) = toy(&r).unwrap();
        assert!(a
            .value()
            .to_vec::<f32>()
            .unwrap()
            .iter()
            .all(|x| x.abs() <= b));
        assert!(
            a.is_param() && !c.is_tracked(),
            "trainable → param, frozen → constant"
        );
        // The same name again is the same Var.
        let a2 = r.pp("lin").get(&[3, 2], "weight", Init::ZEROS).unwrap();
        assert_eq!(a.id(), a2.id());
        assert!(r.pp("lin").get(&[2, 3], "weight", Init::ZEROS).is_err());
    }

    #[test]
    fn load_reports_every_problem_in_one_error() {
        let mut t = BTreeMap::new();
        t.insert(
            "lin.weight".to_string(),
            Tensor::zeros(&[2, 3], DType::F32, &Device::Cpu).unwrap(),
        ); // transposed
        t.insert(
            "extra.thing".to_string(),
            Tensor::zeros(&[1], DType::F32, &Device::Cpu).unwrap(),
        );
        t.insert(
            "cond_stage_model.x".to_string(),
            Tensor::zeros(&[1], DType::F32, &Device::Cpu).unwrap(),
        );
        t.insert(
            "norm.weight".to_string(),
            Tensor::zeros(&[3], DType::I64, &Device::Cpu).unwrap(),
        );
        let s = ParamStore::from_tensors(t, "toy.safetensors");
        toy(&s.root()).unwrap();
        let e = s
            .finish(&Unused::AllowPrefixes(vec!["cond_stage_model.".into()]))
            .unwrap_err()
            .to_string();
        for want in [
            "toy.safetensors",
            "lin.bias (expected [3])",
            "lin.weight: model expects [3, 2], toy.safetensors has [2, 3]",
            "norm.weight",
            "i64",
            "extra.thing [1]",
        ] {
            assert!(e.contains(want), "missing `{want}` in:\n{e}");
        }
        assert!(!e.contains("cond_stage_model"), "{e}");
        assert!(
            s.finish(&Unused::Allow).is_err(),
            "missing keys are errors whatever the unused policy"
        );
    }

    #[test]
    fn half_weights_convert_and_round_trip_through_safetensors() {
        let dir = std::env::temp_dir().join(format!("lgaa-params-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let src = ParamStore::random(3);
        let (a, b, c) = toy(&src.root()).unwrap();
        let p = dir.join("all.safetensors");
        src.save(&p, Selection::All).unwrap();
        let mut t = safetensors::load(&p).unwrap().tensors;
        let nw = t["norm.weight"].to_dtype(DType::BF16).unwrap();
        t.insert("norm.weight".into(), nw);
        let s = ParamStore::from_tensors(t, p.display().to_string());
        let (a2, b2, c2) = s.build(&Unused::Deny, |vb| toy(&vb)).unwrap();
        assert_eq!(
            a.value().to_vec::<f32>().unwrap(),
            a2.value().to_vec::<f32>().unwrap()
        );
        assert_eq!(
            b.value().to_vec::<f32>().unwrap(),
            b2.value().to_vec::<f32>().unwrap()
        );
        assert_eq!(c2.value().dtype(), DType::F32);
        assert_eq!(
            c.value().to_vec::<f32>().unwrap(),
            c2.value().to_vec::<f32>().unwrap(),
            "ones are exact in bf16"
        );
        src.save(dir.join("tr.safetensors"), Selection::Trainable)
            .unwrap();
        let tr = safetensors::load(dir.join("tr.safetensors")).unwrap();
        assert_eq!(
            tr.tensors.keys().cloned().collect::<Vec<_>>(),
            vec!["lin.bias".to_string(), "lin.weight".to_string()]
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn meta_store_lists_shapes_without_memory_and_init_missing_fills_new_layers() {
        let s = ParamStore::meta();
        toy(&s.root()).unwrap();
        let v = s.get("lin.weight").unwrap();
        assert_eq!(v.shape(), &[3, 2]);
        assert_eq!(
            v.value().layout().strides(),
            &[0, 0],
            "meta parameters are stride-0 views"
        );
        assert_eq!(s.num_params().unwrap(), 12);
        let mut t = BTreeMap::new();
        t.insert(
            "lin.weight".to_string(),
            Tensor::ones(&[3, 2], DType::F32, &Device::Cpu).unwrap(),
        );
        let s = ParamStore::from_tensors(t, "prior");
        let r = s.root();
        r.pp("lin").get(&[3, 2], "weight", Init::ZEROS).unwrap();
        let zc = r
            .pp("zc")
            .init_missing()
            .get(&[3], "weight", Init::ZEROS)
            .unwrap();
        assert_eq!(zc.value().to_vec::<f32>().unwrap(), vec![0.0; 3]);
        s.finish(&Unused::Deny).unwrap();
        // set_value keeps identity and is seen by a rebuild.
        s.set_value(
            "zc.weight",
            Tensor::ones(&[3], DType::F32, &Device::Cpu).unwrap(),
        )
        .unwrap();
        let zc2 = s.root().pp("zc").get(&[3], "weight", Init::ZEROS).unwrap();
        assert_eq!(zc.id(), zc2.id());
        assert_eq!(zc2.value().to_vec::<f32>().unwrap(), vec![1.0; 3]);
    }
}
