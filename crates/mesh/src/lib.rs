//! `lgaa-mesh`: the paper's post-processing (§3.4), from a 2DGS splat asset to a watertight,
//! UV-mapped, textured mesh.
//! The stages, in pipeline order (docs/mesh.md states the settings and the reference semantics):
//!
//! - [`rig`]: renders of the splats from the ring-and-poles camera rig (albedo, metallic,
//!   roughness, alpha, depth, world normal).
//! - [`tsdf`]: TSDF fusion of the rig's depth maps into a sparse voxel volume, as Open3D's
//!   `ScalableTSDFVolume` does it.
//! - [`mc`]: marching cubes on that volume (and on dense grids).
//! - [`clean`]: degenerate faces and small components removed.
//! - [`hull`]: the convex hull (f64 quickhull) that fills every hole.
//! - [`raster`]: a differentiable triangle rasterizer (rasterize, interpolate, texture, antialias)
//!   as autodiff custom ops.
//! - [`remesh`]: continuous remeshing (Palfinger 2022) of the hull against the splats' normal and
//!   alpha maps.
//! - [`pipeline`]: the whole geometry half, its configuration and its report (`mesh.json`).
//! - [`uv`]: Smart UV Project unwrapping and chart packing.
//! - [`bake`]: initial PBR textures unprojected from the rig renders, with the conservative prior.
//! - [`refine`]: the textures refined against the multi-view diffusion images inside the 2DGS masks.
//! - [`texturing`]: the texture half end to end (atlas, bake, refinement), and the MV images' loader.
//! - [`textured`]: the UV-mapped mesh with PBR textures that the texture half produces;
//!   [`glb`] writes it as binary glTF 2.0 and reads it back, [`obj`] carries its geometry (with
//!   uvs) between the texture stages as Wavefront OBJ.
//!
//! [`TriMesh`] is the indexed triangle mesh every stage passes on; [`ply`] reads and writes it.

pub mod bake;
pub mod clean;
pub mod glb;
pub mod hull;
pub mod mc;
pub mod mesh;
pub mod metrics;
pub mod npy;
pub mod obj;
pub mod pipeline;
pub mod ply;
pub mod raster;
pub mod refine;
pub mod remesh;
pub mod rig;
pub mod textured;
pub mod texturing;
pub mod tsdf;
pub mod uv;

pub use mesh::{Topology, TriMesh};
pub use textured::TexturedMesh;

use lgaa_tensor::{Error, Result};
use std::path::Path;

/// Writes `bytes` to `path` atomically: a temporary file beside it, then a rename, so a reader
/// (or a crash) never sees half a file; the temporary file is removed if anything fails.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let shown = path.display().to_string();
    let file_name = path
        .file_name()
        .ok_or_else(|| Error::file(&shown, "not a file path"))?;
    let tmp = path.with_file_name(format!(
        ".{}.tmp-{}",
        file_name.to_string_lossy(),
        std::process::id()
    ));
    let result = std::fs::write(&tmp, bytes)
        .map_err(|e| Error::Io {
            context: format!("writing {}", tmp.display()),
            source: e,
        })
        .and_then(|()| {
            std::fs::rename(&tmp, path).map_err(|e| Error::Io {
                context: format!("renaming {} to {shown}", tmp.display()),
                source: e,
            })
        });
    if result.is_err() {
        std::fs::remove_file(&tmp).ok();
    }
    result
}
