//! ldm ↔ diffusers UNet parameter names (FACTS §2), for SD-2.1-shaped UNets with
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

use lgaa_tensor::{Error, Result};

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
}
