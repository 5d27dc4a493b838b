//! Levenberg-Marquardt pose refinement with a robust loss, over one or several views,
//! and the pose covariance from its normal equations.
//!
//! Residuals are reprojection errors in pixels, `r_i = (fx (x/z - xn), fy (y/z - yn))`
//! for the view camera point `X_v = R_v (R X + t) + t_v`. The update is the one the
//! covariance is expressed in (see [`crate::pnp`]): `R <- exp([w]) R`, `t <- t + dt`
//! in the reference camera frame. Robust losses act on `s = |r|^2` through iteratively
//! re-weighted normal equations `sum w_i rho'(s_i) J_i^T J_i`.

use super::problem::Problem;
use crate::geometry::Pose;
use nalgebra::{Matrix3, Matrix6, Rotation3, Vector3, Vector6};

/// Robust loss on the squared reprojection error `s` (px^2); the scale is in px.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Loss {
    /// Plain least squares.
    Squared,
    /// Quadratic up to `scale`, linear beyond.
    Huber(f64),
    /// `scale^2 log(1 + s / scale^2)`.
    Cauchy(f64),
}

impl Loss {
    /// `rho(s)`.
    pub fn rho(&self, s: f64) -> f64 {
        match *self {
            Loss::Squared => s,
            Loss::Huber(c) => {
                if s <= c * c {
                    s
                } else {
                    2.0 * c * s.sqrt() - c * c
                }
            }
            Loss::Cauchy(c) => c * c * (s / (c * c)).ln_1p(),
        }
    }

    /// `rho'(s)`, the IRLS weight.
    pub fn weight(&self, s: f64) -> f64 {
        match *self {
            Loss::Squared => 1.0,
            Loss::Huber(c) => {
                if s <= c * c {
                    1.0
                } else {
                    c / s.sqrt()
                }
            }
            Loss::Cauchy(c) => 1.0 / (1.0 + s / (c * c)),
        }
    }
}

/// Normal equations at one pose.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Normal {
    pub h: Matrix6<f64>,
    pub g: Vector6<f64>,
    /// Robust cost `sum w rho(s)`.
    pub cost: f64,
    /// `sum w rho'(s) s` (the IRLS-weighted squared residual) and the point count.
    pub wss: f64,
    pub used: usize,
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Accumulate `J^T W J`, `J^T W r` and the cost over `slots` at `pose` (centred frame).
pub(crate) fn normal_equations(p: &Problem, slots: &[usize], pose: &Pose, loss: Loss) -> Normal {
    let vposes: Vec<Pose> = (0..p.views.len()).map(|v| p.view_pose(v, pose)).collect();
    // Upper triangle of H, row-major, and g.
    let mut h = [0.0f64; 21];
    let mut g = [0.0f64; 6];
    let (mut cost, mut wss, mut used) = (0.0, 0.0, 0);
    for &i in slots {
        let wi = p.w[i];
        if wi == 0.0 {
            continue;
        }
        let v = p.view_of[i];
        let cam = &p.views[v];
        let x = p.point(i);
        let q = pose.r * x;
        let xc = vposes[v].apply(&x);
        if xc.z <= 0.0 {
            continue;
        }
        let iz = 1.0 / xc.z;
        let (u, w) = (xc.x * iz, xc.y * iz);
        let r0 = cam.fx * (u - p.xn[i]);
        let r1 = cam.fy * (w - p.yn[i]);
        let s = r0 * r0 + r1 * r1;
        // Rows of d(r)/d(X_v) R_v: fx/z (e_x - u e_z) R_v and fy/z (e_y - w e_z) R_v.
        let rv = &cam.rel.r;
        let (a0, a1) = if cam.identity {
            (
                Vector3::new(cam.fx * iz, 0.0, -cam.fx * u * iz),
                Vector3::new(0.0, cam.fy * iz, -cam.fy * w * iz),
            )
        } else {
            let rz = rv.row(2).transpose();
            (
                (rv.row(0).transpose() - rz * u) * (cam.fx * iz),
                (rv.row(1).transpose() - rz * w) * (cam.fy * iz),
            )
        };
        // d r_k / d w = (q x a_k)^T, d r_k / d t = a_k^T.
        let c0 = q.cross(&a0);
        let c1 = q.cross(&a1);
        let j0 = [c0.x, c0.y, c0.z, a0.x, a0.y, a0.z];
        let j1 = [c1.x, c1.y, c1.z, a1.x, a1.y, a1.z];
        let wt = wi * loss.weight(s);
        let mut idx = 0;
        for aa in 0..6 {
            let (p0, p1) = (wt * j0[aa], wt * j1[aa]);
            for bb in aa..6 {
                h[idx] += p0 * j0[bb] + p1 * j1[bb];
                idx += 1;
            }
            g[aa] += p0 * r0 + p1 * r1;
        }
        cost += wi * loss.rho(s);
        wss += wt * s;
        used += 1;
    }
    let mut hm = Matrix6::zeros();
    let mut idx = 0;
    for aa in 0..6 {
        for bb in aa..6 {
            hm[(aa, bb)] = h[idx];
            hm[(bb, aa)] = h[idx];
            idx += 1;
        }
    }
    Normal {
        h: hm,
        g: Vector6::from_row_slice(&g),
        cost,
        wss,
        used,
    }
}

/// The outcome of a refinement.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Refined {
    pub pose: Pose,
    pub iterations: usize,
}

fn apply_step(pose: &Pose, d: &Vector6<f64>) -> Pose {
    let w = Vector3::new(d[0], d[1], d[2]);
    Pose {
        r: Rotation3::new(w).into_inner() * pose.r,
        t: pose.t + Vector3::new(d[3], d[4], d[5]),
    }
}

/// Levenberg-Marquardt (Marquardt's diagonal damping) from `pose` on `slots`.
pub(crate) fn refine(
    p: &Problem,
    slots: &[usize],
    pose: Pose,
    loss: Loss,
    max_iterations: usize,
) -> Refined {
    let mut pose = pose;
    let mut lambda = 1e-4;
    let mut ne = normal_equations(p, slots, &pose, loss);
    let mut it = 0;
    while it < max_iterations {
        it += 1;
        if ne.used < 3 || ne.g.amax() <= 1e-14 * (1.0 + ne.cost) {
            break;
        }
        let mut a = ne.h;
        for k in 0..6 {
            a[(k, k)] += lambda * ne.h[(k, k)].max(1e-12);
        }
        let Some(ch) = a.cholesky() else {
            lambda *= 10.0;
            if lambda > 1e12 {
                break;
            }
            continue;
        };
        let d = -ch.solve(&ne.g);
        let trial = apply_step(&pose, &d);
        // One pass per iteration: the trial's normal equations carry its cost.
        let tne = normal_equations(p, slots, &trial, loss);
        let cost = tne.cost;
        if cost.is_finite() && cost <= ne.cost && tne.used == ne.used {
            let rel = (ne.cost - cost) / ne.cost.max(1e-300);
            pose = trial;
            lambda = (lambda * 0.1).max(1e-10);
            let small = d.fixed_rows::<3>(0).amax() < 1e-12 && d.fixed_rows::<3>(3).amax() < 1e-10;
            ne = tne;
            if rel < 1e-10 || small {
                break;
            }
        } else {
            lambda *= 10.0;
            if lambda > 1e12 {
                break;
            }
        }
    }
    Refined {
        pose,
        iterations: it,
    }
}

/// Covariance of `(w, t)` of the *uncentred* pose (module convention), and the
/// smallest eigenvalue of the unit-diagonal normal matrix (observability; ~0 means
/// some pose direction is unconstrained). `None` when the system is singular.
pub(crate) fn covariance(
    p: &Problem,
    slots: &[usize],
    pose: &Pose,
    loss: Loss,
) -> (Option<Matrix6<f64>>, f64) {
    let ne = normal_equations(p, slots, pose, loss);
    let mut d = Vector6::zeros();
    for k in 0..6 {
        let hk = ne.h[(k, k)];
        if hk.is_nan() || hk <= 0.0 {
            return (None, 0.0);
        }
        d[k] = 1.0 / hk.sqrt();
    }
    let hs = Matrix6::from_fn(|r, c| ne.h[(r, c)] * d[r] * d[c]);
    let eig = hs.symmetric_eigenvalues();
    let min_eig = eig.min();
    if min_eig.is_nan() || min_eig <= 1e-13 {
        return (None, min_eig.max(0.0));
    }
    let dof = 2 * ne.used;
    if dof <= 6 {
        return (None, min_eig);
    }
    let sigma2 = ne.wss / (dof - 6) as f64;
    let Some(inv) = hs.try_inverse() else {
        return (None, min_eig);
    };
    let cov_c = Matrix6::from_fn(|r, c| inv[(r, c)] * d[r] * d[c]) * sigma2;
    // Centred -> caller's frame: t = t' - R c, so dt = dt' + [R c]x w.
    let mut a = Matrix6::identity();
    a.fixed_view_mut::<3, 3>(3, 0)
        .copy_from(&skew(&(pose.r * p.centroid)));
    (Some(a * cov_c * a.transpose()), min_eig)
}
