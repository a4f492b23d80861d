//! Reading NumPy `.npy` arrays (format versions 1.0–3.0): little- or big-endian `f4`/`f8`, C or
//! Fortran order, any shape. What `lgaa mesh mc --volume` reads; values come back as f32 in C
//! order.
//!
//! The format: the magic `\x93NUMPY`, a major and a minor version byte, the header length (u16
//! little-endian for version 1, u32 for 2 and 3), then an ASCII Python dict literal with the keys
//! `descr` (the dtype string), `fortran_order` and `shape`, padded with spaces and a newline; the
//! raw data follows.

use lgaa_tensor::{Error, Result};
use std::path::Path;

/// A float array: its shape and its values in C (row-major) order.
#[derive(Clone, Debug, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Reads `path`.
pub fn read(path: impl AsRef<Path>) -> Result<NpyArray> {
    let path = path.as_ref();
    let bytes = std::fs::read(path)
        .map_err(|e| Error::file(path.display(), format!("cannot read: {e}")))?;
    parse(&bytes).map_err(|e| Error::file(path.display(), e))
}

fn dict_value<'a>(header: &'a str, key: &str) -> std::result::Result<&'a str, String> {
    let pat = format!("'{key}':");
    let at = header
        .find(&pat)
        .ok_or_else(|| format!("the header has no `{key}`: {header}"))?;
    Ok(header[at + pat.len()..].trim_start())
}

/// Parses the bytes of an `.npy` file.
pub fn parse(bytes: &[u8]) -> std::result::Result<NpyArray, String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy file (no \\x93NUMPY magic)".into());
    }
    let major = bytes[6];
    let (hlen, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err("truncated header".into());
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => return Err(format!("unsupported .npy format version {v}")),
    };
    let header = bytes.get(start..start + hlen).ok_or("truncated header")?;
    let header = std::str::from_utf8(header).map_err(|_| "the header is not text")?;
    let descr = dict_value(header, "descr")?;
    let descr = descr
        .strip_prefix('\'')
        .and_then(|d| d.split('\'').next())
        .ok_or_else(|| format!("bad `descr` in {header}"))?;
    let (little, size) = match descr {
        "<f4" | "=f4" | "|f4" => (true, 4),
        "<f8" | "=f8" | "|f8" => (true, 8),
        ">f4" => (false, 4),
        ">f8" => (false, 8),
        d => return Err(format!("dtype `{d}`: expected float32 or float64")),
    };
    let fortran = dict_value(header, "fortran_order")?.starts_with("True");
    let shape_txt = dict_value(header, "shape")?;
    let shape_txt = shape_txt
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| format!("bad `shape` in {header}"))?;
    let shape: Vec<usize> = shape_txt
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| format!("bad shape entry `{s}`"))
        })
        .collect::<std::result::Result<_, _>>()?;
    let n = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or("the shape overflows")?;
    // Checked too: overflow checks are off in every profile, and a wrapped byte count (say
    // shape (2**62,) of f4: 0 bytes) would pass the length check with no data at all.
    let need = n
        .checked_mul(size)
        .ok_or_else(|| format!("shape {shape:?}: the byte count overflows"))?;
    let data = &bytes[start + hlen..];
    if data.len() != need {
        return Err(format!(
            "shape {shape:?} needs {need} bytes of data, the file has {}",
            data.len()
        ));
    }
    let mut vals: Vec<f32> = data
        .chunks_exact(size)
        .map(|c| match (size, little) {
            (4, true) => f32::from_le_bytes([c[0], c[1], c[2], c[3]]),
            (4, false) => f32::from_be_bytes([c[0], c[1], c[2], c[3]]),
            (_, true) => f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32,
            (_, false) => f64::from_be_bytes(c.try_into().unwrap_or([0; 8])) as f32,
        })
        .collect();
    if fortran && shape.len() > 1 {
        // Fortran order: the first index varies fastest. Reorder into C order.
        let mut c = vec![0.0f32; n];
        let mut idx = vec![0usize; shape.len()];
        for v in vals.iter() {
            let mut off = 0;
            for (d, i) in idx.iter().enumerate() {
                off = off * shape[d] + i;
            }
            c[off] = *v;
            for (d, i) in idx.iter_mut().enumerate() {
                *i += 1;
                if *i < shape[d] {
                    break;
                }
                *i = 0;
            }
        }
        vals = c;
    }
    Ok(NpyArray { shape, data: vals })
}
