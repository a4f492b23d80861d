//! A 3D asset from a prompt or an image with a trained LGAA checkpoint (docs/architecture.md §7).
//!
//! The model is rebuilt from the checkpoint's run config exactly as `lgaa-train` built it
//! (`lgaa_models::build`: random priors from the run seed for `model.prior_checkpoint` empty or
//! `"random"`, else that file), then the checkpoint's trainable parameters are installed (every
//! missing, mis-shaped or unexpected one is an error). The checkpoint is only read
//! (`lgaa_models::run_checkpoint`). Sampling, guidance and the LGAA step are
//! [`lgaa_models::generate`]'s.
//!
//! Text conditioning: the CLIP BPE tokenizer (77 tokens; longer prompts are truncated with a
//! warning, as open_clip does; the empty prompt is valid and is also the unconditional prompt of
//! classifier-free guidance) and the OpenCLIP text tower's penultimate layer, built at
//! `cond_stage_model.model.*` of the same parameter store as the priors: from the prior
//! checkpoint for real weights (an error names the file when it has no text tower), or, for a
//! run with random priors, random from the run seed as well. Its size: ViT-H/14's for
//! `model.config = "paper"`; for `tiny`, a 2-layer tower as wide as the prior's `context_dim`.
//!
//! Cameras: the four views of the prior on the orbit of [`crate::cameras::orbit`] (elevation 15°,
//! azimuths 0°, 90°, 180°, 270°, G-Objaverse's FoV, z-up), encoded by
//! [`crate::cameras::prior_camera`]; the turntable renders orbit at the same elevation and radius.
//!
//! Output ([`Generator::write`]): `mv_0.png … mv_3.png` (the decoded multi-view images),
//! `splats.ply` (`lgaa_render::SplatAsset`), `turntable/NNN_{colour,albedo,metallic,roughness,
//! normal,alpha}.png` (+ depth/normal EXR, [`crate::output::write_view`]) and `generate.json`
//! (the settings, the LGAA step, the files and `mv_cameras`: each MV image's camera as a
//! G-Objaverse view JSON, which `lgaa mesh --mv` reads).
//!
//! An image condition (a checkpoint over an ImageDream geometry prior, `model.geometry_prior =
//! "imagedream"`; [`crate::conditioning::read_condition_image`] reads it): its CLIP image features
//! (open_clip's resize / centre-crop / normalise, then the image tower's penultimate tokens —
//! `lgaa_clip::ClipImageEncoder`, at `cond_stage_model.model.visual.*` of the prior store, random
//! from the run seed for random priors; zeros for `model.image_encoder = "none"`) feed the prior's
//! Resampler, and the image resized (PIL bicubic) to the views' size is VAE-encoded into the
//! reference frame. The text is the empty prompt (zeros without `model.text_encoder = "clip"`, so
//! no CLIP vocabulary is needed); guidance defaults to 5.0 (the paper's); the unconditional half
//! has zero image features and a zero reference latent. A prompt for an ImageDream checkpoint and
//! an image for an MVDream one are refused with that explanation.
//!
//! IDArb appearance priors get the CLIP embeddings of their domain prompts when the run used
//! `model.text_encoder = "clip"` (zeros otherwise, as in training).

use crate::cameras::{idarb_poses, orbit, prior_cameras};
use crate::conditioning::{image_encoder, image_prompt, require_keys, text_contexts};
use crate::output::{save_rgb, to_render_splats, write_view};
use crate::RunModel;
use lgaa_clip::tokenizer::CONTEXT_LENGTH;
use lgaa_clip::{text_config, ClipTextEncoder};
use lgaa_models::build::install_params;
use lgaa_models::generate::{generate_with, GenerateConfig, Generated, Prompt};
use lgaa_models::run_checkpoint::{self, StoredCheckpoint};
use lgaa_models::{GeometryPrior, LgaaModel, ParamStore, VaeDecoder};
use lgaa_render::{render, SplatAsset};
use lgaa_tensor::{Error, Result};
use std::path::{Path, PathBuf};

/// What the views are conditioned on.
#[derive(Clone, Debug)]
pub enum Condition {
    Prompt(String),
    /// An RGB8 square image (`side`²), read from `path`.
    Image {
        path: PathBuf,
        rgb: Vec<u8>,
        side: usize,
    },
}

/// The sampling and output settings.
#[derive(Clone, Debug)]
pub struct Settings {
    /// DDIM steps; LGAA runs at the step nearest t = 150.
    pub steps: usize,
    /// Classifier-free guidance; `None`: 7.5 for a prompt, 5.0 for an image.
    pub guidance: Option<f64>,
    /// The sampling noise: the same seed gives the same files.
    pub seed: u64,
    /// Turntable views rendered.
    pub turntable: usize,
    /// Turntable image size.
    pub render_size: usize,
}

/// A trained run rebuilt from its checkpoint: the model, the VAE decoder and the text tower.
pub struct Generator {
    /// The checkpoint directory.
    pub dir: PathBuf,
    pub run: RunModel,
    pub store: ParamStore,
    pub model: LgaaModel,
    pub vae: VaeDecoder,
    /// The CLIP text tower (built for a prompt, or for a run with `model.text_encoder = clip`).
    pub text: Option<ClipTextEncoder>,
}

/// The checkpoint directory `checkpoint` names ([`run_checkpoint::resolve`]: itself, or the
/// newest consistent `step-*` of a run), read, with its run config (`config`, a TOML file, in
/// place of the stored one).
pub fn open_checkpoint(
    checkpoint: &Path,
    config: Option<&Path>,
    warn: &mut dyn FnMut(String),
) -> Result<(StoredCheckpoint, RunModel)> {
    let dir = run_checkpoint::resolve(checkpoint, warn)?;
    let ck = StoredCheckpoint::read(&dir)?;
    let run = match config {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| Error::file(p.display(), format!("cannot read: {e}")))?;
            RunModel::from_toml(&text, &p.display().to_string())?
        }
        None => RunModel::from_toml(
            &ck.state.config,
            &format!("{} (state.json config)", dir.display()),
        )?,
    };
    Ok((ck, run))
}

/// A prompt for an ImageDream checkpoint or an image for an MVDream one is refused, saying why.
pub fn check_condition(condition: &Condition, run: &RunModel, dir: &Path) -> Result<()> {
    match (condition, run.lgaa_config()?.geometry_kind) {
        (Condition::Image { path, .. }, GeometryPrior::MvDream) => Err(Error::file(
            path.display(),
            format!(
                "the checkpoint {} was trained over an MVDream (text-conditioned) geometry prior; image conditioning needs an LGAA over an ImageDream prior (train with model.geometry_prior = \"imagedream\") — give a prompt (--prompt)",
                dir.display()
            ),
        )),
        (Condition::Prompt(_), GeometryPrior::ImageDream) => Err(Error::file(
            dir.display(),
            "the checkpoint was trained over an ImageDream (image-conditioned) geometry prior: a prompt cannot condition it; give an image (--image FILE.png)",
        )),
        _ => Ok(()),
    }
}

impl Generator {
    /// Rebuilds the model, the VAE decoder and (with `text`, or for a run with
    /// `model.text_encoder = clip`) the text encoder of a checkpoint (see the module docs).
    pub fn load(
        ck: &StoredCheckpoint,
        run: RunModel,
        text: bool,
        log: &mut dyn FnMut(String),
    ) -> Result<Generator> {
        let model_cfg = run.lgaa_config()?;
        let text = text || run.model.text_encoder == "clip";
        if text {
            require_keys(
                &run.model,
                lgaa_clip::LDM_PREFIX,
                "text encoder (where ldm checkpoints of SD-2.x/MVDream keep OpenCLIP's text tower)",
            )?;
        }
        let store = run.prior_store(log)?;
        let model = LgaaModel::new(&model_cfg, &store)?;
        let model = install_params(&model, &store, &ck.params, &ck.dir, "the checkpoint", true)?;
        let frozen = store.root().frozen();
        let vae = VaeDecoder::new(&model_cfg.vae, &frozen.pp(lgaa_models::vae::LDM_PREFIX))?;
        let text = if text {
            let tcfg = text_config(&run.model.config, model_cfg.prior.context_dim)?;
            let vocab =
                lgaa_clip::vocab::vocab_or_fetch(&lgaa_weights::default_weights_dir(), &mut |m| {
                    log(m.to_string())
                })?;
            Some(ClipTextEncoder::build(&frozen, &tcfg, &vocab)?)
        } else {
            None
        };
        Ok(Generator {
            dir: ck.dir.clone(),
            run,
            store,
            model,
            vae,
            text,
        })
    }

    /// The sampling settings of a run of [`Generator::generate`].
    pub fn config(&self, condition: &Condition, settings: &Settings) -> GenerateConfig {
        let base = match condition {
            Condition::Image { .. } => GenerateConfig::image(settings.seed),
            Condition::Prompt(_) => GenerateConfig::text(settings.seed),
        };
        GenerateConfig {
            steps: settings.steps,
            guidance: settings.guidance.unwrap_or(base.guidance),
            // Checked when the run's model was built.
            prediction: self.run.model.prediction().unwrap_or(base.prediction),
            ..base
        }
    }

    /// Samples the views and runs LGAA once (see the module docs); `on_step(done, total)` after
    /// each DDIM step, `log` for warnings (a truncated prompt).
    pub fn generate(
        &self,
        condition: &Condition,
        gcfg: &GenerateConfig,
        log: &mut dyn FnMut(String),
        on_step: &mut dyn FnMut(usize, usize),
    ) -> Result<Generated> {
        let prompt = match condition {
            Condition::Prompt(p) => p.as_str(),
            // ImageDream is conditioned by the image; its text is the empty prompt.
            Condition::Image { .. } => "",
        };
        if let Some(t) = &self.text {
            if t.tokenizer.tokenize(prompt).truncated {
                log(format!(
                    "warning: the prompt is longer than CLIP's {CONTEXT_LENGTH} tokens and was truncated"
                ));
            }
        }
        let mc = &self.model.config;
        let image = match condition {
            Condition::Image { rgb, side, .. } => {
                if self.run.model.image_encoder_on()? {
                    require_keys(
                        &self.run.model,
                        lgaa_clip::VISION_PREFIX,
                        "CLIP image tower",
                    )?;
                }
                let encoder = image_encoder(&self.run.model, mc, &self.store)?;
                Some(image_prompt(&self.model, encoder.as_ref(), rgb, *side)?)
            }
            Condition::Prompt(_) => None,
        };
        // Every frozen weight the sampler uses must come from the prior checkpoint (no-op for
        // random priors).
        self.run.model.check_prior_store(&self.store)?;
        let cams = orbit(mc.num_views, mc.image_size)?;
        let cameras = prior_cameras(&cams)?;
        let (context, uncond, domain_context) =
            text_contexts(self.text.as_ref(), &self.run.model, mc, prompt)?;
        let p = Prompt {
            context,
            uncond_context: Some(uncond),
            image,
            domain_context,
            // The poses of the orbit's real centres, as training uses the views'.
            poses: Some(idarb_poses(&cams)?),
        };
        generate_with(&self.model, &self.vae, &p, &cameras, gcfg, on_step)
    }

    /// Writes the asset into `out` (see the module docs); returns the files.
    pub fn write(
        &self,
        out: &Path,
        condition: &Condition,
        settings: &Settings,
        gcfg: &GenerateConfig,
        g: &Generated,
    ) -> Result<Vec<PathBuf>> {
        let turntable = out.join("turntable");
        std::fs::create_dir_all(&turntable).map_err(|e| Error::Io {
            context: format!("creating {}", turntable.display()),
            source: e,
        })?;
        let mc = &self.model.config;
        let mut files = vec![];
        let (v, s) = (mc.num_views, mc.image_size);
        let images = g.images.to_vec::<f32>()?;
        for k in 0..v {
            let p = out.join(format!("mv_{k}.png"));
            save_rgb(&p, &images[k * 3 * s * s..(k + 1) * 3 * s * s], s, s)?;
            files.push(p);
        }
        let splats = to_render_splats(&g.splats)?;
        let ply = out.join("splats.ply");
        SplatAsset::from_splats(&splats).and_then(|a| a.write_ply(&ply))?;
        files.push(ply);
        for (k, cam) in orbit(settings.turntable, settings.render_size)?
            .iter()
            .enumerate()
        {
            let img = render(&splats, std::slice::from_ref(cam))
                .pop()
                .ok_or_else(|| Error::arg("lgaa generate", "the renderer returned no image"))?;
            files.extend(write_view(&turntable, k, cam, &img)?);
        }
        let (prompt, image) = match condition {
            Condition::Prompt(p) => (p.clone(), None),
            Condition::Image { path, .. } => (String::new(), Some(path.display().to_string())),
        };
        // The MV images' cameras, so that `lgaa mesh --mv` can refine textures against them.
        let mv_cameras: Vec<serde_json::Value> = orbit(v, s)?
            .iter()
            .map(|c| c.to_gobjaverse_value())
            .collect();
        let summary = serde_json::json!({
            "checkpoint": self.dir.display().to_string(),
            "mv_cameras": mv_cameras,
            "prompt": prompt,
            "image": image,
            "steps": gcfg.steps,
            "guidance": gcfg.guidance,
            "seed": gcfg.seed,
            "lgaa_step": g.lgaa_step,
            "lgaa_timestep": g.lgaa_t,
            "num_splats": g.splats.num_splats(),
            "files": files.iter().map(|f| f.strip_prefix(out).unwrap_or(f).display().to_string()).collect::<Vec<_>>(),
        });
        let p = out.join("generate.json");
        std::fs::write(
            &p,
            serde_json::to_string_pretty(&summary).unwrap_or_default(),
        )
        .map_err(|e| Error::Io {
            context: format!("writing {}", p.display()),
            source: e,
        })?;
        files.push(p);
        Ok(files)
    }
}

/// The whole pipeline: open the checkpoint, check the condition fits its prior, rebuild the
/// model, sample, write the asset into `out`. `log` gets progress messages and warnings,
/// `on_step(done, total)` the DDIM steps. Returns the files written.
pub fn run(
    checkpoint: &Path,
    config: Option<&Path>,
    condition: &Condition,
    settings: &Settings,
    out: &Path,
    log: &mut dyn FnMut(String),
    on_step: &mut dyn FnMut(usize, usize),
) -> Result<Vec<PathBuf>> {
    let (ck, run) = open_checkpoint(checkpoint, config, log)?;
    check_condition(condition, &run, &ck.dir)?;
    let text = matches!(condition, Condition::Prompt(_));
    let g = Generator::load(&ck, run, text, log)?;
    let gcfg = g.config(condition, settings);
    let mc = &g.model.config;
    log(format!(
        "{} ({} views at {}², model.config = {}, {} + {}), {} DDIM steps, guidance {}, seed {}",
        g.dir.display(),
        mc.num_views,
        mc.image_size,
        g.run.model.config,
        mc.geometry_kind.name(),
        if mc.appearance_prior {
            mc.appearance_kind.name()
        } else {
            "no appearance prior"
        },
        gcfg.steps,
        gcfg.guidance,
        gcfg.seed
    ));
    let generated = g.generate(condition, &gcfg, log, on_step)?;
    g.write(out, condition, settings, &gcfg, &generated)
}
