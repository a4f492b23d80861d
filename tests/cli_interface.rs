//! The command lines' interface (clap): `--help` of every subcommand lists its options,
//! `--version` names the git revision built, completion scripts for bash, zsh and fish know the
//! subcommands, and a mistyped flag gets a suggestion (`lgaa-train`'s: `crates/train/tests/train_interface.rs`).

use std::process::{Command, Output};

fn run(bin: &str, args: &[&str]) -> Output {
    Command::new(bin).args(args).output().unwrap()
}

fn lgaa(args: &[&str]) -> Output {
    run(env!("CARGO_BIN_EXE_lgaa"), args)
}

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn help_of_every_subcommand_lists_its_options() {
    let cases: &[(&[&str], &[&str])] = &[
        (
            &["bench"],
            &[
                "--runs", "--case", "--device", "--config", "--set", "--only", "--dump",
            ],
        ),
        (&["data", "check"], &["<DIR>"]),
        (
            &["generate"],
            &[
                "--checkpoint",
                "--prompt",
                "--image",
                "--out",
                "--steps",
                "--guidance",
                "--seed",
                "--config",
                "--turntable",
                "--render-size",
                "[default: 50]",
            ],
        ),
        (&["inspect"], &["<FILE>", "--model", "--size", "--json"]),
        (&["metrics"], &["<IMAGE>", "--mask", "--weights"]),
        (
            &["prep-shading"],
            &[
                "--data",
                "--objects",
                "--objects-file",
                "--res",
                "--env-res",
                "--env-min",
                "--steps",
                "--batch-pixels",
                "--lr",
                "--occlusion-weight",
                "--threshold",
                "--views",
                "--mr-srgb",
                "--force",
                "[default: 200]",
            ],
        ),
        (
            &["render"],
            &[
                "--splats",
                "--camera",
                "--orbit",
                "--out",
                "--size",
                "--elevation",
                "--radius",
                "--fov",
                "--background",
                "--env",
                "--env-res",
                "[default: 39.6]",
            ],
        ),
        (
            &["render-mesh"],
            &[
                "--mesh",
                "--camera",
                "--orbit",
                "--out",
                "--size",
                "--env",
                "--rotate-env",
                "[default: 39.6]",
            ],
        ),
        (
            &["mesh", "export"],
            &["--mesh", "--albedo", "--mr", "--out"],
        ),
        (
            &["mesh", "uv"],
            &["--angle-limit", "--margin", "--size", "[default: 66]"],
        ),
        (
            &["mesh"],
            &[
                "--splats",
                "--mv",
                "--stages",
                "--geometry",
                "--keep-stages",
            ],
        ),
        (&["generate"], &["--mesh", "--mesh-config", "--mesh-set"]),
        (
            &["synth"],
            &[
                "--out",
                "--objects",
                "--res",
                "--seed",
                "--supersample",
                "--tar",
                "--env",
                "[default: 512]",
            ],
        ),
        (&["view"], &["<DIR>", "--glb", "--env"]),
        (&["weights"], &["lpips", "clip-vocab", "--dir"]),
        (&["completions"], &["bash", "zsh", "fish"]),
    ];
    for (sub, opts) in cases {
        let mut args = sub.to_vec();
        args.push("--help");
        let o = lgaa(&args);
        let (out, err) = text(&o);
        assert!(o.status.success(), "{args:?}: {err}");
        for opt in *opts {
            assert!(
                out.contains(opt),
                "`lgaa {}` help lacks {opt}:\n{out}",
                sub.join(" ")
            );
        }
    }
    let (out, _) = text(&lgaa(&["--help"]));
    for sub in [
        "bench",
        "data",
        "generate",
        "inspect",
        "metrics",
        "prep-shading",
        "render",
        "render-mesh",
        "synth",
        "view",
        "weights",
        "completions",
    ] {
        assert!(out.contains(sub), "`lgaa --help` lacks {sub}:\n{out}");
    }
}

#[test]
fn version_names_the_git_revision() {
    // The revision as git itself reports it for this checkout (`unknown` where git is absent,
    // as build.rs writes then).
    let rev = Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into());
    let o = run(env!("CARGO_BIN_EXE_lgaa"), &["--version"]);
    let (out, _) = text(&o);
    assert!(o.status.success());
    assert_eq!(
        out.trim(),
        format!("lgaa {} (git {rev})", env!("CARGO_PKG_VERSION")),
        "rebuild if HEAD moved since the binary was built"
    );
}

#[test]
fn completions_are_produced_for_bash_zsh_and_fish() {
    let marks = [
        ("bash", "complete -F"),
        ("zsh", "#compdef lgaa"),
        ("fish", "complete -c lgaa"),
    ];
    for (shell, mark) in marks {
        let o = lgaa(&["completions", shell]);
        let (out, err) = text(&o);
        assert!(o.status.success(), "{shell}: {err}");
        assert!(out.contains(mark), "{shell} script lacks `{mark}`");
        for word in ["prep-shading", "render", "splats", "checkpoint"] {
            assert!(out.contains(word), "{shell} script lacks {word}");
        }
    }
    let o = lgaa(&["completions", "tcsh"]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn a_mistyped_flag_gets_a_suggestion_and_exit_status_2() {
    let o = lgaa(&["render", "--splat", "x.ply", "--orbit", "2", "--out", "o"]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("unexpected argument '--splat'") && err.contains("'--splats'"),
        "{err}"
    );
    let o = lgaa(&["rendr"]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("'render'"), "{err}");
}
