//! A whole CLIP model with open_clip's state_dict names: the text tower at the root, the image
//! tower under `visual.`, and the contrastive temperature `logit_scale` (a scalar).

use crate::config::ClipConfig;
use crate::text::TextTransformer;
use crate::vision::VisionTransformer;
use lgaa_autodiff::Var;
use lgaa_models::{Init, VarBuilder};
use lgaa_tensor::Result;

#[derive(Clone, Debug)]
pub struct Clip {
    pub text: TextTransformer,
    pub visual: VisionTransformer,
    pub logit_scale: Var,
}

impl Clip {
    /// `vb` at the model root; `logit_scale` starts at `ln(1/0.07)` as open_clip's.
    pub fn new(config: &ClipConfig, vb: &VarBuilder) -> Result<Clip> {
        Ok(Clip {
            text: TextTransformer::new(&config.text, vb)?,
            visual: VisionTransformer::new(&config.vision, &vb.pp("visual"))?,
            logit_scale: vb.get(&[], "logit_scale", Init::Const((1.0f64 / 0.07).ln()))?,
        })
    }
}
