//! Pinhole camera with radial-tangential distortion, and stereo rigs.

use nalgebra::{
    Isometry3, Matrix2, Matrix3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector2,
    Vector3,
};

use crate::error::CameraError;

/// Radial-tangential ("plumb bob", OpenCV `k1 k2 p1 p2`) distortion coefficients.
///
/// On normalised coordinates `(x, y)` with `r^2 = x^2 + y^2`:
/// `x_d = x (1 + k1 r^2 + k2 r^4) + 2 p1 x y + p2 (r^2 + 2 x^2)`,
/// `y_d = y (1 + k1 r^2 + k2 r^4) + p1 (r^2 + 2 y^2) + 2 p2 x y`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct RadialTangential {
    /// Second-order radial coefficient.
    pub k1: f64,
    /// Fourth-order radial coefficient.
    pub k2: f64,
    /// First tangential coefficient.
    pub p1: f64,
    /// Second tangential coefficient.
    pub p2: f64,
}

impl RadialTangential {
    /// `true` when all coefficients are zero (an ideal pinhole).
    #[must_use]
    pub fn is_zero(&self) -> bool {
        self.k1 == 0.0 && self.k2 == 0.0 && self.p1 == 0.0 && self.p2 == 0.0
    }

    /// Distorts normalised coordinates.
    #[must_use]
    pub fn distort(&self, xn: Vector2<f64>) -> Vector2<f64> {
        let (x, y) = (xn.x, xn.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
        Vector2::new(
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// Jacobian of [`Self::distort`] with respect to the normalised coordinates.
    #[must_use]
    pub fn distort_jacobian(&self, xn: Vector2<f64>) -> Matrix2<f64> {
        let (x, y) = (xn.x, xn.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
        let d_radial = 2.0 * self.k1 + 4.0 * self.k2 * r2; // d radial / d(r2) * 2
        let dxx = radial + x * d_radial * x + 2.0 * self.p1 * y + 6.0 * self.p2 * x;
        let dxy = x * d_radial * y + 2.0 * self.p1 * x + 2.0 * self.p2 * y;
        let dyx = y * d_radial * x + 2.0 * self.p1 * x + 2.0 * self.p2 * y;
        let dyy = radial + y * d_radial * y + 6.0 * self.p1 * y + 2.0 * self.p2 * x;
        Matrix2::new(dxx, dxy, dyx, dyy)
    }

    /// Inverts [`Self::distort`] by Gauss-Newton; `None` if it does not converge to 1e-12.
    #[must_use]
    pub fn undistort(&self, xd: Vector2<f64>) -> Option<Vector2<f64>> {
        if !(xd.x.is_finite() && xd.y.is_finite()) {
            return None;
        }
        if self.is_zero() {
            return Some(xd);
        }
        let mut x = xd;
        for _ in 0..50 {
            let residual = self.distort(x) - xd;
            if residual.norm_squared() < 1e-24 {
                return Some(x);
            }
            let step = self.distort_jacobian(x).lu().solve(&residual)?;
            x -= step;
            if !(x.x.is_finite() && x.y.is_finite()) {
                return None;
            }
        }
        ((self.distort(x) - xd).norm_squared() < 1e-20).then_some(x)
    }
}

/// A pinhole camera with radial-tangential distortion.
///
/// Camera frame: z forward, x right, y down. Pixel `(u, v)` = (column, row), with the
/// centre of the top-left pixel at `(0, 0)`.
///
/// ```
/// use nalgebra::{Point2, Point3};
/// use sensor_types::PinholeCamera;
/// let cam = PinholeCamera::d455_like();
/// let px = cam.project(&Point3::new(0.5, -0.2, 2.0)).unwrap();
/// let ray = cam.unproject(&px).unwrap();
/// assert!((ray * 2.0 - Point3::new(0.5, -0.2, 2.0).coords).norm() < 1e-9);
/// ```
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct PinholeCamera {
    /// Image width in pixels.
    pub width: usize,
    /// Image height in pixels.
    pub height: usize,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Lens distortion (zero for an ideal pinhole).
    pub distortion: RadialTangential,
}

impl Default for PinholeCamera {
    fn default() -> Self {
        Self::d455_like()
    }
}

impl PinholeCamera {
    /// An ideal 640 x 480 camera with RealSense D455-like intrinsics (fx = fy = 386 px).
    #[must_use]
    pub fn d455_like() -> Self {
        Self::ideal(640, 480, 386.0, 386.0, 319.5, 239.5)
    }

    /// An ideal (undistorted) pinhole camera.
    #[must_use]
    pub fn ideal(width: usize, height: usize, fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Self {
            width,
            height,
            fx,
            fy,
            cx,
            cy,
            distortion: RadialTangential::default(),
        }
    }

    /// Checks that the parameters describe a usable camera.
    pub fn validate(&self) -> Result<(), CameraError> {
        let finite = [
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            self.distortion.k1,
            self.distortion.k2,
            self.distortion.p1,
            self.distortion.p2,
        ]
        .iter()
        .all(|v| v.is_finite());
        if self.width == 0 || self.height == 0 {
            return Err(CameraError::EmptyImage {
                width: self.width,
                height: self.height,
            });
        }
        if !finite || self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(CameraError::InvalidIntrinsics {
                fx: self.fx,
                fy: self.fy,
                cx: self.cx,
                cy: self.cy,
            });
        }
        Ok(())
    }

    /// The same camera with its image scaled by `factor` (e.g. 0.25 for quick tests).
    #[must_use]
    pub fn scaled(&self, factor: f64) -> Self {
        let w = ((self.width as f64) * factor).round().max(1.0) as usize;
        let h = ((self.height as f64) * factor).round().max(1.0) as usize;
        Self {
            width: w,
            height: h,
            fx: self.fx * factor,
            fy: self.fy * factor,
            cx: (self.cx + 0.5) * factor - 0.5,
            cy: (self.cy + 0.5) * factor - 0.5,
            distortion: self.distortion,
        }
    }

    /// Projects a point in the camera frame to a (distorted) pixel; `None` if `z <= 0`
    /// or not finite. The pixel may lie outside the image: see [`Self::contains`].
    #[must_use]
    pub fn project(&self, p_c: &Point3<f64>) -> Option<Point2<f64>> {
        if !(p_c.z > 0.0 && p_c.x.is_finite() && p_c.y.is_finite() && p_c.z.is_finite()) {
            return None;
        }
        let xd = self
            .distortion
            .distort(Vector2::new(p_c.x / p_c.z, p_c.y / p_c.z));
        Some(Point2::new(
            self.fx * xd.x + self.cx,
            self.fy * xd.y + self.cy,
        ))
    }

    /// The ray through a (distorted) pixel, scaled so that its z component is 1:
    /// the point at depth `z` is `z * ray`. `None` if undistortion fails.
    #[must_use]
    pub fn unproject(&self, pixel: &Point2<f64>) -> Option<Vector3<f64>> {
        let xd = Vector2::new((pixel.x - self.cx) / self.fx, (pixel.y - self.cy) / self.fy);
        let xn = self.distortion.undistort(xd)?;
        Some(Vector3::new(xn.x, xn.y, 1.0))
    }

    /// The 3D point of a pixel with depth `z_m` (along the optical axis) in the camera frame.
    #[must_use]
    pub fn unproject_depth(&self, pixel: &Point2<f64>, z_m: f64) -> Option<Point3<f64>> {
        self.unproject(pixel).map(|r| Point3::from(r * z_m))
    }

    /// Maps a distorted pixel to the pixel an ideal camera with the same `fx, fy, cx, cy` sees.
    #[must_use]
    pub fn undistort_pixel(&self, pixel: &Point2<f64>) -> Option<Point2<f64>> {
        let r = self.unproject(pixel)?;
        Some(Point2::new(
            self.fx * r.x + self.cx,
            self.fy * r.y + self.cy,
        ))
    }

    /// `true` if the pixel lies inside the image (pixel centres from 0 to size - 1,
    /// plus half a pixel of border).
    #[must_use]
    pub fn contains(&self, pixel: &Point2<f64>) -> bool {
        pixel.x >= -0.5
            && pixel.y >= -0.5
            && pixel.x < self.width as f64 - 0.5
            && pixel.y < self.height as f64 - 0.5
    }
}

/// Two cameras and the pose of the right one in the left one's frame.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct StereoRig {
    /// Left (reference) camera.
    pub left: PinholeCamera,
    /// Right camera.
    pub right: PinholeCamera,
    /// Pose of the right camera in the left camera frame (`p_l = t_l_r * p_r`).
    pub t_l_r: Isometry3<f64>,
}

impl StereoRig {
    /// A rectified rig: two identical cameras, the right one `baseline_m` along the left's +x.
    #[must_use]
    pub fn rectified(camera: PinholeCamera, baseline_m: f64) -> Self {
        Self {
            left: camera,
            right: camera,
            t_l_r: Isometry3::from_parts(
                Translation3::new(baseline_m, 0.0, 0.0),
                nalgebra::UnitQuaternion::identity(),
            ),
        }
    }

    /// A rig from the two cameras' poses in a common body frame (EuRoC `T_BS`).
    #[must_use]
    pub fn from_body_poses(
        left: PinholeCamera,
        t_b_l: &Isometry3<f64>,
        right: PinholeCamera,
        t_b_r: &Isometry3<f64>,
    ) -> Self {
        Self {
            left,
            right,
            t_l_r: t_b_l.inverse() * t_b_r,
        }
    }

    /// Distance between the two optical centres, metres.
    #[must_use]
    pub fn baseline_m(&self) -> f64 {
        self.t_l_r.translation.vector.norm()
    }
}

/// The camera's pose in the body frame for a forward-looking camera `offset_m` ahead of the
/// body origin: camera z = body x, camera x = -body y, camera y = -body z.
#[must_use]
pub fn forward_camera_t_b_c(offset_m: f64) -> Isometry3<f64> {
    let r = Matrix3::from_columns(&[-Vector3::y(), -Vector3::z(), Vector3::x()]);
    Isometry3::from_parts(
        Translation3::new(offset_m, 0.0, 0.0),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn euroc_cam0() -> PinholeCamera {
        PinholeCamera {
            width: 752,
            height: 480,
            fx: 458.654,
            fy: 457.296,
            cx: 367.215,
            cy: 248.375,
            distortion: RadialTangential {
                k1: -0.28340811,
                k2: 0.07395907,
                p1: 0.00019359,
                p2: 1.76187114e-05,
            },
        }
    }

    #[test]
    fn ideal_projection_matches_formula() {
        let cam = PinholeCamera::d455_like();
        let px = cam.project(&Point3::new(1.0, 2.0, 4.0)).unwrap();
        assert!((px.x - (386.0 * 0.25 + 319.5)).abs() < 1e-12);
        assert!((px.y - (386.0 * 0.5 + 239.5)).abs() < 1e-12);
        assert!(cam.project(&Point3::new(1.0, 2.0, 0.0)).is_none());
        assert!(cam.project(&Point3::new(1.0, 2.0, -1.0)).is_none());
        assert!(cam.project(&Point3::new(f64::NAN, 2.0, 1.0)).is_none());
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let d = euroc_cam0().distortion;
        let x = Vector2::new(0.31, -0.22);
        let j = d.distort_jacobian(x);
        let h = 1e-7;
        for k in 0..2 {
            let mut e = Vector2::zeros();
            e[k] = h;
            let num = (d.distort(x + e) - d.distort(x - e)) / (2.0 * h);
            assert!(
                (num - j.column(k)).norm() < 1e-6,
                "column {k}: {num} vs {}",
                j.column(k)
            );
        }
    }

    #[test]
    fn undistort_pixel_moves_corners_outwards_for_barrel() {
        let cam = euroc_cam0();
        let p = cam.undistort_pixel(&Point2::new(0.0, 0.0)).unwrap();
        assert!(p.x < 0.0 && p.y < 0.0, "{p}");
    }

    #[test]
    fn stereo_rig_baseline() {
        let rig = StereoRig::rectified(PinholeCamera::d455_like(), 0.095);
        assert!((rig.baseline_m() - 0.095).abs() < 1e-15);
    }

    #[test]
    fn validate_rejects_bad_intrinsics() {
        let mut cam = PinholeCamera::d455_like();
        assert!(cam.validate().is_ok());
        cam.fx = -1.0;
        assert!(cam.validate().is_err());
        cam.fx = f64::NAN;
        assert!(cam.validate().is_err());
        let empty = PinholeCamera::ideal(0, 10, 1.0, 1.0, 0.0, 0.0);
        assert!(empty.validate().is_err());
    }

    proptest! {
        #[test]
        fn project_unproject_round_trip(u in 0.0f64..752.0, v in 0.0f64..480.0, z in 0.1f64..20.0) {
            let cam = euroc_cam0();
            let p = cam.unproject_depth(&Point2::new(u, v), z).unwrap();
            let back = cam.project(&p).unwrap();
            prop_assert!((back.x - u).abs() < 1e-6 && (back.y - v).abs() < 1e-6, "{} {} -> {}", u, v, back);
        }

        #[test]
        fn unproject_never_panics(u in proptest::num::f64::ANY, v in proptest::num::f64::ANY) {
            let _ = euroc_cam0().unproject(&Point2::new(u, v));
        }
    }
}
