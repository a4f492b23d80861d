//! Tower sizes: OpenCLIP ViT-H/14 (open_clip's `ViT-H-14` model config) and a tiny configuration
//! for tests (the same one `tests/reference/clip_reference.py` builds with open_clip).

/// The causal text transformer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TextConfig {
    pub context_length: usize,
    pub vocab_size: usize,
    pub width: usize,
    pub heads: usize,
    pub layers: usize,
    /// Columns of `text_projection` (the joint embedding size).
    pub output_dim: usize,
}

/// The vision transformer (class token, learned positional embedding, `tok` pooling).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct VisionConfig {
    pub image_size: usize,
    pub patch_size: usize,
    pub width: usize,
    pub heads: usize,
    pub layers: usize,
    /// Columns of `proj`.
    pub output_dim: usize,
}

impl VisionConfig {
    /// Patches per side.
    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    /// Tokens per image: the class token and one per patch.
    pub fn num_tokens(&self) -> usize {
        self.grid() * self.grid() + 1
    }
}

/// Both towers of one CLIP model.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ClipConfig {
    pub text: TextConfig,
    pub vision: VisionConfig,
}

impl ClipConfig {
    /// OpenCLIP ViT-H/14 (LAION-2B), the encoder of SD-2.x, MVDream and ImageDream: text width
    /// 1024, 24 layers, 16 heads, context 77, vocabulary 49,408; image 224², patch 14, width 1280,
    /// 32 layers, 16 heads (head width 80); joint embedding 1024.
    pub fn vit_h14() -> ClipConfig {
        ClipConfig {
            text: TextConfig {
                context_length: 77,
                vocab_size: 49408,
                width: 1024,
                heads: 16,
                layers: 24,
                output_dim: 1024,
            },
            vision: VisionConfig {
                image_size: 224,
                patch_size: 14,
                width: 1280,
                heads: 16,
                layers: 32,
                output_dim: 1024,
            },
        }
    }

    /// A few-thousand-parameter model with the same structure (context 16, vocabulary 512, width
    /// 32 / 48, 3 layers each, 28² images in 7² patches, embedding 24).
    pub fn tiny() -> ClipConfig {
        ClipConfig {
            text: TextConfig {
                context_length: 16,
                vocab_size: 512,
                width: 32,
                heads: 4,
                layers: 3,
                output_dim: 24,
            },
            vision: VisionConfig {
                image_size: 28,
                patch_size: 7,
                width: 48,
                heads: 3,
                layers: 3,
                output_dim: 24,
            },
        }
    }
}
