//! The UV-mapped, textured mesh that the texture stages produce and the GLB exporter writes: one
//! vertex per (position, uv) corner — seams split vertices — with per-vertex normals and the two
//! PBR textures of glTF's metallic-roughness material.
//!
//! Conventions:
//! - positions and normals are in the project's z-up world (the GLB writer converts to y-up);
//!   faces are counter-clockwise seen from outside;
//! - `uv` follows glTF and [`crate::raster::texture`]: `u` along the image width, `v` along its
//!   height with `v = 0` at the **top** row, texel `k` of `N` centred at `(k + 0.5)/N`;
//! - `albedo` holds the sRGB-encoded base colour bytes (the splats' convention, and what glTF's
//!   `baseColorTexture` requires); `mr` is linear with G = roughness, B = metallic and R = 255
//!   (occlusion unused), glTF's packing.

use image::RgbImage;
use lgaa_tensor::{Error, Result};

/// A textured triangle mesh (see the module doc for the conventions).
#[derive(Clone, Debug, PartialEq)]
pub struct TexturedMesh {
    pub positions: Vec<[f32; 3]>,
    /// Unit normals, one per vertex.
    pub normals: Vec<[f32; 3]>,
    /// One per vertex, inside [0, 1]².
    pub uvs: Vec<[f32; 2]>,
    pub faces: Vec<[u32; 3]>,
    /// sRGB base colour.
    pub albedo: RgbImage,
    /// Linear; G roughness, B metallic, R 255.
    pub mr: RgbImage,
}

impl TexturedMesh {
    /// Checks what the writers and renderers rely on: one normal and one uv per position, finite
    /// values, unit normals (to 1e-3), uvs in [0, 1]², face indices in range with three distinct
    /// vertices, non-empty textures. `stage` names the caller in the error.
    pub fn validate(&self, stage: &'static str) -> Result<()> {
        let n = self.positions.len();
        if n == 0 || self.faces.is_empty() {
            return Err(Error::arg(
                stage,
                format!(
                    "the mesh is empty ({n} vertices, {} faces)",
                    self.faces.len()
                ),
            ));
        }
        if self.normals.len() != n || self.uvs.len() != n {
            return Err(Error::arg(
                stage,
                format!(
                    "{n} positions but {} normals and {} uvs: one of each per vertex",
                    self.normals.len(),
                    self.uvs.len()
                ),
            ));
        }
        if let Some(i) = self
            .positions
            .iter()
            .position(|p| !p.iter().all(|x| x.is_finite()))
        {
            return Err(Error::arg(
                stage,
                format!("vertex {i} is not finite: {:?}", self.positions[i]),
            ));
        }
        if let Some(i) = self.normals.iter().position(|v| {
            let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            !(l - 1.0).abs().le(&1e-3)
        }) {
            return Err(Error::arg(
                stage,
                format!("normal {i} is not unit length: {:?}", self.normals[i]),
            ));
        }
        if let Some(i) = self
            .uvs
            .iter()
            .position(|t| !t.iter().all(|x| (0.0..=1.0).contains(x)))
        {
            return Err(Error::arg(
                stage,
                format!("uv {i} is outside [0, 1]²: {:?}", self.uvs[i]),
            ));
        }
        crate::mesh::check_faces(stage, &self.faces, n)?;
        for (name, img) in [("albedo", &self.albedo), ("mr", &self.mr)] {
            if img.width() == 0 || img.height() == 0 {
                return Err(Error::arg(stage, format!("the {name} texture is empty")));
            }
        }
        Ok(())
    }
}
