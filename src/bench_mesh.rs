//! `lgaa bench mesh`: the geometry half of `lgaa mesh` on an analytic splat object, one JSON line
//! per stage (seconds, counts) and one for the whole run, with the CPU features and thread count.
//! Default: `configs/mesh-tiny.toml` on the 262,144-splat sphere of radius 0.35 (the adapter's
//! output size); `--config configs/mesh.toml` times the paper's settings; `--case cube|capsule`
//! another object; `--set` overrides settings.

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
    let asset = match case {
        "sphere" => scenes::sphere(262_144, 0.35),
        "cube" => scenes::cube(209, 0.3),
        "capsule" => scenes::sphere_capsule(262_144, 0.3, 0.4, 0.12),
        o => return Err(format!("--case {o}: expected sphere, cube or capsule")),
    };
    let runs = args.runs.unwrap_or(1) as usize;
    let features = crate::bench_io::cpu_features();
    let threads = rayon::current_num_threads();
    let mut totals = vec![];
    let mut last = None;
    for _ in 0..runs {
        let r = pipeline::run(&asset, case, &cfg).map_err(|e| e.to_string())?;
        totals.push(r.report.total_s);
        last = Some(r.report);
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
    line(
        "total",
        serde_json::json!({
            "s": crate::bench::median(totals), "runs": runs, "watertight": r.output.watertight,
            "rig_views": cfg.rig.view_count(), "rig_size": cfg.rig.size,
        }),
    );
    Ok(())
}
