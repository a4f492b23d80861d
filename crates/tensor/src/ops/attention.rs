//! Scaled-dot-product attention (in progress).
