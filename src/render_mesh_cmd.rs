//! `lgaa render-mesh`: renders a textured `.glb` (`lgaa_mesh::glb`, e.g. from `lgaa mesh export`)
//! from G-Objaverse cameras or an orbit — the same cameras as `lgaa render` — with the CPU
//! triangle rasterizer (`lgaa_mesh::raster`), and writes the view folder `lgaa render` writes
//! (`lgaa_pipeline::output::write_view`), so the two renders of one asset compare file by file.
//!
//! Per pixel: the nearest triangle at the pixel centre (alpha 1 where one covers it, 0 elsewhere:
//! the rasterizer's coverage, no antialiasing), its perspective-correct interpolation of the
//! vertex uvs and normals, and bilinear texture lookups (clamp-to-edge) at that uv. The albedo is
//! sampled as stored (sRGB bytes / 255), so `NNN_albedo.png` holds the texture's own values, and is
//! sRGB-decoded only for shading, as `lgaa render --env` treats splat albedo; metallic is the `mr`
//! texture's blue channel, roughness its green one (glTF packing, linear). `NNN_colour.png` is the
//! albedo over the background (a mesh carries no baked lighting), `NNN_depth.exr` and
//! `NNN_median_depth.exr` the camera depth of the hit, `NNN_normal.*` the interpolated normal made
//! unit.
//!
//! With `--env FILE.hdr|.exr`, also `NNN_shaded.png`: those G-buffers relit by the split-sum shading
//! of `lgaa render --env` (`lgaa_pipeline::output::relight`), the environment turned by
//! `--rotate-env` degrees about world z (`lgaa_shading::EnvLight::rotated_about_z`).

use crate::render_cmd::{write_views, ViewOptions};
use lgaa_autodiff::Var;
use lgaa_mesh::raster::{interpolate, rasterize, texture};
use lgaa_render::{Camera, ViewImages};
use lgaa_tensor::Tensor;
use std::path::PathBuf;
use std::sync::Arc;

/// `lgaa render-mesh`'s options.
#[derive(clap::Args, Debug)]
pub struct RenderMeshArgs {
    /// A textured binary glTF (one triangle primitive with TEXCOORD_0, NORMAL and the two PBR
    /// textures), e.g. from `lgaa mesh export`
    #[arg(long, value_name = "IN.glb")]
    pub mesh: PathBuf,
    /// Created if missing; per view NNN_{colour,albedo,metallic,roughness,alpha,normal}.png,
    /// NNN_{depth,median_depth,normal}.exr, the camera NNN.json (and NNN_shaded.png with --env)
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    #[command(flatten)]
    pub view: ViewOptions,
    /// Turn the environment by this many degrees about world z (counter-clockwise from above)
    #[arg(
        long,
        value_name = "DEG",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub rotate_env: f64,
}

fn s<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// The G-buffers of one view of `mesh`, in the layout of the splat renderer's [`ViewImages`]
/// (features: colour over `background`, premultiplied sRGB albedo, metallic, roughness).
pub fn render_view(
    mesh: &lgaa_mesh::TexturedMesh,
    cam: &Camera,
    background: [f64; 3],
) -> lgaa_tensor::Result<ViewImages> {
    let n = mesh.positions.len();
    let flat = |v: &[[f32; 3]]| -> Vec<f64> { v.iter().flatten().map(|&x| x as f64).collect() };
    let positions = Tensor::from_vec(flat(&mesh.positions), &[n, 3])?;
    let cams = std::slice::from_ref(cam);
    let rast = Arc::new(rasterize(&positions, &mesh.faces, cams)?);
    let pos = Var::constant(positions);
    let uv_attr = Var::constant(Tensor::from_vec(
        mesh.uvs.iter().flatten().map(|&x| x as f64).collect(),
        &[n, 2],
    )?);
    let nrm_attr = Var::constant(Tensor::from_vec(flat(&mesh.normals), &[n, 3])?);
    let uv = interpolate(&uv_attr, &pos, &mesh.faces, &rast, cams)?;
    let normal = interpolate(&nrm_attr, &pos, &mesh.faces, &rast, cams)?
        .value()
        .to_vec_f64()?;
    let tex = |img: &image::RgbImage| -> lgaa_tensor::Result<Var> {
        let (w, h) = (img.width() as usize, img.height() as usize);
        let mut data = vec![0.0; 3 * w * h];
        for (i, p) in img.pixels().enumerate() {
            for c in 0..3 {
                data[c * w * h + i] = p[c] as f64 / 255.0;
            }
        }
        Ok(Var::constant(Tensor::from_vec(data, &[3, h, w])?))
    };
    let albedo = texture(&tex(&mesh.albedo)?, &uv)?.value().to_vec_f64()?;
    let mr = texture(&tex(&mesh.mr)?, &uv)?.value().to_vec_f64()?;
    let (w, h) = (cam.width, cam.height);
    let hw = w * h;
    let alpha: Vec<f64> = rast
        .tri_id
        .iter()
        .map(|&t| if t >= 0 { 1.0 } else { 0.0 })
        .collect();
    let mut features = vec![0.0; 8 * hw];
    for i in 0..hw {
        let a = alpha[i];
        for c in 0..3 {
            let al = a * albedo[c * hw + i];
            features[c * hw + i] = al + (1.0 - a) * background[c];
            features[(3 + c) * hw + i] = al;
        }
        features[6 * hw + i] = a * mr[2 * hw + i];
        features[7 * hw + i] = a * mr[hw + i];
    }
    let depth: Vec<f64> = rast
        .depth
        .iter()
        .zip(&alpha)
        .map(|(&d, &a)| d * a)
        .collect();
    // Camera-space normals: R_cw · n, as the splat renderer reports both frames.
    let mut normal_cam = vec![0.0; 3 * hw];
    for i in 0..hw {
        let nw = glam::DVec3::new(normal[i], normal[hw + i], normal[2 * hw + i]);
        let nc = cam.r_cw * nw;
        for c in 0..3 {
            normal_cam[c * hw + i] = nc[c];
        }
    }
    Ok(ViewImages {
        views: 1,
        width: w,
        height: h,
        channels: 8,
        features,
        median_depth: depth.clone(),
        depth,
        alpha,
        normal_cam,
        normal_world: normal,
        distortion: vec![0.0; hw],
    })
}

pub fn main(a: RenderMeshArgs) -> Result<(), String> {
    if !a.rotate_env.is_finite() {
        return Err(format!("--rotate-env {}: expected degrees", a.rotate_env));
    }
    let views = a.view.resolve(a.rotate_env)?;
    let mesh = lgaa_mesh::glb::load_glb(&a.mesh).map_err(s)?;
    let files = write_views(&a.out, "render-mesh", &views, |v, cam| {
        render_view(&mesh, cam, views.background)
            .map_err(|e| format!("{} (view {v}): {e}", a.mesh.display()))
    })?;
    tracing::info!("wrote {} files to {}", files.len(), a.out.display());
    Ok(())
}
