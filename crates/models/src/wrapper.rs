//! The LGAA Wrapper (docs/architecture.md §2): for the middle block and every output block `F` of a frozen
//! prior UNet, a wrapped copy that uses the *same* frozen weights and adds learnable
//! zero-initialised 1×1 convolutions `ZC`:
//!
//! `Y' = F(X_in, X_res + ZC(X_res), C) + ZC(Y)`
//!
//! where `X_in` is the previous wrapped block's output (the encoder output for the middle block,
//! which has no skip input), `X_res` the prior's skip feature that `F` concatenates and `Y` the
//! prior's own output of `F`. At initialisation every `ZC` is zero, so the wrapped stream
//! reproduces the prior's decoder exactly; gradients flow through the frozen blocks to the `ZC`s.
//!
//! Parameter names, under the builder given to [`Wrapper::new`]: `middle_block.zc_out`,
//! `output_blocks.{i}.zc_skip`, `output_blocks.{i}.zc_out` (each a 1×1 conv `weight`/`bias`).
//!
//! The paper's "w/o Wrapper" ablation ([`Wrapper::cloned`]): the blocks are trainable clones of
//! the prior's, initialised from its weights, and there are no zero convs: `Y' = F'(X_in, X_res, C)`.
//! At initialisation this too reproduces the prior's decoder exactly. The clones are named as the
//! prior names its blocks (`middle_block.*`, `output_blocks.{i}.*`) under the given builder.

use crate::layers::Conv2d;
use crate::params::{Init, VarBuilder};
use crate::unet::{Block, UNet, UNetOutput};
use lgaa_autodiff::{checkpoint, Var};
use lgaa_tensor::{Error, Result, Tensor};
use std::sync::Arc;

#[derive(Clone, Debug)]
pub struct WrappedBlock {
    /// The prior's frozen block (shared weights).
    pub block: Block,
    /// `ZC` on the skip feature; `None` for the middle block (and for cloned blocks).
    pub zc_skip: Option<Conv2d>,
    /// `ZC` on the prior's output `Y`; `None` for cloned blocks.
    pub zc_out: Option<Conv2d>,
    /// Width of the block's output `Y`.
    pub out_channels: usize,
}

#[derive(Clone, Debug)]
pub struct Wrapper {
    pub middle_block: WrappedBlock,
    pub output_blocks: Vec<WrappedBlock>,
    /// Run each wrapped block under gradient checkpointing (its activations are recomputed
    /// during backward instead of kept).
    pub recompute: bool,
    /// The "w/o Wrapper" ablation: trainable cloned blocks, no zero convs.
    pub cloned: bool,
}

/// The wrapped decoder stream.
#[derive(Clone, Debug)]
pub struct WrapperOutput {
    pub middle: Var,
    /// `Y'` of every output block, in order.
    pub outputs: Vec<Var>,
}

fn zero_conv(vb: &VarBuilder, ch: usize) -> Result<Conv2d> {
    Conv2d::with_init(vb, ch, ch, 1, 1, 0, Init::ZEROS)
}

/// Output channels of a block of `unet` (the width of `Y`).
fn out_channels(b: &Block) -> Result<usize> {
    use crate::unet::Layer;
    b.layers
        .last()
        .map(|l| match l {
            Layer::Res(r) => r.out_conv.weight.shape()[0],
            Layer::Up(u) => u.conv.weight.shape()[0],
            Layer::Attn(a) => a.proj_out.weight.shape()[0],
            Layer::Conv(c) => c.weight.shape()[0],
            Layer::Down(d) => d.op.weight.shape()[0],
        })
        .ok_or_else(|| Error::arg("Wrapper", "an empty block"))
}

impl Wrapper {
    /// Wraps `prior` (its weights are shared, not copied). The `ZC`s are trainable and
    /// zero-initialised when `vb`'s source does not hold them.
    pub fn new(prior: &UNet, vb: &VarBuilder) -> Result<Wrapper> {
        let vb = vb.trainable().init_missing();
        let mid_ch = out_channels(&prior.middle_block)?;
        let middle_block = WrappedBlock {
            block: prior.middle_block.clone(),
            zc_skip: None,
            zc_out: Some(zero_conv(&vb.pp("middle_block").pp("zc_out"), mid_ch)?),
            out_channels: mid_ch,
        };
        let n = prior.output_blocks.len();
        let mut output_blocks = Vec::with_capacity(n);
        for (i, b) in prior.output_blocks.iter().enumerate() {
            let skip_ch = prior.skip_channels[prior.skip_channels.len() - 1 - i];
            let p = vb.pp("output_blocks").pp(i);
            let out_ch = out_channels(b)?;
            output_blocks.push(WrappedBlock {
                block: b.clone(),
                zc_skip: Some(zero_conv(&p.pp("zc_skip"), skip_ch)?),
                zc_out: Some(zero_conv(&p.pp("zc_out"), out_ch)?),
                out_channels: out_ch,
            });
        }
        Ok(Wrapper {
            middle_block,
            output_blocks,
            recompute: false,
            cloned: false,
        })
    }

    /// The "w/o Wrapper" ablation: trainable copies of `prior`'s middle and output blocks under
    /// `vb`, starting from the weights of the prior built at `prior_path` (the path of the builder
    /// the prior was built from, e.g. `model.diffusion_model`) unless `vb`'s source holds them.
    pub fn cloned(prior: &UNet, vb: &VarBuilder, prior_path: &str) -> Result<Wrapper> {
        let vb = vb.trainable().init_from(prior_path);
        let (middle, outputs) = UNet::decoder_blocks(&prior.config, &vb)?;
        let wrap = |block: Block| -> Result<WrappedBlock> {
            Ok(WrappedBlock {
                out_channels: out_channels(&block)?,
                block,
                zc_skip: None,
                zc_out: None,
            })
        };
        Ok(Wrapper {
            middle_block: wrap(middle)?,
            output_blocks: outputs.into_iter().map(wrap).collect::<Result<_>>()?,
            recompute: false,
            cloned: true,
        })
    }

    /// The wrapped stream from a prior pass (`prior` computed without gradients: its features are
    /// constants here). `context` and `num_views` as given to the prior.
    pub fn forward(
        &self,
        prior: &UNetOutput,
        context: Option<&Var>,
        num_views: usize,
    ) -> Result<WrapperOutput> {
        let mut h = Wrapper::stream_input(prior)?.clone();
        let mut outputs = Vec::with_capacity(self.output_blocks.len());
        for k in 0..self.num_blocks() {
            h = self.step(k, &h, prior, context, num_views)?;
            outputs.push(h.clone());
        }
        let middle = outputs.remove(0);
        Ok(WrapperOutput { middle, outputs })
    }

    /// Wrapped blocks in stream order: the middle block, then every output block.
    pub fn num_blocks(&self) -> usize {
        1 + self.output_blocks.len()
    }

    /// The input of the wrapped stream: the prior's encoder output (the last skip feature).
    pub fn stream_input(prior: &UNetOutput) -> Result<&Var> {
        prior
            .skips
            .last()
            .ok_or_else(|| Error::arg("Wrapper::forward", "no encoder features"))
    }

    /// One wrapped block of the stream: `k = 0` is the middle block, `k = 1 + i` output block `i`.
    /// `x_in` is the previous step's output ([`Wrapper::stream_input`] for `k = 0`). Exposed so
    /// that the Switcher can exchange features between two streams after every block.
    pub fn step(
        &self,
        k: usize,
        x_in: &Var,
        prior: &UNetOutput,
        context: Option<&Var>,
        num_views: usize,
    ) -> Result<Var> {
        self.step_with_pose(k, x_in, prior, context, num_views, None)
    }

    /// As [`Wrapper::step`] for a prior run with IDArb's CaPE poses `[B, M, n]`
    /// ([`UNet::forward_with_pose`]): the wrapped blocks must see the poses the prior saw, or the
    /// stream would not reproduce the prior at initialisation.
    pub fn step_with_pose(
        &self,
        k: usize,
        x_in: &Var,
        prior: &UNetOutput,
        context: Option<&Var>,
        num_views: usize,
        pose: Option<&Tensor>,
    ) -> Result<Var> {
        let n = self.output_blocks.len();
        if prior.outputs.len() != n || prior.skips.len() != n {
            return Err(Error::arg(
                "Wrapper::forward",
                format!(
                    "{} skips and {} outputs for {n} wrapped output blocks",
                    prior.skips.len(),
                    prior.outputs.len()
                ),
            ));
        }
        if k == 0 {
            return self.run(
                &self.middle_block,
                x_in,
                None,
                &prior.middle,
                &prior.emb,
                context,
                num_views,
                pose,
            );
        }
        let i = k - 1;
        let wb = self.output_blocks.get(i).ok_or_else(|| {
            Error::arg(
                "Wrapper::step",
                format!("block {k} of {}", self.num_blocks()),
            )
        })?;
        let skip = &prior.skips[n - 1 - i];
        self.run(
            wb,
            x_in,
            Some(skip),
            &prior.outputs[i],
            &prior.emb,
            context,
            num_views,
            pose,
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        wb: &WrappedBlock,
        x_in: &Var,
        skip: Option<&Var>,
        y: &Var,
        emb: &Var,
        context: Option<&Var>,
        views: usize,
        pose: Option<&Tensor>,
    ) -> Result<Var> {
        // The block's input: X_in, or cat(X_in, X_res + ZC(X_res)) for an output block
        // (cat(X_in, X_res) for a cloned one).
        let input = match (skip, &wb.zc_skip) {
            (Some(s), Some(zc)) => Var::cat(&[x_in, &s.add(&zc.forward(s)?)?], 1)?,
            (Some(s), None) if self.cloned => Var::cat(&[x_in, s], 1)?,
            (None, None) => x_in.clone(),
            _ => {
                return Err(Error::arg(
                    "Wrapper",
                    "a skip feature without its zero conv (or the reverse)",
                ))
            }
        };
        let f = if self.recompute {
            let block = wb.block.clone();
            let pose = pose.cloned();
            let has_ctx = context.is_some();
            let mut ins: Vec<&Var> = vec![&input, emb];
            ins.extend(context);
            let out = checkpoint(
                &ins,
                Arc::new(move |v: &[Var]| {
                    Ok(vec![block.forward_with_pose(
                        &v[0],
                        &v[1],
                        if has_ctx { Some(&v[2]) } else { None },
                        views,
                        pose.as_ref(),
                    )?])
                }),
            )?;
            out.into_iter()
                .next()
                .ok_or_else(|| Error::arg("Wrapper", "checkpoint returned no output"))?
        } else {
            wb.block
                .forward_with_pose(&input, emb, context, views, pose)?
        };
        match &wb.zc_out {
            Some(zc) => f.add(&zc.forward(y)?),
            None => Ok(f),
        }
    }
}
