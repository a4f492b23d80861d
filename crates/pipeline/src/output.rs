//! Writing a generated or rendered asset, and relighting a rendered view ([`relight`]). Per rendered view `NNN` (`lgaa render` and `lgaa
//! generate`'s turntable):
//!
//! - `NNN_colour.png` (RGB, composited over the background), `NNN_albedo.png` (RGB, over black),
//!   `NNN_metallic.png`, `NNN_roughness.png`, `NNN_alpha.png` (8-bit grey);
//! - `NNN_normal.png`: the world-space normal `n / |n|` of the rendered `Σ w·n`, shown as `(n + 1)/2`
//!   (grey 0.5 where nothing is rendered);
//! - `NNN_depth.exr`: RGBA float, the expected camera depth `Σ w·d / alpha` (0 where alpha is 0) in
//!   R, G and B and the alpha in A (the `image` crate writes RGB(A) EXR only);
//! - `NNN_median_depth.exr`: the same with the median depth (the hit depth of the splat at which
//!   transmittance crosses 0.5; 0 where it never does), which `lgaa mesh tsdf` fuses;
//! - `NNN_normal.exr`: RGBA float, the unit world normal (0 where nothing is rendered) and the alpha;
//! - `NNN.json`: the view's camera as a G-Objaverse view JSON (`Camera::to_gobjaverse_value`), so
//!   the folder is what `lgaa render --camera`, `lgaa mesh tsdf --views` and `lgaa mesh remesh
//!   --targets` read.
//!
//! Generated splats are written as 3DGS-compatible `.ply` with the PBR properties
//! (`lgaa_render::SplatAsset`), the decoded multi-view images as 8-bit RGB PNGs.

use lgaa_render::{Camera, ViewImages};
use lgaa_tensor::{Error, Result};
use std::path::{Path, PathBuf};

/// `[0, 1]` → 8 bits (clamped, rounded).
pub fn to_u8(v: f64) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// Unit world normal at pixel `i` (zero where the rendered normal is zero).
pub fn unit_normal(img: &ViewImages, i: usize) -> [f64; 3] {
    let hw = img.width * img.height;
    let n = [
        img.normal_world[i],
        img.normal_world[hw + i],
        img.normal_world[2 * hw + i],
    ];
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    if len > 0.0 {
        n.map(|x| x / len)
    } else {
        [0.0; 3]
    }
}

/// Writes the images of view `v` (see the module docs) into `dir`; returns the files.
pub fn write_view(dir: &Path, v: usize, cam: &Camera, img: &ViewImages) -> Result<Vec<PathBuf>> {
    let (w, h) = (cam.width as u32, cam.height as u32);
    let hw = img.width * img.height;
    let ch = |c: usize, i: usize| img.features[c * hw + i];
    let path = |name: &str| dir.join(format!("{v:03}_{name}"));
    let err =
        |p: &Path, e: image::ImageError| Error::file(p.display(), format!("cannot write: {e}"));
    let mut files = vec![];
    let rgb = |f: &dyn Fn(usize) -> [f64; 3]| {
        image::RgbImage::from_fn(w, h, |x, y| image::Rgb(f((y * w + x) as usize).map(to_u8)))
    };
    let grey = |f: &dyn Fn(usize) -> f64| {
        image::GrayImage::from_fn(w, h, |x, y| image::Luma([to_u8(f((y * w + x) as usize))]))
    };
    let pngs: [(&str, image::DynamicImage); 6] = [
        (
            "colour.png",
            rgb(&|i| [ch(0, i), ch(1, i), ch(2, i)]).into(),
        ),
        (
            "albedo.png",
            rgb(&|i| [ch(3, i), ch(4, i), ch(5, i)]).into(),
        ),
        ("metallic.png", grey(&|i| ch(6, i)).into()),
        ("roughness.png", grey(&|i| ch(7, i)).into()),
        ("alpha.png", grey(&|i| img.alpha[i]).into()),
        (
            "normal.png",
            rgb(&|i| unit_normal(img, i).map(|n| 0.5 * (n + 1.0))).into(),
        ),
    ];
    for (name, im) in pngs {
        let p = path(name);
        im.save(&p).map_err(|e| err(&p, e))?;
        files.push(p);
    }
    let rgba32 = |f: &dyn Fn(usize) -> [f32; 4]| {
        image::Rgba32FImage::from_fn(w, h, |x, y| image::Rgba(f((y * w + x) as usize)))
    };
    let exrs = [
        (
            "depth.exr",
            rgba32(&|i| {
                let d = img.depth[i] as f32;
                [d, d, d, img.alpha[i] as f32]
            }),
        ),
        (
            "median_depth.exr",
            rgba32(&|i| {
                let d = img.median_depth[i] as f32;
                [d, d, d, img.alpha[i] as f32]
            }),
        ),
        (
            "normal.exr",
            rgba32(&|i| {
                let n = unit_normal(img, i);
                [n[0] as f32, n[1] as f32, n[2] as f32, img.alpha[i] as f32]
            }),
        ),
    ];
    for (name, im) in exrs {
        let p = path(name);
        im.save(&p).map_err(|e| err(&p, e))?;
        files.push(p);
    }
    let p = dir.join(format!("{v:03}.json"));
    let json = serde_json::to_vec_pretty(&cam.to_gobjaverse_value())
        .map_err(|e| Error::file(p.display(), format!("cannot encode the camera: {e}")))?;
    std::fs::write(&p, json).map_err(|e| Error::file(p.display(), format!("cannot write: {e}")))?;
    files.push(p);
    Ok(files)
}

/// A `[3, H, W]` image in [0, 1] (clamped) as an 8-bit RGB PNG.
pub fn save_rgb(path: &Path, data: &[f32], w: usize, h: usize) -> Result<()> {
    let hw = w * h;
    let img = image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
        let i = y as usize * w + x as usize;
        image::Rgb([0, 1, 2].map(|c| (data[c * hw + i].clamp(0.0, 1.0) * 255.0).round() as u8))
    });
    img.save(path)
        .map_err(|e| Error::file(path.display(), format!("cannot write: {e}")))
}

/// LGAA's splats of one object (`[1, N, ·]`) as the renderer's: features colour, albedo,
/// metallic, roughness (8 channels), white background.
pub fn to_render_splats(s: &lgaa_models::Splats) -> Result<lgaa_render::Splats> {
    if s.positions.shape().first() != Some(&1) {
        return Err(Error::shape(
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

/// The split-sum relighting of one rendered view as 8-bit sRGB (`lgaa render --env`): the rendered
/// G-buffers shaded under `env` (`lgaa_shading`, z-up world) — straight albedo (`Σ w·a / alpha`,
/// sRGB-decoded, as stored in G-Objaverse albedo PNGs), metallic and roughness (`/ alpha`), the
/// unit world normal and the direction to the camera; the linear result is clamped, sRGB-encoded
/// and composited over `background` by alpha.
pub fn relight(
    img: &ViewImages,
    cam: &Camera,
    env: &lgaa_shading::EnvLight,
    background: [f64; 3],
) -> Result<Vec<u8>> {
    use lgaa_autodiff::Var;
    use lgaa_tensor::Tensor;
    let (w, h) = (img.width, img.height);
    let hw = w * h;
    let straight = |c: usize, i: usize| {
        let a = img.alpha[i];
        if a > 1e-6 {
            img.features[c * hw + i] / a
        } else {
            0.0
        }
    };
    let (mut albedo, mut mr, mut normal, mut view) = (
        vec![0.0; 3 * hw],
        vec![0.0; 2 * hw],
        vec![0.0; 3 * hw],
        vec![0.0; 3 * hw],
    );
    let o = cam.centre();
    for i in 0..hw {
        let n = unit_normal(img, i);
        let (x, y) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
        let d = (cam.unproject(x, y, 1.0) - o).normalize();
        for c in 0..3 {
            albedo[c * hw + i] = lgaa_shading::srgb::decode_f32(straight(3 + c, i) as f32) as f64;
            // Pixels without a normal still need a finite direction; alpha hides them.
            normal[c * hw + i] = if n == [0.0; 3] { -d[c] } else { n[c] };
            view[c * hw + i] = -d[c];
        }
        mr[i] = straight(6, i).clamp(0.0, 1.0);
        mr[hw + i] = straight(7, i).clamp(0.0, 1.0);
    }
    let var = |data: Vec<f64>, c: usize| -> lgaa_tensor::Result<Var> {
        Ok(Var::constant(
            Tensor::from_vec(data, &[1, c, h, w])?.to_dtype(lgaa_tensor::DType::F32)?,
        ))
    };
    let roughness = var(mr.split_off(hw), 1)?;
    let g = lgaa_shading::GBuffer {
        albedo: var(albedo, 3)?,
        metallic: var(mr, 1)?,
        roughness,
        normal: var(normal, 3)?,
        view_dir: var(view, 3)?,
        alpha: Some(var(img.alpha.clone(), 1)?),
        occlusion: None,
        indirect: None,
    };
    let lut = lgaa_shading::BrdfLut::global();
    let rgb = lgaa_autodiff::no_grad(|| lgaa_shading::shade_srgb(&g, env, &lut, background))?
        .value()
        .to_vec_f64()?;
    Ok((0..hw)
        .flat_map(|i| [0, 1, 2].map(|c| to_u8(rgb[c * hw + i])))
        .collect())
}
