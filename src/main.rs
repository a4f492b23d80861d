//! The `lgaa` command line.

mod bench;
mod bench_step;
mod generate_cmd;
mod inspect_cmd;
mod metrics_cmd;
mod prep_shading_cmd;
mod progress;
mod render_cmd;
mod synth_cmd;

const USAGE: &str = "usage: lgaa <command>

commands:
  bench ops|losses|render|step [--runs N] [--case NAME] [--device cpu|wgpu] [--config FILE]
                                       timings as JSON lines (median of N runs, 2 threads)
  generate --checkpoint DIR (--prompt TEXT | --image FILE.png) --out DIR [--steps 50] ...
                                       a 3D asset (MV images, .ply splats, turntable renders)
                                       from a trained checkpoint (`lgaa generate --help`)
  inspect FILE [--model mvdream|imagedream|idarb|vae] [--size paper|tiny] [--json]
                                       list a checkpoint's tensors (.safetensors, .pt, .ckpt)
                                       and, with --model, its matching/missing/extra keys
  metrics A.png B.png [--mask M.png]   PSNR, SSIM (3DGS, kornia), LPIPS (VGG, AlexNet) as JSON
  prep-shading --data DIR [--objects …] [--res 128] [--steps 200] [--threshold 35] ...
                                       recover per-instance lighting for the shading stage
                                       (`lgaa prep-shading --help`)
  render --splats IN.ply (--camera CAM.json | --orbit N) --out DIR [--size PX] ...
                                       render a .ply asset to PNG/EXR images (`lgaa render --help`)
  synth --out DIR --objects N [--res 512] [--seed S] [--supersample K] [--tar] [--env FILE]
                                       write a synthetic dataset in the G-Objaverse layout
  weights lpips|clip-vocab [--dir DIR] fetch and convert the pretrained LPIPS weights, or the
                                       CLIP tokenizer's vocabulary (from the open_clip_torch wheel)
                                       (default DIR: $LGAA_HOME/weights or ~/.cache/lgaa/weights)
";

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let result = match args.first().map(String::as_str) {
        Some("bench") => bench::main(&args[1..]),
        Some("weights") => weights(&args[1..]),
        Some("generate") => generate_cmd::main(&args[1..]),
        Some("inspect") => inspect_cmd::main(&args[1..]),
        Some("metrics") => metrics_cmd::main(&args[1..]),
        Some("render") => render_cmd::main(&args[1..]),
        Some("synth") => synth_cmd::main(&args[1..]),
        Some("prep-shading") => prep_shading_cmd::main(&args[1..]),
        Some("-h" | "--help") | None => {
            print!("{USAGE}");
            Ok(())
        }
        Some(other) => Err(format!("unknown command `{other}`\n\n{USAGE}")),
    };
    if let Err(e) = result {
        eprintln!("lgaa: {e}");
        std::process::exit(2);
    }
}

fn weights(args: &[String]) -> Result<(), String> {
    let what = args.first().map(String::as_str);
    if !matches!(what, Some("lpips" | "clip-vocab")) {
        return Err(format!(
            "usage: lgaa weights lpips|clip-vocab [--dir DIR]\n\n{USAGE}"
        ));
    }
    let dir = match args.get(1).map(String::as_str) {
        Some("--dir") => std::path::PathBuf::from(args.get(2).ok_or("--dir needs a path")?),
        Some(other) => return Err(format!("unknown option `{other}`")),
        None => lgaa_weights::default_weights_dir(),
    };
    let mut progress = |m: &str| eprintln!("lgaa weights: {m}");
    if what == Some("lpips") {
        lgaa_weights::lpips::setup_lpips(&dir, &mut progress).map_err(|e| e.to_string())?;
    } else {
        lgaa_clip::vocab::setup_clip_vocab(&dir, &mut progress).map_err(|e| e.to_string())?;
    }
    Ok(())
}
