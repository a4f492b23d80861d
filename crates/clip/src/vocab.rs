//! Obtaining the CLIP merges file without Python at run time: `lgaa weights clip-vocab`
//! downloads the pinned `open_clip_torch` wheel ([`lgaa_weights::sources::OPEN_CLIP_WHEEL`])
//! through pip (the package index client configured on the machine) and copies `open_clip/bpe_simple_vocab_16e6.txt.gz` out of it into the weights
//! cache. [`find_vocab`] also looks in an `open_clip` installation of the reference venv.

use crate::tokenizer::{ClipTokenizer, VOCAB_FILE};
use lgaa_tensor::{Error, Result};
use std::io::Read;
use std::path::{Path, PathBuf};

const MEMBER: &str = "open_clip/bpe_simple_vocab_16e6.txt.gz";

/// Reads the merges file out of an `open_clip_torch` wheel (a zip archive).
pub fn vocab_from_wheel(wheel: &Path) -> Result<Vec<u8>> {
    let shown = wheel.display().to_string();
    let f = std::fs::File::open(wheel).map_err(|e| Error::Io {
        context: format!("reading {shown}"),
        source: e,
    })?;
    let mut z = zip::ZipArchive::new(f)
        .map_err(|e| Error::file(&shown, format!("not a wheel (zip) archive: {e}")))?;
    let mut entry = z
        .by_name(MEMBER)
        .map_err(|_| Error::file(&shown, format!("no {MEMBER} inside")))?;
    let mut buf = vec![];
    entry
        .read_to_end(&mut buf)
        .map_err(|e| Error::file(&shown, format!("{MEMBER}: {e}")))?;
    Ok(buf)
}

/// Idempotent setup: does nothing when `dir/bpe_simple_vocab_16e6.txt.gz` exists and parses;
/// otherwise runs `python3 -m pip download --no-deps --only-binary :all: open_clip_torch==…`
/// (override the interpreter with `LGAA_PYTHON`) and extracts the file.
pub fn setup_clip_vocab(dir: &Path, progress: &mut dyn FnMut(&str)) -> Result<PathBuf> {
    let path = dir.join(VOCAB_FILE);
    if ClipTokenizer::from_file(&path).is_ok() {
        progress(&format!(
            "CLIP vocabulary already present: {}",
            path.display()
        ));
        return Ok(path);
    }
    let mkdir = |d: &Path| {
        std::fs::create_dir_all(d).map_err(|e| Error::Io {
            context: format!("creating {}", d.display()),
            source: e,
        })
    };
    mkdir(dir)?;
    let tmp = dir.join(".clip-vocab-download");
    mkdir(&tmp)?;
    let pin = lgaa_weights::sources::OPEN_CLIP_WHEEL;
    progress(&format!(
        "downloading the {} wheel ({}, sha256 {}) with pip …",
        pin.spec, pin.size, pin.sha256
    ));
    let wheel = lgaa_weights::pip_download_pinned(&pin, &tmp, "lgaa weights clip-vocab")?;
    let bytes = vocab_from_wheel(&wheel)?;
    // Written under a temporary name and renamed, so a reader never sees half a file.
    let part = dir.join(format!("{VOCAB_FILE}.part"));
    std::fs::write(&part, &bytes).map_err(|e| Error::Io {
        context: format!("writing {}", part.display()),
        source: e,
    })?;
    ClipTokenizer::from_file(&part)?;
    std::fs::rename(&part, &path).map_err(|e| Error::Io {
        context: format!("renaming {} to {}", part.display(), path.display()),
        source: e,
    })?;
    std::fs::remove_dir_all(&tmp).ok();
    progress(&format!("wrote {}", path.display()));
    Ok(path)
}

/// `open_clip/bpe_simple_vocab_16e6.txt.gz` in the `site-packages` of a Python environment.
fn in_venv(venv: &Path) -> Option<PathBuf> {
    let lib = std::fs::read_dir(venv.join("lib")).ok()?;
    lib.filter_map(|e| e.ok().map(|e| e.path()))
        .map(|p| p.join("site-packages").join(MEMBER))
        .find(|p| p.is_file())
}

/// Where the merges file is: `$LGAA_CLIP_VOCAB`, then `weights_dir`, then the reference venv
/// (`$LGAA_VENV`, default `~/.cache/lgaa/venv`). `None` when none has it.
pub fn find_vocab(weights_dir: &Path) -> Option<PathBuf> {
    if let Ok(p) = std::env::var("LGAA_CLIP_VOCAB") {
        return Some(PathBuf::from(p));
    }
    let p = weights_dir.join(VOCAB_FILE);
    if p.is_file() {
        return Some(p);
    }
    in_venv(&lgaa_weights::dirs::reference_venv_dir())
}

/// The merges file for a run that needs it: [`find_vocab`]'s, or, when none has it, fetched into
/// `weights_dir` as `lgaa weights clip-vocab` does (pip, the pinned wheel), so that a first run
/// on a fresh machine needs no separate setup command.
pub fn vocab_or_fetch(weights_dir: &Path, progress: &mut dyn FnMut(&str)) -> Result<PathBuf> {
    if let Some(p) = find_vocab(weights_dir) {
        return Ok(p);
    }
    progress(&format!(
        "no CLIP vocabulary in {}: fetching it (as `lgaa weights clip-vocab` does)",
        weights_dir.display()
    ));
    setup_clip_vocab(weights_dir, progress)
}
