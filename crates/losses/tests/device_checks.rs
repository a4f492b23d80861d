//! One behaviour on every device: BCE's input check gives the same verdict on wgpu as on the CPU
//! (judged at the next synchronisation, the training step's single read, instead of at once), and
//! `where` / `scatter_add` refuse operands on another device instead of moving them (the host-only
//! cube filter's refusal is `crates/shading/tests/device_checks.rs`).
//!
//! The GPU tests fail where no wgpu adapter exists (CI installs lavapipe).

#![cfg(feature = "wgpu")]

use lgaa_autodiff::Var;
use lgaa_losses::bce;
use lgaa_tensor::{DType, Device, Tensor};

/// A wgpu device of the test's own: a deferred verdict is reported by its device's next read, so
/// tests that provoke one must not share a device.
fn gpu() -> Device {
    Device::Wgpu(
        lgaa_tensor::wgpu::WgpuDevice::new()
            .expect("a wgpu adapter (CI installs lavapipe: mesa-vulkan-drivers)"),
    )
}

#[test]
fn bce_rejects_out_of_range_probabilities_on_every_device() {
    let dev = gpu();
    let y = Tensor::rand(2, 0.0, 1.0, &[3, 5], DType::F32, &Device::Cpu).unwrap();
    for (bad, what) in [(1.5f32, "above 1"), (-0.25, "below 0"), (f32::NAN, "NaN")] {
        let mut p = Tensor::rand(1, 0.05, 0.95, &[3, 5], DType::F32, &Device::Cpu)
            .unwrap()
            .to_vec::<f32>()
            .unwrap();
        p[7] = bad;
        p[11] = bad;
        let p = Tensor::from_vec(p, &[3, 5]).unwrap();
        let cpu = bce(&Var::constant(p.clone()), &Var::constant(y.clone()), None)
            .err()
            .unwrap_or_else(|| panic!("{what}: the CPU accepted it"))
            .to_string();
        assert!(
            cpu.contains("bce: probabilities") && cpu.contains("element 7"),
            "{what}: {cpu}"
        );
        // On the device the loss is recorded; the read that follows reports the same element.
        let loss = bce(
            &Var::constant(p.to_device(&dev).unwrap()),
            &Var::constant(y.to_device(&dev).unwrap()),
            None,
        )
        .unwrap();
        let e = loss
            .value()
            .to_vec_f64()
            .err()
            .unwrap_or_else(|| panic!("{what}: the device read accepted it"))
            .to_string();
        assert!(
            e.contains("bce: probabilities") && e.contains("element 7"),
            "{what}: {e}"
        );
    }
    // In range: both devices compute the same loss and the read succeeds.
    let p = Tensor::rand(3, 0.0, 1.0, &[3, 5], DType::F32, &Device::Cpu).unwrap();
    let want = bce(&Var::constant(p.clone()), &Var::constant(y.clone()), None)
        .unwrap()
        .value()
        .to_scalar_f64()
        .unwrap();
    let got = bce(
        &Var::constant(p.to_device(&dev).unwrap()),
        &Var::constant(y.to_device(&dev).unwrap()),
        None,
    )
    .unwrap()
    .value()
    .to_scalar_f64()
    .unwrap();
    assert!(
        (want - got).abs() <= 1e-6 * want.abs(),
        "cpu {want} vs wgpu {got}"
    );
}

#[test]
fn ops_refuse_operands_on_another_device_instead_of_moving_them() {
    let dev = gpu();
    // where / scatter_add with a mask, index or source on the other device.
    let x = Tensor::rand(5, 0.0, 1.0, &[4], DType::F32, &Device::Cpu).unwrap();
    let mask = x
        .cmp(
            &Tensor::full(0.5, &[], DType::F32, &Device::Cpu).unwrap(),
            lgaa_tensor::CmpOp::Gt,
        )
        .unwrap();
    let xd = x.to_device(&dev).unwrap();
    let e = Tensor::where_cond(&mask, &xd, &xd).unwrap_err().to_string();
    assert!(e.contains("where") && e.contains("to_device"), "{e}");
    assert!(Tensor::where_cond(&mask.to_device(&dev).unwrap(), &xd, &xd).is_ok());
    let idx = Tensor::from_vec(vec![0u32, 2], &[2]).unwrap();
    let src = Tensor::rand(6, 0.0, 1.0, &[2], DType::F32, &Device::Cpu).unwrap();
    let e = xd
        .scatter_add(&idx, &src.to_device(&dev).unwrap(), 0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("scatter_add") && e.contains("index"), "{e}");
    let e = x
        .scatter_add(&idx, &src.to_device(&dev).unwrap(), 0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("scatter_add") && e.contains("source"), "{e}");
}
