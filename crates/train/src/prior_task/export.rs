//! The end of a prior run: the whole prior set as `prior.safetensors` (ldm names, f32 or
//! `prior.export_dtype`), written atomically, and `prior.json` beside it (the config, the command
//! line, the step, what was rescaled). For the
//! autoencoder, first the exact rescaling that gives the training views' diffusion latents unit
//! standard deviation (`prior.unit_latents`).

use super::*;

/// What [`export_prior_set`] did.
#[derive(Clone, Debug)]
pub struct ExportReport {
    pub path: std::path::PathBuf,
    pub tensors: usize,
    /// The factor the latents were multiplied by (`prior.unit_latents`), and their standard
    /// deviation before.
    pub latent_rescale: Option<(f64, f64)>,
}

fn io(ctx: String) -> impl FnOnce(std::io::Error) -> Error {
    move |source| Error::Io {
        context: ctx,
        source,
    }
}

impl PriorTask {
    /// The standard deviation of the diffusion latents `0.18215·μ` of every training object's
    /// input views.
    pub fn latent_std(&mut self) -> Result<f64> {
        let (mut sum, mut sq, mut n) = (0.0f64, 0.0f64, 0usize);
        for i in 0..self.train_ids {
            let s = self.dataset.sample(0, i)?;
            let x = s.tensor(Buffer::Input)?.affine(2.0, -1.0)?;
            let z = no_grad(|| self.nets.encoder.encode_latents(&Var::constant(x)))?.into_value();
            for v in z.to_vec_f64()? {
                sum += v;
                sq += v * v;
                n += 1;
            }
        }
        let mean = sum / n.max(1) as f64;
        Ok((sq / n.max(1) as f64 - mean * mean).max(0.0).sqrt())
    }

    /// Multiplies the encoder's posterior by `s` (mean rows of `quant_conv` scaled, log-variance
    /// bias shifted by `2·ln s`) and divides the decoder's input by it (`post_quant_conv`'s input
    /// columns): decoding an encoded image is unchanged, its latents are `s` times larger.
    pub fn rescale_latents(&mut self, s: f64) -> Result<()> {
        if !(s.is_finite() && s > 0.0) {
            return Err(Error::arg(
                "rescale_latents",
                format!("factor {s}: expected a positive number"),
            ));
        }
        let z = self.sizes.vae.z_channels;
        let name = |n: &str| format!("{VAE_PREFIX}.{n}");
        let get = |n: &str| -> Result<(Vec<f64>, Vec<usize>)> {
            let t = self.store.get(&name(n))?.value().clone();
            Ok((t.to_vec_f64()?, t.shape().to_vec()))
        };
        let put = |n: &str, v: Vec<f64>, shape: &[usize]| -> Result<()> {
            let t = Tensor::from_vec(v.into_iter().map(|x| x as f32).collect::<Vec<f32>>(), shape)?;
            self.store.set_value(&name(n), t)
        };
        // quant_conv: [2z, 2z, 1, 1] (out, in); bias [2z].
        let (mut w, ws) = get("quant_conv.weight")?;
        let cin = ws[1];
        for o in 0..z {
            for i in 0..cin {
                w[o * cin + i] *= s;
            }
        }
        put("quant_conv.weight", w, &ws)?;
        let (mut b, bs) = get("quant_conv.bias")?;
        for (o, x) in b.iter_mut().enumerate() {
            if o < z {
                *x *= s;
            } else {
                *x += 2.0 * s.ln();
            }
        }
        put("quant_conv.bias", b, &bs)?;
        // post_quant_conv: [z, z, 1, 1]; its input is the latent.
        let (mut w, ws) = get("post_quant_conv.weight")?;
        for o in 0..ws[0] {
            for i in 0..ws[1] {
                w[o * ws[1] + i] /= s;
            }
        }
        put("post_quant_conv.weight", w, &ws)?;
        self.rebuild()?;
        self.latents.clear();
        Ok(())
    }
}

/// Every tensor of the prior set of `model_config` at `resolution` (name and shape, declaration
/// order): what a `prior.safetensors` written by a run with that config holds.
pub fn prior_set_layout(
    model_config: &str,
    resolution: usize,
) -> Result<Vec<lgaa_models::params::ParamInfo>> {
    let store = ParamStore::meta();
    let sizes = prior_sizes(model_config, resolution)?;
    build_prior_set(&store, &sizes, PriorKind::Vae, false, model_config)?;
    store.params()
}

/// Writes the prior set of `task` into `out_dir` (see the module docs); `config_text` is the
/// run's effective config, `command` the command line that ran it and `step` its last optimizer
/// step.
pub fn export_prior_set(
    task: &mut PriorTask,
    out_dir: &Path,
    config_text: &str,
    command: &[String],
    step: u64,
    log: &mut dyn FnMut(String),
) -> Result<ExportReport> {
    let mut latent_rescale = None;
    if task.kind == PriorKind::Vae && task.cfg.prior.unit_latents {
        let std = task.latent_std()?;
        let s = 1.0 / std;
        task.rescale_latents(s)?;
        log(format!(
            "latents: standard deviation {std:.4} over the training views, rescaled by {s:.4} to 1"
        ));
        latent_rescale = Some((s, std));
    }
    std::fs::create_dir_all(out_dir).map_err(io(format!("creating {}", out_dir.display())))?;
    let path = out_dir.join("prior.safetensors");
    let tmp = out_dir.join(".prior.safetensors.partial");
    // Validated with the config.
    let dtype =
        crate::config_prior::export_dtype(&task.cfg.prior.export_dtype).unwrap_or(DType::F32);
    let values: Vec<(String, Tensor)> = task
        .store
        .params()?
        .into_iter()
        .map(|p| {
            let v = task.store.get(&p.name)?.value().to_dtype(dtype)?;
            Ok((p.name, v))
        })
        .collect::<Result<_>>()?;
    let refs: Vec<(&str, &Tensor)> = values.iter().map(|(n, t)| (n.as_str(), t)).collect();
    lgaa_tensor::safetensors::save(&tmp, &refs, &Default::default())?;
    std::fs::rename(&tmp, &path).map_err(io(format!(
        "renaming {} to {}",
        tmp.display(),
        path.display()
    )))?;
    let tensors = task.store.params()?.len();
    let record = serde_json::json!({
        "started_from": started_from(task.cfg.prior_file()),
        "trained": task.kind.name(),
        "text_tower": if task.cfg.prior.train_text_tower { "trained" } else { "frozen" },
        "prefix": task.kind.prefix(),
        "step": step,
        "tensors": tensors,
        "latent_rescale": latent_rescale.map(|(s, std)| serde_json::json!({"factor": s, "std_before": std})),
        "dtype": task.cfg.prior.export_dtype,
        "version": crate::VERSION,
        "command": command,
        "config": config_text,
    });
    let jpath = out_dir.join("prior.json");
    let jtmp = out_dir.join(".prior.json.partial");
    std::fs::write(&jtmp, serde_json::to_vec_pretty(&record).expect("JSON"))
        .map_err(io(format!("writing {}", jtmp.display())))?;
    std::fs::rename(&jtmp, &jpath).map_err(io(format!("renaming {}", jtmp.display())))?;
    log(format!(
        "prior set: {tensors} tensors in {} ({} trained)",
        path.display(),
        task.kind.name()
    ));
    Ok(ExportReport {
        path,
        tensors,
        latent_rescale,
    })
}

/// The starting set of a run, with its own record when it is a prior run's export (a
/// `prior.safetensors` with its `prior.json`): the chain of runs that made a set, each with its
/// command and config. `null` for random priors.
fn started_from(file: Option<&Path>) -> serde_json::Value {
    let Some(p) = file else {
        return serde_json::Value::Null;
    };
    let record = (p.file_name() == Some("prior.safetensors".as_ref()))
        .then(|| p.with_file_name("prior.json"))
        .and_then(|j| std::fs::read(j).ok())
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok());
    serde_json::json!({ "file": p.display().to_string(), "record": record })
}

/// Checks a written prior set `dir/prior.safetensors` against its record `dir/prior.json`: the
/// recorded config (parsed and validated as a run would) declares exactly the file's tensors,
/// with their shapes, in the recorded type. Returns the record.
pub fn check_prior_set(dir: &Path) -> Result<serde_json::Value> {
    let jpath = dir.join("prior.json");
    let shown = jpath.display().to_string();
    let bytes = std::fs::read(&jpath).map_err(io(format!("reading {shown}")))?;
    let record: serde_json::Value = serde_json::from_slice(&bytes)
        .map_err(|e| Error::file(&shown, format!("not JSON: {e}")))?;
    let text = record["config"]
        .as_str()
        .ok_or_else(|| Error::file(&shown, "no `config` (the run's TOML) in the record"))?;
    let (cfg, _) = crate::config::from_toml::<PriorConfig>(text, &shown, &[])?;
    crate::config_prior::validate(&cfg, &shown)?;
    let d = record["dtype"].as_str().unwrap_or("f32");
    let want = crate::config_prior::export_dtype(d)
        .ok_or_else(|| Error::file(&shown, format!("`dtype` = `{d}`: expected f32 or f16")))?;
    let layout = prior_set_layout(&cfg.model.config, cfg.data.resolution)?;
    let spath = dir.join("prior.safetensors");
    let file = lgaa_tensor::safetensors::load(&spath)?.tensors;
    let sshown = spath.display().to_string();
    let mut problems = Vec::new();
    for p in &layout {
        match file.get(&p.name) {
            None => problems.push(format!("`{}` {:?} missing", p.name, p.shape)),
            Some(t) if t.shape() != p.shape.as_slice() => problems.push(format!(
                "`{}`: shape {:?}, the config declares {:?}",
                p.name,
                t.shape(),
                p.shape
            )),
            Some(t) if t.dtype() != want => problems.push(format!(
                "`{}`: {}, the record says {want}",
                p.name,
                t.dtype()
            )),
            _ => {}
        }
    }
    let declared: std::collections::HashSet<&str> =
        layout.iter().map(|p| p.name.as_str()).collect();
    problems.extend(
        file.keys()
            .filter(|k| !declared.contains(k.as_str()))
            .map(|k| format!("`{k}` not declared by the recorded config")),
    );
    if !problems.is_empty() {
        return Err(Error::file(
            sshown,
            format!(
                "does not match the config recorded in {shown}: {}",
                problems.join("; ")
            ),
        ));
    }
    Ok(record)
}
