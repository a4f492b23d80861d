//! `lgaa mesh`: a splat asset to a watertight, UV-mapped, textured mesh (`lgaa_mesh::pipeline`),
//! and stages on their own on files (`tsdf`, `mc`, `hull`, `remesh`, `uv`, `export`), so each can
//! be run and checked against its reference on inputs written by other tools.
//!
//! View folders are what `lgaa render` writes: per view `NNN`, the camera `NNN.json` (G-Objaverse
//! format), `NNN_median_depth.exr` and `NNN_depth.exr` (median and expected planar camera depth in
//! the first channel, 0 where empty; alpha in A, and depth counts only where it is at least 0.5,
//! as in the pipeline),
//! `NNN_albedo.png`, `NNN_normal.exr` (unit world normal in RGB) and `NNN_alpha.png`.

use lgaa_mesh::pipeline::{self, MeshConfig, RemeshSection};
use lgaa_mesh::tsdf::{ScalableTsdf, TsdfFrame};
use lgaa_mesh::{hull, mc, npy, ply, TriMesh};
use lgaa_render::{Camera, SplatAsset};
use std::path::{Path, PathBuf};

/// The paper's settings, built in (the same text as `configs/mesh.toml`).
pub const DEFAULT_CONFIG: &str = include_str!("../configs/mesh.toml");

#[derive(clap::Args, Debug)]
#[command(args_conflicts_with_subcommands = true)]
pub struct MeshArgs {
    #[command(subcommand)]
    pub command: Option<MeshCommand>,
    /// The splats (3DGS-layout .ply, e.g. `lgaa generate`'s splats.ply)
    #[arg(long, value_name = "IN.ply")]
    pub splats: Option<PathBuf>,
    /// Output folder: mesh.ply, mesh.glb, albedo.png, mr.png, valid_mask.png, mesh.json,
    /// index.html when three.js is installed (and stages/ with --keep-stages)
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// TOML settings (default: the paper's, as configs/mesh.toml; configs/mesh-tiny.toml is the
    /// CPU/CI version)
    #[arg(long, value_name = "FILE.toml")]
    pub config: Option<PathBuf>,
    /// Override a setting: --set remesh.iters=50 (repeatable)
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Also write stages/{tsdf,clean,hull,remeshed}.ply
    #[arg(long)]
    pub keep_stages: bool,
    /// hull: convex hull + continuous remeshing (the paper; watertight, genus 0); tsdf: the
    /// cleaned TSDF mesh, for objects with holes or handles (overrides the config's `geometry`)
    #[arg(long, value_name = "hull|tsdf", value_parser = ["hull", "tsdf"])]
    pub geometry: Option<String>,
    /// `lgaa generate`'s output folder (generate.json with mv_cameras, mv_K.png): refine the
    /// textures against its MV images; without it the refinement is skipped (said in mesh.json)
    #[arg(long, value_name = "GEN_DIR")]
    pub mv: Option<PathBuf>,
    /// all: geometry and textures; geometry: stop after the mesh (overrides `textures`)
    #[arg(long, value_name = "all|geometry", value_parser = ["all", "geometry"])]
    pub stages: Option<String>,
}

#[derive(clap::Subcommand, Debug)]
pub enum MeshCommand {
    /// TSDF fusion of a view folder (NNN.json, NNN_median_depth.exr or NNN_depth.exr,
    /// NNN_albedo.png) into a mesh
    Tsdf {
        #[arg(long, value_name = "DIR")]
        views: PathBuf,
        #[arg(long, value_name = "mesh.ply")]
        out: PathBuf,
        #[arg(long, value_name = "M", default_value_t = 0.008)]
        voxel: f64,
        #[arg(long, value_name = "M", default_value_t = 0.02)]
        trunc: f64,
        /// Which depth to fuse: median (NNN_median_depth.exr) or expected (NNN_depth.exr)
        #[arg(long, value_name = "median|expected", default_value = "median", value_parser = ["median", "expected"])]
        depth: String,
    },
    /// Marching cubes on a dense 3D .npy volume (float32/64, axes x, y, z)
    Mc {
        #[arg(long, value_name = "V.npy")]
        volume: PathBuf,
        /// Grid spacing (one number, or sx,sy,sz)
        #[arg(long, value_name = "S")]
        spacing: String,
        /// World position of sample [0, 0, 0]
        #[arg(
            long,
            value_name = "X,Y,Z",
            default_value = "0,0,0",
            allow_hyphen_values = true
        )]
        origin: String,
        #[arg(
            long,
            value_name = "L",
            default_value_t = 0.0,
            allow_negative_numbers = true
        )]
        level: f32,
        #[arg(long, value_name = "mesh.ply")]
        out: PathBuf,
    },
    /// Convex hull of a mesh's (or point cloud's) vertices
    Hull {
        #[arg(value_name = "IN.ply")]
        input: PathBuf,
        #[arg(value_name = "OUT.ply")]
        output: PathBuf,
    },
    /// Continuous remeshing of a watertight mesh against normal and alpha maps (NNN.json,
    /// NNN_normal.exr, NNN_alpha.png)
    Remesh {
        #[arg(long, value_name = "IN.ply")]
        mesh: PathBuf,
        #[arg(long, value_name = "DIR")]
        targets: PathBuf,
        #[arg(long, value_name = "OUT.ply")]
        out: PathBuf,
        #[arg(long, value_name = "N", default_value_t = 100)]
        iters: usize,
        /// Views per step
        #[arg(long, value_name = "K", default_value_t = 8)]
        views_per_step: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// UV atlas of a mesh (Blender's Smart UV Project): OBJ with one vertex per (position, uv)
    Uv {
        #[arg(value_name = "IN.ply")]
        input: PathBuf,
        #[arg(value_name = "OUT.obj")]
        output: PathBuf,
        /// Smart UV Project's angle limit in degrees
        #[arg(long, value_name = "DEG", default_value_t = 66.0)]
        angle_limit: f64,
        /// Empty texels around every chart, at --size
        #[arg(long, value_name = "TEXELS", default_value_t = 2.0)]
        margin: f64,
        /// The texture size the margin is counted in (a power of two)
        #[arg(long, value_name = "N", default_value_t = 1024)]
        size: usize,
    },
    /// A textured binary glTF (.glb) from a UV-mapped OBJ (v/vt/vn faces, z-up) and its albedo
    /// (sRGB) and metallic-roughness (G roughness, B metallic) textures, power-of-two sides
    Export {
        #[arg(long, value_name = "IN.obj")]
        mesh: PathBuf,
        #[arg(long, value_name = "ALBEDO.png")]
        albedo: PathBuf,
        #[arg(long, value_name = "MR.png")]
        mr: PathBuf,
        #[arg(long, value_name = "OUT.glb")]
        out: PathBuf,
    },
}

fn s<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// The configuration: the file (or the built-in paper settings) with the overrides applied.
pub fn load_config(path: Option<&Path>, set: &[String]) -> Result<MeshConfig, String> {
    match path {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
            config_from_text(&text, &p.display().to_string(), set)
        }
        None => config_from_text(DEFAULT_CONFIG, "built-in configs/mesh.toml", set),
    }
}

/// A configuration from TOML text (`source` names it in errors), overrides applied, validated.
pub fn config_from_text(text: &str, source: &str, set: &[String]) -> Result<MeshConfig, String> {
    let (cfg, _): (MeshConfig, _) = lgaa_train::config::from_toml(text, source, set).map_err(s)?;
    cfg.validate().map_err(|e| format!("{source}: {e}"))?;
    Ok(cfg)
}

pub fn main(a: MeshArgs) -> Result<(), String> {
    match a.command {
        Some(c) => sub(c),
        None => {
            let splats = a
                .splats
                .ok_or("--splats IN.ply is required (or a sub-command)")?;
            let out = a.out.ok_or("--out DIR is required")?;
            let mut set = a.set.clone();
            if let Some(g) = &a.geometry {
                set.push(format!("geometry=\"{g}\""));
            }
            if let Some(st) = &a.stages {
                set.push(format!("textures={}", st == "all"));
            }
            let cfg = load_config(a.config.as_deref(), &set)?;
            let asset = SplatAsset::read_ply(&splats).map_err(s)?;
            let source = splats.display().to_string();
            let mv = match &a.mv {
                Some(dir) if cfg.textures => Some(lgaa_mesh::texturing::load_mv(dir).map_err(s)?),
                Some(_) => {
                    return Err(
                        "--mv refines textures, but the texture half is off (--stages \
                                geometry or textures = false)"
                            .into(),
                    )
                }
                None => {
                    if cfg.textures {
                        tracing::info!(
                            "no --mv: the textures are baked from the splats and not refined"
                        );
                    }
                    None
                }
            };
            run_and_write(&asset, &source, &cfg, mv.as_ref(), &out, a.keep_stages)
        }
    }
}

/// Runs the post-processing, writes its files into `out` and logs the outcome, with a warning per
/// MV view the mask guard skipped (`lgaa mesh` and `lgaa generate --mesh`).
pub fn run_and_write(
    asset: &SplatAsset,
    source: &str,
    cfg: &MeshConfig,
    mv: Option<&lgaa_mesh::texturing::MvImages>,
    out: &Path,
    keep_stages: bool,
) -> Result<(), String> {
    let result = pipeline::run_with(asset, source, cfg, mv).map_err(s)?;
    pipeline::write_outputs(out, &result, keep_stages).map_err(s)?;
    if let Some(r) = result
        .report
        .textures
        .as_ref()
        .and_then(|t| t.refine.as_ref())
    {
        for (v, iou) in &r.skipped_views {
            tracing::warn!(
                "MV view {v} skipped: its splat mask and the image's foreground overlap with IoU \
                 {iou:.2} < refine.min_mask_iou {}",
                cfg.refine.min_mask_iou
            );
        }
    }
    if result.textured.is_some() {
        // The browser page beside the asset, when three.js is installed (`lgaa view` says how).
        match crate::view_cmd::find_three() {
            Ok(_) => {
                let page = crate::view_cmd::write_viewer(out, &out.join("mesh.glb"), None)?;
                tracing::info!("viewer: open {} in a browser", page.display());
            }
            Err(e) => tracing::info!("no viewer page written: {e}"),
        }
    }
    let o = &result.report.output;
    tracing::info!(
        "{}: {} vertices, {} faces, watertight {}{}, {:.1} s",
        out.display(),
        o.vertices,
        o.faces,
        o.watertight,
        if result.textured.is_some() {
            ", textured mesh.glb"
        } else {
            ""
        },
        result.report.total_s
    );
    Ok(())
}

/// The views `NNN` of a folder that has `NNN.json`, in order.
fn view_ids(dir: &Path) -> Result<Vec<String>, String> {
    let rd = std::fs::read_dir(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut ids: Vec<String> = rd
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let n = e.file_name().to_string_lossy().to_string();
            let id = n.strip_suffix(".json")?;
            (!id.is_empty() && id.chars().all(|c| c.is_ascii_digit())).then(|| id.to_string())
        })
        .collect();
    ids.sort();
    if ids.is_empty() {
        return Err(format!(
            "{}: no view cameras (NNN.json) in the folder",
            dir.display()
        ));
    }
    Ok(ids)
}

fn read_exr(p: &Path) -> Result<image::Rgba32FImage, String> {
    Ok(image::open(p)
        .map_err(|e| format!("{}: {e}", p.display()))?
        .to_rgba32f())
}

fn read_png(p: &Path) -> Result<image::DynamicImage, String> {
    image::open(p).map_err(|e| format!("{}: {e}", p.display()))
}

fn camera(dir: &Path, id: &str, w: u32, h: u32) -> Result<Camera, String> {
    let p = dir.join(format!("{id}.json"));
    let text = std::fs::read_to_string(&p).map_err(|e| format!("{}: {e}", p.display()))?;
    Camera::from_gobjaverse_json(&text, w as usize, h as usize)
        .map_err(|e| format!("{}: {e}", p.display()))
}

fn same_size(p: &Path, got: (u32, u32), want: (u32, u32)) -> Result<(), String> {
    if got != want {
        return Err(format!(
            "{}: {}×{}, but the view's depth/normal map is {}×{}",
            p.display(),
            got.0,
            got.1,
            want.0,
            want.1
        ));
    }
    Ok(())
}

fn write(path: &Path, mesh: &TriMesh) -> Result<(), String> {
    ply::write_mesh(path, mesh).map_err(s)?;
    tracing::info!(
        "{}: {} vertices, {} faces",
        path.display(),
        mesh.vertices.len(),
        mesh.faces.len()
    );
    Ok(())
}

fn parse_triple(v: &str, what: &str) -> Result<[f64; 3], String> {
    let x: Vec<f64> = v
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("{what} `{v}`: expected numbers"))?;
    match x.as_slice() {
        [a] => Ok([*a; 3]),
        [a, b, c] => Ok([*a, *b, *c]),
        _ => Err(format!("{what} `{v}`: expected 1 or 3 numbers")),
    }
}

/// An 8-bit RGB texture (grey and alpha images are converted; alpha is dropped).
fn read_texture(path: &Path, what: &str) -> Result<image::RgbImage, String> {
    let img = image::open(path).map_err(|e| format!("{what} {}: {e}", path.display()))?;
    Ok(img.to_rgb8())
}

fn sub(c: MeshCommand) -> Result<(), String> {
    match c {
        MeshCommand::Uv {
            input,
            output,
            angle_limit,
            margin,
            size,
        } => {
            let m = ply::read_mesh(&input).map_err(s)?;
            let settings = lgaa_mesh::uv::UvSettings {
                angle_limit_deg: angle_limit,
                margin_texels: margin,
                texture_size: size,
            };
            let (uv, r) = lgaa_mesh::texturing::unwrap_to_uv_mesh(&m, &settings)
                .map_err(|e| format!("{}: {e}", input.display()))?;
            lgaa_mesh::obj::save_obj(&output, &uv).map_err(s)?;
            tracing::info!(
                "wrote {}: {} charts, packing {:.2}, stretch {:.3}, {} vertices",
                output.display(),
                r.charts,
                r.packing_efficiency,
                r.stretch_l2,
                uv.positions.len()
            );
            Ok(())
        }
        MeshCommand::Export {
            mesh,
            albedo,
            mr,
            out,
        } => {
            let geometry = lgaa_mesh::obj::load_obj(&mesh).map_err(s)?;
            let textured = geometry.textured(
                read_texture(&albedo, "--albedo")?,
                read_texture(&mr, "--mr")?,
            );
            lgaa_mesh::glb::save_glb(&out, &textured).map_err(|e| {
                format!(
                    "{e} (from --mesh {}, --albedo {}, --mr {})",
                    mesh.display(),
                    albedo.display(),
                    mr.display()
                )
            })?;
            tracing::info!(
                "wrote {} ({} vertices, {} faces)",
                out.display(),
                textured.positions.len(),
                textured.faces.len()
            );
            Ok(())
        }
        MeshCommand::Tsdf {
            views,
            out,
            voxel,
            trunc,
            depth: which,
        } => {
            let params = lgaa_mesh::tsdf::TsdfParams {
                voxel,
                trunc,
                ..Default::default()
            };
            let mut volume = ScalableTsdf::new(params).map_err(s)?;
            let ids = view_ids(&views)?;
            let mut bar = lgaa_progress::Progress::new("tsdf", ids.len() as u64).with_unit("views");
            for id in &ids {
                let dp = match which.as_str() {
                    "median" => views.join(format!("{id}_median_depth.exr")),
                    _ => views.join(format!("{id}_depth.exr")),
                };
                let depth = read_exr(&dp)?;
                let (w, h) = depth.dimensions();
                let cp = views.join(format!("{id}_albedo.png"));
                let color = read_png(&cp)?.to_rgb8();
                same_size(&cp, color.dimensions(), (w, h))?;
                let cam = camera(&views, id, w, h)?;
                // The pipeline's mask: no depth where alpha (A, as `lgaa render` writes it; 1 in a
                // file without alpha) is below 0.5.
                let d: Vec<f32> = depth
                    .pixels()
                    .map(|p| if p[3] >= 0.5 { p[0] } else { 0.0 })
                    .collect();
                volume
                    .integrate(&TsdfFrame {
                        camera: &cam,
                        depth: &d,
                        color: color.as_raw(),
                    })
                    .map_err(|e| format!("{}: {e}", dp.display()))?;
                bar.inc(1, "");
            }
            bar.finish("");
            let mesh = volume.extract_mesh().map_err(s)?;
            write(&out, &mesh)
        }
        MeshCommand::Mc {
            volume,
            spacing,
            origin,
            level,
            out,
        } => {
            let arr = npy::read(&volume).map_err(s)?;
            let dims: [usize; 3] = arr.shape.as_slice().try_into().map_err(|_| {
                format!(
                    "{}: shape {:?}, expected a 3D volume",
                    volume.display(),
                    arr.shape
                )
            })?;
            let spacing = parse_triple(&spacing, "--spacing")?;
            if spacing.iter().any(|x| !(*x > 0.0 && x.is_finite())) {
                return Err(format!("--spacing {spacing:?}: expected positive numbers"));
            }
            let o = parse_triple(&origin, "--origin")?;
            let mesh = mc::dense(&arr.data, dims, spacing, glam::DVec3::from(o), level)
                .map_err(|e| format!("{}: {e}", volume.display()))?;
            write(&out, &mesh)
        }
        MeshCommand::Hull { input, output } => {
            let m = ply::read_mesh(&input).map_err(s)?;
            let h =
                hull::convex_hull(&m.vertices).map_err(|e| format!("{}: {e}", input.display()))?;
            write(&output, &h)
        }
        MeshCommand::Remesh {
            mesh,
            targets,
            out,
            iters,
            views_per_step,
            seed,
        } => {
            let m = ply::read_mesh(&mesh).map_err(s)?;
            let topo = m.topology();
            if !topo.is_watertight() {
                return Err(format!(
                    "{}: remesh needs a watertight, manifold, consistently oriented mesh; this one \
                     has {} boundary, {} non-manifold and {} misoriented edges",
                    mesh.display(),
                    topo.boundary_edges,
                    topo.nonmanifold_edges,
                    topo.misoriented_edges
                ));
            }
            let ids = view_ids(&targets)?;
            let mut cams = vec![];
            let mut tgts = vec![];
            for id in &ids {
                let np = targets.join(format!("{id}_normal.exr"));
                let n = read_exr(&np)?;
                let (w, h) = n.dimensions();
                let ap = targets.join(format!("{id}_alpha.png"));
                let a = read_png(&ap)?.to_luma32f();
                same_size(&ap, a.dimensions(), (w, h))?;
                // The EXR holds unit normals (0 where empty), planar here.
                let hw = (w * h) as usize;
                let mut normal = vec![0.0f32; 3 * hw];
                for (i, px) in n.pixels().enumerate() {
                    for c in 0..3 {
                        normal[c * hw + i] = px[c];
                    }
                }
                let alpha: Vec<f32> = a.pixels().map(|p| p[0]).collect();
                let t = pipeline::encode_normal_alpha(&normal, &alpha);
                cams.push(camera(&targets, id, w, h)?);
                tgts.push(t);
            }
            let rs = RemeshSection {
                iters,
                size: cams[0].width,
                views_per_step: views_per_step.clamp(1, cams.len()),
                seed,
                ..Default::default()
            };
            let mut bar = lgaa_progress::Progress::new("remesh", iters as u64).with_unit("steps");
            let (res, report) = pipeline::remesh_to_targets(&m, &cams, &tgts, &rs, &mut |l| {
                bar.inc(1, &format!("loss {l:.4}"))
            })
            .map_err(|e| format!("{}: {e}", mesh.display()))?;
            bar.finish("");
            tracing::info!(
                "loss {:.4} → {:.4}",
                report.loss.first().copied().unwrap_or(f64::NAN),
                report.loss.last().copied().unwrap_or(f64::NAN)
            );
            write(&out, &res)
        }
    }
}
