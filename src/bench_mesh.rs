//! `lgaa bench mesh`: the geometry half of `lgaa mesh` on an analytic splat object, one JSON line
//! per stage (seconds, counts), one with the mesh's Chamfer distance and F-scores against the
//! object's exact surface, and one for the whole run, with the CPU features and thread count.
//! Default: `configs/mesh-tiny.toml` on the 262,144-splat sphere of radius 0.35 (the adapter's
//! output size); `--config configs/mesh.toml` times the paper's settings; `--case cube|capsule`
//! another object; `--set` overrides settings.
//!
//! `--dump DIR` then writes, for `tests/reference/bench_mesh_ref.py` (which times the reference
//! implementations on exactly these inputs; `scripts/bench-mesh-vs-ref` puts both side by side):
//! - `views.safetensors`: what the TSDF fused — `depth` f32 [V, H, W] (planar camera depth, 0 where
//!   alpha < the threshold: the masked depth the TSDF integrates), `color` u8 [V, H, W, 3] (the
//!   albedo as RGB8), `intrinsics` f64 [V, 4] = fx, fy, cx, cy (our convention: pixel centres at
//!   `k + 0.5`), `r_cw` f64 [V, 3, 3] (row-major) and `t_cw` f64 [V, 3] (`p_cam = R_cw·p + t_cw`),
//!   `unit_keys` i64 [U, 3] (the TSDF's units, sorted), and `sdf_grid` f32 [N, N, N] (C order, axis
//!   0 = x): the object's exact signed distance over voxel centres of the units' bounding cube,
//!   divided by the truncation and clamped to [−1, 1], on which both marching cubes are timed;
//! - `NNN.json`: view NNN's camera (G-Objaverse format);
//! - `clean.ply`: the cleaned TSDF mesh (the hull's input);
//! - `bench.json`: the TSDF parameters, the grid's geometry, the counts and our seconds per stage
//!   (medians over `--runs`; `mc_dense`: `mc::dense` on `sdf_grid`, median of 3 after a warm-up);
//! - `asset/`: what `lgaa mesh --out` writes for the last run (mesh.ply, mesh.glb, the textures,
//!   mesh.json), to look at or render with `lgaa render-mesh`.

use glam::DVec3;
use lgaa_mesh::metrics::score;
use lgaa_mesh::pipeline::{self, MeshConfig, MeshReport};
use lgaa_mesh::tsdf::{ScalableTsdf, TsdfFrame};
use lgaa_mesh::{clean, mc, ply, rig};
use lgaa_render::{scenes, SplatAsset};
use std::path::Path;
use std::time::Instant;

/// An object's exact signed distance.
pub type Sdf = Box<dyn Fn(DVec3) -> f64 + Sync>;

/// The tiny settings, built in (the same text as `configs/mesh-tiny.toml`).
const TINY_CONFIG: &str = include_str!("../configs/mesh-tiny.toml");

/// The mesh config of a bench run: `--config FILE` or the built-in tiny settings, `--set` applied.
pub fn config(args: &crate::bench::BenchArgs) -> Result<MeshConfig, String> {
    match &args.config {
        Some(p) => crate::mesh_cmd::load_config(Some(Path::new(p)), &args.sets),
        None => crate::mesh_cmd::config_from_text(
            TINY_CONFIG,
            "built-in configs/mesh-tiny.toml",
            &args.sets,
        ),
    }
}

/// Two threads unless `RAYON_NUM_THREADS` says otherwise (the machine the tables were made on).
pub fn default_threads() -> Result<(), String> {
    if std::env::var("RAYON_NUM_THREADS").is_err() {
        rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build_global()
            .map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// The analytic object of `--case` with its exact signed distance.
pub fn scene(case: &str) -> Result<(SplatAsset, Sdf), String> {
    Ok(match case {
        "sphere" => (
            scenes::sphere(262_144, 0.35),
            Box::new(|p: DVec3| p.length() - 0.35),
        ),
        "cube" => (
            scenes::cube(209, 0.3),
            Box::new(|p: DVec3| scenes::cube_sdf(p.into(), 0.3)),
        ),
        "capsule" => (
            scenes::sphere_capsule(262_144, 0.3, 0.4, 0.12),
            Box::new(|p: DVec3| scenes::sphere_capsule_sdf(p.into(), 0.3, 0.4, 0.12)),
        ),
        o => return Err(format!("--case {o}: expected sphere, cube or capsule")),
    })
}

pub fn main(args: &crate::bench::BenchArgs) -> Result<(), String> {
    let cfg = config(args)?;
    default_threads()?;
    let case = args.case.as_deref().unwrap_or("sphere");
    let (asset, sdf) = scene(case)?;
    let runs = args.runs.unwrap_or(1) as usize;
    let features = crate::bench_io::cpu_features();
    let threads = rayon::current_num_threads();
    let mut totals = vec![];
    let mut reports = vec![];
    let mut last = None;
    let mut export = None;
    for _ in 0..runs {
        let r = pipeline::run(&asset, case, &cfg).map_err(|e| e.to_string())?;
        let mut total = r.report.total_s;
        if let Some((tm, _)) = &r.textured {
            // The GLB export (PNG encoding included), which `lgaa mesh` does after the report.
            let t = std::time::Instant::now();
            let bytes = lgaa_mesh::glb::write_glb(tm).map_err(|e| e.to_string())?;
            let s = t.elapsed().as_secs_f64();
            total += s;
            export = Some((s, bytes.len()));
        }
        totals.push(total);
        reports.push(r.report.clone());
        last = Some(r);
    }
    let r = reports.last().ok_or("no run")?.clone();
    let line = |stage: &str, extra: serde_json::Value| {
        let mut v = serde_json::json!({
            "suite": "mesh", "case": case, "splats": asset.len(), "stage": stage,
            "threads": threads, "cpu": features,
        });
        if let (Some(o), serde_json::Value::Object(e)) = (v.as_object_mut(), extra) {
            o.extend(e);
        }
        println!("{v}");
    };
    line(
        "render",
        serde_json::json!({"s": r.render.s, "views": r.render.views, "size": r.render.size}),
    );
    line(
        "tsdf",
        serde_json::json!({"s": r.tsdf.stage.s, "units": r.tsdf.units, "V": r.tsdf.stage.vertices, "F": r.tsdf.stage.faces}),
    );
    line(
        "clean",
        serde_json::json!({"s": r.clean.stage.s, "V": r.clean.stage.vertices, "F": r.clean.stage.faces}),
    );
    if let Some(h) = &r.hull {
        line(
            "hull",
            serde_json::json!({"s": h.s, "V": h.vertices, "F": h.faces}),
        );
    }
    if let Some(m) = &r.remesh {
        line(
            "remesh",
            serde_json::json!({"s": m.stage.s, "targets_s": m.targets_s, "iters": m.iters, "V": m.stage.vertices, "F": m.stage.faces}),
        );
    }
    if let Some(t) = &r.textures {
        line(
            "uv",
            serde_json::json!({"s": t.uv.s, "charts": t.uv.charts, "packing": t.uv.packing_efficiency, "stretch_l2": t.uv.stretch_l2, "V": t.uv.vertices}),
        );
        line(
            "bake",
            serde_json::json!({"s": t.bake.s, "size": t.bake.size, "seen_fraction": t.bake.seen_fraction, "prior_texels": t.bake.unseen_texels + t.bake.new_surface_texels}),
        );
    }
    if let Some((s, bytes)) = export {
        line("export", serde_json::json!({"s": s, "bytes": bytes}));
    }
    // Accuracy against the exact surface (the splat centres lie on it): Chamfer distance and
    // F-score at τ = 0.01 and 0.02 (1 % and 2 % of the unit box).
    let truth: Vec<DVec3> = asset
        .positions
        .iter()
        .step_by(asset.len().div_ceil(20_000))
        .map(|p| DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect();
    let last = last.ok_or("no mesh")?;
    let mesh = &last.mesh;
    let s1 = score(mesh, |p| sdf(p).abs(), &truth, 20_000, 0.01, 5);
    let s2 = score(mesh, |p| sdf(p).abs(), &truth, 20_000, 0.02, 5);
    line(
        "accuracy",
        serde_json::json!({
            "chamfer": s1.chamfer, "accuracy": s1.accuracy, "completeness": s1.completeness,
            "fscore_0.01": s1.fscore, "fscore_0.02": s2.fscore,
        }),
    );
    line(
        "total",
        serde_json::json!({
            "s": crate::bench::median(totals), "runs": runs, "watertight": r.output.watertight,
            "rig_views": cfg.rig.view_count(), "rig_size": cfg.rig.size,
        }),
    );
    if let Some(dir) = &args.dump {
        let info = serde_json::json!({
            "case": case, "splats": asset.len(), "threads": threads, "cpu": features, "runs": runs,
        });
        dump(dir, &asset, &cfg, &sdf, &reports, info)
            .map_err(|e| format!("--dump {}: {e}", dir.display()))?;
        pipeline::write_outputs(&dir.join("asset"), &last, false)
            .map_err(|e| format!("--dump {}: {e}", dir.display()))?;
    }
    Ok(())
}

/// `--dump DIR` (module docs): the TSDF's inputs and the cleaned TSDF mesh, made again with the
/// stage functions (`rig::render_views`, the TSDF, `clean`) and checked against the timed runs, a
/// dense SDF grid with `mc::dense` timed on it, and `bench.json`.
fn dump(
    dir: &Path,
    asset: &SplatAsset,
    cfg: &MeshConfig,
    sdf: &Sdf,
    reports: &[MeshReport],
    mut info: serde_json::Value,
) -> Result<(), String> {
    let e = |e: lgaa_tensor::Error| e.to_string();
    std::fs::create_dir_all(dir).map_err(|e| format!("cannot create the folder: {e}"))?;
    let cameras = cfg.rig.cameras().map_err(e)?;
    let splats = rig::prepare_splats(asset, "bench").map_err(e)?;
    let views = rig::render_views(&splats, &cameras, &cfg.rig, || {}).map_err(e)?;
    let params = cfg.tsdf.params();
    let colors: Vec<Vec<u8>> = views.iter().map(|v| v.albedo_rgb8()).collect();
    let mut volume = ScalableTsdf::new(params).map_err(e)?;
    for (v, color) in views.iter().zip(&colors) {
        volume
            .integrate(&TsdfFrame {
                camera: &v.camera,
                depth: &v.depth,
                color,
            })
            .map_err(e)?;
    }
    let tsdf_mesh = volume.extract_mesh().map_err(e)?;
    let last = reports.last().ok_or("no run")?;
    let (v, f) = (tsdf_mesh.vertices.len(), tsdf_mesh.faces.len());
    if (v, f, volume.units())
        != (
            last.tsdf.stage.vertices,
            last.tsdf.stage.faces,
            last.tsdf.units,
        )
    {
        return Err(format!(
            "the TSDF mesh made again ({v} vertices, {f} faces, {} units) differs from the timed \
             run's ({}, {}, {})",
            volume.units(),
            last.tsdf.stage.vertices,
            last.tsdf.stage.faces,
            last.tsdf.units
        ));
    }
    let (cleaned, _) =
        clean::clean(&tsdf_mesh, cfg.clean.min_component_area_fraction).map_err(e)?;
    ply::write_mesh(dir.join("clean.ply"), &cleaned).map_err(e)?;
    for (k, cam) in cameras.iter().enumerate() {
        let text =
            serde_json::to_vec_pretty(&cam.to_gobjaverse_value()).map_err(|e| e.to_string())?;
        lgaa_mesh::write_atomic(&dir.join(format!("{k:03}.json")), &text).map_err(e)?;
    }

    // The dense grid: voxel centres of the units' bounding cube (the lattice Open3D's uniform
    // volume gets), the exact SDF over the truncation, clamped.
    let keys = volume.unit_keys();
    let res = params.unit_resolution;
    let unit_len = params.voxel * res as f64;
    let kmin = [0, 1, 2].map(|a| keys.iter().map(|k| k[a]).min().unwrap_or(0));
    let kmax = [0, 1, 2].map(|a| keys.iter().map(|k| k[a]).max().unwrap_or(0));
    let n = (0..3)
        .map(|a| (kmax[a] - kmin[a] + 1) as usize)
        .max()
        .unwrap_or(1)
        * res;
    let lattice = DVec3::new(kmin[0] as f64, kmin[1] as f64, kmin[2] as f64) * unit_len;
    let origin = lattice + DVec3::splat(0.5 * params.voxel);
    let trunc = params.trunc;
    let grid: Vec<f32> = {
        use rayon::prelude::*;
        (0..n * n * n)
            .into_par_iter()
            .map(|idx| {
                let (i, j, k) = (idx / (n * n), (idx / n) % n, idx % n);
                let p = origin + DVec3::new(i as f64, j as f64, k as f64) * params.voxel;
                (sdf(p) / trunc).clamp(-1.0, 1.0) as f32
            })
            .collect()
    };
    let march = || mc::dense(&grid, [n; 3], [params.voxel; 3], origin, 0.0);
    let dense = march().map_err(e)?; // warm-up
    let mut mc_s = vec![];
    for _ in 0..3 {
        let t = Instant::now();
        march().map_err(e)?;
        mc_s.push(t.elapsed().as_secs_f64());
    }

    let (nv, h, w) = (views.len(), cfg.rig.size, cfg.rig.size);
    let depth: Vec<f32> = views.iter().flat_map(|v| v.depth.iter().copied()).collect();
    let color: Vec<u8> = colors.concat();
    let intrinsics: Vec<f64> = cameras
        .iter()
        .flat_map(|c| [c.fx, c.fy, c.cx, c.cy])
        .collect();
    let r_cw: Vec<f64> = cameras
        .iter()
        .flat_map(|c| (0..3).flat_map(move |i| c.r_cw.row(i).to_array()))
        .collect();
    let t_cw: Vec<f64> = cameras.iter().flat_map(|c| c.t_cw.to_array()).collect();
    let unit_keys: Vec<i64> = keys.iter().flat_map(|k| k.map(i64::from)).collect();
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;
    fn view(dtype: Dtype, shape: Vec<usize>, data: &[u8]) -> Result<TensorView<'_>, String> {
        TensorView::new(dtype, shape, data).map_err(|e| e.to_string())
    }
    // Little-endian bytes, as safetensors stores them.
    fn le<T: Copy, const B: usize>(xs: &[T], f: fn(T) -> [u8; B]) -> Vec<u8> {
        xs.iter().flat_map(|x| f(*x)).collect()
    }
    let blobs = [
        le(&depth, f32::to_le_bytes),
        le(&intrinsics, f64::to_le_bytes),
        le(&r_cw, f64::to_le_bytes),
        le(&t_cw, f64::to_le_bytes),
        le(&unit_keys, i64::to_le_bytes),
        le(&grid, f32::to_le_bytes),
    ];
    let tensors = vec![
        ("depth", view(Dtype::F32, vec![nv, h, w], &blobs[0])?),
        ("color", view(Dtype::U8, vec![nv, h, w, 3], &color)?),
        ("intrinsics", view(Dtype::F64, vec![nv, 4], &blobs[1])?),
        ("r_cw", view(Dtype::F64, vec![nv, 3, 3], &blobs[2])?),
        ("t_cw", view(Dtype::F64, vec![nv, 3], &blobs[3])?),
        (
            "unit_keys",
            view(Dtype::I64, vec![keys.len(), 3], &blobs[4])?,
        ),
        ("sdf_grid", view(Dtype::F32, vec![n, n, n], &blobs[5])?),
    ];
    safetensors::tensor::serialize_to_file(tensors, None, &dir.join("views.safetensors"))
        .map_err(|e| format!("views.safetensors: {e}"))?;

    let med = |f: &dyn Fn(&MeshReport) -> Option<f64>| {
        let xs: Vec<f64> = reports.iter().filter_map(f).collect();
        if xs.is_empty() {
            serde_json::Value::Null
        } else {
            serde_json::json!(crate::bench::median(xs))
        }
    };
    let ours = serde_json::json!({
        "render": med(&|r| Some(r.render.s)),
        "tsdf": med(&|r| Some(r.tsdf.stage.s)),
        "clean": med(&|r| Some(r.clean.stage.s)),
        "hull": med(&|r| r.hull.as_ref().map(|h| h.s)),
        "remesh": med(&|r| r.remesh.as_ref().map(|m| m.stage.s)),
        "total": med(&|r| Some(r.total_s)),
        "mc_dense": crate::bench::median(mc_s),
    });
    let counts = serde_json::json!({
        "tsdf": {"V": v, "F": f, "units": volume.units()},
        "clean": {"V": cleaned.vertices.len(), "F": cleaned.faces.len()},
        "hull": last.hull.as_ref().map(|h| serde_json::json!({"V": h.vertices, "F": h.faces})),
        "mc_dense": {"V": dense.vertices.len(), "F": dense.faces.len()},
    });
    if let Some(o) = info.as_object_mut() {
        o.insert(
            "tsdf".into(),
            serde_json::to_value(&cfg.tsdf).map_err(|e| e.to_string())?,
        );
        o.insert("rig".into(), serde_json::json!({"views": nv, "size": h}));
        o.insert(
            "grid".into(),
            serde_json::json!({
                "n": n, "voxel": params.voxel, "lattice_origin": lattice.to_array(),
                "first_centre": origin.to_array(), "length": n as f64 * params.voxel,
                "values": "clamp(sdf / trunc, -1, 1)",
            }),
        );
        o.insert("counts".into(), counts);
        o.insert("ours_s".into(), ours);
    }
    let text = serde_json::to_vec_pretty(&info).map_err(|e| e.to_string())?;
    lgaa_mesh::write_atomic(&dir.join("bench.json"), &text).map_err(e)
}
