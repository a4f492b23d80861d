//! `lgaa data check DIR`: validates a G-Objaverse download (or a synthetic set) with the readers
//! training uses (`lgaa_data::gobjaverse`): every instance of the index (`DIR/index.json`, else
//! every object folder or tar found) opens, and every one of its 40 views' camera JSON, RGBA PNG,
//! albedo PNG, metallic-roughness PNG and normal-depth EXR reads and decodes, each file on its own,
//! then the view as a whole (sizes that agree). Prints one JSON summary on stdout — counts, broken
//! files by kind, and each broken file with its error — and exits with status 1 when anything is
//! broken (2 for a folder that cannot be read at all).

use lgaa_data::gobjaverse::{Object, VIEWS_PER_OBJECT, VIEW_FILE_KINDS};
use serde_json::json;
use std::collections::BTreeMap;
use std::path::PathBuf;

/// `lgaa data`'s subcommands.
#[derive(clap::Subcommand, Debug)]
pub enum DataCommand {
    /// Check that every instance and view of a G-Objaverse dataset is readable; JSON summary
    /// on stdout, exit status 1 if anything is broken
    Check {
        /// The dataset root (`<dir_id>/<instance_id>/campos_512_v4/…` folders or `.tar`s)
        #[arg(value_name = "DIR")]
        dir: PathBuf,
    },
}

/// Runs the subcommand; `Ok(false)` when the data has broken files (exit status 1).
pub fn main(cmd: DataCommand) -> Result<bool, String> {
    let DataCommand::Check { dir } = cmd;
    if !dir.is_dir() {
        return Err(format!("{}: not a directory", dir.display()));
    }
    let index = dir.join("index.json");
    let cfg = lgaa_data::DatasetConfig {
        index: index.exists().then_some(index),
        ..lgaa_data::DatasetConfig::new(&dir)
    };
    let ids = lgaa_data::Dataset::open(cfg)
        .map_err(|e| e.to_string())?
        .ids()
        .to_vec();
    let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
    counts.insert("object", 0);
    for (k, _) in VIEW_FILE_KINDS {
        counts.insert(k, 0);
    }
    counts.insert("view", 0);
    let mut broken = vec![];
    let (mut views_ok, mut instances_ok) = (0usize, 0usize);
    let all_views: Vec<usize> = (0..VIEWS_PER_OBJECT).collect();
    let mut bar = lgaa_progress::Progress::new("data check", ids.len() as u64).with_unit("objects");
    for id in &ids {
        let mut ok = true;
        match Object::open(&dir, id, &all_views) {
            Err(e) => {
                ok = false;
                *counts.entry("object").or_default() += 1;
                broken.push(json!({"instance": id, "kind": "object", "error": e.to_string()}));
            }
            Ok(obj) => {
                for v in 0..VIEWS_PER_OBJECT {
                    let bad = obj.check_view(v);
                    if bad.is_empty() {
                        views_ok += 1;
                    }
                    for (kind, e) in bad {
                        ok = false;
                        *counts.entry(kind).or_default() += 1;
                        broken.push(json!({
                            "instance": id, "view": v, "kind": kind, "error": e.to_string(),
                        }));
                    }
                }
            }
        }
        instances_ok += usize::from(ok);
        bar.inc(1, id);
    }
    bar.finish("");
    let summary = json!({
        "root": dir.display().to_string(),
        "instances": ids.len(),
        "instances_ok": instances_ok,
        "views": ids.len() * VIEWS_PER_OBJECT,
        "views_ok": views_ok,
        "broken_files": broken.len(),
        "broken_by_kind": counts,
        "broken": broken,
    });
    println!("{summary}");
    if !broken.is_empty() {
        tracing::info!(
            "{} broken file(s) in {} of {} instances under {}",
            broken.len(),
            ids.len() - instances_ok,
            ids.len(),
            dir.display()
        );
    }
    Ok(broken.is_empty())
}
