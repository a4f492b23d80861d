//! `.ply` splat files in the 3DGS layout (docs/architecture.md §7), so ordinary splat viewers open
//! LGAA assets.
//!
//! Binary little-endian, one `vertex` element, float properties:
//! `x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 opacity scale_0 scale_1 rot_0 rot_1 rot_2 rot_3
//! albedo_0 albedo_1 albedo_2 metallic roughness`, with the 3DGS encodings: scales as **logs**,
//! opacity as a **logit**, colour as the degree-0 SH coefficient `f_dc = (rgb − 0.5) / C0`
//! (`C0 = 0.28209479177387814`), quaternion `rot_0..3 = (w, x, y, z)` unnormalised as given, normals
//! written as zeros (3DGS viewers expect them). Albedo, metallic and roughness are stored as plain
//! values in [0, 1].
//!
//! The reader accepts any property order, ignores unknown properties (any PLY scalar type), and
//! reads `float` or `double`; a file without `albedo_*`/`metallic`/`roughness` (a plain 3DGS file)
//! gets albedo = colour, metallic 0, roughness 1.

use crate::splats::Splats;
use lgaa_tensor::{Error, Result};
use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;

/// Degree-0 real spherical harmonic `1 / (2√π)`.
pub const SH_C0: f64 = 0.282_094_791_773_878_14;

/// One object's splats with activated values (what the renderer takes).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SplatAsset {
    pub positions: Vec<[f32; 3]>,
    /// `(w, x, y, z)`.
    pub quaternions: Vec<[f32; 4]>,
    /// Linear scales (> 0; written as logs).
    pub scales: Vec<[f32; 2]>,
    /// Activated opacity in (0, 1) (written as a logit, clamped to [1e-6, 1 − 1e-6] first).
    pub opacity: Vec<f32>,
    pub colour: Vec<[f32; 3]>,
    pub albedo: Vec<[f32; 3]>,
    pub metallic: Vec<f32>,
    pub roughness: Vec<f32>,
}

const PROPS: [&str; 21] = [
    "x",
    "y",
    "z",
    "nx",
    "ny",
    "nz",
    "f_dc_0",
    "f_dc_1",
    "f_dc_2",
    "opacity",
    "scale_0",
    "scale_1",
    "rot_0",
    "rot_1",
    "rot_2",
    "rot_3",
    "albedo_0",
    "albedo_1",
    "albedo_2",
    "metallic",
    "roughness",
];

const OPACITY_EPS: f64 = 1e-6;

impl SplatAsset {
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// The renderer's input: features `[N, 8]` = colour 3, albedo 3, metallic, roughness (the
    /// colour first, so a 3-vector `background` composites under it only).
    pub fn to_splats(&self, background: &[f64]) -> Result<Splats> {
        self.check()?;
        let f = |v: &[f32]| -> Vec<f64> { v.iter().map(|&x| x as f64).collect() };
        let mut features = Vec::with_capacity(self.len() * 8);
        for i in 0..self.len() {
            features.extend(
                self.colour[i]
                    .iter()
                    .chain(&self.albedo[i])
                    .map(|&x| x as f64),
            );
            features.push(self.metallic[i] as f64);
            features.push(self.roughness[i] as f64);
        }
        Splats::new(
            &f(self.positions.as_flattened()),
            &f(self.quaternions.as_flattened()),
            &f(self.scales.as_flattened()),
            &f(&self.opacity),
            &features,
            8,
            background,
        )
    }

    /// The inverse of [`SplatAsset::to_splats`] (features must have the 8 channels in that order).
    pub fn from_splats(s: &Splats) -> Result<SplatAsset> {
        if s.channels != 8 {
            return Err(Error::shape(
                "SplatAsset::from_splats",
                format!("expected 8 feature channels, got {}", s.channels),
            ));
        }
        let g = |v: f64| v as f32;
        Ok(SplatAsset {
            positions: s.positions.iter().map(|p| p.map(g)).collect(),
            quaternions: s.quaternions.iter().map(|q| q.map(g)).collect(),
            scales: s.scales.iter().map(|q| q.map(g)).collect(),
            opacity: s.opacity.iter().map(|&o| g(o)).collect(),
            colour: (0..s.len())
                .map(|i| [0, 1, 2].map(|k| g(s.feature(i)[k])))
                .collect(),
            albedo: (0..s.len())
                .map(|i| [3, 4, 5].map(|k| g(s.feature(i)[k])))
                .collect(),
            metallic: (0..s.len()).map(|i| g(s.feature(i)[6])).collect(),
            roughness: (0..s.len()).map(|i| g(s.feature(i)[7])).collect(),
        })
    }

    fn check(&self) -> Result<()> {
        let n = self.len();
        let lens = [
            ("quaternions", self.quaternions.len()),
            ("scales", self.scales.len()),
            ("opacity", self.opacity.len()),
            ("colour", self.colour.len()),
            ("albedo", self.albedo.len()),
            ("metallic", self.metallic.len()),
            ("roughness", self.roughness.len()),
        ];
        for (name, l) in lens {
            if l != n {
                return Err(Error::shape(
                    "write_ply",
                    format!("`{name}` has {l} entries for {n} positions"),
                ));
            }
        }
        for (i, s) in self.scales.iter().enumerate() {
            if let Some(j) = (0..2).find(|&j| !(s[j] > 0.0 && s[j].is_finite())) {
                return Err(Error::arg(
                    "write_ply",
                    format!(
                        "splat {i}: scale[{j}] = {} (stored as a log, must be positive)",
                        s[j]
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Writes the asset as a binary little-endian 3DGS `.ply`.
    pub fn write_ply(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let mut buf = Vec::new();
        self.write_ply_to(&mut buf)?;
        std::fs::write(path, buf).map_err(|e| Error::Io {
            context: format!("writing {}", path.display()),
            source: e,
        })
    }

    pub fn write_ply_to(&self, out: &mut impl Write) -> Result<()> {
        self.check()?;
        let io = |e: std::io::Error| Error::Io {
            context: "write_ply".into(),
            source: e,
        };
        let mut header = format!(
            "ply\nformat binary_little_endian 1.0\nelement vertex {}\n",
            self.len()
        );
        for p in PROPS {
            header.push_str(&format!("property float {p}\n"));
        }
        header.push_str("end_header\n");
        out.write_all(header.as_bytes()).map_err(io)?;
        let mut row = Vec::with_capacity(PROPS.len() * 4);
        for i in 0..self.len() {
            let o = (self.opacity[i] as f64).clamp(OPACITY_EPS, 1.0 - OPACITY_EPS);
            let c = self.colour[i];
            let vals: [f64; 21] = [
                self.positions[i][0] as f64,
                self.positions[i][1] as f64,
                self.positions[i][2] as f64,
                0.0,
                0.0,
                0.0,
                (c[0] as f64 - 0.5) / SH_C0,
                (c[1] as f64 - 0.5) / SH_C0,
                (c[2] as f64 - 0.5) / SH_C0,
                (o / (1.0 - o)).ln(),
                (self.scales[i][0] as f64).ln(),
                (self.scales[i][1] as f64).ln(),
                self.quaternions[i][0] as f64,
                self.quaternions[i][1] as f64,
                self.quaternions[i][2] as f64,
                self.quaternions[i][3] as f64,
                self.albedo[i][0] as f64,
                self.albedo[i][1] as f64,
                self.albedo[i][2] as f64,
                self.metallic[i] as f64,
                self.roughness[i] as f64,
            ];
            row.clear();
            for v in vals {
                row.extend_from_slice(&(v as f32).to_le_bytes());
            }
            out.write_all(&row).map_err(io)?;
        }
        Ok(())
    }

    /// Reads a binary little-endian `.ply` in the 3DGS layout (see the module doc).
    pub fn read_ply(path: impl AsRef<Path>) -> Result<SplatAsset> {
        let path = path.as_ref();
        let f = std::fs::File::open(path).map_err(|e| Error::Io {
            context: format!("opening {}", path.display()),
            source: e,
        })?;
        SplatAsset::read_ply_from(&mut BufReader::new(f), &path.display().to_string())
    }

    /// Reads from any buffered reader; `name` labels errors.
    pub fn read_ply_from(r: &mut impl BufRead, name: &str) -> Result<SplatAsset> {
        let err = |d: String| Error::file(name, d);
        let mut line = String::new();
        let mut next_line = |r: &mut dyn BufRead| -> Result<String> {
            line.clear();
            let n = r
                .read_line(&mut line)
                .map_err(|e| Error::file(name, format!("reading the header: {e}")))?;
            if n == 0 {
                return Err(Error::file(name, "unexpected end of file in the header"));
            }
            Ok(line.trim_end_matches(['\n', '\r']).to_string())
        };
        if next_line(r)? != "ply" {
            return Err(err("not a PLY file (first line is not `ply`)".into()));
        }
        let mut count: Option<usize> = None;
        let mut in_vertex = false;
        // (name, size in bytes, is float/double)
        let mut props: Vec<(String, usize, &'static str)> = Vec::new();
        loop {
            let l = next_line(r)?;
            let toks: Vec<&str> = l.split_whitespace().collect();
            match toks.as_slice() {
                ["end_header"] => break,
                ["format", fmt, _] => {
                    if *fmt != "binary_little_endian" {
                        return Err(err(format!(
                            "format `{fmt}` is not supported (binary_little_endian only)"
                        )));
                    }
                }
                ["comment", ..] | ["obj_info", ..] | [] => {}
                ["element", el, n] => {
                    in_vertex = *el == "vertex";
                    if in_vertex {
                        count = Some(
                            n.parse()
                                .map_err(|_| err(format!("bad vertex count `{n}`")))?,
                        );
                    } else if count.is_none() {
                        return Err(err(format!(
                            "element `{el}` before `vertex` is not supported"
                        )));
                    }
                }
                ["property", "list", ..] if in_vertex => {
                    return Err(err("list properties on vertices are not supported".into()))
                }
                ["property", ty, pname] if in_vertex => {
                    let (size, kind) = match *ty {
                        "char" | "uchar" | "int8" | "uint8" => (1, "int"),
                        "short" | "ushort" | "int16" | "uint16" => (2, "int"),
                        "int" | "uint" | "int32" | "uint32" => (4, "int"),
                        "float" | "float32" => (4, "f32"),
                        "double" | "float64" => (8, "f64"),
                        other => {
                            return Err(err(format!(
                                "property `{pname}` has unknown type `{other}`"
                            )))
                        }
                    };
                    props.push((pname.to_string(), size, kind));
                }
                ["property", ..] => {}
                _ => return Err(err(format!("unexpected header line `{l}`"))),
            }
        }
        let n = count.ok_or_else(|| err("no `element vertex` in the header".into()))?;
        let find = |p: &str| props.iter().position(|(q, _, _)| q == p);
        let required = [
            "x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "rot_0",
            "rot_1", "rot_2", "rot_3",
        ];
        let mut idx = std::collections::HashMap::new();
        for p in required {
            let i = find(p).ok_or_else(|| err(format!("missing vertex property `{p}`")))?;
            if props[i].2 == "int" {
                return Err(err(format!("property `{p}` must be float or double")));
            }
            idx.insert(p, i);
        }
        let optional = ["albedo_0", "albedo_1", "albedo_2", "metallic", "roughness"];
        let has_pbr = optional
            .iter()
            .all(|p| find(p).is_some_and(|i| props[i].2 != "int"));
        if has_pbr {
            for p in optional {
                idx.insert(p, find(p).unwrap_or_default()); // invariant: checked by has_pbr
            }
        }
        let mut offsets = Vec::with_capacity(props.len());
        let mut stride = 0;
        for (_, size, _) in &props {
            offsets.push(stride);
            stride += size;
        }
        let want = n
            .checked_mul(stride)
            .ok_or_else(|| err(format!("vertex count {n} too large")))?;
        // The header's count is not trusted: read what is there (the buffer grows with the bytes
        // actually read), then compare, so a header claiming 10^12 vertices allocates nothing.
        let mut data = Vec::new();
        r.take(want as u64)
            .read_to_end(&mut data)
            .map_err(|e| err(format!("reading the vertex data: {e}")))?;
        if data.len() < want {
            return Err(err(format!(
                "{n} vertices of {stride} bytes expected, the file ends after {} bytes of vertex \
                 data",
                data.len()
            )));
        }
        let get = |row: usize, p: &str| -> f64 {
            let i = idx[p];
            let o = row * stride + offsets[i];
            match props[i].2 {
                "f64" => f64::from_le_bytes(data[o..o + 8].try_into().unwrap_or([0; 8])),
                _ => f32::from_le_bytes(data[o..o + 4].try_into().unwrap_or([0; 4])) as f64,
            }
        };
        let mut a = SplatAsset::default();
        let sigmoid = |x: f64| 1.0 / (1.0 + (-x).exp());
        for i in 0..n {
            a.positions
                .push([get(i, "x") as f32, get(i, "y") as f32, get(i, "z") as f32]);
            a.quaternions.push([
                get(i, "rot_0") as f32,
                get(i, "rot_1") as f32,
                get(i, "rot_2") as f32,
                get(i, "rot_3") as f32,
            ]);
            a.scales.push([
                get(i, "scale_0").exp() as f32,
                get(i, "scale_1").exp() as f32,
            ]);
            a.opacity.push(sigmoid(get(i, "opacity")) as f32);
            let c =
                [0, 1, 2].map(|k| (0.5 + SH_C0 * get(i, ["f_dc_0", "f_dc_1", "f_dc_2"][k])) as f32);
            a.colour.push(c);
            if has_pbr {
                a.albedo.push([
                    get(i, "albedo_0") as f32,
                    get(i, "albedo_1") as f32,
                    get(i, "albedo_2") as f32,
                ]);
                a.metallic.push(get(i, "metallic") as f32);
                a.roughness.push(get(i, "roughness") as f32);
            } else {
                a.albedo.push(c);
                a.metallic.push(0.0);
                a.roughness.push(1.0);
            }
        }
        for (i, p) in a.positions.iter().enumerate() {
            if let Some(j) = (0..3).find(|&j| !p[j].is_finite()) {
                return Err(err(format!("splat {i}: position[{j}] is {}", p[j])));
            }
        }
        Ok(a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn asset(n: usize) -> SplatAsset {
        let f = |i: usize, k: usize| ((i * 7 + k * 3) % 11) as f32 / 11.0;
        SplatAsset {
            positions: (0..n)
                .map(|i| [f(i, 0) - 0.5, f(i, 1) - 0.5, f(i, 2) - 0.5])
                .collect(),
            quaternions: (0..n)
                .map(|i| [1.0, f(i, 3) - 0.5, f(i, 4) - 0.5, 0.1])
                .collect(),
            scales: (0..n)
                .map(|i| [0.01 + f(i, 5) * 0.1, 0.02 + f(i, 6) * 0.05])
                .collect(),
            opacity: (0..n).map(|i| 0.05 + 0.9 * f(i, 7)).collect(),
            colour: (0..n).map(|i| [f(i, 8), f(i, 9), f(i, 10)]).collect(),
            albedo: (0..n).map(|i| [f(i, 11), f(i, 12), f(i, 13)]).collect(),
            metallic: (0..n).map(|i| f(i, 14)).collect(),
            roughness: (0..n).map(|i| f(i, 15)).collect(),
        }
    }

    fn assert_close(what: &str, a: &[f32], b: &[f32]) {
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                (x - y).abs() <= 2e-6 * (1.0 + y.abs()),
                "{what}[{i}]: read {x}, wrote {y}"
            );
        }
    }

    #[test]
    fn ply_round_trip_preserves_every_field() {
        let a = asset(37);
        let dir = std::env::temp_dir().join(format!("lgaa-ply-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("splats.ply");
        a.write_ply(&path).unwrap();
        let b = SplatAsset::read_ply(&path).unwrap();
        std::fs::remove_dir_all(&dir).ok();
        assert_eq!(b.len(), 37);
        assert_close(
            "positions",
            a.positions.as_flattened(),
            b.positions.as_flattened(),
        );
        assert_close(
            "quaternions",
            a.quaternions.as_flattened(),
            b.quaternions.as_flattened(),
        );
        assert_close("scales", b.scales.as_flattened(), a.scales.as_flattened());
        assert_close("opacity", &b.opacity, &a.opacity);
        assert_close("colour", b.colour.as_flattened(), a.colour.as_flattened());
        assert_close("albedo", b.albedo.as_flattened(), a.albedo.as_flattened());
        assert_close("metallic", &b.metallic, &a.metallic);
        assert_close("roughness", &b.roughness, &a.roughness);
    }

    #[test]
    fn splats_conversion_round_trips() {
        let a = asset(5);
        let s = a.to_splats(&[1.0, 1.0, 1.0]).unwrap();
        assert_eq!(s.channels, 8);
        assert_eq!(SplatAsset::from_splats(&s).unwrap(), a);
    }

    #[test]
    fn ply_header_uses_3dgs_names_and_encodings() {
        let mut a = asset(1);
        a.scales[0] = [1.0, std::f32::consts::E];
        a.opacity[0] = 0.5;
        a.colour[0] = [0.5, 0.5 + SH_C0 as f32, 0.5];
        let mut buf = Vec::new();
        a.write_ply_to(&mut buf).unwrap();
        let text = String::from_utf8_lossy(&buf);
        let header_end = text.find("end_header\n").unwrap() + "end_header\n".len();
        for p in [
            "property float x",
            "property float f_dc_0",
            "property float scale_1",
            "property float rot_3",
            "property float roughness",
        ] {
            assert!(text[..header_end].contains(p), "header lacks {p}");
        }
        let vals: Vec<f32> = buf[header_end..]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let at = |p: &str| vals[PROPS.iter().position(|q| *q == p).unwrap()];
        assert_eq!(
            (at("scale_0"), (at("scale_1") - 1.0).abs() < 1e-6),
            (0.0, true),
            "log scales"
        );
        assert_eq!(at("opacity"), 0.0, "logit(0.5) = 0");
        assert!(
            (at("f_dc_1") - 1.0).abs() < 1e-6 && at("f_dc_0") == 0.0,
            "SH-DC colour"
        );
    }

    #[test]
    fn plain_3dgs_ply_reads_with_default_material_and_skips_unknown_properties() {
        // A 3DGS-style file: extra `f_rest_0` and an int property, no PBR fields, shuffled order.
        let props = [
            "rot_0", "rot_1", "rot_2", "rot_3", "x", "y", "z", "f_rest_0", "opacity", "scale_0",
            "scale_1", "f_dc_0", "f_dc_1", "f_dc_2",
        ];
        let mut buf =
            b"ply\nformat binary_little_endian 1.0\ncomment test\nelement vertex 1\n".to_vec();
        for p in props {
            buf.extend_from_slice(format!("property float {p}\n").as_bytes());
        }
        buf.extend_from_slice(b"property uchar flags\nend_header\n");
        for (k, _) in props.iter().enumerate() {
            buf.extend_from_slice(&(k as f32 * 0.1).to_le_bytes());
        }
        buf.push(7);
        let a = SplatAsset::read_ply_from(&mut &buf[..], "mem").unwrap();
        assert_eq!(a.positions[0], [4.0f32 * 0.1, 5.0 * 0.1, 6.0 * 0.1]);
        assert_eq!(a.metallic[0], 0.0);
        assert_eq!(a.roughness[0], 1.0);
        assert_eq!(a.albedo[0], a.colour[0]);
    }

    #[test]
    fn bad_ply_files_give_errors_naming_the_problem() {
        let cases: [(&[u8], &str); 4] = [
            (b"plx\n", "not a PLY"),
            (b"ply\nformat ascii 1.0\nelement vertex 1\nend_header\n", "ascii"),
            (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nend_header\n", "missing vertex property `y`"),
            (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n", "end of file"),
        ];
        for (bytes, needle) in cases {
            let e = SplatAsset::read_ply_from(&mut &bytes[..], "bad.ply")
                .unwrap_err()
                .to_string();
            assert!(
                e.contains(needle) && e.contains("bad.ply"),
                "expected {needle:?}, got: {e}"
            );
        }
        // Truncated body.
        let mut buf = Vec::new();
        asset(3).write_ply_to(&mut buf).unwrap();
        buf.truncate(buf.len() - 5);
        let e = SplatAsset::read_ply_from(&mut &buf[..], "cut.ply")
            .unwrap_err()
            .to_string();
        assert!(e.contains("3 vertices"), "{e}");
        let mut bad = asset(2);
        bad.scales[1][0] = 0.0;
        let e = bad.write_ply_to(&mut Vec::new()).unwrap_err().to_string();
        assert!(e.contains("splat 1: scale[0]"), "{e}");
    }
}
