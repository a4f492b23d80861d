//! The rasterizer's WGSL (shaders/gs2d*.wgsl) in both compositions — the float-atomic and the
//! compare-and-swap gradient scatter, each after the engine's prelude — parses and validates with
//! naga (no GPU needed).

#![cfg(feature = "wgpu")]

#[test]
fn both_rasterizer_compositions_validate_with_naga() {
    let mut failures = vec![];
    for (name, source) in lgaa_render::gpu::families() {
        failures.extend(lgaa_tensor::wgpu::validate_wgsl(
            name,
            &source,
            &[
                "project",
                "scan_block",
                "radix_scatter",
                "raster_forward",
                "raster_backward",
                "splat_backward",
            ],
        ));
    }
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}
