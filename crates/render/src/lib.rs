//! `lgaa-render`: the differentiable 2D Gaussian Splatting (2DGS) rasterizer of LGAA, on the CPU
//! and (feature `wgpu`, on by default) on wgpu devices.
//!
//! - [`camera`]: OpenCV pinhole cameras (orbit, field of view, G-Objaverse JSON).
//! - [`splats`]: the per-splat parameters of one object, validated.
//! - [`raster`]: the tiled rasterizer (forward and exact analytic backward, f64 inside, rayon over
//!   (object, view, 16×16 tile) work items, deterministic for any thread count). Its module doc
//!   lists the rules (docs/facts.md §6).
//! - [`op`]: [`render_splats_batch`] (B objects × V views) and [`render_splats`] (one object), the
//!   rasterizer as one autodiff node over `Var`s.
//! - `gpu` (feature `wgpu`): the same op on wgpu, taken when the splat tensors live there (f32,
//!   WGSL kernels in `shaders/gs2d*.wgsl`).
//! - [`regularisers`]: depth distortion and normal consistency on the rendered images.
//! - [`ply`]: 3DGS-layout `.ply` read/write with the PBR properties.
//! - [`scenes`]: synthetic objects (the benchmark's splat sphere).
//! - [`oracle`]: a dense, deliberately simple reference renderer (generic over dual numbers for exact
//!   reference derivatives) used by the tests.

pub mod camera;
#[cfg(feature = "wgpu")]
pub mod gpu;
pub mod op;
pub mod oracle;
pub mod ply;
pub mod raster;
pub mod regularisers;
pub mod scenes;
pub mod splats;

pub use camera::Camera;
pub use op::{render, render_splats, render_splats_batch, RenderOutputs};
pub use ply::SplatAsset;
pub use raster::backward::{
    backward_view, backward_views, backward_views_with, SplatGrads, ViewGrads,
};
pub use raster::forward::{
    render_view, render_views, render_views_with, ViewImages, ViewJob, ViewState,
};
pub use raster::Budget;
pub use splats::Splats;
