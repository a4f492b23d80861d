//! `lgaa bench mesh`: the geometry half of `lgaa mesh` on an analytic splat object, one JSON line
//! per stage (seconds, counts), one with the mesh's Chamfer distance and F-scores against the
//! object's exact surface, and one for the whole run, with the CPU features and thread count.
//! Default: `configs/mesh-tiny.toml` on the 262,144-splat sphere of radius 0.35 (the adapter's
//! output size); `--config configs/mesh.toml` times the paper's settings; `--case cube|capsule`
//! another object; `--set` overrides settings.

use glam::DVec3;
use lgaa_mesh::metrics::score;
use lgaa_mesh::pipeline;
use lgaa_render::scenes;

/// The tiny settings, built in (the same text as `configs/mesh-tiny.toml`).
const TINY_CONFIG: &str = include_str!("../configs/mesh-tiny.toml");

pub fn main(args: &crate::bench::BenchArgs) -> Result<(), String> {
    let cfg = match &args.config {
        Some(p) => crate::mesh_cmd::load_config(Some(std::path::Path::new(p)), &args.sets)?,
        None => {
            let (c, _): (pipeline::MeshConfig, _) = lgaa_train::config::from_toml(
                TINY_CONFIG,
                "built-in configs/mesh-tiny.toml",
                &args.sets,
            )
            .map_err(|e| e.to_string())?;
            c.validate().map_err(|e| e.to_string())?;
            c
        }
    };
    if std::env::var("RAYON_NUM_THREADS").is_err() {
        rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build_global()
            .map_err(|e| e.to_string())?;
    }
    let case = args.case.as_deref().unwrap_or("sphere");
    // Each object with its exact signed distance, to score the mesh against.
    type Sdf = Box<dyn Fn(DVec3) -> f64 + Sync>;
    let (asset, sdf): (_, Sdf) = match case {
        "sphere" => (
            scenes::sphere(262_144, 0.35),
            Box::new(|p: DVec3| p.length() - 0.35),
        ),
        "cube" => (
            scenes::cube(209, 0.3),
            Box::new(|p: DVec3| {
                let q = p.abs() - DVec3::splat(0.3);
                q.max(DVec3::ZERO).length() + q.max_element().min(0.0)
            }),
        ),
        "capsule" => (
            scenes::sphere_capsule(262_144, 0.3, 0.4, 0.12),
            Box::new(|p: DVec3| {
                (p.length() - 0.3).min(scenes::capsule_sdf(
                    p.into(),
                    [0.0; 3],
                    [0.4, 0.0, 0.0],
                    0.12,
                ))
            }),
        ),
        o => return Err(format!("--case {o}: expected sphere, cube or capsule")),
    };
    let runs = args.runs.unwrap_or(1) as usize;
    let features = crate::bench_io::cpu_features();
    let threads = rayon::current_num_threads();
    let mut totals = vec![];
    let mut last = None;
    let mut last_mesh = None;
    for _ in 0..runs {
        let r = pipeline::run(&asset, case, &cfg).map_err(|e| e.to_string())?;
        totals.push(r.report.total_s);
        last = Some(r.report);
        last_mesh = Some(r.mesh);
    }
    let r = last.ok_or("no run")?;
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
    // Accuracy against the exact surface (the splat centres lie on it): Chamfer distance and
    // F-score at τ = 0.01 and 0.02 (1 % and 2 % of the unit box).
    let truth: Vec<DVec3> = asset
        .positions
        .iter()
        .step_by(asset.len().div_ceil(20_000))
        .map(|p| DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect();
    let mesh = last_mesh.ok_or("no mesh")?;
    let s1 = score(&mesh, |p| sdf(p).abs(), &truth, 20_000, 0.01, 5);
    let s2 = score(&mesh, |p| sdf(p).abs(), &truth, 20_000, 0.02, 5);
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
    Ok(())
}
