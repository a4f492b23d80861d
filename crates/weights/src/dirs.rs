//! The cache folders. Every default can be moved by an environment variable, so tests and the GPU
//! benchmark run against folders of their own.

use std::path::PathBuf;

/// `~/.cache` (`$XDG_CACHE_HOME` honoured; `./.cache` without a `$HOME`).
fn user_cache() -> PathBuf {
    std::env::var("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .unwrap_or_else(|_| {
            PathBuf::from(std::env::var("HOME").unwrap_or_else(|_| ".".into())).join(".cache")
        })
}

/// `$LGAA_HOME`, default `~/.cache/lgaa` (`$XDG_CACHE_HOME` honoured): the weights folder and
/// the CLIP digest cache live under it.
pub fn lgaa_home() -> PathBuf {
    match std::env::var("LGAA_HOME") {
        Ok(h) => PathBuf::from(h),
        Err(_) => user_cache().join("lgaa"),
    }
}

/// `$LGAA_HOME/weights`, default `~/.cache/lgaa/weights` (`$XDG_CACHE_HOME` honoured).
pub fn default_weights_dir() -> PathBuf {
    lgaa_home().join("weights")
}

/// The reference Python environment `.ci/run` installs: `$LGAA_VENV`, default
/// `$HOME/.cache/lgaa/venv` (where that script puts it, whatever `$XDG_CACHE_HOME` says).
pub fn reference_venv_dir() -> PathBuf {
    std::env::var("LGAA_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|_| {
            PathBuf::from(std::env::var("HOME").unwrap_or_else(|_| ".".into()))
                .join(".cache/lgaa/venv")
        })
}
