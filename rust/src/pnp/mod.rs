//! Robust perspective-n-point: EPnP, P3P, LO-RANSAC, robust Levenberg-Marquardt and
//! a multi-view solve over several calibrated views of one rigid object.
//!
//! Layering follows PoseLib: minimal solver ([`p3p`], Lambda Twist) -> robust
//! estimator ([`ransac`]: serial seeded sampling, parallel MSAC scoring with an SPRT
//! early exit, local optimisation on every new best model, adaptive termination) ->
//! final robust LM on all inliers ([`lm`]) with a 6x6 pose covariance. [`epnp`] is
//! the non-minimal closed-form solver (Lepetit et al. 2009, with Gauss-Newton on the
//! betas) for all-inlier data.
//!
//! Frames follow [`crate::geometry`]: 3D points are in the bone frame (mm), pixels
//! `(u, v)` follow the OpenCV convention, the estimated [`Pose`] maps bone -> camera
//! (`Xc = R Xb + t`, `(u, v, 1) ~ K Xc`). In a multi-view solve the pose is the one of
//! the *reference* camera and view `v` sees `Xc_v = T_view_ref (R Xb + t)`.
//!
//! **Covariance convention.** 6x6, parameter order `(w_x, w_y, w_z, t_x, t_y, t_z)`:
//! a rotation vector `w` (radians) applied on the left in the reference camera frame,
//! `R <- exp([w]) R`, and the camera-frame translation `t <- t + dt` (mm) of the
//! returned pose. The x/y translation entries are in-plane (detector-parallel), z is
//! depth (source to object), so the single-view depth uncertainty reads off `cov[5,5]`.

pub mod epnp;
pub mod lm;
pub mod p3p;
mod problem;
pub mod ransac;

use crate::error::{check_finite, Error, Result};
use crate::geometry::Pose;
use nalgebra::{Matrix3, Matrix6};

pub use lm::Loss;
pub use ransac::{RansacOptions, RansacStats};

/// One calibrated view's correspondences. Arrays are flat row-major numpy buffers.
#[derive(Clone, Copy, Debug)]
pub struct View<'a> {
    /// `(N, 2)` pixels `(u, v)`, f64.
    pub points_2d: &'a [f64],
    /// `(N, 3)` bone-frame points, mm, f64.
    pub points_3d: &'a [f64],
    /// Intrinsics: upper triangular, zero skew, `fx, fy > 0` (scaled so `K[2,2] = 1`).
    pub k: Matrix3<f64>,
    /// `(N,)` non-negative per-correspondence weights (match confidence), or all 1.
    pub weights: Option<&'a [f64]>,
    /// Reference camera -> this view's camera (identity for the reference view).
    pub t_view_ref: Pose,
}

/// The outcome of a robust solve. `success == false` carries a `reason`; its pose is
/// the best found (or identity) and must not be used as a registration.
#[derive(Clone, Debug)]
pub struct PnpResult {
    pub success: bool,
    pub reason: String,
    /// Bone -> reference camera.
    pub pose: Pose,
    /// One flag per correspondence, views concatenated in input order.
    pub inliers: Vec<bool>,
    pub stats: RansacStats,
    /// See the module docs for the parameter order and frame.
    pub covariance: Option<Matrix6<f64>>,
}

/// Normalised intrinsics `(fx, fy, cx, cy)` of a validated `K`.
pub(crate) fn intrinsics(name: &'static str, k: &Matrix3<f64>) -> Result<[f64; 4]> {
    check_finite(name, k.iter().copied())?;
    let k22 = k[(2, 2)];
    let scale = k.abs().max();
    if scale == 0.0 || k22.abs() <= 1e-12 * scale {
        return Err(Error::Invalid {
            name,
            expected: "K[2,2] != 0 (a non-singular intrinsic matrix)".into(),
            actual: format!("{k22}"),
        });
    }
    let k = k / k22;
    let tol = 1e-9 * k.abs().max();
    if k[(1, 0)].abs() > tol || k[(2, 0)].abs() > tol || k[(2, 1)].abs() > tol {
        return Err(Error::Invalid {
            name,
            expected: "an upper-triangular K [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]".into(),
            actual: format!("{:?}", k.transpose().as_slice()),
        });
    }
    if k[(0, 1)].abs() > tol {
        return Err(Error::Invalid {
            name,
            expected: "zero skew K[0,1] == 0".into(),
            actual: format!("{}", k[(0, 1)]),
        });
    }
    let (fx, fy) = (k[(0, 0)], k[(1, 1)]);
    if !(fx > 0.0 && fy > 0.0) {
        return Err(Error::Invalid {
            name,
            expected: "fx = K[0,0] > 0 and fy = K[1,1] > 0 (a non-singular K)".into(),
            actual: format!("fx = {fx}, fy = {fy}"),
        });
    }
    Ok([fx, fy, k[(0, 2)], k[(1, 2)]])
}

/// Number of correspondences of a view after checking lengths and values.
pub(crate) fn validate_view(v: &View<'_>) -> Result<usize> {
    if !v.points_2d.len().is_multiple_of(2) {
        return Err(Error::Shape {
            name: "points_2d",
            expected: "(N, 2)".into(),
            actual: format!("{} values", v.points_2d.len()),
        });
    }
    let n = v.points_2d.len() / 2;
    if v.points_3d.len() != 3 * n {
        return Err(Error::Shape {
            name: "points_3d",
            expected: format!("({n}, 3) to match points_2d"),
            actual: format!("{} values", v.points_3d.len()),
        });
    }
    check_finite("points_2d", v.points_2d.iter().copied())?;
    check_finite("points_3d", v.points_3d.iter().copied())?;
    if let Some(w) = v.weights {
        if w.len() != n {
            return Err(Error::Shape {
                name: "weights",
                expected: format!("({n},) to match points_2d"),
                actual: format!("({},)", w.len()),
            });
        }
        check_finite("weights", w.iter().copied())?;
        if let Some(bad) = w.iter().find(|&&x| x < 0.0) {
            return Err(Error::Invalid {
                name: "weights",
                expected: "non-negative weights".into(),
                actual: format!("{bad}"),
            });
        }
        if !w.iter().any(|&x| x > 0.0) {
            return Err(Error::Invalid {
                name: "weights",
                expected: "at least one positive weight".into(),
                actual: "all zero".into(),
            });
        }
    }
    intrinsics("K", &v.k)?;
    Ok(n)
}

/// Robust single-view PnP: LO-RANSAC with P3P hypotheses, then robust LM.
///
/// `points_2d`: `(N, 2)` pixels; `points_3d`: `(N, 3)` bone frame, mm; `k`: 3x3
/// intrinsics; `weights`: `(N,)` or `None`. Needs `N >= 4`.
pub fn solve_pnp(
    points_2d: &[f64],
    points_3d: &[f64],
    k: &Matrix3<f64>,
    weights: Option<&[f64]>,
    options: &RansacOptions,
) -> Result<PnpResult> {
    let view = View {
        points_2d,
        points_3d,
        k: *k,
        weights,
        t_view_ref: Pose::identity(),
    };
    ransac::solve(&[view], options)
}

/// Robust PnP over several views of one rigid object with known relative poses; the
/// returned pose is bone -> reference camera. See [`ransac::solve`].
pub fn solve_pnp_multiview(views: &[View<'_>], options: &RansacOptions) -> Result<PnpResult> {
    ransac::solve(views, options)
}

#[cfg(test)]
pub(crate) mod testutil {
    //! Synthetic scenes shared by the unit tests (the benchmark's geometry).
    use crate::geometry::Pose;
    use crate::rng::Rng;
    use nalgebra::{Matrix3, Vector3};

    pub fn k() -> Matrix3<f64> {
        Matrix3::new(625.0, 0.0, 63.5, 0.0, 625.0, 63.5, 0.0, 0.0, 1.0)
    }

    pub fn gauss(r: &mut Rng) -> f64 {
        let u1 = r.uniform().max(1e-300);
        let u2 = r.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    /// A lateral view of `pose`'s object: 90 degrees about the reference camera's y
    /// axis through the object, as reference camera -> view camera.
    pub fn lateral(pose: &Pose) -> Pose {
        let c = Vector3::new(0.0, 0.0, pose.t.z);
        let rot = Pose::from_axis_angle(
            Vector3::new(0.0, std::f64::consts::FRAC_PI_2, 0.0),
            Vector3::zeros(),
        );
        Pose {
            r: rot.r,
            t: c - rot.r * c,
        }
    }

    pub fn pose(r: &mut Rng) -> Pose {
        let az = (r.uniform() - 0.5) * std::f64::consts::PI;
        let tilt = Vector3::new(gauss(r), gauss(r), gauss(r)) * 0.1;
        let base = Pose::canonical_view(az, 700.0);
        let t = Vector3::new(
            (r.uniform() - 0.5) * 20.0,
            (r.uniform() - 0.5) * 20.0,
            700.0 + (r.uniform() - 0.5) * 40.0,
        );
        Pose::from_axis_angle(tilt, Vector3::zeros()).compose(&Pose { r: base.r, t })
    }

    /// Bone-like cloud, its projections (noise `sigma` px) and `n_out` outliers
    /// (uniform over the 128 x 128 image) written over the first indices.
    pub fn scene(
        r: &mut Rng,
        pose: &Pose,
        n: usize,
        n_out: usize,
        sigma: f64,
    ) -> (Vec<f64>, Vec<f64>) {
        let k = k();
        let mut p2 = Vec::with_capacity(2 * n);
        let mut p3 = Vec::with_capacity(3 * n);
        for i in 0..n {
            let x = Vector3::new(
                (r.uniform() - 0.5) * 40.0,
                (r.uniform() - 0.5) * 40.0,
                (r.uniform() - 0.5) * 120.0,
            );
            let xc = pose.apply(&x);
            let h = k * xc;
            let (mut u, mut v) = (h.x / h.z + sigma * gauss(r), h.y / h.z + sigma * gauss(r));
            if i < n_out {
                u = r.uniform() * 128.0 - 0.5;
                v = r.uniform() * 128.0 - 0.5;
            }
            p2.extend_from_slice(&[u, v]);
            p3.extend_from_slice(&[x.x, x.y, x.z]);
        }
        (p2, p3)
    }
}
