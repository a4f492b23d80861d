//! Building the model of a run: its configuration, device, frozen priors and the helpers shared
//! with generation (`lgaa_models::build`, `lgaa_pipeline`).

use crate::config_lgaa::TrainConfig;
use lgaa_models::{LgaaConfig, ParamStore};
use lgaa_tensor::{DType, Device, Error, Result};

/// The priors' camera encoding and IDArb's poses, shared with generation.
pub use lgaa_pipeline::cameras::{idarb_poses, prior_camera};
/// ImageDream's image condition, shared with generation.
pub use lgaa_pipeline::conditioning::reference_features;

/// The model configuration of a run ([`lgaa_models::ModelSection::lgaa_config`] at `data.resolution`).
pub fn model_config(cfg: &TrainConfig) -> Result<LgaaConfig> {
    cfg.model.lgaa_config(cfg.data.resolution)
}

/// `model.image_encoder`: `clip` (true) or `none` (false).
pub fn image_encoder_on(cfg: &TrainConfig) -> Result<bool> {
    cfg.model.image_encoder_on()
}

/// The device of `run.device`: `cpu`, or `wgpu` (the default adapter; `LGAA_ADAPTER` picks one).
/// Both stages run there (stage 2's deferred shading samples the cube maps in shading.wgsl).
pub fn train_device(cfg: &TrainConfig) -> Result<Device> {
    match cfg.run.device.as_str() {
        "cpu" => Ok(Device::Cpu),
        "wgpu" => Device::wgpu().map_err(|e| {
            Error::arg(
                "config",
                format!("run.device = `wgpu`: no usable adapter: {e}"),
            )
        }),
        other => Err(Error::arg(
            "config",
            format!("run.device = `{other}`: expected `cpu` or `wgpu`"),
        )),
    }
}

/// ImageDream's image tower of a run (`lgaa_pipeline::conditioning::image_encoder`).
pub fn image_encoder(
    cfg: &TrainConfig,
    model_cfg: &LgaaConfig,
    store: &ParamStore,
) -> Result<Option<lgaa_clip::ClipImageEncoder>> {
    lgaa_pipeline::conditioning::image_encoder(&cfg.model, model_cfg, store)
}

/// Moves every parameter of `store` (frozen and trainable, keeping identities) to `device`, and
/// makes it the device of parameters created later.
pub fn move_store(store: ParamStore, device: &Device) -> Result<ParamStore> {
    for p in store.params()? {
        let v = store.get(&p.name)?;
        store.set_value(&p.name, v.value().to_device(device)?)?;
    }
    store.with_dtype(DType::F32, device.clone())
}

/// `model.prior_dtype`: the storage type of the frozen priors' weights.
pub fn prior_dtype(cfg: &TrainConfig) -> Result<DType> {
    cfg.model.prior_dtype()
}

/// The parameter store of a run's frozen weights ([`lgaa_models::ModelSection::prior_store`] from `run.seed`).
pub fn prior_store(cfg: &TrainConfig, log: &mut dyn FnMut(String)) -> Result<ParamStore> {
    cfg.model
        .prior_store(cfg.run.seed, cfg.data.resolution, log)
}

/// After every model of a run is built from `store` ([`lgaa_models::ModelSection::check_prior_store`]).
pub fn check_prior_store(cfg: &TrainConfig, store: &ParamStore) -> Result<()> {
    cfg.model.check_prior_store(store)
}

pub use lgaa_models::build::{appearance_tensors, install_params};
