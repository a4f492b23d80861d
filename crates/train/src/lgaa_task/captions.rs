//! The text conditioning of training: every caption's CLIP context, computed once and cached next to
//! the dataset index, and IDArb's domain contexts.

use super::*;

/// IDArb's domain contexts `[3, L, D]` from the text contexts of its prompts.
pub fn domain_contexts(contexts: &HashMap<String, Tensor>) -> Result<Tensor> {
    let rows: Vec<&Tensor> = IDARB_DOMAIN_PROMPTS
        .iter()
        .map(|p| {
            contexts.get(*p).ok_or_else(|| {
                Error::arg(
                    "lgaa-train",
                    format!("no embedding of the IDArb prompt `{p}`"),
                )
            })
        })
        .collect::<Result<_>>()?;
    Tensor::cat(&rows, 0)
}

/// The text context of every caption of `dataset` (and of the empty prompt and IDArb's domain
/// prompts), through the CLIP text
/// tower stored with the priors; computed once and kept in the embedding cache next to the index
/// (keyed by the tower's identity: the prior checkpoint's path and size, or the random seed).
pub(super) fn caption_embeddings(
    cfg: &TrainConfig,
    model_cfg: &LgaaConfig,
    store: &ParamStore,
    dataset: &Dataset,
    log: &mut dyn FnMut(String),
) -> Result<HashMap<String, Tensor>> {
    text_contexts(
        &TowerIdentity {
            model_config: &cfg.model.config,
            prior_file: cfg.model.prior_file(),
            seed: cfg.run.seed,
        },
        model_cfg.prior.context_dim,
        store,
        dataset,
        &[],
        log,
    )
}

/// Which text tower a run holds: its size (`model.config`), and where its weights come from (the
/// prior file, or random from the run's seed) — what the embedding cache is keyed by.
pub struct TowerIdentity<'a> {
    pub model_config: &'a str,
    pub prior_file: Option<&'a Path>,
    pub seed: u64,
}

/// The text context of every caption of `dataset`, of the empty prompt, of IDArb's domain prompts
/// and of `extra` texts, through the CLIP text tower of `store` (`context_dim` wide), with the
/// embedding cache next to the dataset index.
pub fn text_contexts(
    tower: &TowerIdentity<'_>,
    context_dim: usize,
    store: &ParamStore,
    dataset: &Dataset,
    extra: &[String],
    log: &mut dyn FnMut(String),
) -> Result<HashMap<String, Tensor>> {
    let tcfg = lgaa_clip::text_config(tower.model_config, context_dim)?;
    let vocab = lgaa_clip::vocab::vocab_or_fetch(&lgaa_weights::default_weights_dir(), &mut |m| {
        log(m.to_string())
    })?;
    let encoder = lgaa_clip::ClipTextEncoder::build(&store.root().frozen(), &tcfg, &vocab)?;
    // The tower's weights as held: f32 keeps the identity of caches written before prior_dtype.
    let held = match store.frozen_dtype()? {
        DType::F32 => String::new(),
        d => format!(":{d}"),
    };
    let identity = match tower.prior_file {
        None => format!("random-seed{}-{:?}{held}", tower.seed, tcfg),
        // The weights' content, not their path: a file replaced in place gets new embeddings,
        // the same file moved keeps its cache.
        Some(p) => format!("{}:{:?}{held}", lgaa_clip::cache::file_digest(p)?, tcfg),
    };
    let index = dataset
        .config
        .index
        .clone()
        .unwrap_or_else(|| dataset.config.root.join("index.json"));
    let mut cache = lgaa_clip::EmbeddingCache::open(
        lgaa_clip::EmbeddingCache::path_next_to(&index),
        &identity,
    )?;
    let mut texts: Vec<String> = dataset
        .ids()
        .iter()
        .filter_map(|id| dataset.caption(id).map(str::to_string))
        .collect();
    texts.push(String::new());
    texts.extend(extra.iter().cloned());
    texts.extend(IDARB_DOMAIN_PROMPTS.iter().map(|p| p.to_string()));
    texts.sort();
    texts.dedup();
    let before = cache.len();
    const BATCH: usize = 32;
    let mut out = HashMap::new();
    let mut bar = crate::Progress::new("captions", texts.len() as u64);
    for chunk in texts.chunks(BATCH) {
        let refs: Vec<&str> = chunk.iter().map(String::as_str).collect();
        let embs = cache.get_or_compute(&refs, |missing| encoder.encode_batch(missing))?;
        for (t, e) in chunk.iter().zip(embs) {
            let s = e.shape().to_vec();
            out.insert(t.clone(), e.reshape(&[1, s[0], s[1]])?);
        }
        bar.inc(chunk.len() as u64, "");
    }
    bar.finish("");
    cache.save()?;
    log(format!(
        "caption embeddings: {} texts, {} computed, {} from {}",
        texts.len(),
        cache.len().saturating_sub(before),
        texts.len() - cache.len().saturating_sub(before),
        cache.path().display()
    ));
    Ok(out)
}
