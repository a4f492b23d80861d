//! UV unwrapping with Blender's "Smart UV Project" [paper]: [`smart`] cuts the surface into
//! charts of near-planar faces and projects them, [`pack`] arranges the charts in [0, 1]².
//! [`unwrap`] runs both and measures the result; [`UvAtlas::split_seams`] turns per-corner UVs
//! into the one-uv-per-vertex mesh the GLB holds.
//!
//! UVs follow glTF (see [`crate::textured`]): `v = 0` at the top image row. Charts are placed
//! in that frame directly, so nothing is flipped on export.

pub mod pack;
pub mod smart;

use crate::TriMesh;
use glam::{DVec2, DVec3};
use lgaa_tensor::{Error, Result};
use serde::{Deserialize, Serialize};

/// Settings of [`unwrap`] (the `[uv]` section of the mesh config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UvSettings {
    /// Blender's `angle_limit` in degrees (its default 66°).
    pub angle_limit_deg: f64,
    /// Empty texels around every chart at `texture_size` (Blender's default margin is 0; texture
    /// baking needs room to dilate into, so 2).
    pub margin_texels: f64,
    /// Side of the square textures the atlas is laid out for (a power of two).
    pub texture_size: usize,
}

impl Default for UvSettings {
    fn default() -> Self {
        UvSettings {
            angle_limit_deg: 66.0,
            margin_texels: 2.0,
            texture_size: 1024,
        }
    }
}

impl UvSettings {
    pub fn validate(&self) -> Result<()> {
        const WHAT: &str = "mesh config";
        if !(1.0..=89.0).contains(&self.angle_limit_deg) {
            return Err(Error::arg(
                WHAT,
                format!(
                    "uv.angle_limit_deg: {} is outside 1 to 89 degrees",
                    self.angle_limit_deg
                ),
            ));
        }
        if !self.texture_size.is_power_of_two() || !(16..=16384).contains(&self.texture_size) {
            return Err(Error::arg(
                WHAT,
                format!(
                    "uv.texture_size: {} is not a power of two from 16 to 16384",
                    self.texture_size
                ),
            ));
        }
        if !(0.0..=64.0).contains(&self.margin_texels) {
            return Err(Error::arg(
                WHAT,
                format!(
                    "uv.margin_texels: {} is outside 0 to 64",
                    self.margin_texels
                ),
            ));
        }
        Ok(())
    }
}

/// Per-corner UVs of a mesh and what the unwrap measured.
#[derive(Clone, Debug, PartialEq)]
pub struct UvAtlas {
    /// Per face, its corners' UVs.
    pub corner_uv: Vec<[DVec2; 3]>,
    /// Per face, its chart.
    pub chart_of_face: Vec<u32>,
    pub charts: usize,
    /// Projection axes found.
    pub axes: usize,
    /// UV units per world unit (one density for the whole surface).
    pub scale: f64,
    pub report: UvReport,
}

/// What `mesh.json` records of the unwrap.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UvReport {
    pub charts: usize,
    pub axes: usize,
    /// Covered UV area over the unit square.
    pub packing_efficiency: f64,
    /// Sander et al.'s L2 stretch of the parameterisation (1 = no stretch; area-normalised).
    pub stretch_l2: f64,
    /// Vertices after seams split them.
    pub vertices: usize,
    pub s: f64,
}

/// Smart UV Project of `mesh` (see the module doc).
pub fn unwrap(mesh: &TriMesh, settings: &UvSettings) -> Result<UvAtlas> {
    settings.validate()?;
    mesh.validate("mesh uv")?;
    if mesh.faces.is_empty() {
        return Err(Error::arg("mesh uv", "the mesh has no faces"));
    }
    let t = std::time::Instant::now();
    let charting = smart::charts(
        &mesh.vertices,
        &mesh.faces,
        settings.angle_limit_deg.to_radians(),
    );
    let points: Vec<Vec<DVec2>> = charting
        .charts
        .iter()
        .map(|c| c.uv.iter().flatten().copied().collect())
        .collect();
    let margin = settings.margin_texels / settings.texture_size as f64;
    let packing = pack::pack(&points, margin)?;
    let nf = mesh.faces.len();
    let mut corner_uv = vec![[DVec2::ZERO; 3]; nf];
    let mut chart_of_face = vec![0u32; nf];
    for (c, (chart, place)) in charting.charts.iter().zip(&packing.placements).enumerate() {
        for (&f, uv) in chart.faces.iter().zip(&chart.uv) {
            // Clamped against rounding at the margin-0 border only; placements keep charts inside.
            corner_uv[f as usize] =
                uv.map(|p| place.apply(p, packing.scale).clamp(DVec2::ZERO, DVec2::ONE));
            chart_of_face[f as usize] = c as u32;
        }
    }
    let mut atlas = UvAtlas {
        corner_uv,
        chart_of_face,
        charts: charting.charts.len(),
        axes: charting.axes.len(),
        scale: packing.scale,
        report: UvReport::default(),
    };
    atlas.report = UvReport {
        charts: atlas.charts,
        axes: atlas.axes,
        packing_efficiency: atlas.uv_area(),
        stretch_l2: stretch_l2(&mesh.vertices, &mesh.faces, &atlas.corner_uv),
        vertices: atlas.split_seams(mesh).source.len(),
        s: t.elapsed().as_secs_f64(),
    };
    Ok(atlas)
}

/// A mesh whose vertices are (position, uv) pairs.
#[derive(Clone, Debug, PartialEq)]
pub struct SplitMesh {
    pub positions: Vec<DVec3>,
    pub uvs: Vec<DVec2>,
    pub faces: Vec<[u32; 3]>,
    /// Per vertex, the vertex of the input mesh it came from.
    pub source: Vec<u32>,
}

impl UvAtlas {
    /// Total UV area of the faces (the packing efficiency, as the atlas is the unit square).
    pub fn uv_area(&self) -> f64 {
        self.corner_uv
            .iter()
            .map(|[a, b, c]| 0.5 * (*b - *a).perp_dot(*c - *a).abs())
            .sum()
    }

    /// One vertex per (input vertex, chart): within a chart a vertex has a single UV, so this is
    /// exactly the seam split. Vertices are numbered in order of first use by the faces.
    pub fn split_seams(&self, mesh: &TriMesh) -> SplitMesh {
        let mut index = std::collections::HashMap::new();
        let mut out = SplitMesh {
            positions: vec![],
            uvs: vec![],
            faces: Vec::with_capacity(mesh.faces.len()),
            source: vec![],
        };
        for (f, face) in mesh.faces.iter().enumerate() {
            let chart = self.chart_of_face[f];
            let mut tri = [0u32; 3];
            for k in 0..3 {
                let v = face[k];
                tri[k] = *index.entry((v, chart)).or_insert_with(|| {
                    out.positions.push(mesh.vertices[v as usize]);
                    out.uvs.push(self.corner_uv[f][k]);
                    out.source.push(v);
                    (out.source.len() - 1) as u32
                });
            }
            out.faces.push(tri);
        }
        out
    }
}

/// Sander et al. (2001)'s L2 stretch of a parameterisation, normalised so that a map that only
/// scales uniformly scores 1: `sqrt(Σ A_3d·L2(T)² / Σ A_3d) · sqrt(Σ A_uv / Σ A_3d)`, where
/// `L2(T)² = (|∂p/∂s|² + |∂p/∂t|²)/2` on triangle `T`. Faces with zero UV area are skipped (their
/// stretch is unbounded; a valid atlas has none of positive 3D area).
pub fn stretch_l2(vertices: &[DVec3], faces: &[[u32; 3]], corner_uv: &[[DVec2; 3]]) -> f64 {
    let (mut num, mut a3_sum, mut auv_sum) = (0.0, 0.0, 0.0);
    for (face, uv) in faces.iter().zip(corner_uv) {
        let [q1, q2, q3] = face.map(|i| vertices[i as usize]);
        let [p1, p2, p3] = *uv;
        let a2 = (p2 - p1).perp_dot(p3 - p1); // twice the signed UV area
        let a3 = 0.5 * (q2 - q1).cross(q3 - q1).length();
        if a2.abs() <= 1e-300 || a3 == 0.0 {
            continue;
        }
        let ss = (q1 * (p2.y - p3.y) + q2 * (p3.y - p1.y) + q3 * (p1.y - p2.y)) / a2;
        let st = (q1 * (p3.x - p2.x) + q2 * (p1.x - p3.x) + q3 * (p2.x - p1.x)) / a2;
        let l2sq = 0.5 * (ss.length_squared() + st.length_squared());
        num += a3 * l2sq;
        a3_sum += a3;
        auv_sum += 0.5 * a2.abs();
    }
    if a3_sum == 0.0 {
        return f64::NAN;
    }
    (num / a3_sum).sqrt() * (auv_sum / a3_sum).sqrt()
}

/// Area-weighted unit vertex normals (a vertex of no face, or of faces whose normals cancel, gets
/// +z so that every normal is unit length).
pub fn vertex_normals(vertices: &[DVec3], faces: &[[u32; 3]]) -> Vec<DVec3> {
    let mut acc = vec![DVec3::ZERO; vertices.len()];
    for f in faces {
        let [a, b, c] = f.map(|i| vertices[i as usize]);
        let n = (b - a).cross(c - a);
        for &i in f {
            acc[i as usize] += n;
        }
    }
    acc.into_iter()
        .map(|n| {
            let l = n.length();
            if l > 1e-300 {
                n / l
            } else {
                DVec3::Z
            }
        })
        .collect()
}
