//! `lgaa-weights`: where pretrained weights and generated tables are cached.

use std::path::PathBuf;

/// `$LGAA_HOME/weights`, default `~/.cache/lgaa/weights` (`$XDG_CACHE_HOME` honoured).
pub fn default_weights_dir() -> PathBuf {
    if let Ok(h) = std::env::var("LGAA_HOME") {
        return PathBuf::from(h).join("weights");
    }
    let cache = std::env::var("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .unwrap_or_else(|_| {
            PathBuf::from(std::env::var("HOME").unwrap_or_else(|_| ".".into())).join(".cache")
        });
    cache.join("lgaa").join("weights")
}
