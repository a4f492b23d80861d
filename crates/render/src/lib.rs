//! `lgaa-render`: the differentiable 2D Gaussian Splatting (2DGS) rasterizer of LGAA, on the CPU.
//!
//! - [`camera`]: OpenCV pinhole cameras (orbit, field of view, G-Objaverse JSON).
//! - [`splats`]: the per-splat parameters of one object, validated.
//! - [`raster`]: the tiled rasterizer (forward and exact analytic backward, f64 inside, rayon over
//!   16×16 tiles, deterministic for any thread count). Its module doc lists the rules (FACTS §6).
//! - [`op`]: [`render_splats`], the rasterizer as one autodiff node over `Var`s.
//! - [`regularisers`]: depth distortion and normal consistency on the rendered images.
//! - [`ply`]: 3DGS-layout `.ply` read/write with the PBR properties.
//! - [`scenes`]: synthetic objects (the benchmark's splat sphere).
//! - [`oracle`]: a dense, deliberately simple reference renderer (generic over dual numbers for exact
//!   reference derivatives) used by the tests.
//!
//! The API renders one object from several cameras; a batch of objects is a loop over objects.

pub mod camera;
pub mod op;
pub mod oracle;
pub mod ply;
pub mod raster;
pub mod regularisers;
pub mod scenes;
pub mod splats;

pub use camera::Camera;
pub use op::{render, render_splats, RenderOutputs};
pub use ply::SplatAsset;
pub use raster::backward::{backward_view, backward_view_into, SplatGrads, ViewGrads};
pub use raster::forward::{render_view, ViewImages, ViewState};
pub use splats::Splats;
