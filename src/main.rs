//! The `lgaa` command line (clap): one subcommand per tool, `lgaa <command> --help` for its
//! options, `lgaa completions bash|zsh|fish` for the shell. Usage errors and failures exit with
//! status 2, `lgaa data check` with 1 when the data has broken files.

mod bench;
mod bench_io;
mod bench_mesh;
mod bench_mesh_light;
mod bench_step;
mod data_cmd;
mod generate_cmd;
mod inspect_cmd;
mod mesh_cmd;
mod metrics_cmd;
mod prep_shading_cmd;
mod render_cmd;
mod render_mesh_cmd;
mod synth_cmd;
mod view_cmd;

use clap::{CommandFactory, Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "lgaa",
    version = lgaa_train::VERSION,
    about = "LGAA: train and run the Lightweight Gaussian Asset Adapter (training: `lgaa-train`)",
    after_help = "Logs: RUST_LOG=debug for more, RUST_LOG=warn for less."
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Timings as JSON lines (median of N runs, 2 threads)
    Bench(bench::BenchArgs),
    /// Check a dataset: `lgaa data check DIR`
    Data {
        #[command(subcommand)]
        command: data_cmd::DataCommand,
    },
    /// A 3D asset (MV images, .ply splats, turntable renders) from a trained checkpoint
    Generate(generate_cmd::GenerateArgs),
    /// List a checkpoint's tensors (.safetensors, .pt, .ckpt) and, with --model, its
    /// matching/missing/extra keys
    Inspect(inspect_cmd::InspectArgs),
    /// PSNR, SSIM (3DGS, kornia), LPIPS (VGG, AlexNet) of two images as JSON
    Metrics(metrics_cmd::MetricsArgs),
    /// A watertight, textured mesh (.glb) from a splat asset (TSDF fusion, convex hull, continuous
    /// remeshing, Smart UV, baking, refinement against MV images), or one stage on files
    Mesh(mesh_cmd::MeshArgs),
    /// Recover per-instance lighting for the shading stage
    PrepShading(prep_shading_cmd::PrepShadingArgs),
    /// Render a .ply asset to PNG/EXR images
    Render(render_cmd::RenderArgs),
    /// Render a textured .glb mesh to the same PNG/EXR images (rasterized, relit with --env)
    RenderMesh(render_mesh_cmd::RenderMeshArgs),
    /// Write a synthetic dataset in the G-Objaverse layout
    Synth(synth_cmd::SynthArgs),
    /// A self-contained web page (DIR/index.html) showing DIR/mesh.glb in three.js next to the
    /// splat turntable; opens from disk with no server
    View(view_cmd::ViewArgs),
    /// Fetch and convert the pretrained LPIPS weights, or the CLIP tokenizer's vocabulary (from
    /// the open_clip_torch wheel)
    Weights(WeightsArgs),
    /// Print a shell completion script: `lgaa completions bash > /etc/bash_completion.d/lgaa`
    Completions {
        #[arg(value_name = "SHELL", value_parser = ["bash", "zsh", "fish"])]
        shell: String,
    },
}

#[derive(clap::Args, Debug)]
struct WeightsArgs {
    /// What to fetch
    #[arg(value_name = "WHAT", value_parser = ["lpips", "clip-vocab"])]
    what: String,
    /// Where to write it (default: $LGAA_HOME/weights or ~/.cache/lgaa/weights)
    #[arg(long, value_name = "DIR")]
    dir: Option<PathBuf>,
}

fn main() {
    let cli = Cli::parse();
    let Some(command) = cli.command else {
        // Plain `lgaa` shows what there is and succeeds, as it always did.
        let _ = Cli::command().print_help();
        return;
    };
    let name = match &command {
        Command::Bench(_) => "bench",
        Command::Data { .. } => "data",
        Command::Generate(_) => "generate",
        Command::Inspect(_) => "inspect",
        Command::Metrics(_) => "metrics",
        Command::Mesh(_) => "mesh",
        Command::PrepShading(_) => "prep-shading",
        Command::Render(_) => "render",
        Command::RenderMesh(_) => "render-mesh",
        Command::Synth(_) => "synth",
        Command::View(_) => "view",
        Command::Weights(_) => "weights",
        Command::Completions { .. } => "completions",
    };
    lgaa_train::logging::init(&format!("lgaa {name}"));
    let result = match command {
        Command::Bench(a) => bench::main(a),
        Command::Data { command } => match data_cmd::main(command) {
            Ok(true) => Ok(()),
            Ok(false) => std::process::exit(1),
            Err(e) => Err(e),
        },
        Command::Generate(a) => generate_cmd::main(a),
        Command::Inspect(a) => inspect_cmd::main(a),
        Command::Metrics(a) => metrics_cmd::main(a),
        Command::Mesh(a) => mesh_cmd::main(a),
        Command::PrepShading(a) => prep_shading_cmd::main(a),
        Command::Render(a) => render_cmd::main(a),
        Command::RenderMesh(a) => render_mesh_cmd::main(a),
        Command::Synth(a) => synth_cmd::main(a),
        Command::View(a) => view_cmd::main(a),
        Command::Weights(a) => weights(a),
        Command::Completions { shell } => {
            completions(&shell);
            Ok(())
        }
    };
    if let Err(e) = result {
        eprintln!("lgaa: {e}");
        std::process::exit(2);
    }
}

fn completions(shell: &str) {
    use clap_complete::Shell;
    let shell = match shell {
        "zsh" => Shell::Zsh,
        "fish" => Shell::Fish,
        _ => Shell::Bash,
    };
    clap_complete::generate(shell, &mut Cli::command(), "lgaa", &mut std::io::stdout());
}

fn weights(a: WeightsArgs) -> Result<(), String> {
    let dir = a.dir.unwrap_or_else(lgaa_weights::default_weights_dir);
    let mut progress = |m: &str| tracing::info!("{m}");
    if a.what == "lpips" {
        lgaa_weights::lpips::setup_lpips(&dir, &mut progress).map_err(|e| e.to_string())?;
    } else {
        lgaa_clip::vocab::setup_clip_vocab(&dir, &mut progress).map_err(|e| e.to_string())?;
    }
    Ok(())
}
