//! `lgaa generate`: a 3D asset from a prompt or an image with a trained LGAA checkpoint
//! (docs/architecture.md §7). Argument parsing only: the pipeline (the model rebuilt read-only
//! from the checkpoint, sampling, LGAA at t ≈ 150, decoding, the written files) is
//! `lgaa_pipeline::generate`, which uses no training code.

use crate::progress::Progress;
use lgaa_pipeline::conditioning::read_condition_image;
use lgaa_pipeline::Settings;
use std::path::PathBuf;

pub const USAGE: &str =
    "usage: lgaa generate --checkpoint DIR (--prompt TEXT | --image FILE.png) --out DIR
                     [--steps 50] [--guidance 7.5] [--seed 0] [--config FILE.toml]
                     [--turntable 8] [--render-size 256]

  --checkpoint DIR   an lgaa-train checkpoint (runs/NAME/checkpoints/step-NNNNNNNN), or a run or
                     checkpoints directory (its newest checkpoint is used)
  --prompt TEXT      the text condition (CLIP, 77 tokens; longer prompts are truncated)
  --image FILE.png   an image condition (a checkpoint over an ImageDream prior)
  --out DIR          created if missing: mv_0..3.png, splats.ply, turntable/, generate.json
  --steps N          DDIM steps (default 50); LGAA runs at the step nearest t = 150
  --guidance G       classifier-free guidance scale (default 7.5 for text, 5.0 for an image)
  --seed S           the sampling noise (default 0); the same seed gives the same files
  --config FILE      use this run config instead of the one stored in the checkpoint
  --turntable N      turntable views rendered (default 8)
  --render-size PX   turntable image size (default 256)

The CLIP vocabulary comes from `lgaa weights clip-vocab`. --prompt needs a checkpoint over an
MVDream prior (model.geometry_prior = \"mvdream\"), --image one over ImageDream (\"imagedream\").
";

/// The parsed command line.
#[derive(Debug)]
pub struct Args {
    pub checkpoint: PathBuf,
    pub condition: Condition,
    pub out: PathBuf,
    pub steps: usize,
    pub guidance: Option<f64>,
    pub seed: u64,
    pub config: Option<PathBuf>,
    pub turntable: usize,
    pub render_size: usize,
}

#[derive(Debug)]
pub enum Condition {
    Prompt(String),
    Image(PathBuf),
}

fn number<T: std::str::FromStr>(flag: &str, v: Option<&String>) -> Result<T, String> {
    let v = v.ok_or_else(|| format!("{flag} needs a value"))?;
    v.parse()
        .map_err(|_| format!("{flag}: `{v}` is not a valid number"))
}

pub fn parse(args: &[String]) -> Result<Args, String> {
    let (mut checkpoint, mut prompt, mut image, mut out, mut config) =
        (None, None, None, None, None);
    let (mut steps, mut guidance, mut seed) = (50usize, None::<f64>, 0u64);
    let (mut turntable, mut render_size) = (8usize, 256usize);
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut path = |what: &str| {
            it.next()
                .map(PathBuf::from)
                .ok_or_else(|| format!("{a} needs {what}"))
        };
        match a.as_str() {
            "--checkpoint" => checkpoint = Some(path("a directory")?),
            "--image" => image = Some(path("a PNG file")?),
            "--out" => out = Some(path("a directory")?),
            "--config" => config = Some(path("a TOML file")?),
            "--prompt" => prompt = Some(it.next().ok_or("--prompt needs a text")?.clone()),
            "--steps" => steps = number("--steps", it.next())?,
            "--guidance" => guidance = Some(number("--guidance", it.next())?),
            "--seed" => seed = number("--seed", it.next())?,
            "--turntable" => turntable = number("--turntable", it.next())?,
            "--render-size" => render_size = number("--render-size", it.next())?,
            "-h" | "--help" => return Err(USAGE.to_string()),
            other => return Err(format!("unknown option `{other}`\n\n{USAGE}")),
        }
    }
    let checkpoint = checkpoint.ok_or_else(|| format!("--checkpoint is required\n\n{USAGE}"))?;
    let out = out.ok_or_else(|| format!("--out is required\n\n{USAGE}"))?;
    let condition = match (prompt, image) {
        (Some(_), Some(_)) => return Err("give either --prompt or --image, not both".into()),
        (None, None) => return Err(format!("one of --prompt or --image is required\n\n{USAGE}")),
        (Some(p), None) => Condition::Prompt(p),
        (None, Some(i)) => Condition::Image(i),
    };
    if !(1..=1000).contains(&steps) {
        return Err(format!(
            "--steps {steps}: expected 1 to 1000 (the schedule's training steps)"
        ));
    }
    if let Some(g) = guidance.filter(|g| !g.is_finite()) {
        return Err(format!("--guidance {g}: expected a finite number"));
    }
    if turntable == 0 {
        return Err("--turntable needs at least 1 view".into());
    }
    if !(1..=8192).contains(&render_size) {
        return Err(format!(
            "--render-size {render_size}: expected 1 to 8192 pixels"
        ));
    }
    Ok(Args {
        checkpoint,
        condition,
        out,
        steps,
        guidance,
        seed,
        config,
        turntable,
        render_size,
    })
}

/// Runs the command ([`lgaa_pipeline::generate::run`]); returns the files written.
pub fn run(args: &Args) -> Result<Vec<PathBuf>, String> {
    // The image is read and checked before anything is built.
    let condition = match &args.condition {
        Condition::Prompt(p) => lgaa_pipeline::Condition::Prompt(p.clone()),
        Condition::Image(path) => {
            let (rgb, side) = read_condition_image(path).map_err(|e| format!("--image {e}"))?;
            lgaa_pipeline::Condition::Image {
                path: path.clone(),
                rgb,
                side,
            }
        }
    };
    let settings = Settings {
        steps: args.steps,
        guidance: args.guidance,
        seed: args.seed,
        turntable: args.turntable,
        render_size: args.render_size,
    };
    let mut bar = Progress::new("generate", "steps", args.steps);
    lgaa_pipeline::generate::run(
        &args.checkpoint,
        args.config.as_deref(),
        &condition,
        &settings,
        &args.out,
        &mut |m| eprintln!("lgaa generate: {m}"),
        &mut |done, _| bar.tick(done),
    )
    .map_err(|e| e.to_string())
    .inspect(|_| bar.finish())
}

pub fn main(args: &[String]) -> Result<(), String> {
    let a = parse(args)?;
    let files = run(&a)?;
    eprintln!(
        "lgaa generate: wrote {} files to {}",
        files.len(),
        a.out.display()
    );
    Ok(())
}
