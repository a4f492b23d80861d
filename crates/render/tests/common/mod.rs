//! Shared helpers for the renderer tests: a seeded generator of small random scenes and loud
//! comparisons that report the worst element.
#![allow(dead_code)]

use lgaa_autodiff::Var;
use lgaa_render::oracle::Scene;
use lgaa_render::{Camera, RenderOutputs, Splats};

/// The seven images of [`RenderOutputs`], in order, and their names.
pub const OUT_NAMES: [&str; 7] = [
    "features",
    "alpha",
    "depth",
    "median_depth",
    "normal_cam",
    "normal_world",
    "distortion",
];

/// The six inputs of the render op, in order.
pub const IN_NAMES: [&str; 6] = [
    "positions",
    "quaternions",
    "scales",
    "opacity",
    "features",
    "background",
];

/// The images of `o` in [`OUT_NAMES`] order.
pub fn outputs(o: &RenderOutputs) -> [&Var; 7] {
    [
        &o.features,
        &o.alpha,
        &o.depth,
        &o.median_depth,
        &o.normal_cam,
        &o.normal_world,
        &o.distortion,
    ]
}

/// SplitMix64: a tiny seeded generator, so the scenes do not depend on another crate's RNG.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
    }
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform(1e-12, 1.0);
        let u2 = self.uniform(0.0, 1.0);
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// Flat parameters of a scene (layouts as `Splats`).
#[derive(Clone, Debug)]
pub struct Params {
    pub positions: Vec<f64>,
    pub quaternions: Vec<f64>,
    pub scales: Vec<f64>,
    pub opacity: Vec<f64>,
    pub features: Vec<f64>,
    pub channels: usize,
    pub background: Vec<f64>,
}

impl Params {
    pub fn splats(&self) -> Splats {
        Splats::new(
            &self.positions,
            &self.quaternions,
            &self.scales,
            &self.opacity,
            &self.features,
            self.channels,
            &self.background,
        )
        .expect("valid scene")
    }
    pub fn scene(&self) -> Scene<f64> {
        Scene {
            positions: self.positions.clone(),
            quaternions: self.quaternions.clone(),
            scales: self.scales.clone(),
            opacity: self.opacity.clone(),
            features: self.features.clone(),
            channels: self.channels,
            background: self.background.clone(),
        }
    }
}

/// `n` random splats in the object box [−0.5, 0.5]³ with scales in [lo, hi].
pub fn random_scene(
    seed: u64,
    n: usize,
    channels: usize,
    scale: (f64, f64),
    opacity: (f64, f64),
) -> Params {
    let mut r = Rng::new(seed);
    let mut p = Params {
        positions: vec![],
        quaternions: vec![],
        scales: vec![],
        opacity: vec![],
        features: vec![],
        channels,
        background: (0..channels.min(3)).map(|_| 0.0).collect(),
    };
    for _ in 0..n {
        for _ in 0..3 {
            p.positions.push(r.uniform(-0.4, 0.4));
        }
        for _ in 0..4 {
            p.quaternions.push(r.normal());
        }
        for _ in 0..2 {
            p.scales.push(r.uniform(scale.0, scale.1));
        }
        p.opacity.push(r.uniform(opacity.0, opacity.1));
        for _ in 0..channels {
            p.features.push(r.uniform(-1.0, 1.0));
        }
    }
    for b in p.background.iter_mut() {
        *b = r.uniform(0.0, 1.0);
    }
    p
}

pub fn orbit(e: f64, a: f64, w: usize, h: usize) -> Camera {
    Camera::orbit(e, a, 2.2, 0.7, w, h).expect("valid camera")
}

/// Asserts `|a − b| ≤ atol + rtol·|b|` everywhere, naming the worst element and both values.
pub fn assert_close(what: &str, a: &[f64], b: &[f64], atol: f64, rtol: f64) {
    assert_eq!(a.len(), b.len(), "{what}: lengths differ");
    let mut worst = (0usize, 0.0f64);
    for i in 0..a.len() {
        let excess = (a[i] - b[i]).abs() - (atol + rtol * b[i].abs());
        if !(excess <= worst.1) || !a[i].is_finite() {
            worst = (
                i,
                if excess.is_nan() || !a[i].is_finite() {
                    f64::INFINITY
                } else {
                    excess
                },
            );
        }
    }
    let i = worst.0;
    assert!(
        worst.1 <= 0.0,
        "{what}: element {i}: got {:.15e}, expected {:.15e} (|diff| {:.3e})",
        a[i],
        b[i],
        (a[i] - b[i]).abs()
    );
}
