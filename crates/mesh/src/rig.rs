//! The camera rig the geometry stages see the splats through, and its renders.
//!
//! The paper renders "along circular camera paths at elevations of [10°, 15°, 20°] around each
//! instance, along with additional top and bottom views". It leaves the rest open; our defaults
//! (each a [`RigSettings`] field, recorded in `mesh.json`):
//!
//! - 24 azimuths per ring (15° steps, the spacing of the G-Objaverse ring), starting at azimuth 0;
//!   the top view at elevation +90° and the bottom view at −90° (`Camera::orbit` is defined at the
//!   poles). 74 views in all; `configs/mesh-tiny.toml` uses 8 azimuths (26 views).
//! - Camera distance 2.0 and field of view 0.6911 rad (39.6°), as `lgaa generate` and G-Objaverse.
//! - 512² images (256² in the tiny config).
//!
//! Per view the renders keep straight (un-premultiplied) albedo, metallic and roughness, alpha,
//! depth and the unit world normal. Depth is the **median** depth by default (the depth of the splat
//! at which transmittance crosses 0.5, which 2DGS uses for bounded objects) or the expected depth
//! `Σ w·d / α`; either way it is set to 0 (no depth) where alpha < 0.5, as 2DGS's bounded mesh
//! extraction does, so half-transparent fringes do not carve the volume.

use lgaa_render::{Camera, SplatAsset, Splats};
use lgaa_tensor::{Error, Result};
use serde::{Deserialize, Serialize};

/// Which rendered depth the TSDF fuses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DepthKind {
    /// The hit depth of the splat at which transmittance crosses 0.5.
    #[default]
    Median,
    /// `Σ w·d / α`.
    Expected,
}

/// The rig: rings of cameras around the origin plus optional poles, all looking at the origin.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigSettings {
    /// Ring elevations in degrees.
    pub elevations_deg: Vec<f64>,
    /// Cameras per ring, at equal azimuth steps from 0.
    pub azimuths: usize,
    /// A camera straight above (+90°).
    pub top: bool,
    /// A camera straight below (−90°).
    pub bottom: bool,
    /// Camera distance from the origin.
    pub radius: f64,
    /// Horizontal (= vertical) field of view in radians.
    pub fov: f64,
    /// Image width and height in pixels.
    pub size: usize,
    pub depth: DepthKind,
    /// Pixels with alpha below this get depth 0 (and count as background).
    pub alpha_threshold: f64,
}

impl Default for RigSettings {
    fn default() -> Self {
        RigSettings {
            elevations_deg: vec![10.0, 15.0, 20.0],
            azimuths: 24,
            top: true,
            bottom: true,
            radius: 2.0,
            fov: 0.6911,
            size: 512,
            depth: DepthKind::Median,
            alpha_threshold: 0.5,
        }
    }
}

impl RigSettings {
    /// Checks every field; errors name it (`rig.<field>`).
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, why: String| {
            Err(Error::arg("mesh config", format!("rig.{field}: {why}")))
        };
        if let Some(e) = self.elevations_deg.iter().find(|e| !(e.abs() <= 90.0)) {
            return bad(
                "elevations_deg",
                format!("{e} is outside [-90, 90] degrees"),
            );
        }
        if self.elevations_deg.is_empty() && self.azimuths > 0 {
            return bad("elevations_deg", "no rings although azimuths > 0".into());
        }
        if !self.elevations_deg.is_empty() && self.azimuths == 0 {
            return bad("azimuths", "0 cameras per ring".into());
        }
        if self.view_count() == 0 {
            return bad("azimuths", "the rig has no cameras".into());
        }
        if !(self.radius > 0.0 && self.radius.is_finite()) {
            return bad(
                "radius",
                format!("{} is not a positive distance", self.radius),
            );
        }
        if !(self.fov > 0.0 && self.fov < std::f64::consts::PI) {
            return bad("fov", format!("{} rad is outside (0, π)", self.fov));
        }
        if !(1..=8192).contains(&self.size) {
            return bad("size", format!("{} is outside 1 to 8192 pixels", self.size));
        }
        if !(self.alpha_threshold > 0.0 && self.alpha_threshold < 1.0) {
            return bad(
                "alpha_threshold",
                format!("{} is outside (0, 1)", self.alpha_threshold),
            );
        }
        Ok(())
    }

    /// Number of cameras.
    pub fn view_count(&self) -> usize {
        self.elevations_deg.len() * self.azimuths + self.top as usize + self.bottom as usize
    }

    /// The cameras at `size` pixels: ring by ring (azimuth `2π·k/azimuths`), then top, then bottom.
    pub fn cameras_at(&self, size: usize) -> Result<Vec<Camera>> {
        let mut cams = Vec::with_capacity(self.view_count());
        for e in &self.elevations_deg {
            for k in 0..self.azimuths {
                let az = 2.0 * std::f64::consts::PI * k as f64 / self.azimuths as f64;
                cams.push(Camera::orbit(
                    e.to_radians(),
                    az,
                    self.radius,
                    self.fov,
                    size,
                    size,
                )?);
            }
        }
        for (on, e) in [(self.top, 90.0f64), (self.bottom, -90.0)] {
            if on {
                cams.push(Camera::orbit(
                    e.to_radians(),
                    0.0,
                    self.radius,
                    self.fov,
                    size,
                    size,
                )?);
            }
        }
        Ok(cams)
    }

    /// [`RigSettings::cameras_at`] at the configured size.
    pub fn cameras(&self) -> Result<Vec<Camera>> {
        self.cameras_at(self.size)
    }
}

/// One rig render, every map `H·W` row-major (channels planar).
#[derive(Clone, Debug)]
pub struct RigView {
    pub camera: Camera,
    /// `[3, H, W]` straight albedo (0 where alpha is 0).
    pub albedo: Vec<f32>,
    pub metallic: Vec<f32>,
    pub roughness: Vec<f32>,
    pub alpha: Vec<f32>,
    /// Planar camera depth, 0 where alpha < the threshold.
    pub depth: Vec<f32>,
    /// `[3, H, W]` unit world normal (0 where nothing is rendered).
    pub normal: Vec<f32>,
}

impl RigView {
    /// The albedo as interleaved RGB8 (what the TSDF integrates as colour).
    pub fn albedo_rgb8(&self) -> Vec<u8> {
        let hw = self.alpha.len();
        (0..hw)
            .flat_map(|i| (0..3).map(move |c| (c, i)))
            .map(|(c, i)| (self.albedo[c * hw + i].clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect()
    }

    /// Pixels with depth.
    pub fn covered(&self) -> usize {
        self.depth.iter().filter(|d| **d > 0.0).count()
    }
}

/// The renderer's splats of an asset, checked for the geometry stages: not empty, every value
/// finite (the renderer's own check, which names the splat and field), some opacity. `source`
/// names the asset in errors.
pub fn prepare_splats(asset: &SplatAsset, source: &str) -> Result<Splats> {
    if asset.is_empty() {
        return Err(Error::arg(
            "mesh",
            format!("{source}: the splat set is empty"),
        ));
    }
    if asset.opacity.iter().all(|o| *o <= 0.0) {
        return Err(Error::arg(
            "mesh",
            format!("{source}: every splat is fully transparent (opacity 0)"),
        ));
    }
    // Features: colour (over black: unused here), albedo, metallic, roughness.
    asset
        .to_splats(&[0.0; 3])
        .map_err(|e| Error::arg("mesh", format!("{source}: {e}")))
}

/// Renders the splats from `cameras` (one renderer call per view, so memory stays one view's worth);
/// `tick` is called after each view.
/// `splats` as [`prepare_splats`] makes them (features colour, albedo, metallic, roughness).
pub fn render_views(
    splats: &Splats,
    cameras: &[Camera],
    settings: &RigSettings,
    mut tick: impl FnMut(),
) -> Result<Vec<RigView>> {
    let mut views = Vec::with_capacity(cameras.len());
    for cam in cameras {
        let img = lgaa_render::render(splats, std::slice::from_ref(cam))
            .pop()
            .ok_or_else(|| Error::arg("rig", "the renderer returned no image"))?;
        let hw = img.width * img.height;
        let ch = |c: usize| &img.features[c * hw..(c + 1) * hw];
        let straight = |c: usize| -> Vec<f32> {
            ch(c)
                .iter()
                .zip(&img.alpha)
                .map(|(f, a)| if *a > 0.0 { (f / a) as f32 } else { 0.0 })
                .collect()
        };
        let mut albedo = Vec::with_capacity(3 * hw);
        for c in 3..6 {
            albedo.extend(straight(c));
        }
        let depth_src = match settings.depth {
            DepthKind::Median => &img.median_depth,
            DepthKind::Expected => &img.depth,
        };
        let depth = depth_src
            .iter()
            .zip(&img.alpha)
            .map(|(d, a)| {
                if *a >= settings.alpha_threshold {
                    *d as f32
                } else {
                    0.0
                }
            })
            .collect();
        let mut normal = vec![0.0f32; 3 * hw];
        for i in 0..hw {
            let n = [0, 1, 2].map(|c| img.normal_world[c * hw + i]);
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            if len > 0.0 {
                for c in 0..3 {
                    normal[c * hw + i] = (n[c] / len) as f32;
                }
            }
        }
        views.push(RigView {
            camera: *cam,
            albedo,
            metallic: straight(6),
            roughness: straight(7),
            alpha: img.alpha.iter().map(|a| *a as f32).collect(),
            depth,
            normal,
        });
        tick();
    }
    Ok(views)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_rig_has_the_paper_rings_and_poles() {
        let rig = RigSettings::default();
        rig.validate().unwrap();
        let cams = rig.cameras_at(8).unwrap();
        assert_eq!(cams.len(), 74);
        // Every camera sits at the radius and looks at the origin (the origin projects to the
        // principal point).
        for (i, c) in cams.iter().enumerate() {
            assert!((c.centre().length() - 2.0).abs() < 1e-12, "camera {i}");
            let p = c.to_camera(glam::DVec3::ZERO);
            assert!(p.x.abs() < 1e-12 && p.y.abs() < 1e-12 && (p.z - 2.0).abs() < 1e-12);
        }
        // Ring k's elevation: asin(z / r).
        let elev = |c: &Camera| (c.centre().z / 2.0).asin().to_degrees();
        assert!((elev(&cams[0]) - 10.0).abs() < 1e-9);
        assert!((elev(&cams[24]) - 15.0).abs() < 1e-9);
        assert!((elev(&cams[48]) - 20.0).abs() < 1e-9);
        assert!((elev(&cams[72]) - 90.0).abs() < 1e-6);
        assert!((elev(&cams[73]) + 90.0).abs() < 1e-6);
    }

    #[test]
    fn bad_rig_fields_are_named() {
        let e = RigSettings {
            azimuths: 0,
            ..Default::default()
        }
        .validate()
        .unwrap_err();
        assert!(e.to_string().contains("rig.azimuths"), "{e}");
        let e = RigSettings {
            fov: f64::NAN,
            ..Default::default()
        }
        .validate()
        .unwrap_err();
        assert!(e.to_string().contains("rig.fov"), "{e}");
        let e = RigSettings {
            elevations_deg: vec![95.0],
            ..Default::default()
        }
        .validate()
        .unwrap_err();
        assert!(e.to_string().contains("rig.elevations_deg"), "{e}");
    }
}
