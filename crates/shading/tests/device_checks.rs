//! One behaviour on every device: the host-only cube filter refuses a device tensor instead of
//! reading it back and returning a CPU one (environments are filtered on the CPU, then moved).
//!
//! The GPU test fails where no wgpu adapter exists (CI installs lavapipe).

#![cfg(feature = "wgpu")]

use lgaa_autodiff::Var;
use lgaa_shading::{cube::SphericalFilter, filter_cube};
use lgaa_tensor::{DType, Device, Tensor};
use std::sync::Arc;

#[test]
fn filter_cube_refuses_device_tensors_instead_of_moving_them() {
    // A device of the test's own, as every wgpu check that provokes an error uses.
    let dev = Device::Wgpu(
        lgaa_tensor::wgpu::WgpuDevice::new()
            .expect("a wgpu adapter (CI installs lavapipe: mesa-vulkan-drivers)"),
    );
    let f = Arc::new(SphericalFilter::irradiance(4));
    let cube = Tensor::rand(4, 0.0, 1.0, &[6, 4, 4, 3], DType::F32, &Device::Cpu).unwrap();
    assert!(filter_cube(&f, &Var::constant(cube.clone())).is_ok());
    let e = filter_cube(&f, &Var::constant(cube.to_device(&dev).unwrap()))
        .expect_err("refused")
        .to_string();
    assert!(e.contains("filter_cube") && e.contains("to_device"), "{e}");
}
