//! `lgaa inspect FILE [--model mvdream|imagedream|idarb|vae] [--size paper|tiny] [--json]`: the
//! tensors of a checkpoint (name, dtype, shape, parameter count; read from the header or pickle
//! only, so a 5 GB `.ckpt` lists in a moment) and, with `--model`, which keys match the model
//! (built shape-only), which are missing, mis-shaped or extra.

use lgaa_models::checkpoint::{IgnoredObject, TensorInfo};
use lgaa_models::keys::{match_keys, ComponentMatch, KeyReport, ModelKind};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// `lgaa inspect`'s options.
#[derive(clap::Args, Debug)]
pub struct InspectArgs {
    /// The checkpoint (.safetensors, .pt, .ckpt, .bin)
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
    /// Match the keys against this model: mvdream, imagedream, idarb or vae
    #[arg(long, value_name = "NAME", value_parser = parse_model)]
    pub model: Option<ModelKind>,
    /// The model's size for --model
    #[arg(long, value_name = "SIZE", value_parser = ["paper", "tiny"], default_value = "paper")]
    pub size: String,
    /// One JSON object instead of the table
    #[arg(long)]
    pub json: bool,
}

fn parse_model(s: &str) -> Result<ModelKind, String> {
    ModelKind::parse(s).map_err(|e| e.to_string())
}

struct Args {
    file: PathBuf,
    model: Option<ModelKind>,
    tiny: bool,
    json: bool,
}

pub fn main(args: InspectArgs) -> Result<(), String> {
    let a = Args {
        tiny: args.size == "tiny",
        file: args.file,
        model: args.model,
        json: args.json,
    };
    let listing = lgaa_models::params::list_file(&a.file).map_err(|e| e.to_string())?;
    let tensors = listing.tensors;
    let ignored = ignored_groups(&listing.ignored);
    let report = match a.model {
        Some(m) => {
            let comps = m.components(a.tiny).map_err(|e| e.to_string())?;
            Some((m, match_keys(&comps, &tensors)))
        }
        None => None,
    };
    let size = if a.tiny { "tiny" } else { "paper" };
    if a.json {
        let mut v = json!({
            "file": a.file.display().to_string(),
            "tensors": tensors.iter().map(|t| json!({
                "name": t.name, "dtype": t.dtype, "shape": t.shape, "params": t.numel(),
            })).collect::<Vec<_>>(),
            "num_tensors": tensors.len(),
            "total_params": tensors.iter().map(TensorInfo::numel).fold(0usize, usize::saturating_add),
            "ignored_objects": listing.ignored.iter().map(|o| json!({
                "key": o.key, "global": o.global,
            })).collect::<Vec<_>>(),
        });
        if let Some((m, r)) = &report {
            v["model"] = model_json(m.as_str(), size, r);
        }
        println!("{v}");
    } else {
        print_table(&a.file.display().to_string(), &tensors);
        if !ignored.is_empty() {
            let n: usize = ignored.values().map(Vec::len).sum();
            println!("ignored objects (unknown classes, not constructed): {n}");
            for (g, keys) in &ignored {
                println!("  {} of {g}: {}", keys.len(), keys.join(", "));
            }
        }
        if let Some((m, r)) = &report {
            print_report(m.as_str(), size, r);
        }
    }
    Ok(())
}

/// The skipped objects grouped by class, with their keys.
fn ignored_groups(objs: &[IgnoredObject]) -> BTreeMap<&str, Vec<&str>> {
    let mut g: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
    for o in objs {
        g.entry(&o.global).or_default().push(&o.key);
    }
    g
}

fn shape(s: &[usize]) -> String {
    format!("{s:?}")
}

fn print_table(file: &str, tensors: &[TensorInfo]) {
    let w = tensors
        .iter()
        .map(|t| t.name.len())
        .max()
        .unwrap_or(4)
        .max(4);
    let ws = tensors
        .iter()
        .map(|t| shape(&t.shape).len())
        .max()
        .unwrap_or(5)
        .max(5);
    println!(
        "{:<w$}  {:<5}  {:<ws$}  {:>12}",
        "name", "dtype", "shape", "params"
    );
    for t in tensors {
        println!(
            "{:<w$}  {:<5}  {:<ws$}  {:>12}",
            t.name,
            t.dtype,
            shape(&t.shape),
            t.numel()
        );
    }
    let total = tensors
        .iter()
        .map(TensorInfo::numel)
        .fold(0usize, usize::saturating_add);
    let mut by_dtype: BTreeMap<&str, usize> = BTreeMap::new();
    for t in tensors {
        let n = by_dtype.entry(&t.dtype).or_default();
        *n = n.saturating_add(t.numel());
    }
    let dtypes: Vec<String> = by_dtype.iter().map(|(d, n)| format!("{d} {n}")).collect();
    println!(
        "{file}: {} tensors, {total} parameters ({})",
        tensors.len(),
        dtypes.join(", ")
    );
}

fn where_(c: &ComponentMatch) -> String {
    let p = if c.file_prefix.is_empty() {
        "no prefix".to_string()
    } else {
        format!("`{}.`", c.file_prefix)
    };
    format!("{p}, {} names", c.naming.as_str())
}

fn print_report(model: &str, size: &str, r: &KeyReport) {
    println!("\nmodel {model} ({size} size):");
    if !r.unwrapped.is_empty() {
        println!("  (keys read inside `{}`)", r.unwrapped);
    }
    for c in &r.components {
        if !c.present {
            println!(
                "  {}: not in the file ({} keys expected)",
                c.component, c.expected
            );
            continue;
        }
        println!(
            "  {} ({}): {} of {} keys matching, {} missing, {} mis-shaped, {} extra",
            c.component,
            where_(c),
            c.matching.len(),
            c.expected,
            c.missing.len(),
            c.misshaped.len(),
            c.extra.len()
        );
        let ldm_name = |n: &str| match c.file_prefix.as_str() {
            "" => n.to_string(),
            p => format!("{p}.{n}"),
        };
        for m in &c.missing {
            // The model's (ldm) name too when the file names it otherwise (diffusers).
            let also = if m.file_name != ldm_name(&m.name) {
                format!(" (ldm: {})", m.name)
            } else {
                String::new()
            };
            println!("    missing     {} {}{also}", m.file_name, shape(&m.shape));
        }
        for m in &c.misshaped {
            println!(
                "    mis-shaped  {}: file {}, model {}",
                m.file_name,
                shape(&m.file_shape),
                shape(&m.model_shape)
            );
        }
        for t in &c.extra {
            println!("    extra       {} {}", t.name, shape(&t.shape));
        }
    }
    if !r.other.is_empty() {
        let mut groups: BTreeMap<&str, (usize, usize)> = BTreeMap::new();
        for t in &r.other {
            let g = groups
                .entry(t.name.split('.').next().unwrap_or(""))
                .or_default();
            g.0 += 1;
            g.1 += t.numel();
        }
        println!("  not used by the model: {} keys", r.other.len());
        for (g, (n, p)) in groups {
            println!("    {g}.*: {n} keys, {p} parameters");
        }
    }
}

fn model_json(model: &str, size: &str, r: &KeyReport) -> Value {
    let comps: Vec<Value> = r
        .components
        .iter()
        .map(|c| {
            json!({
                "name": c.component,
                "present": c.present,
                "file_prefix": c.file_prefix,
                "naming": c.naming.as_str(),
                "expected": c.expected,
                "matching": c.matching.len(),
                "missing": c.missing.iter().map(|m| json!({
                    "name": m.name, "file_name": m.file_name, "shape": m.shape,
                })).collect::<Vec<_>>(),
                "mis_shaped": c.misshaped.iter().map(|m| json!({
                    "name": m.name, "file_name": m.file_name,
                    "model_shape": m.model_shape, "file_shape": m.file_shape,
                })).collect::<Vec<_>>(),
                "extra": c.extra.iter().map(|t| json!({"name": t.name, "shape": t.shape})).collect::<Vec<_>>(),
            })
        })
        .collect();
    json!({
        "name": model,
        "size": size,
        "unwrapped": r.unwrapped,
        "components": comps,
        "other": r.other.iter().map(|t| json!({"name": t.name, "shape": t.shape})).collect::<Vec<_>>(),
    })
}
