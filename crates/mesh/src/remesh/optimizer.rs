//! The optimizer step and the per-vertex state it keeps (see the module docs of [`super`]).

use super::ops::{self, calc_edges, VertexData};
use super::RemeshSettings;
use crate::TriMesh;
use glam::DVec3;
use lgaa_tensor::{Error, Result};

/// A vertex and its optimizer state: Adam-like first moment `m1` (per axis) and second moment
/// `m2` (of the squared gradient norm), relative speed `nu`, and reference edge length.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct VertexState {
    pub position: DVec3,
    pub m1: DVec3,
    pub m2: f64,
    pub nu: f64,
    pub ref_len: f64,
}

impl VertexData for VertexState {
    fn position(&self) -> DVec3 {
        self.position
    }
    fn midpoint(&self, o: &Self) -> Self {
        VertexState {
            position: (self.position + o.position) * 0.5,
            m1: (self.m1 + o.m1) * 0.5,
            m2: 0.5 * (self.m2 + o.m2),
            nu: 0.5 * (self.nu + o.nu),
            ref_len: 0.5 * (self.ref_len + o.ref_len),
        }
    }
}

/// Gradient-driven vertex optimizer with remeshing after its steps.
#[derive(Clone, Debug)]
pub struct MeshOptimizer {
    settings: RemeshSettings,
    state: Vec<VertexState>,
    positions: Vec<DVec3>,
    faces: Vec<[u32; 3]>,
    step: usize,
    last: ops::RemeshCounts,
}

/// `a ← a·w·(1 − w^(t−1))/(1 − w^t) + b·(1 − w)/(1 − w^t)`: a lerp with Adam's bias correction.
fn lerp_unbiased(a: f64, b: f64, w: f64, t: usize) -> f64 {
    let c_prev = 1.0 - w.powi(t as i32 - 1);
    let c = 1.0 - w.powi(t as i32);
    a * (w * c_prev / c) + b * ((1.0 - w) / c)
}

fn lerp_unbiased3(a: DVec3, b: DVec3, w: f64, t: usize) -> DVec3 {
    DVec3::new(
        lerp_unbiased(a.x, b.x, w, t),
        lerp_unbiased(a.y, b.y, w, t),
        lerp_unbiased(a.z, b.z, w, t),
    )
}

impl MeshOptimizer {
    /// Starts from `mesh` (zero moments and speed, reference length `edge_len_lims[1]`). The mesh
    /// must be watertight and manifold and use every vertex.
    pub fn new(mesh: &TriMesh, settings: RemeshSettings) -> Result<Self> {
        settings.validate()?;
        mesh.validate("remesh")?;
        let t = mesh.topology();
        if !t.is_watertight() || t.unreferenced_vertices > 0 {
            return Err(Error::arg(
                "remesh",
                format!(
                    "input mesh is not watertight/manifold: {} faces, {} boundary edges, {} \
                     non-manifold edges, {} misoriented edges, {} unreferenced vertices",
                    t.faces,
                    t.boundary_edges,
                    t.nonmanifold_edges,
                    t.misoriented_edges,
                    t.unreferenced_vertices
                ),
            ));
        }
        let state = mesh
            .vertices
            .iter()
            .map(|&position| VertexState {
                position,
                ref_len: settings.edge_len_lims[1],
                ..VertexState::default()
            })
            .collect();
        Ok(MeshOptimizer {
            settings,
            state,
            positions: mesh.vertices.clone(),
            faces: mesh.faces.clone(),
            step: 0,
            last: ops::RemeshCounts::default(),
        })
    }

    pub fn settings(&self) -> &RemeshSettings {
        &self.settings
    }

    pub fn vertices(&self) -> &[DVec3] {
        &self.positions
    }

    pub fn faces(&self) -> &[[u32; 3]] {
        &self.faces
    }

    /// The per-vertex state, aligned with [`Self::vertices`].
    pub fn state(&self) -> &[VertexState] {
        &self.state
    }

    /// Steps taken so far.
    pub fn steps(&self) -> usize {
        self.step
    }

    /// What the last remesh pass did.
    pub fn last_remesh(&self) -> ops::RemeshCounts {
        self.last
    }

    /// The reference edge length: the common value in global mode, the mean over the vertices in
    /// local mode.
    pub fn ref_len(&self) -> f64 {
        if self.settings.local_edgelen {
            self.state.iter().map(|s| s.ref_len).sum::<f64>() / self.state.len() as f64
        } else {
            self.state
                .first()
                .map_or(self.settings.edge_len_lims[1], |s| s.ref_len)
        }
    }

    pub fn mesh(&self) -> TriMesh {
        TriMesh::new(self.positions.clone(), self.faces.clone())
    }

    /// One step with `grad` (d loss / d position, one per current vertex), then a remesh pass when
    /// the step count is a multiple of `remesh_interval`.
    pub fn step(&mut self, grad: &[DVec3]) -> Result<()> {
        let nv = self.state.len();
        if self.faces.is_empty() {
            return Err(Error::arg(
                "remesh",
                "the mesh has collapsed to nothing (too few faces for the edge lengths)",
            ));
        }
        if grad.len() != nv {
            return Err(Error::arg(
                "remesh",
                format!("{} gradients for {nv} vertices", grad.len()),
            ));
        }
        if let Some(i) = grad.iter().position(|g| !g.is_finite()) {
            return Err(Error::arg(
                "remesh",
                format!("gradient of vertex {i} is not finite: {:?}", grad[i]),
            ));
        }
        let s = self.settings.clone();
        self.step += 1;
        let t = self.step;

        // Neighbour means over the edges (of positions, and of the state where it is smoothed).
        let edges = calc_edges(&self.faces).edges;
        let mut sum = vec![VertexState::default(); nv];
        let mut count = vec![0u32; nv];
        for &[a, b] in &edges {
            let (a, b) = (a as usize, b as usize);
            for (to, from) in [(a, b), (b, a)] {
                let (d, f) = (&mut sum[to], self.state[from]);
                d.position += f.position;
                d.m1 += f.m1;
                d.m2 += f.m2;
                d.nu += f.nu;
                count[to] += 1;
            }
        }
        for (d, &c) in sum.iter_mut().zip(&count) {
            let c = f64::from(c.max(1));
            d.position /= c;
            d.m1 /= c;
            d.m2 /= c;
            d.nu /= c;
        }

        let [g0, g1, g2] = s.gammas;
        let mut nu_sum = 0.0;
        let ramped_lr = s.lr * (t as f64 * (1.0 - s.betas[0]) / s.ramp).min(1.0);
        for (v, (st, nbr)) in self.state.iter_mut().zip(&sum).enumerate() {
            if g0 != 0.0 {
                st.m1 = st.m1.lerp(nbr.m1, g0);
            }
            if g1 != 0.0 {
                st.m2 += (nbr.m2 - st.m2) * g1;
            }
            if g2 != 0.0 {
                st.nu += (nbr.nu - st.nu) * g2;
            }
            let laplace = st.position - nbr.position;
            let mut g = grad[v] + laplace * (st.nu * s.laplacian_weight);
            if t > 1 {
                let lim = st.m1.abs() * s.grad_lim;
                g = g.clamp(-lim, lim);
            }
            st.m1 = lerp_unbiased3(st.m1, g, s.betas[0], t);
            st.m2 = lerp_unbiased(st.m2, g.length_squared(), s.betas[1], t);
            let velocity = st.m1 / (st.m2.sqrt() + 1e-8);
            let speed = velocity.length();
            st.nu = if s.betas[2] != 0.0 {
                lerp_unbiased(st.nu, speed, s.betas[2], t)
            } else {
                speed
            };
            nu_sum += st.nu;
            st.position -= velocity * st.ref_len * ramped_lr;
        }

        if t % s.remesh_interval == 0 {
            let [lo, hi] = s.edge_len_lims;
            let global = 1.0 + (nu_sum / nv as f64 - s.nu_ref) * s.gain;
            for st in &mut self.state {
                let change = if s.local_edgelen {
                    1.0 + (st.nu - s.nu_ref) * s.gain
                } else {
                    global
                };
                st.ref_len = (st.ref_len * change).clamp(lo, hi);
            }
            let min: Vec<f64> = self
                .state
                .iter()
                .map(|v| v.ref_len * (1.0 - s.edge_len_tol))
                .collect();
            let max: Vec<f64> = self
                .state
                .iter()
                .map(|v| v.ref_len * (1.0 + s.edge_len_tol))
                .collect();
            let pass = t as u64;
            self.last = ops::remesh(&mut self.state, &mut self.faces, &min, &max, true, &|f| {
                ops::face_edge_pick(pass, f)
            });
        }
        self.positions = self.state.iter().map(|v| v.position).collect();
        Ok(())
    }
}
