//! The geometry half of the post-processing, end to end: splats → rig renders → TSDF fusion →
//! marching cubes → clean-up → convex hull → continuous remeshing → a watertight mesh, with its
//! configuration ([`MeshConfig`], TOML with unknown keys rejected) and its report ([`MeshReport`],
//! written as `mesh.json`).
//!
//! Remeshing, as the paper describes it, refines the hull against "normal maps and alpha maps from
//! the 2DGS". The encoding (that of the reference's normals renderer): the target of a view is
//! `[0.5·(n + 1)·α, α]` per pixel, with `n` the splats' unit world normal and `α` their alpha; the
//! mesh's image is `[0.5·(n_mesh + 1), 1]` on covered pixels and 0 elsewhere, antialiased at
//! silhouettes; the loss is the mean absolute difference over the 4 channels and every pixel. Each
//! iteration draws `views_per_step` rig views (seeded, without repetition) and takes one optimizer
//! step with that loss's gradient. The optimizer works in the frame of the hull normalised into the
//! unit sphere (its edge-length limits are in that frame); the gradient is mapped into it by the
//! normalisation's scale.
//!
//! `geometry = "tsdf"` skips the hull and remeshing and returns the cleaned TSDF mesh: the only
//! path for objects of higher genus, which a hull cannot represent (beyond the paper).

use crate::bake::BakeSettings;
use crate::clean::{clean, CleanReport};
use crate::refine::RefineSettings;
use crate::remesh::{normalize, MeshOptimizer, RemeshSettings};
use crate::rig::{prepare_splats, render_views, RigSettings, RigView};
use crate::texturing::{self, MvImages, TextureReport, TextureSettings};
use crate::tsdf::{ScalableTsdf, TsdfFrame, TsdfParams};
use crate::uv::UvSettings;
use crate::{hull, ply, raster, TexturedMesh, Topology, TriMesh};
use glam::DVec3;
use lgaa_autodiff::Var;
use lgaa_render::{SplatAsset, Splats};
use lgaa_tensor::{Error, Result, Tensor};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

/// TSDF fusion settings (the `[tsdf]` section).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TsdfSection {
    /// Voxel edge (the paper: 0.008).
    pub voxel: f64,
    /// Truncation distance (the paper: 0.02).
    pub trunc: f64,
    /// Voxels per unit edge (Open3D's default 16).
    pub unit_resolution: usize,
    /// Every this many pixels allocate units (Open3D's default 4).
    pub depth_stride: usize,
    /// Depths beyond this are ignored.
    pub depth_max: f64,
}

impl Default for TsdfSection {
    fn default() -> Self {
        let p = TsdfParams::default();
        TsdfSection {
            voxel: p.voxel,
            trunc: p.trunc,
            unit_resolution: p.unit_resolution,
            depth_stride: p.depth_stride,
            depth_max: p.depth_max,
        }
    }
}

impl TsdfSection {
    pub fn params(&self) -> TsdfParams {
        TsdfParams {
            voxel: self.voxel,
            trunc: self.trunc,
            unit_resolution: self.unit_resolution,
            depth_stride: self.depth_stride,
            depth_max: self.depth_max,
        }
    }
}

/// Clean-up settings (the `[clean]` section).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CleanSection {
    /// Connected components with less than this fraction of the total area are dropped.
    pub min_component_area_fraction: f64,
}

impl Default for CleanSection {
    fn default() -> Self {
        CleanSection {
            min_component_area_fraction: 0.01,
        }
    }
}

/// Remeshing settings (the `[remesh]` section; the optimizer's in `[remesh.optimizer]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RemeshSection {
    /// Optimizer steps (the paper: 100).
    pub iters: usize,
    /// Target and mesh image size in pixels.
    pub size: usize,
    /// Rig views per step.
    pub views_per_step: usize,
    /// Seed of the view mini-batches.
    pub seed: u64,
    /// Where the per-step rendering and its gradient run: "cpu" (f64) or "wgpu" (f32, the
    /// rasterizer's kernels on the GPU); the optimizer and the remeshing stay on the host.
    #[serde(default)]
    pub device: RemeshDevice,
    pub optimizer: RemeshSettings,
}

/// `remesh.device`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RemeshDevice {
    #[default]
    Cpu,
    Wgpu,
}

impl RemeshDevice {
    /// The engine device (the process-wide wgpu device for `Wgpu`).
    pub fn device(self) -> Result<lgaa_tensor::Device> {
        match self {
            RemeshDevice::Cpu => Ok(lgaa_tensor::Device::Cpu),
            #[cfg(feature = "wgpu")]
            RemeshDevice::Wgpu => lgaa_tensor::Device::wgpu(),
            #[cfg(not(feature = "wgpu"))]
            RemeshDevice::Wgpu => Err(Error::arg(
                "mesh config",
                "remesh.device = \"wgpu\": this build has no wgpu (cargo feature `wgpu` of lgaa-mesh)",
            )),
        }
    }
}

impl Default for RemeshSection {
    fn default() -> Self {
        RemeshSection {
            iters: 100,
            size: 256,
            views_per_step: 8,
            seed: 0,
            device: RemeshDevice::Cpu,
            optimizer: RemeshSettings::default(),
        }
    }
}

/// Which mesh the geometry half returns.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Geometry {
    /// The paper's path: convex hull, then continuous remeshing (genus 0, watertight).
    #[default]
    Hull,
    /// The cleaned TSDF mesh (keeps holes and handles; not necessarily watertight).
    Tsdf,
}

/// The whole configuration (`configs/mesh.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeshConfig {
    pub geometry: Geometry,
    pub rig: RigSettings,
    pub tsdf: TsdfSection,
    pub clean: CleanSection,
    pub remesh: RemeshSection,
    /// Run the texture half (UV atlas, baking, refinement with MV images); `false` stops after
    /// the geometry.
    #[serde(default = "yes")]
    pub textures: bool,
    #[serde(default)]
    pub uv: UvSettings,
    #[serde(default)]
    pub bake: BakeSettings,
    #[serde(default)]
    pub refine: RefineSettings,
}

fn yes() -> bool {
    true
}

impl Default for MeshConfig {
    fn default() -> Self {
        MeshConfig {
            geometry: Geometry::default(),
            rig: RigSettings::default(),
            tsdf: TsdfSection::default(),
            clean: CleanSection::default(),
            remesh: RemeshSection::default(),
            textures: true,
            uv: UvSettings::default(),
            bake: BakeSettings::default(),
            refine: RefineSettings::default(),
        }
    }
}

impl MeshConfig {
    /// The texture half's settings.
    pub fn texture_settings(&self) -> TextureSettings {
        TextureSettings {
            uv: self.uv.clone(),
            bake: self.bake.clone(),
            refine: self.refine.clone(),
        }
    }

    /// Checks every field; errors name it.
    pub fn validate(&self) -> Result<()> {
        self.rig.validate()?;
        self.tsdf.params().validate()?;
        let f = self.clean.min_component_area_fraction;
        if !(0.0..1.0).contains(&f) {
            return Err(Error::arg(
                "mesh config",
                format!("clean.min_component_area_fraction: {f} is outside [0, 1)"),
            ));
        }
        let r = &self.remesh;
        if !(1..=8192).contains(&r.size) {
            return Err(Error::arg(
                "mesh config",
                format!("remesh.size: {} is outside 1 to 8192 pixels", r.size),
            ));
        }
        if r.views_per_step == 0 || r.views_per_step > self.rig.view_count() {
            return Err(Error::arg(
                "mesh config",
                format!(
                    "remesh.views_per_step: {} is outside 1 to the rig's {} views",
                    r.views_per_step,
                    self.rig.view_count()
                ),
            ));
        }
        r.optimizer.validate()?;
        self.uv.validate()?;
        self.bake.validate()?;
        self.refine.validate()
    }
}

/// What one stage did.
#[derive(Clone, Debug, Default, Serialize)]
pub struct StageReport {
    pub s: f64,
    #[serde(rename = "V")]
    pub vertices: usize,
    #[serde(rename = "F")]
    pub faces: usize,
}

/// `mesh.json`: the settings, per-stage counts and seconds, and the result's topology.
#[derive(Clone, Debug, Default, Serialize)]
pub struct MeshReport {
    pub version: String,
    pub input: String,
    pub settings: MeshConfig,
    pub render: RenderReport,
    pub tsdf: TsdfReport,
    pub clean: CleanStage,
    pub hull: Option<StageReport>,
    pub remesh: Option<RemeshReport>,
    pub output: OutputReport,
    /// The texture half (absent with `textures = false`).
    pub textures: Option<TextureReport>,
    pub total_s: f64,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct RenderReport {
    pub s: f64,
    pub views: usize,
    pub size: usize,
    /// Fraction of rig pixels with depth (alpha ≥ the threshold).
    pub covered_fraction: f64,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct TsdfReport {
    #[serde(flatten)]
    pub stage: StageReport,
    pub units: usize,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct CleanStage {
    #[serde(flatten)]
    pub stage: StageReport,
    #[serde(flatten)]
    pub removed: CleanReport,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct RemeshReport {
    #[serde(flatten)]
    pub stage: StageReport,
    pub iters: usize,
    /// The reference edge length at the end, in the mesh's world units.
    pub final_ref_len: f64,
    /// The loss of every iteration.
    pub loss: Vec<f64>,
    /// Render targets at `remesh.size` (seconds, included in `s`).
    pub targets_s: f64,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct OutputReport {
    #[serde(rename = "V")]
    pub vertices: usize,
    #[serde(rename = "F")]
    pub faces: usize,
    pub watertight: bool,
    pub euler: i64,
    pub components: usize,
    pub area: f64,
    pub volume: f64,
}

/// The result of [`run`].
pub struct MeshResult {
    pub mesh: TriMesh,
    pub report: MeshReport,
    /// The intermediate meshes by stage name (`tsdf`, `clean`, `hull`, `remeshed`).
    pub stages: Vec<(&'static str, TriMesh)>,
    /// The UV-mapped, textured mesh and the bake's valid-texel mask (with `textures = true`).
    pub textured: Option<(TexturedMesh, image::GrayImage)>,
}

fn secs(t: Instant) -> f64 {
    t.elapsed().as_secs_f64()
}

fn stage(mesh: &TriMesh, t: Instant) -> StageReport {
    StageReport {
        s: secs(t),
        vertices: mesh.vertices.len(),
        faces: mesh.faces.len(),
    }
}

/// Work units of the progress bar: rig views, the remeshing targets and iterations, one per other
/// stage.
fn work_units(cfg: &MeshConfig) -> u64 {
    let remesh = match cfg.geometry {
        Geometry::Hull => cfg.rig.view_count() + cfg.remesh.iters + 1,
        Geometry::Tsdf => 0,
    };
    let textures = if cfg.textures {
        2 + cfg.refine.steps
    } else {
        0
    };
    (cfg.rig.view_count() + 2 + remesh + textures) as u64
}

/// Runs the post-processing on `asset` (`source` names it in errors and the report) without MV
/// images: the geometry half, then (with `textures = true`) the atlas and the baked textures.
pub fn run(asset: &SplatAsset, source: &str, cfg: &MeshConfig) -> Result<MeshResult> {
    run_with(asset, source, cfg, None)
}

/// [`run`], and with `mv` the texture refinement against those MV images.
pub fn run_with(
    asset: &SplatAsset,
    source: &str,
    cfg: &MeshConfig,
    mv: Option<&MvImages>,
) -> Result<MeshResult> {
    cfg.validate()?;
    let splats = prepare_splats(asset, source)?;
    let t_all = Instant::now();
    let mut bar = lgaa_progress::Progress::new("mesh", work_units(cfg)).with_unit("steps");
    let mut report = MeshReport {
        version: env!("CARGO_PKG_VERSION").to_string(),
        input: source.to_string(),
        settings: cfg.clone(),
        ..Default::default()
    };
    let mut stages = vec![];

    let t = Instant::now();
    let cameras = cfg.rig.cameras()?;
    let views = render_views(&splats, &cameras, &cfg.rig, || bar.inc(1, "render"))?;
    let covered: usize = views.iter().map(RigView::covered).sum();
    let pixels = views.len() * cfg.rig.size * cfg.rig.size;
    report.render = RenderReport {
        s: secs(t),
        views: views.len(),
        size: cfg.rig.size,
        covered_fraction: covered as f64 / pixels as f64,
    };
    if covered == 0 {
        return Err(Error::arg(
            "mesh render",
            format!(
                "{source}: no rig view sees the object (every pixel has alpha < {})",
                cfg.rig.alpha_threshold
            ),
        ));
    }

    let t = Instant::now();
    let tsdf_mesh = fuse(&views, &cfg.tsdf.params(), &mut report.tsdf.units)?;
    report.tsdf.stage = stage(&tsdf_mesh, t);
    bar.inc(1, "tsdf");
    if tsdf_mesh.faces.is_empty() {
        return Err(Error::arg(
            "mesh tsdf",
            format!(
                "{source}: TSDF fusion found no surface ({} units, voxel {})",
                report.tsdf.units, cfg.tsdf.voxel
            ),
        ));
    }

    let t = Instant::now();
    let (cleaned, removed) = clean(&tsdf_mesh, cfg.clean.min_component_area_fraction)?;
    report.clean = CleanStage {
        stage: stage(&cleaned, t),
        removed,
    };
    bar.inc(1, "clean");
    stages.push(("tsdf", tsdf_mesh));
    let tsdf_surface = cleaned.clone();

    let mesh = match cfg.geometry {
        Geometry::Tsdf => {
            stages.push(("clean", cleaned.clone()));
            cleaned
        }
        Geometry::Hull => {
            let t = Instant::now();
            let hull = hull::convex_hull(&cleaned.vertices)?;
            report.hull = Some(stage(&hull, t));
            bar.inc(1, "hull");
            stages.push(("clean", cleaned));
            let (mesh, r) = remesh_against_splats(&splats, &views, &hull, cfg, &mut bar)?;
            report.remesh = Some(r);
            stages.push(("hull", hull));
            stages.push(("remeshed", mesh.clone()));
            mesh
        }
    };
    let textured = if cfg.textures {
        let targets = match mv {
            Some(mv) => Some(texturing::refine_targets(&splats, mv)?),
            None => None,
        };
        let (tm, valid, r) = texturing::texture(
            &mesh,
            &tsdf_surface,
            &views,
            targets.as_deref(),
            &cfg.texture_settings(),
            |stage| bar.inc(1, stage),
        )?;
        report.textures = Some(r);
        Some((tm, valid))
    } else {
        None
    };
    bar.finish("done");
    let topo = mesh.topology();
    report.output = output_report(&mesh, &topo);
    report.total_s = secs(t_all);
    Ok(MeshResult {
        mesh,
        report,
        stages,
        textured,
    })
}

fn output_report(mesh: &TriMesh, topo: &Topology) -> OutputReport {
    OutputReport {
        vertices: mesh.vertices.len(),
        faces: mesh.faces.len(),
        watertight: topo.is_watertight(),
        euler: topo.euler(),
        components: topo.components,
        area: mesh.area(),
        volume: mesh.signed_volume(),
    }
}

/// TSDF fusion of the rig's depth and albedo, then marching cubes; `units` gets the volume's size.
pub fn fuse(views: &[RigView], params: &TsdfParams, units: &mut usize) -> Result<TriMesh> {
    let mut volume = ScalableTsdf::new(*params)?;
    for v in views {
        let color = v.albedo_rgb8();
        volume.integrate(&TsdfFrame {
            camera: &v.camera,
            depth: &v.depth,
            color: &color,
        })?;
    }
    *units = volume.units();
    volume.extract_mesh()
}

/// The remeshing targets of one view: `[4, H, W]`, `[0.5·(n+1)·α, α]`.
pub fn normal_alpha_target(view: &RigView) -> Vec<f32> {
    encode_normal_alpha(&view.normal, &view.alpha)
}

/// `[0.5·(n+1)·α, α]` as `[4, H, W]` from a unit normal map `[3, H, W]` (0 where empty) and an
/// alpha map `[H, W]`.
pub fn encode_normal_alpha(normal: &[f32], alpha: &[f32]) -> Vec<f32> {
    let hw = alpha.len();
    let mut t = vec![0.0f32; 4 * hw];
    for (i, &a) in alpha.iter().enumerate() {
        for c in 0..3 {
            t[c * hw + i] = 0.5 * (normal[c * hw + i] + 1.0) * a;
        }
        t[3 * hw + i] = a;
    }
    t
}

/// `k` distinct view indices out of `n` for iteration `iter` (a partial Fisher–Yates shuffle driven
/// by the counter-based generator, so the draw depends only on the seed and the iteration).
pub fn draw_views(seed: u64, iter: usize, n: usize, k: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..n).collect();
    for i in 0..k.min(n) {
        let r = lgaa_tensor::rng::bits(seed, ((iter as u64) << 20) | i as u64);
        let j = i + (r % (n - i) as u64) as usize;
        idx.swap(i, j);
    }
    idx.truncate(k.min(n));
    idx
}

/// Continuous remeshing of `hull` against the splats' normal and alpha renders from the rig at
/// `remesh.size` (the rig's own renders `rig_views` when that is the rig's size).
pub fn remesh_against_splats(
    splats: &Splats,
    rig_views: &[RigView],
    hull: &TriMesh,
    cfg: &MeshConfig,
    bar: &mut lgaa_progress::Progress,
) -> Result<(TriMesh, RemeshReport)> {
    let t = Instant::now();
    let cameras = cfg.rig.cameras_at(cfg.remesh.size)?;
    let rendered;
    let views = if cfg.remesh.size == cfg.rig.size {
        bar.inc(rig_views.len() as u64, "remesh targets");
        rig_views
    } else {
        rendered = render_views(splats, &cameras, &cfg.rig, || bar.inc(1, "remesh targets"))?;
        &rendered
    };
    let targets: Vec<Vec<f32>> = views.iter().map(normal_alpha_target).collect();
    let targets_s = secs(t);
    let (mesh, mut report) = remesh_to_targets(hull, &cameras, &targets, &cfg.remesh, &mut |l| {
        bar.inc(1, &format!("remesh loss {l:.4}"))
    })?;
    report.targets_s = targets_s;
    report.stage.s += targets_s;
    Ok((mesh, report))
}

/// Continuous remeshing of `mesh` (watertight) against per-view `[4, H, W]` targets
/// ([`normal_alpha_target`]) seen by `cameras` (all of the targets' size); `tick` gets each
/// iteration's loss.
pub fn remesh_to_targets(
    mesh: &TriMesh,
    cameras: &[lgaa_render::Camera],
    targets: &[Vec<f32>],
    rs: &RemeshSection,
    tick: &mut dyn FnMut(f64),
) -> Result<(TriMesh, RemeshReport)> {
    let t = Instant::now();
    let Some(first) = cameras.first() else {
        return Err(Error::arg("mesh remesh", "no target views"));
    };
    let (h, w) = (first.height, first.width);
    if targets.len() != cameras.len() {
        return Err(Error::arg(
            "mesh remesh",
            format!("{} targets for {} cameras", targets.len(), cameras.len()),
        ));
    }
    for (k, (c, tg)) in cameras.iter().zip(targets).enumerate() {
        if !c.same_size(first) || tg.len() != 4 * h * w {
            return Err(Error::arg(
                "mesh remesh",
                format!("target view {k} is not {w}×{h} like view 0"),
            ));
        }
    }
    let device = rs.device.device()?;
    // f64 on the CPU; the GPU kernels are f32.
    let dtype = if device.is_cpu() {
        lgaa_tensor::DType::F64
    } else {
        lgaa_tensor::DType::F32
    };
    let on_device = |t: Tensor| t.to_dtype(dtype)?.to_device(&device);
    let (normalised, frame) = normalize(mesh);
    let mut opt = MeshOptimizer::new(&normalised, rs.optimizer.clone())?;
    let per_step = rs.views_per_step.min(cameras.len());
    let mut losses = Vec::with_capacity(rs.iters);
    for it in 0..rs.iters {
        let pick = draw_views(rs.seed, it, cameras.len(), per_step);
        let cams: Vec<_> = pick.iter().map(|&k| cameras[k]).collect();
        let mut target = Vec::with_capacity(pick.len() * 4 * h * w);
        for &k in &pick {
            target.extend(targets[k].iter().map(|x| *x as f64));
        }
        let world: Vec<f64> = opt
            .vertices()
            .iter()
            .flat_map(|v| {
                let p = *v * frame.scale + frame.centre;
                [p.x, p.y, p.z]
            })
            .collect();
        let n = opt.vertices().len();
        let pos = Var::param(on_device(Tensor::from_vec(world, &[n, 3])?)?);
        let img = raster::render_normals_alpha(&pos, opt.faces(), &cams)?;
        let target = Var::constant(on_device(Tensor::from_vec(
            target,
            &[pick.len(), 4, h, w],
        )?)?);
        let loss = img.sub(&target)?.abs()?.mean_all()?;
        let l = loss.value().to_vec_f64()?[0];
        if !l.is_finite() {
            return Err(Error::arg(
                "mesh remesh",
                format!("iteration {it}: the loss is {l}"),
            ));
        }
        losses.push(l);
        let grads = loss.backward()?;
        let g = match grads.get(&pos) {
            Some(g) => g.to_vec_f64()?,
            None => vec![0.0; 3 * n],
        };
        // Into the normalised frame: v_world = scale·v + centre.
        let g: Vec<DVec3> = g
            .chunks_exact(3)
            .map(|c| DVec3::new(c[0], c[1], c[2]) * frame.scale)
            .collect();
        opt.step(&g)?;
        tick(l);
    }
    let out = frame.undo(&opt.mesh());
    let report = RemeshReport {
        stage: stage(&out, t),
        iters: rs.iters,
        final_ref_len: opt.ref_len() * frame.scale,
        loss: losses,
        targets_s: 0.0,
    };
    Ok((out, report))
}

/// Writes `mesh.ply`, `mesh.json` and, with `keep_stages`, `stages/{tsdf,clean,hull,remeshed}.ply`
/// into `out` (created if missing); every file is written atomically.
pub fn write_outputs(out: &Path, result: &MeshResult, keep_stages: bool) -> Result<()> {
    let mkdir = |d: &Path| {
        std::fs::create_dir_all(d)
            .map_err(|e| Error::file(d.display(), format!("cannot create the folder: {e}")))
    };
    mkdir(out)?;
    ply::write_mesh(out.join("mesh.ply"), &result.mesh)?;
    if keep_stages {
        let dir = out.join("stages");
        mkdir(&dir)?;
        for (name, m) in &result.stages {
            ply::write_mesh(dir.join(format!("{name}.ply")), m)?;
        }
    }
    if let Some((tm, valid)) = &result.textured {
        for (name, img) in [("albedo.png", &tm.albedo), ("mr.png", &tm.mr)] {
            write_png(
                &out.join(name),
                img.as_raw(),
                img.width(),
                img.height(),
                image::ExtendedColorType::Rgb8,
            )?;
        }
        write_png(
            &out.join("valid_mask.png"),
            valid.as_raw(),
            valid.width(),
            valid.height(),
            image::ExtendedColorType::L8,
        )?;
        crate::glb::save_glb(out.join("mesh.glb"), tm)?;
    }
    let json = serde_json::to_vec_pretty(&result.report)
        .map_err(|e| Error::arg("mesh", format!("cannot encode mesh.json: {e}")))?;
    crate::write_atomic(&out.join("mesh.json"), &json)
}

/// Encodes an 8-bit PNG in memory and writes it atomically.
pub fn write_png(
    path: &Path,
    data: &[u8],
    width: u32,
    height: u32,
    color: image::ExtendedColorType,
) -> Result<()> {
    let mut bytes = vec![];
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut bytes),
        data,
        width,
        height,
        color,
    )
    .map_err(|e| Error::file(path.display(), format!("cannot encode the PNG: {e}")))?;
    crate::write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn view_draws_are_distinct_seeded_and_cover_every_view() {
        let mut seen = vec![0usize; 26];
        for it in 0..200 {
            let d = draw_views(7, it, 26, 8);
            assert_eq!(d.len(), 8);
            let mut s = d.clone();
            s.sort();
            s.dedup();
            assert_eq!(s.len(), 8, "iteration {it}: repeated view in {d:?}");
            assert_eq!(d, draw_views(7, it, 26, 8));
            for k in d {
                seen[k] += 1;
            }
        }
        // 1600 draws over 26 views: each ~61.5 times; a uniform draw stays well within 30..100.
        assert!(seen.iter().all(|&c| (30..100).contains(&c)), "{seen:?}");
        assert_ne!(draw_views(7, 0, 26, 8), draw_views(8, 0, 26, 8));
    }

    #[test]
    fn targets_encode_normal_and_alpha() {
        let cam = lgaa_render::Camera::orbit(0.0, 0.0, 2.0, 0.7, 2, 1).unwrap();
        let v = RigView {
            camera: cam,
            albedo: vec![0.0; 6],
            metallic: vec![0.0; 2],
            roughness: vec![0.0; 2],
            alpha: vec![1.0, 0.5],
            depth: vec![1.0, 0.0],
            normal: vec![1.0, 0.0, 0.0, -1.0, 0.0, 0.0],
        };
        let t = normal_alpha_target(&v);
        // Pixel 0: n = (1, 0, 0), α = 1 → (1, 0.5, 0.5, 1); pixel 1: n = (0, −1, 0), α = 0.5 →
        // (0.25, 0, 0.25, 0.5).
        assert_eq!(t, vec![1.0, 0.25, 0.5, 0.0, 0.5, 0.25, 1.0, 0.5]);
    }
}
