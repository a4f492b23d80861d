//! The rasterizer as one autodiff node: [`render_splats`] renders **one object** from several
//! cameras (all of the same image size) and returns every image as a [`Var`], so a loss on any of
//! them trains the splat parameters. For a batch of B objects the caller loops over the objects
//! (each object's splats are independent) and stacks the results.

use crate::camera::Camera;
use crate::raster::backward::{backward_view_into, SplatGrads, ViewGrads};
use crate::raster::forward::{render_view, ViewImages, ViewState};
use crate::splats::Splats;
use lgaa_autodiff::{apply_custom, CustomOp, Var};
use lgaa_tensor::{DType, Error, Result, Tensor};
use std::sync::{Arc, Mutex};

/// The rendered images of V views, each a [`Var`] of the positions' dtype.
#[derive(Clone, Debug)]
pub struct RenderOutputs {
    /// `[V, C, H, W]`: blended features (background under the first `C_bg` channels).
    pub features: Var,
    /// `[V, 1, H, W]`: `1 − T_final`.
    pub alpha: Var,
    /// `[V, 1, H, W]`: expected depth `Σ w·d / alpha` (0 where alpha is 0).
    pub depth: Var,
    /// `[V, 1, H, W]`: median depth (hit depth of the last splat with `T > 0.5` before it; 0 if none).
    pub median_depth: Var,
    /// `[V, 3, H, W]`: `Σ w·n`, camera space (OpenCV axes), not normalised.
    pub normal_cam: Var,
    /// `[V, 3, H, W]`: the same in world space.
    pub normal_world: Var,
    /// `[V, 1, H, W]`: depth distortion.
    pub distortion: Var,
}

/// Renders without autodiff: the f64 images of each camera.
pub fn render(splats: &Splats, cameras: &[Camera]) -> Vec<ViewImages> {
    cameras
        .iter()
        .map(|cam| render_view(splats, cam).0)
        .collect()
}

fn check_cameras(cameras: &[Camera]) -> Result<()> {
    let Some(first) = cameras.first() else {
        return Err(Error::arg("render_splats", "no cameras"));
    };
    for (v, c) in cameras.iter().enumerate() {
        if !c.same_size(first) {
            return Err(Error::arg(
                "render_splats",
                format!(
                    "camera {v} is {}×{}, camera 0 is {}×{}: views are stacked, sizes must match",
                    c.width, c.height, first.width, first.height
                ),
            ));
        }
    }
    Ok(())
}

/// Renders one object (`positions [N,3]`, `quaternions [N,4]` (w,x,y,z), `scales [N,2]` linear,
/// `opacity [N,1]` activated, `features [N,C]`, `background [C_bg]`, `C_bg ≤ C`) from `cameras`.
/// Inputs may be f32 or f64; the outputs take the positions' dtype; parameters with NaN or infinite
/// values are rejected with an error naming the splat and field.
pub fn render_splats(
    positions: &Var,
    quaternions: &Var,
    scales: &Var,
    opacity: &Var,
    features: &Var,
    background: &Var,
    cameras: &[Camera],
) -> Result<RenderOutputs> {
    check_cameras(cameras)?;
    let op = Arc::new(RenderOp {
        cameras: cameras.to_vec(),
        saved: Mutex::new(None),
    });
    let outs = apply_custom(
        op,
        &[
            positions,
            quaternions,
            scales,
            opacity,
            features,
            background,
        ],
    )?;
    let mut it = outs.into_iter();
    let mut next = || {
        it.next()
            .ok_or_else(|| Error::arg("render_splats", "missing output"))
    };
    Ok(RenderOutputs {
        features: next()?,
        alpha: next()?,
        depth: next()?,
        median_depth: next()?,
        normal_cam: next()?,
        normal_world: next()?,
        distortion: next()?,
    })
}

struct Saved {
    splats: Splats,
    views: Vec<(ViewImages, ViewState)>,
    /// Reports the saved buffers to `lgaa_tensor::memory` while the graph holds them.
    _memory: lgaa_tensor::memory::ScratchGuard,
}

/// The custom op; the forward keeps its per-view state (tile lists, per-pixel final `T`) for the
/// reverse pass, which frees it with the graph node.
struct RenderOp {
    cameras: Vec<Camera>,
    saved: Mutex<Option<Arc<Saved>>>,
}

impl CustomOp for RenderOp {
    fn name(&self) -> &'static str {
        "render_splats"
    }

    fn forward(&self, inputs: &[&Tensor]) -> Result<Vec<Tensor>> {
        if inputs.len() != 6 {
            return Err(Error::arg(
                "render_splats",
                format!("expected 6 inputs, got {}", inputs.len()),
            ));
        }
        let dtype = inputs[0].dtype();
        let splats = Splats::from_tensors(
            inputs[0], inputs[1], inputs[2], inputs[3], inputs[4], inputs[5],
        )?;
        let views: Vec<(ViewImages, ViewState)> = self
            .cameras
            .iter()
            .map(|cam| render_view(&splats, cam))
            .collect();
        let (w, h, c, v) = (
            self.cameras[0].width,
            self.cameras[0].height,
            splats.channels,
            views.len(),
        );
        let stack = |f: &dyn Fn(&ViewImages) -> &Vec<f64>, ch: usize| -> Result<Tensor> {
            let mut data = Vec::with_capacity(v * ch * w * h);
            for (img, _) in &views {
                data.extend_from_slice(f(img));
            }
            // The rasterizer runs on the CPU; the images go back to the inputs' device.
            Tensor::from_vec(data, &[v, ch, h, w])?
                .to_dtype(dtype)?
                .to_device(inputs[0].device())
        };
        let outs = vec![
            stack(&|i| &i.features, c)?,
            stack(&|i| &i.alpha, 1)?,
            stack(&|i| &i.depth, 1)?,
            stack(&|i| &i.median_depth, 1)?,
            stack(&|i| &i.normal_cam, 3)?,
            stack(&|i| &i.normal_world, 3)?,
            stack(&|i| &i.distortion, 1)?,
        ];
        let mut saved = self
            .saved
            .lock()
            .map_err(|_| Error::arg("render_splats", "poisoned state"))?;
        let bytes = views
            .iter()
            .map(|(i, s)| i.heap_bytes() + s.heap_bytes())
            .sum::<usize>()
            + (splats.len() * 10 + splats.features.len()) * std::mem::size_of::<f64>();
        let _memory = lgaa_tensor::memory::ScratchGuard::new(bytes);
        *saved = Some(Arc::new(Saved {
            splats,
            views,
            _memory,
        }));
        Ok(outs)
    }

    fn backward(
        &self,
        inputs: &[Tensor],
        _outputs: &[Tensor],
        grad_outputs: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let saved = self
            .saved
            .lock()
            .map_err(|_| Error::arg("render_splats", "poisoned state"))?
            .take()
            .ok_or_else(|| Error::arg("render_splats", "backward before forward"))?;
        let g: Vec<Option<Vec<f64>>> = grad_outputs
            .iter()
            .map(|g| g.as_ref().map(|t| t.to_vec_f64()).transpose())
            .collect::<Result<_>>()?;
        let hw = self.cameras[0].width * self.cameras[0].height;
        let c = saved.splats.channels;
        let mut total = SplatGrads::zeros(&saved.splats);
        let mut scratch = Vec::new();
        for (vi, (cam, (img, state))) in self.cameras.iter().zip(&saved.views).enumerate() {
            let view = |k: usize, ch: usize| {
                g.get(k)
                    .and_then(|x| x.as_deref())
                    .map(|x| &x[vi * ch * hw..(vi + 1) * ch * hw])
            };
            let vg = ViewGrads {
                features: view(0, c),
                alpha: view(1, 1),
                depth: view(2, 1),
                median_depth: view(3, 1),
                normal_cam: view(4, 3),
                normal_world: view(5, 3),
                distortion: view(6, 1),
            };
            backward_view_into(
                &saved.splats,
                cam,
                state,
                img,
                &vg,
                &mut scratch,
                &mut total,
            );
        }
        let n = saved.splats.len();
        let shapes: [(&Vec<f64>, Vec<usize>); 6] = [
            (&total.positions, vec![n, 3]),
            (&total.quaternions, vec![n, 4]),
            (&total.scales, vec![n, 2]),
            (&total.opacity, vec![n, 1]),
            (&total.features, vec![n, c]),
            (&total.background, vec![saved.splats.background.len()]),
        ];
        shapes
            .into_iter()
            .zip(inputs)
            .map(|((data, shape), x)| {
                let dt = if x.dtype() == DType::F32 {
                    DType::F32
                } else {
                    DType::F64
                };
                Ok(Some(
                    Tensor::from_vec(data.clone(), &shape)?
                        .to_dtype(dt)?
                        .to_device(x.device())?,
                ))
            })
            .collect()
    }
}
