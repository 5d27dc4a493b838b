//! Minimal P3P solver in the Lambda Twist formulation (Persson & Nordberg, ECCV 2018).
//!
//! Unknown depths `L = (l1, l2, l3)` along unit bearings `f_i` satisfy three quadrics
//! `L^T M_ij L = a_ij` (`a_ij = |x_i - x_j|^2`, `M_ij` the 2x2 law-of-cosines form in
//! the `(l_i, l_j)` block). Two homogeneous combinations `D1 = a23 M12 - a12 M23` and
//! `D2 = a23 M13 - a13 M23` (`L^T D L = 0`) span a pencil of conics; a real root
//! `gamma` of the cubic `det(D1 + gamma D2) = 0` gives a degenerate member, a pair of
//! real lines through every real solution. Each line meets `D1` in at most two
//! points, so up to four depth vectors follow from quadratics alone; the three
//! quadrics are then polished by Gauss-Newton and the pose read off the two triangles.
//! All real solutions with positive depths are returned.

use crate::geometry::Pose;
use nalgebra::{Matrix3, Vector3};

/// Real roots of `x^3 + a x^2 + b x + c`, Newton-polished; returns the count.
fn cubic_roots(a: f64, b: f64, c: f64, out: &mut [f64; 3]) -> usize {
    let q = (a * a - 3.0 * b) / 9.0;
    let r = (2.0 * a * a * a - 9.0 * a * b + 27.0 * c) / 54.0;
    let n = if r * r < q * q * q {
        let th = (r / (q * q * q).sqrt()).clamp(-1.0, 1.0).acos();
        let s = -2.0 * q.sqrt();
        out[0] = s * (th / 3.0).cos() - a / 3.0;
        out[1] = s * ((th + 2.0 * std::f64::consts::PI) / 3.0).cos() - a / 3.0;
        out[2] = s * ((th - 2.0 * std::f64::consts::PI) / 3.0).cos() - a / 3.0;
        3
    } else {
        let big_a = -r.signum() * (r.abs() + (r * r - q * q * q).sqrt()).cbrt();
        let big_b = if big_a != 0.0 { q / big_a } else { 0.0 };
        out[0] = big_a + big_b - a / 3.0;
        1
    };
    for x in out.iter_mut().take(n) {
        for _ in 0..2 {
            let f = ((*x + a) * *x + b) * *x + c;
            let df = (3.0 * *x + 2.0 * a) * *x + b;
            if df != 0.0 {
                *x -= f / df;
            }
        }
    }
    n
}

fn adjugate(m: &Matrix3<f64>) -> Matrix3<f64> {
    let c = |r0: usize, r1: usize, c0: usize, c1: usize| {
        m[(r0, c0)] * m[(r1, c1)] - m[(r0, c1)] * m[(r1, c0)]
    };
    Matrix3::new(
        c(1, 2, 1, 2),
        -c(0, 2, 1, 2),
        c(0, 1, 1, 2),
        -c(1, 2, 0, 2),
        c(0, 2, 0, 2),
        -c(0, 1, 0, 2),
        c(1, 2, 0, 1),
        -c(0, 2, 0, 1),
        c(0, 1, 0, 1),
    )
}

fn skew(m: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -m.z, m.y, m.z, 0.0, -m.x, -m.y, m.x, 0.0)
}

/// Solve P3P for unit bearings `f` (camera frame) and points `x`; writes the poses
/// (`x -> camera`, `lambda_i f_i = R x_i + t`) into `out` and returns their count
/// (0..=4). Degenerate input (collinear points, parallel bearings) returns 0.
pub fn solve(f: &[Vector3<f64>; 3], x: &[Vector3<f64>; 3], out: &mut [Pose; 4]) -> usize {
    let d12 = x[0] - x[1];
    let d13 = x[0] - x[2];
    let d23 = x[1] - x[2];
    let (a12, a13, a23) = (d12.norm_squared(), d13.norm_squared(), d23.norm_squared());
    let cross = d12.cross(&d13);
    // Collinear (or coincident) points admit a one-parameter family of poses.
    if cross.norm_squared() <= 1e-14 * a12 * a13 || a12 == 0.0 || a13 == 0.0 {
        return 0;
    }
    let (b12, b13, b23) = (f[0].dot(&f[1]), f[0].dot(&f[2]), f[1].dot(&f[2]));
    let m12 = Matrix3::new(1.0, -b12, 0.0, -b12, 1.0, 0.0, 0.0, 0.0, 0.0);
    let m13 = Matrix3::new(1.0, 0.0, -b13, 0.0, 0.0, 0.0, -b13, 0.0, 1.0);
    let m23 = Matrix3::new(0.0, 0.0, 0.0, 0.0, 1.0, -b23, 0.0, -b23, 1.0);
    let d1 = m12 * a23 - m23 * a12;
    let d2 = m13 * a23 - m23 * a13;

    // det(D1 + g D2) = c0 + c1 g + c2 g^2 + c3 g^3.
    let c0 = d1.determinant();
    let c1 = (adjugate(&d1) * d2).trace();
    let c2 = (d1 * adjugate(&d2)).trace();
    let c3 = d2.determinant();
    let mut roots = [0.0; 3];
    // Solve in whichever of g or 1/g keeps the leading coefficient large.
    let (nr, reciprocal) = if c3.abs() >= c0.abs() {
        if c3 == 0.0 {
            return 0;
        }
        (cubic_roots(c2 / c3, c1 / c3, c0 / c3, &mut roots), false)
    } else {
        (cubic_roots(c1 / c0, c2 / c0, c3 / c0, &mut roots), true)
    };

    // Pick the degenerate conic whose line pair is most clearly real.
    let mut best: Option<(f64, Matrix3<f64>, Matrix3<f64>)> = None;
    for &g in roots.iter().take(nr) {
        let c = if reciprocal { d1 * g + d2 } else { d1 + d2 * g };
        let adj = adjugate(&c);
        let i = (0..3)
            .max_by(|&p, &q| adj[(p, p)].abs().total_cmp(&adj[(q, q)].abs()))
            .unwrap_or(0);
        let norm2 = c.norm_squared();
        if norm2 == 0.0 {
            continue;
        }
        let quality = -adj[(i, i)] / norm2;
        if best.as_ref().is_none_or(|b| quality > b.0) {
            best = Some((quality, c, adj));
        }
    }
    let Some((quality, c, adj)) = best else {
        return 0;
    };
    // quality < 0: complex lines (no real solution); ~0: a double line.
    if quality < -1e-9 {
        return 0;
    }
    let i = (0..3)
        .max_by(|&p, &q| adj[(p, p)].abs().total_cmp(&adj[(q, q)].abs()))
        .unwrap_or(0);
    let m = if adj[(i, i)] < 0.0 {
        adj.column(i) / (-adj[(i, i)]).sqrt()
    } else {
        Vector3::zeros()
    };
    let a = c + skew(&m);
    let (mut jr, mut kc, mut amax) = (0, 0, -1.0);
    for r in 0..3 {
        for s in 0..3 {
            if a[(r, s)].abs() > amax {
                amax = a[(r, s)].abs();
                jr = r;
                kc = s;
            }
        }
    }
    if amax <= 0.0 {
        return 0;
    }
    let lines = [a.row(jr).transpose(), a.column(kc).into_owned()];

    let aa = [a12, a13, a23];
    let mut count = 0;
    let mut depths: [Vector3<f64>; 4] = [Vector3::zeros(); 4];
    for (li, l) in lines.iter().enumerate() {
        // The two lines coincide for a double line: use it once.
        if li == 1 && m == Vector3::zeros() {
            break;
        }
        let z = l.iamax();
        if l[z] == 0.0 {
            continue;
        }
        let (ia, ib) = match z {
            0 => (1, 2),
            1 => (0, 2),
            _ => (0, 1),
        };
        // L = P (s, t): L[ia] = s, L[ib] = t, L[z] = -(l_a s + l_b t) / l_z.
        let mut p = nalgebra::Matrix3x2::zeros();
        p[(ia, 0)] = 1.0;
        p[(ib, 1)] = 1.0;
        p[(z, 0)] = -l[ia] / l[z];
        p[(z, 1)] = -l[ib] / l[z];
        let q1 = p.transpose() * d1 * p;
        let q2 = p.transpose() * d2 * p;
        let q = if q1.norm_squared() >= q2.norm_squared() {
            q1
        } else {
            q2
        };
        let (qa, qb, qc) = (q[(0, 0)], q[(0, 1)], q[(1, 1)]);
        let disc = qb * qb - qa * qc;
        if disc < 0.0 {
            continue;
        }
        let sq = disc.sqrt();
        // Stable roots of qa s^2 + 2 qb s t + qc t^2 = 0 as directions (s, t).
        let dirs: [(f64, f64); 2] = if qa.abs() >= qc.abs() {
            if qa == 0.0 {
                continue;
            }
            let r = -qb - qb.signum() * sq;
            let t1 = if r != 0.0 { qc / r } else { 0.0 };
            [(r / qa, 1.0), (t1, 1.0)]
        } else {
            let r = -qb - qb.signum() * sq;
            let t1 = if r != 0.0 { qa / r } else { 0.0 };
            [(1.0, r / qc), (1.0, t1)]
        };
        for (s, t) in dirs {
            let d = p * nalgebra::Vector2::new(s, t);
            // Scale from the best-conditioned of the three quadrics.
            let forms = [
                (d[0] * d[0] + d[1] * d[1] - 2.0 * b12 * d[0] * d[1], a12),
                (d[0] * d[0] + d[2] * d[2] - 2.0 * b13 * d[0] * d[2], a13),
                (d[1] * d[1] + d[2] * d[2] - 2.0 * b23 * d[1] * d[2], a23),
            ];
            let (den, num) = forms
                .iter()
                .copied()
                .max_by(|u, v| u.0.total_cmp(&v.0))
                .unwrap_or((0.0, 0.0));
            if den <= 0.0 {
                continue;
            }
            let mut lam = d * (num / den).sqrt();
            if lam.iter().all(|&v| v < 0.0) {
                lam = -lam;
            }
            if !lam.iter().all(|&v| v > 0.0) {
                continue;
            }
            refine_depths(&mut lam, f, &aa);
            if !lam.iter().all(|&v| v > 0.0 && v.is_finite()) {
                continue;
            }
            // Skip duplicates (a solution on both lines).
            if depths[..count]
                .iter()
                .any(|o| (o - lam).norm() <= 1e-9 * lam.norm())
            {
                continue;
            }
            if count < 4 {
                depths[count] = lam;
                count += 1;
            }
        }
    }
    let _ = quality;

    // Pose from the two triangles: [Y1-Y2, Y1-Y3, cross] = R [x1-x2, x1-x3, cross].
    let xm = Matrix3::from_columns(&[d12, d13, cross]);
    let Some(xinv) = xm.try_inverse() else {
        return 0;
    };
    let mut n = 0;
    for lam in depths.iter().take(count) {
        let y: [Vector3<f64>; 3] = [f[0] * lam[0], f[1] * lam[1], f[2] * lam[2]];
        let e12 = y[0] - y[1];
        let e13 = y[0] - y[2];
        let ym = Matrix3::from_columns(&[e12, e13, e12.cross(&e13)]);
        let r = ym * xinv;
        let t = y[0] - r * x[0];
        if r.iter().chain(t.iter()).all(|v| v.is_finite()) {
            out[n] = Pose { r, t };
            n += 1;
        }
    }
    n
}

/// Newton on the three distance equations `|l_i f_i - l_j f_j|^2 = a_ij`, written
/// with the difference vectors themselves: on a narrow cone `f_i . f_j ~ 1` and the
/// law-of-cosines form would cancel away several digits.
fn refine_depths(lam: &mut Vector3<f64>, f: &[Vector3<f64>; 3], a: &[f64; 3]) {
    let pairs = [(0usize, 1usize), (0, 2), (1, 2)];
    let scale = a[0] + a[1] + a[2];
    for _ in 0..5 {
        let mut r = Vector3::zeros();
        let mut j = Matrix3::zeros();
        for (row, &(p, q)) in pairs.iter().enumerate() {
            let d = f[p] * lam[p] - f[q] * lam[q];
            r[row] = d.norm_squared() - a[row];
            j[(row, p)] = 2.0 * f[p].dot(&d);
            j[(row, q)] = -2.0 * f[q].dot(&d);
        }
        if r.amax() <= 1e-15 * scale {
            break;
        }
        match j.lu().solve(&r) {
            Some(step) => *lam -= step,
            None => break,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pnp::testutil;
    use crate::rng::Rng;

    fn check_solutions(f: &[Vector3<f64>; 3], x: &[Vector3<f64>; 3], sols: &[Pose]) {
        for s in sols {
            let dev = (s.r.transpose() * s.r - Matrix3::identity()).amax();
            assert!(dev < 1e-8, "not a rotation: {dev}");
            assert!((s.r.determinant() - 1.0).abs() < 1e-8);
            for i in 0..3 {
                let xc = s.apply(&x[i]);
                assert!(xc.z > 0.0);
                let ang = xc.normalize().cross(&f[i]).norm();
                assert!(ang < 1e-9, "bearing mismatch {ang}");
            }
        }
    }

    #[test]
    fn recovers_the_true_pose_among_all_real_roots() {
        let mut r = Rng::new(3);
        let mut out = [Pose::identity(); 4];
        let mut counts = [0usize; 5];
        for trial in 0..2000 {
            // Alternate between a generic wide-angle camera and the narrow cone beam.
            let (pose, x): (Pose, [Vector3<f64>; 3]) = if trial % 2 == 0 {
                let p = Pose::from_axis_angle(
                    Vector3::new(r.uniform() - 0.5, r.uniform() - 0.5, r.uniform() - 0.5) * 6.0,
                    Vector3::new(r.uniform() - 0.5, r.uniform() - 0.5, 4.0 + r.uniform()),
                );
                let pts = [0, 1, 2].map(|_| {
                    Vector3::new(r.uniform() - 0.5, r.uniform() - 0.5, r.uniform() - 0.5) * 4.0
                });
                (p, pts)
            } else {
                let p = testutil::pose(&mut r);
                let pts = [0, 1, 2].map(|_| {
                    Vector3::new(
                        (r.uniform() - 0.5) * 40.0,
                        (r.uniform() - 0.5) * 40.0,
                        (r.uniform() - 0.5) * 120.0,
                    )
                });
                (p, pts)
            };
            let f = x.map(|p| pose.apply(&p).normalize());
            if f.iter().any(|b| b.z <= 0.0) {
                continue;
            }
            // A needle-thin triangle is ill-conditioned for any P3P solver (the pose
            // error grows like 1/sin of its smallest angle): keep reasonable ones.
            let sin_min = (0..3)
                .map(|i| {
                    let (a, b) = (x[(i + 1) % 3] - x[i], x[(i + 2) % 3] - x[i]);
                    a.cross(&b).norm() / (a.norm() * b.norm())
                })
                .fold(1.0, f64::min);
            if sin_min < 0.2 {
                continue;
            }
            let n = solve(&f, &x, &mut out);
            counts[n] += 1;
            check_solutions(&f, &x, &out[..n]);
            let best = out[..n]
                .iter()
                .map(|s| (s.rotation_distance(&pose), (s.t - pose.t).norm()))
                .min_by(|a, b| a.0.total_cmp(&b.0));
            let (rot, tr) = best.expect("no solution");
            assert!(rot < 1e-6, "trial {trial}: rot {rot}");
            assert!(tr < 1e-6, "trial {trial}: t {tr}");
        }
        // Multiple real roots do occur and are all validated above.
        assert!(counts[2] + counts[3] + counts[4] > 0, "{counts:?}");
    }

    #[test]
    fn degenerate_triangles_give_no_solution() {
        let f = [
            Vector3::z(),
            Vector3::new(0.1, 0.0, 1.0).normalize(),
            Vector3::new(0.2, 0.0, 1.0).normalize(),
        ];
        let x = [
            Vector3::zeros(),
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(2.0, 0.0, 0.0),
        ];
        let mut out = [Pose::identity(); 4];
        assert_eq!(solve(&f, &x, &mut out), 0);
        let x = [Vector3::zeros(); 3];
        assert_eq!(solve(&f, &x, &mut out), 0);
    }
}
