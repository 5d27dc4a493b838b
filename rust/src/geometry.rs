//! Projection geometry: the conventions every other module follows.
//!
//! * **Bone frame** (mm): a volume `data[i, j, k]` with spacing `(s0, s1, s2)` and
//!   `origin` = position of the centre of voxel (0, 0, 0); voxel (i, j, k) has centre
//!   `origin + (i s0, j s1, k s2)` and covers +-half a spacing. Phantom axes: 0
//!   medial-lateral, 1 posterior->anterior, 2 inferior->superior (long axis).
//! * **Camera frame** (mm): the X-ray source is the origin, +z points from the source
//!   to the detector, the detector plane is `z = sdd`, +x runs along detector columns
//!   (u) and +y down detector rows (v). Pixel centres sit at integer `(u, v)` (OpenCV
//!   convention); an image is `img[v, u]` with shape `(H, W)`.
//! * **Projector**: `sdd`, pixel spacing `(du, dv)`, shape `(H, W)`, principal point
//!   `(cu, cv)` (default `((W-1)/2, (H-1)/2)`), and
//!   `K = [[sdd/du, 0, cu], [0, sdd/dv, cv], [0, 0, 1]]`: a cone-beam projector is
//!   exactly a pinhole camera, so OpenCV and PoseLib poses compare 1:1.
//! * **Pose** `T = (R, t)` maps bone to camera: `Xc = R Xb + t`; a point projects to
//!   `(u, v, 1) ~ K Xc`; `t_z` is the source-to-object distance.
//! * **AP view**: looks along -axis 1 (source anterior, detector posterior) with
//!   superior up in the image; the lateral view is the AP view turned 90 deg about the
//!   long axis.
//!
//! nalgebra is column-major, numpy row-major: 4x4 matrices cross the binding as
//! row-major `[f64; 16]` and are converted here, explicitly, in one place.

use crate::error::{check_finite, check_positive, Error, Result};
use nalgebra::{Matrix3, Matrix4, Rotation3, Unit, Vector3};

/// Cone-beam intrinsics of a flat detector.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projector {
    /// Source-to-detector distance (mm).
    pub sdd: f64,
    /// Pixel spacing along u (columns) and v (rows), mm.
    pub du: f64,
    pub dv: f64,
    /// Detector rows (H) and columns (W).
    pub height: usize,
    pub width: usize,
    /// Principal point (pixels): the foot of the perpendicular from the source.
    pub cu: f64,
    pub cv: f64,
}

impl Projector {
    /// A validated projector; `principal` defaults to the detector centre.
    pub fn new(
        sdd: f64,
        spacing: (f64, f64),
        shape: (usize, usize),
        principal: Option<(f64, f64)>,
    ) -> Result<Self> {
        check_positive("sdd", sdd)?;
        check_positive("pixel_spacing[0]", spacing.0)?;
        check_positive("pixel_spacing[1]", spacing.1)?;
        if shape.0 == 0 || shape.1 == 0 {
            return Err(Error::Invalid {
                name: "shape",
                expected: "(H, W) with H > 0 and W > 0".into(),
                actual: format!("{shape:?}"),
            });
        }
        let (cu, cv) =
            principal.unwrap_or(((shape.1 as f64 - 1.0) / 2.0, (shape.0 as f64 - 1.0) / 2.0));
        check_finite("principal_point", [cu, cv])?;
        Ok(Projector {
            sdd,
            du: spacing.0,
            dv: spacing.1,
            height: shape.0,
            width: shape.1,
            cu,
            cv,
        })
    }

    /// Focal lengths in pixels `(fx, fy) = (sdd/du, sdd/dv)`.
    pub fn focal(&self) -> (f64, f64) {
        (self.sdd / self.du, self.sdd / self.dv)
    }

    /// The 3x3 intrinsic matrix.
    pub fn k(&self) -> Matrix3<f64> {
        let (fx, fy) = self.focal();
        Matrix3::new(fx, 0.0, self.cu, 0.0, fy, self.cv, 0.0, 0.0, 1.0)
    }

    /// Camera-frame position (mm) of pixel centre `(u, v)` on the detector plane;
    /// the ray from the source (origin) to this point is the pixel's ray.
    pub fn detector_point(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cu) * self.du, (v - self.cv) * self.dv, self.sdd)
    }

    /// Pixel coordinates `(u, v)` of a camera-frame point, or `None` at or behind
    /// the source plane (z <= 0), where projection is undefined.
    pub fn project(&self, xc: &Vector3<f64>) -> Option<(f64, f64)> {
        if xc.z <= 0.0 {
            return None;
        }
        let (fx, fy) = self.focal();
        Some((fx * xc.x / xc.z + self.cu, fy * xc.y / xc.z + self.cv))
    }

    /// Flat pixel index `round(v) * W + round(u)` of `(u, v)`, or `None` outside.
    pub fn pixel_index(&self, u: f64, v: f64) -> Option<usize> {
        let (ru, rv) = (u.round(), v.round());
        if ru >= 0.0 && rv >= 0.0 && ru < self.width as f64 && rv < self.height as f64 {
            Some(rv as usize * self.width + ru as usize)
        } else {
            None
        }
    }

    pub fn n_pixels(&self) -> usize {
        self.height * self.width
    }
}

/// A rigid transform `Xc = R X + t` (bone -> camera unless stated).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
}

/// Largest |R^T R - I| entry, plus how far det(R) is from +1.
fn rotation_deviation(r: &Matrix3<f64>) -> f64 {
    let e = (r.transpose() * r - Matrix3::identity()).abs().max();
    e.max((r.determinant() - 1.0).abs())
}

impl Pose {
    pub fn identity() -> Self {
        Pose {
            r: Matrix3::identity(),
            t: Vector3::zeros(),
        }
    }

    /// A pose from a rotation matrix and translation; `R` must be a rotation to
    /// within `1e-6` (a caller's float32 round-trip stays well inside that).
    pub fn new(r: Matrix3<f64>, t: Vector3<f64>) -> Result<Self> {
        check_finite("pose", r.iter().chain(t.iter()).copied())?;
        let dev = rotation_deviation(&r);
        if dev > 1e-6 {
            return Err(Error::NotRotation {
                name: "pose",
                deviation: dev,
            });
        }
        Ok(Pose { r, t })
    }

    /// From a row-major 4x4 (numpy layout); the last row must be (0, 0, 0, 1).
    pub fn from_row_major(m: &[f64]) -> Result<Self> {
        if m.len() != 16 {
            return Err(Error::Shape {
                name: "pose",
                expected: "(4, 4)".into(),
                actual: format!("{} values", m.len()),
            });
        }
        check_finite("pose", m.iter().copied())?;
        let last = [m[12], m[13], m[14], m[15]];
        if (last[0].abs() + last[1].abs() + last[2].abs() + (last[3] - 1.0).abs()) > 1e-9 {
            return Err(Error::Invalid {
                name: "pose",
                expected: "last row (0, 0, 0, 1)".into(),
                actual: format!("{last:?}"),
            });
        }
        let r = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
        Pose::new(r, Vector3::new(m[3], m[7], m[11]))
    }

    /// Row-major 4x4 (numpy layout).
    pub fn to_row_major(&self) -> [f64; 16] {
        let h = self.to_matrix4();
        let mut out = [0.0; 16];
        for i in 0..4 {
            for j in 0..4 {
                out[i * 4 + j] = h[(i, j)];
            }
        }
        out
    }

    pub fn to_matrix4(&self) -> Matrix4<f64> {
        let mut h = Matrix4::identity();
        h.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.r);
        h.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.t);
        h
    }

    /// Apply to a point.
    pub fn apply(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.r * x + self.t
    }

    /// `self * other`: first `other`, then `self`.
    pub fn compose(&self, other: &Pose) -> Pose {
        Pose {
            r: self.r * other.r,
            t: self.r * other.t + self.t,
        }
    }

    pub fn inverse(&self) -> Pose {
        let rt = self.r.transpose();
        Pose {
            r: rt,
            t: -(rt * self.t),
        }
    }

    /// Rotation of `|w|` radians about `w / |w|` (Rodrigues), then translation `t`.
    pub fn from_axis_angle(w: Vector3<f64>, t: Vector3<f64>) -> Pose {
        Pose {
            r: Rotation3::new(w).into_inner(),
            t,
        }
    }

    /// The rotation vector (axis * angle, radians) of `R`.
    pub fn axis_angle(&self) -> Vector3<f64> {
        Rotation3::from_matrix_unchecked(self.r).scaled_axis()
    }

    /// Intrinsic Z-X-Y Euler angles (radians): `R = Rz(a) Rx(b) Ry(c)`.
    pub fn from_euler_zxy(a: f64, b: f64, c: f64, t: Vector3<f64>) -> Pose {
        let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), a);
        let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), b);
        let ry = Rotation3::from_axis_angle(&Vector3::y_axis(), c);
        Pose {
            r: (rz * rx * ry).into_inner(),
            t,
        }
    }

    /// The canonical view at `azimuth` radians about the bone's long axis (0 = AP,
    /// +pi/2 = lateral), with the bone-frame origin at depth `sod` on the optical axis.
    pub fn canonical_view(azimuth: f64, sod: f64) -> Pose {
        // AP: camera x = -axis0, y = -axis2 (superior up), z = -axis1 (towards posterior).
        let ap = Matrix3::new(-1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, -1.0, 0.0);
        let spin = Rotation3::from_axis_angle(&Unit::new_unchecked(Vector3::z()), azimuth);
        Pose {
            r: ap * spin.into_inner(),
            t: Vector3::new(0.0, 0.0, sod),
        }
    }

    /// Rotation angle (radians) of `self^-1 * other`.
    pub fn rotation_distance(&self, other: &Pose) -> f64 {
        let rel = self.r.transpose() * other.r;
        (((rel.trace() - 1.0) / 2.0).clamp(-1.0, 1.0)).acos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn sample_pose() -> Pose {
        Pose::from_axis_angle(Vector3::new(0.3, -0.2, 1.1), Vector3::new(5.0, -3.0, 700.0))
    }

    #[test]
    fn row_major_round_trip_and_layout() {
        let p = sample_pose();
        let m = p.to_row_major();
        // translation lives in the last column of a row-major 4x4
        assert_eq!((m[3], m[7], m[11], m[15]), (5.0, -3.0, 700.0, 1.0));
        let q = Pose::from_row_major(&m).unwrap();
        assert_relative_eq!(p.r, q.r, epsilon = 1e-15);
        assert_relative_eq!(p.t, q.t, epsilon = 1e-15);
    }

    #[test]
    fn compose_inverse_is_identity() {
        let p = sample_pose();
        let i = p.compose(&p.inverse());
        assert_relative_eq!(i.r, Matrix3::identity(), epsilon = 1e-12);
        assert_relative_eq!(i.t, Vector3::zeros(), epsilon = 1e-9);
        let x = Vector3::new(1.0, 2.0, 3.0);
        let q = Pose::from_euler_zxy(0.1, 0.2, 0.3, Vector3::new(1.0, 0.0, 0.0));
        assert_relative_eq!(
            p.compose(&q).apply(&x),
            p.apply(&q.apply(&x)),
            epsilon = 1e-9
        );
    }

    #[test]
    fn axis_angle_round_trip() {
        let p = sample_pose();
        let w = p.axis_angle();
        assert_relative_eq!(w, Vector3::new(0.3, -0.2, 1.1), epsilon = 1e-12);
    }

    #[test]
    fn rejects_bad_poses() {
        let mut m = sample_pose().to_row_major();
        m[0] *= 1.01;
        assert!(matches!(
            Pose::from_row_major(&m),
            Err(Error::NotRotation { .. })
        ));
        let mut m = sample_pose().to_row_major();
        m[5] = f64::NAN;
        assert!(matches!(
            Pose::from_row_major(&m),
            Err(Error::NonFinite { .. })
        ));
        assert!(Pose::from_row_major(&[0.0; 9]).is_err());
    }

    #[test]
    fn ap_view_orientation() {
        let ap = Pose::canonical_view(0.0, 700.0);
        assert_relative_eq!(ap.r.determinant(), 1.0, epsilon = 1e-12);
        // anterior (+axis1) is towards the source (-z); superior (+axis2) is up (-y)
        assert_relative_eq!(ap.r * Vector3::y(), -Vector3::z(), epsilon = 1e-12);
        assert_relative_eq!(ap.r * Vector3::z(), -Vector3::y(), epsilon = 1e-12);
        let lat = Pose::canonical_view(std::f64::consts::FRAC_PI_2, 700.0);
        // the lateral view looks along the medial-lateral axis
        assert_relative_eq!((lat.r * Vector3::x()).z.abs(), 1.0, epsilon = 1e-12);
        assert_relative_eq!(lat.r * Vector3::z(), -Vector3::y(), epsilon = 1e-12);
    }

    #[test]
    fn projection_matches_k() {
        let pr = Projector::new(1000.0, (1.6, 1.6), (128, 128), None).unwrap();
        assert_eq!((pr.cu, pr.cv), (63.5, 63.5));
        let x = Vector3::new(10.0, -20.0, 700.0);
        let (u, v) = pr.project(&x).unwrap();
        let h = pr.k() * x;
        assert_relative_eq!(u, h.x / h.z, epsilon = 1e-12);
        assert_relative_eq!(v, h.y / h.z, epsilon = 1e-12);
        // the detector point of a pixel projects back onto that pixel
        let d = pr.detector_point(12.0, 100.0);
        let (u2, v2) = pr.project(&(d * 0.7)).unwrap();
        assert_relative_eq!(u2, 12.0, epsilon = 1e-12);
        assert_relative_eq!(v2, 100.0, epsilon = 1e-12);
        assert_eq!(pr.pixel_index(1.4, 2.6), Some(3 * 128 + 1));
        assert_eq!(pr.pixel_index(-0.6, 2.0), None);
        assert!(pr.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn rejects_bad_projectors() {
        assert!(Projector::new(0.0, (1.0, 1.0), (4, 4), None).is_err());
        assert!(Projector::new(1000.0, (-1.0, 1.0), (4, 4), None).is_err());
        assert!(Projector::new(1000.0, (1.0, 1.0), (0, 4), None).is_err());
        assert!(Projector::new(f64::NAN, (1.0, 1.0), (4, 4), None).is_err());
    }
}
