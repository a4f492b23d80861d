//! `lgaa render`: renders a `.ply` splat asset (3DGS layout with the PBR properties, see
//! `lgaa_render::ply`) from G-Objaverse cameras or an orbit, and writes per view the colour,
//! albedo, metallic, roughness, alpha and normal PNGs and the depth and normal EXRs of
//! `lgaa_pipeline::output`.
//!
//! With `--env FILE.hdr|.exr`, also `NNN_shaded.png`: the rendered G-buffers relit by split-sum
//! shading under that lat-long environment (`lgaa_pipeline::output::relight`).
//!
//! Cameras are OpenCV (x right, y down, z forward) in a z-up world, as `lgaa_render::camera`.

use crate::progress::Progress;
use lgaa_pipeline::output::write_view;
use lgaa_render::{render, Camera, SplatAsset};
use std::path::PathBuf;

pub const USAGE: &str = "usage: lgaa render --splats IN.ply (--camera CAM.json | --orbit N) --out DIR
                   [--size PX] [--elevation DEG] [--radius R] [--fov DEG] [--background white|black|R,G,B]
                   [--env FILE.hdr|.exr [--env-res 128]]

  --splats IN.ply    3DGS-layout .ply (albedo_*, metallic, roughness optional)
  --camera CAM.json  a G-Objaverse view JSON (x, y, z, origin, x_fov, y_fov), or a JSON array of them
  --orbit N          N views at equal azimuth steps around the origin (z up), looking at it
  --size PX          image width and height (default 256)
  --elevation DEG    orbit elevation (default 20)
  --radius R         orbit camera distance (default 2.0)
  --fov DEG          orbit field of view (default 39.6, G-Objaverse's 0.6911 rad)
  --background       colour under the splats in NNN_colour.png (default white)
  --env FILE         relight the PBR buffers under this lat-long HDR environment: NNN_shaded.png
  --env-res N        face size of the environment's base cube (default 128; N/16 a power of two ≥ 4)
  --out DIR          created if missing; files NNN_{colour,albedo,metallic,roughness,alpha,normal}.png
                     and NNN_{depth,normal}.exr per view
";

/// The parsed command line.
#[derive(Debug)]
pub struct Args {
    pub splats: PathBuf,
    pub cameras: CameraSource,
    pub size: usize,
    pub elevation: f64,
    pub radius: f64,
    pub fov: f64,
    pub background: [f64; 3],
    pub out: PathBuf,
    pub env: Option<PathBuf>,
    pub env_res: usize,
}

#[derive(Debug)]
pub enum CameraSource {
    Json(PathBuf),
    Orbit(usize),
}

fn number<T: std::str::FromStr>(flag: &str, v: Option<&String>) -> Result<T, String> {
    let v = v.ok_or_else(|| format!("{flag} needs a value"))?;
    v.parse()
        .map_err(|_| format!("{flag}: `{v}` is not a valid number"))
}

pub fn parse(args: &[String]) -> Result<Args, String> {
    let (mut splats, mut camera, mut orbit, mut out) = (None, None, None, None);
    let (mut size, mut elevation, mut radius, mut fov) = (256usize, 20.0f64, 2.0f64, 39.6f64);
    let mut background = [1.0; 3];
    let (mut env, mut env_res) = (None, 128usize);
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--splats" => splats = Some(PathBuf::from(it.next().ok_or("--splats needs a path")?)),
            "--camera" => camera = Some(PathBuf::from(it.next().ok_or("--camera needs a path")?)),
            "--orbit" => orbit = Some(number::<usize>("--orbit", it.next())?),
            "--out" => out = Some(PathBuf::from(it.next().ok_or("--out needs a directory")?)),
            "--size" => size = number("--size", it.next())?,
            "--elevation" => elevation = number("--elevation", it.next())?,
            "--radius" => radius = number("--radius", it.next())?,
            "--fov" => fov = number("--fov", it.next())?,
            "--background" => {
                background = parse_background(it.next().ok_or("--background needs a value")?)?
            }
            "--env" => env = Some(PathBuf::from(it.next().ok_or("--env needs a file")?)),
            "--env-res" => env_res = number("--env-res", it.next())?,
            "-h" | "--help" => return Err(USAGE.to_string()),
            other => return Err(format!("unknown option `{other}`\n\n{USAGE}")),
        }
    }
    let splats = splats.ok_or_else(|| format!("--splats is required\n\n{USAGE}"))?;
    let out = out.ok_or_else(|| format!("--out is required\n\n{USAGE}"))?;
    let cameras = match (camera, orbit) {
        (Some(_), Some(_)) => return Err("give either --camera or --orbit, not both".into()),
        (None, None) => return Err(format!("one of --camera or --orbit is required\n\n{USAGE}")),
        (Some(p), None) => CameraSource::Json(p),
        (None, Some(0)) => return Err("--orbit needs at least 1 view".into()),
        (None, Some(n)) => CameraSource::Orbit(n),
    };
    if !(1..=8192).contains(&size) {
        return Err(format!("--size {size}: expected 1 to 8192 pixels"));
    }
    if !(fov > 0.0 && fov < 180.0) {
        return Err(format!("--fov {fov}: expected degrees in (0, 180)"));
    }
    if !(radius > 0.0 && radius.is_finite()) {
        return Err(format!("--radius {radius}: expected a positive distance"));
    }
    if !(elevation.abs() <= 90.0) {
        return Err(format!(
            "--elevation {elevation}: expected degrees in [-90, 90]"
        ));
    }
    Ok(Args {
        splats,
        cameras,
        size,
        elevation,
        radius,
        fov,
        background,
        out,
        env,
        env_res,
    })
}

fn parse_background(v: &str) -> Result<[f64; 3], String> {
    match v {
        "white" => Ok([1.0; 3]),
        "black" => Ok([0.0; 3]),
        _ => {
            let c: Vec<f64> = v
                .split(',')
                .map(|x| x.trim().parse::<f64>())
                .collect::<Result<_, _>>()
                .map_err(|_| bad_bg(v))?;
            match c.as_slice() {
                [r, g, b] if c.iter().all(|x| (0.0..=1.0).contains(x)) => Ok([*r, *g, *b]),
                _ => Err(bad_bg(v)),
            }
        }
    }
}

fn bad_bg(v: &str) -> String {
    format!("--background `{v}`: expected white, black or R,G,B with values in [0, 1]")
}

pub fn cameras(args: &Args) -> Result<Vec<Camera>, String> {
    let s = args.size;
    match &args.cameras {
        CameraSource::Orbit(n) => (0..*n)
            .map(|v| {
                let azimuth = 2.0 * std::f64::consts::PI * v as f64 / *n as f64;
                Camera::orbit(
                    args.elevation.to_radians(),
                    azimuth,
                    args.radius,
                    args.fov.to_radians(),
                    s,
                    s,
                )
                .map_err(|e| e.to_string())
            })
            .collect(),
        CameraSource::Json(path) => {
            let text =
                std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
            let v: serde_json::Value = serde_json::from_str(&text)
                .map_err(|e| format!("{}: not valid JSON: {e}", path.display()))?;
            let views = match &v {
                serde_json::Value::Array(a) if a.is_empty() => {
                    return Err(format!("{}: the camera array is empty", path.display()))
                }
                serde_json::Value::Array(a) => a.iter().collect(),
                _ => vec![&v],
            };
            views
                .iter()
                .enumerate()
                .map(|(i, c)| {
                    Camera::from_gobjaverse_value(c, s, s)
                        .map_err(|e| format!("{} (camera {i}): {e}", path.display()))
                })
                .collect()
        }
    }
}

/// Renders and writes every view; returns the files written.
pub fn run(args: &Args) -> Result<Vec<PathBuf>, String> {
    let asset = SplatAsset::read_ply(&args.splats).map_err(|e| e.to_string())?;
    let splats = asset
        .to_splats(&args.background)
        .map_err(|e| format!("{}: {e}", args.splats.display()))?;
    let cams = cameras(args)?;
    let env = match &args.env {
        None => None,
        Some(p) => {
            let opts = lgaa_shading::EnvOptions {
                resolution: args.env_res,
                ..Default::default()
            };
            opts.levels().map_err(|e| format!("--env-res: {e}"))?;
            Some(lgaa_shading::EnvLight::load(p, &opts).map_err(|e| e.to_string())?)
        }
    };
    std::fs::create_dir_all(&args.out)
        .map_err(|e| format!("creating {}: {e}", args.out.display()))?;
    let mut progress = Progress::new("render", "views", cams.len());
    let mut files = vec![];
    for (v, cam) in cams.iter().enumerate() {
        let img = render(&splats, std::slice::from_ref(cam))
            .pop()
            .ok_or("no image rendered")?;
        files.extend(write_view(&args.out, v, cam, &img).map_err(|e| e.to_string())?);
        if let Some(env) = &env {
            let p = args.out.join(format!("{v:03}_shaded.png"));
            let rgb = lgaa_pipeline::output::relight(&img, cam, env, args.background)
                .map_err(|e| e.to_string())?;
            image::RgbImage::from_raw(cam.width as u32, cam.height as u32, rgb)
                .ok_or("shaded image size")?
                .save(&p)
                .map_err(|e| format!("writing {}: {e}", p.display()))?;
            files.push(p);
        }
        progress.tick(v + 1);
    }
    progress.finish();
    Ok(files)
}

pub fn main(args: &[String]) -> Result<(), String> {
    let a = parse(args)?;
    let files = run(&a)?;
    eprintln!(
        "lgaa render: wrote {} files to {}",
        files.len(),
        a.out.display()
    );
    Ok(())
}
