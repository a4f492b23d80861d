//! The texture half of the post-processing, end to end: the watertight mesh → Smart UV atlas →
//! textures baked from the rig renders → (with the MV images) refined against them → a
//! [`TexturedMesh`]. Also the loader of the MV images `lgaa generate` writes.

use crate::bake::{bake, BakeReport, BakeSettings};
use crate::obj::UvMesh;
use crate::refine::{refine, RefineReport, RefineSettings, RefineTarget};
use crate::rig::{render_views, RigSettings, RigView};
use crate::uv::{unwrap, vertex_normals, SplitMesh, UvReport, UvSettings};
use crate::{TexturedMesh, TriMesh};
use lgaa_render::{Camera, Splats};
use lgaa_tensor::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// What `mesh.json` records of the texture half.
#[derive(Clone, Debug, Default, Serialize)]
pub struct TextureReport {
    pub uv: UvReport,
    pub bake: BakeReport,
    /// The refinement, when MV images were given.
    pub refine: Option<RefineReport>,
    /// Why the refinement did not run, when it did not.
    pub refine_skipped: Option<String>,
}

/// The MV images and their cameras, as `lgaa generate` writes them.
pub struct MvImages {
    pub cameras: Vec<Camera>,
    /// Per view `[3, H, W]` sRGB in [0, 1].
    pub images: Vec<Vec<f32>>,
    pub source: String,
}

/// Reads `dir/generate.json` (its `mv_cameras`: one G-Objaverse camera per view) and
/// `dir/mv_K.png`.
pub fn load_mv(dir: &Path) -> Result<MvImages> {
    let json_path = dir.join("generate.json");
    let shown = json_path.display().to_string();
    let text = std::fs::read_to_string(&json_path)
        .map_err(|e| Error::file(&shown, format!("cannot read it: {e}")))?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| Error::file(&shown, format!("not valid JSON: {e}")))?;
    let cams = v
        .get("mv_cameras")
        .and_then(|c| c.as_array())
        .ok_or_else(|| {
            Error::file(
                &shown,
                "no `mv_cameras` array: written by an lgaa older than the mesh stage; run `lgaa \
             generate` again",
            )
        })?;
    if cams.is_empty() {
        return Err(Error::file(&shown, "`mv_cameras` is empty"));
    }
    let mut out = MvImages {
        cameras: vec![],
        images: vec![],
        source: dir.display().to_string(),
    };
    for (k, c) in cams.iter().enumerate() {
        let p = dir.join(format!("mv_{k}.png"));
        let ps = p.display().to_string();
        let img = image::open(&p)
            .map_err(|e| Error::file(&ps, format!("cannot read the MV image {k}: {e}")))?
            .to_rgb8();
        let (w, h) = (img.width() as usize, img.height() as usize);
        let cam = Camera::from_gobjaverse_value(c, w, h)
            .map_err(|e| Error::file(&shown, format!("mv_cameras[{k}]: {e}")))?;
        let hw = w * h;
        let mut planar = vec![0f32; 3 * hw];
        for (i, px) in img.pixels().enumerate() {
            for ch in 0..3 {
                planar[ch * hw + i] = f32::from(px.0[ch]) / 255.0;
            }
        }
        out.cameras.push(cam);
        out.images.push(planar);
    }
    Ok(out)
}

/// The refinement targets: each MV image with the splats' alpha from its camera, and its
/// background colour estimated as the per-channel median of the pixels the splats leave empty
/// (alpha < 0.1; white if there are none).
pub fn refine_targets(splats: &Splats, mv: &MvImages) -> Result<Vec<RefineTarget>> {
    let settings = RigSettings::default();
    let mut targets = vec![];
    for (cam, image) in mv.cameras.iter().zip(&mv.images) {
        let view = render_views(splats, std::slice::from_ref(cam), &settings, || {})?
            .pop()
            .ok_or_else(|| Error::arg("mesh refine", "the renderer returned no view"))?;
        let hw = view.alpha.len();
        let background = [0, 1, 2].map(|c| {
            let mut v: Vec<f32> = (0..hw)
                .filter(|&i| view.alpha[i] < 0.1)
                .map(|i| image[c * hw + i])
                .collect();
            if v.is_empty() {
                return 1.0;
            }
            v.sort_by(f32::total_cmp);
            f64::from(v[v.len() / 2])
        });
        targets.push(RefineTarget {
            camera: *cam,
            image: image.clone(),
            alpha: view.alpha,
            background,
        });
    }
    Ok(targets)
}

/// The seam-split mesh with its per-vertex normals in the exchange layout (f32; what `lgaa mesh uv`
/// writes as OBJ and the GLB holds).
pub fn uv_mesh(split: &SplitMesh, normals: &[glam::DVec3]) -> UvMesh {
    let f32v = |v: glam::DVec3| v.to_array().map(|x| x as f32);
    UvMesh {
        positions: split.positions.iter().map(|&p| f32v(p)).collect(),
        normals: normals.iter().map(|&n| f32v(n)).collect(),
        uvs: split.uvs.iter().map(|u| [u.x as f32, u.y as f32]).collect(),
        faces: split.faces.clone(),
    }
}

/// The UV atlas of `mesh` as a [`UvMesh`] (seams split, area-weighted vertex normals of `mesh`).
pub fn unwrap_to_uv_mesh(mesh: &TriMesh, settings: &UvSettings) -> Result<(UvMesh, UvReport)> {
    let atlas = unwrap(mesh, settings)?;
    let split = atlas.split_seams(mesh);
    let vn = vertex_normals(&mesh.vertices, &mesh.faces);
    let normals: Vec<_> = split.source.iter().map(|&s| vn[s as usize]).collect();
    Ok((uv_mesh(&split, &normals), atlas.report))
}

/// Settings of the texture half.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TextureSettings {
    pub uv: UvSettings,
    pub bake: BakeSettings,
    pub refine: RefineSettings,
}

/// UV atlas, baked textures and (with `targets`) refinement of `mesh`. `tsdf_surface` is the
/// cleaned TSDF mesh (for the new-surface rule of baking), `views` the rig renders. Returns the
/// textured mesh, the bake's valid-texel mask and the report. `tick` gets the stage name after
/// each stage and refinement step.
pub fn texture(
    mesh: &TriMesh,
    tsdf_surface: &TriMesh,
    views: &[RigView],
    targets: Option<&[RefineTarget]>,
    settings: &TextureSettings,
    mut tick: impl FnMut(&'static str),
) -> Result<(TexturedMesh, image::GrayImage, TextureReport)> {
    let atlas = unwrap(mesh, &settings.uv)?;
    tick("uv");
    let baked = bake(
        mesh,
        &atlas,
        views,
        Some(tsdf_surface),
        settings.uv.texture_size,
        &settings.bake,
    )?;
    tick("bake");
    let split = atlas.split_seams(mesh);
    let vn = vertex_normals(&mesh.vertices, &mesh.faces);
    let normals: Vec<_> = split.source.iter().map(|&s| vn[s as usize]).collect();
    let mut report = TextureReport {
        uv: atlas.report.clone(),
        bake: baked.report.clone(),
        ..TextureReport::default()
    };
    let (albedo, mr) = match targets {
        Some(t) => {
            let r = refine(
                &split,
                &normals,
                &baked.albedo,
                &baked.mr,
                t,
                &settings.refine,
                |_, _| tick("refine"),
            )?;
            report.refine = Some(r.report);
            (r.albedo, r.mr)
        }
        None => {
            report.refine_skipped = Some("no MV images given (--mv)".into());
            (baked.albedo.clone(), baked.mr.clone())
        }
    };
    let textured = uv_mesh(&split, &normals).textured(albedo, mr);
    textured.validate("mesh textures")?;
    Ok((textured, baked.valid_mask, report))
}
