//! The GLB exporter (`lgaa_mesh::glb`) against independent readers:
//!
//! - the `gltf` crate's own document model and accessor reader (not `read_glb`): counts, index
//!   type, POSITION min/max against the decoded positions' bounds, the z-up → y-up frame on the
//!   asymmetric box of `tests/reference/mesh_glb_reference.py`
//!   (`tests/fixtures/mesh_glb.safetensors`), textures decoded by the `image` crate byte for byte;
//! - the container parsed by hand: chunk lengths and every bufferView offset multiples of 4,
//!   padding bytes; two writes byte-identical;
//! - `tests/reference/check_glb.py` (pygltflib, trimesh) against the Python fixture, and the Khronos
//!   glTF validator (`tests/js/validate_glb.mjs`): 0 errors and 0 warnings;
//! - `read_glb` on broken files: an error naming the file and the fault, never a panic.
//!
//! Needs the reference venv (`$LGAA_VENV`, default `~/.cache/lgaa/venv`, with
//! tests/reference/requirements.txt) and node with the validator (`.ci/run` installs both).

use image::RgbImage;
use lgaa_mesh::glb::{read_glb, write_glb};
use lgaa_mesh::TexturedMesh;
use lgaa_tensor::safetensors;
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lgaa-glb-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// The Python fixture's mesh.
fn fixture_mesh() -> TexturedMesh {
    let st = safetensors::load(root().join("tests/fixtures/mesh_glb.safetensors"))
        .unwrap_or_else(|e| panic!("{e}"));
    let f = |n: &str| st.get(n).unwrap().to_vec::<f32>().unwrap();
    let i = |n: &str| st.get(n).unwrap().to_vec::<i64>().unwrap();
    let img = |n: &str| {
        let s = st.get(n).unwrap().shape().to_vec();
        let bytes: Vec<u8> = i(n).iter().map(|&x| x as u8).collect();
        RgbImage::from_raw(s[1] as u32, s[0] as u32, bytes).unwrap()
    };
    TexturedMesh {
        positions: f("positions")
            .chunks(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect(),
        normals: f("normals").chunks(3).map(|c| [c[0], c[1], c[2]]).collect(),
        uvs: f("uvs").chunks(2).map(|c| [c[0], c[1]]).collect(),
        faces: i("faces")
            .chunks(3)
            .map(|c| [c[0] as u32, c[1] as u32, c[2] as u32])
            .collect(),
        albedo: img("albedo"),
        mr: img("mr"),
    }
}

/// A `n × m` grid of vertices in the z = 0.25·sin plane (2(n−1)(m−1) faces), 4 × 4 textures.
fn grid(n: usize, m: usize) -> TexturedMesh {
    let mut mesh = TexturedMesh {
        positions: vec![],
        normals: vec![],
        uvs: vec![],
        faces: vec![],
        albedo: RgbImage::from_fn(4, 4, |x, y| image::Rgb([x as u8 * 60, y as u8 * 60, 7])),
        mr: RgbImage::from_fn(4, 4, |x, y| image::Rgb([255, x as u8 * 60, y as u8 * 60])),
    };
    for j in 0..m {
        for i in 0..n {
            let (u, v) = (i as f32 / (n - 1) as f32, j as f32 / (m - 1) as f32);
            mesh.positions.push([u - 0.5, v - 0.5, 0.1 * u]);
            let l = (1.0f32 + 0.01).sqrt();
            mesh.normals.push([-0.1 / l, 0.0, 1.0 / l]);
            mesh.uvs.push([u, v]);
        }
    }
    for j in 0..m - 1 {
        for i in 0..n - 1 {
            let a = (j * n + i) as u32;
            let (b, c, d) = (a + 1, a + n as u32, a + n as u32 + 1);
            mesh.faces.push([a, b, d]);
            mesh.faces.push([a, d, c]);
        }
    }
    mesh
}

/// The two chunks of a GLB, checked for the container rules on the way.
fn chunks(glb: &[u8]) -> (Vec<u8>, Vec<u8>) {
    assert_eq!(&glb[..4], b"glTF");
    assert_eq!(u32::from_le_bytes(glb[4..8].try_into().unwrap()), 2);
    assert_eq!(
        u32::from_le_bytes(glb[8..12].try_into().unwrap()) as usize,
        glb.len()
    );
    let jl = u32::from_le_bytes(glb[12..16].try_into().unwrap()) as usize;
    assert_eq!(&glb[16..20], b"JSON");
    let js = glb[20..20 + jl].to_vec();
    let b0 = 20 + jl;
    let bl = u32::from_le_bytes(glb[b0..b0 + 4].try_into().unwrap()) as usize;
    assert_eq!(&glb[b0 + 4..b0 + 8], b"BIN\0");
    let bin = glb[b0 + 8..b0 + 8 + bl].to_vec();
    assert_eq!(b0 + 8 + bl, glb.len(), "bytes after the BIN chunk");
    assert_eq!(jl % 4, 0, "JSON chunk length {jl}");
    assert_eq!(bl % 4, 0, "BIN chunk length {bl}");
    (js, bin)
}

fn assemble(js: &[u8], bin: &[u8]) -> Vec<u8> {
    let mut js = js.to_vec();
    while js.len() % 4 != 0 {
        js.push(b' ');
    }
    let total = 12 + 8 + js.len() + 8 + bin.len();
    let mut out = Vec::new();
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(js.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&js);
    out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(bin);
    out
}

/// The GLB with its JSON edited by `edit`.
fn edited(glb: &[u8], edit: impl FnOnce(&mut serde_json::Value)) -> Vec<u8> {
    let (js, bin) = chunks(glb);
    let mut v: serde_json::Value = serde_json::from_slice(&js).unwrap();
    edit(&mut v);
    assemble(&serde_json::to_vec(&v).unwrap(), &bin)
}

fn bounds(p: &[[f32; 3]]) -> ([f32; 3], [f32; 3]) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for q in p {
        for k in 0..3 {
            lo[k] = lo[k].min(q[k]);
            hi[k] = hi[k].max(q[k]);
        }
    }
    (lo, hi)
}

#[test]
fn gltf_crate_reads_what_we_wrote() {
    let mesh = fixture_mesh();
    let glb = write_glb(&mesh).unwrap();
    let g = gltf::Gltf::from_slice(&glb).unwrap();
    let blob = g.blob.as_deref().unwrap();
    assert_eq!(g.document.scenes().count(), 1);
    assert_eq!(g.document.nodes().count(), 1);
    assert_eq!(g.document.meshes().count(), 1);
    assert_eq!(g.document.default_scene().unwrap().index(), 0);
    let asset = &g.document.as_json().asset;
    assert_eq!(asset.version, "2.0");
    assert_eq!(
        asset.generator.as_deref(),
        Some(concat!("lgaa ", env!("CARGO_PKG_VERSION")))
    );
    let m = g.document.meshes().next().unwrap();
    let prims: Vec<_> = m.primitives().collect();
    assert_eq!(prims.len(), 1);
    let p = &prims[0];
    assert_eq!(p.mode(), gltf::mesh::Mode::Triangles);
    let r = p.reader(|_| Some(blob));
    let pos: Vec<[f32; 3]> = r.read_positions().unwrap().collect();
    let nrm: Vec<[f32; 3]> = r.read_normals().unwrap().collect();
    let uv: Vec<[f32; 2]> = r.read_tex_coords(0).unwrap().into_f32().collect();
    let idx: Vec<u32> = r.read_indices().unwrap().into_u32().collect();
    assert_eq!(pos.len(), mesh.positions.len());
    assert_eq!(idx.len(), 3 * mesh.faces.len());
    let ia = p.indices().unwrap();
    assert_eq!(ia.data_type(), gltf::accessor::DataType::U16);

    // Frame: y-up (X, Y, Z) = z-up (x, z, −y), vertex by vertex, and so on the bounds.
    for (i, (q, z)) in pos.iter().zip(&mesh.positions).enumerate() {
        assert_eq!(*q, [z[0], z[2], -z[1]], "vertex {i}");
    }
    for (i, (q, z)) in nrm.iter().zip(&mesh.normals).enumerate() {
        let want = [z[0], z[2], -z[1]];
        assert!(
            (0..3).all(|k| (q[k] - want[k]).abs() < 1e-6),
            "normal {i}: {q:?} vs {want:?}"
        );
    }
    assert_eq!(uv, mesh.uvs);
    let faces: Vec<[u32; 3]> = idx.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
    assert_eq!(faces, mesh.faces);
    let (zlo, zhi) = bounds(&mesh.positions);
    // The box is asymmetric on every axis: a swapped or mis-signed axis changes these.
    let want = ([zlo[0], zlo[2], -zhi[1]], [zhi[0], zhi[2], -zlo[1]]);
    assert_eq!(bounds(&pos), want);
    let pa = p.get(&gltf::Semantic::Positions).unwrap();
    let as_f32 = |v: Option<serde_json::Value>| -> [f32; 3] {
        let v: Vec<f32> = serde_json::from_value(v.unwrap()).unwrap();
        [v[0], v[1], v[2]]
    };
    assert_eq!((as_f32(pa.min()), as_f32(pa.max())), want);

    // Material wiring and the textures' bytes.
    let mat = p.material();
    assert!(!mat.double_sided());
    let pbr = mat.pbr_metallic_roughness();
    assert_eq!(pbr.base_color_factor(), [1.0; 4]);
    assert_eq!((pbr.metallic_factor(), pbr.roughness_factor()), (1.0, 1.0));
    for (info, want) in [
        (pbr.base_color_texture().unwrap(), &mesh.albedo),
        (pbr.metallic_roughness_texture().unwrap(), &mesh.mr),
    ] {
        assert_eq!(info.tex_coord(), 0);
        let t = info.texture();
        let s = t.sampler();
        assert_eq!(s.mag_filter(), Some(gltf::texture::MagFilter::Linear));
        assert_eq!(
            s.min_filter(),
            Some(gltf::texture::MinFilter::LinearMipmapLinear)
        );
        assert_eq!(s.wrap_s(), gltf::texture::WrappingMode::ClampToEdge);
        assert_eq!(s.wrap_t(), gltf::texture::WrappingMode::ClampToEdge);
        let gltf::image::Source::View { view, mime_type } = t.source().source() else {
            panic!("image not embedded");
        };
        assert_eq!(mime_type, "image/png");
        let bytes = &blob[view.offset()..view.offset() + view.length()];
        let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
            .unwrap()
            .to_rgb8();
        assert_eq!(&img, want);
    }

    // Our reader gives the mesh back (normals renormalised in f32).
    let back = read_glb(&glb, "fixture.glb").unwrap();
    assert_eq!(back.faces, mesh.faces);
    assert_eq!(back.uvs, mesh.uvs);
    assert_eq!(back.positions, mesh.positions);
    assert_eq!((&back.albedo, &back.mr), (&mesh.albedo, &mesh.mr));
}

#[test]
fn layout_is_aligned_and_deterministic() {
    let mesh = fixture_mesh();
    let a = write_glb(&mesh).unwrap();
    let b = write_glb(&mesh.clone()).unwrap();
    assert!(a == b, "two writes of one mesh differ");
    let (js, bin) = chunks(&a);
    let text = std::str::from_utf8(&js).unwrap();
    assert!(text.trim_end_matches(' ').ends_with('}'));
    let v: serde_json::Value = serde_json::from_slice(&js).unwrap();
    let buf_len = v["buffers"][0]["byteLength"].as_u64().unwrap() as usize;
    assert!(bin.len() >= buf_len && bin.len() - buf_len < 4);
    let views = v["bufferViews"].as_array().unwrap();
    assert_eq!(views.len(), 6);
    let mut ends = vec![];
    for (i, view) in views.iter().enumerate() {
        let off = view["byteOffset"].as_u64().unwrap_or(0) as usize;
        let len = view["byteLength"].as_u64().unwrap() as usize;
        assert_eq!(off % 4, 0, "bufferView {i} at {off}");
        assert!(off + len <= bin.len());
        ends.push((off, off + len));
    }
    // Gaps between views (and after the last) are zero padding.
    ends.sort();
    let mut at = 0;
    for (s, e) in ends.iter().chain(std::iter::once(&(bin.len(), bin.len()))) {
        assert!(bin[at..*s].iter().all(|&x| x == 0), "padding {at}..{s}");
        at = *e;
    }
    for (i, acc) in v["accessors"].as_array().unwrap().iter().enumerate() {
        let view = &views[acc["bufferView"].as_u64().unwrap() as usize];
        let target = view["target"].as_u64().unwrap();
        let want = if i == 3 { 34963 } else { 34962 };
        assert_eq!(target, want, "accessor {i}'s bufferView target");
    }
}

#[test]
fn index_type_follows_the_vertex_count() {
    for (n, m, want) in [
        (255, 257, gltf::accessor::DataType::U16), // 65535 vertices: max index 65534
        (256, 257, gltf::accessor::DataType::U32), // 65792
    ] {
        let mesh = grid(n, m);
        let glb = write_glb(&mesh).unwrap();
        let g = gltf::Gltf::from_slice(&glb).unwrap();
        let p = g
            .document
            .meshes()
            .next()
            .unwrap()
            .primitives()
            .next()
            .unwrap();
        assert_eq!(p.indices().unwrap().data_type(), want, "{} vertices", n * m);
        let blob = g.blob.as_deref().unwrap();
        let idx: Vec<u32> = p
            .reader(|_| Some(blob))
            .read_indices()
            .unwrap()
            .into_u32()
            .collect();
        let flat: Vec<u32> = mesh.faces.iter().flatten().copied().collect();
        assert_eq!(idx, flat);
        let back = read_glb(&glb, "grid.glb").unwrap();
        assert_eq!(back.faces, mesh.faces);
    }
}

fn python() -> PathBuf {
    let venv = std::env::var_os("LGAA_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(std::env::var_os("HOME").expect("HOME")).join(".cache/lgaa/venv")
        });
    let py = venv.join("bin/python");
    assert!(
        py.exists(),
        "{} is missing: create the reference venv (python3 -m venv, pip install -r \
         tests/reference/requirements.txt) or run .ci/run; set LGAA_VENV to use another",
        py.display()
    );
    py
}

/// Runs check_glb.py (pygltflib, trimesh, the Khronos validator) on `glb`.
fn check_with_python(glb: &Path, fixture: Option<&Path>) -> String {
    let mut cmd = Command::new(python());
    cmd.arg(root().join("tests/reference/check_glb.py"))
        .arg("--glb")
        .arg(glb)
        .arg("--validator")
        .arg(root().join("tests/js/validate_glb.mjs"));
    if let Some(f) = fixture {
        cmd.arg("--fixture").arg(f);
    }
    let out = cmd.output().expect("running check_glb.py");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "check_glb.py on {}:\n{stdout}\n{}",
        glb.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("{stdout}");
    stdout
}

#[test]
fn pygltflib_trimesh_and_khronos_validator_accept_the_fixture() {
    let p = tmp("fixture.glb");
    lgaa_mesh::glb::save_glb(&p, &fixture_mesh()).unwrap();
    let out = check_with_python(
        &p,
        Some(&root().join("tests/fixtures/mesh_glb.safetensors")),
    );
    assert!(out.starts_with("ok"));
    assert!(out.contains("\"errors\": 0") && out.contains("\"warnings\": 0"));
}

#[test]
fn khronos_validator_accepts_u32_indices() {
    let p = tmp("grid.glb");
    lgaa_mesh::glb::save_glb(&p, &grid(256, 257)).unwrap();
    let out = check_with_python(&p, None);
    assert!(out.contains("\"index_type\": 5125"), "{out}");
}

#[test]
fn write_errors_name_the_texture_or_the_field() {
    let mut m = fixture_mesh();
    m.albedo = RgbImage::new(24, 16);
    let e = write_glb(&m).unwrap_err().to_string();
    assert!(
        e.contains("albedo") && e.contains("24×16") && e.contains("power-of-two"),
        "{e}"
    );
    let mut m = fixture_mesh();
    m.mr = RgbImage::new(8, 6);
    let e = write_glb(&m).unwrap_err().to_string();
    assert!(e.contains("mr") && e.contains("8×6"), "{e}");
    let mut m = fixture_mesh();
    m.uvs[3] = [0.5, 1.5];
    let e = write_glb(&m).unwrap_err().to_string();
    assert!(e.contains("uv 3"), "{e}");
    // save_glb names the file.
    let p = tmp("bad.glb");
    let e = lgaa_mesh::glb::save_glb(&p, &m).unwrap_err().to_string();
    assert!(e.contains("bad.glb"), "{e}");
    assert!(!p.exists());
}

fn read_err(bytes: &[u8]) -> String {
    let e = read_glb(bytes, "in.glb")
        .expect_err("accepted a broken GLB")
        .to_string();
    assert!(e.starts_with("in.glb: "), "{e}");
    e
}

#[test]
fn read_errors_name_the_fault() {
    let glb = write_glb(&fixture_mesh()).unwrap();
    assert!(read_err(b"{\"asset\":{\"version\":\"2.0\"}}").contains("not a GLB"));
    assert!(read_err(&glb[..glb.len() / 2]).contains("not a valid GLB"));
    let e = read_err(&edited(&glb, |v| {
        v["meshes"][0]["primitives"][0]["attributes"]
            .as_object_mut()
            .unwrap()
            .remove("TEXCOORD_0");
    }));
    assert!(e.contains("TEXCOORD_0"), "{e}");
    let e = read_err(&edited(&glb, |v| {
        v["meshes"][0]["primitives"][0]["mode"] = 1.into();
    }));
    assert!(e.contains("TRIANGLES") && e.contains("Lines"), "{e}");
    let e = read_err(&edited(&glb, |v| {
        let p = v["meshes"][0]["primitives"][0].clone();
        v["meshes"][0]["primitives"].as_array_mut().unwrap().push(p);
    }));
    assert!(e.contains("2 primitives"), "{e}");
    let e = read_err(&edited(&glb, |v| {
        v["materials"][0]["pbrMetallicRoughness"]
            .as_object_mut()
            .unwrap()
            .remove("metallicRoughnessTexture");
    }));
    assert!(e.contains("metallicRoughnessTexture"), "{e}");
    let e = read_err(&edited(&glb, |v| {
        v["meshes"][0]["primitives"][0]
            .as_object_mut()
            .unwrap()
            .remove("material");
    }));
    assert!(e.contains("baseColorTexture"), "{e}");
    let e = read_err(&edited(&glb, |v| {
        v["images"][0]["mimeType"] = "image/jpeg".into();
    }));
    assert!(
        e.contains("image/jpeg") && e.contains("baseColorTexture"),
        "{e}"
    );
    let e = read_err(&edited(&glb, |v| {
        v["accessors"][0]["componentType"] = 5123.into();
    }));
    assert!(e.contains("POSITION") && e.contains("f32"), "{e}");
    let e = read_err(&edited(&glb, |v| {
        v["bufferViews"][0]["byteLength"] = 100000.into();
    }));
    assert!(e.contains("POSITION") && e.contains("runs past"), "{e}");

    // Byte edits in the binary chunk: an index out of range, an image that is not a PNG.
    let (js, mut bin) = chunks(&glb);
    let v: serde_json::Value = serde_json::from_slice(&js).unwrap();
    let off = |k: usize| v["bufferViews"][k]["byteOffset"].as_u64().unwrap() as usize;
    let mut b = bin.clone();
    b[off(3) + 2..off(3) + 4].copy_from_slice(&600u16.to_le_bytes());
    let e = read_err(&assemble(&js, &b));
    assert!(
        e.contains("index 1 is 600") && e.contains("24 vertices"),
        "{e}"
    );
    bin[off(5)..off(5) + 4].copy_from_slice(b"GIF8");
    let e = read_err(&assemble(&js, &bin));
    assert!(
        e.contains("metallicRoughnessTexture") && e.contains("not a PNG"),
        "{e}"
    );
}

#[test]
fn corrupt_files_never_panic() {
    let glb = write_glb(&fixture_mesh()).unwrap();
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let (mut ok, mut err) = (0, 0);
    for k in 0..3000 {
        let mut b = glb.clone();
        match k % 3 {
            0 => {
                // Flip a few bytes anywhere (the JSON included).
                for _ in 0..1 + next() % 4 {
                    let i = (next() as usize) % b.len();
                    b[i] ^= 1 << (next() % 8);
                }
            }
            1 => b.truncate((next() as usize) % b.len()),
            _ => {
                // A digit of the JSON replaced: counts, offsets and indices change.
                let (js, bin) = chunks(&glb);
                let mut js = js;
                let digits: Vec<usize> =
                    (0..js.len()).filter(|&i| js[i].is_ascii_digit()).collect();
                let i = digits[(next() as usize) % digits.len()];
                js[i] = b"0123456789"[(next() % 10) as usize];
                b = assemble(&js, &bin);
            }
        }
        match read_glb(&b, "fuzz.glb") {
            Ok(m) => {
                m.validate("fuzz").unwrap();
                ok += 1;
            }
            Err(e) => {
                assert!(e.to_string().contains("fuzz.glb"), "{e}");
                err += 1;
            }
        }
    }
    assert!(err > 1000, "{ok} accepted, {err} rejected");
}
