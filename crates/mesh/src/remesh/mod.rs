//! Continuous remeshing (Palfinger 2022, "Continuous remeshing for inverse rendering"): a
//! gradient-driven vertex optimizer that remeshes the surface after each step, so that the edge
//! length follows how fast the surface moves. A port of the semantics of the authors' PyTorch code
//! (Profactor/continuous-remeshing, `MeshOptimizer` and `remesh`) to plain index arrays in f64.
//!
//! # The step ([`MeshOptimizer::step`])
//!
//! Per vertex the optimizer keeps the position `v`, a first moment `m1` (3 components), a second
//! moment `m2` (a scalar: of the squared gradient norm), a relative speed `ν` and a reference edge
//! length `ℓ` (starting at `edge_len_lims[1]`; all equal in global mode). At step `t` (from 1),
//! with the gradient `g` of the loss with respect to `v`:
//!
//! 1. Neighbour means `v̄` over the mesh edges (and of `m1, m2, ν` where `gammas` smooth them:
//!    `m1 ← lerp(m1, m̄1, γ0)` and likewise `m2` with `γ1`, `ν` with `γ2`).
//! 2. Laplacian regularisation: `g ← g + laplacian_weight · ν · (v − v̄)`.
//! 3. From the second step on, `g` is clipped per component to `±grad_lim·|m1|`.
//! 4. `m1 ← lerp_unbiased(m1, g, β0)`, `m2 ← lerp_unbiased(m2, |g|², β1)` with
//!    `lerp_unbiased(a, b, w) = a·w·(1 − w^(t−1))/(1 − w^t) + b·(1 − w)/(1 − w^t)` (Adam's bias
//!    correction folded into the lerp).
//! 5. Velocity `u = m1/(√m2 + 1e-8)`; `ν ← |u|` (or `lerp_unbiased(ν, |u|, β2)` when `β2 ≠ 0`).
//! 6. `v ← v − lr · min(1, t·(1 − β0)/ramp) · ℓ · u`.
//! 7. Every `remesh_interval` steps: `ℓ ← clamp(ℓ · (1 + (ν̂ − nu_ref) · gain), edge_len_lims)` with
//!    `ν̂` the mean of `ν` over all vertices (global mode) or the vertex's own `ν`
//!    (`local_edgelen`), then a remesh pass.
//!
//! # The remesh pass ([`ops::remesh`])
//!
//! With `ℓmin = ℓ(1 − tol)` and `ℓmax = ℓ(1 + tol)` per vertex (an edge uses the mean of its two
//! endpoints'):
//!
//! 1. **Collapse** ([`collapse_edges`]): priority = face flag + shortness, shortness
//!    `max(0, 1 − l/ℓmin)`. A face is flagged when its normal opposes the sum of its corners' vertex
//!    normals, or its area is below `0.5·ℓmin²`; it hands the flag to its shortest edge with
//!    probability 0.8 and to each other edge with 0.1 (here a hash of the pass and the face, not
//!    a random draw: [`ops::face_edge_pick`]). Edges that are priority maxima in their
//!    neighbourhood and pass a connectivity check collapse to their midpoint.
//! 2. **Split** ([`split_edges`]) every edge longer than `ℓmax` at its midpoint, each face into 2–4.
//! 3. **Pack** ([`pack`]): drop unreferenced vertices.
//! 4. **Flip** ([`flip_edges`]) interior edges where that brings the four vertices' valences
//!    closer to 6, with a check against flipped normals.
//!
//! A new vertex (split) and a collapse survivor carry the average of the two vertices' state
//! (`m1, m2, ν, ℓ` and position), as the reference's packed vertex rows do.
//!
//! Differences from the reference, all in favour of reproducibility: ties in its unstable sorts go
//! to the stable order here (the same results wherever the reference's order was unambiguous), the
//! collapse-edge draw is the hash above, and everything is f64.
//!
//! # Frame
//!
//! The reference's edge-length limits assume a mesh inside the unit sphere: [`normalize`] moves the
//! bounding-box centre to the origin and divides by the largest vertex norm, and
//! [`Normalization::undo`] maps the result back.
//!
//! Defaults ([`RemeshSettings::default`]) are those of the reference's example script (which uses
//! a global edge length; the class itself defaults to a local one).

pub mod ops;
mod optimizer;

pub use ops::{
    calc_edges, collapse_edges, collapse_priorities, edge_to_face, flip_edges, pack, split_edges,
    Edges, RemeshCounts, VertexData,
};
pub use optimizer::{MeshOptimizer, VertexState};

use crate::TriMesh;
use glam::DVec3;
use lgaa_tensor::{Error, Result};

/// Hyper-parameters of [`MeshOptimizer`] (names and meaning as the reference's).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RemeshSettings {
    /// Step size, in units of the reference edge length.
    pub lr: f64,
    /// Decay of `m1`, `m2` (as Adam's) and of `ν` (0: no time smoothing of `ν`).
    pub betas: [f64; 3],
    /// Spatial smoothing of `m1`, `m2`, `ν` toward their neighbour means, in [0, 1].
    pub gammas: [f64; 3],
    /// Speed at which the reference edge length stays put.
    pub nu_ref: f64,
    /// Smallest and largest reference edge length.
    pub edge_len_lims: [f64; 2],
    /// Collapse below `ℓ(1 − tol)`, split above `ℓ(1 + tol)`.
    pub edge_len_tol: f64,
    /// Gain of the edge-length controller.
    pub gain: f64,
    pub laplacian_weight: f64,
    /// Learning-rate ramp; its width in steps is `ramp/(1 − β0)`.
    pub ramp: f64,
    /// Gradients are clipped to `grad_lim·|m1|`.
    pub grad_lim: f64,
    /// Remesh (and update `ℓ`) every this many steps.
    pub remesh_interval: usize,
    /// A reference edge length per vertex instead of one for the mesh.
    pub local_edgelen: bool,
}

impl Default for RemeshSettings {
    fn default() -> Self {
        RemeshSettings {
            lr: 0.3,
            betas: [0.8, 0.8, 0.0],
            gammas: [0.0; 3],
            nu_ref: 0.3,
            edge_len_lims: [0.01, 0.15],
            edge_len_tol: 0.5,
            gain: 0.2,
            laplacian_weight: 0.02,
            ramp: 1.0,
            grad_lim: 10.0,
            remesh_interval: 1,
            local_edgelen: false,
        }
    }
}

impl RemeshSettings {
    /// Checks the ranges the step relies on; the error names the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, want: &str, got: String| {
            Err(Error::arg(
                "remesh settings",
                format!("{field} must be {want}, got {got}"),
            ))
        };
        let pos = |x: f64| x.is_finite() && x > 0.0;
        let nonneg = |x: f64| x.is_finite() && x >= 0.0;
        if !pos(self.lr) {
            return bad("lr", "finite and > 0", self.lr.to_string());
        }
        for (k, &b) in self.betas.iter().enumerate() {
            if !(b.is_finite() && (0.0..1.0).contains(&b)) {
                return bad(&format!("betas[{k}]"), "in [0, 1)", b.to_string());
            }
        }
        for (k, &g) in self.gammas.iter().enumerate() {
            if !(g.is_finite() && (0.0..=1.0).contains(&g)) {
                return bad(&format!("gammas[{k}]"), "in [0, 1]", g.to_string());
            }
        }
        if !nonneg(self.nu_ref) {
            return bad("nu_ref", "finite and >= 0", self.nu_ref.to_string());
        }
        let [lo, hi] = self.edge_len_lims;
        if !(pos(lo) && pos(hi) && lo <= hi) {
            return bad(
                "edge_len_lims",
                "finite with 0 < min <= max",
                format!("{:?}", self.edge_len_lims),
            );
        }
        if !(self.edge_len_tol.is_finite() && (0.0..1.0).contains(&self.edge_len_tol)) {
            return bad("edge_len_tol", "in [0, 1)", self.edge_len_tol.to_string());
        }
        if !nonneg(self.gain) {
            return bad("gain", "finite and >= 0", self.gain.to_string());
        }
        if !nonneg(self.laplacian_weight) {
            return bad(
                "laplacian_weight",
                "finite and >= 0",
                self.laplacian_weight.to_string(),
            );
        }
        if !pos(self.ramp) {
            return bad("ramp", "finite and > 0", self.ramp.to_string());
        }
        if !pos(self.grad_lim) {
            return bad("grad_lim", "finite and > 0", self.grad_lim.to_string());
        }
        if self.remesh_interval == 0 {
            return bad("remesh_interval", ">= 1", "0".into());
        }
        Ok(())
    }
}

/// The similarity [`normalize`] applied: `normalised = (v − centre) / scale`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Normalization {
    pub centre: DVec3,
    pub scale: f64,
}

/// Moves the bounding-box centre to the origin and scales the farthest vertex to distance 1 (the
/// reference's `normalize_vertices`). A mesh without vertices, or all at one point, is returned
/// unchanged (scale 1).
pub fn normalize(mesh: &TriMesh) -> (TriMesh, Normalization) {
    let centre = mesh
        .bounds()
        .map_or(DVec3::ZERO, |(lo, hi)| (lo + hi) * 0.5);
    let r = mesh
        .vertices
        .iter()
        .map(|v| (*v - centre).length())
        .fold(0.0, f64::max);
    let scale = if r > 0.0 && r.is_finite() { r } else { 1.0 };
    let mut out = mesh.clone();
    for v in &mut out.vertices {
        *v = (*v - centre) / scale;
    }
    (out, Normalization { centre, scale })
}

impl Normalization {
    /// Maps a mesh in the normalised frame back to the original one.
    pub fn undo(&self, mesh: &TriMesh) -> TriMesh {
        let mut out = mesh.clone();
        for v in &mut out.vertices {
            *v = *v * self.scale + self.centre;
        }
        out
    }
}
