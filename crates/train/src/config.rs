//! Loading TOML run configs with `--set key.path=value` overrides. Config structs use
//! `#[serde(deny_unknown_fields)]`, so a misspelt key is an error that names it.

use lgaa_tensor::{Error, Result};
use serde::de::DeserializeOwned;

/// Parses a `--set` value as TOML (numbers, booleans, arrays, quoted strings) or, failing that, as a
/// bare string.
fn parse_value(raw: &str) -> toml::Value {
    match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => t.remove("v").unwrap_or(toml::Value::String(raw.into())),
        Err(_) => toml::Value::String(raw.to_string()),
    }
}

/// Applies `key.path=value` to a TOML table; the key must already exist (so a typo cannot slip in).
pub fn apply_override(table: &mut toml::Table, spec: &str) -> Result<()> {
    let (key, raw) = spec
        .split_once('=')
        .ok_or_else(|| Error::arg("--set", format!("`{spec}` is not key=value")))?;
    let parts: Vec<&str> = key.trim().split('.').collect();
    let mut cur = table;
    for (i, p) in parts.iter().enumerate() {
        if i + 1 == parts.len() {
            let old = cur
                .get(*p)
                .ok_or_else(|| Error::arg("--set", format!("unknown config key `{key}`")))?;
            let new = parse_value(raw.trim());
            if std::mem::discriminant(old) != std::mem::discriminant(&new)
                && !(old.is_float() && new.is_integer())
            {
                return Err(Error::arg(
                    "--set",
                    format!("`{key}` is a {}, got `{raw}`", old.type_str()),
                ));
            }
            let new = if old.is_float() {
                toml::Value::Float(
                    new.as_float()
                        .or(new.as_integer().map(|i| i as f64))
                        .unwrap_or_default(),
                )
            } else {
                new
            };
            cur.insert(p.to_string(), new);
        } else {
            cur = cur
                .get_mut(*p)
                .and_then(|v| v.as_table_mut())
                .ok_or_else(|| {
                    Error::arg(
                        "--set",
                        format!(
                            "unknown config section `{}` in `{key}`",
                            parts[..=i].join(".")
                        ),
                    )
                })?;
        }
    }
    Ok(())
}

/// Reads a config from TOML text (`source` names it in errors) with overrides applied.
pub fn from_toml<T: DeserializeOwned>(
    text: &str,
    source: &str,
    overrides: &[String],
) -> Result<(T, toml::Table)> {
    let mut table: toml::Table =
        toml::from_str(text).map_err(|e| Error::file(source, format!("invalid TOML: {e}")))?;
    for o in overrides {
        apply_override(&mut table, o)?;
    }
    let cfg = T::deserialize(toml::Value::Table(table.clone()))
        .map_err(|e| Error::file(source, format!("bad config: {e}")))?;
    Ok((cfg, table))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Deserialize, Debug)]
    #[serde(deny_unknown_fields)]
    struct Optim {
        lr: f64,
        steps: u64,
    }
    #[derive(Deserialize, Debug)]
    #[serde(deny_unknown_fields)]
    struct Cfg {
        name: String,
        optim: Optim,
    }

    #[test]
    fn overrides_apply_and_unknown_keys_are_named() {
        let text = "name = \"a\"\n[optim]\nlr = 0.1\nsteps = 3\n";
        let (c, _) = from_toml::<Cfg>(
            text,
            "x.toml",
            &["optim.lr=2".into(), "optim.steps=7".into(), "name=b".into()],
        )
        .unwrap();
        assert_eq!((c.optim.lr, c.optim.steps, c.name.as_str()), (2.0, 7, "b"));
        let e = from_toml::<Cfg>(
            "name = \"a\"\n[optim]\nlr = 0.1\nsteps = 3\nlearning_rate = 1\n",
            "x.toml",
            &[],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("x.toml") && e.contains("learning_rate"), "{e}");
        let e = from_toml::<Cfg>(text, "x.toml", &["optim.lrr=1".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("optim.lrr"), "{e}");
        let e = from_toml::<Cfg>(text, "x.toml", &["optim.steps=fast".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("optim.steps") && e.contains("integer"), "{e}");
    }
}
