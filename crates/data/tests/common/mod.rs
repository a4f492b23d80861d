#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// A fresh scratch folder under the system temp dir, removed when dropped.
pub struct Scratch(pub PathBuf);

impl Scratch {
    pub fn new(name: &str) -> Scratch {
        let p = std::env::temp_dir().join(format!("lgaa-data-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        Scratch(p)
    }
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// All files of object `id` whose name ends with `suffix`.
pub fn view_files(root: &Path, id: &str, suffix: &str) -> Vec<PathBuf> {
    (0..40)
        .map(|v| {
            root.join(id)
                .join(format!("campos_512_v4/{v:05}/{v:05}{suffix}"))
        })
        .collect()
}
