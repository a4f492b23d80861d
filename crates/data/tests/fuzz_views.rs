//! Hostile G-Objaverse views: thousands of mutations of the PNG, EXR and camera JSON files of a
//! synthetic object (written by `lgaa_data::synth` in the real layout), of a per-object tar, and of
//! the HDR environment give `Err` naming the file or a valid view, never a panic, and never an
//! allocation sized by an image header rather than the file.

use lgaa_data::gobjaverse::{view_file, Object, ViewConfig};
use lgaa_data::synth::{encode_object, object_cameras, random_object, ShadeBatch};
use lgaa_shading::LatLong;
use lgaa_tensor::fuzz::{Campaign, LimitAlloc, Rng, ScratchDir, HUGE};
use std::path::Path;

#[global_allocator]
static ALLOC: LimitAlloc = LimitAlloc;

/// The files of views 0 and 1 of one synthetic 16² object in the G-Objaverse layout, as object
/// `0/obj` under `dir`; returns the id. Shaded flat (the readers do not care), which skips the
/// environment prefiltering a full dataset needs.
fn synth(dir: &Path) -> String {
    let (scene, _) = random_object(5);
    let cams = object_cameras(5, 16).unwrap();
    let flat =
        |b: &ShadeBatch| -> lgaa_tensor::Result<Vec<[f32; 3]>> { Ok(vec![[0.5f32; 3]; b.len()]) };
    let id = "0/obj";
    for (rel, bytes) in encode_object(&scene, &cams[..2], 1, &flat).unwrap() {
        let p = dir.join(id).join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, bytes).unwrap();
    }
    id.to_string()
}

const CFG: ViewConfig = ViewConfig {
    resolution: 8,
    mr_srgb: false,
};

/// CRC-32 (IEEE), as PNG chunks carry it.
fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                (c >> 1) ^ 0xEDB8_8320
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// `(offset of the chunk type, data length)` of every PNG chunk that lies within the file.
fn png_chunks(data: &[u8]) -> Vec<(usize, usize)> {
    let mut out = vec![];
    let mut at = 8;
    while let Some(len) = data.get(at..at + 4) {
        let len = u32::from_be_bytes(len.try_into().unwrap()) as usize;
        if at + 12 + len > data.len() {
            break;
        }
        out.push((at + 4, len));
        at += 12 + len;
    }
    out
}

/// Edits a PNG chunk and fixes its CRC, so the decoder (not the checksum) meets the edit: the
/// `IHDR` width or height set huge or zero, or a bit of any chunk's data flipped. For EXR,
/// overwrites a `dataWindow` bound.
// `&mut Vec`: the signature of `fuzz::Structured`, which other edits need to resize.
#[allow(clippy::ptr_arg)]
fn image_header_edit(rng: &mut Rng, data: &mut Vec<u8>) -> Option<String> {
    if data.starts_with(b"\x89PNG") {
        let chunks = png_chunks(data);
        if chunks.is_empty() {
            return None;
        }
        let (t, len) = *rng.pick(&chunks);
        let what = if &data[t..t + 4] == b"IHDR" && rng.below(2) == 0 {
            let field = t + 4 + 4 * rng.below(2);
            let v = *rng.pick(HUGE) as u32;
            data[field..field + 4].copy_from_slice(&v.to_be_bytes());
            format!("IHDR field at byte {field} = {v} (CRC fixed)")
        } else if len > 0 {
            let at = t + 4 + rng.below(len);
            data[at] ^= 1 << rng.below(8);
            format!(
                "bit flip at byte {at} in chunk {} (CRC fixed)",
                String::from_utf8_lossy(&data[t..t + 4])
            )
        } else {
            return None;
        };
        let crc = crc32(&data[t..t + 4 + len]);
        data[t + 4 + len..t + 8 + len].copy_from_slice(&crc.to_be_bytes());
        return Some(what);
    }
    let at = data.windows(10).position(|w| w == b"dataWindow")?;
    // name\0 "box2i"\0 size(4) then xMin yMin xMax yMax (i32 each)
    let field = at + 11 + 6 + 4 + 4 * rng.below(4);
    let v = *rng.pick(&[i32::MAX, i32::MIN, 1 << 20, -(1 << 20)]);
    data.get_mut(field..field + 4)?
        .copy_from_slice(&v.to_le_bytes());
    Some(format!("EXR dataWindow field at byte {field} = {v}"))
}

#[test]
fn png_chunk_crc_matches_the_encoder() {
    // Every chunk the png encoder wrote verifies with this CRC, so edits that fix it are valid.
    let dir = ScratchDir::new("fuzz-crc");
    let id = synth(dir.path());
    let png = std::fs::read(dir.path().join(&id).join(view_file(0, ".png"))).unwrap();
    let chunks = png_chunks(&png);
    assert!(chunks.len() >= 3);
    for (t, len) in chunks {
        let want = u32::from_be_bytes(png[t + 4 + len..t + 8 + len].try_into().unwrap());
        assert_eq!(crc32(&png[t..t + 4 + len]), want);
    }
}

/// Mutates one view file in place and reads the view back.
fn view_campaign(suffix: &str, format: &'static str, cases: usize, min_rejected: f64) {
    let dir = ScratchDir::new(&format!("fuzz-{}", suffix.replace('.', "")));
    let id = synth(dir.path());
    let obj_dir = dir.path().join(&id);
    let views = [0usize, 1];
    let seeds: Vec<Vec<u8>> = views
        .iter()
        .map(|&v| std::fs::read(obj_dir.join(view_file(v, suffix))).unwrap())
        .collect();
    let obj = Object::open(dir.path(), &id, &views).unwrap();
    let mut c = Campaign::new(format, seeds.clone());
    c.cases = cases;
    c.focus = 64;
    c.structured = vec![&image_header_edit];
    let mut case = 0;
    let r = c.run(min_rejected, |bytes| {
        // The campaign cycles through the seeds: case k mutates the file of views[k % 2].
        let k = case % views.len();
        let v = views[k];
        case += 1;
        let path = obj_dir.join(view_file(v, suffix));
        std::fs::write(&path, bytes).unwrap();
        let r = obj.read_view(v, &CFG);
        std::fs::write(&path, &seeds[k]).unwrap();
        match r {
            Ok(view) => {
                assert!(
                    view.rgb.data.iter().all(|x| x.is_finite()),
                    "non-finite RGB"
                );
                true
            }
            Err(e) => {
                let e = e.to_string();
                assert!(e.contains(&view_file(v, suffix)), "{e}");
                false
            }
        }
    });
    eprintln!("{format}: {r:?}");
}

#[test]
fn mutated_view_pngs_are_rejected_without_panics() {
    view_campaign(".png", "view png", 3000, 0.5);
}

#[test]
fn mutated_view_exrs_are_rejected_without_panics() {
    view_campaign("_nd.exr", "view exr", 3000, 0.2);
}

#[test]
fn mutated_camera_jsons_are_rejected_without_panics() {
    view_campaign(".json", "camera json", 3000, 0.5);
}

#[test]
fn mutated_object_tars_are_rejected_without_panics() {
    let dir = ScratchDir::new("fuzz-tar");
    let id = synth(dir.path());
    let obj_dir = dir.path().join(&id);
    // A tar of two views only (the reader keys entries from `campos_512_v4/` on).
    let mut b = tar::Builder::new(Vec::new());
    for v in [0usize, 1] {
        for s in [".json", ".png", "_albedo.png", "_mr.png", "_nd.exr"] {
            let rel = view_file(v, s);
            b.append_path_with_name(obj_dir.join(&rel), format!("obj/{rel}"))
                .unwrap();
        }
    }
    let seed = b.into_inner().unwrap();
    let root = dir.path().join("tars");
    let tar_path = root.join("0/obj.tar");
    std::fs::create_dir_all(tar_path.parent().unwrap()).unwrap();
    let mut c = Campaign::new("object tar", vec![seed]);
    c.cases = 2000;
    c.focus = 512;
    let r = c.run(0.3, |bytes| {
        std::fs::write(&tar_path, bytes).unwrap();
        let shown = tar_path.display().to_string();
        let r = Object::open(&root, "0/obj", &[1]).and_then(|o| o.read_view(1, &CFG));
        if let Err(e) = &r {
            assert!(e.to_string().contains(&shown), "{e}");
        }
        r.is_ok()
    });
    eprintln!("object tar: {r:?}");
}

#[test]
fn mutated_environment_maps_are_rejected_without_panics() {
    let dir = ScratchDir::new("fuzz-env");
    let env = dir.path().join("env.exr");
    let ll = lgaa_data::synth::default_environment(16).unwrap();
    lgaa_data::synth::write_environment(&env, &ll).unwrap();
    // The same radiance as Radiance .hdr, through the image crate's encoder.
    let px: Vec<f32> = ll.data.iter().map(|&x| x as f32).collect();
    let img = image::Rgb32FImage::from_raw(ll.width as u32, ll.height as u32, px).unwrap();
    let mut hdr = std::io::Cursor::new(Vec::new());
    img.write_to(&mut hdr, image::ImageFormat::Hdr).unwrap();
    let seeds = vec![std::fs::read(&env).unwrap(), hdr.into_inner()];
    let mut c = Campaign::new("environment map", seeds);
    c.cases = 2000;
    c.focus = 128;
    c.structured = vec![&image_header_edit];
    let r = c.run(0.2, |bytes| {
        std::fs::write(&env, bytes).unwrap();
        let r = LatLong::load(&env);
        if let Err(e) = &r {
            assert!(e.to_string().contains("env.exr"), "{e}");
        }
        r.is_ok()
    });
    eprintln!("environment map: {r:?}");
}
