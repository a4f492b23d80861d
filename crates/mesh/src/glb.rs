//! The textured mesh as a binary glTF 2.0 file (`.glb`), the asset the texture half hands out.
//!
//! Written ([`write_glb`]): one scene with one node, one mesh and one `TRIANGLES` primitive with
//! `POSITION` (`VEC3` f32, with `min`/`max`), `NORMAL` (`VEC3` f32, renormalised in f32 so the
//! Khronos validator's unit-length check holds), `TEXCOORD_0` (`VEC2` f32) and indices (`u16`
//! when every index fits below 65535 — the value 65535 is `u16` primitive restart, which glTF
//! forbids in index data — else `u32`). One material: `pbrMetallicRoughness` with
//! `baseColorTexture` = the albedo and `metallicRoughnessTexture` = `mr`, both PNGs embedded in
//! the binary chunk (`image/png`), factors 1, single-sided; one sampler (`LINEAR` magnification,
//! `LINEAR_MIPMAP_LINEAR` minification, `CLAMP_TO_EDGE`, as [`crate::raster::texture`] samples).
//! Textures must have power-of-two sides (mipmapped sampling in WebGL 1 and older engines needs
//! them).
//!
//! Frame: the project is z-up, glTF is y-up; positions and normals go through
//! `(x, y, z) ↦ (x, z, −y)` (a rotation, so winding and handedness are kept), and back on reading.
//! `uv` needs no change: [`TexturedMesh`] already has glTF's `v = 0` at the top image row.
//!
//! Layout: the binary chunk holds positions, normals, uvs, indices, albedo PNG, mr PNG in that
//! order, each buffer view starting on a 4-byte boundary (zero padding); the JSON chunk is padded
//! with spaces. The output is a function of the mesh alone (compact JSON in a fixed key order,
//! PNG encoding without timestamps), so the same mesh gives the same bytes.
//!
//! Read ([`read_glb`]): the GLB this module writes and those of other tools that have the same
//! shape — one mesh with one triangle primitive, `POSITION`, `NORMAL` and `TEXCOORD_0` as f32,
//! indices of any unsigned type (or none: sequential), both textures as PNG inside the binary
//! chunk, factors 1. Anything else is an error naming the file and the part at fault; byte ranges
//! are checked before any accessor is read, so a corrupt file is an error, never a panic.

use crate::TexturedMesh;
use gltf_json as json;
use image::RgbImage;
use json::validation::{Checked::Valid, USize64};
use lgaa_tensor::{Error, Result};
use std::collections::BTreeMap;
use std::path::Path;

const OP: &str = "write_glb";
const GLB_MAGIC: &[u8; 4] = b"glTF";
const CHUNK_JSON: u32 = 0x4E4F_534A;
const CHUNK_BIN: u32 = 0x004E_4942;

/// z-up world → glTF's y-up.
pub fn to_y_up(p: [f32; 3]) -> [f32; 3] {
    [p[0], p[2], -p[1]]
}

/// glTF's y-up → z-up world (the inverse of [`to_y_up`]).
pub fn from_y_up(p: [f32; 3]) -> [f32; 3] {
    [p[0], -p[2], p[1]]
}

/// Writes `mesh` as GLB to `path` atomically ([`crate::write_atomic`]).
pub fn save_glb(path: impl AsRef<Path>, mesh: &TexturedMesh) -> Result<()> {
    let path = path.as_ref();
    let bytes = write_glb(mesh).map_err(|e| Error::file(path.display(), e.to_string()))?;
    crate::write_atomic(path, &bytes)
}

/// Reads the GLB at `path` ([`read_glb`]).
pub fn load_glb(path: impl AsRef<Path>) -> Result<TexturedMesh> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::Io {
        context: format!("reading {}", path.display()),
        source: e,
    })?;
    read_glb(&bytes, &path.display().to_string())
}

fn png(img: &RgbImage, name: &str) -> Result<Vec<u8>> {
    let (w, h) = img.dimensions();
    if !w.is_power_of_two() || !h.is_power_of_two() {
        return Err(Error::arg(
            OP,
            format!("the {name} texture is {w}×{h}: glTF export needs power-of-two sides"),
        ));
    }
    let mut out = Vec::new();
    image::DynamicImage::ImageRgb8(img.clone())
        .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .map_err(|e| Error::arg(OP, format!("encoding the {name} texture as PNG: {e}")))?;
    Ok(out)
}

fn pad4(buf: &mut Vec<u8>, byte: u8) {
    while buf.len() % 4 != 0 {
        buf.push(byte);
    }
}

/// The binary glTF of `mesh` (see the module doc for the layout). Fails on a mesh that does not
/// pass [`TexturedMesh::validate`] or on textures whose sides are not powers of two.
pub fn write_glb(mesh: &TexturedMesh) -> Result<Vec<u8>> {
    mesh.validate(OP)?;
    let n = mesh.positions.len();
    let albedo_png = png(&mesh.albedo, "albedo")?;
    let mr_png = png(&mesh.mr, "mr (metallic-roughness)")?;
    let positions: Vec<[f32; 3]> = mesh.positions.iter().map(|&p| to_y_up(p)).collect();
    let normals: Vec<[f32; 3]> = mesh
        .normals
        .iter()
        .map(|&v| {
            let v = to_y_up(v);
            let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            v.map(|x| x / l)
        })
        .collect();
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for p in &positions {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }

    // The binary chunk, view by view: (offset, length, target).
    let mut bin: Vec<u8> = Vec::new();
    let mut views: Vec<(usize, usize, Option<json::buffer::Target>)> = Vec::new();
    let mut push_view = |bin: &mut Vec<u8>, bytes: &[u8], target| {
        pad4(bin, 0);
        views.push((bin.len(), bytes.len(), target));
        bin.extend_from_slice(bytes);
    };
    let floats =
        |v: &mut dyn Iterator<Item = f32>| -> Vec<u8> { v.flat_map(|x| x.to_le_bytes()).collect() };
    use json::buffer::Target::{ArrayBuffer, ElementArrayBuffer};
    push_view(
        &mut bin,
        &floats(&mut positions.iter().flatten().copied()),
        Some(ArrayBuffer),
    );
    push_view(
        &mut bin,
        &floats(&mut normals.iter().flatten().copied()),
        Some(ArrayBuffer),
    );
    push_view(
        &mut bin,
        &floats(&mut mesh.uvs.iter().flatten().copied()),
        Some(ArrayBuffer),
    );
    let short = n <= u16::MAX as usize;
    let indices: Vec<u8> = if short {
        mesh.faces
            .iter()
            .flatten()
            .flat_map(|&i| (i as u16).to_le_bytes())
            .collect()
    } else {
        mesh.faces
            .iter()
            .flatten()
            .flat_map(|&i| i.to_le_bytes())
            .collect()
    };
    push_view(&mut bin, &indices, Some(ElementArrayBuffer));
    push_view(&mut bin, &albedo_png, None);
    push_view(&mut bin, &mr_png, None);
    pad4(&mut bin, 0);

    let mut root = json::Root {
        asset: json::Asset {
            version: "2.0".into(),
            generator: Some(format!("lgaa {}", env!("CARGO_PKG_VERSION"))),
            ..Default::default()
        },
        ..Default::default()
    };
    let buffer = root.push(json::Buffer {
        byte_length: USize64(bin.len() as u64),
        name: None,
        uri: None,
        extensions: None,
        extras: Default::default(),
    });
    let view_ids: Vec<json::Index<json::buffer::View>> = views
        .iter()
        .map(|&(offset, length, target)| {
            root.push(json::buffer::View {
                buffer,
                byte_length: USize64(length as u64),
                byte_offset: Some(USize64(offset as u64)),
                byte_stride: None,
                name: None,
                target: target.map(Valid),
                extensions: None,
                extras: Default::default(),
            })
        })
        .collect();
    use json::accessor::{ComponentType, GenericComponentType, Type};
    let accessor = |root: &mut json::Root,
                    view: usize,
                    count: usize,
                    component: ComponentType,
                    type_: Type,
                    bounds: Option<([f32; 3], [f32; 3])>| {
        root.push(json::Accessor {
            buffer_view: Some(view_ids[view]),
            byte_offset: Some(USize64(0)),
            count: USize64(count as u64),
            component_type: Valid(GenericComponentType(component)),
            extensions: None,
            extras: Default::default(),
            type_: Valid(type_),
            min: bounds.map(|(lo, _)| json::Value::from(lo.to_vec())),
            max: bounds.map(|(_, hi)| json::Value::from(hi.to_vec())),
            name: None,
            normalized: false,
            sparse: None,
        })
    };
    let pos = accessor(
        &mut root,
        0,
        n,
        ComponentType::F32,
        Type::Vec3,
        Some((lo, hi)),
    );
    let nrm = accessor(&mut root, 1, n, ComponentType::F32, Type::Vec3, None);
    let uv = accessor(&mut root, 2, n, ComponentType::F32, Type::Vec2, None);
    let idx_type = if short {
        ComponentType::U16
    } else {
        ComponentType::U32
    };
    let idx = accessor(
        &mut root,
        3,
        3 * mesh.faces.len(),
        idx_type,
        Type::Scalar,
        None,
    );
    let sampler = root.push(json::texture::Sampler {
        mag_filter: Some(Valid(json::texture::MagFilter::Linear)),
        min_filter: Some(Valid(json::texture::MinFilter::LinearMipmapLinear)),
        name: None,
        wrap_s: Valid(json::texture::WrappingMode::ClampToEdge),
        wrap_t: Valid(json::texture::WrappingMode::ClampToEdge),
        extensions: None,
        extras: Default::default(),
    });
    let texture = |root: &mut json::Root, view: usize, name: &str| {
        let source = root.push(json::Image {
            buffer_view: Some(view_ids[view]),
            mime_type: Some(json::image::MimeType("image/png".into())),
            name: Some(name.into()),
            uri: None,
            extensions: None,
            extras: Default::default(),
        });
        let tex = root.push(json::Texture {
            name: Some(name.into()),
            sampler: Some(sampler),
            source,
            extensions: None,
            extras: Default::default(),
        });
        json::texture::Info {
            index: tex,
            tex_coord: 0,
            extensions: None,
            extras: Default::default(),
        }
    };
    let base = texture(&mut root, 4, "albedo");
    let mr = texture(&mut root, 5, "metallicRoughness");
    let material = root.push(json::Material {
        alpha_cutoff: None,
        alpha_mode: Valid(json::material::AlphaMode::Opaque),
        double_sided: false,
        name: Some("lgaa".into()),
        pbr_metallic_roughness: json::material::PbrMetallicRoughness {
            base_color_factor: json::material::PbrBaseColorFactor([1.0; 4]),
            base_color_texture: Some(base),
            metallic_factor: json::material::StrengthFactor(1.0),
            roughness_factor: json::material::StrengthFactor(1.0),
            metallic_roughness_texture: Some(mr),
            extensions: None,
            extras: Default::default(),
        },
        normal_texture: None,
        occlusion_texture: None,
        emissive_texture: None,
        emissive_factor: json::material::EmissiveFactor([0.0; 3]),
        extensions: None,
        extras: Default::default(),
    });
    let attributes = BTreeMap::from([
        (Valid(json::mesh::Semantic::Positions), pos),
        (Valid(json::mesh::Semantic::Normals), nrm),
        (Valid(json::mesh::Semantic::TexCoords(0)), uv),
    ]);
    let gmesh = root.push(json::Mesh {
        extensions: None,
        extras: Default::default(),
        name: Some("lgaa".into()),
        primitives: vec![json::mesh::Primitive {
            attributes,
            extensions: None,
            extras: Default::default(),
            indices: Some(idx),
            material: Some(material),
            mode: Valid(json::mesh::Mode::Triangles),
            targets: None,
        }],
        weights: None,
    });
    let node = root.push(json::Node {
        mesh: Some(gmesh),
        name: Some("lgaa".into()),
        ..Default::default()
    });
    let scene = root.push(json::Scene {
        extensions: None,
        extras: Default::default(),
        name: None,
        nodes: vec![node],
    });
    root.scene = Some(scene);

    let mut js = root
        .to_vec()
        .map_err(|e| Error::arg(OP, format!("encoding the glTF JSON: {e}")))?;
    pad4(&mut js, b' ');
    let total = 12 + 8 + js.len() + 8 + bin.len();
    let total = u32::try_from(total)
        .map_err(|_| Error::arg(OP, format!("{total} bytes exceed GLB's 4 GiB limit")))?;
    let mut out = Vec::with_capacity(total as usize);
    out.extend_from_slice(GLB_MAGIC);
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&total.to_le_bytes());
    out.extend_from_slice(&(js.len() as u32).to_le_bytes());
    out.extend_from_slice(&CHUNK_JSON.to_le_bytes());
    out.extend_from_slice(&js);
    out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    out.extend_from_slice(&CHUNK_BIN.to_le_bytes());
    out.extend_from_slice(&bin);
    Ok(out)
}

/// Checks that `accessor` is a dense, in-range array of `count`-independent `type_` f32 items
/// (or, for indices, of an unsigned integer type) before the `gltf` reader walks it: its
/// iterators index slices, so the byte ranges must be known good first.
fn check_accessor(
    what: &str,
    name: &str,
    a: &gltf::Accessor,
    blob_len: usize,
    want: Option<gltf::accessor::Dimensions>,
) -> Result<()> {
    use gltf::accessor::{DataType, Dimensions};
    let bad = |d: String| Error::file(what, format!("{name}: {d}"));
    if a.sparse().is_some() {
        return Err(bad("sparse accessors are not supported".into()));
    }
    let view = a
        .view()
        .ok_or_else(|| bad("the accessor has no buffer view".into()))?;
    if !matches!(view.buffer().source(), gltf::buffer::Source::Bin) {
        return Err(bad(
            "the data is in an external buffer, not the GLB's binary chunk".into(),
        ));
    }
    match want {
        Some(dims) => {
            if a.dimensions() != dims || a.data_type() != DataType::F32 || a.normalized() {
                return Err(bad(format!(
                    "expected {dims:?} of f32, found {:?} of {:?}{}",
                    a.dimensions(),
                    a.data_type(),
                    if a.normalized() { " (normalized)" } else { "" }
                )));
            }
        }
        None => {
            if a.dimensions() != Dimensions::Scalar
                || !matches!(a.data_type(), DataType::U8 | DataType::U16 | DataType::U32)
            {
                return Err(bad(format!(
                    "indices must be scalar unsigned integers, found {:?} of {:?}",
                    a.dimensions(),
                    a.data_type()
                )));
            }
        }
    }
    if a.count() == 0 {
        return Err(bad("the accessor is empty".into()));
    }
    let item = a.size();
    let stride = view.stride().unwrap_or(item);
    if stride < item {
        return Err(bad(format!(
            "byteStride {stride} is smaller than an element ({item} bytes)"
        )));
    }
    let view_end = view.offset().checked_add(view.length());
    if view_end.is_none_or(|e| e > blob_len) {
        return Err(bad(format!(
            "buffer view {} (bytes {}..+{}) runs past the binary chunk ({blob_len} bytes)",
            view.index(),
            view.offset(),
            view.length()
        )));
    }
    let end = (a.count() - 1)
        .checked_mul(stride)
        .and_then(|x| x.checked_add(item))
        .and_then(|x| x.checked_add(a.offset()));
    if end.is_none_or(|e| e > view.length()) {
        return Err(bad(format!(
            "{} elements of {item} bytes from offset {} overrun buffer view {} ({} bytes)",
            a.count(),
            a.offset(),
            view.index(),
            view.length()
        )));
    }
    Ok(())
}

/// The embedded PNG of one material texture (`slot` names it in errors).
fn read_texture(
    root: &json::Root,
    what: &str,
    slot: &str,
    info: Option<gltf::texture::Info>,
    blob: &[u8],
) -> Result<RgbImage> {
    let bad = |d: String| Error::file(what, format!("{slot}: {d}"));
    let info = info.ok_or_else(|| bad("the material has no such texture".into()))?;
    if info.tex_coord() != 0 {
        return Err(bad(format!(
            "uses TEXCOORD_{}, only TEXCOORD_0 is supported",
            info.tex_coord()
        )));
    }
    // The image through the JSON model: `gltf::Image::source` unwraps a missing `mimeType`.
    let index = info.texture().source().index();
    let image = root
        .images
        .get(index)
        .ok_or_else(|| bad(format!("image {index} does not exist")))?;
    let Some(view) = image.buffer_view else {
        let shown: String = image
            .uri
            .as_deref()
            .unwrap_or("")
            .chars()
            .take(40)
            .collect();
        return Err(bad(format!(
            "image {index} is not embedded in the GLB (uri `{shown}`)"
        )));
    };
    match &image.mime_type {
        Some(m) if m.0 == "image/png" => {}
        Some(m) => {
            return Err(bad(format!(
                "image {index} is {}, only image/png is supported",
                m.0
            )))
        }
        None => return Err(bad(format!("image {index} has no mimeType"))),
    }
    let view = root
        .buffer_views
        .get(view.value())
        .ok_or_else(|| bad(format!("image {index}: buffer view does not exist")))?;
    if view.buffer.value() != 0 || root.buffers.first().is_none_or(|b| b.uri.is_some()) {
        return Err(bad(format!(
            "image {index} is in an external buffer, not the GLB's binary chunk"
        )));
    }
    let offset = view.byte_offset.map_or(0, |o| o.0) as usize;
    let bytes = offset
        .checked_add(view.byte_length.0 as usize)
        .and_then(|end| blob.get(offset..end))
        .ok_or_else(|| {
            bad(format!(
                "image {index}: its buffer view runs past the binary chunk ({} bytes)",
                blob.len()
            ))
        })?;
    if !bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        return Err(bad(format!(
            "image {index} is declared image/png but is not a PNG"
        )));
    }
    let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
        .map_err(|e| bad(format!("decoding the PNG: {e}")))?;
    Ok(img.to_rgb8())
}

/// Parses GLB `bytes` (`what` names the file in errors) into a [`TexturedMesh`] in the z-up
/// world (see the module doc for what is accepted).
pub fn read_glb(bytes: &[u8], what: &str) -> Result<TexturedMesh> {
    if !bytes.starts_with(GLB_MAGIC) {
        return Err(Error::file(
            what,
            "not a GLB file (it does not start with the magic `glTF`)",
        ));
    }
    let invalid = |e: gltf::Error| Error::file(what, format!("not a valid GLB: {e}"));
    let raw = gltf::Gltf::from_slice_without_validation(bytes).map_err(invalid)?;
    let blob: &[u8] = raw.blob.as_deref().unwrap_or(&[]);
    let root = raw.document.into_json();
    // `gltf`'s validation looks up each primitive's POSITION accessor without a bounds check.
    for (m, mesh) in root.meshes.iter().enumerate() {
        for (p, prim) in mesh.primitives.iter().enumerate() {
            let pos = prim.attributes.get(&Valid(json::mesh::Semantic::Positions));
            if let Some(i) = pos.filter(|i| i.value() >= root.accessors.len()) {
                return Err(Error::file(
                    what,
                    format!(
                        "mesh {m} primitive {p}: POSITION accessor {} does not exist ({} accessors)",
                        i.value(),
                        root.accessors.len()
                    ),
                ));
            }
        }
    }
    let document = gltf::Document::from_json(root).map_err(invalid)?;
    let meshes: Vec<gltf::Mesh> = document.meshes().collect();
    let mesh = match meshes.as_slice() {
        [m] => m,
        [] => return Err(Error::file(what, "the file has no mesh")),
        _ => {
            return Err(Error::file(
                what,
                format!("the file has {} meshes, expected one", meshes.len()),
            ))
        }
    };
    let prims: Vec<gltf::Primitive> = mesh.primitives().collect();
    let prim = match prims.as_slice() {
        [p] => p,
        _ => {
            return Err(Error::file(
                what,
                format!(
                    "mesh 0 has {} primitives, expected exactly one triangle primitive",
                    prims.len()
                ),
            ))
        }
    };
    if prim.mode() != gltf::mesh::Mode::Triangles {
        return Err(Error::file(
            what,
            format!(
                "primitive 0 has mode {:?}, only TRIANGLES is supported",
                prim.mode()
            ),
        ));
    }
    use gltf::accessor::Dimensions;
    use gltf::Semantic;
    let attr = |sem: Semantic, name: &str, dims: Dimensions| -> Result<gltf::Accessor> {
        let a = prim
            .get(&sem)
            .ok_or_else(|| Error::file(what, format!("primitive 0 has no {name} attribute")))?;
        check_accessor(what, name, &a, blob.len(), Some(dims))?;
        Ok(a)
    };
    let pos = attr(Semantic::Positions, "POSITION", Dimensions::Vec3)?;
    let nrm = attr(Semantic::Normals, "NORMAL", Dimensions::Vec3)?;
    let uv = attr(Semantic::TexCoords(0), "TEXCOORD_0", Dimensions::Vec2)?;
    let n = pos.count();
    if nrm.count() != n || uv.count() != n {
        return Err(Error::file(
            what,
            format!(
                "POSITION has {n} elements but NORMAL {} and TEXCOORD_0 {}",
                nrm.count(),
                uv.count()
            ),
        ));
    }
    if let Some(ix) = prim.indices() {
        check_accessor(what, "indices", &ix, blob.len(), None)?;
    }
    let reader = prim.reader(|b| match b.source() {
        gltf::buffer::Source::Bin => Some(blob),
        gltf::buffer::Source::Uri(_) => None,
    });
    let missing = |name: &str| Error::file(what, format!("{name}: cannot read the accessor"));
    let positions: Vec<[f32; 3]> = reader
        .read_positions()
        .ok_or_else(|| missing("POSITION"))?
        .map(from_y_up)
        .collect();
    let normals: Vec<[f32; 3]> = reader
        .read_normals()
        .ok_or_else(|| missing("NORMAL"))?
        .map(from_y_up)
        .collect();
    let uvs: Vec<[f32; 2]> = reader
        .read_tex_coords(0)
        .ok_or_else(|| missing("TEXCOORD_0"))?
        .into_f32()
        .collect();
    let flat: Vec<u32> = match reader.read_indices() {
        Some(ix) => ix.into_u32().collect(),
        None if prim.indices().is_some() => return Err(missing("indices")),
        None => (0..n as u32).collect(),
    };
    if positions.len() != n || normals.len() != n || uvs.len() != n {
        return Err(Error::file(what, "an attribute accessor is truncated"));
    }
    if flat.len() % 3 != 0 {
        return Err(Error::file(
            what,
            format!("{} indices is not a whole number of triangles", flat.len()),
        ));
    }
    if let Some(k) = flat.iter().position(|&i| i as usize >= n) {
        return Err(Error::file(
            what,
            format!("index {k} is {}, out of range for {n} vertices", flat[k]),
        ));
    }
    let faces: Vec<[u32; 3]> = flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();

    let material = prim.material();
    let pbr = material.pbr_metallic_roughness();
    if pbr.base_color_factor() != [1.0; 4]
        || pbr.metallic_factor() != 1.0
        || pbr.roughness_factor() != 1.0
    {
        return Err(Error::file(
            what,
            format!(
                "material factors baseColorFactor {:?}, metallicFactor {}, roughnessFactor {}: \
                 only 1 (the textures as they are) is supported",
                pbr.base_color_factor(),
                pbr.metallic_factor(),
                pbr.roughness_factor()
            ),
        ));
    }
    let albedo = read_texture(
        document.as_json(),
        what,
        "baseColorTexture",
        pbr.base_color_texture(),
        blob,
    )?;
    let mr = read_texture(
        document.as_json(),
        what,
        "metallicRoughnessTexture",
        pbr.metallic_roughness_texture(),
        blob,
    )?;
    let out = TexturedMesh {
        positions,
        normals,
        uvs,
        faces,
        albedo,
        mr,
    };
    out.validate("read_glb")
        .map_err(|e| Error::file(what, e.to_string()))?;
    Ok(out)
}
