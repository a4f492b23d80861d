//! `lgaa metrics A.png B.png [--mask M.png] [--weights DIR]`: one JSON object with PSNR, both SSIM
//! variants, LPIPS-VGG and LPIPS-AlexNet.
//!
//! Alpha: an RGBA image is composited onto white (the G-Objaverse loaders' convention) before
//! comparison; both images must have the same size and the same channel count (RGB vs RGBA is an
//! error). With `--mask` (grayscale or the mask's first channel, > 0.5 = inside), PSNR and the SSIM
//! maps are averaged over the masked pixels only, and LPIPS compares the images with everything
//! outside the mask set to white.
//!
//! Identical images have MSE 0 and an infinite PSNR, which JSON cannot hold as a number: `psnr` is
//! then the string `"inf"` (what Python's `float()` and NumPy read as infinity), and `mse` is always
//! given as well.

use lgaa_autodiff::Var;
use lgaa_losses::lpips::Lpips;
use lgaa_losses::lpips::Trunk;
use lgaa_losses::ssim::ssim_map;
use lgaa_losses::SsimVariant;
use lgaa_tensor::{DType, Tensor};
use lgaa_weights::default_weights_dir;
use std::path::{Path, PathBuf};

/// `[1, 3, H, W]` in [0, 1] (alpha composited onto white) plus the file's channel count.
pub fn load_rgb(path: &Path) -> Result<(Tensor, usize, (u32, u32)), String> {
    lgaa_data::image_ops::read_rgb_over_white(path).map_err(|e| e.to_string())
}

fn load_mask(path: &Path, size: (u32, u32)) -> Result<Tensor, String> {
    lgaa_data::image_ops::read_mask(path, size).map_err(|e| e.to_string())
}

/// `lgaa metrics`' options.
#[derive(clap::Args, Debug)]
pub struct MetricsArgs {
    /// The two images (PNG; RGBA is composited onto white)
    #[arg(value_name = "IMAGE", num_args = 2, required = true)]
    pub files: Vec<PathBuf>,
    /// Average PSNR and SSIM over this mask (> 0.5 inside); LPIPS sees white outside it
    #[arg(long, value_name = "M.png")]
    pub mask: Option<PathBuf>,
    /// The LPIPS weights folder (default: $LGAA_HOME/weights or ~/.cache/lgaa/weights)
    #[arg(long, value_name = "DIR")]
    pub weights: Option<PathBuf>,
}

pub fn main(args: MetricsArgs) -> Result<(), String> {
    let files = args.files;
    let mask = args.mask;
    let weights = args.weights.unwrap_or_else(default_weights_dir);
    let (a, ca, sa) = load_rgb(&files[0])?;
    let (b, cb, sb) = load_rgb(&files[1])?;
    if sa != sb {
        return Err(format!(
            "{} is {}×{}, {} is {}×{}",
            files[0].display(),
            sa.0,
            sa.1,
            files[1].display(),
            sb.0,
            sb.1
        ));
    }
    if ca != cb {
        return Err(format!(
            "{} has {ca} channels, {} has {cb}",
            files[0].display(),
            files[1].display()
        ));
    }
    let e = |e: lgaa_tensor::Error| e.to_string();
    let m = mask.as_deref().map(|p| load_mask(p, sa)).transpose()?;
    let masked_mean = |t: &Tensor| -> Result<f64, String> {
        let t = t.to_dtype(DType::F64).map_err(e)?;
        match &m {
            None => t.mean_all().and_then(|v| v.to_scalar_f64()).map_err(e),
            Some(m) => {
                let mm = m
                    .to_dtype(DType::F64)
                    .map_err(e)?
                    .broadcast_to(t.shape())
                    .map_err(e)?;
                let num = t
                    .mul(&mm.contiguous().map_err(e)?)
                    .and_then(|v| v.sum_all())
                    .and_then(|v| v.to_scalar_f64())
                    .map_err(e)?;
                let den = mm
                    .contiguous()
                    .and_then(|v| v.sum_all())
                    .and_then(|v| v.to_scalar_f64())
                    .map_err(e)?;
                Ok(num / den)
            }
        }
    };
    let d = a.sub(&b).map_err(e)?;
    let mse = masked_mean(&d.mul(&d).map_err(e)?)?;
    let psnr = -10.0 * mse.log10();
    let ssim = |v| -> Result<f64, String> {
        let map = lgaa_autodiff::no_grad(|| {
            ssim_map(&Var::constant(a.clone()), &Var::constant(b.clone()), v)
        })
        .map_err(e)?;
        masked_mean(map.value())
    };
    let (s3, sk) = (ssim(SsimVariant::Gs3d)?, ssim(SsimVariant::Kornia)?);
    let outside_white = |t: &Tensor| -> Result<Tensor, String> {
        match &m {
            None => Ok(t.clone()),
            Some(m) => {
                let inv = m.scale(-1.0).and_then(|v| v.add_scalar(1.0)).map_err(e)?;
                t.broadcast_mul(m)
                    .and_then(|v| v.broadcast_add(&inv))
                    .map_err(e)
            }
        }
    };
    let (la, lb) = (
        outside_white(&a)?.affine(2.0, -1.0).map_err(e)?,
        outside_white(&b)?.affine(2.0, -1.0).map_err(e)?,
    );
    let lpips = |t: Trunk| -> Result<f64, String> {
        let net = Lpips::load(weights.join(t.file_name()), t).map_err(e)?;
        lgaa_autodiff::no_grad(|| {
            net.distance(&Var::constant(la.clone()), &Var::constant(lb.clone()))
        })
        .and_then(|d| d.value().to_scalar_f64())
        .map_err(e)
    };
    let psnr = if psnr.is_finite() {
        serde_json::json!(psnr)
    } else {
        serde_json::json!("inf")
    };
    let out = serde_json::json!({
        "mse": mse,
        "psnr": psnr,
        "ssim_3dgs": s3,
        "ssim_kornia": sk,
        "lpips_vgg": lpips(Trunk::Vgg16)?,
        "lpips_alex": lpips(Trunk::AlexNet)?,
    });
    println!("{out}");
    Ok(())
}
