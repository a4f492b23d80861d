//! Reading one G-Objaverse object (docs/facts.md §5): the per-view files under
//! `<root>/<dir_id>/<instance_id>/campos_512_v4/<NNNNN>/`, either as a directory tree or as one tar per
//! object (`<root>/<dir_id>/<instance_id>.tar`) holding the same inner paths.
//!
//! Every view is decoded at its native size, converted to the conventions the rest of LGAA uses, and
//! area-resized to the training resolution:
//! - mask = alpha of `NNNNN.png`;
//! - RGB and albedo are *straight* colours (alpha-weighted area resize, so the background does not
//!   bleed in), 0 where the mask is 0; compositing on a background is the sampler's job;
//! - metallic (`_mr.png` R) and roughness (G) are re-masked: multiplied by the resized alpha, as a
//!   rendered feature map `Σ w·f` with a zero background would be; optionally sRGB-decoded (`x^2.2`);
//! - normals: EXR channels `(R, G, B)` hold the z-up world normal as `(−R, −B, G)`; NaN → 0 and
//!   invalid, renormalised, resized, renormalised again and multiplied by the resized alpha;
//! - depth: EXR `A` is planar camera-z depth; values below `‖origin‖ − 0.867` (the object fits in
//!   `[−0.5, 0.5]³`, whose bounding sphere has radius 0.866) are background or edge blends and are
//!   invalid; depth is the mean of the valid depths in each footprint, with their coverage as mask.
//!
//! Errors name the file (for a tar: `object.tar:inner/path`) and what was wrong with it.

use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use image::{DynamicImage, ImageFormat};
use lgaa_render::camera::Camera;
use lgaa_tensor::{Error, Result};

use crate::image_ops::{resize_area_weighted, Image};

/// Views per object in `campos_512_v4`.
pub const VIEWS_PER_OBJECT: usize = 40;
/// Views 24 and 39 duplicate others (docs/facts.md §5) and are never sampled.
pub const DUPLICATE_VIEWS: [usize; 2] = [24, 39];
/// Depth below `‖origin‖ − INVALID_DEPTH_MARGIN` is invalid (docs/facts.md §5).
pub const INVALID_DEPTH_MARGIN: f64 = 0.867;
/// The folder holding the views inside an object.
pub const CAMPOS_DIR: &str = "campos_512_v4";

/// The files of a view that training reads, by kind (`lgaa data check` counts broken ones by
/// these names) and file-name suffix.
pub const VIEW_FILE_KINDS: [(&str, &str); 5] = [
    ("camera_json", ".json"),
    ("rgba_png", ".png"),
    ("albedo_png", "_albedo.png"),
    ("mr_png", "_mr.png"),
    ("nd_exr", "_nd.exr"),
];

/// Paths of the files of view `v`, relative to the object folder.
pub fn view_file(view: usize, suffix: &str) -> String {
    format!("{CAMPOS_DIR}/{view:05}/{view:05}{suffix}")
}

/// How views are decoded.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewConfig {
    /// Training resolution (square).
    pub resolution: usize,
    /// Treat `_mr.png` as sRGB-encoded and decode it with `x^2.2` (one public loader does, others do
    /// not; docs/facts.md §5).
    pub mr_srgb: bool,
}

impl Default for ViewConfig {
    fn default() -> Self {
        ViewConfig {
            resolution: 256,
            mr_srgb: false,
        }
    }
}

/// One decoded view at the training resolution. All images are `resolution²`.
#[derive(Clone, Debug)]
pub struct View {
    /// Index in `0..40`.
    pub index: usize,
    /// The camera at the training resolution (OpenCV axes, z-up world).
    pub camera: Camera,
    /// RGB (3 channels, values as stored in the PNG, i.e. sRGB-encoded). Straight colour after
    /// reading; composited on the background after [`View::composite`].
    pub rgb: Image,
    /// Coverage mask (1 channel).
    pub alpha: Image,
    /// Albedo (3 channels, as stored). Straight after reading, composited after [`View::composite`].
    pub albedo: Image,
    /// Metallic, multiplied by `alpha`.
    pub metallic: Image,
    /// Roughness, multiplied by `alpha`.
    pub roughness: Image,
    /// Unit world normal (z-up) multiplied by `alpha`; 0 where no valid normal.
    pub normal: Image,
    /// Coverage of valid normals (≤ `alpha`): the weight for a normal loss.
    pub normal_mask: Image,
    /// Planar camera-z depth in world units, 0 where invalid.
    pub depth: Image,
    /// Coverage of valid depths (≤ `alpha`): the weight for a depth loss.
    pub depth_mask: Image,
}

impl View {
    /// Composite RGB and albedo on a background colour: `c·α + bg·(1 − α)`.
    pub fn composite(&mut self, bg: [f32; 3]) {
        for img in [&mut self.rgb, &mut self.albedo] {
            for (px, &a) in img.data.chunks_exact_mut(3).zip(&self.alpha.data) {
                for (v, b) in px.iter_mut().zip(bg) {
                    *v = *v * a + b * (1.0 - a);
                }
            }
        }
    }
}

/// Where an object's files come from.
enum Files {
    Dir(PathBuf),
    /// Inner paths (from `campos_512_v4/` on) → bytes, for the views that were asked for.
    Tar {
        path: PathBuf,
        entries: HashMap<String, Vec<u8>>,
    },
}

/// An opened object: a folder or a tar.
pub struct Object {
    files: Files,
}

/// Where object `id` (`dir_id/instance_id`) lives under `root`: the folder if it exists, else the tar.
pub fn object_path(root: &Path, id: &str) -> Option<PathBuf> {
    let dir = root.join(id);
    if dir.is_dir() {
        return Some(dir);
    }
    let tar = root.join(format!("{id}.tar"));
    tar.is_file().then_some(tar)
}

impl Object {
    /// Opens object `id` under `root`. For a tar, only the files of `views` are kept in memory.
    pub fn open(root: &Path, id: &str, views: &[usize]) -> Result<Object> {
        let path = object_path(root, id).ok_or_else(|| {
            Error::file(
                root.join(id).display(),
                "object not found (neither a folder nor a .tar)",
            )
        })?;
        if path.is_dir() {
            return Ok(Object {
                files: Files::Dir(path),
            });
        }
        let wanted: Vec<String> = views
            .iter()
            .map(|v| format!("{CAMPOS_DIR}/{v:05}/"))
            .collect();
        let io = |e: std::io::Error| Error::file(path.display(), format!("cannot read tar: {e}"));
        let file = std::fs::File::open(&path).map_err(io)?;
        let mut archive = tar::Archive::new(std::io::BufReader::new(file));
        let mut entries = HashMap::new();
        for entry in archive.entries().map_err(io)? {
            let mut entry = entry.map_err(io)?;
            let name = entry.path().map_err(io)?.to_string_lossy().into_owned();
            // Inner paths may or may not start with the instance folder: key them from `campos_512_v4/`.
            let Some(pos) = name.find(&format!("{CAMPOS_DIR}/")) else {
                continue;
            };
            let key = &name[pos..];
            if wanted.iter().any(|w| key.starts_with(w.as_str())) {
                // The entry's declared size is not trusted: the buffer grows with what is read.
                let mut bytes = Vec::new();
                let size = entry.size();
                (&mut entry)
                    .take(size)
                    .read_to_end(&mut bytes)
                    .map_err(|e| {
                        Error::file(
                            format!("{}:{key}", path.display()),
                            format!("truncated tar entry: {e}"),
                        )
                    })?;
                if (bytes.len() as u64) < size {
                    return Err(Error::file(
                        format!("{}:{key}", path.display()),
                        format!("truncated tar entry: {} of {size} bytes", bytes.len()),
                    ));
                }
                entries.insert(key.to_string(), bytes);
            }
        }
        Ok(Object {
            files: Files::Tar { path, entries },
        })
    }

    /// The display name of an inner file (its path, or `tar:inner` for tars).
    pub fn file_name(&self, rel: &str) -> String {
        match &self.files {
            Files::Dir(d) => d.join(rel).display().to_string(),
            Files::Tar { path, .. } => format!("{}:{rel}", path.display()),
        }
    }

    fn read(&self, rel: &str) -> Result<Vec<u8>> {
        match &self.files {
            Files::Dir(d) => {
                let p = d.join(rel);
                std::fs::read(&p).map_err(|e| Error::file(p.display(), format!("cannot read: {e}")))
            }
            Files::Tar { entries, .. } => entries
                .get(rel)
                .cloned()
                .ok_or_else(|| Error::file(self.file_name(rel), "missing from the tar")),
        }
    }

    fn decode(&self, rel: &str, format: ImageFormat) -> Result<DynamicImage> {
        let bytes = self.read(rel)?;
        let mut reader = image::ImageReader::with_format(std::io::Cursor::new(&bytes), format);
        reader.limits(lgaa_shading::envmap::image_limits(bytes.len() as u64));
        reader.decode().map_err(|e| {
            Error::file(
                self.file_name(rel),
                format!("cannot decode {format:?}: {e}"),
            )
        })
    }

    /// Checks view `v` for `lgaa data check`: each file [`Object::read_view`] reads is read and
    /// decoded on its own (so one broken file does not hide the next), then the view as a whole
    /// (sizes that disagree between its files). Returns the kind and error of every problem
    /// ([`VIEW_FILE_KINDS`], or `"view"` for the whole); empty when the view is readable.
    pub fn check_view(&self, v: usize) -> Vec<(&'static str, Error)> {
        let mut bad = vec![];
        for (kind, suffix) in VIEW_FILE_KINDS {
            let rel = view_file(v, suffix);
            let r = match suffix {
                ".json" => self.read(&rel).and_then(|b| {
                    let t = std::str::from_utf8(&b).map_err(|e| {
                        Error::file(self.file_name(&rel), format!("not UTF-8: {e}"))
                    })?;
                    Camera::from_gobjaverse_json(t, 1, 1)
                        .map(|_| ())
                        .map_err(|e| Error::file(self.file_name(&rel), e.to_string()))
                }),
                "_nd.exr" => self.decode(&rel, ImageFormat::OpenExr).and_then(|i| {
                    if i.color().has_alpha() {
                        Ok(())
                    } else {
                        Err(Error::file(
                            self.file_name(&rel),
                            "EXR has no A channel (the depth)",
                        ))
                    }
                }),
                _ => self.decode(&rel, ImageFormat::Png).map(|_| ()),
            };
            if let Err(e) = r {
                bad.push((kind, e));
            }
        }
        if bad.is_empty() {
            let cfg = ViewConfig {
                resolution: 1,
                mr_srgb: false,
            };
            if let Err(e) = self.read_view(v, &cfg) {
                bad.push(("view", e));
            }
        }
        bad
    }

    /// Reads view `v` and converts it to the training resolution (see the module docs).
    pub fn read_view(&self, v: usize, cfg: &ViewConfig) -> Result<View> {
        let res = cfg.resolution;
        if res == 0 {
            return Err(Error::arg(
                "gobjaverse::read_view",
                "resolution must be positive",
            ));
        }
        let json_rel = view_file(v, ".json");
        let json = self.read(&json_rel)?;
        let text = std::str::from_utf8(&json)
            .map_err(|e| Error::file(self.file_name(&json_rel), format!("not UTF-8: {e}")))?;
        let camera = Camera::from_gobjaverse_json(text, res, res)
            .map_err(|e| Error::file(self.file_name(&json_rel), e.to_string()))?;

        let rgba_rel = view_file(v, ".png");
        let rgba = self.decode(&rgba_rel, ImageFormat::Png)?.to_rgba32f();
        let (w, h) = rgba.dimensions();
        let (w, h) = (w as usize, h as usize);
        let same_size = |rel: &str, img: &DynamicImage| -> Result<()> {
            if (img.width() as usize, img.height() as usize) != (w, h) {
                return Err(Error::file(
                    self.file_name(rel),
                    format!(
                        "size {}×{}, expected {w}×{h} as {rgba_rel}",
                        img.width(),
                        img.height()
                    ),
                ));
            }
            Ok(())
        };
        let albedo_rel = view_file(v, "_albedo.png");
        let albedo_img = self.decode(&albedo_rel, ImageFormat::Png)?;
        same_size(&albedo_rel, &albedo_img)?;
        let mr_rel = view_file(v, "_mr.png");
        let mr_img = self.decode(&mr_rel, ImageFormat::Png)?;
        same_size(&mr_rel, &mr_img)?;
        let nd_rel = view_file(v, "_nd.exr");
        let nd_img = self.decode(&nd_rel, ImageFormat::OpenExr)?;
        same_size(&nd_rel, &nd_img)?;
        if !nd_img.color().has_alpha() {
            return Err(Error::file(
                self.file_name(&nd_rel),
                "EXR has no A channel (the depth)",
            ));
        }

        let mut alpha = Image::zeros(w, h, 1);
        let mut rgb = Image::zeros(w, h, 3);
        for (i, px) in rgba.pixels().enumerate() {
            rgb.data[3 * i..3 * i + 3].copy_from_slice(&px.0[..3]);
            alpha.data[i] = px.0[3];
        }
        let albedo_f = albedo_img.to_rgb32f();
        let albedo = Image {
            width: w,
            height: h,
            channels: 3,
            data: albedo_f.into_raw(),
        };
        let mr = mr_img.to_rgb32f();
        let mut metal = Image::zeros(w, h, 1);
        let mut rough = Image::zeros(w, h, 1);
        let decode_mr = |x: f32| if cfg.mr_srgb { x.max(0.0).powf(2.2) } else { x };
        for (i, px) in mr.pixels().enumerate() {
            metal.data[i] = decode_mr(px.0[0]);
            rough.data[i] = decode_mr(px.0[1]);
        }

        let nd = nd_img.to_rgba32f();
        let mut normal = Image::zeros(w, h, 3);
        let mut normal_w = Image::zeros(w, h, 1);
        let mut depth = Image::zeros(w, h, 1);
        let mut depth_w = Image::zeros(w, h, 1);
        let min_depth = (camera.centre().length() - INVALID_DEPTH_MARGIN) as f32;
        for (i, px) in nd.pixels().enumerate() {
            let [r, g, b, a] = px.0;
            // EXR channels → z-up world normal (docs/facts.md §5).
            let nw = [-r, -b, g];
            let len = (nw[0] * nw[0] + nw[1] * nw[1] + nw[2] * nw[2]).sqrt();
            if len.is_finite() && len > 1e-6 && alpha.data[i] > 0.0 {
                for k in 0..3 {
                    normal.data[3 * i + k] = nw[k] / len;
                }
                normal_w.data[i] = alpha.data[i];
            }
            if a.is_finite() && a >= min_depth && alpha.data[i] > 0.0 {
                depth.data[i] = a;
                depth_w.data[i] = alpha.data[i];
            }
        }

        // Resize: straight quantities weighted by coverage, then re-masked by the resized alpha.
        let (rgb, alpha_r) = resize_area_weighted(&rgb, &alpha, res, res);
        let (albedo, _) = resize_area_weighted(&albedo, &alpha, res, res);
        let (mut metallic, _) = resize_area_weighted(&metal, &alpha, res, res);
        let (mut roughness, _) = resize_area_weighted(&rough, &alpha, res, res);
        metallic.mul_mask(&alpha_r);
        roughness.mul_mask(&alpha_r);
        let (mut normal, normal_mask) = resize_area_weighted(&normal, &normal_w, res, res);
        for (px, &a) in normal.data.chunks_exact_mut(3).zip(&alpha_r.data) {
            let len = (px[0] * px[0] + px[1] * px[1] + px[2] * px[2]).sqrt();
            let s = if len > 1e-6 { a / len } else { 0.0 };
            px.iter_mut().for_each(|x| *x *= s);
        }
        let (depth, depth_mask) = resize_area_weighted(&depth, &depth_w, res, res);
        Ok(View {
            index: v,
            camera,
            rgb,
            alpha: alpha_r,
            albedo,
            metallic,
            roughness,
            normal,
            normal_mask,
            depth,
            depth_mask,
        })
    }
}
