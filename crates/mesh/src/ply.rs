//! Triangle meshes as `.ply` files: what every mesh stage writes, and a reader for the PLY meshes
//! other tools write (trimesh, Open3D, plyfile, Blender, MeshLab).
//!
//! Written: `binary_little_endian 1.0`; a `vertex` element with `double` `x y z` (plus `uchar`
//! `red green blue` when the mesh has colours: `round(255·clamp(c, 0, 1))`) and a `face` element
//! with one `property list uchar int vertex_indices`. [`write_mesh`] writes a temporary file next
//! to the target and renames it, so a reader never sees half a file.
//!
//! Read: `ascii`, `binary_little_endian` and `binary_big_endian`, every PLY scalar type (by its
//! classic name or its sized one: `uchar`/`uint8`, `float`/`float32`, ...). Elements may come in
//! any order, unknown elements and properties are skipped. Positions are `x y z` of any numeric
//! type; colours are read when `red green blue` are all present: `uchar` divided by 255, `ushort`
//! by 65535, `float`/`double` as stored (alpha is ignored). Faces are the list property
//! `vertex_indices` (or `vertex_index`) of the `face` element, with any integer count and index
//! types; a polygon `p0 p1 … pk` becomes the fan `(p0, pj, pj+1)`. Repeated indices are kept (the
//! clean-up stage drops such faces). Every error names the file and the element row or header line
//! at fault; the header's counts are not trusted for allocation.

use crate::TriMesh;
use glam::DVec3;
use lgaa_tensor::{Error, Result};
use std::io::{BufRead, BufReader, BufWriter, Read, Write};
use std::path::Path;

/// Writes `mesh` to `path` atomically ([`crate::write_atomic`]).
pub fn write_mesh(path: impl AsRef<Path>, mesh: &TriMesh) -> Result<()> {
    let mut bytes = Vec::new();
    write_mesh_to(&mut bytes, mesh)?;
    crate::write_atomic(path.as_ref(), &bytes)
}

/// Writes `mesh` in the layout of the module doc to any writer.
pub fn write_mesh_to(out: &mut impl Write, mesh: &TriMesh) -> Result<()> {
    const OP: &str = "write_mesh";
    let n = mesh.vertices.len();
    if let Some(i) = mesh.vertices.iter().position(|v| !v.is_finite()) {
        return Err(Error::arg(
            OP,
            format!("vertex {i} is not finite: {:?}", mesh.vertices[i]),
        ));
    }
    if n > i32::MAX as usize {
        return Err(Error::arg(
            OP,
            format!("{n} vertices do not fit PLY `int` indices"),
        ));
    }
    for (f, face) in mesh.faces.iter().enumerate() {
        if let Some(&i) = face.iter().find(|&&i| i as usize >= n) {
            return Err(Error::arg(
                OP,
                format!("face {f}: vertex index {i} out of range ({n} vertices)"),
            ));
        }
    }
    if let Some(c) = &mesh.colors {
        if c.len() != n {
            return Err(Error::arg(
                OP,
                format!("{} colours for {n} vertices", c.len()),
            ));
        }
        if let Some(i) = c.iter().position(|c| c.iter().any(|x| x.is_nan())) {
            return Err(Error::arg(OP, format!("colour {i} is NaN: {:?}", c[i])));
        }
    }
    let io = |e: std::io::Error| Error::Io {
        context: OP.into(),
        source: e,
    };
    let mut header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment lgaa-mesh\nelement vertex {n}\n\
         property double x\nproperty double y\nproperty double z\n"
    );
    if mesh.colors.is_some() {
        header.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    header.push_str(&format!(
        "element face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.faces.len()
    ));
    let mut w = BufWriter::new(out);
    w.write_all(header.as_bytes()).map_err(io)?;
    let mut row = Vec::with_capacity(27);
    for (i, v) in mesh.vertices.iter().enumerate() {
        row.clear();
        for x in v.to_array() {
            row.extend_from_slice(&x.to_le_bytes());
        }
        if let Some(c) = &mesh.colors {
            row.extend(c[i].map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8));
        }
        w.write_all(&row).map_err(io)?;
    }
    for f in &mesh.faces {
        row.clear();
        row.push(3);
        for i in f {
            // In range of i32: checked above against the vertex count.
            row.extend_from_slice(&(*i as i32).to_le_bytes());
        }
        w.write_all(&row).map_err(io)?;
    }
    w.flush().map_err(io)
}

/// Reads a PLY mesh (see the module doc for what is accepted).
pub fn read_mesh(path: impl AsRef<Path>) -> Result<TriMesh> {
    let path = path.as_ref();
    let f = std::fs::File::open(path).map_err(|e| Error::Io {
        context: format!("opening {}", path.display()),
        source: e,
    })?;
    read_mesh_from(&mut BufReader::new(f), &path.display().to_string())
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Scalar> {
        Some(match s {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    fn is_int(self) -> bool {
        !matches!(self, Scalar::F32 | Scalar::F64)
    }

    fn name(self) -> &'static str {
        match self {
            Scalar::I8 => "char",
            Scalar::U8 => "uchar",
            Scalar::I16 => "short",
            Scalar::U16 => "ushort",
            Scalar::I32 => "int",
            Scalar::U32 => "uint",
            Scalar::F32 => "float",
            Scalar::F64 => "double",
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

impl Kind {
    fn name(self) -> String {
        match self {
            Kind::Scalar(t) => t.name().into(),
            Kind::List { count, item } => format!("list {} {}", count.name(), item.name()),
        }
    }
}

struct Element {
    name: String,
    count: usize,
    props: Vec<(String, Kind)>,
}

#[derive(Clone, Copy, PartialEq)]
enum Format {
    Ascii,
    Little,
    Big,
}

/// The body of the file, value by value.
struct Body<'a, R: BufRead> {
    r: &'a mut R,
    format: Format,
    /// ASCII: the current row's tokens and the next one's position.
    line: String,
    tokens: Vec<(usize, usize)>,
    next: usize,
}

impl<R: BufRead> Body<'_, R> {
    fn begin_row(&mut self) -> std::result::Result<(), String> {
        if self.format != Format::Ascii {
            return Ok(());
        }
        loop {
            self.line.clear();
            let n = self
                .r
                .read_line(&mut self.line)
                .map_err(|e| format!("reading: {e}"))?;
            if n == 0 {
                return Err("unexpected end of file".into());
            }
            let mut toks = Vec::new();
            let mut start = None;
            for (i, ch) in self.line.char_indices() {
                match (ch.is_whitespace(), start) {
                    (false, None) => start = Some(i),
                    (true, Some(s)) => {
                        toks.push((s, i));
                        start = None;
                    }
                    _ => {}
                }
            }
            if let Some(s) = start {
                toks.push((s, self.line.len()));
            }
            if !toks.is_empty() {
                self.tokens = toks;
                self.next = 0;
                return Ok(());
            }
        }
    }

    fn end_row(&mut self) -> std::result::Result<(), String> {
        if self.format == Format::Ascii && self.next < self.tokens.len() {
            return Err(format!(
                "{} values on the line, {} expected",
                self.tokens.len(),
                self.next
            ));
        }
        Ok(())
    }

    fn value(&mut self, t: Scalar) -> std::result::Result<f64, String> {
        if self.format == Format::Ascii {
            let Some(&(s, e)) = self.tokens.get(self.next) else {
                return Err(format!(
                    "{} values on the line, more expected",
                    self.tokens.len()
                ));
            };
            self.next += 1;
            let tok = &self.line[s..e];
            let bad = || format!("`{tok}` is not a valid {}", t.name());
            return if t.is_int() {
                let v: i64 = tok.parse().map_err(|_| bad())?;
                let ok = match t {
                    Scalar::I8 => i8::try_from(v).is_ok(),
                    Scalar::U8 => u8::try_from(v).is_ok(),
                    Scalar::I16 => i16::try_from(v).is_ok(),
                    Scalar::U16 => u16::try_from(v).is_ok(),
                    Scalar::I32 => i32::try_from(v).is_ok(),
                    _ => u32::try_from(v).is_ok(),
                };
                if ok {
                    Ok(v as f64)
                } else {
                    Err(bad())
                }
            } else if t == Scalar::F32 {
                // A `float` property holds an f32, whatever digits the writer printed.
                tok.parse::<f32>().map(f64::from).map_err(|_| bad())
            } else {
                tok.parse::<f64>().map_err(|_| bad())
            };
        }
        let mut b = [0u8; 8];
        let b = &mut b[..t.size()];
        self.r.read_exact(b).map_err(|e| match e.kind() {
            std::io::ErrorKind::UnexpectedEof => "unexpected end of file".to_string(),
            _ => format!("reading: {e}"),
        })?;
        if self.format == Format::Big {
            b.reverse();
        }
        // `b` has exactly `t.size()` bytes, so each conversion below succeeds.
        let arr = |b: &[u8]| -> [u8; 8] {
            let mut a = [0u8; 8];
            a[..b.len()].copy_from_slice(b);
            a
        };
        let a = arr(b);
        Ok(match t {
            Scalar::I8 => a[0] as i8 as f64,
            Scalar::U8 => a[0] as f64,
            Scalar::I16 => i16::from_le_bytes([a[0], a[1]]) as f64,
            Scalar::U16 => u16::from_le_bytes([a[0], a[1]]) as f64,
            Scalar::I32 => i32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Scalar::U32 => u32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Scalar::F32 => f32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Scalar::F64 => f64::from_le_bytes(a),
        })
    }
}

/// At most this many rows are reserved up front, whatever the header claims (the vectors grow
/// past it as rows are actually read): 64 Ki rows is at most 1.5 MiB of vertices, so a 100-byte
/// file claiming 4 billion vertices costs a small reservation and an end-of-file error.
const RESERVE_CAP: usize = 1 << 16;

/// Reads a PLY mesh from any buffered reader; `name` labels the errors.
pub fn read_mesh_from(r: &mut impl BufRead, name: &str) -> Result<TriMesh> {
    let err = |d: String| Error::file(name, d);
    let (format, elements) = read_header(r, name)?;
    let vertex = elements
        .iter()
        .find(|e| e.name == "vertex")
        .ok_or_else(|| err("no `vertex` element in the header".into()))?;
    let face = elements
        .iter()
        .find(|e| e.name == "face")
        .ok_or_else(|| err("no `face` element in the header (not a mesh?)".into()))?;
    let find = |e: &Element, p: &str| e.props.iter().position(|(q, _)| q == p);
    let mut xyz = [0; 3];
    for (k, p) in ["x", "y", "z"].into_iter().enumerate() {
        xyz[k] = find(vertex, p)
            .ok_or_else(|| err(format!("element `vertex` has no property `{p}`")))?;
        if let Kind::List { .. } = vertex.props[xyz[k]].1 {
            return Err(err(format!("vertex property `{p}` is a list")));
        }
    }
    let rgb: Option<[(usize, f64); 3]> = match ["red", "green", "blue"].map(|p| find(vertex, p)) {
        [Some(r), Some(g), Some(b)] => {
            let mut out = [(0, 0.0); 3];
            for (k, i) in [r, g, b].into_iter().enumerate() {
                let scale = match vertex.props[i].1 {
                    Kind::Scalar(Scalar::U8) => 1.0 / 255.0,
                    Kind::Scalar(Scalar::U16) => 1.0 / 65535.0,
                    Kind::Scalar(Scalar::F32 | Scalar::F64) => 1.0,
                    other => {
                        return Err(err(format!(
                            "vertex property `{}` has type {}: colours must be uchar, ushort, \
                             float or double",
                            vertex.props[i].0,
                            other.name()
                        )))
                    }
                };
                out[k] = (i, scale);
            }
            Some(out)
        }
        _ => None,
    };
    let fi = find(face, "vertex_indices")
        .or_else(|| find(face, "vertex_index"))
        .ok_or_else(|| err("element `face` has no list property `vertex_indices`".into()))?;
    match face.props[fi].1 {
        Kind::List { item, .. } if item.is_int() => {}
        k => {
            return Err(err(format!(
                "face property `{}` must be a list of integers, not {}",
                face.props[fi].0,
                k.name()
            )))
        }
    }
    let nv = vertex.count;
    let mut mesh = TriMesh {
        vertices: Vec::with_capacity(nv.min(RESERVE_CAP)),
        faces: Vec::with_capacity(face.count.min(RESERVE_CAP)),
        colors: rgb.map(|_| Vec::with_capacity(nv.min(RESERVE_CAP))),
    };
    let mut body = Body {
        r,
        format,
        line: String::new(),
        tokens: Vec::new(),
        next: 0,
    };
    let mut row = Vec::new();
    let mut poly = Vec::new();
    for el in &elements {
        if el.props.is_empty() {
            // Rows without properties hold no bytes (binary) or only blank lines, which the next
            // row's read skips (ASCII): nothing to read, however large the count (a binary
            // `element junk 18446744073709551615` would otherwise loop for ever).
            continue;
        }
        let is_vertex = std::ptr::eq(el, vertex);
        let is_face = std::ptr::eq(el, face);
        for i in 0..el.count {
            let at = |d: String| err(format!("{} {i}: {d}", el.name));
            body.begin_row().map_err(at)?;
            row.clear();
            for (p, (pname, kind)) in el.props.iter().enumerate() {
                match *kind {
                    Kind::Scalar(t) => row.push(
                        body.value(t)
                            .map_err(|d| at(format!("property `{pname}`: {d}")))?,
                    ),
                    Kind::List { count, item } => {
                        let n = body
                            .value(count)
                            .map_err(|d| at(format!("list `{pname}` count: {d}")))?;
                        if n < 0.0 {
                            return Err(at(format!("list `{pname}` has a negative count {n}")));
                        }
                        row.push(f64::NAN);
                        if is_face && p == fi {
                            poly.clear();
                        }
                        for _ in 0..n as usize {
                            let v = body
                                .value(item)
                                .map_err(|d| at(format!("list `{pname}`: {d}")))?;
                            if is_face && p == fi {
                                poly.push(v);
                            }
                        }
                    }
                }
            }
            body.end_row().map_err(at)?;
            if is_vertex {
                let v = DVec3::new(row[xyz[0]], row[xyz[1]], row[xyz[2]]);
                if !v.is_finite() {
                    return Err(at(format!("position {v} is not finite")));
                }
                mesh.vertices.push(v);
                if let (Some(rgb), Some(c)) = (&rgb, &mut mesh.colors) {
                    c.push(rgb.map(|(k, s)| (row[k] * s) as f32));
                }
            }
            if is_face {
                if poly.len() < 3 {
                    return Err(at(format!(
                        "{} vertex indices (a face needs at least 3)",
                        poly.len()
                    )));
                }
                if let Some(&bad) = poly.iter().find(|&&v| v < 0.0 || v >= nv as f64) {
                    return Err(at(format!(
                        "vertex index {bad} out of range ({nv} vertices)"
                    )));
                }
                // Indices are integers in [0, nv) with nv ≤ u32::MAX (checked in the header).
                let p: Vec<u32> = poly.iter().map(|&v| v as u32).collect();
                for k in 1..p.len() - 1 {
                    mesh.faces.push([p[0], p[k], p[k + 1]]);
                }
            }
        }
    }
    Ok(mesh)
}

fn read_header(r: &mut impl BufRead, name: &str) -> Result<(Format, Vec<Element>)> {
    let err = |line: usize, d: String| Error::file(name, format!("header line {line}: {d}"));
    let mut raw = Vec::new();
    let mut next_line = |r: &mut dyn BufRead, at: usize| -> Result<String> {
        raw.clear();
        // The header is text, but a binary body follows: read bytes up to '\n', capped so that a
        // file without newlines is not read whole.
        let n = r
            .take(4096)
            .read_until(b'\n', &mut raw)
            .map_err(|e| Error::file(name, format!("reading the header: {e}")))?;
        if n == 0 {
            return Err(Error::file(name, "unexpected end of file in the header"));
        }
        if raw.last() != Some(&b'\n') {
            return Err(err(at, "line too long or file ends in the header".into()));
        }
        String::from_utf8(raw.clone())
            .map(|s| s.trim_end_matches(['\n', '\r']).to_string())
            .map_err(|_| err(at, "not text".into()))
    };
    if next_line(r, 1)? != "ply" {
        return Err(Error::file(
            name,
            "not a PLY file (the first line is not `ply`)",
        ));
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    for at in 2.. {
        let l = next_line(r, at)?;
        let toks: Vec<&str> = l.split_whitespace().collect();
        match toks.as_slice() {
            ["end_header"] => break,
            ["comment", ..] | ["obj_info", ..] | [] => {}
            ["format", f, version] => {
                if *version != "1.0" {
                    return Err(err(at, format!("PLY version `{version}` (1.0 expected)")));
                }
                format = Some(match *f {
                    "ascii" => Format::Ascii,
                    "binary_little_endian" => Format::Little,
                    "binary_big_endian" => Format::Big,
                    other => return Err(err(at, format!("unknown format `{other}`"))),
                });
            }
            ["element", el, n] => {
                let count: usize = n
                    .parse()
                    .map_err(|_| err(at, format!("element `{el}`: bad count `{n}`")))?;
                if *el == "vertex" && count > u32::MAX as usize {
                    return Err(err(at, format!("{count} vertices: too many")));
                }
                if elements.iter().any(|e| e.name == *el) {
                    return Err(err(at, format!("element `{el}` declared twice")));
                }
                elements.push(Element {
                    name: el.to_string(),
                    count,
                    props: Vec::new(),
                });
            }
            ["property", rest @ ..] => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| err(at, "property before any element".into()))?;
                let ty = |s: &str| {
                    Scalar::parse(s).ok_or_else(|| err(at, format!("unknown type `{s}`")))
                };
                let (pname, kind) = match rest {
                    ["list", c, i, p] => {
                        let (count, item) = (ty(c)?, ty(i)?);
                        if !count.is_int() {
                            return Err(err(
                                at,
                                format!("list `{p}` has a non-integer count type"),
                            ));
                        }
                        (*p, Kind::List { count, item })
                    }
                    [t, p] => (*p, Kind::Scalar(ty(t)?)),
                    _ => return Err(err(at, format!("malformed property line `{l}`"))),
                };
                el.props.push((pname.to_string(), kind));
            }
            _ => return Err(err(at, format!("unexpected line `{l}`"))),
        }
    }
    let format = format.ok_or_else(|| Error::file(name, "no `format` line in the header"))?;
    Ok((format, elements))
}
