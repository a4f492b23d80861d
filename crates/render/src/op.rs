//! The rasterizer as one autodiff node over `Var`s:
//! - [`render_splats_batch`] renders **B objects × V views** in one call (`[B, N, …]` splat
//!   tensors, `[B][V]` cameras, images `[B, V, C, H, W]`), every (object, view, tile) a parallel
//!   work item;
//! - [`render_splats`] is the one-object form (`[N, …]` tensors, images `[V, C, H, W]`).
//!
//! Both return every image as a [`Var`], so a loss on any of them trains the splat parameters; the
//! gradients are bit-identical for any thread count, and a batch gives exactly the images and
//! gradients of one call per object.

use crate::camera::Camera;
use crate::raster::backward::{backward_views, GradValue, ViewGrads};
use crate::raster::forward::{render_view, render_views, ViewImages, ViewJob, ViewState};
use crate::splats::Splats;
use lgaa_autodiff::{apply_custom, CustomOp, Var};
use lgaa_tensor::{DType, Error, Result, Tensor};
use std::borrow::Cow;
use std::sync::{Arc, Mutex};

/// The rendered images, each a [`Var`] of the positions' dtype: `[V, ch, H, W]` from
/// [`render_splats`], `[B, V, ch, H, W]` from [`render_splats_batch`] (`ch` as listed).
#[derive(Clone, Debug)]
pub struct RenderOutputs {
    /// `ch = C`: blended features (background under the first `C_bg` channels).
    pub features: Var,
    /// `ch = 1`: `1 − T_final`.
    pub alpha: Var,
    /// `ch = 1`: expected depth `Σ w·d / alpha` (0 where alpha is 0).
    pub depth: Var,
    /// `ch = 1`: median depth (hit depth of the last splat with `T > 0.5` before it; 0 if none).
    pub median_depth: Var,
    /// `ch = 3`: `Σ w·n`, camera space (OpenCV axes), not normalised.
    pub normal_cam: Var,
    /// `ch = 3`: the same in world space.
    pub normal_world: Var,
    /// `ch = 1`: depth distortion.
    pub distortion: Var,
}

/// Renders without autodiff: the f64 images of each camera.
pub fn render(splats: &Splats, cameras: &[Camera]) -> Vec<ViewImages> {
    cameras
        .iter()
        .map(|cam| render_view(splats, cam).0)
        .collect()
}

fn check_cameras(cameras: &[&[Camera]], batched: bool) -> Result<()> {
    let Some(first) = cameras.first().and_then(|c| c.first()) else {
        return Err(Error::arg("render_splats", "no cameras"));
    };
    let views = cameras[0].len();
    for (b, cams) in cameras.iter().enumerate() {
        if cams.len() != views {
            return Err(Error::arg(
                "render_splats",
                format!(
                    "object {b} has {} cameras, object 0 has {views}: views are stacked [B, V], \
                     every object needs the same number",
                    cams.len()
                ),
            ));
        }
        for (v, c) in cams.iter().enumerate() {
            if !c.same_size(first) {
                let which = if batched {
                    format!("object {b} camera {v}")
                } else {
                    format!("camera {v}")
                };
                return Err(Error::arg(
                    "render_splats",
                    format!(
                        "{which} is {}×{}, camera 0 is {}×{}: views are stacked, sizes must match",
                        c.width, c.height, first.width, first.height
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// Renders one object (`positions [N,3]`, `quaternions [N,4]` (w,x,y,z), `scales [N,2]` linear,
/// `opacity [N,1]` activated, `features [N,C]`, `background [C_bg]`, `C_bg ≤ C`) from `cameras`
/// into `[V, ch, H, W]` images. Inputs may be f32 or f64; the outputs take the positions' dtype;
/// parameters with NaN or infinite values are rejected with an error naming the splat and field.
/// The same op as [`render_splats_batch`] with `B = 1`.
pub fn render_splats(
    positions: &Var,
    quaternions: &Var,
    scales: &Var,
    opacity: &Var,
    features: &Var,
    background: &Var,
    cameras: &[Camera],
) -> Result<RenderOutputs> {
    check_cameras(&[cameras], false)?;
    apply(
        RenderOp {
            cameras: vec![cameras.to_vec()],
            batched: false,
            saved: Mutex::new(None),
        },
        [
            positions,
            quaternions,
            scales,
            opacity,
            features,
            background,
        ],
    )
}

/// Renders a batch of `B` objects of `N` splats each (`positions [B,N,3]`, `quaternions [B,N,4]`,
/// `scales [B,N,2]`, `opacity [B,N,1]`, `features [B,N,C]`, `background [B,C_bg]`; conventions as
/// [`render_splats`]), object `b` from `cameras[b]` (the same number `V` of cameras per object, all
/// of one image size), into `[B, V, ch, H, W]` images. Every (object, view, tile) is a parallel work
/// item; the images and gradients equal those of one [`render_splats`] call per object, bit for
/// bit, on any thread count. Errors name the object as well as the splat and field.
pub fn render_splats_batch(
    positions: &Var,
    quaternions: &Var,
    scales: &Var,
    opacity: &Var,
    features: &Var,
    background: &Var,
    cameras: &[Vec<Camera>],
) -> Result<RenderOutputs> {
    let cams: Vec<&[Camera]> = cameras.iter().map(|c| c.as_slice()).collect();
    check_cameras(&cams, true)?;
    let b = positions.shape().first().copied().unwrap_or(0);
    if positions.shape().len() == 3 && b != cameras.len() {
        return Err(Error::arg(
            "render_splats",
            format!(
                "{b} objects (positions {:?}) but cameras for {}",
                positions.shape(),
                cameras.len()
            ),
        ));
    }
    apply(
        RenderOp {
            cameras: cameras.to_vec(),
            batched: true,
            saved: Mutex::new(None),
        },
        [
            positions,
            quaternions,
            scales,
            opacity,
            features,
            background,
        ],
    )
}

/// The seven images' gradients (`None` where an image does not reach the loss).
fn view_grads<'a, T: GradValue + Clone>(g: &'a [Option<Cow<'a, [T]>>]) -> ViewGrads<'a, T> {
    let get = |k: usize| g.get(k).and_then(|x| x.as_deref());
    ViewGrads {
        features: get(0),
        alpha: get(1),
        depth: get(2),
        median_depth: get(3),
        normal_cam: get(4),
        normal_world: get(5),
        distortion: get(6),
    }
}

fn apply(op: RenderOp, inputs: [&Var; 6]) -> Result<RenderOutputs> {
    let outs = apply_custom(Arc::new(op), &inputs)?;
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

enum SavedState {
    Cpu(Arc<Saved>),
    #[cfg(feature = "wgpu")]
    Gpu(Vec<crate::gpu::Chunk>),
}

struct Saved {
    states: Vec<ViewState>,
    /// Reports the saved buffers to `lgaa_tensor::memory` while the graph holds them.
    _memory: lgaa_tensor::memory::ScratchGuard,
}

/// The custom op; the forward keeps its per-view state (tile lists, per-pixel final `T`) for the
/// reverse pass, which frees it with the graph node.
struct RenderOp {
    /// `cameras[b]`: the views of object `b`.
    cameras: Vec<Vec<Camera>>,
    /// `[B, N, …]` inputs and `[B, V, …]` outputs (else `[N, …]` and `[V, …]`, `B = 1`).
    batched: bool,
    saved: Mutex<Option<SavedState>>,
}

impl RenderOp {
    /// The objects' splats from the six inputs.
    fn objects(&self, inputs: &[&Tensor]) -> Result<Vec<Splats>> {
        if inputs.len() != 6 {
            return Err(Error::arg(
                "render_splats",
                format!("expected 6 inputs, got {}", inputs.len()),
            ));
        }
        if self.batched {
            Splats::from_batch_tensors(
                inputs[0], inputs[1], inputs[2], inputs[3], inputs[4], inputs[5],
            )
        } else {
            Ok(vec![Splats::from_tensors(
                inputs[0], inputs[1], inputs[2], inputs[3], inputs[4], inputs[5],
            )?])
        }
    }

    fn jobs(&self) -> Vec<ViewJob<'_>> {
        self.cameras
            .iter()
            .enumerate()
            .flat_map(|(object, cams)| cams.iter().map(move |camera| ViewJob { object, camera }))
            .collect()
    }

    /// `[B, V, ch, H, W]` or `[V, ch, H, W]`.
    fn image_shape(&self, ch: usize) -> Vec<usize> {
        let cam = &self.cameras[0][0];
        let mut s = vec![self.cameras[0].len(), ch, cam.height, cam.width];
        if self.batched {
            s.insert(0, self.cameras.len());
        }
        s
    }
}

/// The forward ran on one device, the backward is asked on another.
fn moved_between_passes() -> Error {
    Error::arg(
        "render_splats",
        "the inputs moved to another device between forward and backward",
    )
}

impl RenderOp {
    fn saved(&self) -> Result<std::sync::MutexGuard<'_, Option<SavedState>>> {
        self.saved
            .lock()
            .map_err(|_| Error::arg("render_splats", "poisoned state"))
    }

    fn take_saved(&self) -> Result<SavedState> {
        self.saved()?
            .take()
            .ok_or_else(|| Error::arg("render_splats", "backward before forward"))
    }
}

impl CustomOp for RenderOp {
    fn name(&self) -> &'static str {
        "render_splats"
    }

    #[cfg(feature = "wgpu")]
    fn wgpu_forward(
        &self,
        d: &lgaa_tensor::wgpu::WgpuDevice,
        inputs: &[&Tensor],
    ) -> Result<Vec<Tensor>> {
        let (outs, state) =
            crate::gpu::forward_chunked(d, inputs, &self.cameras, self.batched, &|ch| {
                self.image_shape(ch)
            })?;
        *self.saved()? = Some(SavedState::Gpu(state));
        Ok(outs)
    }

    #[cfg(feature = "wgpu")]
    fn wgpu_backward(
        &self,
        d: &lgaa_tensor::wgpu::WgpuDevice,
        inputs: &[Tensor],
        outputs: &[Tensor],
        grad_outputs: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        match self.take_saved()? {
            SavedState::Gpu(s) => {
                crate::gpu::backward_chunked(d, &s, inputs, outputs, grad_outputs, self.batched)
            }
            SavedState::Cpu(_) => Err(moved_between_passes()),
        }
    }

    fn cpu_forward(&self, inputs: &[&Tensor]) -> Result<Vec<Tensor>> {
        let dtype = inputs
            .first()
            .ok_or_else(|| Error::arg("render_splats", "expected 6 inputs, got 0"))?
            .dtype();
        let objects = self.objects(inputs)?;
        let total: usize = objects.iter().map(|s| s.len()).sum();
        if total >= u32::MAX as usize {
            return Err(Error::arg(
                "render_splats",
                format!(
                    "{total} splats in one call: at most {} supported",
                    u32::MAX - 1
                ),
            ));
        }
        let refs: Vec<&Splats> = objects.iter().collect();
        let (img, states) = render_views(&refs, &self.jobs());
        // The f64 images until each becomes its tensor (memory accounting).
        let _image_memory = lgaa_tensor::memory::ScratchGuard::new(img.heap_bytes());
        let c = objects[0].channels;
        let to_tensor = |data: Vec<f64>, ch: usize| -> Result<Tensor> {
            Tensor::from_vec(data, &self.image_shape(ch))?.to_dtype(dtype)
        };
        let outs = vec![
            to_tensor(img.features, c)?,
            to_tensor(img.alpha, 1)?,
            to_tensor(img.depth, 1)?,
            to_tensor(img.median_depth, 1)?,
            to_tensor(img.normal_cam, 3)?,
            to_tensor(img.normal_world, 3)?,
            to_tensor(img.distortion, 1)?,
        ];
        let mut saved = self.saved()?;
        let bytes = states.iter().map(|s| s.heap_bytes()).sum::<usize>();
        let _memory = lgaa_tensor::memory::ScratchGuard::new(bytes);
        *saved = Some(SavedState::Cpu(Arc::new(Saved { states, _memory })));
        Ok(outs)
    }

    fn cpu_backward(
        &self,
        inputs: &[Tensor],
        _outputs: &[Tensor],
        grad_outputs: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        #[allow(irrefutable_let_patterns)] // one variant without the wgpu feature
        let SavedState::Cpu(saved) = self.take_saved()?
        else {
            return Err(moved_between_passes());
        };
        // The splats again from the inputs (the graph keeps those anyway), rather than an f64
        // copy kept from the forward.
        let ins: Vec<&Tensor> = inputs.iter().collect();
        let objects = self.objects(&ins)?;
        let refs: Vec<&Splats> = objects.iter().collect();
        let jobs = self.jobs();
        // The images' gradients are read in place in their dtype (f32 or f64), not copied to f64.
        let cpu = grad_outputs;
        let all_f32 = cpu.iter().flatten().all(|t| t.dtype() == DType::F32);
        let per_object = if all_f32 {
            let g: Vec<Option<Cow<[f32]>>> = cpu
                .iter()
                .map(|t| {
                    t.as_ref()
                        .map(|t| t.cpu_data::<f32>("render_splats"))
                        .transpose()
                })
                .collect::<Result<_>>()?;
            backward_views(&refs, &jobs, &saved.states, &view_grads(&g))
        } else {
            let g: Vec<Option<Cow<[f64]>>> = cpu
                .iter()
                .map(|t| {
                    t.as_ref()
                        .map(|t| match t.dtype() {
                            DType::F64 => t.cpu_data::<f64>("render_splats"),
                            _ => t.to_vec_f64().map(Cow::Owned),
                        })
                        .transpose()
                })
                .collect::<Result<_>>()?;
            backward_views(&refs, &jobs, &saved.states, &view_grads(&g))
        };
        let (b, n) = (objects.len(), objects[0].len());
        let (c, c_bg) = (objects[0].channels, objects[0].background.len());
        // Each parameter's gradients of all objects, `[B, …]`: moved out for one object (no copy).
        let mut per_object = per_object;
        let mut cat = |f: &dyn Fn(&mut crate::SplatGrads) -> &mut Vec<f64>| -> Vec<f64> {
            if let [one] = per_object.as_mut_slice() {
                return std::mem::take(f(one));
            }
            let mut all = Vec::new();
            for g in per_object.iter_mut() {
                all.append(f(g));
            }
            all
        };
        let lead = |s: &[usize]| -> Vec<usize> {
            if self.batched {
                [&[b], s].concat()
            } else {
                s.to_vec()
            }
        };
        let shapes: [(Vec<f64>, Vec<usize>); 6] = [
            (cat(&|g| &mut g.positions), lead(&[n, 3])),
            (cat(&|g| &mut g.quaternions), lead(&[n, 4])),
            (cat(&|g| &mut g.scales), lead(&[n, 2])),
            (cat(&|g| &mut g.opacity), lead(&[n, 1])),
            (cat(&|g| &mut g.features), lead(&[n, c])),
            (cat(&|g| &mut g.background), lead(&[c_bg])),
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
                Ok(Some(Tensor::from_vec(data, &shape)?.to_dtype(dt)?))
            })
            .collect()
    }
}
