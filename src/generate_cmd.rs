//! `lgaa generate`: a 3D asset from a prompt or an image with a trained LGAA checkpoint
//! (docs/architecture.md §7). Argument parsing only: the pipeline (the model rebuilt read-only
//! from the checkpoint, sampling, LGAA at t ≈ 150, decoding, the written files) is
//! `lgaa_pipeline::generate`, which uses no training code.

use lgaa_pipeline::conditioning::read_condition_image;
use lgaa_pipeline::Settings;
use lgaa_progress::Progress;
use std::path::PathBuf;

/// `lgaa generate`'s options.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "The CLIP vocabulary is fetched on first use (as `lgaa weights clip-vocab` does). --prompt needs a \
checkpoint over an MVDream prior (model.geometry_prior = \"mvdream\"), --image one over ImageDream \
(\"imagedream\")."
)]
pub struct GenerateArgs {
    /// An lgaa-train checkpoint (runs/NAME/checkpoints/step-NNNNNNNN), or a run or checkpoints
    /// directory (its newest checkpoint is used)
    #[arg(long, value_name = "DIR")]
    pub checkpoint: PathBuf,
    /// The text condition (CLIP, 77 tokens; longer prompts are truncated)
    #[arg(long, value_name = "TEXT", allow_hyphen_values = true)]
    pub prompt: Option<String>,
    /// An image condition (a checkpoint over an ImageDream prior)
    #[arg(long, value_name = "FILE.png")]
    pub image: Option<PathBuf>,
    /// Created if missing: mv_0..3.png, splats.ply, turntable/, generate.json
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// DDIM steps; LGAA runs at the step nearest t = 150
    #[arg(long, value_name = "N", default_value_t = 50)]
    pub steps: usize,
    /// Classifier-free guidance scale (default 7.5 for text, 5.0 for an image)
    #[arg(long, value_name = "G", allow_negative_numbers = true)]
    pub guidance: Option<f64>,
    /// The sampling noise; the same seed gives the same files
    #[arg(long, value_name = "S", default_value_t = 0)]
    pub seed: u64,
    /// Use this run config instead of the one stored in the checkpoint
    #[arg(long, value_name = "FILE.toml")]
    pub config: Option<PathBuf>,
    /// Turntable views rendered
    #[arg(long, value_name = "N", default_value_t = 8)]
    pub turntable: usize,
    /// Turntable image size
    #[arg(long, value_name = "PX", default_value_t = 256)]
    pub render_size: usize,
    /// Also run `lgaa mesh` on the result (with its MV images): OUT/mesh/ gets the watertight,
    /// textured mesh and its report
    #[arg(long)]
    pub mesh: bool,
    /// The mesh settings (default: the paper's, configs/mesh.toml; configs/mesh-tiny.toml for
    /// the CPU)
    #[arg(long, value_name = "FILE.toml", requires = "mesh")]
    pub mesh_config: Option<PathBuf>,
    /// Override a mesh setting: --mesh-set refine.steps=50 (repeatable)
    #[arg(long = "mesh-set", value_name = "KEY=VALUE", requires = "mesh")]
    pub mesh_set: Vec<String>,
}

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
    /// `Some((config, overrides))` with `--mesh`.
    pub mesh: Option<(Option<PathBuf>, Vec<String>)>,
}

#[derive(Debug)]
pub enum Condition {
    Prompt(String),
    Image(PathBuf),
}

/// The options checked against each other and their ranges.
pub fn parse(a: GenerateArgs) -> Result<Args, String> {
    let GenerateArgs {
        checkpoint,
        prompt,
        image,
        out,
        steps,
        guidance,
        seed,
        config,
        turntable,
        render_size,
        mesh,
        mesh_config,
        mesh_set,
    } = a;
    let condition = match (prompt, image) {
        (Some(_), Some(_)) => return Err("give either --prompt or --image, not both".into()),
        (None, None) => return Err("one of --prompt or --image is required".into()),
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
        mesh: mesh.then_some((mesh_config, mesh_set)),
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
    let mut bar = Progress::new("generate", args.steps as u64).with_unit("steps");
    lgaa_pipeline::generate::run(
        &args.checkpoint,
        args.config.as_deref(),
        &condition,
        &settings,
        &args.out,
        &mut |m| tracing::info!("{m}"),
        &mut |_, _| bar.inc(1, ""),
    )
    .map_err(|e| e.to_string())
    .inspect(|_| bar.finish(""))
}

pub fn main(args: GenerateArgs) -> Result<(), String> {
    let a = parse(args)?;
    let files = run(&a)?;
    tracing::info!("wrote {} files to {}", files.len(), a.out.display());
    if let Some((config, set)) = &a.mesh {
        mesh(&a.out, config.as_deref(), set)?;
    }
    Ok(())
}

/// `lgaa mesh --splats OUT/splats.ply --mv OUT --out OUT/mesh` on a generated asset.
fn mesh(
    out: &std::path::Path,
    config: Option<&std::path::Path>,
    set: &[String],
) -> Result<(), String> {
    let cfg = crate::mesh_cmd::load_config(config, set)?;
    let splats = out.join("splats.ply");
    let asset = lgaa_render::SplatAsset::read_ply(&splats).map_err(|e| e.to_string())?;
    let mv = if cfg.textures {
        Some(lgaa_mesh::texturing::load_mv(out).map_err(|e| e.to_string())?)
    } else {
        None
    };
    crate::mesh_cmd::run_and_write(
        &asset,
        &splats.display().to_string(),
        &cfg,
        mv.as_ref(),
        &out.join("mesh"),
        false,
    )
}
