//! `lgaa generate`: a 3D asset from a prompt with a trained LGAA checkpoint (docs/architecture.md §7).
//!
//! The model is rebuilt from the checkpoint's run config exactly as `lgaa-train` built it
//! (`lgaa_train::lgaa_task::{model_config, prior_store}`: random priors from the run seed for
//! `model.prior_checkpoint` empty or `"random"`, else that file), then the checkpoint's trainable parameters
//! are installed (every missing, mis-shaped or unexpected one is an error). Sampling, guidance
//! and the LGAA step are [`lgaa_models::generate`]'s.
//!
//! Text conditioning: the CLIP BPE tokenizer (77 tokens; longer prompts are truncated with a
//! warning, as open_clip does; the empty prompt is valid and is also the unconditional prompt of
//! classifier-free guidance) and the OpenCLIP text tower's penultimate layer, built at
//! `cond_stage_model.model.*` of the same parameter store as the priors: from the prior
//! checkpoint for real weights (an error names the file when it has no text tower), or, for a
//! run with random priors, random from the run seed as well. Its size: ViT-H/14's for
//! `model.config = "paper"`; for `tiny`, a 2-layer tower as wide as the prior's `context_dim`.
//!
//! Cameras: the four views of the prior on an orbit at elevation 15°, azimuths 0°, 90°, 180°,
//! 270°, FoV 0.6911 rad (G-Objaverse's), z-up, encoded by `lgaa_train::lgaa_task::prior_camera`;
//! the turntable renders orbit at the same elevation at radius 2.
//!
//! Output in `--out`: `mv_0.png … mv_3.png` (the decoded multi-view images), `splats.ply`
//! (`lgaa_render::SplatAsset`), `turntable/NNN_{colour,albedo,metallic,roughness,normal,alpha}.png`
//! (+ depth/normal EXR, as `lgaa render` writes them) and `generate.json` (the settings, the
//! LGAA step and the files).
//!
//! `--image FILE.png` (a checkpoint over an ImageDream geometry prior, `model.geometry_prior =
//! "imagedream"`): the image is read and checked (8-bit RGB or RGBA composited over white,
//! square); its CLIP image features (open_clip's resize / centre-crop / normalise, then the
//! image tower's penultimate tokens — `lgaa_clip::ClipImageEncoder`, at
//! `cond_stage_model.model.visual.*` of the prior store, random from the run seed for random
//! priors; zeros for `model.image_encoder = "none"`) feed the prior's Resampler, and the image
//! resized (PIL bicubic) to the views' size is VAE-encoded into the reference frame. The text is
//! the empty prompt (zeros without `model.text_encoder = "clip"`, so no CLIP vocabulary is
//! needed); guidance defaults to 5.0 (the paper's); the unconditional half has zero image
//! features and a zero reference latent. A prompt for an ImageDream checkpoint and an image for
//! an MVDream one are refused with that explanation.
//!
//! IDArb appearance priors get the CLIP embeddings of their domain prompts when the run used
//! `model.text_encoder = "clip"` (zeros otherwise, as in training).

use crate::render_cmd::write_view;
use lgaa_clip::tokenizer::CONTEXT_LENGTH;
use lgaa_clip::{text_config, ClipTextEncoder};
use lgaa_models::generate::{generate_with, GenerateConfig, ImagePrompt, Prompt, TextEncoder};
use lgaa_models::lgaa::IDARB_DOMAIN_PROMPTS;
use lgaa_models::{AppearancePrior, GeometryPrior, LgaaModel, ParamStore, VaeDecoder};
use lgaa_render::{render, Camera, SplatAsset};
use lgaa_tensor::Tensor;
use lgaa_train::config_lgaa::TrainConfig;
use std::path::{Path, PathBuf};

pub const USAGE: &str =
    "usage: lgaa generate --checkpoint DIR (--prompt TEXT | --image FILE.png) --out DIR
                     [--steps 50] [--guidance 7.5] [--seed 0] [--config FILE.toml]
                     [--turntable 8] [--render-size 256]

  --checkpoint DIR   an lgaa-train checkpoint (runs/NAME/checkpoints/step-NNNNNNNN), or a run or
                     checkpoints directory (its newest checkpoint is used)
  --prompt TEXT      the text condition (CLIP, 77 tokens; longer prompts are truncated)
  --image FILE.png   an image condition (a checkpoint over an ImageDream prior)
  --out DIR          created if missing: mv_0..3.png, splats.ply, turntable/, generate.json
  --steps N          DDIM steps (default 50); LGAA runs at the step nearest t = 150
  --guidance G       classifier-free guidance scale (default 7.5 for text, 5.0 for an image)
  --seed S           the sampling noise (default 0); the same seed gives the same files
  --config FILE      use this run config instead of the one stored in the checkpoint
  --turntable N      turntable views rendered (default 8)
  --render-size PX   turntable image size (default 256)

The CLIP vocabulary comes from `lgaa weights clip-vocab`. --prompt needs a checkpoint over an
MVDream prior (model.geometry_prior = \"mvdream\"), --image one over ImageDream (\"imagedream\").
";

/// The parsed command line.
#[derive(Debug)]
pub struct Args {
    pub checkpoint: PathBuf,
    pub condition: Condition,
    pub out: PathBuf,
    pub steps: usize,
    pub guidance: Option<f64>,
    pub seed: u64,
    pub config: Option<PathBuf>,
    pub turntable: usize,
    pub render_size: usize,
}

#[derive(Debug)]
pub enum Condition {
    Prompt(String),
    Image(PathBuf),
}

fn number<T: std::str::FromStr>(flag: &str, v: Option<&String>) -> Result<T, String> {
    let v = v.ok_or_else(|| format!("{flag} needs a value"))?;
    v.parse()
        .map_err(|_| format!("{flag}: `{v}` is not a valid number"))
}

pub fn parse(args: &[String]) -> Result<Args, String> {
    let (mut checkpoint, mut prompt, mut image, mut out, mut config) =
        (None, None, None, None, None);
    let (mut steps, mut guidance, mut seed) = (50usize, None::<f64>, 0u64);
    let (mut turntable, mut render_size) = (8usize, 256usize);
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut path = |what: &str| {
            it.next()
                .map(PathBuf::from)
                .ok_or_else(|| format!("{a} needs {what}"))
        };
        match a.as_str() {
            "--checkpoint" => checkpoint = Some(path("a directory")?),
            "--image" => image = Some(path("a PNG file")?),
            "--out" => out = Some(path("a directory")?),
            "--config" => config = Some(path("a TOML file")?),
            "--prompt" => prompt = Some(it.next().ok_or("--prompt needs a text")?.clone()),
            "--steps" => steps = number("--steps", it.next())?,
            "--guidance" => guidance = Some(number("--guidance", it.next())?),
            "--seed" => seed = number("--seed", it.next())?,
            "--turntable" => turntable = number("--turntable", it.next())?,
            "--render-size" => render_size = number("--render-size", it.next())?,
            "-h" | "--help" => return Err(USAGE.to_string()),
            other => return Err(format!("unknown option `{other}`\n\n{USAGE}")),
        }
    }
    let checkpoint = checkpoint.ok_or_else(|| format!("--checkpoint is required\n\n{USAGE}"))?;
    let out = out.ok_or_else(|| format!("--out is required\n\n{USAGE}"))?;
    let condition = match (prompt, image) {
        (Some(_), Some(_)) => return Err("give either --prompt or --image, not both".into()),
        (None, None) => return Err(format!("one of --prompt or --image is required\n\n{USAGE}")),
        (Some(p), None) => Condition::Prompt(p),
        (None, Some(i)) => Condition::Image(i),
    };
    if !(1..=1000).contains(&steps) {
        return Err(format!(
            "--steps {steps}: expected 1 to 1000 (the schedule's training steps)"
        ));
    }
    if let Some(g) = guidance.filter(|g| !g.is_finite()) {
        return Err(format!("--guidance {g}: expected a finite number"));
    }
    if turntable == 0 {
        return Err("--turntable needs at least 1 view".into());
    }
    if !(1..=8192).contains(&render_size) {
        return Err(format!(
            "--render-size {render_size}: expected 1 to 8192 pixels"
        ));
    }
    Ok(Args {
        checkpoint,
        condition,
        out,
        steps,
        guidance,
        seed,
        config,
        turntable,
        render_size,
    })
}

/// The checkpoint directory `path` names: itself when it holds `params.safetensors`, else the
/// newest `step-*` under it or under its `checkpoints/`.
pub fn resolve_checkpoint(path: &Path) -> Result<PathBuf, String> {
    if !path.is_dir() {
        return Err(format!(
            "--checkpoint {}: no such directory",
            path.display()
        ));
    }
    if path.join("params.safetensors").is_file() {
        return Ok(path.to_path_buf());
    }
    for root in [path.to_path_buf(), path.join("checkpoints")] {
        let list = lgaa_train::CheckpointStore::new(&root, 1)
            .list()
            .map_err(|e| e.to_string())?;
        // The newest checkpoint that loads and is consistent, as `lgaa-train --resume auto` picks.
        for (_, dir) in list.iter().rev() {
            match lgaa_train::CheckpointStore::load(dir) {
                Ok(_) => return Ok(dir.clone()),
                Err(e) => eprintln!("lgaa generate: skipping {}: {e}", dir.display()),
            }
        }
    }
    Err(format!(
        "--checkpoint {}: not an lgaa-train checkpoint (no params.safetensors, no step-* directories here or in checkpoints/)",
        path.display()
    ))
}

/// Reads a conditioning image: an 8-bit RGB or RGBA PNG (RGBA is composited over white, as
/// ImageDream's inputs are), square. Returns the RGB8 pixels and the side.
pub fn read_condition_image(path: &Path) -> Result<(Vec<u8>, usize), String> {
    let shown = path.display();
    let img = image::open(path).map_err(|e| format!("--image {shown}: {e}"))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let rgb: Vec<u8> = match img {
        image::DynamicImage::ImageRgb8(i) => i.into_raw(),
        image::DynamicImage::ImageRgba8(i) => i
            .into_raw()
            .chunks_exact(4)
            .flat_map(|p| {
                let a = p[3] as u32;
                // a·c + (255 − a)·255, rounded, over 255.
                [0, 1, 2].map(|c| ((a * p[c] as u32 + (255 - a) * 255 + 127) / 255) as u8)
            })
            .collect(),
        other => {
            return Err(format!(
                "--image {shown}: {:?} pixels: expected an 8-bit RGB or RGBA image",
                other.color()
            ))
        }
    };
    if w != h {
        return Err(format!(
            "--image {shown} is {w}×{h}: expected a square image with the object centred (crop or pad it)"
        ));
    }
    Ok((rgb, w))
}

/// Everything `generate` needs, rebuilt from a checkpoint.
pub struct Loaded {
    pub dir: PathBuf,
    pub cfg: TrainConfig,
    pub store: ParamStore,
    pub model: LgaaModel,
    pub vae: VaeDecoder,
    /// The CLIP text tower (built for a prompt, or for a run with `model.text_encoder = clip`).
    pub text: Option<ClipTextEncoder>,
}

/// The checkpoint directory and its run config (`config` overrides the stored one).
pub fn load_config(
    checkpoint: &Path,
    config: Option<&Path>,
) -> Result<(PathBuf, lgaa_train::Checkpoint, TrainConfig), String> {
    let dir = resolve_checkpoint(checkpoint)?;
    let ck = lgaa_train::CheckpointStore::load(&dir).map_err(|e| e.to_string())?;
    let (text, source) = match config {
        Some(p) => (
            std::fs::read_to_string(p).map_err(|e| format!("--config {}: {e}", p.display()))?,
            p.display().to_string(),
        ),
        None => (
            ck.state.config.clone(),
            format!("{} (state.json config)", dir.display()),
        ),
    };
    let (cfg, _) = lgaa_train::config::from_toml::<TrainConfig>(&text, &source, &[])
        .map_err(|e| e.to_string())?;
    Ok((dir, ck, cfg))
}

/// The prior checkpoint of `cfg` must hold `prefix*` keys (`what` names them in the error).
fn require_keys(cfg: &TrainConfig, prefix: &str, what: &str) -> Result<(), String> {
    let Some(p) = cfg.model.prior_file() else {
        return Ok(());
    };
    let keys = lgaa_models::params::list_tensors(p).map_err(|e| e.to_string())?;
    let prefix = format!("{prefix}.");
    if !keys.iter().any(|k| k.name.starts_with(&prefix)) {
        return Err(format!(
            "{}: the prior checkpoint has no {what} (no `{prefix}*` keys)",
            p.display()
        ));
    }
    Ok(())
}

/// Rebuilds the model, the VAE decoder and (with `text`, or for a run with
/// `model.text_encoder = clip`) the text encoder of a checkpoint (see the module docs).
pub fn load(checkpoint: &Path, config: Option<&Path>, text: bool) -> Result<Loaded, String> {
    let (dir, ck, cfg) = load_config(checkpoint, config)?;
    let err = |e: lgaa_tensor::Error| e.to_string();
    let model_cfg = lgaa_train::lgaa_task::model_config(&cfg).map_err(err)?;
    let text = text || cfg.model.text_encoder == "clip";
    if text {
        require_keys(
            &cfg,
            lgaa_clip::LDM_PREFIX,
            "text encoder (where ldm checkpoints of SD-2.x/MVDream keep OpenCLIP's text tower)",
        )?;
    }
    let store: ParamStore =
        lgaa_train::lgaa_task::prior_store(&cfg, &mut |m| eprintln!("lgaa generate: {m}"))
            .map_err(err)?;
    let model = LgaaModel::new(&model_cfg, &store).map_err(err)?;
    let model = lgaa_train::lgaa_task::install_params(
        &model,
        &store,
        &ck.params,
        &dir,
        "the checkpoint",
        true,
    )
    .map_err(err)?;
    let frozen = store.root().frozen();
    let vae =
        VaeDecoder::new(&model_cfg.vae, &frozen.pp(lgaa_models::vae::LDM_PREFIX)).map_err(err)?;
    let text = if text {
        let tcfg = text_config(&cfg.model.config, model_cfg.prior.context_dim).map_err(err)?;
        let weights = lgaa_weights::default_weights_dir();
        Some(ClipTextEncoder::build(&frozen, &tcfg, &weights).map_err(err)?)
    } else {
        None
    };
    Ok(Loaded {
        dir,
        cfg,
        store,
        model,
        vae,
        text,
    })
}

/// G-Objaverse's field of view (docs/facts.md §5).
pub const FOV: f64 = 0.6911;
/// Elevation of the prior's views and the turntable, degrees.
pub const ELEVATION_DEG: f64 = 15.0;

/// `n` cameras on the orbit at [`ELEVATION_DEG`], azimuths `k·360°/n`, radius 2, `size²` pixels.
pub fn orbit(n: usize, size: usize) -> Result<Vec<Camera>, String> {
    (0..n)
        .map(|k| {
            Camera::orbit(
                ELEVATION_DEG.to_radians(),
                2.0 * std::f64::consts::PI * k as f64 / n as f64,
                2.0,
                FOV,
                size,
                size,
            )
            .map_err(|e| e.to_string())
        })
        .collect()
}

fn save_rgb(path: &Path, data: &[f32], w: usize, h: usize) -> Result<(), String> {
    let hw = w * h;
    let img = image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
        let i = y as usize * w + x as usize;
        image::Rgb([0, 1, 2].map(|c| (data[c * hw + i].clamp(0.0, 1.0) * 255.0).round() as u8))
    });
    img.save(path)
        .map_err(|e| format!("writing {}: {e}", path.display()))
}

/// The run's text contexts of `prompt` and of the empty prompt (`[1, 77, D]`; zeros without a
/// text tower) and IDArb's domain contexts (with a text tower and an IDArb prior).
fn contexts(l: &Loaded, prompt: &str) -> Result<(Tensor, Tensor, Option<Tensor>), String> {
    let err = |e: lgaa_tensor::Error| e.to_string();
    let mc = &l.model.config;
    match &l.text {
        Some(t) => {
            let domains = (mc.appearance_prior
                && mc.appearance_kind == AppearancePrior::IdArb
                && l.cfg.model.text_encoder == "clip")
                .then(|| t.encode_batch(&IDARB_DOMAIN_PROMPTS))
                .transpose()
                .map_err(err)?;
            Ok((
                t.encode(prompt).map_err(err)?,
                t.encode("").map_err(err)?,
                domains,
            ))
        }
        None => {
            let z = Tensor::zeros(
                &[1, CONTEXT_LENGTH, mc.prior.context_dim],
                lgaa_tensor::DType::F32,
                &lgaa_tensor::Device::Cpu,
            )
            .map_err(err)?;
            Ok((z.clone(), z, None))
        }
    }
}

/// ImageDream's image condition of an RGB8 square image (`rgb`, `side`²): its CLIP features
/// (open_clip preprocessing; zeros with `model.image_encoder = none`) and the clean latent of the
/// image resized (PIL bicubic) to the views' size.
fn image_prompt(l: &Loaded, rgb: &[u8], side: usize) -> Result<ImagePrompt, String> {
    let err = |e: lgaa_tensor::Error| e.to_string();
    let mc = &l.model.config;
    let encoder = lgaa_train::lgaa_task::image_encoder(&l.cfg, mc, &l.store).map_err(err)?;
    let features = match &encoder {
        Some(e) => e.encode_rgb8(&[(rgb, side, side)]).map_err(err)?,
        None => lgaa_train::lgaa_task::reference_features(
            None,
            mc,
            &Tensor::zeros(
                &[1, 3, 1, 1],
                lgaa_tensor::DType::F32,
                &lgaa_tensor::Device::Cpu,
            )
            .map_err(err)?,
        )
        .map_err(err)?,
    };
    let s = mc.image_size;
    let small = lgaa_clip::preprocess::resize_bicubic(rgb, side, side, s, s).map_err(err)?;
    let mut chw = vec![0f32; 3 * s * s];
    for (p, px) in small.chunks_exact(3).enumerate() {
        for c in 0..3 {
            chw[c * s * s + p] = px[c] as f32 / 255.0;
        }
    }
    let img = Tensor::from_vec(chw, &[1, 3, s, s]).map_err(err)?;
    let latent = l.model.encode_images(&img).map_err(err)?;
    Ok(ImagePrompt { features, latent })
}

/// Runs the command; returns the files written.
pub fn run(args: &Args) -> Result<Vec<PathBuf>, String> {
    // What the checkpoint's geometry prior takes decides the path (the image is checked first).
    let image = match &args.condition {
        Condition::Image(path) => Some((path.clone(), read_condition_image(path)?)),
        Condition::Prompt(_) => None,
    };
    let (dir, _, cfg) = load_config(&args.checkpoint, args.config.as_deref())?;
    let geometry = lgaa_train::lgaa_task::model_config(&cfg)
        .map_err(|e| e.to_string())?
        .geometry_kind;
    match (&args.condition, geometry) {
        (Condition::Image(path), GeometryPrior::MvDream) => {
            return Err(format!(
                "--image {}: the checkpoint {} was trained over an MVDream (text-conditioned) geometry prior; image conditioning needs an LGAA over an ImageDream prior (train with model.geometry_prior = \"imagedream\") — use --prompt",
                path.display(),
                dir.display()
            ))
        }
        (Condition::Prompt(_), GeometryPrior::ImageDream) => {
            return Err(format!(
                "--prompt: the checkpoint {} was trained over an ImageDream (image-conditioned) geometry prior; give --image FILE.png",
                dir.display()
            ))
        }
        _ => {}
    }
    let prompt = match &args.condition {
        Condition::Prompt(p) => p.clone(),
        // ImageDream is conditioned by the image; its text is the empty prompt.
        Condition::Image(_) => String::new(),
    };
    let l = load(&args.checkpoint, args.config.as_deref(), image.is_none())?;
    if let Some(t) = &l.text {
        if t.tokenizer.tokenize(&prompt).truncated {
            eprintln!(
                "lgaa generate: warning: the prompt is longer than CLIP's {CONTEXT_LENGTH} tokens and was truncated"
            );
        }
    }
    let err = |e: lgaa_tensor::Error| e.to_string();
    let image_prompt = match &image {
        Some((_, (rgb, side))) => {
            if lgaa_train::lgaa_task::image_encoder_on(&l.cfg).map_err(err)? {
                require_keys(&l.cfg, lgaa_clip::VISION_PREFIX, "CLIP image tower")?;
            }
            Some(image_prompt(&l, rgb, *side)?)
        }
        None => None,
    };
    // Every frozen weight the sampler uses must come from the prior checkpoint (no-op for random priors).
    lgaa_train::lgaa_task::check_prior_store(&l.cfg, &l.store).map_err(err)?;
    let mc = &l.model.config;
    let cams = orbit(mc.num_views, mc.image_size)?;
    let pc: Vec<f32> = cams
        .iter()
        .flat_map(lgaa_train::lgaa_task::prior_camera)
        .collect();
    let cameras = Tensor::from_vec(pc, &[1, mc.num_views, 16]).map_err(err)?;
    let base = match &image {
        Some(_) => GenerateConfig::image(args.seed),
        None => GenerateConfig::text(args.seed),
    };
    let gcfg = GenerateConfig {
        steps: args.steps,
        guidance: args.guidance.unwrap_or(base.guidance),
        ..base
    };
    let (context, uncond, domain_context) = contexts(&l, &prompt)?;
    let p = Prompt {
        context,
        uncond_context: Some(uncond),
        image: image_prompt,
        domain_context,
        // The poses of the orbit's real centres, as training uses the views' (radius 2 here).
        poses: Some(lgaa_train::lgaa_task::idarb_poses(&cams).map_err(err)?),
    };
    eprintln!(
        "lgaa generate: {} ({} views at {}², model.config = {}, {} + {}), {} DDIM steps, guidance {}, seed {}",
        l.dir.display(),
        mc.num_views,
        mc.image_size,
        l.cfg.model.config,
        mc.geometry_kind.name(),
        if mc.appearance_prior { mc.appearance_kind.name() } else { "no appearance prior" },
        gcfg.steps,
        gcfg.guidance,
        gcfg.seed
    );
    let mut bar = lgaa_train::Progress::new("generate", gcfg.steps as u64);
    let g = generate_with(&l.model, &l.vae, &p, &cameras, &gcfg, &mut |_, _| {
        bar.inc(1, "")
    })
    .map_err(err)?;
    bar.finish("");

    let out = &args.out;
    let turntable = out.join("turntable");
    std::fs::create_dir_all(&turntable)
        .map_err(|e| format!("creating {}: {e}", turntable.display()))?;
    let mut files = vec![];
    let (v, s) = (mc.num_views, mc.image_size);
    let images = g.images.to_vec::<f32>().map_err(err)?;
    for k in 0..v {
        let p = out.join(format!("mv_{k}.png"));
        save_rgb(&p, &images[k * 3 * s * s..(k + 1) * 3 * s * s], s, s)?;
        files.push(p);
    }
    let splats = to_render_splats(&g.splats).map_err(err)?;
    let ply = out.join("splats.ply");
    SplatAsset::from_splats(&splats)
        .and_then(|a| a.write_ply(&ply))
        .map_err(err)?;
    files.push(ply);
    for (k, cam) in orbit(args.turntable, args.render_size)?.iter().enumerate() {
        let img = render(&splats, std::slice::from_ref(cam))
            .pop()
            .ok_or("no image rendered")?;
        files.extend(write_view(&turntable, k, cam, &img)?);
    }
    let summary = serde_json::json!({
        "checkpoint": l.dir.display().to_string(),
        "prompt": prompt,
        "image": image.as_ref().map(|(p, _)| p.display().to_string()),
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
    .map_err(|e| format!("writing {}: {e}", p.display()))?;
    files.push(p);
    Ok(files)
}

/// LGAA's splats of one object (`[1, N, ·]`) as the renderer's: features colour, albedo,
/// metallic, roughness (8 channels), white background.
pub fn to_render_splats(s: &lgaa_models::Splats) -> lgaa_tensor::Result<lgaa_render::Splats> {
    if s.positions.shape().first() != Some(&1) {
        return Err(lgaa_tensor::Error::shape(
            "lgaa generate",
            format!("splats {:?}: expected one object", s.positions.shape()),
        ));
    }
    let n = s.num_splats();
    let flat = |v: &lgaa_autodiff::Var| v.value().to_vec_f64();
    let (color, albedo, m, r) = (
        flat(&s.color)?,
        flat(&s.albedo)?,
        flat(&s.metallic)?,
        flat(&s.roughness)?,
    );
    let mut features = Vec::with_capacity(8 * n);
    for i in 0..n {
        features.extend_from_slice(&color[3 * i..3 * i + 3]);
        features.extend_from_slice(&albedo[3 * i..3 * i + 3]);
        features.push(m[i]);
        features.push(r[i]);
    }
    lgaa_render::Splats::new(
        &flat(&s.positions)?,
        &flat(&s.quaternions)?,
        &flat(&s.scales)?,
        &flat(&s.opacity)?,
        &features,
        8,
        &[1.0, 1.0, 1.0],
    )
}

pub fn main(args: &[String]) -> Result<(), String> {
    let a = parse(args)?;
    let files = run(&a)?;
    eprintln!(
        "lgaa generate: wrote {} files to {}",
        files.len(),
        a.out.display()
    );
    Ok(())
}
