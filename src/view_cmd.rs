//! `lgaa view DIR`: writes `DIR/index.html`, a page that shows the textured mesh `DIR/mesh.glb`
//! (or `--glb FILE`) in three.js with an orbit camera under image-based lighting (three.js's
//! `RoomEnvironment`, or `--env FILE.hdr`), next to the splat turntable (`DIR/turntable/` or
//! `DIR/../turntable/`, as `lgaa generate --mesh` lays them out) as a slider that can also move the
//! mesh view to each frame's camera.
//!
//! The page opens from disk with no server. Browsers refuse module scripts and `fetch()` from
//! `file://`, so everything the page runs is inside it: the GLB (and HDR) as base64, and three.js
//! itself as an import map whose entries are `data:text/javascript;base64,…` modules. A data: URL
//! cannot be the base of a relative import, so the relative specifiers inside three.js
//! (`./three.core.js`, `../utils/BufferGeometryUtils.js`) are rewritten to bare `three/…` names
//! that the map resolves; the module graph is followed from the entry points, so exactly the
//! files they import are inlined. The turntable images stay files, linked relatively (an `<img>`
//! may load `file://` images), which keeps the page the size of the mesh.
//!
//! three.js is an npm package (`tests/js/package.json` pins the version the tests run) found at run
//! time in `$LGAA_THREE`, `$LGAA_NODE_MODULES/three`, `~/.cache/lgaa/node/node_modules/three`
//! or, in a checkout, `tests/js/node_modules/three`.
//!
//! For tests the page exposes `window.lgaaViewer` (`ready`, `mesh`, `material`, `renderer`,
//! `camera`, `setCamera`, `setSize`, `snapshot`, `setUnlit`): `tests/viewer_cli.rs` renders it in
//! headless Chromium at a G-Objaverse camera and compares with `lgaa render-mesh`.

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};

/// The three.js version the page is written for and tested with (`tests/js/package.json`).
pub const THREE_VERSION: &str = "0.187.0";

/// The one-line install that puts three.js where `lgaa view` looks.
pub const THREE_INSTALL: &str = "npm install --prefix ~/.cache/lgaa/node three@0.187.0";

const PAGE: &str = include_str!("view_page.html");

/// The modules the page imports (bare specifier, path in the three package); what they import in
/// turn is found by following their `import` statements.
const ENTRIES: [(&str, &str); 5] = [
    ("three", "build/three.module.js"),
    (
        "three/addons/loaders/GLTFLoader.js",
        "examples/jsm/loaders/GLTFLoader.js",
    ),
    (
        "three/addons/controls/OrbitControls.js",
        "examples/jsm/controls/OrbitControls.js",
    ),
    (
        "three/addons/environments/RoomEnvironment.js",
        "examples/jsm/environments/RoomEnvironment.js",
    ),
    (
        "three/addons/loaders/HDRLoader.js",
        "examples/jsm/loaders/HDRLoader.js",
    ),
];

/// `lgaa view`'s options.
#[derive(clap::Args, Debug)]
pub struct ViewArgs {
    /// The folder to write index.html into (holding mesh.glb, e.g. `lgaa mesh --out DIR` or
    /// `lgaa generate --mesh`'s OUT/mesh)
    #[arg(value_name = "DIR")]
    pub dir: PathBuf,
    /// The mesh to show instead of DIR/mesh.glb (embedded in the page)
    #[arg(long, value_name = "FILE.glb")]
    pub glb: Option<PathBuf>,
    /// Light the mesh with this lat-long Radiance HDR (embedded) instead of three.js's
    /// RoomEnvironment
    #[arg(long, value_name = "FILE.hdr")]
    pub env: Option<PathBuf>,
}

pub fn main(a: ViewArgs) -> Result<(), String> {
    let glb = a.glb.clone().unwrap_or_else(|| a.dir.join("mesh.glb"));
    let out = write_viewer(&a.dir, &glb, a.env.as_deref())?;
    tracing::info!(
        "wrote {} (open it in a browser: file://{})",
        out.display(),
        std::fs::canonicalize(&out).unwrap_or(out.clone()).display()
    );
    Ok(())
}

/// Writes `dir/index.html` showing `glb` (lit by `env` if given) and returns its path.
pub fn write_viewer(dir: &Path, glb: &Path, env: Option<&Path>) -> Result<PathBuf, String> {
    if !dir.is_dir() {
        return Err(format!("{}: not a folder", dir.display()));
    }
    let glb_bytes = read_glb(glb)?;
    let env_bytes = env.map(read_hdr).transpose()?;
    let three = find_three()?;
    let import_map = import_map(&three)?;
    let turntable = turntable_frames(dir);
    let name = |p: &Path| {
        p.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| p.display().to_string())
    };
    let data = serde_json::json!({
        "glb_name": name(glb),
        "glb": base64(&glb_bytes),
        "env_name": env.map(name),
        "env": env_bytes.as_deref().map(base64),
        "turntable": turntable,
    });
    let title = html_escape(&format!("{}/{}", dir.display(), name(glb)));
    let html = PAGE
        .replace("@@TITLE@@", &title)
        .replace("@@IMPORTMAP@@", &script_json(&import_map))
        .replace("@@DATA@@", &script_json(&data));
    let out = dir.join("index.html");
    lgaa_mesh::write_atomic(&out, html.as_bytes()).map_err(|e| e.to_string())?;
    Ok(out)
}

/// The three.js package folder: `$LGAA_THREE` if set (an error if it is not one), else the first
/// of the usual places that holds it.
pub fn find_three() -> Result<PathBuf, String> {
    let looks_right = |d: &Path| d.join("package.json").is_file() && d.join(ENTRIES[0].1).is_file();
    if let Some(d) = std::env::var_os("LGAA_THREE") {
        let d = PathBuf::from(d);
        if !looks_right(&d) {
            return Err(format!(
                "$LGAA_THREE={}: not a three.js package folder (no package.json and {}); \
                 point it at a node_modules/three, or unset it and run `{THREE_INSTALL}`",
                d.display(),
                ENTRIES[0].1
            ));
        }
        return Ok(d);
    }
    let mut places = vec![];
    if let Some(m) = std::env::var_os("LGAA_NODE_MODULES") {
        places.push(PathBuf::from(m).join("three"));
    }
    if let Some(h) = std::env::var_os("HOME") {
        places.push(PathBuf::from(h).join(".cache/lgaa/node/node_modules/three"));
    }
    // The checkout this binary was built from, when it is still there.
    places.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/js/node_modules/three"));
    if let Some(d) = places.iter().find(|d| looks_right(d)) {
        if let Some(v) = package_version(d) {
            if v != THREE_VERSION {
                tracing::warn!(
                    "{}: three.js {v}; the page is tested with {THREE_VERSION}",
                    d.display()
                );
            }
        }
        return Ok(d.clone());
    }
    let shown: Vec<String> = places.iter().map(|p| p.display().to_string()).collect();
    Err(format!(
        "three.js not found: looked in $LGAA_THREE (unset), {}; install it with `{THREE_INSTALL}` \
         (or set LGAA_THREE to a node_modules/three folder)",
        shown.join(", ")
    ))
}

fn package_version(dir: &Path) -> Option<String> {
    let text = std::fs::read_to_string(dir.join("package.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v.get("version")?.as_str().map(str::to_owned)
}

/// The GLB's bytes, after checking its 12-byte header (magic, version 2, length), so a wrong file
/// is reported here rather than as a blank page.
fn read_glb(path: &Path) -> Result<Vec<u8>, String> {
    let bytes = std::fs::read(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            format!(
                "{}: no such file (give the mesh with --glb, or write one with `lgaa mesh`)",
                path.display()
            )
        } else {
            format!("reading {}: {e}", path.display())
        }
    })?;
    let u32_at =
        |i: usize| u32::from_le_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
    if bytes.len() < 12 || &bytes[..4] != b"glTF" {
        return Err(format!(
            "{}: not a GLB (binary glTF starts with `glTF`)",
            path.display()
        ));
    }
    if u32_at(4) != 2 {
        return Err(format!(
            "{}: glTF container version {}, expected 2",
            path.display(),
            u32_at(4)
        ));
    }
    if u32_at(8) as usize != bytes.len() {
        return Err(format!(
            "{}: the header gives {} bytes, the file has {} (truncated?)",
            path.display(),
            u32_at(8),
            bytes.len()
        ));
    }
    Ok(bytes)
}

fn read_hdr(path: &Path) -> Result<Vec<u8>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("reading {}: {e}", path.display()))?;
    if !(bytes.starts_with(b"#?RADIANCE") || bytes.starts_with(b"#?RGBE")) {
        return Err(format!(
            "{}: not a Radiance .hdr (the viewer reads lat-long .hdr only; convert an .exr first)",
            path.display()
        ));
    }
    Ok(bytes)
}

/// The import map: every module the entry points reach, as a base64 data: URL.
fn import_map(three: &Path) -> Result<serde_json::Value, String> {
    let mut imports = BTreeMap::new();
    let mut queue: VecDeque<(String, String)> = ENTRIES
        .iter()
        .map(|(s, p)| (s.to_string(), p.to_string()))
        .collect();
    let mut seen: std::collections::HashSet<String> = queue.iter().map(|e| e.1.clone()).collect();
    while let Some((specifier, rel)) = queue.pop_front() {
        let file = three.join(&rel);
        let text = std::fs::read_to_string(&file)
            .map_err(|e| format!("reading {} (three.js): {e}", file.display()))?;
        let (text, deps) = rewrite_imports(&text, &rel);
        for (s, p) in deps {
            if seen.insert(p.clone()) {
                queue.push_back((s, p));
            }
        }
        imports.insert(
            specifier,
            format!("data:text/javascript;base64,{}", base64(text.as_bytes())),
        );
    }
    Ok(serde_json::json!({ "imports": imports }))
}

/// The bare specifier for a file of the three package: `three/addons/…` for examples/jsm (the name
/// three.js's docs use), `three/…` for the rest.
fn bare(rel: &str) -> String {
    match rel.strip_prefix("examples/jsm/") {
        Some(rest) => format!("three/addons/{rest}"),
        None => format!("three/{rel}"),
    }
}

/// `text` (the module at `rel` in the package) with its relative import specifiers made bare, and
/// the (specifier, path) of each module it imports that way. Only statements count: lines starting
/// with `import`, `export` or `}` (the end of a multi-line import list), not comments.
fn rewrite_imports(text: &str, rel: &str) -> (String, Vec<(String, String)>) {
    let base = Path::new(rel).parent().unwrap_or(Path::new(""));
    let mut deps = vec![];
    let mut out = String::with_capacity(text.len());
    for line in text.split_inclusive('\n') {
        let t = line.trim_start();
        let statement = t.starts_with("import") || t.starts_with("export") || t.starts_with('}');
        let mut line = line.to_string();
        if statement {
            for q in ['\'', '"'] {
                for lead in [format!("from {q}"), format!("import {q}")] {
                    let Some(at) = line.find(&lead) else { continue };
                    let start = at + lead.len();
                    let Some(len) = line[start..].find(q) else {
                        continue;
                    };
                    let spec = &line[start..start + len];
                    if !(spec.starts_with("./") || spec.starts_with("../")) {
                        continue;
                    }
                    let path = normalise(&base.join(spec));
                    let name = bare(&path);
                    line.replace_range(start..start + len, &name);
                    deps.push((name, path));
                }
            }
        }
        out.push_str(&line);
    }
    (out, deps)
}

/// `a/b/../c/./d` → `a/c/d` (package-relative, `/`-separated).
fn normalise(p: &Path) -> String {
    let mut parts: Vec<String> = vec![];
    for c in p.components() {
        match c {
            std::path::Component::ParentDir => {
                parts.pop();
            }
            std::path::Component::Normal(s) => parts.push(s.to_string_lossy().into_owned()),
            _ => {}
        }
    }
    parts.join("/")
}

/// The turntable frames next to `dir`: `NNN_colour.png` in `dir/turntable` or `dir/../turntable`
/// (the first that has any), as page-relative links with the frame's camera (`NNN.json`) when it
/// reads as a G-Objaverse view.
fn turntable_frames(dir: &Path) -> Vec<serde_json::Value> {
    for rel in ["turntable", "../turntable"] {
        let folder = dir.join(rel);
        let Ok(entries) = std::fs::read_dir(&folder) else {
            continue;
        };
        let mut names: Vec<String> = entries
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| {
                n.strip_suffix("_colour.png")
                    .is_some_and(|k| !k.is_empty() && k.bytes().all(|b| b.is_ascii_digit()))
            })
            .collect();
        if names.is_empty() {
            continue;
        }
        names.sort();
        let frames: Vec<serde_json::Value> = names
            .iter()
            .map(|n| {
                let stem = n.trim_end_matches("_colour.png");
                let cam_file = folder.join(format!("{stem}.json"));
                let camera = std::fs::read_to_string(&cam_file)
                    .ok()
                    .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
                    .filter(|v| lgaa_render::Camera::from_gobjaverse_value(v, 8, 8).is_ok());
                if camera.is_none() {
                    tracing::warn!(
                        "{}: no readable camera; frame {stem} is shown without moving the mesh view",
                        cam_file.display()
                    );
                }
                serde_json::json!({ "src": format!("{rel}/{n}"), "camera": camera })
            })
            .collect();
        tracing::info!(
            "turntable: {} frames from {}",
            frames.len(),
            folder.display()
        );
        return frames;
    }
    vec![]
}

/// JSON safe inside a `<script>` element: `<` only occurs in strings, where `\u003c` means the
/// same, so no `</script>` can end the element early.
fn script_json(v: &serde_json::Value) -> String {
    v.to_string().replace('<', "\\u003c")
}

fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// Standard base64 with padding (RFC 4648 §4), what `atob` and data: URLs read.
fn base64(bytes: &[u8]) -> String {
    const ABC: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            chunk.get(1).copied().unwrap_or(0),
            chunk.get(2).copied().unwrap_or(0),
        ];
        let n = (b[0] as u32) << 16 | (b[1] as u32) << 8 | b[2] as u32;
        for k in 0..4 {
            if k <= chunk.len() {
                out.push(ABC[(n >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc4648_vectors() {
        // RFC 4648 §10.
        for (i, o) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(i.as_bytes()), o, "{i:?}");
        }
        assert_eq!(base64(&[0xfb, 0xff]), "+/8=");
    }

    #[test]
    fn relative_imports_become_bare_and_comments_stay() {
        let src = "import {\n\tA\n} from 'three';\nimport { t } from '../utils/BufferGeometryUtils.js';\n\
                   // loaded from '../textures/texture.png'\nexport { B } from \"./three.core.js\";\n";
        let (out, deps) = rewrite_imports(src, "examples/jsm/loaders/GLTFLoader.js");
        assert!(
            out.contains("from 'three/addons/utils/BufferGeometryUtils.js'"),
            "{out}"
        );
        assert!(out.contains("from '../textures/texture.png'"), "{out}");
        assert!(
            out.contains("from \"three/addons/loaders/three.core.js\""),
            "{out}"
        );
        assert_eq!(deps[0].1, "examples/jsm/utils/BufferGeometryUtils.js");
        let (out, deps) = rewrite_imports(
            "import { X } from './three.core.js';\n",
            "build/three.module.js",
        );
        assert_eq!(out, "import { X } from 'three/build/three.core.js';\n");
        assert_eq!(
            deps,
            vec![(
                "three/build/three.core.js".into(),
                "build/three.core.js".into()
            )]
        );
    }
}
