//! Linear (`weight [out, in]`), Conv2d (`weight [out, in/groups, kh, kw]`), GroupNorm and
//! LayerNorm, initialised as PyTorch initialises them when they are not loaded.

use crate::params::{Init, VarBuilder};
use lgaa_autodiff::Var;
use lgaa_tensor::{Conv2dParams, Error, Result};

/// `y = x·Wᵀ + b` over the last dimension (torch `nn.Linear`).
#[derive(Clone, Debug)]
pub struct Linear {
    pub weight: Var,
    pub bias: Option<Var>,
}

impl Linear {
    pub fn new(vb: &VarBuilder, in_dim: usize, out_dim: usize, bias: bool) -> Result<Linear> {
        let init = Init::torch_default(in_dim);
        let weight = vb.get_weight(&[out_dim, in_dim], "weight", init)?;
        let bias = if bias {
            Some(vb.get(&[out_dim], "bias", init)?)
        } else {
            None
        };
        Ok(Linear { weight, bias })
    }

    pub fn in_dim(&self) -> usize {
        self.weight.shape()[1]
    }

    pub fn out_dim(&self) -> usize {
        self.weight.shape()[0]
    }

    /// `[…, in] → […, out]`; the leading dimensions are flattened into one gemm.
    pub fn forward(&self, x: &Var) -> Result<Var> {
        let s = x.shape().to_vec();
        let (i, o) = (self.in_dim(), self.out_dim());
        if s.last() != Some(&i) {
            return Err(Error::shape(
                "Linear",
                format!("input {s:?} for weight [{o}, {i}]"),
            ));
        }
        let rows: usize = s[..s.len() - 1].iter().product();
        let mut y = x.reshape(&[rows, i])?.matmul(&self.weight.t()?)?;
        if let Some(b) = &self.bias {
            y = y.broadcast_add(b)?;
        }
        let mut out = s;
        *out.last_mut().unwrap() = o; // invariant: checked non-empty above
        y.reshape(&out)
    }
}

/// torch `nn.Conv2d` (square kernels, the only kind these models use).
#[derive(Clone, Debug)]
pub struct Conv2d {
    pub weight: Var,
    pub bias: Option<Var>,
    pub params: Conv2dParams,
}

impl Conv2d {
    pub fn new(
        vb: &VarBuilder,
        in_ch: usize,
        out_ch: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
    ) -> Result<Conv2d> {
        Conv2d::with_init(
            vb,
            in_ch,
            out_ch,
            kernel,
            stride,
            padding,
            Init::torch_default(in_ch * kernel * kernel),
        )
    }

    /// A convolution whose weight and bias start from `init` (zero for the LGAA zero convs).
    pub fn with_init(
        vb: &VarBuilder,
        in_ch: usize,
        out_ch: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        init: Init,
    ) -> Result<Conv2d> {
        let weight = vb.get_weight(&[out_ch, in_ch, kernel, kernel], "weight", init)?;
        let bias = Some(vb.get(&[out_ch], "bias", init)?);
        let params = Conv2dParams {
            stride: (stride, stride),
            padding: (padding, padding),
            ..Default::default()
        };
        Ok(Conv2d {
            weight,
            bias,
            params,
        })
    }

    pub fn forward(&self, x: &Var) -> Result<Var> {
        x.conv2d(&self.weight, self.bias.as_ref(), self.params)
    }
}

/// torch `nn.PixelShuffle(r)`: `[N, C·r², H, W] → [N, C, H·r, W·r]` with
/// `out[n, c, h·r + i, w·r + j] = in[n, c·r² + i·r + j, h, w]` (a reshape and a permute).
pub fn pixel_shuffle(x: &Var, r: usize) -> Result<Var> {
    let (n, c, h, w) = match x.shape() {
        &[n, c, h, w] if r > 0 && c % (r * r) == 0 => (n, c / (r * r), h, w),
        s => {
            return Err(Error::shape(
                "pixel_shuffle",
                format!("input {s:?}, expected [N, C·{r}², H, W]"),
            ))
        }
    };
    x.reshape(&[n, c, r, r, h, w])?
        .permute(&[0, 1, 4, 2, 5, 3])?
        .reshape(&[n, c, h * r, w * r])
}

/// torch `nn.GroupNorm(groups, channels, eps)` with affine parameters.
#[derive(Clone, Debug)]
pub struct GroupNorm {
    pub weight: Var,
    pub bias: Var,
    pub groups: usize,
    pub eps: f64,
}

impl GroupNorm {
    pub fn new(vb: &VarBuilder, groups: usize, channels: usize, eps: f64) -> Result<GroupNorm> {
        if groups == 0 || channels % groups != 0 {
            return Err(Error::arg(
                "GroupNorm",
                format!("`{}`: {channels} channels in {groups} groups", vb.path()),
            ));
        }
        Ok(GroupNorm {
            weight: vb.get(&[channels], "weight", Init::ONES)?,
            bias: vb.get(&[channels], "bias", Init::ZEROS)?,
            groups,
            eps,
        })
    }

    pub fn forward(&self, x: &Var) -> Result<Var> {
        x.group_norm(self.groups, Some(&self.weight), Some(&self.bias), self.eps)
    }
}

/// torch `nn.LayerNorm(dim, eps)` over the last dimension.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    pub weight: Var,
    pub bias: Var,
    pub eps: f64,
}

impl LayerNorm {
    pub fn new(vb: &VarBuilder, dim: usize, eps: f64) -> Result<LayerNorm> {
        Ok(LayerNorm {
            weight: vb.get(&[dim], "weight", Init::ONES)?,
            bias: vb.get(&[dim], "bias", Init::ZEROS)?,
            eps,
        })
    }

    pub fn forward(&self, x: &Var) -> Result<Var> {
        x.layer_norm(
            self.weight.shape()[0],
            Some(&self.weight),
            Some(&self.bias),
            self.eps,
        )
    }
}
