//! `lgaa-data`: the training data of LGAA.
//!
//! - [`gobjaverse`]: one G-Objaverse object on disk (folder or tar) → decoded, resized views in the
//!   conventions of the rest of the framework (docs/facts.md §5);
//! - [`dataset`]: the object list (index file or scan, keep-list, captions) and the deterministic
//!   construction of a training [`Sample`] — 4 orthogonal input views + 4 random supervision views;
//! - [`augment`]: LGM's grid distortion of the input views;
//! - [`loader`]: worker threads, bounded prefetch, deterministic order, counted skips of broken data;
//! - [`synth`]: synthetic objects written in exactly the G-Objaverse layout, with exact G-buffers;
//! - [`image_ops`]: the float image type and the area-filter resampling.

pub mod augment;
pub mod dataset;
pub mod gobjaverse;
pub mod image_ops;
pub mod loader;
pub mod synth;

pub use dataset::{Background, Buffer, Dataset, DatasetConfig, Sample};
pub use gobjaverse::{Object, View, ViewConfig};
pub use image_ops::Image;
pub use loader::{Loader, LoaderConfig, SkipReport};
