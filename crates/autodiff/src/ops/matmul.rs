//! Matmul: `dA = dC·Bᵀ`, `dB = Aᵀ·dC`, with transposes passed to gemm as strides.

use crate::Var;
use lgaa_tensor::Result;

impl Var {
    pub fn matmul(&self, rhs: &Var) -> Result<Var> {
        let y = self.value().matmul(rhs.value())?;
        let (a, b) = (self.value().clone(), rhs.value().clone());
        let (ta, tb) = (self.is_tracked(), rhs.is_tracked());
        Ok(Var::from_op("matmul", y, &[self, rhs], move |g| {
            let ga = if ta {
                Some(g.matmul(&b.t()?)?.sum_to_shape(a.shape())?)
            } else {
                None
            };
            let gb = if tb {
                Some(a.t()?.matmul(g)?.sum_to_shape(b.shape())?)
            } else {
                None
            };
            Ok(vec![ga, gb])
        }))
    }
}
