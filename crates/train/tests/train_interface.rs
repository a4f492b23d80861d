//! `lgaa-train`'s interface (clap): `--help` lists every option, `--version` names the git
//! revision, a mistyped flag gets a suggestion, and `--print-config` prints the effective config.

use std::process::{Command, Output};

fn train(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_lgaa-train"))
        .args(args)
        .output()
        .unwrap()
}

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn help_lists_every_option_and_a_mistyped_flag_gets_a_suggestion() {
    let o = train(&["--help"]);
    let (out, _) = text(&o);
    assert!(o.status.success());
    for opt in [
        "--config",
        "--resume",
        "--overwrite",
        "--set",
        "--print-config",
        "--version",
    ] {
        assert!(out.contains(opt), "lgaa-train help lacks {opt}:\n{out}");
    }
    let o = train(&["--confg", "x.toml"]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("'--config'"), "{err}");
}

#[test]
fn version_names_the_git_revision() {
    let rev = Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into());
    let o = train(&["--version"]);
    let (out, _) = text(&o);
    assert!(o.status.success());
    assert_eq!(
        out.trim(),
        format!("lgaa-train {} (git {rev})", env!("CARGO_PKG_VERSION"))
    );
}

#[test]
fn print_config_prints_the_effective_config_as_toml() {
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/tiny.toml");
    let out_dir = std::env::temp_dir().join(format!("lgaa-print-config-{}", std::process::id()));
    let o = train(&[
        "--config",
        cfg,
        "--set",
        "optim.lr=0.00123",
        "--set",
        &format!("run.out_dir=\"{}\"", out_dir.display()),
        "--print-config",
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(!out_dir.exists(), "--print-config must not start a run");
    // The printed TOML is the file with the override applied and every default filled in: it
    // parses as a config, holds the override, and agrees with the file on every key the file
    // sets (the file read here independently of lgaa-train).
    let printed: toml::Table = toml::from_str(&out).unwrap_or_else(|e| panic!("{e}:\n{out}"));
    let file: toml::Table = toml::from_str(&std::fs::read_to_string(cfg).unwrap()).unwrap();
    assert_eq!(printed["optim"]["lr"].as_float(), Some(0.00123));
    assert_eq!(
        printed["run"]["out_dir"].as_str(),
        Some(out_dir.to_str().unwrap())
    );
    for (section, keys) in &file {
        let Some(keys) = keys.as_table() else {
            continue;
        };
        for (k, v) in keys {
            if (section.as_str(), k.as_str()) == ("optim", "lr") || k == "out_dir" {
                continue;
            }
            assert_eq!(printed[section].get(k), Some(v), "{section}.{k}");
        }
    }
    // Every key of the config is printed (tiny.toml sets them all; defaults would be added).
    let n = |t: &toml::Table| {
        t.values()
            .filter_map(|v| v.as_table())
            .map(|t| t.len())
            .sum::<usize>()
    };
    assert!(n(&printed) >= n(&file));
    // And a bad key is still an error naming it.
    let o = train(&["--config", cfg, "--set", "optim.lrr=1", "--print-config"]);
    let (_, err) = text(&o);
    assert!(!o.status.success() && err.contains("lrr"), "{err}");
}
