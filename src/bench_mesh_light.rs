//! `lgaa bench mesh-light`: which lighting model the texture refinement should use
//! (`refine.light`), measured where the truth is known. The analytic object of `--case` (albedo
//! `(n + 1)/2`, metallic 0.2, roughness 0.6) stands in for a generated asset; its "MV images" are
//! its splats relit by split-sum shading under environment A (`tests/fixtures/envmaps/
//! mud_road_puresky_1k.hdr`) from the four cameras `lgaa generate` uses. The geometry half runs once;
//! then the texture half runs with the baked textures alone and with each of `none`, `uniform` and
//! `recover`. Each result is rendered from 8 orbit cameras and relit under environment B (A turned
//! 120° about z) and compared with the splats relit under B — a relightable asset must not carry
//! A's light in its textures. One JSON line per variant: PSNR (sRGB, over the pixels either image
//! covers) against the relit truth under B, PSNR of its own MV views under A against the MV images
//! (the fit), and the seconds of the texture half.

use crate::bench_mesh::{config, default_threads, scene};
use lgaa_mesh::refine::RefineLight;
use lgaa_mesh::rig::{prepare_splats, render_views};
use lgaa_mesh::texturing::{self, MvImages};
use lgaa_render::{Camera, Splats};
use lgaa_shading::{EnvLight, EnvOptions};
use std::time::Instant;

const ENV: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/envmaps/mud_road_puresky_1k.hdr"
);
const WHITE: [f64; 3] = [1.0; 3];

fn s<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// The splats relit under `env` from `cam`: RGB8 interleaved and alpha.
fn relit_splats(
    splats: &Splats,
    cam: &Camera,
    env: &EnvLight,
) -> Result<(Vec<u8>, Vec<f64>), String> {
    let img = lgaa_render::render(splats, std::slice::from_ref(cam))
        .pop()
        .ok_or("the renderer returned no image")?;
    let rgb = lgaa_pipeline::output::relight(&img, cam, env, WHITE).map_err(s)?;
    Ok((rgb, img.alpha))
}

/// The textured mesh relit under `env` from `cam`.
fn relit_mesh(
    mesh: &lgaa_mesh::TexturedMesh,
    cam: &Camera,
    env: &EnvLight,
) -> Result<(Vec<u8>, Vec<f64>), String> {
    let img = crate::render_mesh_cmd::render_view(mesh, cam, WHITE).map_err(s)?;
    let rgb = lgaa_pipeline::output::relight(&img, cam, env, WHITE).map_err(s)?;
    Ok((rgb, img.alpha))
}

/// PSNR of two RGB8 images over the pixels where either alpha exceeds 0.5.
fn psnr(a: &(Vec<u8>, Vec<f64>), b: &(Vec<u8>, Vec<f64>)) -> (f64, usize) {
    let (mut se, mut n) = (0.0, 0usize);
    for i in 0..a.1.len() {
        if a.1[i] > 0.5 || b.1[i] > 0.5 {
            for c in 0..3 {
                let d = (f64::from(a.0[3 * i + c]) - f64::from(b.0[3 * i + c])) / 255.0;
                se += d * d;
            }
            n += 3;
        }
    }
    (10.0 * (n as f64 / se.max(1e-20)).log10(), n)
}

pub fn main(args: &crate::bench::BenchArgs) -> Result<(), String> {
    let cfg = config(args)?;
    default_threads()?;
    let case = args.case.as_deref().unwrap_or("capsule");
    let (asset, _) = scene(case)?;
    let splats = prepare_splats(&asset, case).map_err(s)?;
    let opts = EnvOptions {
        resolution: 128,
        min_resolution: 16,
        ..EnvOptions::default()
    };
    let env_a = EnvLight::load(ENV, &opts).map_err(|e| format!("{ENV}: {e}"))?;
    let env_b = env_a.rotated_about_z(120f64.to_radians());

    // The MV images: the splats under A from generate's cameras.
    let mv_cams = lgaa_pipeline::cameras::orbit(4, 256).map_err(s)?;
    let mut mv = MvImages {
        cameras: mv_cams.clone(),
        images: vec![],
        source: format!("{case} under {ENV}"),
    };
    let mut mv_truth = vec![];
    for cam in &mv_cams {
        let (rgb, alpha) = relit_splats(&splats, cam, &env_a)?;
        let hw = alpha.len();
        let mut planar = vec![0f32; 3 * hw];
        for i in 0..hw {
            for c in 0..3 {
                planar[c * hw + i] = f32::from(rgb[3 * i + c]) / 255.0;
            }
        }
        mv.images.push(planar);
        mv_truth.push((rgb, alpha));
    }
    let eval_cams = lgaa_pipeline::cameras::orbit(8, 256).map_err(s)?;
    let truth_b: Vec<_> = eval_cams
        .iter()
        .map(|c| relit_splats(&splats, c, &env_b))
        .collect::<Result<_, _>>()?;

    // The geometry once; the rig renders and the MV targets for every variant.
    let mut geo_cfg = cfg.clone();
    geo_cfg.textures = false;
    let geo = lgaa_mesh::pipeline::run(&asset, case, &geo_cfg).map_err(s)?;
    let tsdf = geo
        .stages
        .iter()
        .find(|(n, _)| *n == "clean")
        .map(|(_, m)| m.clone())
        .ok_or("the geometry half kept no cleaned TSDF mesh")?;
    let views =
        render_views(&splats, &cfg.rig.cameras().map_err(s)?, &cfg.rig, || {}).map_err(s)?;
    let targets = texturing::refine_targets(&splats, &mv).map_err(s)?;

    let variants: [(&str, Option<RefineLight>); 4] = [
        ("baked", None),
        ("none", Some(RefineLight::None)),
        ("uniform", Some(RefineLight::Uniform)),
        ("recover", Some(RefineLight::Recover)),
    ];
    let features = crate::bench_io::cpu_features();
    for (name, light) in variants {
        let mut settings = cfg.texture_settings();
        if let Some(l) = light {
            settings.refine.light = l;
        }
        let t = Instant::now();
        let (tm, _, report) = texturing::texture(
            &geo.mesh,
            &tsdf,
            &views,
            light.map(|_| targets.as_slice()),
            &settings,
            |_| {},
        )
        .map_err(s)?;
        let secs = t.elapsed().as_secs_f64();
        let mean = |v: Vec<f64>| v.iter().sum::<f64>() / v.len() as f64;
        let relit_b = mean(
            eval_cams
                .iter()
                .zip(&truth_b)
                .map(|(c, truth)| Ok(psnr(&relit_mesh(&tm, c, &env_b)?, truth).0))
                .collect::<Result<_, String>>()?,
        );
        let fit_a = mean(
            mv_cams
                .iter()
                .zip(&mv_truth)
                .map(|(c, truth)| Ok(psnr(&relit_mesh(&tm, c, &env_a)?, truth).0))
                .collect::<Result<_, String>>()?,
        );
        let refine = report.refine.as_ref();
        println!(
            "{}",
            serde_json::json!({
                "suite": "mesh-light", "case": case, "splats": asset.len(), "variant": name,
                "psnr_relit_env_b": relit_b, "psnr_mv_env_a": fit_a, "texture_s": secs,
                "refine_steps": refine.map(|r| r.steps),
                "refine_loss_last": refine.and_then(|r| r.loss.last().copied()),
                "recovered_env_mean": refine.and_then(|r| r.recovered_env_mean),
                "skipped_views": refine.map(|r| r.skipped_views.len()),
                "cpu": features, "threads": rayon::current_num_threads(),
            })
        );
    }
    Ok(())
}
