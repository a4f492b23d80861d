//! `lgaa generate` end to end on a tiny checkpoint that a 2-step `lgaa-train` run of
//! configs/tiny.toml writes (in-process, `lgaa_train::cli::run`, on a small synthetic dataset):
//! every output is written with its size, the `.ply` holds one splat per pixel of the four views,
//! the same seed gives byte-identical files and another seed other ones; bad input (checkpoint
//! directory, parameters of another configuration, a prior checkpoint without a text tower,
//! prompts, images, options) fails with a message that names the problem, or — for the empty and
//! over-long prompts, which CLIP accepts — succeeds (with a warning for truncation). `--image`
//! runs on a tiny checkpoint over an ImageDream prior (`model.geometry_prior = "imagedream"`):
//! every output, guidance 5 by default, byte-identical for a seed, another image or seed gives
//! other files; text and image checkpoints refuse the other condition.
//! `lgaa mesh` turns a generated asset (noise, from 2 training steps) into a watertight genus-0
//! mesh, the same for the same splats.
//!
//! Needs the CLIP vocabulary (`lgaa weights clip-vocab`, or the reference venv's open_clip).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn base() -> PathBuf {
    std::env::temp_dir().join(format!("lgaa-generate-cli-{}", std::process::id()))
}

/// The run directory of a 2-step tiny training run (trained once per test binary).
fn run_dir() -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| train("run", &[]))
}

/// The same over an ImageDream geometry prior (`model.geometry_prior = "imagedream"`).
fn image_run_dir() -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| train("image-run", &["model.geometry_prior=\"imagedream\""]))
}

fn train(name: &str, extra: &[&str]) -> PathBuf {
    {
        let b = base();
        let run = b.join(name);
        let _ = std::fs::remove_dir_all(&run);
        let mut sets = vec![
            format!("run.out_dir=\"{}\"", run.display()),
            format!("data.root=\"{}\"", b.join(format!("data-{name}")).display()),
            "data.synth_objects=2".into(),
            "model.prior_checkpoint=\"random\"".into(),
            "model.text_encoder=\"none\"".into(),
            "data.captions=\"\"".into(),
            "data.synth_resolution=32".into(),
            "data.resolution=16".into(),
            "run.validate_every=0".into(),
            "run.max_steps=2".into(),
            "run.checkpoint_every=2".into(),
            "data.val_objects=0".into(),
        ];
        sets.extend(extra.iter().map(|s| s.to_string()));
        let mut args = vec![
            "--config".to_string(),
            root().join("configs/tiny.toml").display().to_string(),
        ];
        for s in sets {
            args.push("--set".into());
            args.push(s);
        }
        lgaa_train::cli::run(&args).unwrap_or_else(|e| panic!("lgaa-train: {e}"));
        run
    }
}

fn generate(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_lgaa"))
        .arg("generate")
        .args(args)
        .output()
        .unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// Runs generate with a prompt into `out` (4 DDIM steps, 2 turntable views of 24²).
fn prompt_run(out: &Path, prompt: &str, seed: &str, extra: &[&str]) -> Output {
    let ck = run_dir().display().to_string();
    let out = out.display().to_string();
    let mut a = vec![
        "--checkpoint",
        &ck,
        "--prompt",
        prompt,
        "--out",
        &out,
        "--steps",
        "4",
        "--seed",
        seed,
        "--turntable",
        "2",
        "--render-size",
        "24",
    ];
    a.extend_from_slice(extra);
    generate(&a)
}

fn ok(o: &Output) -> String {
    let e = stderr(o);
    assert!(o.status.success(), "lgaa generate failed:\n{e}");
    e
}

/// Every file under `dir`, relative, sorted, with its bytes.
fn files(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = vec![];
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((
                    p.strip_prefix(dir).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

fn png_size(p: &Path) -> (u32, u32) {
    image::image_dimensions(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn generate_writes_every_output_and_is_deterministic_for_a_seed() {
    let b = base();
    let (a, a2, c) = (b.join("seed3-a"), b.join("seed3-b"), b.join("seed4"));
    let log = ok(&prompt_run(&a, "a wooden chair", "3", &[]));
    assert!(log.contains("4/4"), "no progress bar:\n{log}");
    for k in 0..4 {
        assert_eq!(png_size(&a.join(format!("mv_{k}.png"))), (16, 16), "mv_{k}");
    }
    for k in 0..2 {
        for m in ["colour", "albedo", "metallic", "roughness", "normal"] {
            let p = a.join(format!("turntable/{k:03}_{m}.png"));
            assert_eq!(png_size(&p), (24, 24), "{}", p.display());
        }
    }
    let asset = lgaa_render::SplatAsset::read_ply(a.join("splats.ply")).unwrap();
    assert_eq!(
        asset.len(),
        4 * 16 * 16,
        "one splat per pixel of the 4 views"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("generate.json")).unwrap()).unwrap();
    // 4 steps: 751, 501, 251, 1; 251 is nearest to 150.
    assert_eq!(
        (
            summary["lgaa_timestep"].as_u64(),
            summary["lgaa_step"].as_u64()
        ),
        (Some(251), Some(2)),
        "{summary}"
    );

    ok(&prompt_run(&a2, "a wooden chair", "3", &[]));
    let (fa, fa2) = (files(&a), files(&a2));
    assert_eq!(
        fa.iter().map(|f| &f.0).collect::<Vec<_>>(),
        fa2.iter().map(|f| &f.0).collect::<Vec<_>>()
    );
    for ((name, x), (_, y)) in fa.iter().zip(&fa2) {
        assert!(
            x == y,
            "{} differs between two runs with seed 3",
            name.display()
        );
    }
    ok(&prompt_run(&c, "a wooden chair", "4", &[]));
    for f in ["mv_0.png", "splats.ply", "turntable/000_colour.png"] {
        assert_ne!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(c.join(f)).unwrap(),
            "{f}: seeds 3 and 4 gave the same file"
        );
    }
}

#[test]
fn empty_and_over_long_prompts_are_valid_as_in_clip() {
    let b = base();
    let log = ok(&prompt_run(&b.join("empty"), "", "1", &["--guidance", "2"]));
    assert!(!log.contains("truncated"), "{log}");
    let long = "a very detailed ornate antique wooden chair ".repeat(20);
    let log = ok(&prompt_run(&b.join("long"), &long, "1", &[]));
    assert!(
        log.contains("warning") && log.contains("truncated"),
        "no truncation warning:\n{log}"
    );
}

fn fails(o: &Output, needles: &[&str]) {
    let e = stderr(o);
    assert!(!o.status.success(), "expected a failure, got success:\n{e}");
    assert!(!e.contains("panicked"), "panic instead of an error:\n{e}");
    for n in needles {
        assert!(e.contains(n), "error lacks `{n}`:\n{e}");
    }
}

#[test]
fn bad_checkpoints_are_reported_by_name() {
    let b = base();
    let out = b.join("bad-out").display().to_string();
    let missing = b.join("no-such-dir").display().to_string();
    fails(
        &generate(&["--checkpoint", &missing, "--prompt", "x", "--out", &out]),
        &["no-such-dir", "no such directory"],
    );
    let empty = b.join("empty-dir");
    std::fs::create_dir_all(&empty).unwrap();
    let empty_s = empty.display().to_string();
    fails(
        &generate(&["--checkpoint", &empty_s, "--prompt", "x", "--out", &out]),
        &["empty-dir", "not an lgaa-train checkpoint"],
    );

    // The checkpoint's parameters against a model of another configuration (no Switcher).
    let ck = lgaa_train::CheckpointStore::new(run_dir().join("checkpoints"), 1)
        .list()
        .unwrap()
        .pop()
        .unwrap()
        .1;
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ck.join("state.json")).unwrap()).unwrap();
    let text = state["config"].as_str().unwrap();
    let other = b.join("no-switcher.toml");
    std::fs::write(&other, text.replace("switcher = true", "switcher = false")).unwrap();
    let ck_s = ck.display().to_string();
    let other_s = other.display().to_string();
    fails(
        &generate(&[
            "--checkpoint",
            &ck_s,
            "--config",
            &other_s,
            "--prompt",
            "x",
            "--out",
            &out,
        ]),
        &["does not fit", "unexpected `lgaa.switcher.0."],
    );

    // A checkpoint with one parameter missing.
    let cut = b.join("cut-checkpoint");
    std::fs::create_dir_all(&cut).unwrap();
    std::fs::copy(ck.join("state.json"), cut.join("state.json")).unwrap();
    let st = lgaa_tensor::safetensors::load(ck.join("params.safetensors")).unwrap();
    let dropped = st.tensors.keys().next().unwrap().clone();
    // Its optimizer moments go too, so the checkpoint is consistent and the model build is what
    // notices the missing parameter.
    let ot = lgaa_tensor::safetensors::load(ck.join("optim.safetensors")).unwrap();
    let moments: Vec<(&str, &lgaa_tensor::Tensor)> = ot
        .tensors
        .iter()
        .filter(|(k, _)| **k != format!("m.{dropped}") && **k != format!("v.{dropped}"))
        .map(|(k, v)| (k.as_str(), v))
        .collect();
    lgaa_tensor::safetensors::save(cut.join("optim.safetensors"), &moments, &ot.metadata).unwrap();
    let kept: Vec<(&str, &lgaa_tensor::Tensor)> = st
        .tensors
        .iter()
        .filter(|(k, _)| **k != dropped)
        .map(|(k, v)| (k.as_str(), v))
        .collect();
    lgaa_tensor::safetensors::save(cut.join("params.safetensors"), &kept, &Default::default())
        .unwrap();
    let cut_s = cut.display().to_string();
    fails(
        &generate(&["--checkpoint", &cut_s, "--prompt", "x", "--out", &out]),
        &["cut-checkpoint", &format!("missing `{dropped}`")],
    );

    // A prior checkpoint without OpenCLIP's text tower.
    let prior = b.join("prior-without-text.safetensors");
    let z = lgaa_tensor::Tensor::zeros(&[2], lgaa_tensor::DType::F32, &lgaa_tensor::Device::Cpu)
        .unwrap();
    lgaa_tensor::safetensors::save(
        &prior,
        &[("model.diffusion_model.time_embed.0.bias", &z)],
        &Default::default(),
    )
    .unwrap();
    let with_prior = b.join("with-prior.toml");
    let with_prior_text = text.replace(
        "prior_checkpoint = \"random\"",
        &format!("prior_checkpoint = \"{}\"", prior.display()),
    );
    assert_ne!(
        with_prior_text, text,
        "the run's config names no random priors"
    );
    std::fs::write(&with_prior, with_prior_text).unwrap();
    let wp = with_prior.display().to_string();
    fails(
        &generate(&[
            "--checkpoint",
            &ck_s,
            "--config",
            &wp,
            "--prompt",
            "x",
            "--out",
            &out,
        ]),
        &[
            "prior-without-text.safetensors",
            "no text encoder",
            "cond_stage_model.model.",
        ],
    );
}

#[test]
fn bad_images_and_options_are_reported_by_name() {
    let b = base();
    std::fs::create_dir_all(&b).unwrap();
    let ck = run_dir().display().to_string();
    let out = b.join("img-out").display().to_string();
    let with_image = |p: &Path| {
        let p = p.display().to_string();
        generate(&["--checkpoint", &ck, "--image", &p, "--out", &out])
    };
    let grey = b.join("grey.png");
    image::GrayImage::new(32, 32).save(&grey).unwrap();
    fails(&with_image(&grey), &["grey.png", "L8", "8-bit RGB or RGBA"]);
    let deep = b.join("rgb16.png");
    image::ImageBuffer::<image::Rgb<u16>, Vec<u16>>::new(32, 32)
        .save(&deep)
        .unwrap();
    fails(
        &with_image(&deep),
        &["rgb16.png", "Rgb16", "8-bit RGB or RGBA"],
    );
    let wide = b.join("wide.png");
    image::RgbImage::new(48, 32).save(&wide).unwrap();
    fails(&with_image(&wide), &["wide.png", "48×32", "square"]);
    let not_png = b.join("not-an-image.png");
    std::fs::write(&not_png, b"hello").unwrap();
    fails(&with_image(&not_png), &["not-an-image.png"]);
    // A valid image: refused, because the checkpoint's priors take no image prompt.
    let fine = b.join("fine.png");
    image::RgbaImage::new(32, 32).save(&fine).unwrap();
    fails(&with_image(&fine), &["fine.png", "ImageDream", "--prompt"]);
    // And a prompt for an ImageDream checkpoint.
    let ick = image_run_dir().display().to_string();
    fails(
        &generate(&["--checkpoint", &ick, "--prompt", "x", "--out", &out]),
        &["ImageDream", "--image"],
    );
    // Bad images are reported before anything is built, whatever the checkpoint.
    fails(
        &generate(&[
            "--checkpoint",
            &ick,
            "--image",
            &wide.display().to_string(),
            "--out",
            &out,
        ]),
        &["wide.png", "square"],
    );

    fails(
        &generate(&[
            "--checkpoint",
            &ck,
            "--prompt",
            "x",
            "--image",
            "a.png",
            "--out",
            &out,
        ]),
        &["either --prompt or --image"],
    );
    fails(
        &generate(&["--checkpoint", &ck, "--out", &out]),
        &["--prompt or --image"],
    );
    fails(
        &generate(&[
            "--checkpoint",
            &ck,
            "--prompt",
            "x",
            "--out",
            &out,
            "--steps",
            "0",
        ]),
        &["--steps 0"],
    );
    fails(
        &generate(&[
            "--checkpoint",
            &ck,
            "--prompt",
            "x",
            "--out",
            &out,
            "--guidance",
            "nan",
        ]),
        &["--guidance"],
    );
    fails(
        &generate(&[
            "--checkpoint",
            &ck,
            "--prompt",
            "x",
            "--out",
            &out,
            "--frobnicate",
        ]),
        &["unexpected argument '--frobnicate'"],
    );
}

/// A 40² RGBA test image: a disc of colour `c` on transparent (composited over white).
fn disc(path: &Path, c: [u8; 3]) {
    let img = image::RgbaImage::from_fn(40, 40, |x, y| {
        let (dx, dy) = (x as f64 - 19.5, y as f64 - 19.5);
        if dx * dx + dy * dy < 150.0 {
            image::Rgba([c[0], c[1], c[2], 255])
        } else {
            image::Rgba([0, 0, 0, 0])
        }
    });
    img.save(path).unwrap();
}

fn image_run(out: &Path, img: &Path, seed: &str) -> Output {
    let ck = image_run_dir().display().to_string();
    let (out, img) = (out.display().to_string(), img.display().to_string());
    generate(&[
        "--checkpoint",
        &ck,
        "--image",
        &img,
        "--out",
        &out,
        "--steps",
        "3",
        "--seed",
        seed,
        "--turntable",
        "1",
        "--render-size",
        "16",
    ])
}

#[test]
fn generate_from_an_image_writes_every_output_and_is_deterministic() {
    let b = base().join("image");
    std::fs::create_dir_all(&b).unwrap();
    let (red, blue) = (b.join("red.png"), b.join("blue.png"));
    disc(&red, [200, 30, 30]);
    disc(&blue, [30, 30, 200]);
    let (a, a2) = (b.join("red-a"), b.join("red-b"));
    let log = ok(&image_run(&a, &red, "2"));
    assert!(
        log.contains("imagedream") && log.contains("guidance 5"),
        "{log}"
    );
    for k in 0..4 {
        assert_eq!(png_size(&a.join(format!("mv_{k}.png"))), (16, 16), "mv_{k}");
    }
    for m in ["colour", "albedo", "metallic", "roughness", "normal"] {
        assert_eq!(
            png_size(&a.join(format!("turntable/000_{m}.png"))),
            (16, 16),
            "{m}"
        );
    }
    let asset = lgaa_render::SplatAsset::read_ply(a.join("splats.ply")).unwrap();
    assert_eq!(asset.len(), 4 * 16 * 16);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("generate.json")).unwrap()).unwrap();
    assert_eq!(summary["guidance"].as_f64(), Some(5.0), "{summary}");
    assert!(
        summary["image"].as_str().unwrap().ends_with("red.png"),
        "{summary}"
    );
    ok(&image_run(&a2, &red, "2"));
    let (fa, fa2) = (files(&a), files(&a2));
    assert_eq!(fa.len(), fa2.len());
    for ((name, x), (_, y)) in fa.iter().zip(&fa2) {
        assert!(
            x == y,
            "{} differs between two runs with seed 2",
            name.display()
        );
    }
    let (c, d) = (b.join("blue"), b.join("red-seed3"));
    ok(&image_run(&c, &blue, "2"));
    ok(&image_run(&d, &red, "3"));
    for other in [&c, &d] {
        for f in ["mv_0.png", "splats.ply"] {
            assert_ne!(
                std::fs::read(a.join(f)).unwrap(),
                std::fs::read(other.join(f)).unwrap(),
                "{f}: {} gave the same file",
                other.display()
            );
        }
    }
}

/// `lgaa mesh` on what `lgaa generate` writes: the 2-step checkpoint's splats are noise, yet the
/// geometry half succeeds, deterministically. With `rig.alpha_threshold = 0.5` about 15% of the
/// pixels of the 26 rig views still see opaque splats; the TSDF fuses them into ~650 components,
/// the clean-up keeps the few largest, and their convex hull, remeshed for 5 steps, is a closed
/// genus-0 surface whatever the splats are. (Had no view seen anything opaque, or the TSDF found
/// no surface, the run would have to fail naming `splats.ply` and the stage; it does not for this
/// seed, so this asserts the success specifically.) The texture half refines against the MV
/// images with the cameras generate.json records, and `generate --mesh` gives the same files as
/// `lgaa mesh --mv` on its output.
#[test]
fn mesh_of_a_generated_asset_is_watertight() {
    let b = base();
    let (gen, out, out2) = (b.join("mesh-gen"), b.join("mesh-out"), b.join("mesh-out2"));
    // `generate --mesh` runs the same post-processing on its own output, into gen/mesh/.
    let tiny = root().join("configs/mesh-tiny.toml");
    let sets = [
        "rig.size=64",
        "remesh.size=64",
        "remesh.iters=5",
        "uv.texture_size=128",
        "refine.steps=3",
    ];
    let mut extra = vec!["--mesh", "--mesh-config", tiny.to_str().unwrap()];
    for s in &sets {
        extra.extend(["--mesh-set", s]);
    }
    ok(&prompt_run(&gen, "a wooden chair", "3", &extra));
    let splats = gen.join("splats.ply");
    let mesh = |out: &Path| {
        Command::new(env!("CARGO_BIN_EXE_lgaa"))
            .args(["mesh", "--splats"])
            .arg(&splats)
            .arg("--out")
            .arg(out)
            .arg("--config")
            .arg(root().join("configs/mesh-tiny.toml"))
            .args(sets.iter().flat_map(|s| ["--set", s]))
            .arg("--mv")
            .arg(&gen)
            .env("RAYON_NUM_THREADS", "2")
            .output()
            .unwrap()
    };
    let o = mesh(&out);
    let e = stderr(&o);
    assert!(!e.contains("panicked"), "lgaa mesh panicked:\n{e}");
    assert!(o.status.success(), "lgaa mesh failed:\n{e}");
    assert!(e.contains("watertight true"), "{e}");
    let m = lgaa_mesh::ply::read_mesh(out.join("mesh.ply")).unwrap();
    let t = m.topology();
    assert!(t.is_watertight(), "{t:?}");
    assert_eq!(
        (t.euler(), t.components),
        (2, 1),
        "the remeshed hull is one sphere"
    );
    let j: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("mesh.json")).unwrap()).unwrap();
    assert_eq!(j["output"]["watertight"], true, "{j}");
    assert_eq!(j["output"]["V"].as_u64(), Some(m.vertices.len() as u64));
    assert_eq!(j["input"].as_str(), Some(splats.to_str().unwrap()));
    let covered = j["render"]["covered_fraction"].as_f64().unwrap();
    assert!(covered > 0.0 && covered < 1.0, "{covered}");
    // The texture half ran against the MV images and their cameras from generate.json: every
    // view was either used (3 refinement steps) or skipped by the mask guard, and said so.
    let g: serde_json::Value =
        serde_json::from_slice(&std::fs::read(gen.join("generate.json")).unwrap()).unwrap();
    assert_eq!(g["mv_cameras"].as_array().map(|a| a.len()), Some(4), "{g}");
    let r = &j["textures"]["refine"];
    assert_eq!(r["mask_iou"].as_array().map(|a| a.len()), Some(4), "{j}");
    let skipped = r["skipped_views"].as_array().unwrap().len();
    let steps = r["loss"].as_array().unwrap().len();
    assert!(skipped == 4 || steps == 3, "{r}");
    // Each skipped view is also a warning on the console.
    assert_eq!(e.matches("skipped: its splat mask").count(), skipped, "{e}");
    for f in ["albedo.png", "mr.png", "valid_mask.png"] {
        let img = image::open(out.join(f)).unwrap();
        assert_eq!((img.width(), img.height()), (128, 128), "{f}");
    }
    // The same splats give the same mesh.
    let o2 = mesh(&out2);
    assert!(o2.status.success(), "{}", stderr(&o2));
    assert!(
        std::fs::read(out.join("mesh.ply")).unwrap()
            == std::fs::read(out2.join("mesh.ply")).unwrap(),
        "two runs on the same splats gave different meshes"
    );
    for f in ["mesh.ply", "albedo.png", "mr.png"] {
        let a = std::fs::read(out.join(f)).unwrap();
        assert!(
            a == std::fs::read(out2.join(f)).unwrap(),
            "two runs gave different {f}"
        );
        assert!(
            a == std::fs::read(gen.join("mesh").join(f)).unwrap(),
            "generate --mesh and lgaa mesh --mv gave different {f}"
        );
    }
}
