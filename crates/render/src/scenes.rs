//! Synthetic objects for benchmarks, demos and tests.

use crate::ply::SplatAsset;

/// Golden angle `π(3 − √5)` of the Fibonacci lattice.
const GOLDEN_ANGLE: f64 = 2.399_963_229_728_653;

/// `n` splats tiling a sphere of `radius` centred at the origin: centres on a Fibonacci lattice
/// (`z_i = 1 − (2i + 1)/n`, azimuth `i·(golden angle)`), each disc tangent to the sphere (its normal
/// `R[:,2]` radial) with both scales `0.6 × √(4πr²/n)` (the lattice spacing, so neighbours overlap),
/// opacity 0.8, colour and albedo `(n + 1)/2` of the outward normal, metallic 0.2, roughness 0.6.
///
/// The 262,144-splat sphere of radius 0.5 is the size of the adapter's output (4 views × 256²
/// pixel-aligned splats) on a closed surface. `tests/reference/bench_gs2d_torch.py` builds the same
/// lattice.
pub fn sphere(n: usize, radius: f64) -> SplatAsset {
    let scale = 0.6 * (4.0 * std::f64::consts::PI * radius * radius / n.max(1) as f64).sqrt();
    let mut a = SplatAsset::default();
    for i in 0..n {
        let z = 1.0 - (2 * i + 1) as f64 / n as f64;
        let r = (1.0 - z * z).max(0.0).sqrt();
        let (s, c) = (i as f64 * GOLDEN_ANGLE).sin_cos();
        let nrm = [r * c, r * s, z];
        // The rotation taking +z to the normal: axis z × n = (−n_y, n_x, 0), w = 1 + n_z (normalised
        // by the renderer; non-zero since n_z > −1 on the lattice).
        a.quaternions
            .push([(1.0 + nrm[2]) as f32, -nrm[1] as f32, nrm[0] as f32, 0.0]);
        a.positions.push(nrm.map(|v| (radius * v) as f32));
        a.scales.push([scale as f32; 2]);
        a.opacity.push(0.8);
        let col = nrm.map(|v| (0.5 * (v + 1.0)) as f32);
        a.colour.push(col);
        a.albedo.push(col);
        a.metallic.push(0.2);
        a.roughness.push(0.6);
    }
    a
}
