//! Pinhole cameras in the **OpenCV convention** (x right, y down, z forward), as the official 2DGS
//! rasterizer and the G-Objaverse camera files use them (docs/facts.md §5, §6).
//!
//! A [`Camera`] holds the world-to-camera rigid transform (`p_cam = R_cw · p_world + t_cw`), the
//! intrinsics `fx, fy, cx, cy` in pixels and the image size. Pixel `(i, j)` covers `[i, i+1) × [j, j+1)`
//! and its centre is `(i + 0.5, j + 0.5)` (docs/facts.md §6), so the principal point of a centred camera is
//! `(W/2, H/2)`: the optical axis passes through the corner shared by the four middle pixels of an
//! even-sized image.
//!
//! Everything is f64: cameras are few, and the rasterizer works in f64 internally.

use glam::{DMat3, DMat4, DVec2, DVec3, DVec4};
use lgaa_tensor::{Error, Result};

/// A pinhole camera: world-to-camera `R_cw, t_cw`, intrinsics in pixels, image size.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// World-to-camera rotation (rows are the camera axes expressed in world coordinates).
    pub r_cw: DMat3,
    /// World-to-camera translation: `p_cam = r_cw · p_world + t_cw`.
    pub t_cw: DVec3,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: usize,
    pub height: usize,
}

/// The depth range of the shap-e camera format (its depth images are fixed-point over `[0, 5]`).
pub const GOBJAVERSE_MAX_DEPTH: f64 = 5.0;
/// The shap-e camera format's version in G-Objaverse's view files.
pub const GOBJAVERSE_FORMAT_VERSION: u64 = 6;

/// Tolerance on `RᵀR = I` for rotations given by the user: loose enough for 6-digit JSON files.
const ORTHONORMAL_TOL: f64 = 1e-3;

fn check_finite(op: &'static str, what: &str, v: f64) -> Result<()> {
    if !v.is_finite() {
        return Err(Error::arg(
            op,
            format!("{what} is {v}, expected a finite number"),
        ));
    }
    Ok(())
}

fn check_rotation(op: &'static str, r: &DMat3) -> Result<()> {
    for (i, v) in r.to_cols_array().iter().enumerate() {
        check_finite(op, &format!("rotation element {i} (column-major)"), *v)?;
    }
    let e = r.transpose() * *r - DMat3::IDENTITY;
    let worst = e.to_cols_array().iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if worst > ORTHONORMAL_TOL {
        return Err(Error::arg(
            op,
            format!(
                "rotation is not orthonormal: max |RᵀR − I| = {worst:.3e} > {ORTHONORMAL_TOL:e}"
            ),
        ));
    }
    Ok(())
}

impl Camera {
    /// A camera from its parts, validated: finite values, non-zero focal lengths, a rotation that is
    /// orthonormal (to 1e-3), and an image of at least 1×1.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        r_cw: DMat3,
        t_cw: DVec3,
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        width: usize,
        height: usize,
    ) -> Result<Camera> {
        const OP: &str = "Camera::new";
        check_rotation(OP, &r_cw)?;
        for (name, v) in [
            ("t_cw.x", t_cw.x),
            ("t_cw.y", t_cw.y),
            ("t_cw.z", t_cw.z),
            ("fx", fx),
            ("fy", fy),
            ("cx", cx),
            ("cy", cy),
        ] {
            check_finite(OP, name, v)?;
        }
        if fx == 0.0 || fy == 0.0 {
            return Err(Error::arg(
                OP,
                format!("focal lengths must be non-zero, got fx {fx}, fy {fy}"),
            ));
        }
        if width == 0 || height == 0 {
            return Err(Error::arg(
                OP,
                format!("image size must be at least 1×1, got {width}×{height}"),
            ));
        }
        Ok(Camera {
            r_cw,
            t_cw,
            fx,
            fy,
            cx,
            cy,
            width,
            height,
        })
    }

    /// A centred camera (principal point `(W/2, H/2)`) with the given horizontal and vertical fields
    /// of view in radians: `fx = (W/2) / tan(fov_x/2)`.
    pub fn from_fov(
        r_cw: DMat3,
        t_cw: DVec3,
        fov_x: f64,
        fov_y: f64,
        width: usize,
        height: usize,
    ) -> Result<Camera> {
        for (name, fov) in [("fov_x", fov_x), ("fov_y", fov_y)] {
            if !(fov > 0.0 && fov < std::f64::consts::PI) {
                return Err(Error::arg(
                    "Camera::from_fov",
                    format!("{name} = {fov} rad, expected in (0, π)"),
                ));
            }
        }
        let fx = 0.5 * width as f64 / (0.5 * fov_x).tan();
        let fy = 0.5 * height as f64 / (0.5 * fov_y).tan();
        Camera::new(
            r_cw,
            t_cw,
            fx,
            fy,
            0.5 * width as f64,
            0.5 * height as f64,
            width,
            height,
        )
    }

    /// A camera from its camera-to-world pose: the columns of `r_c2w` are the camera's x (right),
    /// y (down) and z (forward) axes in world coordinates, `centre` its position.
    pub fn from_pose(
        r_c2w: DMat3,
        centre: DVec3,
        fov_x: f64,
        fov_y: f64,
        width: usize,
        height: usize,
    ) -> Result<Camera> {
        let r_cw = r_c2w.transpose();
        Camera::from_fov(r_cw, -(r_cw * centre), fov_x, fov_y, width, height)
    }

    /// A camera on a sphere of `radius` around the origin of a **z-up world**, looking at the origin:
    /// position `radius · (cos e cos a, cos e sin a, sin e)` for elevation `e` ∈ [−π/2, π/2] and
    /// azimuth `a` (radians). The image's x axis is horizontal (`(−sin a, cos a, 0)`, which is also the
    /// limit at the poles, so top and bottom views are well defined) and its y axis points down.
    /// The same field of view is used horizontally and vertically in pixels (`fx = fy`).
    pub fn orbit(
        elevation: f64,
        azimuth: f64,
        radius: f64,
        fov_x: f64,
        width: usize,
        height: usize,
    ) -> Result<Camera> {
        const OP: &str = "Camera::orbit";
        for (name, v) in [
            ("elevation", elevation),
            ("azimuth", azimuth),
            ("radius", radius),
            ("fov_x", fov_x),
        ] {
            check_finite(OP, name, v)?;
        }
        if radius <= 0.0 {
            return Err(Error::arg(
                OP,
                format!("radius must be positive, got {radius}"),
            ));
        }
        if elevation.abs() > std::f64::consts::FRAC_PI_2 + 1e-12 {
            return Err(Error::arg(
                OP,
                format!("elevation {elevation} rad outside [−π/2, π/2]"),
            ));
        }
        let (se, ce) = elevation.sin_cos();
        let (sa, ca) = azimuth.sin_cos();
        let centre = radius * DVec3::new(ce * ca, ce * sa, se);
        let forward = -centre / radius;
        // forward × z_up, normalised, in closed form (valid at the poles too).
        let right = DVec3::new(-sa, ca, 0.0);
        // x × y = z for a right-handed camera, so y = z × x; it points down for cameras above the object.
        let down = forward.cross(right);
        let r_c2w = DMat3::from_cols(right, down, forward);
        let fx = 0.5 * width as f64 / (0.5 * fov_x).tan();
        let r_cw = r_c2w.transpose();
        Camera::new(
            r_cw,
            -(r_cw * centre),
            fx,
            fx,
            0.5 * width as f64,
            0.5 * height as f64,
            width,
            height,
        )
    }

    /// A camera from a G-Objaverse view JSON (shap-e format, docs/facts.md §5): `x`, `y`, `z`, `origin` are the
    /// columns of the camera-to-world matrix of an OpenCV camera in a z-up world, `x_fov` and `y_fov` are
    /// in radians. `width, height` is the size to render at (the files describe 512² images, the
    /// intrinsics scale with the size). Other fields (`bbox`, `scale`, `max_depth`) are ignored.
    pub fn from_gobjaverse_json(text: &str, width: usize, height: usize) -> Result<Camera> {
        const OP: &str = "Camera::from_gobjaverse_json";
        let v: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| Error::arg(OP, format!("not valid JSON: {e}")))?;
        Camera::from_gobjaverse_value(&v, width, height)
    }

    /// As [`Camera::from_gobjaverse_json`], from an already parsed JSON value.
    pub fn from_gobjaverse_value(
        v: &serde_json::Value,
        width: usize,
        height: usize,
    ) -> Result<Camera> {
        const OP: &str = "Camera::from_gobjaverse_json";
        let obj = v
            .as_object()
            .ok_or_else(|| Error::arg(OP, "expected a JSON object"))?;
        let num = |key: &str, x: &serde_json::Value| -> Result<f64> {
            let f = x.as_f64().ok_or_else(|| {
                Error::arg(OP, format!("field `{key}`: expected a number, found {x}"))
            })?;
            check_finite(OP, &format!("field `{key}`"), f)?;
            Ok(f)
        };
        let field = |key: &str| -> Result<&serde_json::Value> {
            obj.get(key)
                .ok_or_else(|| Error::arg(OP, format!("missing field `{key}`")))
        };
        let vec3 = |key: &str| -> Result<DVec3> {
            let a = field(key)?.as_array().ok_or_else(|| {
                Error::arg(OP, format!("field `{key}`: expected an array of 3 numbers"))
            })?;
            if a.len() != 3 {
                return Err(Error::arg(
                    OP,
                    format!("field `{key}`: expected 3 numbers, found {}", a.len()),
                ));
            }
            Ok(DVec3::new(
                num(&format!("{key}[0]"), &a[0])?,
                num(&format!("{key}[1]"), &a[1])?,
                num(&format!("{key}[2]"), &a[2])?,
            ))
        };
        let (x, y, z, origin) = (vec3("x")?, vec3("y")?, vec3("z")?, vec3("origin")?);
        let x_fov = num("x_fov", field("x_fov")?)?;
        let y_fov = num("y_fov", field("y_fov")?)?;
        Camera::from_pose(
            DMat3::from_cols(x, y, z),
            origin,
            x_fov,
            y_fov,
            width,
            height,
        )
    }

    /// The G-Objaverse (shap-e) view JSON of this camera, which [`Camera::from_gobjaverse_value`]
    /// reads back: the camera-to-world columns `x`, `y`, `z`, `origin`, the fields of view `x_fov`,
    /// `y_fov` in radians, and the format's fixed fields (`bbox` [−0.5, 0.5]³, `scale` 1,
    /// `max_depth` 5, `format_version` 6). The format has no principal point: it describes centred
    /// cameras, which every camera this project makes is.
    pub fn to_gobjaverse_value(&self) -> serde_json::Value {
        let c2w = self.r_cw.transpose();
        let v = |x: DVec3| serde_json::json!([x.x, x.y, x.z]);
        let fov_x = 2.0 * (0.5 * self.width as f64 / self.fx).atan();
        let fov_y = 2.0 * (0.5 * self.height as f64 / self.fy).atan();
        serde_json::json!({
            "x": v(c2w.x_axis), "y": v(c2w.y_axis), "z": v(c2w.z_axis), "origin": v(self.centre()),
            "x_fov": fov_x, "y_fov": fov_y,
            "bbox": [[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]], "scale": 1.0,
            "max_depth": GOBJAVERSE_MAX_DEPTH, "format_version": GOBJAVERSE_FORMAT_VERSION,
        })
    }

    /// The camera centre in world coordinates.
    pub fn centre(&self) -> DVec3 {
        -(self.r_cw.transpose() * self.t_cw)
    }

    /// The camera-to-world 4×4 (OpenCV axes).
    pub fn camera_to_world(&self) -> DMat4 {
        let r = self.r_cw.transpose();
        DMat4::from_cols(
            r.x_axis.extend(0.0),
            r.y_axis.extend(0.0),
            r.z_axis.extend(0.0),
            self.centre().extend(1.0),
        )
    }

    /// The world-to-camera 4×4.
    pub fn world_to_camera(&self) -> DMat4 {
        let r = self.r_cw;
        DMat4::from_cols(
            r.x_axis.extend(0.0),
            r.y_axis.extend(0.0),
            r.z_axis.extend(0.0),
            DVec4::from((self.t_cw, 1.0)),
        )
    }

    pub fn to_camera(&self, p_world: DVec3) -> DVec3 {
        self.r_cw * p_world + self.t_cw
    }

    /// Continuous pixel coordinates of a world point (`None` at or behind the camera plane).
    pub fn project(&self, p_world: DVec3) -> Option<DVec2> {
        let p = self.to_camera(p_world);
        if p.z <= 0.0 {
            return None;
        }
        Some(DVec2::new(
            self.fx * p.x / p.z + self.cx,
            self.fy * p.y / p.z + self.cy,
        ))
    }

    /// The world point at camera depth `z` on the ray through continuous pixel coordinates `(u, v)`
    /// (pixel centres at `i + 0.5`): the inverse of [`Camera::project`].
    pub fn unproject(&self, u: f64, v: f64, z: f64) -> DVec3 {
        let p_cam = DVec3::new((u - self.cx) / self.fx * z, (v - self.cy) / self.fy * z, z);
        self.r_cw.transpose() * (p_cam - self.t_cw)
    }

    /// Whether two cameras render images of the same size (required to stack views).
    pub fn same_size(&self, other: &Camera) -> bool {
        self.width == other.width && self.height == other.height
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn close(a: DVec2, b: DVec2, tol: f64, what: &str) {
        assert!(
            (a - b).abs().max_element() < tol,
            "{what}: got {a:?}, expected {b:?}"
        );
    }

    #[test]
    fn orbit_camera_projects_origin_to_image_centre() {
        for &(e, a) in &[
            (0.0, 0.0),
            (0.3, 1.0),
            (-0.5, -2.0),
            (PI / 2.0, 0.7),
            (-PI / 2.0, 3.0),
        ] {
            let cam = Camera::orbit(e, a, 2.0, 0.69, 64, 48).unwrap();
            close(
                cam.project(DVec3::ZERO).unwrap(),
                DVec2::new(32.0, 24.0),
                1e-9,
                &format!("elevation {e}, azimuth {a}"),
            );
            assert!((cam.centre().length() - 2.0).abs() < 1e-12, "orbit radius");
        }
    }

    #[test]
    fn orbit_camera_axes_are_opencv_right_down_forward_in_z_up_world() {
        // Camera on +x looking at the origin.
        let cam = Camera::orbit(0.0, 0.0, 2.0, 0.69, 64, 64).unwrap();
        let c = cam.project(DVec3::new(0.0, 0.0, 0.3)).unwrap();
        assert!(
            c.y < 32.0,
            "world up must land above the centre (smaller v), got v = {}",
            c.y
        );
        // Facing −x with z up, the right-hand side is +y (forward × up = (−1,0,0) × (0,0,1) = (0,1,0)).
        let r = cam.project(DVec3::new(0.0, 0.3, 0.0)).unwrap();
        assert!(
            r.x > 32.0,
            "world +y must land right of centre for azimuth 0, got u = {}",
            r.x
        );
        assert!(cam.r_cw.determinant() > 0.0, "camera must be right-handed");
    }

    #[test]
    fn point_right_in_camera_x_lands_at_larger_u_and_down_at_larger_v() {
        let cam = Camera::orbit(0.4, 0.9, 2.0, 0.69, 32, 32).unwrap();
        let c2w = cam.r_cw.transpose();
        let p0 = cam.project(DVec3::ZERO).unwrap();
        let px = cam.project(0.1 * c2w.x_axis).unwrap();
        let py = cam.project(0.1 * c2w.y_axis).unwrap();
        assert!(
            px.x > p0.x && (px.y - p0.y).abs() < 1e-9,
            "camera +x: {px:?} vs centre {p0:?}"
        );
        assert!(
            py.y > p0.y && (py.x - p0.x).abs() < 1e-9,
            "camera +y: {py:?} vs centre {p0:?}"
        );
        // Exact pinhole value: offset fx · 0.1 / depth.
        close(
            px - p0,
            DVec2::new(cam.fx * 0.1 / 2.0, 0.0),
            1e-9,
            "pinhole offset",
        );
    }

    #[test]
    fn unproject_inverts_project() {
        let cam = Camera::orbit(0.2, -0.4, 1.7, 0.8, 40, 30).unwrap();
        let p = DVec3::new(0.1, -0.2, 0.15);
        let uv = cam.project(p).unwrap();
        let z = cam.to_camera(p).z;
        assert!((cam.unproject(uv.x, uv.y, z) - p).length() < 1e-12);
    }

    #[test]
    fn from_fov_gives_gobjaverse_focal_length() {
        // docs/facts.md §5: fx = 1422.222 px at 1024 for a FoV of 0.6911 rad.
        let cam = Camera::from_fov(
            DMat3::IDENTITY,
            DVec3::new(0.0, 0.0, 2.0),
            0.6911,
            0.6911,
            1024,
            1024,
        )
        .unwrap();
        assert!((cam.fx - 1422.222).abs() < 0.5, "fx = {}", cam.fx);
    }

    #[test]
    fn gobjaverse_json_gives_c2w_columns_and_fov() {
        // A camera at (0, −2, 0) looking along +y in a z-up world: x right = +x, y down = −z, z = +y.
        let json = r#"{"x":[1,0,0],"y":[0,0,-1],"z":[0,1,0],"origin":[0,-2,0],"x_fov":0.6911,"y_fov":0.6911,
                       "bbox":[[-0.5,-0.5,-0.5],[0.5,0.5,0.5]]}"#;
        let cam = Camera::from_gobjaverse_json(json, 512, 512).unwrap();
        close(
            cam.project(DVec3::ZERO).unwrap(),
            DVec2::new(256.0, 256.0),
            1e-9,
            "origin",
        );
        assert!(
            cam.project(DVec3::new(0.0, 0.0, 0.2)).unwrap().y < 256.0,
            "world up lands above centre"
        );
        assert!(
            cam.project(DVec3::new(0.2, 0.0, 0.0)).unwrap().x > 256.0,
            "world +x lands right"
        );
        assert!((cam.centre() - DVec3::new(0.0, -2.0, 0.0)).length() < 1e-12);
        assert!(
            (cam.fx - 1422.222 / 2.0).abs() < 0.3,
            "fx at 512 = {}",
            cam.fx
        );
    }

    #[test]
    fn gobjaverse_json_errors_name_the_field() {
        let cases = [
            (
                r#"{"y":[0,0,-1],"z":[0,1,0],"origin":[0,-2,0],"x_fov":0.7,"y_fov":0.7}"#,
                "missing field `x`",
            ),
            (
                r#"{"x":[1,0],"y":[0,0,-1],"z":[0,1,0],"origin":[0,-2,0],"x_fov":0.7,"y_fov":0.7}"#,
                "`x`: expected 3 numbers",
            ),
            (
                r#"{"x":[1,0,0],"y":[0,0,-1],"z":[0,1,0],"origin":[0,"a",0],"x_fov":0.7,"y_fov":0.7}"#,
                "origin[1]",
            ),
            (
                r#"{"x":[1,0,0],"y":[0,0,-1],"z":[0,1,0],"origin":[0,-2,0],"y_fov":0.7}"#,
                "missing field `x_fov`",
            ),
            (
                r#"{"x":[1,0,0],"y":[0,0,-1],"z":[0,1,0],"origin":[0,-2,0],"x_fov":null,"y_fov":0.7}"#,
                "x_fov",
            ),
            (
                r#"{"x":[1,0,0],"y":[0,0,-1],"z":[0,2,0],"origin":[0,-2,0],"x_fov":0.7,"y_fov":0.7}"#,
                "orthonormal",
            ),
            (r#"[1,2]"#, "JSON object"),
            (r#"{"x":"#, "not valid JSON"),
        ];
        for (json, needle) in cases {
            let e = Camera::from_gobjaverse_json(json, 8, 8)
                .unwrap_err()
                .to_string();
            assert!(
                e.contains(needle),
                "error for {json} should mention {needle:?}, got: {e}"
            );
        }
        // NaN cannot be written in JSON; it reaches us through the Value API.
        let v = serde_json::json!({"x":[1,0,0],"y":[0,0,-1],"z":[0,1,0],"origin":[0,-2,0],"x_fov":0.7,"y_fov":0.7});
        let mut bad = v.clone();
        bad["x_fov"] = serde_json::Value::from(f64::INFINITY); // serde_json stores non-finite as null
        let e = Camera::from_gobjaverse_value(&bad, 8, 8)
            .unwrap_err()
            .to_string();
        assert!(e.contains("x_fov"), "{e}");
        assert!(Camera::from_gobjaverse_value(&v, 8, 8).is_ok());
    }

    #[test]
    fn invalid_cameras_are_rejected() {
        let r = DMat3::IDENTITY;
        let t = DVec3::new(0.0, 0.0, 2.0);
        assert!(Camera::new(r, t, f64::NAN, 1.0, 0.0, 0.0, 4, 4)
            .unwrap_err()
            .to_string()
            .contains("fx"));
        assert!(Camera::new(r, t, 0.0, 1.0, 0.0, 0.0, 4, 4).is_err());
        assert!(Camera::new(r, t, 1.0, 1.0, 0.0, 0.0, 0, 4).is_err());
        assert!(Camera::from_fov(r, t, 0.0, 0.5, 4, 4).is_err());
        assert!(Camera::orbit(0.0, 0.0, -1.0, 0.5, 4, 4).is_err());
    }
}
