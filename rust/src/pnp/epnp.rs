//! EPnP (Lepetit, Moreno-Noguer & Fua, IJCV 2009) with Gauss-Newton on the betas.
//!
//! The points are written in barycentric coordinates `alpha` of four control points
//! (centroid + principal axes); each correspondence gives two linear equations in
//! the 12 camera-frame control-point coordinates, whose solution lies in the span of
//! the 4 smallest right singular vectors `v_k` of `M`. The weights `beta` follow from
//! the six inter-control-point distances (the paper's three linearisations, each
//! polished by Gauss-Newton), the pose from absolute orientation; the candidate with
//! the smallest reprojection error wins. Needs `N >= 4` non-coplanar points (the
//! planar variant is not implemented: coplanar input is reported as degenerate).

use super::intrinsics;
use crate::error::{Error, Result};
use crate::geometry::Pose;
use nalgebra::{DMatrix, Matrix3, SMatrix, SVector, Vector3, Vector4};

type Mat12 = SMatrix<f64, 12, 12>;

/// EPnP on pixels `points_2d` `(N, 2)` and bone-frame `points_3d` `(N, 3)` (flat).
pub fn solve(points_2d: &[f64], points_3d: &[f64], k: &Matrix3<f64>) -> Result<Pose> {
    let v = super::View {
        points_2d,
        points_3d,
        k: *k,
        weights: None,
        t_view_ref: Pose::identity(),
    };
    let n = super::validate_view(&v)?;
    let [fx, fy, cx, cy] = intrinsics("K", k)?;
    let img: Vec<[f64; 2]> = points_2d
        .chunks_exact(2)
        .map(|p| [(p[0] - cx) / fx, (p[1] - cy) / fy])
        .collect();
    let pts: Vec<Vector3<f64>> = points_3d
        .chunks_exact(3)
        .map(|p| Vector3::new(p[0], p[1], p[2]))
        .collect();
    debug_assert_eq!(pts.len(), n);
    solve_normalized(&img, &pts)
}

/// EPnP on normalised image coordinates `(x/z, y/z)` and 3D points.
pub fn solve_normalized(img: &[[f64; 2]], pts: &[Vector3<f64>]) -> Result<Pose> {
    let n = pts.len();
    if n < 4 || img.len() != n {
        return Err(Error::InsufficientCorrespondences {
            required: 4,
            actual: n.min(img.len()),
        });
    }
    // Control points: centroid and the principal axes scaled by their spread.
    let c0 = pts.iter().sum::<Vector3<f64>>() / n as f64;
    let mut cov = Matrix3::zeros();
    for p in pts {
        let d = p - c0;
        cov += d * d.transpose();
    }
    cov /= n as f64;
    let eig = cov.symmetric_eigen();
    let lmax = eig.eigenvalues.amax();
    if lmax.is_nan() || lmax <= 0.0 || eig.eigenvalues.min() <= 1e-10 * lmax {
        return Err(Error::Degenerate(
            "EPnP needs non-coplanar 3D points (use solve_pnp for planar scenes)".into(),
        ));
    }
    let mut axes = Matrix3::zeros();
    for j in 0..3 {
        axes.set_column(j, &(eig.eigenvectors.column(j) * eig.eigenvalues[j].sqrt()));
    }
    let cw: [Vector3<f64>; 4] = [
        c0,
        c0 + axes.column(0),
        c0 + axes.column(1),
        c0 + axes.column(2),
    ];
    let ainv = axes
        .try_inverse()
        .ok_or_else(|| Error::Degenerate("EPnP control points are singular".into()))?;
    let alphas: Vec<Vector4<f64>> = pts
        .iter()
        .map(|p| {
            let a = ainv * (p - c0);
            Vector4::new(1.0 - a.sum(), a.x, a.y, a.z)
        })
        .collect();

    // M^T M accumulated in place (2 rows per point). The null space is taken from an
    // SVD of the (at most 12 x 12) triangular factor for accuracy on narrow cones.
    let mut mtm = Mat12::zeros();
    for (a, x) in alphas.iter().zip(img) {
        let mut r1 = SVector::<f64, 12>::zeros();
        let mut r2 = SVector::<f64, 12>::zeros();
        for j in 0..4 {
            r1[3 * j] = a[j];
            r1[3 * j + 2] = -a[j] * x[0];
            r2[3 * j + 1] = a[j];
            r2[3 * j + 2] = -a[j] * x[1];
        }
        mtm += r1 * r1.transpose() + r2 * r2.transpose();
    }
    let se = mtm.symmetric_eigen();
    let mut order: Vec<usize> = (0..12).collect();
    order.sort_by(|&i, &j| se.eigenvalues[i].total_cmp(&se.eigenvalues[j]));
    let v: [SVector<f64, 12>; 4] =
        [0, 1, 2, 3].map(|k| se.eigenvectors.column(order[k]).into_owned());

    // Six distance constraints: |sum_k beta_k dv_k(ab)|^2 = |cw_a - cw_b|^2.
    let pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)];
    let mut dv = [[Vector3::zeros(); 4]; 6];
    let mut rho = [0.0; 6];
    for (pi, &(a, b)) in pairs.iter().enumerate() {
        for k in 0..4 {
            let d = v[k].fixed_rows::<3>(3 * a) - v[k].fixed_rows::<3>(3 * b);
            dv[pi][k] = d.into_owned();
        }
        rho[pi] = (cw[a] - cw[b]).norm_squared();
    }
    // L (6 x 10) over products [b11, b12, b22, b13, b23, b33, b14, b24, b34, b44].
    let prod = [
        (0, 0),
        (0, 1),
        (1, 1),
        (0, 2),
        (1, 2),
        (2, 2),
        (0, 3),
        (1, 3),
        (2, 3),
        (3, 3),
    ];
    let mut l = DMatrix::zeros(6, 10);
    for pi in 0..6 {
        for (c, &(i, j)) in prod.iter().enumerate() {
            let f = if i == j { 1.0 } else { 2.0 };
            l[(pi, c)] = f * dv[pi][i].dot(&dv[pi][j]);
        }
    }
    let rho_v = nalgebra::DVector::from_row_slice(&rho);
    let lsq = |cols: &[usize]| -> Option<nalgebra::DVector<f64>> {
        let sub = DMatrix::from_fn(6, cols.len(), |r, c| l[(r, cols[c])]);
        sub.svd(true, true).solve(&rho_v, 1e-14).ok()
    };
    let mut candidates: Vec<Vector4<f64>> = Vec::with_capacity(4);
    // N = 1: beta1 only.
    {
        let (mut num, mut den) = (0.0, 0.0);
        for pi in 0..6 {
            num += dv[pi][0].norm() * rho[pi].sqrt();
            den += dv[pi][0].norm_squared();
        }
        if den > 0.0 {
            candidates.push(Vector4::new(num / den, 0.0, 0.0, 0.0));
        }
    }
    // N = 4 approximation: [b11, b12, b13, b14].
    if let Some(b) = lsq(&[0, 1, 3, 6]) {
        let b1 = b[0].abs().sqrt();
        if b1 > 0.0 {
            let s = if b[0] < 0.0 { -1.0 } else { 1.0 };
            candidates.push(Vector4::new(b1, b[1] / b1, b[2] / b1, b[3] / b1) * s);
        }
    }
    // N = 2: [b11, b12, b22].
    if let Some(b) = lsq(&[0, 1, 2]) {
        let (b1, b2) = (b[0].abs().sqrt(), b[2].abs().sqrt());
        let b2 = if b[1] * b[0].signum() < 0.0 { -b2 } else { b2 };
        candidates.push(Vector4::new(b1, b2, 0.0, 0.0));
    }
    // N = 3: [b11, b12, b22, b13, b23].
    if let Some(b) = lsq(&[0, 1, 2, 3, 4]) {
        let (b1, b2) = (b[0].abs().sqrt(), b[2].abs().sqrt());
        let b2 = if b[1] * b[0].signum() < 0.0 { -b2 } else { b2 };
        let b3 = if b1 > 0.0 { b[3] / b1 } else { 0.0 };
        candidates.push(Vector4::new(b1, b2, b3, 0.0));
    }

    let mut best: Option<(f64, Pose)> = None;
    for beta in candidates {
        let beta = gauss_newton(beta, &dv, &rho);
        let Some(pose) = pose_from_betas(&beta, &v, &alphas, pts) else {
            continue;
        };
        let err: f64 = pts
            .iter()
            .zip(img)
            .map(|(p, x)| {
                let c = pose.apply(p);
                (c.x / c.z - x[0]).powi(2) + (c.y / c.z - x[1]).powi(2)
            })
            .sum();
        if err.is_finite() && best.as_ref().is_none_or(|b| err < b.0) {
            best = Some((err, pose));
        }
    }
    best.map(|b| b.1)
        .ok_or_else(|| Error::Degenerate("EPnP found no valid pose".into()))
}

/// Gauss-Newton on the four betas (6 distance residuals).
fn gauss_newton(
    mut beta: Vector4<f64>,
    dv: &[[Vector3<f64>; 4]; 6],
    rho: &[f64; 6],
) -> Vector4<f64> {
    for _ in 0..10 {
        let mut jtj = nalgebra::Matrix4::zeros();
        let mut jtr = Vector4::zeros();
        let mut res2 = 0.0;
        for pi in 0..6 {
            let d: Vector3<f64> = (0..4).map(|k| dv[pi][k] * beta[k]).sum();
            let r = d.norm_squared() - rho[pi];
            let j = Vector4::from_fn(|k, _| 2.0 * d.dot(&dv[pi][k]));
            jtj += j * j.transpose();
            jtr += j * r;
            res2 += r * r;
        }
        if res2 <= 1e-30 {
            break;
        }
        // Damped slightly: the distance system is rank-deficient for N < 4 starts.
        let mut a = jtj;
        let tr = jtj.trace().max(1e-300);
        for k in 0..4 {
            a[(k, k)] += 1e-14 * tr;
        }
        match a.cholesky() {
            Some(ch) => beta -= ch.solve(&jtr),
            None => break,
        }
    }
    beta
}

/// Camera-frame control points -> points -> absolute orientation (Kabsch).
fn pose_from_betas(
    beta: &Vector4<f64>,
    v: &[SVector<f64, 12>; 4],
    alphas: &[Vector4<f64>],
    pts: &[Vector3<f64>],
) -> Option<Pose> {
    let x: SVector<f64, 12> = (0..4).map(|k| v[k] * beta[k]).sum();
    let cc: [Vector3<f64>; 4] = [0, 1, 2, 3].map(|j| x.fixed_rows::<3>(3 * j).into_owned());
    let mut pc: Vec<Vector3<f64>> = alphas
        .iter()
        .map(|a| cc[0] * a[0] + cc[1] * a[1] + cc[2] * a[2] + cc[3] * a[3])
        .collect();
    let mean_z = pc.iter().map(|p| p.z).sum::<f64>() / pc.len() as f64;
    if mean_z < 0.0 {
        for p in pc.iter_mut() {
            *p = -*p;
        }
    }
    absolute_orientation(pts, &pc)
}

/// `R, t` minimising `sum |R a_i + t - b_i|^2` (Kabsch / Umeyama without scale).
pub(crate) fn absolute_orientation(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> Option<Pose> {
    let n = a.len() as f64;
    let ma = a.iter().sum::<Vector3<f64>>() / n;
    let mb = b.iter().sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    for (p, q) in a.iter().zip(b) {
        h += (q - mb) * (p - ma).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut s = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        s[(2, 2)] = -1.0;
    }
    let r = u * s * vt;
    let t = mb - r * ma;
    r.iter()
        .chain(t.iter())
        .all(|x| x.is_finite())
        .then_some(Pose { r, t })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pnp::testutil;
    use crate::rng::Rng;

    #[test]
    fn exact_recovery_noise_free() {
        let mut r = Rng::new(11);
        for trial in 0..60 {
            let pose = testutil::pose(&mut r);
            let n = [5, 6, 8, 20, 200, 2000][trial % 6];
            let (p2, p3) = testutil::scene(&mut r, &pose, n, 0, 0.0);
            let est = solve(&p2, &p3, &testutil::k()).unwrap();
            let rot = est.rotation_distance(&pose);
            let tr = (est.t - pose.t).norm();
            assert!(rot < 1e-6, "trial {trial} n {n}: rot {rot}");
            assert!(tr < 1e-6, "trial {trial} n {n}: t {tr}");
        }
    }

    #[test]
    fn rejects_too_few_and_planar() {
        let k = testutil::k();
        let p2 = [0.0; 6];
        let p3 = [0.0; 9];
        assert!(matches!(
            solve(&p2, &p3, &k),
            Err(Error::InsufficientCorrespondences { .. })
        ));
        let mut r = Rng::new(2);
        let pose = testutil::pose(&mut r);
        let (p2, mut p3) = testutil::scene(&mut r, &pose, 30, 0, 0.0);
        for p in p3.chunks_exact_mut(3) {
            p[2] = 0.0;
        }
        assert!(matches!(solve(&p2, &p3, &k), Err(Error::Degenerate(_))));
    }
}
