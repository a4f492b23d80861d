//! The geometry of a UV-mapped mesh as Wavefront OBJ: the exchange format between the texture
//! stages (`lgaa mesh uv` writes it, `lgaa mesh bake` and `lgaa mesh export` read it), readable
//! by every DCC tool.
//!
//! Written ([`write_obj`]): `v x y z`, `vt u v`, `vn x y z` — one of each per vertex, in the
//! project's z-up world — and `f a/a/a b/b/b c/c/c` (1-based). OBJ puts `vt`'s `v = 0` at the
//! **bottom** of the image while [`UvMesh`] (like glTF and [`crate::TexturedMesh`]) has it at the
//! top, so `1 − v` is written and read back.
//!
//! Read ([`read_obj`]): `v` (extra components such as `w` or vertex colours are ignored), `vt`
//! (a third component is ignored), `vn`, and `f` with `v/vt/vn` references (1-based, or negative
//! relative to the end); each distinct `(v, vt, vn)` triple becomes one vertex, polygons are
//! split as fans `(p0, pj, pj+1)`. Normals are normalised. Grouping and material statements
//! (`o`, `g`, `s`, `usemtl`, `mtllib`) and comments are skipped; any other statement, a face
//! without uv or normal references, a reference out of range or a malformed number is an error
//! naming the file and the line.

use crate::TexturedMesh;
use image::RgbImage;
use lgaa_tensor::{Error, Result};
use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::Path;

/// A UV-mapped triangle mesh without textures: one vertex per (position, uv, normal) corner, with
/// [`TexturedMesh`]'s conventions (z-up, `v = 0` at the top image row).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct UvMesh {
    pub positions: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub uvs: Vec<[f32; 2]>,
    pub faces: Vec<[u32; 3]>,
}

impl UvMesh {
    /// The textured mesh of this geometry and two textures (not validated here: the writers and
    /// renderers call [`TexturedMesh::validate`]).
    pub fn textured(self, albedo: RgbImage, mr: RgbImage) -> TexturedMesh {
        TexturedMesh {
            positions: self.positions,
            normals: self.normals,
            uvs: self.uvs,
            faces: self.faces,
            albedo,
            mr,
        }
    }
}

impl From<&TexturedMesh> for UvMesh {
    fn from(m: &TexturedMesh) -> UvMesh {
        UvMesh {
            positions: m.positions.clone(),
            normals: m.normals.clone(),
            uvs: m.uvs.clone(),
            faces: m.faces.clone(),
        }
    }
}

/// The OBJ text of `mesh` (see the module doc). Errors on mismatched attribute counts,
/// non-finite values or face indices out of range.
pub fn write_obj(mesh: &UvMesh) -> Result<String> {
    const OP: &str = "write_obj";
    let n = mesh.positions.len();
    if mesh.normals.len() != n || mesh.uvs.len() != n {
        return Err(Error::arg(
            OP,
            format!(
                "{n} positions but {} normals and {} uvs: one of each per vertex",
                mesh.normals.len(),
                mesh.uvs.len()
            ),
        ));
    }
    let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
    for (name, bad) in [
        ("position", mesh.positions.iter().position(|p| !finite(p))),
        ("normal", mesh.normals.iter().position(|p| !finite(p))),
        ("uv", mesh.uvs.iter().position(|p| !finite(p))),
    ] {
        if let Some(i) = bad {
            return Err(Error::arg(OP, format!("{name} {i} is not finite")));
        }
    }
    if let Some((f, face)) = mesh
        .faces
        .iter()
        .enumerate()
        .find(|(_, f)| f.iter().any(|&i| i as usize >= n))
    {
        return Err(Error::arg(
            OP,
            format!("face {f} {face:?} uses a vertex out of range ({n} vertices)"),
        ));
    }
    let mut s = String::with_capacity(64 * n + 32 * mesh.faces.len());
    s.push_str("# lgaa-mesh: UV-mapped mesh, z-up\n");
    // `{}` of an f32 is its shortest round-trip decimal: positions survive the text exactly.
    for p in &mesh.positions {
        let _ = writeln!(s, "v {} {} {}", p[0], p[1], p[2]);
    }
    for t in &mesh.uvs {
        let _ = writeln!(s, "vt {} {}", t[0], 1.0 - t[1]);
    }
    for v in &mesh.normals {
        let _ = writeln!(s, "vn {} {} {}", v[0], v[1], v[2]);
    }
    for f in &mesh.faces {
        let [a, b, c] = f.map(|i| i + 1);
        let _ = writeln!(s, "f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}");
    }
    Ok(s)
}

/// Writes `mesh` to `path` atomically ([`crate::write_atomic`]).
pub fn save_obj(path: impl AsRef<Path>, mesh: &UvMesh) -> Result<()> {
    let path = path.as_ref();
    let text = write_obj(mesh).map_err(|e| Error::file(path.display(), e.to_string()))?;
    crate::write_atomic(path, text.as_bytes())
}

/// Reads the OBJ at `path` ([`read_obj`]).
pub fn load_obj(path: impl AsRef<Path>) -> Result<UvMesh> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::Io {
        context: format!("reading {}", path.display()),
        source: e,
    })?;
    let text = std::str::from_utf8(&bytes)
        .map_err(|e| Error::file(path.display(), format!("not UTF-8 text: {e}")))?;
    read_obj(text, &path.display().to_string())
}

/// Resolves a 1-based (or negative, relative) OBJ reference into `0..len`.
fn resolve(tok: &str, len: usize) -> std::result::Result<usize, String> {
    let i: i64 = tok
        .parse()
        .map_err(|_| format!("`{tok}` is not an integer index"))?;
    let k = if i > 0 {
        i - 1
    } else if i < 0 {
        len as i64 + i
    } else {
        return Err("index 0 (OBJ indices start at 1)".into());
    };
    if k < 0 || k >= len as i64 {
        return Err(format!("index {i} is out of range ({len} defined so far)"));
    }
    Ok(k as usize)
}

/// Parses OBJ `text` (`what` names the file in errors) into a [`UvMesh`] (see the module doc).
pub fn read_obj(text: &str, what: &str) -> Result<UvMesh> {
    let (mut v, mut vt, mut vn) = (Vec::<[f32; 3]>::new(), Vec::<[f32; 2]>::new(), Vec::new());
    let mut mesh = UvMesh::default();
    let mut corners: HashMap<(usize, usize, usize), u32> = HashMap::new();
    for (ln, line) in text.lines().enumerate() {
        let ln = ln + 1;
        let bad = |d: String| Error::file(what, format!("line {ln}: {d}"));
        let line = line.split('#').next().unwrap_or("").trim();
        let mut toks = line.split_whitespace();
        let Some(key) = toks.next() else { continue };
        let rest: Vec<&str> = toks.collect();
        let floats = |k: usize| -> Result<Vec<f32>> {
            if rest.len() < k {
                return Err(bad(format!(
                    "`{key}` needs {k} numbers, found {}",
                    rest.len()
                )));
            }
            rest[..k]
                .iter()
                .map(|t| match t.parse::<f32>() {
                    Ok(x) if x.is_finite() => Ok(x),
                    _ => Err(bad(format!("`{t}` is not a finite number"))),
                })
                .collect()
        };
        match key {
            "v" => {
                let x = floats(3)?;
                v.push([x[0], x[1], x[2]]);
            }
            "vt" => {
                let x = floats(2)?;
                vt.push([x[0], 1.0 - x[1]]);
            }
            "vn" => {
                let x = floats(3)?;
                let l = (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt();
                if !(l > 0.0) || !l.is_finite() {
                    return Err(bad("a zero-length normal".into()));
                }
                vn.push([x[0] / l, x[1] / l, x[2] / l]);
            }
            "f" => {
                if rest.len() < 3 {
                    return Err(bad(format!(
                        "a face needs at least 3 corners, found {}",
                        rest.len()
                    )));
                }
                let mut ids = Vec::with_capacity(rest.len());
                for c in &rest {
                    let parts: Vec<&str> = c.split('/').collect();
                    let [pi, ti, ni] = parts.as_slice() else {
                        return Err(bad(format!(
                            "corner `{c}`: expected v/vt/vn (uvs and normals are required)"
                        )));
                    };
                    if ti.is_empty() || ni.is_empty() {
                        return Err(bad(format!(
                            "corner `{c}`: expected v/vt/vn (uvs and normals are required)"
                        )));
                    }
                    let key = (
                        resolve(pi, v.len()).map_err(|e| bad(format!("corner `{c}`, v: {e}")))?,
                        resolve(ti, vt.len()).map_err(|e| bad(format!("corner `{c}`, vt: {e}")))?,
                        resolve(ni, vn.len()).map_err(|e| bad(format!("corner `{c}`, vn: {e}")))?,
                    );
                    let next = mesh.positions.len();
                    let id = *corners.entry(key).or_insert_with(|| {
                        mesh.positions.push(v[key.0]);
                        mesh.uvs.push(vt[key.1]);
                        mesh.normals.push(vn[key.2]);
                        next as u32
                    });
                    if mesh.positions.len() > u32::MAX as usize {
                        return Err(bad("more than 2³² vertices".into()));
                    }
                    ids.push(id);
                }
                for j in 1..ids.len() - 1 {
                    mesh.faces.push([ids[0], ids[j], ids[j + 1]]);
                }
            }
            "o" | "g" | "s" | "usemtl" | "mtllib" => {}
            _ => {
                let shown: String = key.chars().take(20).collect();
                return Err(bad(format!("unsupported statement `{shown}`")));
            }
        }
    }
    if mesh.faces.is_empty() {
        return Err(Error::file(what, "no faces"));
    }
    Ok(mesh)
}
