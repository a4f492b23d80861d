//! The per-splat parameters of one object, validated and converted to f64 (the rasterizer's
//! internal precision).
//!
//! Conventions (docs/facts.md §6, §8): positions in world units; quaternions `(w, x, y, z)`, normalised inside
//! the renderer (any non-zero norm); two **linear** scales (the head applies `exp`/softplus before);
//! opacity already activated (values outside (0, 1) are accepted: the 0.99 clamp and the 1/255 skip
//! apply to `o·G` as in the official rasterizer); `C ≥ 0` feature channels blended with the splat
//! weights; a background of `C_bg ≤ C` values composited under the first `C_bg` channels only (pass the
//! 3 colour channels first and a 3-vector background; albedo, material and other channels are
//! composited on zero).

use lgaa_tensor::{DType, Error, Result, Tensor};

/// Validated splat parameters of one object (row-major, f64).
#[derive(Clone, Debug, PartialEq)]
pub struct Splats {
    pub positions: Vec<[f64; 3]>,
    pub quaternions: Vec<[f64; 4]>,
    pub scales: Vec<[f64; 2]>,
    pub opacity: Vec<f64>,
    /// `[N, C]` row-major.
    pub features: Vec<f64>,
    pub channels: usize,
    pub background: Vec<f64>,
}

const OP: &str = "render_splats";

fn finite_rows<const K: usize>(name: &str, data: &[f64]) -> Result<Vec<[f64; K]>> {
    let mut rows = Vec::with_capacity(data.len() / K.max(1));
    for (i, chunk) in data.chunks_exact(K).enumerate() {
        let mut row = [0.0; K];
        for (j, &v) in chunk.iter().enumerate() {
            if !v.is_finite() {
                return Err(Error::arg(OP, format!("splat {i}: {name}[{j}] is {v}")));
            }
            row[j] = v;
        }
        rows.push(row);
    }
    Ok(rows)
}

fn as_f64(name: &str, t: &Tensor) -> Result<Vec<f64>> {
    match t.dtype() {
        DType::F32 | DType::F64 => t.to_vec_f64(),
        d => Err(Error::DType {
            op: OP,
            dtype: d,
            details: format!(" for `{name}` (expected f32 or f64)"),
        }),
    }
}

fn expect_shape(name: &str, t: &Tensor, want: &[usize]) -> Result<()> {
    if t.shape() != want {
        return Err(Error::shape(
            OP,
            format!("`{name}` has shape {:?}, expected {want:?}", t.shape()),
        ));
    }
    Ok(())
}

impl Splats {
    /// From slices, validating lengths and finiteness (errors name the splat index and field).
    pub fn new(
        positions: &[f64],
        quaternions: &[f64],
        scales: &[f64],
        opacity: &[f64],
        features: &[f64],
        channels: usize,
        background: &[f64],
    ) -> Result<Splats> {
        let n = positions.len() / 3;
        let lens = [
            ("positions", positions.len(), 3 * n),
            ("quaternions", quaternions.len(), 4 * n),
            ("scales", scales.len(), 2 * n),
            ("opacity", opacity.len(), n),
            ("features", features.len(), channels * n),
        ];
        for (name, got, want) in lens {
            if got != want {
                return Err(Error::shape(
                    OP,
                    format!("`{name}` has {got} values, expected {want} for {n} splats"),
                ));
            }
        }
        if background.len() > channels {
            return Err(Error::shape(
                OP,
                format!(
                    "background has {} values but the features only {channels} channels",
                    background.len()
                ),
            ));
        }
        if let Some((j, v)) = background.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(Error::arg(OP, format!("background[{j}] is {v}")));
        }
        let opacity_rows: Vec<[f64; 1]> = finite_rows("opacity", opacity)?;
        let features_ok = if channels > 0 {
            finite_rows_dyn("features", features, channels)
        } else {
            Ok(())
        };
        features_ok?;
        Ok(Splats {
            positions: finite_rows("position", positions)?,
            quaternions: finite_rows("quaternion", quaternions)?,
            scales: finite_rows("scale", scales)?,
            opacity: opacity_rows.into_iter().map(|r| r[0]).collect(),
            features: features.to_vec(),
            channels,
            background: background.to_vec(),
        })
    }

    /// From tensors `positions [N,3]`, `quaternions [N,4]`, `scales [N,2]`, `opacity [N,1]`,
    /// `features [N,C]`, `background [C_bg]` (f32 or f64, any device that can be read back).
    pub fn from_tensors(
        positions: &Tensor,
        quaternions: &Tensor,
        scales: &Tensor,
        opacity: &Tensor,
        features: &Tensor,
        background: &Tensor,
    ) -> Result<Splats> {
        if positions.rank() != 2 || positions.shape()[1] != 3 {
            return Err(Error::shape(
                OP,
                format!(
                    "`positions` has shape {:?}, expected [N, 3]",
                    positions.shape()
                ),
            ));
        }
        let n = positions.shape()[0];
        expect_shape("quaternions", quaternions, &[n, 4])?;
        expect_shape("scales", scales, &[n, 2])?;
        expect_shape("opacity", opacity, &[n, 1])?;
        if features.rank() != 2 || features.shape()[0] != n {
            return Err(Error::shape(
                OP,
                format!(
                    "`features` has shape {:?}, expected [{n}, C]",
                    features.shape()
                ),
            ));
        }
        if background.rank() != 1 {
            return Err(Error::shape(
                OP,
                format!(
                    "`background` has shape {:?}, expected [C_bg]",
                    background.shape()
                ),
            ));
        }
        Splats::new(
            &as_f64("positions", positions)?,
            &as_f64("quaternions", quaternions)?,
            &as_f64("scales", scales)?,
            &as_f64("opacity", opacity)?,
            &as_f64("features", features)?,
            features.shape()[1],
            &as_f64("background", background)?,
        )
    }

    /// A batch of `B` objects of `N` splats each from tensors `positions [B,N,3]`,
    /// `quaternions [B,N,4]`, `scales [B,N,2]`, `opacity [B,N,1]`, `features [B,N,C]`,
    /// `background [B,C_bg]` (f32 or f64). Errors name the object as well as the splat and field.
    pub fn from_batch_tensors(
        positions: &Tensor,
        quaternions: &Tensor,
        scales: &Tensor,
        opacity: &Tensor,
        features: &Tensor,
        background: &Tensor,
    ) -> Result<Vec<Splats>> {
        if positions.rank() != 3 || positions.shape()[2] != 3 {
            return Err(Error::shape(
                OP,
                format!(
                    "`positions` has shape {:?}, expected [B, N, 3]",
                    positions.shape()
                ),
            ));
        }
        let (b, n) = (positions.shape()[0], positions.shape()[1]);
        expect_shape("quaternions", quaternions, &[b, n, 4])?;
        expect_shape("scales", scales, &[b, n, 2])?;
        expect_shape("opacity", opacity, &[b, n, 1])?;
        if features.rank() != 3 || features.shape()[..2] != [b, n] {
            return Err(Error::shape(
                OP,
                format!(
                    "`features` has shape {:?}, expected [{b}, {n}, C]",
                    features.shape()
                ),
            ));
        }
        if background.rank() != 2 || background.shape()[0] != b {
            return Err(Error::shape(
                OP,
                format!(
                    "`background` has shape {:?}, expected [{b}, C_bg]",
                    background.shape()
                ),
            ));
        }
        let c = features.shape()[2];
        let c_bg = background.shape()[1];
        let (pos, quat, scale, opac, feat, bg) = (
            as_f64("positions", positions)?,
            as_f64("quaternions", quaternions)?,
            as_f64("scales", scales)?,
            as_f64("opacity", opacity)?,
            as_f64("features", features)?,
            as_f64("background", background)?,
        );
        (0..b)
            .map(|o| {
                fn part(v: &[f64], o: usize, n: usize, k: usize) -> &[f64] {
                    &v[o * n * k..(o + 1) * n * k]
                }
                Splats::new(
                    part(&pos, o, n, 3),
                    part(&quat, o, n, 4),
                    part(&scale, o, n, 2),
                    part(&opac, o, n, 1),
                    part(&feat, o, n, c),
                    c,
                    &bg[o * c_bg..(o + 1) * c_bg],
                )
                .map_err(|e| match e {
                    Error::Arg { op, details } => Error::Arg {
                        op,
                        details: format!("object {o}, {details}"),
                    },
                    Error::Shape { op, details } => Error::Shape {
                        op,
                        details: format!("object {o}, {details}"),
                    },
                    e => e,
                })
            })
            .collect()
    }

    pub fn len(&self) -> usize {
        self.positions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    pub fn feature(&self, i: usize) -> &[f64] {
        &self.features[i * self.channels..(i + 1) * self.channels]
    }
}

fn finite_rows_dyn(name: &str, data: &[f64], k: usize) -> Result<()> {
    for (i, chunk) in data.chunks_exact(k).enumerate() {
        if let Some((j, v)) = chunk.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(Error::arg(OP, format!("splat {i}: {name}[{j}] is {v}")));
        }
    }
    Ok(())
}
