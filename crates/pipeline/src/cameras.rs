//! Cameras as the priors take them (docs/facts.md §1), for training and generation alike.

use lgaa_models::unet::idarb_pose;
use lgaa_render::Camera;
use lgaa_tensor::{Result, Tensor};

/// G-Objaverse's field of view (docs/facts.md §5).
pub const FOV: f64 = 0.6911;
/// Elevation of the generated views and the turntable, degrees.
pub const ELEVATION_DEG: f64 = 15.0;
/// Orbit radius of the generated views and the turntable.
pub const RADIUS: f64 = 2.0;

/// The priors' camera input: OpenGL-axes camera-to-world (`c2w_cv · diag(1, −1, −1, 1)`) with
/// unit-length translation, row-major.
pub fn prior_camera(cam: &Camera) -> [f32; 16] {
    let m = cam.camera_to_world();
    let flip = glam::DMat4::from_diagonal(glam::DVec4::new(1.0, -1.0, -1.0, 1.0));
    let mut gl = m * flip;
    let t = gl.w_axis.truncate();
    let n = t.length();
    if n > 0.0 {
        gl.w_axis = (t / n).extend(1.0);
    }
    let cols = gl.to_cols_array();
    let mut out = [0f32; 16];
    for r in 0..4 {
        for c in 0..4 {
            out[r * 4 + c] = cols[c * 4 + r] as f32;
        }
    }
    out
}

/// [`prior_camera`] of each camera of one object: `[1, V, 16]`.
pub fn prior_cameras(cams: &[Camera]) -> Result<Tensor> {
    let pc: Vec<f32> = cams.iter().flat_map(prior_camera).collect();
    Tensor::from_vec(pc, &[1, cams.len(), 16])
}

/// IDArb's CaPE poses `[1, V, 4]` of cameras (their real centres, z-up world).
pub fn idarb_poses(cams: &[Camera]) -> Result<Tensor> {
    let p: Vec<f32> = cams
        .iter()
        .flat_map(|c| {
            let o = c.centre();
            idarb_pose([o.x, o.y, o.z]).map(|x| x as f32)
        })
        .collect();
    Tensor::from_vec(p, &[1, cams.len(), 4])
}

/// `n` cameras on the orbit at [`ELEVATION_DEG`], azimuths `k·360°/n`, radius [`RADIUS`],
/// `size²` pixels, z-up.
pub fn orbit(n: usize, size: usize) -> Result<Vec<Camera>> {
    (0..n)
        .map(|k| {
            Camera::orbit(
                ELEVATION_DEG.to_radians(),
                2.0 * std::f64::consts::PI * k as f64 / n as f64,
                RADIUS,
                FOV,
                size,
                size,
            )
        })
        .collect()
}
