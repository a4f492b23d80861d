//! Shared by the fixture-comparison tests.
#![allow(dead_code)]

use lgaa_tensor::Tensor;
use std::path::PathBuf;

/// The fixture directory; CI may point the tests at freshly regenerated fixtures (`LGAA_FIXTURES`).
pub fn fixtures_dir() -> PathBuf {
    match std::env::var("LGAA_FIXTURES") {
        Ok(d) => PathBuf::from(d),
        Err(_) => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures"),
    }
}

/// Worst element error `|ours − ref| / (|ref| + 0.01·max|ref|)` and its index; NaN pairs agree,
/// a NaN on one side only is infinitely wrong.
pub fn worst(ours: &[f64], theirs: &[f64]) -> (f64, usize) {
    let scale = theirs.iter().fold(0.0f64, |m, v| m.max(v.abs())) * 0.01 + 1e-300;
    let mut w = (0.0, 0);
    for (i, (a, b)) in ours.iter().zip(theirs).enumerate() {
        let e = if (a.is_nan() && b.is_nan()) || a == b {
            0.0
        } else {
            (a - b).abs() / (b.abs() + scale)
        };
        if !(e <= w.0) {
            w = (e, i);
        }
    }
    w
}

/// `None` when `ours` matches `theirs` within `tol` (see [`worst`]), else a message with the worst element.
pub fn compare(what: &str, ours: &Tensor, theirs: &Tensor, tol: f64) -> Option<String> {
    if ours.shape() != theirs.shape() {
        return Some(format!(
            "{what}: shape {:?} vs reference {:?}",
            ours.shape(),
            theirs.shape()
        ));
    }
    let (a, b) = (ours.to_vec_f64().unwrap(), theirs.to_vec_f64().unwrap());
    let (e, i) = worst(&a, &b);
    (!(e <= tol)).then(|| {
        format!(
            "{what}: error {e:.3e} > {tol:.0e} at element {i}: ours {} reference {}",
            a[i], b[i]
        )
    })
}

/// `None` when `‖ours − ref‖₂ / ‖ref‖₂ ≤ tol`: for gradients through max-pool near-ties, where a
/// different f32 summation order may route a few elements to the other (equally valid) maximum.
pub fn compare_norm(what: &str, ours: &Tensor, theirs: &Tensor, tol: f64) -> Option<String> {
    if ours.shape() != theirs.shape() {
        return Some(format!(
            "{what}: shape {:?} vs reference {:?}",
            ours.shape(),
            theirs.shape()
        ));
    }
    let (a, b) = (ours.to_vec_f64().unwrap(), theirs.to_vec_f64().unwrap());
    let num: f64 = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = b.iter().map(|y| y * y).sum::<f64>().sqrt().max(1e-300);
    (!(num / den <= tol))
        .then(|| format!("{what}: relative L2 error {:.3e} > {tol:.0e}", num / den))
}
