//! Continuous remeshing with its per-step rendering on wgpu (`remesh.device = "wgpu"`, lavapipe in
//! CI) against the same on the CPU: from a sphere of radius 0.45 toward normal-and-alpha targets of
//! one of radius 0.35, the per-iteration losses agree to f32 precision (the GPU path renders and
//! differentiates in f32, the CPU in f64; the remeshing decisions, made on the host from the
//! positions, come out the same), and the result is watertight. Prints a notice and passes where
//! no wgpu adapter exists.

#![cfg(feature = "wgpu")]

mod common;

use lgaa_autodiff::Var;
use lgaa_mesh::pipeline::{remesh_to_targets, RemeshDevice, RemeshSection};
use lgaa_render::Camera;
use lgaa_tensor::{Device, Tensor};

#[test]
fn remeshing_on_wgpu_follows_the_cpu() {
    if let Err(e) = Device::wgpu() {
        eprintln!("NOTICE: no wgpu adapter ({e}); skipping the wgpu remeshing test");
        return;
    }
    let cams: Vec<Camera> = (0..6)
        .map(|k| {
            Camera::orbit(
                (15.0 + 30.0 * (k % 2) as f64).to_radians(),
                (60.0 * k as f64).to_radians(),
                2.0,
                0.6911,
                64,
                64,
            )
            .unwrap()
        })
        .collect();
    // Targets: the CPU renderer's image of the smaller sphere, per view.
    let target_mesh = common::icosphere_mesh(3, 0.35);
    let flat: Vec<f64> = target_mesh
        .vertices
        .iter()
        .flat_map(|v| v.to_array())
        .collect();
    let pos = Var::constant(Tensor::from_vec(flat, &[target_mesh.vertices.len(), 3]).unwrap());
    let img = lgaa_mesh::raster::render_normals_alpha(&pos, &target_mesh.faces, &cams)
        .unwrap()
        .value()
        .to_vec::<f64>()
        .unwrap();
    let per = 4 * 64 * 64;
    let targets: Vec<Vec<f32>> = (0..cams.len())
        .map(|k| {
            img[k * per..(k + 1) * per]
                .iter()
                .map(|&x| x as f32)
                .collect()
        })
        .collect();
    let start = common::icosphere_mesh(2, 0.45);
    let run = |device| {
        let rs = RemeshSection {
            iters: 6,
            size: 64,
            views_per_step: 2,
            device,
            ..RemeshSection::default()
        };
        remesh_to_targets(&start, &cams, &targets, &rs, &mut |_| {}).unwrap()
    };
    let (cpu_mesh, cpu) = run(RemeshDevice::Cpu);
    let (gpu_mesh, gpu) = run(RemeshDevice::Wgpu);
    eprintln!("losses cpu {:?}\n       gpu {:?}", cpu.loss, gpu.loss);
    for (it, (a, b)) in cpu.loss.iter().zip(&gpu.loss).enumerate() {
        assert!(
            (a - b).abs() <= 1e-4 * a.abs() + 1e-6,
            "iteration {it}: cpu {a}, gpu {b}"
        );
    }
    assert!(gpu_mesh.topology().is_watertight());
    assert_eq!(
        gpu_mesh.faces.len(),
        cpu_mesh.faces.len(),
        "the remeshing decisions differ"
    );
    assert!(cpu.loss.last().unwrap() < &cpu.loss[0]);
}
