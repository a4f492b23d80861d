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

/// How a resumed run's config may differ from the config stored in its checkpoint. Every key not
/// named here must be equal (a difference refuses the resume with a key-by-key diff).
#[derive(Clone, Debug, Default)]
pub struct ResumePolicy {
    /// Keys that may change without changing what the saved state means (dotted paths; one ending
    /// in `.` names a whole section): the change is logged.
    pub safe: Vec<String>,
    /// Keys whose current value is used although the saved state was built with another one (the
    /// optimizer hyper-parameters): the change is logged as a warning.
    pub current_wins: Vec<String>,
    /// Keys a config stored by an older version may lack, with the value their absence means.
    pub defaults: Vec<(String, toml::Value)>,
}

/// One key's values in the stored and the current config (`None`: absent).
#[derive(Clone, Debug, PartialEq)]
pub struct KeyChange {
    pub key: String,
    pub stored: Option<toml::Value>,
    pub current: Option<toml::Value>,
}

impl std::fmt::Display for KeyChange {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let show = |v: &Option<toml::Value>| match v {
            Some(v) => v.to_string(),
            None => "(absent)".to_string(),
        };
        write!(
            f,
            "{}: checkpoint {} → config {}",
            self.key,
            show(&self.stored),
            show(&self.current)
        )
    }
}

/// Every leaf of a TOML table by its dotted key.
fn leaves(
    t: &toml::Table,
    prefix: &str,
    out: &mut std::collections::BTreeMap<String, toml::Value>,
) {
    for (k, v) in t {
        let key = format!("{prefix}{k}");
        match v {
            toml::Value::Table(inner) => leaves(inner, &format!("{key}."), out),
            other => {
                out.insert(key, other.clone());
            }
        }
    }
}

/// The keys whose values differ between two configs (TOML texts), sorted by key.
pub fn config_changes(
    stored: &str,
    current: &str,
    defaults: &[(String, toml::Value)],
) -> Result<Vec<KeyChange>> {
    let parse =
        |text: &str, what: &str| -> Result<std::collections::BTreeMap<String, toml::Value>> {
            let table: toml::Table = toml::from_str(text).map_err(|e| {
                Error::arg(
                    "resume",
                    format!("the {what} config is not valid TOML: {e}"),
                )
            })?;
            let mut out = std::collections::BTreeMap::new();
            leaves(&table, "", &mut out);
            Ok(out)
        };
    let mut a = parse(stored, "checkpoint's")?;
    let b = parse(current, "current")?;
    for (k, v) in defaults {
        a.entry(k.clone()).or_insert_with(|| v.clone());
    }
    let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    Ok(keys
        .into_iter()
        .filter(|k| a.get(*k) != b.get(*k))
        .map(|k| KeyChange {
            key: k.clone(),
            stored: a.get(k).cloned(),
            current: b.get(k).cloned(),
        })
        .collect())
}

impl ResumePolicy {
    fn covers(list: &[String], key: &str) -> bool {
        list.iter()
            .any(|p| key == p || (p.ends_with('.') && key.starts_with(p.as_str())))
    }

    /// Judges the differences between the stored and the current config: refuses (naming every
    /// key that may not change, with both values) or logs the allowed ones through `log`.
    pub fn check(
        &self,
        stored: &str,
        current: &str,
        source: &str,
        log: &mut dyn FnMut(String),
    ) -> Result<()> {
        let changes = config_changes(stored, current, &self.defaults)?;
        let (mut refused, mut lines) = (vec![], vec![]);
        for c in &changes {
            if Self::covers(&self.safe, &c.key) {
                lines.push(format!("resume: {c} (allowed)"));
            } else if Self::covers(&self.current_wins, &c.key) {
                lines.push(format!(
                    "resume: WARNING {c}: the config's value is used, not the checkpoint's"
                ));
            } else {
                refused.push(format!("  {c}"));
            }
        }
        if !refused.is_empty() {
            return Err(Error::file(
                source,
                format!(
                    "cannot resume: the config changes what the saved state means:\n{}\n(start a new run in another run.out_dir, or with model.init_checkpoint set to this checkpoint)",
                    refused.join("\n")
                ),
            ));
        }
        for l in lines {
            log(l);
        }
        Ok(())
    }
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

    #[test]
    fn resume_policy_refuses_meaning_keys_and_logs_safe_ones() {
        let policy = ResumePolicy {
            safe: vec!["run.max_steps".into(), "log.".into()],
            current_wins: vec!["optim.".into()],
            defaults: vec![("data.batch_size".into(), toml::Value::Integer(1))],
        };
        let stored = "[run]\nmax_steps = 10\nseed = 0\n[optim]\nlr = 0.001\n[log]\nevery = 5\n[data]\nroot = \"a\"\n";
        // Allowed: the safe keys and a section prefix, the optimizer (logged as a warning), and a key
        // the stored config lacks whose current value is its default.
        let ok = "[run]\nmax_steps = 20\nseed = 0\n[optim]\nlr = 0.002\n[log]\nevery = 1\n[data]\nroot = \"a\"\nbatch_size = 1\n";
        let mut logged = vec![];
        policy
            .check(stored, ok, "ck", &mut |l| logged.push(l))
            .unwrap();
        assert_eq!(logged.len(), 3, "{logged:?}");
        assert!(
            logged
                .iter()
                .any(|l| l.contains("run.max_steps: checkpoint 10 → config 20")),
            "{logged:?}"
        );
        assert!(
            logged.iter().any(|l| l.contains("WARNING optim.lr")),
            "{logged:?}"
        );
        // Refused: the seed, the data root, a batch size other than the absent key's default, and
        // a key only one side has; every one is named with both values.
        let bad = "[run]\nmax_steps = 10\nseed = 1\n[optim]\nlr = 0.001\n[log]\nevery = 5\n[data]\nroot = \"b\"\nbatch_size = 2\nextra = true\n";
        let e = policy
            .check(stored, bad, "ck", &mut |_| {})
            .unwrap_err()
            .to_string();
        for needle in [
            "run.seed: checkpoint 0 → config 1",
            "data.root: checkpoint \"a\" → config \"b\"",
            "data.batch_size: checkpoint 1 → config 2",
            "data.extra: checkpoint (absent) → config true",
        ] {
            assert!(e.contains(needle), "`{needle}` missing in: {e}");
        }
        assert!(!e.contains("max_steps") && !e.contains("optim.lr"), "{e}");
    }
}
