//! The rasterizer's WGSL (shaders/gs2d*.wgsl) in both compositions — the float-atomic and the
//! compare-and-swap gradient scatter, each after the engine's prelude — parses and validates with
//! naga (no GPU needed).

#![cfg(feature = "wgpu")]

#[test]
fn both_rasterizer_compositions_validate_with_naga() {
    let mut failures = vec![];
    for (name, source) in lgaa_render::gpu::families() {
        let module = match naga::front::wgsl::parse_str(&source) {
            Ok(m) => m,
            Err(e) => {
                failures.push(format!(
                    "{name}: parse error:\n{}",
                    e.emit_to_string(&source)
                ));
                continue;
            }
        };
        if let Err(e) = naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::all(),
        )
        .validate(&module)
        {
            failures.push(format!(
                "{name}: validation error:\n{}",
                e.emit_to_string(&source)
            ));
            continue;
        }
        for entry in [
            "project",
            "scan_block",
            "radix_scatter",
            "raster_forward",
            "raster_backward",
            "splat_backward",
        ] {
            if !module.entry_points.iter().any(|e| e.name == entry) {
                failures.push(format!("{name}: no entry point {entry}"));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}
