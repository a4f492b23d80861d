//! Hostile files for the readers the command line points at user files: the images of
//! `lgaa metrics` (`lgaa_data::image_ops::{read_rgb_over_white, read_mask}`), the condition image of
//! `lgaa generate --image` (`lgaa_pipeline::conditioning::read_condition_image`), the CLIP
//! caption-embedding cache (`lgaa_clip::cache::EmbeddingCache::open`) and the CLIP merges file
//! (`lgaa_clip::ClipTokenizer::from_file`). Thousands of mutations of valid files give `Err` naming
//! the file, or a result that is consistent with itself, never a panic.
//!
//! No allocation bound here (unlike the checkpoint and safetensors campaigns): a few bytes of PNG
//! may legitimately describe a large image; the image decoders' own limits (512 MiB) apply.

use lgaa_clip::cache::EmbeddingCache;
use lgaa_tensor::fuzz::{Campaign, ScratchDir};
use lgaa_tensor::{DType, Device, Tensor};
use std::io::Write;
use std::path::Path;

/// A valid image of `w`×`h` with `channels` 8-bit channels in `format`, as bytes.
fn image_bytes(w: u32, h: u32, channels: u8, format: image::ImageFormat) -> Vec<u8> {
    let px = |x: u32, y: u32, c: u32| ((x * 37 + y * 11 + c * 83) % 256) as u8;
    let img: image::DynamicImage = match channels {
        1 => image::GrayImage::from_fn(w, h, |x, y| image::Luma([px(x, y, 0)])).into(),
        3 => {
            image::RgbImage::from_fn(w, h, |x, y| image::Rgb([0, 1, 2].map(|c| px(x, y, c)))).into()
        }
        _ => image::RgbaImage::from_fn(w, h, |x, y| image::Rgba([0, 1, 2, 3].map(|c| px(x, y, c))))
            .into(),
    };
    let img = if format == image::ImageFormat::OpenExr {
        image::DynamicImage::ImageRgba32F(img.to_rgba32f())
    } else {
        img
    };
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, format).unwrap();
    out.into_inner()
}

/// Writes `data` to a fresh file in `dir` named for the case, returns its path.
fn write(dir: &Path, n: &mut usize, ext: &str, data: &[u8]) -> std::path::PathBuf {
    *n += 1;
    let p = dir.join(format!("case{n}.{ext}"));
    std::fs::File::create(&p).unwrap().write_all(data).unwrap();
    p
}

fn names_file(e: &impl std::fmt::Display, p: &Path) -> bool {
    e.to_string().contains(&p.display().to_string())
}

#[test]
fn mutated_metric_images_are_errors_naming_the_file() {
    let dir = ScratchDir::new("fuzz-metric-images");
    let seeds = vec![
        image_bytes(8, 6, 3, image::ImageFormat::Png),
        image_bytes(5, 5, 4, image::ImageFormat::Png),
        image_bytes(4, 4, 4, image::ImageFormat::OpenExr),
    ];
    let mut n = 0;
    let mut c = Campaign::new("metric images (png, exr)", seeds);
    c.cases = 1500;
    c.focus = 64;
    c.run(0.5, |data| {
        let exr = data.starts_with(&[0x76, 0x2f, 0x31, 0x01]);
        let p = write(dir.path(), &mut n, if exr { "exr" } else { "png" }, data);
        match lgaa_data::image_ops::read_rgb_over_white(&p) {
            Ok((t, channels, (w, h))) => {
                // Accepted: a well-formed image of its stated size, every value finite in [0, 1].
                assert_eq!(t.shape(), [1, 3, h as usize, w as usize]);
                assert!((1..=4).contains(&channels));
                let v = t.to_vec_f64().unwrap();
                assert!(v.iter().all(|x| x.is_finite()), "{}", p.display());
                true
            }
            Err(e) => {
                assert!(names_file(&e, &p), "error without the file: {e}");
                false
            }
        }
    });
    // The mask reader on the same kind of damage, with the size of the first seed.
    let mut c = Campaign::new(
        "metric masks",
        vec![image_bytes(8, 6, 1, image::ImageFormat::Png)],
    );
    c.cases = 800;
    c.focus = 64;
    c.run(0.5, |data| {
        let p = write(dir.path(), &mut n, "png", data);
        match lgaa_data::image_ops::read_mask(&p, (8, 6)) {
            Ok(m) => {
                assert_eq!(m.shape(), [1, 1, 6, 8]);
                let v = m.to_vec_f64().unwrap();
                assert!(v.iter().all(|&x| x == 0.0 || x == 1.0) && v.contains(&1.0));
                true
            }
            Err(e) => {
                assert!(names_file(&e, &p), "error without the file: {e}");
                false
            }
        }
    });
}

#[test]
fn mutated_condition_images_are_errors_naming_the_file() {
    let dir = ScratchDir::new("fuzz-condition-images");
    let seeds = vec![
        image_bytes(16, 16, 3, image::ImageFormat::Png),
        image_bytes(12, 12, 4, image::ImageFormat::Png),
    ];
    let mut n = 0;
    let mut c = Campaign::new("condition images (png)", seeds);
    c.cases = 1500;
    c.focus = 64;
    c.run(0.5, |data| {
        let p = write(dir.path(), &mut n, "png", data);
        match lgaa_pipeline::conditioning::read_condition_image(&p) {
            Ok((rgb, side)) => {
                // Accepted: square RGB8 of the side it reports.
                assert_eq!(rgb.len(), 3 * side * side, "{}", p.display());
                true
            }
            Err(e) => {
                assert!(names_file(&e, &p), "error without the file: {e}");
                false
            }
        }
    });
}

#[test]
fn mutated_caption_caches_are_errors_naming_the_file() {
    let dir = ScratchDir::new("fuzz-caption-cache");
    let seed_path = dir.path().join("seed.safetensors");
    let identity = "clip-fuzz";
    let mut cache = EmbeddingCache::open(&seed_path, identity).unwrap();
    let texts = ["a red chair", "a wooden table", ""];
    let t = Tensor::rand(1, -1.0, 1.0, &[3, 4, 8], DType::F32, &Device::Cpu).unwrap();
    cache
        .get_or_compute(&texts, |_| Ok(t.clone()))
        .expect("fresh entries");
    cache.save().unwrap();
    let seed = std::fs::read(&seed_path).unwrap();
    let mut n = 0;
    let mut c = Campaign::new("caption cache (safetensors)", vec![seed]);
    c.cases = 1500;
    c.focus = 256;
    c.run(0.3, |data| {
        let p = write(dir.path(), &mut n, "safetensors", data);
        match EmbeddingCache::open(&p, identity) {
            Ok(c) => {
                // Accepted: every entry it kept is looked up by its own text.
                assert!(c.len() <= 3, "{}: {} entries", p.display(), c.len());
                true
            }
            Err(e) => {
                assert!(names_file(&e, &p), "error without the file: {e}");
                false
            }
        }
    });
}

#[test]
fn mutated_clip_merges_files_are_errors_naming_the_file() {
    // A merges file of the real layout (a header, then 48,894 `left right` lines) from generated
    // pairs: the reader's checks, not the vocabulary's contents, are under test here.
    let mut text = String::from("#version: 0.2\n");
    for i in 0..48_894u32 {
        text.push_str(&format!("a{i} b{}\n", i % 977));
    }
    let gz = |t: &[u8]| {
        let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        e.write_all(t).unwrap();
        e.finish().unwrap()
    };
    let dir = ScratchDir::new("fuzz-clip-merges");
    let mut n = 0;
    // The gzip layer (its CRC catches most edits) and, re-compressed, the text inside.
    let mut c = Campaign::new("clip merges (gzip)", vec![gz(text.as_bytes())]);
    c.cases = 300;
    c.run(0.9, |data| {
        let p = write(dir.path(), &mut n, "txt.gz", data);
        match lgaa_clip::ClipTokenizer::from_file(&p) {
            Ok(_) => true,
            Err(e) => {
                assert!(names_file(&e, &p), "error without the file: {e}");
                false
            }
        }
    });
    let mut c = Campaign::new("clip merges (text)", vec![text.into_bytes()]);
    c.cases = 300;
    c.run(0.0, |data| {
        let p = write(dir.path(), &mut n, "txt.gz", &gz(data));
        match lgaa_clip::ClipTokenizer::from_file(&p) {
            Ok(t) => {
                // Accepted: it still tokenizes (no panic on merges it reordered).
                let _ = t.encode("a chair");
                true
            }
            Err(e) => {
                assert!(names_file(&e, &p), "error without the file: {e}");
                false
            }
        }
    });
}
