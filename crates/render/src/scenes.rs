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
    let spacing = (4.0 * std::f64::consts::PI * radius * radius / n.max(1) as f64).sqrt();
    let samples: Vec<([f64; 3], [f64; 3])> = (0..n)
        .map(|i| {
            let z = 1.0 - (2 * i + 1) as f64 / n as f64;
            let r = (1.0 - z * z).max(0.0).sqrt();
            let (s, c) = (i as f64 * GOLDEN_ANGLE).sin_cos();
            let nrm = [r * c, r * s, z];
            (nrm.map(|v| radius * v), nrm)
        })
        .collect();
    from_surface(&samples, spacing)
}

/// Splats tiling a surface given as samples `(position, outward unit normal)` about `spacing`
/// apart: each a disc tangent to the surface with both scales `0.6 × spacing`, opacity 0.8, colour
/// and albedo `(n + 1)/2`, metallic 0.2, roughness 0.6 (as [`sphere`]).
pub fn from_surface(samples: &[([f64; 3], [f64; 3])], spacing: f64) -> SplatAsset {
    let scale = (0.6 * spacing) as f32;
    let mut a = SplatAsset::default();
    for (p, n) in samples {
        // The rotation taking +z to n: axis z × n, w = 1 + n_z; for n ≈ −z, a half turn about x.
        let q = if n[2] < -0.999_999 {
            [0.0, 1.0, 0.0, 0.0]
        } else {
            [(1.0 + n[2]) as f32, -n[1] as f32, n[0] as f32, 0.0]
        };
        a.quaternions.push(q);
        a.positions.push(p.map(|v| v as f32));
        a.scales.push([scale; 2]);
        a.opacity.push(0.8);
        let col = n.map(|v| (0.5 * (v + 1.0)) as f32);
        a.colour.push(col);
        a.albedo.push(col);
        a.metallic.push(0.2);
        a.roughness.push(0.6);
    }
    a
}

/// Splats on the surface of the axis-aligned cube `[−half, half]³`: a `per_edge × per_edge` grid of
/// cell centres on each face.
pub fn cube(per_edge: usize, half: f64) -> SplatAsset {
    let n = per_edge.max(1);
    let step = 2.0 * half / n as f64;
    let mut samples = Vec::with_capacity(6 * n * n);
    for axis in 0..3 {
        for sign in [-1.0, 1.0] {
            for i in 0..n {
                for j in 0..n {
                    let (a, b) = (
                        -half + (i as f64 + 0.5) * step,
                        -half + (j as f64 + 0.5) * step,
                    );
                    let mut p = [0.0; 3];
                    let mut nrm = [0.0; 3];
                    p[axis] = sign * half;
                    nrm[axis] = sign;
                    p[(axis + 1) % 3] = a;
                    p[(axis + 2) % 3] = b;
                    samples.push((p, nrm));
                }
            }
        }
    }
    from_surface(&samples, step)
}

/// The signed distance to the axis-aligned cube `[−half, half]³` ([`cube`]'s surface).
pub fn cube_sdf(p: [f64; 3], half: f64) -> f64 {
    let q = p.map(|x| x.abs() - half);
    let out = q.map(|x| x.max(0.0));
    (out[0] * out[0] + out[1] * out[1] + out[2] * out[2]).sqrt() + q[0].max(q[1]).max(q[2]).min(0.0)
}

/// The signed distance to [`sphere_capsule`]'s shape.
pub fn sphere_capsule_sdf(p: [f64; 3], r_sphere: f64, len: f64, r_capsule: f64) -> f64 {
    let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
    (r - r_sphere).min(capsule_sdf(p, [0.0; 3], [len, 0.0, 0.0], r_capsule))
}

/// The signed distance to a capsule: the segment `a → b` swept by a ball of `radius`.
pub fn capsule_sdf(p: [f64; 3], a: [f64; 3], b: [f64; 3], radius: f64) -> f64 {
    let ab = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let ap = [p[0] - a[0], p[1] - a[1], p[2] - a[2]];
    let dot = |u: [f64; 3], v: [f64; 3]| u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
    let t = (dot(ap, ab) / dot(ab, ab)).clamp(0.0, 1.0);
    let d = [ap[0] - t * ab[0], ap[1] - t * ab[1], ap[2] - t * ab[2]];
    dot(d, d).sqrt() - radius
}

/// A sphere of radius `r_sphere` at the origin joined with a capsule from the origin along +x to
/// `(len, 0, 0)` of radius `r_capsule` — a shape with a concave crease, unlike the convex
/// [`sphere`] and [`cube`]. About `n` splats: Fibonacci samples on each part, those inside the
/// other part dropped. Its signed distance is [`sphere_capsule_sdf`].
pub fn sphere_capsule(n: usize, r_sphere: f64, len: f64, r_capsule: f64) -> SplatAsset {
    let a = [0.0; 3];
    let b = [len, 0.0, 0.0];
    let area_s = 4.0 * std::f64::consts::PI * r_sphere * r_sphere;
    let area_c = 4.0 * std::f64::consts::PI * r_capsule * r_capsule
        + 2.0 * std::f64::consts::PI * r_capsule * len;
    let spacing = ((area_s + area_c) / n.max(1) as f64).sqrt();
    let mut samples = vec![];
    let ns = ((area_s / (spacing * spacing)).round() as usize).max(1);
    for i in 0..ns {
        let z = 1.0 - (2 * i + 1) as f64 / ns as f64;
        let r = (1.0 - z * z).max(0.0).sqrt();
        let (s, c) = (i as f64 * GOLDEN_ANGLE).sin_cos();
        let nrm = [r * c, r * s, z];
        let p = nrm.map(|v| v * r_sphere);
        if capsule_sdf(p, a, b, r_capsule) > 0.0 {
            samples.push((p, nrm));
        }
    }
    // The capsule's cylinder on a (length, angle) grid and its end cap on a Fibonacci hemisphere.
    let rings = ((len / spacing).round() as usize).max(1);
    let around = ((2.0 * std::f64::consts::PI * r_capsule / spacing).round() as usize).max(3);
    for i in 0..rings {
        let x = (i as f64 + 0.5) * len / rings as f64;
        for k in 0..around {
            let (s, c) = (2.0 * std::f64::consts::PI * (k as f64 + 0.5) / around as f64).sin_cos();
            let nrm = [0.0, c, s];
            let p = [x, r_capsule * c, r_capsule * s];
            if (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() > r_sphere {
                samples.push((p, nrm));
            }
        }
    }
    let nc = ((2.0 * std::f64::consts::PI * r_capsule * r_capsule / (spacing * spacing)).round()
        as usize)
        .max(1);
    for i in 0..nc {
        // A hemisphere towards +x: x-component of the normal in (0, 1].
        let nx = 1.0 - (i as f64 + 0.5) / nc as f64;
        let r = (1.0 - nx * nx).max(0.0).sqrt();
        let (s, c) = (i as f64 * GOLDEN_ANGLE).sin_cos();
        let nrm = [nx, r * c, r * s];
        let p = [
            len + r_capsule * nrm[0],
            r_capsule * nrm[1],
            r_capsule * nrm[2],
        ];
        samples.push((p, nrm));
    }
    from_surface(&samples, spacing)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signed_distances_of_exact_points() {
        // Cube: the centre, a face, an edge's outside, a corner's outside (closed forms).
        let cases = [
            ([0.0, 0.0, 0.0], -0.3),
            ([0.3, 0.1, -0.2], 0.0),
            ([0.5, 0.0, 0.1], 0.2),
            ([0.6, 0.7, 0.0], (0.3f64 * 0.3 + 0.4 * 0.4).sqrt()),
            ([-0.4, 0.4, 0.4], (3.0f64 * 0.01).sqrt()),
        ];
        for (p, want) in cases {
            assert!((cube_sdf(p, 0.3) - want).abs() < 1e-12, "{p:?}");
        }
        // Sphere + capsule (sphere 0.3, capsule to x = 0.4 of radius 0.12): inside the sphere,
        // on the capsule's cylinder, beyond its cap, above the sphere.
        let cases = [
            ([0.0, 0.0, 0.0], -0.3),
            ([0.35, 0.12, 0.0], 0.0),
            ([0.62, 0.0, 0.0], 0.1),
            ([0.0, 0.0, 0.5], 0.2),
        ];
        for (p, want) in cases {
            assert!(
                (sphere_capsule_sdf(p, 0.3, 0.4, 0.12) - want).abs() < 1e-12,
                "{p:?}"
            );
        }
    }
}
