//! The priors' conditions: text contexts (CLIP text tower or zeros), ImageDream's image condition
//! (CLIP image features through the prior's Resampler, and the reference latent), IDArb's domain
//! prompts, and the conditioning image file.

use lgaa_clip::tokenizer::CONTEXT_LENGTH;
use lgaa_clip::{ClipImageEncoder, ClipTextEncoder};
use lgaa_models::generate::{ImagePrompt, TextEncoder};
use lgaa_models::lgaa::IDARB_DOMAIN_PROMPTS;
use lgaa_models::{AppearancePrior, LgaaConfig, LgaaModel, ModelSection, ParamStore};
use lgaa_tensor::{DType, Device, Error, Result, Tensor};
use std::path::Path;

/// ImageDream's image tower of a run (`model.image_encoder = clip` and an ImageDream geometry
/// prior), sized by `lgaa_clip::vision_config`, from the priors' frozen store.
pub fn image_encoder(
    model: &ModelSection,
    model_cfg: &LgaaConfig,
    store: &ParamStore,
) -> Result<Option<ClipImageEncoder>> {
    let resampler = model_cfg
        .prior
        .image_prompt
        .as_ref()
        .and_then(|ip| ip.resampler.as_ref());
    match (resampler, model.image_encoder_on()?) {
        (Some(r), true) => {
            let vcfg = lgaa_clip::vision_config(&model.config, r.embedding_dim)?;
            Ok(Some(ClipImageEncoder::build(
                &store.root().frozen(),
                &vcfg,
            )?))
        }
        _ => Ok(None),
    }
}

/// ImageDream's image features of reference images `[N, 3, H, W]` in [0, 1]: through the CLIP
/// image tower, or one zero token per image without one (`model.image_encoder = none`).
pub fn reference_features(
    encoder: Option<&ClipImageEncoder>,
    model_cfg: &LgaaConfig,
    images: &Tensor,
) -> Result<Tensor> {
    match encoder {
        Some(e) => e.encode_unit(images),
        None => {
            let e = model_cfg
                .prior
                .image_prompt
                .as_ref()
                .and_then(|ip| ip.resampler.as_ref())
                .map_or(0, |r| r.embedding_dim);
            Tensor::zeros(&[images.shape()[0], 1, e], DType::F32, images.device())
        }
    }
}

/// The prior checkpoint of `model` must hold `prefix*` keys (`what` names them in the error);
/// nothing to check for random priors.
pub fn require_keys(model: &ModelSection, prefix: &str, what: &str) -> Result<()> {
    let Some(p) = model.prior_file() else {
        return Ok(());
    };
    let keys = lgaa_models::params::list_tensors(p)?;
    let prefix = format!("{prefix}.");
    if !keys.iter().any(|k| k.name.starts_with(&prefix)) {
        return Err(Error::file(
            p.display(),
            format!("the prior checkpoint has no {what} (no `{prefix}*` keys)"),
        ));
    }
    Ok(())
}

/// The text contexts of `prompt` and of the empty prompt (`[1, 77, D]`; zeros without a text
/// tower) and IDArb's domain contexts (with a text tower, an IDArb prior and a run that trained
/// with `model.text_encoder = clip`; zeros otherwise, as in training).
pub fn text_contexts(
    text: Option<&ClipTextEncoder>,
    model: &ModelSection,
    model_cfg: &LgaaConfig,
    prompt: &str,
) -> Result<(Tensor, Tensor, Option<Tensor>)> {
    match text {
        Some(t) => {
            let domains = (model_cfg.appearance_prior
                && model_cfg.appearance_kind == AppearancePrior::IdArb
                && model.text_encoder == "clip")
                .then(|| t.encode_batch(&IDARB_DOMAIN_PROMPTS))
                .transpose()?;
            Ok((t.encode(prompt)?, t.encode("")?, domains))
        }
        None => {
            let z = Tensor::zeros(
                &[1, CONTEXT_LENGTH, model_cfg.prior.context_dim],
                DType::F32,
                &Device::Cpu,
            )?;
            Ok((z.clone(), z, None))
        }
    }
}

/// ImageDream's image condition of an RGB8 square image (`rgb`, `side`²): its CLIP features
/// (open_clip preprocessing; zeros without an image tower) and the clean latent of the image
/// resized (PIL bicubic) to the views' size.
pub fn image_prompt(
    model: &LgaaModel,
    encoder: Option<&ClipImageEncoder>,
    rgb: &[u8],
    side: usize,
) -> Result<ImagePrompt> {
    let mc = &model.config;
    let features = match encoder {
        Some(e) => e.encode_rgb8(&[(rgb, side, side)])?,
        None => reference_features(
            None,
            mc,
            &Tensor::zeros(&[1, 3, 1, 1], DType::F32, &Device::Cpu)?,
        )?,
    };
    let s = mc.image_size;
    let small = lgaa_clip::preprocess::resize_bicubic(rgb, side, side, s, s)?;
    let mut chw = vec![0f32; 3 * s * s];
    for (p, px) in small.chunks_exact(3).enumerate() {
        for c in 0..3 {
            chw[c * s * s + p] = px[c] as f32 / 255.0;
        }
    }
    let img = Tensor::from_vec(chw, &[1, 3, s, s])?;
    let latent = model.encode_images(&img)?;
    Ok(ImagePrompt { features, latent })
}

/// Reads a conditioning image: an 8-bit RGB or RGBA PNG (RGBA is composited over white, as
/// ImageDream's inputs are), square. Returns the RGB8 pixels and the side.
pub fn read_condition_image(path: &Path) -> Result<(Vec<u8>, usize)> {
    let shown = path.display();
    let img = image::open(path).map_err(|e| Error::file(&shown, e.to_string()))?;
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
            return Err(Error::file(
                &shown,
                format!(
                    "{:?} pixels: expected an 8-bit RGB or RGBA image",
                    other.color()
                ),
            ))
        }
    };
    if w != h {
        return Err(Error::file(
            &shown,
            format!(
                "{w}×{h} pixels: expected a square image with the object centred (crop or pad it)"
            ),
        ));
    }
    Ok((rgb, w))
}
