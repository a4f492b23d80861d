//! What generation reads from a run config (the TOML an `lgaa-train` checkpoint stores, or a file
//! given in its place): the `[model]` section, strictly (unknown or missing keys are errors naming
//! them), `run.seed` (random priors and new layers are drawn from it) and `data.resolution` (the
//! views' size). The other sections are the trainer's and are not interpreted here.

use lgaa_models::{LgaaConfig, ModelSection, ParamStore};
use lgaa_tensor::{Error, Result};
use serde::Deserialize;

/// The model of a run, as generation rebuilds it.
#[derive(Clone, Debug)]
pub struct RunModel {
    pub model: ModelSection,
    /// `run.seed`.
    pub seed: u64,
    /// `data.resolution`.
    pub resolution: usize,
}

impl RunModel {
    /// Parses run-config TOML text (`source` names it in errors).
    pub fn from_toml(text: &str, source: &str) -> Result<RunModel> {
        let table: toml::Table =
            toml::from_str(text).map_err(|e| Error::file(source, format!("invalid TOML: {e}")))?;
        let section = |name: &str| {
            table
                .get(name)
                .and_then(|v| v.as_table())
                .ok_or_else(|| Error::file(source, format!("bad config: no [{name}] section")))
        };
        let model = ModelSection::deserialize(toml::Value::Table(section("model")?.clone()))
            .map_err(|e| Error::file(source, format!("bad config: [model]: {e}")))?;
        let number = |sec: &str, key: &str| -> Result<u64> {
            section(sec)?
                .get(key)
                .and_then(|v| v.as_integer())
                .and_then(|v| u64::try_from(v).ok())
                .ok_or_else(|| {
                    Error::file(
                        source,
                        format!("bad config: {sec}.{key} is missing or not a non-negative integer"),
                    )
                })
        };
        let resolution = usize::try_from(number("data", "resolution")?).map_err(|_| {
            Error::file(source, "bad config: data.resolution does not fit in memory")
        })?;
        Ok(RunModel {
            model,
            seed: number("run", "seed")?,
            resolution,
        })
    }

    /// The model configuration ([`ModelSection::lgaa_config`] at `data.resolution`).
    pub fn lgaa_config(&self) -> Result<LgaaConfig> {
        self.model.lgaa_config(self.resolution)
    }

    /// The frozen weights ([`ModelSection::prior_store`] from `run.seed`).
    pub fn prior_store(&self, log: &mut dyn FnMut(String)) -> Result<ParamStore> {
        self.model.prior_store(self.seed, self.resolution, log)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> String {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/tiny.toml");
        std::fs::read_to_string(path).unwrap()
    }

    /// The run config `lgaa-train` stores gives generation the model section, the seed and the
    /// resolution it trained with (read here against the TOML itself, independently of serde).
    #[test]
    fn a_stored_run_config_gives_the_model_seed_and_resolution() {
        let text = tiny();
        let table: toml::Table = toml::from_str(&text).unwrap();
        let r = RunModel::from_toml(&text, "tiny.toml").unwrap();
        assert_eq!(r.seed as i64, table["run"]["seed"].as_integer().unwrap());
        assert_eq!(
            r.resolution as i64,
            table["data"]["resolution"].as_integer().unwrap()
        );
        assert_eq!(r.model.config, table["model"]["config"].as_str().unwrap());
        assert_eq!(r.lgaa_config().unwrap().image_size, r.resolution);
    }

    /// A misspelt or missing model key, a missing seed and broken TOML are errors naming the
    /// source and the key.
    #[test]
    fn bad_run_configs_are_refused_by_name() {
        let text = tiny();
        let cases = [
            (text.replace("switcher =", "switchr ="), "switchr"),
            (text.replace("seed =", "seeds ="), "run.seed"),
            ("model = [".to_string(), "invalid TOML"),
            (text.replace("[model]", "[modl]"), "[model]"),
        ];
        for (bad, needle) in cases {
            let e = RunModel::from_toml(&bad, "cfg.toml")
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("cfg.toml") && e.contains(needle),
                "{needle}: {e}"
            );
        }
    }
}
