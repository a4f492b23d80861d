//! conv2d / conv_transpose2d, pooling, resampling and padding on `Var`, each one node whose backward
//! is the tensor crate's fused kernel.

use crate::Var;
use lgaa_tensor::ops::conv::{conv2d_backward, conv_transpose2d_backward, ConvGrads};
use lgaa_tensor::ops::pad::pad2d_backward;
use lgaa_tensor::ops::pool::{avg_pool2d_backward, max_pool2d_backward};
use lgaa_tensor::ops::resample::{resize_bilinear_backward, upsample_nearest2x_backward};
use lgaa_tensor::{Conv2dParams, ConvTranspose2dParams, PadMode, Pool2dParams, Result, Tensor};

/// Records a convolution node: `backward(x, w, grad_out, need)` gives (dx, dw, db) for the
/// gradients asked for in `need`.
fn conv_node(
    name: &'static str,
    y: Tensor,
    x: &Var,
    weight: &Var,
    bias: Option<&Var>,
    backward: impl Fn(&Tensor, &Tensor, &Tensor, (bool, bool, bool)) -> Result<ConvGrads>
        + Send
        + 'static,
) -> Var {
    let (xt, wt) = (x.value().clone(), weight.value().clone());
    let need = (
        x.is_tracked(),
        weight.is_tracked(),
        bias.is_some_and(|b| b.is_tracked()),
    );
    let has_bias = bias.is_some();
    let mut inputs = vec![x, weight];
    inputs.extend(bias);
    Var::from_op(name, y, &inputs, move |g| {
        let (dx, dw, db) = backward(&xt, &wt, g, need)?;
        Ok(if has_bias {
            vec![dx, dw, db]
        } else {
            vec![dx, dw]
        })
    })
}

impl Var {
    /// torch `conv2d`: input `[N, C, H, W]`, weight `[O, C/groups, kh, kw]`, bias `[O]`.
    pub fn conv2d(&self, weight: &Var, bias: Option<&Var>, p: Conv2dParams) -> Result<Var> {
        let y = self
            .value()
            .conv2d(weight.value(), bias.map(|b| b.value()), p)?;
        Ok(conv_node(
            "conv2d",
            y,
            self,
            weight,
            bias,
            move |x, w, g, need| conv2d_backward(x, w, g, p, need),
        ))
    }

    /// torch `conv_transpose2d`: weight `[C_in, C_out/groups, kh, kw]`.
    pub fn conv_transpose2d(
        &self,
        weight: &Var,
        bias: Option<&Var>,
        p: ConvTranspose2dParams,
    ) -> Result<Var> {
        let y = self
            .value()
            .conv_transpose2d(weight.value(), bias.map(|b| b.value()), p)?;
        Ok(conv_node(
            "conv_transpose2d",
            y,
            self,
            weight,
            bias,
            move |x, w, g, need| conv_transpose2d_backward(x, w, g, p, need),
        ))
    }

    pub fn max_pool2d(&self, p: Pool2dParams) -> Result<Var> {
        let y = self.value().max_pool2d(p)?;
        let x = self.value().clone();
        Ok(Var::from_op("max_pool2d", y, &[self], move |g| {
            Ok(vec![Some(max_pool2d_backward(&x, g, p)?)])
        }))
    }

    pub fn avg_pool2d(&self, p: Pool2dParams, count_include_pad: bool) -> Result<Var> {
        let y = self.value().avg_pool2d(p, count_include_pad)?;
        let s = self.shape().to_vec();
        Ok(Var::from_op("avg_pool2d", y, &[self], move |g| {
            Ok(vec![Some(avg_pool2d_backward(
                &s,
                g,
                p,
                count_include_pad,
            )?)])
        }))
    }

    pub fn upsample_nearest2x(&self) -> Result<Var> {
        let y = self.value().upsample_nearest2x()?;
        Ok(Var::from_op("upsample_nearest2x", y, &[self], |g| {
            Ok(vec![Some(upsample_nearest2x_backward(g)?)])
        }))
    }

    /// Bilinear resize with align_corners = false (torch `F.interpolate(mode="bilinear")`).
    pub fn resize_bilinear(&self, out_h: usize, out_w: usize) -> Result<Var> {
        let y = self.value().resize_bilinear(out_h, out_w)?;
        let s = self.shape().to_vec();
        Ok(Var::from_op("resize_bilinear", y, &[self], move |g| {
            Ok(vec![Some(resize_bilinear_backward(&s, g)?)])
        }))
    }

    /// Pads the last two dims by `(left, right, top, bottom)`.
    pub fn pad2d(
        &self,
        left: usize,
        right: usize,
        top: usize,
        bottom: usize,
        mode: PadMode,
    ) -> Result<Var> {
        let y = self.value().pad2d(left, right, top, bottom, mode)?;
        Ok(Var::from_op("pad2d", y, &[self], move |g| {
            Ok(vec![Some(pad2d_backward(
                g, left, right, top, bottom, mode,
            )?)])
        }))
    }
}
