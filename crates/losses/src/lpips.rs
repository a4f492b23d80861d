//! LPIPS (Zhang et al. 2018, v0.1) with the VGG16 and AlexNet trunks, differentiable in the input
//! images; the trunk and linear weights are frozen (`Var::constant`), so no gradient is allocated for
//! them (docs/facts.md §7).
//!
//! `d(x, y) = Σ_taps mean_hw( lin_k( (f̂_k(x) − f̂_k(y))² ) )`, inputs in [−1, 1], scaled by
//! `(x − shift)/scale`, `f̂ = f / (sqrt(Σ_c f²) + 1e-10)` — the epsilon outside the square root, as the
//! reference implementation: the gradient is undefined only where a whole feature column is zero.

use lgaa_autodiff::{checkpoint_one, Var};
use lgaa_tensor::{safetensors, Conv2dParams, DType, Device, Error, Pool2dParams, Result, Tensor};
/// Which trunk, and its weights file (`lgaa weights lpips` writes both).
pub use lgaa_weights::lpips::Trunk;
use std::path::Path;

const SHIFT: [f64; 3] = [-0.030, -0.088, -0.188];
const SCALE: [f64; 3] = [0.458, 0.448, 0.450];

#[derive(Clone)]
struct Conv {
    w: Var,
    b: Var,
    p: Conv2dParams,
}

#[derive(Clone)]
enum Layer {
    Conv(Conv),
    Relu,
    MaxPool(Pool2dParams),
    /// Output of the previous layer is a tap.
    Tap,
}

/// A loaded LPIPS network (frozen weights).
pub struct Lpips {
    trunk: Trunk,
    layers: Vec<Layer>,
    lins: Vec<Var>,
    shift: Var,
    scale: Var,
    /// Run each trunk block and each tap's term under gradient checkpointing
    /// ([`Lpips::with_recompute`]).
    recompute: bool,
}

impl std::fmt::Debug for Lpips {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Lpips({:?}, {})", self.trunk, self.shift.value().dtype())
    }
}

impl Lpips {
    /// Smallest image side the trunk accepts (AlexNet's stride-4 stem and two 3×3/2 pools, VGG's four
    /// 2×2 pools).
    pub fn min_size(&self) -> usize {
        match self.trunk {
            Trunk::AlexNet => 31,
            Trunk::Vgg16 => 16,
        }
    }

    /// Loads `lpips_vgg.safetensors` / `lpips_alex.safetensors`; a missing file says which command
    /// makes it, and every key and shape is checked.
    pub fn load(path: impl AsRef<Path>, trunk: Trunk) -> Result<Lpips> {
        let path = path.as_ref();
        if !path.exists() {
            return Err(Error::file(
                path.display(),
                "LPIPS weights not found: run `lgaa weights lpips` (or `cargo run --bin lgaa -- weights lpips`) to create them",
            ));
        }
        let st = safetensors::load(path)?;
        let shown = path.display().to_string();
        let get = |k: &str, shape: &[usize]| -> Result<Var> {
            let t = st.tensors.get(k).ok_or_else(|| {
                Error::file(
                    &shown,
                    format!("missing tensor `{k}`: not an LPIPS {trunk:?} weights file"),
                )
            })?;
            if t.shape() != shape {
                return Err(Error::file(
                    &shown,
                    format!("`{k}` has shape {:?}, expected {shape:?}", t.shape()),
                ));
            }
            Ok(Var::constant(t.to_dtype(DType::F32)?))
        };
        // (out channels, kernel, stride, padding) per conv and where pools and taps go.
        type ConvSpec = (usize, usize, usize, usize);
        let (convs, plan): (Vec<ConvSpec>, Vec<&str>) = match trunk {
            Trunk::AlexNet => (
                vec![
                    (64, 11, 4, 2),
                    (192, 5, 1, 2),
                    (384, 3, 1, 1),
                    (256, 3, 1, 1),
                    (256, 3, 1, 1),
                ],
                vec!["c", "T", "P3", "c", "T", "P3", "c", "T", "c", "T", "c", "T"],
            ),
            Trunk::Vgg16 => {
                let chans = [
                    64, 64, 128, 128, 256, 256, 256, 512, 512, 512, 512, 512, 512,
                ];
                (
                    chans.iter().map(|&c| (c, 3, 1, 1)).collect(),
                    vec![
                        "c", "c", "T", "P2", "c", "c", "T", "P2", "c", "c", "c", "T", "P2", "c",
                        "c", "c", "T", "P2", "c", "c", "c", "T",
                    ],
                )
            }
        };
        let mut layers = vec![];
        let mut cin = 3;
        let mut ci = 0;
        let mut tap_channels = vec![];
        for step in plan {
            match step {
                "c" => {
                    let (cout, k, s, p) = convs[ci];
                    let idx = trunk.conv_indices()[ci];
                    let w = get(&format!("features.{idx}.weight"), &[cout, cin, k, k])?;
                    let b = get(&format!("features.{idx}.bias"), &[cout])?;
                    layers.push(Layer::Conv(Conv {
                        w,
                        b,
                        p: Conv2dParams {
                            stride: (s, s),
                            padding: (p, p),
                            ..Default::default()
                        },
                    }));
                    layers.push(Layer::Relu);
                    cin = cout;
                    ci += 1;
                }
                "T" => {
                    layers.push(Layer::Tap);
                    tap_channels.push(cin);
                }
                "P3" => layers.push(Layer::MaxPool(Pool2dParams {
                    kernel: (3, 3),
                    stride: (2, 2),
                    padding: (0, 0),
                })),
                _ => layers.push(Layer::MaxPool(Pool2dParams::square(2))),
            }
        }
        let lins = tap_channels
            .iter()
            .enumerate()
            .map(|(i, &c)| get(&format!("lin{i}.model.1.weight"), &[1, c, 1, 1]))
            .collect::<Result<_>>()?;
        lgaa_weights::check_provenance(path, &st.metadata)?;
        let v = |a: [f64; 3]| -> Result<Var> {
            Ok(Var::constant(Tensor::from_vec(
                a.iter().map(|&x| x as f32).collect(),
                &[1, 3, 1, 1],
            )?))
        };
        Ok(Lpips {
            trunk,
            layers,
            lins,
            shift: v(SHIFT)?,
            scale: v(SCALE)?,
            recompute: false,
        })
    }

    /// With `on`, each trunk block and each tap's term run under gradient checkpointing: only
    /// the taps stay alive between forward and backward, and the convolutions' and the head's
    /// intermediates are recomputed (bit-identical values and gradients; a training step's LPIPS
    /// over 8 views at 256² otherwise holds gigabytes).
    pub fn with_recompute(mut self, on: bool) -> Lpips {
        self.recompute = on;
        self
    }

    /// The trunk's blocks: the layers leading to each tap.
    fn blocks(&self) -> Vec<Vec<Layer>> {
        let mut blocks = vec![vec![]];
        for l in &self.layers {
            match l {
                Layer::Tap => blocks.push(vec![]),
                l => blocks.last_mut().map_or((), |b| b.push(l.clone())),
            }
        }
        blocks.pop(); // the (empty) run after the last tap
        blocks
    }

    /// Per-image distance `[N]` between images in [−1, 1] of shape `[N, 3, H, W]`.
    pub fn distance(&self, x: &Var, y: &Var) -> Result<Var> {
        let s = x.shape();
        if s != y.shape() || s.len() != 4 || s[1] != 3 {
            return Err(Error::shape(
                "lpips",
                format!(
                    "expects two [N, 3, H, W] images of one shape, got {:?} and {:?}",
                    s,
                    y.shape()
                ),
            ));
        }
        if s[2] < self.min_size() || s[3] < self.min_size() {
            return Err(Error::shape(
                "lpips",
                format!(
                    "images of {}×{} are smaller than the {:?} trunk allows ({}²)",
                    s[2],
                    s[3],
                    self.trunk,
                    self.min_size()
                ),
            ));
        }
        let dt = self.shift.value().dtype();
        if x.value().dtype() != dt || y.value().dtype() != dt {
            return Err(Error::DType {
                op: "lpips",
                dtype: x.value().dtype(),
                details: format!(
                    " (the network holds {dt} weights; convert the images or use Lpips::to_dtype)"
                ),
            });
        }
        // One trunk pass over both images (batch concatenation); each tap's features are split
        // back into the two images for its term.
        let n = s[0];
        let both = Var::cat(&[x, y], 0)?;
        let mut h = both
            .broadcast_sub(&self.shift)?
            .broadcast_div(&self.scale)?;
        let mut total: Option<Var> = None;
        for (layers, lin) in self.blocks().into_iter().zip(&self.lins) {
            // The block, then its tap's term: two segments, so that the tap's gradient sums its
            // two consumers in the stored graph's order (bit-identical under recompute).
            let lin = lin.clone();
            h = checkpoint_one(&h, self.recompute, move |x| {
                let mut h = x.clone();
                for l in &layers {
                    h = match l {
                        Layer::Conv(c) => h.conv2d(&c.w, Some(&c.b), c.p)?,
                        Layer::Relu => h.relu()?,
                        Layer::MaxPool(p) => h.max_pool2d(*p)?,
                        Layer::Tap => h,
                    };
                }
                Ok(h)
            })?;
            let per = checkpoint_one(&h, self.recompute, move |f| tap_term(f, &lin, n))?;
            total = Some(match total {
                Some(t) => t.add(&per)?,
                None => per,
            });
        }
        total.ok_or_else(|| Error::arg("lpips", "no taps"))
    }

    /// A copy computing in `dtype` (f64 for finite-difference checks).
    pub fn to_dtype(&self, dtype: DType) -> Result<Lpips> {
        self.map_weights(&|t| t.to_dtype(dtype))
    }

    /// A copy with its weights on `device` (images on that device then stay there).
    pub fn to_device(&self, device: &Device) -> Result<Lpips> {
        self.map_weights(&|t| t.to_device(device))
    }

    fn map_weights(&self, f: &dyn Fn(&Tensor) -> Result<Tensor>) -> Result<Lpips> {
        let c = |v: &Var| -> Result<Var> { Ok(Var::constant(f(v.value())?)) };
        let layers = self
            .layers
            .iter()
            .map(|l| {
                Ok(match l {
                    Layer::Conv(k) => Layer::Conv(Conv {
                        w: c(&k.w)?,
                        b: c(&k.b)?,
                        p: k.p,
                    }),
                    Layer::Relu => Layer::Relu,
                    Layer::MaxPool(p) => Layer::MaxPool(*p),
                    Layer::Tap => Layer::Tap,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Lpips {
            trunk: self.trunk,
            layers,
            lins: self.lins.iter().map(c).collect::<Result<_>>()?,
            shift: c(&self.shift)?,
            scale: c(&self.scale)?,
            recompute: self.recompute,
        })
    }

    /// Mean distance over the batch for images in [0, 1] (the training loss form).
    pub fn loss01(&self, x: &Var, y: &Var) -> Result<Var> {
        self.distance(
            &x.scale(2.0)?.add_scalar(-1.0)?,
            &y.scale(2.0)?.add_scalar(-1.0)?,
        )?
        .mean_all()
    }
}

/// One tap's term `mean_hw(lin((f̂(x) − f̂(y))²))` per image, from the tap's features of both
/// images `[2n, C, H, W]` (x first).
fn tap_term(f: &Var, lin: &Var, n: usize) -> Result<Var> {
    let norm = f.mul(f)?.sum(&[1], true)?.sqrt()?.add_scalar(1e-10)?;
    let fhat = f.broadcast_div(&norm)?;
    let (a, b) = (fhat.narrow(0, 0, n)?, fhat.narrow(0, n, n)?);
    let d = a.sub(&b)?;
    d.mul(&d)?
        .conv2d(lin, None, Conv2dParams::default())?
        .mean(&[1, 2, 3], false)
}
