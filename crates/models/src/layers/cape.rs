//! IDArb's camera-pose rotary encoding (4-DoF CaPE, docs/facts.md §2), applied to the queries and keys of
//! the cross-view attention before the heads are split. Each view has a pose `p ∈ R^n` (IDArb:
//! n = 4, `[polar angle θ, azimuth φ, normalised log-radius·π, 0]`); feature `j` of a `C`-wide
//! token of that view is rotated by the angle `p[j / (C/n)]` (every component repeated over `C/n`
//! consecutive features), in pairs `(x_{2i}, x_{2i+1})`:
//! `x' = x·cos(m) + rot(x)·sin(m)` with `rot(x)_{2i} = −x_{2i+1}`, `rot(x)_{2i+1} = x_{2i}`.
//! Queries and keys of views with poses `p`, `p'` then interact through `p − p'` (a relative
//! encoding). Needs `C` divisible by `2n`.

use lgaa_autodiff::Var;
use lgaa_tensor::{Error, Result, Tensor};

/// The rotation angles of one cross-view attention layer, for tokens laid out `[B·T, M·L, C]`
/// (`B` objects, `T` domains, `M` views, `L` tokens per view).
#[derive(Clone, Debug)]
pub struct Cape {
    /// `[B, 1, M, 1, C]`.
    cos: Var,
    sin: Var,
    b: usize,
    t: usize,
    m: usize,
    l: usize,
    c: usize,
}

/// `rot(x)` over the last dimension (pairs of consecutive features).
pub fn rotate_every_two(x: &Var) -> Result<Var> {
    let s = x.shape().to_vec();
    let c = *s.last().unwrap_or(&0);
    if !c.is_multiple_of(2) || s.is_empty() {
        return Err(Error::shape(
            "rotate_every_two",
            format!("{s:?}: the last dimension must be even"),
        ));
    }
    let mut pairs = s.clone();
    *pairs.last_mut().unwrap() = c / 2; // invariant: s is not empty
    pairs.push(2);
    let last = pairs.len() - 1;
    let p = x.reshape(&pairs)?;
    let (x1, x2) = (p.narrow(last, 0, 1)?, p.narrow(last, 1, 1)?);
    Var::cat(&[&x2.scale(-1.0)?, &x1], last)?.reshape(&s)
}

impl Cape {
    /// `pose [B, M, n]`; tokens `C` wide, `T` domains, `L` tokens per view.
    pub fn new(pose: &Tensor, c: usize, t: usize, l: usize) -> Result<Cape> {
        let (b, m, n) = match pose.shape() {
            &[b, m, n] if n > 0 && c.is_multiple_of(2 * n) => (b, m, n),
            s => {
                return Err(Error::shape(
                    "Cape",
                    format!("pose {s:?} (expected [B, M, n]) for {c}-wide tokens (C must be a multiple of 2n)"),
                ))
            }
        };
        let k = c / n;
        // Each pose component repeated over its k features, then cos/sin where the pose lives,
        // in its dtype (no round trip through the host).
        let angles = pose
            .reshape(&[b, m, n, 1])?
            .broadcast_to(&[b, m, n, k])?
            .contiguous()?
            .reshape(&[b, 1, m, 1, c])?;
        Ok(Cape {
            cos: Var::constant(angles.cos()?),
            sin: Var::constant(angles.sin()?),
            b,
            t,
            m,
            l,
            c,
        })
    }

    /// Rotates `x [B·T, M·L, C]`.
    pub fn apply(&self, x: &Var) -> Result<Var> {
        let (b, t, m, l, c) = (self.b, self.t, self.m, self.l, self.c);
        if x.shape() != [b * t, m * l, c] {
            return Err(Error::shape(
                "Cape::apply",
                format!("{:?}, expected [{}, {}, {c}]", x.shape(), b * t, m * l),
            ));
        }
        let x5 = x.reshape(&[b, t, m, l, c])?;
        x5.broadcast_mul(&self.cos)?
            .add(&rotate_every_two(&x5)?.broadcast_mul(&self.sin)?)?
            .reshape(&[b * t, m * l, c])
    }
}
