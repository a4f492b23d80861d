//! `lgaa render`: renders a `.ply` splat asset (3DGS layout with the PBR properties, see
//! `lgaa_render::ply`) from G-Objaverse cameras or an orbit, and writes per view the colour,
//! albedo, metallic, roughness, alpha and normal PNGs and the depth and normal EXRs of
//! `lgaa_pipeline::output`.
//!
//! With `--env FILE.hdr|.exr`, also `NNN_shaded.png`: the rendered G-buffers relit by split-sum
//! shading under that lat-long environment (`lgaa_pipeline::output::relight`).
//!
//! Cameras are OpenCV (x right, y down, z forward) in a z-up world, as `lgaa_render::camera`.

use lgaa_pipeline::output::write_view;
use lgaa_render::{render, Camera, SplatAsset};
use std::path::PathBuf;

/// `lgaa render`'s options.
#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// 3DGS-layout .ply (albedo_*, metallic, roughness optional)
    #[arg(long, value_name = "IN.ply")]
    pub splats: PathBuf,
    /// A G-Objaverse view JSON (x, y, z, origin, x_fov, y_fov), or a JSON array of them
    #[arg(long, value_name = "CAM.json")]
    pub camera: Option<PathBuf>,
    /// N views at equal azimuth steps around the origin (z up), looking at it
    #[arg(long, value_name = "N")]
    pub orbit: Option<usize>,
    /// Created if missing; files NNN_{colour,albedo,metallic,roughness,alpha,normal}.png and
    /// NNN_{depth,normal}.exr and the camera NNN.json per view
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Image width and height
    #[arg(long, value_name = "PX", default_value_t = 256)]
    pub size: usize,
    /// Orbit elevation in degrees
    #[arg(
        long,
        value_name = "DEG",
        default_value_t = 20.0,
        allow_negative_numbers = true
    )]
    pub elevation: f64,
    /// Orbit camera distance
    #[arg(long, value_name = "R", default_value_t = 2.0)]
    pub radius: f64,
    /// Orbit field of view in degrees (G-Objaverse's 0.6911 rad)
    #[arg(long, value_name = "DEG", default_value_t = 39.6)]
    pub fov: f64,
    /// Colour under the splats in NNN_colour.png: white, black or R,G,B in [0, 1]
    #[arg(long, value_name = "white|black|R,G,B", default_value = "white", value_parser = parse_background)]
    pub background: [f64; 3],
    /// Relight the PBR buffers under this lat-long HDR environment: NNN_shaded.png
    #[arg(long, value_name = "FILE.hdr|.exr")]
    pub env: Option<PathBuf>,
    /// Face size of the environment's base cube (N/16 a power of two ≥ 4)
    #[arg(long, value_name = "N", default_value_t = 128)]
    pub env_res: usize,
}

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

/// The options checked against each other and their ranges.
pub fn parse(a: RenderArgs) -> Result<Args, String> {
    let RenderArgs {
        splats,
        camera,
        orbit,
        out,
        size,
        elevation,
        radius,
        fov,
        background,
        env,
        env_res,
    } = a;
    let cameras = match (camera, orbit) {
        (Some(_), Some(_)) => return Err("give either --camera or --orbit, not both".into()),
        (None, None) => return Err("one of --camera or --orbit is required".into()),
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

pub fn parse_background(v: &str) -> Result<[f64; 3], String> {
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
    cameras_from(
        &args.cameras,
        args.size,
        args.elevation,
        args.radius,
        args.fov,
    )
}

/// The cameras of `source`, `size`² pixels; an orbit at `elevation` and `fov` degrees, distance
/// `radius` (`lgaa render-mesh` uses the same cameras).
pub fn cameras_from(
    source: &CameraSource,
    s: usize,
    elevation: f64,
    radius: f64,
    fov: f64,
) -> Result<Vec<Camera>, String> {
    match source {
        CameraSource::Orbit(n) => (0..*n)
            .map(|v| {
                let azimuth = 2.0 * std::f64::consts::PI * v as f64 / *n as f64;
                Camera::orbit(
                    elevation.to_radians(),
                    azimuth,
                    radius,
                    fov.to_radians(),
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
    // Shown from 4 views on (a single still needs no bar).
    let mut progress = (cams.len() >= 4)
        .then(|| lgaa_progress::Progress::new("render", cams.len() as u64).with_unit("views"));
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
        if let Some(p) = &mut progress {
            p.inc(1, "");
        }
    }
    if let Some(p) = &mut progress {
        p.finish("");
    }
    Ok(files)
}

pub fn main(args: RenderArgs) -> Result<(), String> {
    let a = parse(args)?;
    let files = run(&a)?;
    tracing::info!("wrote {} files to {}", files.len(), a.out.display());
    Ok(())
}
