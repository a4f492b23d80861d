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
use std::path::{Path, PathBuf};

/// `lgaa render`'s options.
#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// 3DGS-layout .ply (albedo_*, metallic, roughness optional)
    #[arg(long, value_name = "IN.ply")]
    pub splats: PathBuf,
    /// Created if missing; files NNN_{colour,albedo,metallic,roughness,alpha,normal}.png and
    /// NNN_{depth,normal}.exr and the camera NNN.json per view
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    #[command(flatten)]
    pub view: ViewOptions,
}

/// The cameras and the lighting `lgaa render` and `lgaa render-mesh` share.
#[derive(clap::Args, Debug, Clone)]
pub struct ViewOptions {
    /// A G-Objaverse view JSON (x, y, z, origin, x_fov, y_fov), or a JSON array of them
    #[arg(long, value_name = "CAM.json")]
    pub camera: Option<PathBuf>,
    /// N views at equal azimuth steps around the origin (z up), looking at it
    #[arg(long, value_name = "N")]
    pub orbit: Option<usize>,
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
    /// Colour under the object in NNN_colour.png and NNN_shaded.png: white, black or R,G,B in
    /// [0, 1]
    #[arg(long, value_name = "white|black|R,G,B", default_value = "white", value_parser = parse_background)]
    pub background: [f64; 3],
    /// Relight the PBR buffers under this lat-long HDR environment: NNN_shaded.png
    #[arg(long, value_name = "FILE.hdr|.exr")]
    pub env: Option<PathBuf>,
    /// Face size of the environment's base cube (N/16 a power of two ≥ 4)
    #[arg(long, value_name = "N", default_value_t = 128)]
    pub env_res: usize,
}

/// The checked views: the cameras, the background and the preprocessed environment.
pub struct Views {
    pub cameras: Vec<Camera>,
    pub background: [f64; 3],
    pub env: Option<lgaa_shading::EnvLight>,
}

impl ViewOptions {
    /// Checks the options against each other and their ranges, builds the cameras and loads the
    /// environment (turned by `rotate_env_deg` about world z).
    pub fn resolve(&self, rotate_env_deg: f64) -> Result<Views, String> {
        let (size, fov, radius, elevation) = (self.size, self.fov, self.radius, self.elevation);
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
        let cameras = match (&self.camera, self.orbit) {
            (Some(_), Some(_)) => return Err("give either --camera or --orbit, not both".into()),
            (None, None) => return Err("one of --camera or --orbit is required".into()),
            (Some(p), None) => json_cameras(p, size)?,
            (None, Some(0)) => return Err("--orbit needs at least 1 view".into()),
            (None, Some(n)) => (0..n)
                .map(|v| {
                    let azimuth = 2.0 * std::f64::consts::PI * v as f64 / n as f64;
                    Camera::orbit(
                        elevation.to_radians(),
                        azimuth,
                        radius,
                        fov.to_radians(),
                        size,
                        size,
                    )
                    .map_err(|e| e.to_string())
                })
                .collect::<Result<_, _>>()?,
        };
        let env = match &self.env {
            None => None,
            Some(p) => {
                let opts = lgaa_shading::EnvOptions {
                    resolution: self.env_res,
                    ..Default::default()
                };
                opts.levels().map_err(|e| format!("--env-res: {e}"))?;
                let env = lgaa_shading::EnvLight::load(p, &opts).map_err(|e| e.to_string())?;
                Some(env.rotated_about_z(rotate_env_deg.to_radians()))
            }
        };
        Ok(Views {
            cameras,
            background: self.background,
            env,
        })
    }
}

/// The cameras of a G-Objaverse view JSON (one view or an array), `size`² pixels.
fn json_cameras(path: &Path, size: usize) -> Result<Vec<Camera>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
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
            Camera::from_gobjaverse_value(c, size, size)
                .map_err(|e| format!("{} (camera {i}): {e}", path.display()))
        })
        .collect()
}

/// Renders every view with `render` and writes its files into `out` (and `NNN_shaded.png` with an
/// environment), with a progress bar named `name` from 4 views on; returns the files written.
pub fn write_views(
    out: &Path,
    name: &'static str,
    views: &Views,
    mut render: impl FnMut(usize, &Camera) -> Result<lgaa_render::ViewImages, String>,
) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(out).map_err(|e| format!("creating {}: {e}", out.display()))?;
    let cams = &views.cameras;
    // A single still needs no bar.
    let mut progress = (cams.len() >= 4)
        .then(|| lgaa_progress::Progress::new(name, cams.len() as u64).with_unit("views"));
    let mut files = vec![];
    for (v, cam) in cams.iter().enumerate() {
        let img = render(v, cam)?;
        files.extend(write_view(out, v, cam, &img).map_err(|e| e.to_string())?);
        if let Some(env) = &views.env {
            let p = out.join(format!("{v:03}_shaded.png"));
            let rgb = lgaa_pipeline::output::relight(&img, cam, env, views.background)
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

/// Renders and writes every view; returns the files written.
pub fn run(args: &RenderArgs) -> Result<Vec<PathBuf>, String> {
    let views = args.view.resolve(0.0)?;
    let asset = SplatAsset::read_ply(&args.splats).map_err(|e| e.to_string())?;
    let splats = asset
        .to_splats(&views.background)
        .map_err(|e| format!("{}: {e}", args.splats.display()))?;
    write_views(&args.out, "render", &views, |_, cam| {
        render(&splats, std::slice::from_ref(cam))
            .pop()
            .ok_or_else(|| "no image rendered".to_string())
    })
}

pub fn main(a: RenderArgs) -> Result<(), String> {
    let files = run(&a)?;
    tracing::info!("wrote {} files to {}", files.len(), a.out.display());
    Ok(())
}
