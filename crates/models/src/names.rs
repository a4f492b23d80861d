//! ldm ↔ diffusers UNet parameter names (docs/facts.md §2), for SD-2.1-shaped UNets with
//! `num_res_blocks` ResBlocks per level (2 for SD-2.1, MVDream and IDArb). Keys are given without
//! the `model.diffusion_model.` / `unet.` prefix.
//!
//! - `time_embed.{0,2}` ↔ `time_embedding.linear_{1,2}`; `input_blocks.0.0` ↔ `conv_in`;
//!   `out.0` ↔ `conv_norm_out`; `out.2` ↔ `conv_out`;
//! - `input_blocks.{(r+1)i+j+1}.0` ↔ `down_blocks.i.resnets.j`, `.1` ↔ `down_blocks.i.attentions.j`,
//!   `input_blocks.{(r+1)(i+1)}.0.op` ↔ `down_blocks.i.downsamplers.0.conv` (r = num_res_blocks);
//! - `middle_block.0/1/2` ↔ `mid_block.resnets.0 / attentions.0 / resnets.1`;
//! - `output_blocks.{(r+1)i+j}.0` ↔ `up_blocks.i.resnets.j`, `.1` ↔ `up_blocks.i.attentions.j`,
//!   the Upsample's `conv` (index 1 or 2) ↔ `up_blocks.i.upsamplers.0.conv`;
//! - inside ResBlocks `in_layers.0/in_layers.2/emb_layers.1/out_layers.0/out_layers.3/
//!   skip_connection` ↔ `norm1/conv1/time_emb_proj/norm2/conv2/conv_shortcut`; transformer
//!   internals keep their names; `camera_embed` (MVDream only) has no diffusers counterpart and
//!   passes through unchanged.
//!
//! The SD VAE (docs/facts.md §3), ldm `AutoencoderKL` ↔ diffusers `AutoencoderKL`, with `L` levels:
//!
//! - `{encoder,decoder}.norm_out` ↔ `conv_norm_out`; `mid.block_1/attn_1/block_2` ↔
//!   `mid_block.resnets.0/attentions.0/resnets.1`;
//! - `encoder.down.i.block.j` ↔ `encoder.down_blocks.i.resnets.j`, `encoder.down.i.downsample.conv`
//!   ↔ `encoder.down_blocks.i.downsamplers.0.conv`;
//! - `decoder.up.{L−1−i}.block.j` ↔ `decoder.up_blocks.i.resnets.j` (diffusers counts the decoder
//!   levels from the deepest), `decoder.up.{L−1−i}.upsample.conv` ↔
//!   `decoder.up_blocks.i.upsamplers.0.conv`;
//! - resnets: `nin_shortcut` ↔ `conv_shortcut`, the rest keep their names; the mid attention's
//!   `norm/q/k/v/proj_out` ↔ `group_norm/to_q/to_k/to_v/to_out.0` (older diffusers files:
//!   `group_norm/query/key/value/proj_attn`), whose weights are 1×1 convs `[C, C, 1, 1]` in ldm
//!   and Linear `[C, C]` in diffusers ([`vae_from_diffusers`] reshapes them);
//! - `quant_conv`, `post_quant_conv`, `conv_in`, `conv_out` keep their names.

use crate::unet::UNetConfig;
use lgaa_tensor::{Error, Result, Tensor};
use std::collections::BTreeMap;

const RES_PARTS: &[(&str, &str)] = &[
    ("in_layers.0", "norm1"),
    ("in_layers.2", "conv1"),
    ("emb_layers.1", "time_emb_proj"),
    ("out_layers.0", "norm2"),
    ("out_layers.3", "conv2"),
    ("skip_connection", "conv_shortcut"),
];

fn bad(key: &str, why: &str) -> Error {
    Error::arg("names", format!("`{key}`: {why}"))
}

/// Splits `a.b.rest` at the first two dots: (`a`, `b`, `rest`).
fn num(s: &str, key: &str) -> Result<usize> {
    s.parse().map_err(|_| bad(key, "expected a block index"))
}

fn split_first(s: &str) -> (&str, &str) {
    s.split_once('.').unwrap_or((s, ""))
}

fn res_to_diffusers(rest: &str, key: &str) -> Result<String> {
    for (l, d) in RES_PARTS {
        if let Some(r) = rest.strip_prefix(l).and_then(|r| r.strip_prefix('.')) {
            return Ok(format!("{d}.{r}"));
        }
    }
    Err(bad(key, "not a ResBlock parameter"))
}

fn res_to_ldm(rest: &str, key: &str) -> Result<String> {
    for (l, d) in RES_PARTS {
        if let Some(r) = rest.strip_prefix(d).and_then(|r| r.strip_prefix('.')) {
            return Ok(format!("{l}.{r}"));
        }
    }
    Err(bad(key, "not a resnet parameter"))
}

/// The diffusers name of an ldm UNet parameter.
pub fn ldm_to_diffusers(key: &str, num_res_blocks: usize) -> Result<String> {
    let r = num_res_blocks;
    let (head, rest) = split_first(key);
    match head {
        "time_embed" => match split_first(rest) {
            ("0", p) => Ok(format!("time_embedding.linear_1.{p}")),
            ("2", p) => Ok(format!("time_embedding.linear_2.{p}")),
            _ => Err(bad(key, "time_embed has layers 0 and 2")),
        },
        "camera_embed" => Ok(key.to_string()),
        "out" => match split_first(rest) {
            ("0", p) => Ok(format!("conv_norm_out.{p}")),
            ("2", p) => Ok(format!("conv_out.{p}")),
            _ => Err(bad(key, "out has layers 0 and 2")),
        },
        "input_blocks" => {
            let (n, rest) = split_first(rest);
            let n = num(n, key)?;
            let (m, p) = split_first(rest);
            if n == 0 {
                return match m {
                    "0" => Ok(format!("conv_in.{p}")),
                    _ => Err(bad(key, "input_blocks.0 is one conv")),
                };
            }
            let (i, j) = ((n - 1) / (r + 1), (n - 1) % (r + 1));
            match (j == r, m) {
                (false, "0") => Ok(format!(
                    "down_blocks.{i}.resnets.{j}.{}",
                    res_to_diffusers(p, key)?
                )),
                (false, "1") => Ok(format!("down_blocks.{i}.attentions.{j}.{p}")),
                (true, "0") => p
                    .strip_prefix("op.")
                    .map(|p| format!("down_blocks.{i}.downsamplers.0.conv.{p}"))
                    .ok_or_else(|| bad(key, "a Downsample holds `op`")),
                _ => Err(bad(key, "unexpected layer index")),
            }
        }
        "middle_block" => match split_first(rest) {
            ("0", p) => Ok(format!("mid_block.resnets.0.{}", res_to_diffusers(p, key)?)),
            ("1", p) => Ok(format!("mid_block.attentions.0.{p}")),
            ("2", p) => Ok(format!("mid_block.resnets.1.{}", res_to_diffusers(p, key)?)),
            _ => Err(bad(key, "middle_block has layers 0, 1, 2")),
        },
        "output_blocks" => {
            let (n, rest) = split_first(rest);
            let n = num(n, key)?;
            let (i, j) = (n / (r + 1), n % (r + 1));
            let (m, p) = split_first(rest);
            match m {
                "0" => Ok(format!(
                    "up_blocks.{i}.resnets.{j}.{}",
                    res_to_diffusers(p, key)?
                )),
                "1" | "2" if p.starts_with("conv.") => {
                    Ok(format!("up_blocks.{i}.upsamplers.0.{p}"))
                }
                "1" => Ok(format!("up_blocks.{i}.attentions.{j}.{p}")),
                _ => Err(bad(key, "unexpected layer index")),
            }
        }
        _ => Err(bad(key, "not an ldm UNet parameter")),
    }
}

/// The ldm name of a diffusers UNet parameter. `has_attention(i)` says whether level `i` of the
/// decoder (diffusers `up_blocks.i`) has attentions, which decides whether its Upsample sits at
/// layer index 1 or 2 (for SD-2.1: every level but `up_blocks.0`).
pub fn diffusers_to_ldm(
    key: &str,
    num_res_blocks: usize,
    up_has_attention: impl Fn(usize) -> bool,
) -> Result<String> {
    let r = num_res_blocks;
    let (head, rest) = split_first(key);
    let idx = |s: &str| -> Result<(usize, String, usize, String)> {
        // `<i>.<kind>.<j>.<rest>`
        let (i, rest) = split_first(s);
        let (kind, rest) = split_first(rest);
        let (j, p) = split_first(rest);
        Ok((num(i, key)?, kind.to_string(), num(j, key)?, p.to_string()))
    };
    match head {
        "time_embedding" => match split_first(rest) {
            ("linear_1", p) => Ok(format!("time_embed.0.{p}")),
            ("linear_2", p) => Ok(format!("time_embed.2.{p}")),
            _ => Err(bad(key, "time_embedding has linear_1 and linear_2")),
        },
        "camera_embed" => Ok(key.to_string()),
        "conv_in" => Ok(format!("input_blocks.0.0.{rest}")),
        "conv_norm_out" => Ok(format!("out.0.{rest}")),
        "conv_out" => Ok(format!("out.2.{rest}")),
        "down_blocks" => {
            let (i, kind, j, p) = idx(rest)?;
            match kind.as_str() {
                "resnets" => Ok(format!(
                    "input_blocks.{}.0.{}",
                    (r + 1) * i + j + 1,
                    res_to_ldm(&p, key)?
                )),
                "attentions" => Ok(format!("input_blocks.{}.1.{p}", (r + 1) * i + j + 1)),
                "downsamplers" => p
                    .strip_prefix("conv.")
                    .map(|p| format!("input_blocks.{}.0.op.{p}", (r + 1) * (i + 1)))
                    .ok_or_else(|| bad(key, "a downsampler holds `conv`")),
                _ => Err(bad(key, "unknown down block part")),
            }
        }
        "mid_block" => {
            let (kind, rest) = split_first(rest);
            let (j, p) = split_first(rest);
            match (kind, j) {
                ("resnets", "0") => Ok(format!("middle_block.0.{}", res_to_ldm(p, key)?)),
                ("attentions", "0") => Ok(format!("middle_block.1.{p}")),
                ("resnets", "1") => Ok(format!("middle_block.2.{}", res_to_ldm(p, key)?)),
                _ => Err(bad(key, "unknown mid block part")),
            }
        }
        "up_blocks" => {
            let (i, kind, j, p) = idx(rest)?;
            match kind.as_str() {
                "resnets" => Ok(format!(
                    "output_blocks.{}.0.{}",
                    (r + 1) * i + j,
                    res_to_ldm(&p, key)?
                )),
                "attentions" => Ok(format!("output_blocks.{}.1.{p}", (r + 1) * i + j)),
                "upsamplers" => {
                    let m = if up_has_attention(i) { 2 } else { 1 };
                    Ok(format!("output_blocks.{}.{m}.{p}", (r + 1) * i + r))
                }
                _ => Err(bad(key, "unknown up block part")),
            }
        }
        _ => Err(bad(key, "not a diffusers UNet parameter")),
    }
}

/// Whether diffusers `up_blocks.i` of a UNet built from `cfg` has attentions (it is level
/// `L − 1 − i`, at downsample factor `2^(L−1−i)`).
pub fn up_block_has_attention(cfg: &UNetConfig, i: usize) -> bool {
    let levels = cfg.channel_mult.len();
    i < levels
        && cfg
            .attention_resolutions
            .contains(&(1usize << (levels - 1 - i)))
}

/// A diffusers `UNet2DConditionModel` state dict renamed to the ldm names of a UNet built from
/// `cfg` (no prefix). Keys that do not map are kept under their own name, so that loading reports
/// them as unexpected together with every other problem.
pub fn unet_from_diffusers(
    tensors: BTreeMap<String, Tensor>,
    cfg: &UNetConfig,
) -> BTreeMap<String, Tensor> {
    tensors
        .into_iter()
        .map(|(k, v)| {
            let name = diffusers_to_ldm(&k, cfg.num_res_blocks, |i| up_block_has_attention(cfg, i))
                .unwrap_or(k);
            (name, v)
        })
        .collect()
}

const VAE_RES_PARTS: &[(&str, &str)] = &[
    ("norm1", "norm1"),
    ("conv1", "conv1"),
    ("norm2", "norm2"),
    ("conv2", "conv2"),
    ("nin_shortcut", "conv_shortcut"),
];

/// (ldm, diffusers) parts of the VAE mid attention; the legacy diffusers names follow.
const VAE_ATTN_PARTS: &[(&str, &str)] = &[
    ("norm", "group_norm"),
    ("q", "to_q"),
    ("k", "to_k"),
    ("v", "to_v"),
    ("proj_out", "to_out.0"),
    ("q", "query"),
    ("k", "key"),
    ("v", "value"),
    ("proj_out", "proj_attn"),
];

/// Renames the first matching part of `rest` (`<part>.<param>`), `fwd` = ldm → diffusers.
fn part(rest: &str, table: &[(&str, &str)], fwd: bool, key: &str) -> Result<String> {
    for (l, d) in table {
        let (from, to) = if fwd { (l, d) } else { (d, l) };
        if let Some(p) = rest.strip_prefix(from).and_then(|r| r.strip_prefix('.')) {
            return Ok(format!("{to}.{p}"));
        }
    }
    Err(bad(key, "not a VAE resnet or attention parameter"))
}

/// The ldm name of a diffusers `AutoencoderKL` parameter; `levels` = `len(ch_mult)`.
pub fn diffusers_vae_to_ldm(key: &str, levels: usize) -> Result<String> {
    let (head, rest) = split_first(key);
    match head {
        "quant_conv" | "post_quant_conv" => return Ok(key.to_string()),
        "encoder" | "decoder" => {}
        _ => return Err(bad(key, "not a diffusers VAE parameter")),
    }
    let (what, rest) = split_first(rest);
    let body = match what {
        "conv_in" | "conv_out" => format!("{what}.{rest}"),
        "conv_norm_out" => format!("norm_out.{rest}"),
        "mid_block" => {
            let (kind, rest) = split_first(rest);
            let (j, p) = split_first(rest);
            match (kind, j) {
                ("resnets", "0") => format!("mid.block_1.{}", part(p, VAE_RES_PARTS, false, key)?),
                ("resnets", "1") => format!("mid.block_2.{}", part(p, VAE_RES_PARTS, false, key)?),
                ("attentions", "0") => {
                    format!("mid.attn_1.{}", part(p, VAE_ATTN_PARTS, false, key)?)
                }
                _ => return Err(bad(key, "unknown mid block part")),
            }
        }
        "down_blocks" | "up_blocks" => {
            let (i, rest) = split_first(rest);
            let i = num(i, key)?;
            if i >= levels {
                return Err(bad(key, "block index beyond the model's levels"));
            }
            let (kind, rest) = split_first(rest);
            let (j, p) = split_first(rest);
            let (enc, level) = match (head, what) {
                ("encoder", "down_blocks") => (true, i),
                ("decoder", "up_blocks") => (false, levels - 1 - i),
                _ => return Err(bad(key, "encoders have down_blocks, decoders up_blocks")),
            };
            let lvl = if enc { "down" } else { "up" };
            match (kind, enc) {
                ("resnets", _) => format!(
                    "{lvl}.{level}.block.{}.{}",
                    num(j, key)?,
                    part(p, VAE_RES_PARTS, false, key)?
                ),
                ("downsamplers", true) | ("upsamplers", false) if j == "0" => {
                    let r = if enc { "downsample" } else { "upsample" };
                    let p = p
                        .strip_prefix("conv.")
                        .ok_or_else(|| bad(key, "a resampler holds `conv`"))?;
                    format!("{lvl}.{level}.{r}.conv.{p}")
                }
                _ => return Err(bad(key, "unknown VAE block part")),
            }
        }
        _ => return Err(bad(key, "unknown VAE part")),
    };
    Ok(format!("{head}.{body}"))
}

/// The diffusers name of an ldm VAE parameter (current diffusers names); `levels` = `len(ch_mult)`.
pub fn ldm_vae_to_diffusers(key: &str, levels: usize) -> Result<String> {
    let (head, rest) = split_first(key);
    match head {
        "quant_conv" | "post_quant_conv" => return Ok(key.to_string()),
        "encoder" | "decoder" => {}
        _ => return Err(bad(key, "not an ldm VAE parameter")),
    }
    let (what, rest) = split_first(rest);
    let body = match what {
        "conv_in" | "conv_out" => format!("{what}.{rest}"),
        "norm_out" => format!("conv_norm_out.{rest}"),
        "mid" => {
            let (kind, p) = split_first(rest);
            match kind {
                "block_1" => format!("mid_block.resnets.0.{}", part(p, VAE_RES_PARTS, true, key)?),
                "block_2" => format!("mid_block.resnets.1.{}", part(p, VAE_RES_PARTS, true, key)?),
                "attn_1" => format!(
                    "mid_block.attentions.0.{}",
                    part(p, &VAE_ATTN_PARTS[..5], true, key)?
                ),
                _ => return Err(bad(key, "unknown mid part")),
            }
        }
        "down" | "up" => {
            let (level, rest) = split_first(rest);
            let level = num(level, key)?;
            if level >= levels {
                return Err(bad(key, "level beyond the model's levels"));
            }
            let enc = head == "encoder";
            if enc != (what == "down") {
                return Err(bad(key, "encoders have down levels, decoders up levels"));
            }
            let (i, blocks) = if enc {
                (level, "down_blocks")
            } else {
                (levels - 1 - level, "up_blocks")
            };
            let (kind, rest) = split_first(rest);
            match kind {
                "block" => {
                    let (j, p) = split_first(rest);
                    format!(
                        "{blocks}.{i}.resnets.{}.{}",
                        num(j, key)?,
                        part(p, VAE_RES_PARTS, true, key)?
                    )
                }
                "downsample" | "upsample" if (kind == "downsample") == enc => {
                    let r = if enc { "downsamplers" } else { "upsamplers" };
                    let p = rest
                        .strip_prefix("conv.")
                        .ok_or_else(|| bad(key, "a resampler holds `conv`"))?;
                    format!("{blocks}.{i}.{r}.0.conv.{p}")
                }
                _ => return Err(bad(key, "unknown VAE level part")),
            }
        }
        _ => return Err(bad(key, "unknown VAE part")),
    };
    Ok(format!("{head}.{body}"))
}

/// A diffusers `AutoencoderKL` state dict renamed to ldm names (no prefix), the mid attention's
/// Linear weights `[C, C]` reshaped to the 1×1 conv weights `[C, C, 1, 1]` of ldm. Keys that do
/// not map are kept under their own name (reported as unexpected on load).
pub fn vae_from_diffusers(
    tensors: BTreeMap<String, Tensor>,
    levels: usize,
) -> Result<BTreeMap<String, Tensor>> {
    let mut out = BTreeMap::new();
    for (k, v) in tensors {
        match diffusers_vae_to_ldm(&k, levels) {
            Ok(name) => {
                let is_attn_weight = name.contains(".mid.attn_1.")
                    && !name.contains(".attn_1.norm.")
                    && name.ends_with(".weight");
                let v = match v.shape() {
                    &[o, i] if is_attn_weight => v.reshape(&[o, i, 1, 1])?,
                    _ => v,
                };
                out.insert(name, v);
            }
            Err(_) => {
                out.insert(k, v);
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn facts_examples_map_both_ways() {
        let sd21_up_attn = |i: usize| i > 0;
        let pairs = [
            (
                "middle_block.0.in_layers.0.weight",
                "mid_block.resnets.0.norm1.weight",
            ),
            (
                "middle_block.1.proj_in.weight",
                "mid_block.attentions.0.proj_in.weight",
            ),
            (
                "middle_block.2.out_layers.3.bias",
                "mid_block.resnets.1.conv2.bias",
            ),
            (
                "output_blocks.4.0.emb_layers.1.weight",
                "up_blocks.1.resnets.1.time_emb_proj.weight",
            ),
            (
                "output_blocks.7.1.transformer_blocks.0.attn2.to_k.weight",
                "up_blocks.2.attentions.1.transformer_blocks.0.attn2.to_k.weight",
            ),
            (
                "output_blocks.2.1.conv.weight",
                "up_blocks.0.upsamplers.0.conv.weight",
            ),
            (
                "output_blocks.5.2.conv.bias",
                "up_blocks.1.upsamplers.0.conv.bias",
            ),
            (
                "output_blocks.9.0.skip_connection.weight",
                "up_blocks.3.resnets.0.conv_shortcut.weight",
            ),
            (
                "input_blocks.3.0.op.weight",
                "down_blocks.0.downsamplers.0.conv.weight",
            ),
            (
                "input_blocks.4.0.skip_connection.bias",
                "down_blocks.1.resnets.0.conv_shortcut.bias",
            ),
            (
                "input_blocks.11.0.in_layers.2.weight",
                "down_blocks.3.resnets.1.conv1.weight",
            ),
            ("input_blocks.0.0.weight", "conv_in.weight"),
            ("time_embed.2.bias", "time_embedding.linear_2.bias"),
            ("out.0.weight", "conv_norm_out.weight"),
            ("out.2.weight", "conv_out.weight"),
        ];
        for (l, d) in pairs {
            assert_eq!(ldm_to_diffusers(l, 2).unwrap(), d, "{l}");
            assert_eq!(diffusers_to_ldm(d, 2, sd21_up_attn).unwrap(), l, "{d}");
        }
        for k in [
            "foo.bar",
            "input_blocks.x.0.weight",
            "middle_block.3.weight",
            "output_blocks.1.0.bogus.weight",
        ] {
            assert!(ldm_to_diffusers(k, 2).unwrap_err().to_string().contains(k));
        }
    }

    #[test]
    fn vae_names_map_both_ways() {
        let pairs = [
            (
                "decoder.up.3.block.0.conv1.weight",
                "decoder.up_blocks.0.resnets.0.conv1.weight",
            ),
            (
                "decoder.up.1.block.0.nin_shortcut.bias",
                "decoder.up_blocks.2.resnets.0.conv_shortcut.bias",
            ),
            (
                "decoder.up.1.upsample.conv.weight",
                "decoder.up_blocks.2.upsamplers.0.conv.weight",
            ),
            (
                "encoder.down.2.downsample.conv.bias",
                "encoder.down_blocks.2.downsamplers.0.conv.bias",
            ),
            (
                "encoder.down.1.block.1.norm2.weight",
                "encoder.down_blocks.1.resnets.1.norm2.weight",
            ),
            (
                "decoder.mid.attn_1.proj_out.weight",
                "decoder.mid_block.attentions.0.to_out.0.weight",
            ),
            (
                "encoder.mid.attn_1.norm.bias",
                "encoder.mid_block.attentions.0.group_norm.bias",
            ),
            (
                "encoder.mid.block_2.conv2.weight",
                "encoder.mid_block.resnets.1.conv2.weight",
            ),
            ("decoder.norm_out.weight", "decoder.conv_norm_out.weight"),
            ("encoder.conv_in.bias", "encoder.conv_in.bias"),
            ("post_quant_conv.weight", "post_quant_conv.weight"),
        ];
        for (l, d) in pairs {
            assert_eq!(ldm_vae_to_diffusers(l, 4).unwrap(), d, "{l}");
            assert_eq!(diffusers_vae_to_ldm(d, 4).unwrap(), l, "{d}");
        }
        assert_eq!(
            diffusers_vae_to_ldm("decoder.mid_block.attentions.0.proj_attn.weight", 4).unwrap(),
            "decoder.mid.attn_1.proj_out.weight"
        );
        for k in [
            "decoder.down_blocks.0.resnets.0.conv1.weight",
            "encoder.down_blocks.4.resnets.0.conv1.weight",
            "decoder.up_blocks.0.downsamplers.0.conv.weight",
            "vae.encoder.conv_in.weight",
        ] {
            assert!(diffusers_vae_to_ldm(k, 4)
                .unwrap_err()
                .to_string()
                .contains(k));
        }
    }
}
