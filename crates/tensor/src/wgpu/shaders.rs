//! The WGSL kernel families in `shaders/`, one file each. WGSL has no `#include`, so every family is
//! compiled with `shaders/common.wgsl` (index arithmetic, accurate math) prepended; the naga test
//! below validates every file in the folder the same way, so a shader bug fails `cargo test` without
//! a GPU.

/// A kernel family: a WGSL file of `shaders/` with one or more entry points.
pub(crate) struct Shader {
    pub name: &'static str,
    body: &'static str,
}

const COMMON: &str = include_str!("../../../../shaders/common.wgsl");

macro_rules! shader {
    ($id:ident, $file:literal) => {
        pub(crate) const $id: Shader = Shader {
            name: $file,
            body: include_str!(concat!("../../../../shaders/", $file)),
        };
    };
}

shader!(COPY, "copy.wgsl");
shader!(UNARY, "unary.wgsl");
shader!(BINARY, "binary.wgsl");
shader!(REDUCE, "reduce.wgsl");
shader!(MATMUL, "matmul.wgsl");
shader!(CONV2D, "conv2d.wgsl");
shader!(NORM, "norm.wgsl");
shader!(POOL, "pool.wgsl");
shader!(RESAMPLE, "resample.wgsl");
shader!(INDEX, "index.wgsl");
shader!(SCATTER, "scatter.wgsl");
shader!(ATTENTION, "attention.wgsl");
shader!(ATTENTION_BWD, "attention_bwd.wgsl");
shader!(SELECT, "select.wgsl");

/// Every family, for the validation test.
#[cfg(test)]
const ALL: [&Shader; 14] = [
    &COPY,
    &UNARY,
    &BINARY,
    &REDUCE,
    &MATMUL,
    &CONV2D,
    &NORM,
    &POOL,
    &RESAMPLE,
    &INDEX,
    &SCATTER,
    &ATTENTION,
    &ATTENTION_BWD,
    &SELECT,
];

impl Shader {
    pub(crate) const fn new(name: &'static str, body: &'static str) -> Shader {
        Shader { name, body }
    }

    /// The complete WGSL module: the common prelude followed by the family.
    pub fn source(&self) -> String {
        compose(self.body)
    }
}

fn compose(body: &str) -> String {
    format!("{COMMON}\n{body}")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Families owned by other crates, validated by their own tests (most are composed of several
    /// files): the 2DGS rasterizer's `gs2d*.wgsl` (lgaa-render, `tests/gpu_shaders.rs`), the
    /// deferred-shading lookups' `shading.wgsl` (lgaa-losses, `tests/shading_wgpu.rs`) and the
    /// triangle rasterizer's `mesh_raster.wgsl` (lgaa-mesh, `tests/raster_wgpu.rs`).
    // The families of the renderer, the shading and the mesh crates (`mesh_raster`, `mesh_interp`,
    // `mesh_texture`, `mesh_antialias`).
    const OTHER_CRATES: &[&str] = &["gs2d", "shading", "mesh_"];

    fn validate(name: &str, source: &str) -> Result<naga::Module, String> {
        let module = naga::front::wgsl::parse_str(source)
            .map_err(|e| format!("{name}: parse error:\n{}", e.emit_to_string(source)))?;
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::all(),
        )
        .validate(&module)
        .map_err(|e| format!("{name}: validation error:\n{}", e.emit_to_string(source)))?;
        Ok(module)
    }

    #[test]
    fn every_shader_file_parses_and_validates_with_naga() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shaders");
        let mut files: Vec<_> = std::fs::read_dir(&dir)
            .unwrap_or_else(|e| panic!("reading {}: {e}", dir.display()))
            .map(|e| e.expect("directory entry").path())
            .filter(|p| p.extension().is_some_and(|x| x == "wgsl"))
            .collect();
        files.sort();
        assert!(
            files.len() > ALL.len(),
            "expected the common prelude and {} families in {}",
            ALL.len(),
            dir.display()
        );
        let mut failures = vec![];
        for path in &files {
            let name = path.file_name().unwrap().to_string_lossy().into_owned(); // invariant: read_dir entries have names
            if OTHER_CRATES.iter().any(|p| name.starts_with(p)) {
                continue; // composed and validated by the crate that owns them
            }
            let text = std::fs::read_to_string(path)
                .unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
            let source = if name == "common.wgsl" {
                text
            } else {
                compose(&text)
            };
            match validate(&name, &source) {
                Ok(module) => {
                    if name != "common.wgsl" && module.entry_points.is_empty() {
                        failures.push(format!("{name}: no entry points"));
                    }
                    if name != "common.wgsl" && !ALL.iter().any(|s| s.name == name) {
                        failures.push(format!("{name}: not registered in wgpu/shaders.rs"));
                    }
                }
                Err(e) => failures.push(e),
            }
        }
        assert!(failures.is_empty(), "{}", failures.join("\n\n"));
    }

    #[test]
    fn registered_shaders_are_the_files_on_disk() {
        // include_str! copies are what the device compiles: check they validate too.
        for s in ALL {
            validate(s.name, &s.source()).unwrap_or_else(|e| panic!("{e}"));
        }
    }
}
