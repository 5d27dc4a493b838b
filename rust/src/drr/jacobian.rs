//! The DRR's derivative with respect to a rigid motion of the volume, in one pass.
//!
//! A refinement step needs how every pixel changes when the bone turns or moves;
//! central differences render twelve probe DRRs for that. Here the slice march
//! ([`super::slices`], every plane of the ray's dominant axis, bilinear there) is
//! differentiated in closed form instead: a ray crossing planes `m = i` at in-plane
//! positions `pi + i sigma` (index units) integrates `L sum_i f_i(pi + i sigma)`,
//! `L` the mm per plane, so its derivative needs only the sums of the samples, of their
//! in-plane gradients and of those times `i` (five sums), and how the motion moves the
//! ray's origin and direction in index space (per pose and per pixel, linear in the
//! motion). The volume is assumed to vanish where rays enter and leave it (a zero
//! border, as a cropped bone has): the end planes' terms are left out.
//!
//! The motion `delta = (w, d)` acts in the camera frame: points `y` move to
//! `c + exp(w) (y - c) + d`, `c` the camera position of a centre given in the volume's
//! frame; derivatives are per radian of `w` and per mm of `d`.

use super::slices::dominant_axes;
use super::{check_mask, check_output, traced, Clip, PixelMask, Pixels, RayFrame};
use crate::error::{Error, Result};
use crate::geometry::{Pose, Projector};
use crate::volume::VolumeView;
use nalgebra::{Matrix3, SMatrix, Vector3};
use rayon::prelude::*;

/// Derivatives per motion component (3 rotations, 3 translations).
pub const DOF: usize = 6;

type Row6 = SMatrix<f64, 1, DOF>;
type Jac = SMatrix<f64, 3, DOF>;

/// `[a]_x`: the matrix of `w -> a x w`.
fn cross(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

/// Per-pose constants: the ray set-up, the rotation to the volume frame, and how the
/// motion moves the source in index space (the same for every ray of the pose).
struct Frame {
    rays: RayFrame,
    r_inv: Matrix3<f64>,
    inv_s: Vector3<f64>,
    /// d(source, unshifted index space) / d(delta).
    d_p: Jac,
}

impl Frame {
    fn new(pose: &Pose, vol: &VolumeView, proj: &Projector, centre: &Vector3<f64>) -> Frame {
        let r_inv = pose.r.transpose();
        let inv_s = Vector3::from(vol.spacing).map(|s| 1.0 / s);
        let c = pose.r * centre + pose.t;
        // the source (camera origin) in the moved volume's frame: -R^T (w x (0 - c) + d)
        let mut d_p = Jac::zeros();
        d_p.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(-r_inv * cross(&c)));
        d_p.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-r_inv));
        for a in 0..3 {
            d_p.row_mut(a).scale_mut(inv_s[a]);
        }
        Frame {
            rays: RayFrame::new(pose, vol, proj),
            r_inv,
            inv_s,
            d_p,
        }
    }
}

/// The five sums of one ray's slice march and the plane geometry they were taken on.
struct March {
    m: usize,
    q: [usize; 2],
    /// `f`, `df/dq`, `i df/dq` summed over the planes.
    f: f64,
    g: [f64; 2],
    h: [f64; 2],
}

/// The slice march of the ray `p(a) = p0 + a dir` (unshifted index space) over the
/// planes of its dominant axis between `a_min` and `a_max`, bilinear in each plane
/// (clamped to the grid like the renderers' interpolant).
fn march(vol: &VolumeView, p0: &Vector3<f64>, dir: &Vector3<f64>, a_min: f64, a_max: f64) -> March {
    let [m, qa, qb] = dominant_axes(dir); // the renderer's planes, ties included
    let q = [qa, qb];
    let n = vol.shape;
    let stride = [n[1] * n[2], n[2], 1];
    let (e0, e1) = (p0[m] + a_min * dir[m], p0[m] + a_max * dir[m]);
    let (lo, hi) = (e0.min(e1), e0.max(e1));
    let first = lo.ceil().max(0.0) as i64;
    let last = hi.floor().min((n[m] - 1) as f64) as i64;
    let sigma = [dir[q[0]] / dir[m], dir[q[1]] / dir[m]];
    let pi = [p0[q[0]] - p0[m] * sigma[0], p0[q[1]] - p0[m] * sigma[1]];
    let mut out = March {
        m,
        q,
        f: 0.0,
        g: [0.0; 2],
        h: [0.0; 2],
    };
    let d = vol.data;
    // per-ray constants of the two in-plane axes, hoisted out of the plane loop
    let (sa, sb, sm) = (stride[q[0]], stride[q[1]], stride[m]);
    let (na, nb) = (n[q[0]], n[q[1]]);
    let (top_a, top_b) = ((na - 1) as f64, (nb - 1) as f64);
    let (below_a, below_b) = (na.saturating_sub(2), nb.saturating_sub(2));
    let (mut f, mut g0, mut g1, mut h0, mut h1) = (0f64, 0f64, 0f64, 0f64, 0f64);
    for i in first..=last {
        let fi = i as f64;
        let xa = (pi[0] + fi * sigma[0]).clamp(0.0, top_a);
        let xb = (pi[1] + fi * sigma[1]).clamp(0.0, top_b);
        let (ia, ib) = ((xa as usize).min(below_a), (xb as usize).min(below_b));
        let (fa, fb) = ((xa - ia as f64) as f32, (xb - ib as f64) as f32);
        let step_a = if ia + 1 < na { sa } else { 0 };
        let step_b = if ib + 1 < nb { sb } else { 0 };
        let base = i as usize * sm + ia * sa + ib * sb;
        debug_assert!(base + step_a + step_b < d.len());
        // SAFETY: each index is clamped into its axis (i in 0..n[m], ia / ib and their
        // steps within n[q]), so base + step_a + step_b indexes the grid.
        let (c00, c01, c10, c11) = unsafe {
            (
                *d.get_unchecked(base),
                *d.get_unchecked(base + step_b),
                *d.get_unchecked(base + step_a),
                *d.get_unchecked(base + step_a + step_b),
            )
        };
        let (a0, a1) = (c00 + fb * (c01 - c00), c10 + fb * (c11 - c10));
        let ga = a1 - a0;
        let gb = (1.0 - fa) * (c01 - c00) + fa * (c11 - c10);
        f += (a0 + fa * ga) as f64;
        g0 += ga as f64;
        g1 += gb as f64;
        h0 += fi * ga as f64;
        h1 += fi * gb as f64;
    }
    out.f = f;
    out.g = [g0, g1];
    out.h = [h0, h1];
    out
}

/// `d DRR / d delta` for pixel `(u, v)` of one pose: zero where the ray misses.
fn pixel(vol: &VolumeView, clip: &Clip, fr: &Frame, proj: &Projector, u: f64, v: f64) -> Row6 {
    let Some(ray) = fr.rays.ray(clip, u, v) else {
        return Row6::zeros();
    };
    let p0 = ray.p0.add_scalar(-0.5);
    let mk = march(vol, &p0, &ray.dir, ray.a_min, ray.a_max);
    let (m, q) = (mk.m, mk.q);
    let dm = ray.dir[m];
    let per_plane = ray.length / dm.abs(); // mm of ray per plane
    let value = per_plane * mk.f;
    // the direction to the pixel moves with the motion: -R^T (w x V), V = detector point
    let mut d_dir = Jac::zeros();
    let det = proj.detector_point(u, v);
    d_dir
        .fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(fr.r_inv * cross(&det)));
    for a in 0..3 {
        d_dir.row_mut(a).scale_mut(fr.inv_s[a]);
    }
    let mut out = -value / dm * d_dir.row(m);
    for (k, &a) in q.iter().enumerate() {
        let sigma = ray.dir[a] / dm;
        let d_sigma = (d_dir.row(a) - sigma * d_dir.row(m)) / dm;
        let d_pi = fr.d_p.row(a) - sigma * fr.d_p.row(m) - p0[m] * d_sigma;
        out += per_plane * (mk.g[k] * d_pi + mk.h[k] * d_sigma);
    }
    out
}

/// `d DRR / d delta` of `vol` under each pose into `out`, laid out `(B, 6, H, W)`
/// row-major: the motion's rotations (per radian, camera axes, about `centre` given
/// in the volume's frame, mm) then its translations (per mm, camera axes).
pub fn jacobian(
    vol: &VolumeView,
    poses: &[Pose],
    proj: &Projector,
    centre: [f64; 3],
    mask: PixelMask,
    out: &mut [f32],
) -> Result<()> {
    let (h, w) = (proj.height, proj.width);
    if out.len() != poses.len() * DOF * h * w {
        return Err(Error::Shape {
            name: "out",
            expected: format!("{} values", poses.len() * DOF * h * w),
            actual: format!("{}", out.len()),
        });
    }
    check_mask(mask, proj)?;
    if !centre.iter().all(|x| x.is_finite()) {
        return Err(Error::Invalid {
            name: "centre",
            expected: "three finite coordinates (mm)".into(),
            actual: format!("{centre:?}"),
        });
    }
    let Some(clip) = Clip::occupied(vol, 1) else {
        out.iter_mut().for_each(|x| *x = 0.0);
        return Ok(());
    };
    let centre = Vector3::from(centre);
    let frames: Vec<Frame> = poses
        .iter()
        .map(|p| Frame::new(p, vol, proj, &centre))
        .collect();
    let dst = Pixels(out.as_mut_ptr());
    // one task per (pose, image column), writing that column of each channel: down a
    // column the rays step along the detector's v axis, which the canonical views map
    // to the volume's contiguous axis, so neighbouring rays share cache lines (along a
    // row they are a whole plane apart)
    (0..poses.len() * w).into_par_iter().for_each(|t| {
        let (b, x) = (t / w, t % w);
        for y in 0..h {
            let j = if traced(mask, w, y, x) {
                pixel(vol, &clip, &frames[b], proj, x as f64, y as f64)
            } else {
                Row6::zeros()
            };
            for (c, &val) in j.iter().enumerate() {
                // SAFETY: (b, c, y, x) is inside `out` (checked length) and only this
                // task writes column x of pose b.
                unsafe { dst.write(((b * DOF + c) * h + y) * w + x, val as f32) };
            }
        }
    });
    // a NaN or inf voxel on a ray (or an overflowing derivative), as the renderers report it
    check_output(out)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drr::{render, Method};
    use nalgebra::{Rotation3, Unit};

    /// A smooth blob on an anisotropic grid, zero on its border.
    fn blob() -> (Vec<f32>, [usize; 3]) {
        let n = [20usize, 24, 28];
        let mut d = vec![0f32; n[0] * n[1] * n[2]];
        for i in 0..n[0] {
            for j in 0..n[1] {
                for k in 0..n[2] {
                    let x = [i as f64 - 9.0, j as f64 - 12.5, k as f64 - 13.0];
                    let r2 = (x[0] / 3.0).powi(2) + (x[1] / 3.5).powi(2) + (x[2] / 4.5).powi(2);
                    d[(i * n[1] + j) * n[2] + k] =
                        (0.05 * (-r2).exp() * (1.0 + 0.3 * (x[0] * 0.5).sin())) as f32;
                }
            }
        }
        (d, n)
    }

    /// `pose` after the motion `delta`: camera points `y -> c + exp(w) (y - c) + d`.
    fn moved(pose: &Pose, centre: &Vector3<f64>, delta: &[f64; 6]) -> Pose {
        let w = Vector3::new(delta[0], delta[1], delta[2]);
        let rw = if w.norm() > 0.0 {
            Rotation3::from_axis_angle(&Unit::new_normalize(w), w.norm()).into_inner()
        } else {
            Matrix3::identity()
        };
        let c = pose.r * centre + pose.t;
        let r = rw * pose.r;
        Pose {
            r,
            t: c + Vector3::new(delta[3], delta[4], delta[5]) - r * centre,
        }
    }

    #[test]
    fn derivatives_match_central_differences_of_the_slice_march() {
        let (d, n) = blob();
        let vol = VolumeView::new(&d, n, [1.0, 0.9, 1.1], [-9.0, -11.0, -14.0]).unwrap();
        let proj = Projector::new(1000.0, (1.6, 1.6), (24, 20), None).unwrap();
        let centre = Vector3::new(1.0, -1.0, 2.0);
        for azimuth in [0.2f64, 0.9] {
            let mut pose = Pose::canonical_view(azimuth, 700.0);
            pose.t += Vector3::new(2.0, -1.0, 5.0);
            let px = proj.n_pixels();
            let mut jac = vec![0f32; DOF * px];
            jacobian(&vol, &[pose], &proj, centre.into(), None, &mut jac).unwrap();
            for c in 0..DOF {
                let h = if c < 3 { 1e-3 } else { 0.05 };
                let (mut plus, mut minus) = ([0.0; 6], [0.0; 6]);
                (plus[c], minus[c]) = (h, -h);
                let mut img = vec![0f32; 2 * px];
                let poses = [moved(&pose, &centre, &plus), moved(&pose, &centre, &minus)];
                render(
                    &vol,
                    &poses,
                    &proj,
                    Method::Slices { step: 0.9 },
                    None,
                    &mut img,
                )
                .unwrap();
                let (mut err, mut norm) = (0.0f64, 0.0f64);
                for p in 0..px {
                    let fd = (img[p] - img[px + p]) as f64 / (2.0 * h);
                    err += (jac[c * px + p] as f64 - fd).abs();
                    norm += fd.abs();
                }
                assert!(
                    norm > 0.0 && err / norm < 0.03,
                    "channel {c}: rel. L1 {}",
                    err / norm
                );
            }
        }
    }

    #[test]
    fn rejects_a_bad_centre_and_output() {
        let (d, n) = blob();
        let vol = VolumeView::new(&d, n, [1.0; 3], [0.0; 3]).unwrap();
        let proj = Projector::new(1000.0, (1.6, 1.6), (8, 8), None).unwrap();
        let pose = Pose::canonical_view(0.0, 700.0);
        let mut out = vec![0f32; DOF * 64];
        assert!(jacobian(&vol, &[pose], &proj, [f64::NAN, 0.0, 0.0], None, &mut out).is_err());
        assert!(jacobian(&vol, &[pose], &proj, [0.0; 3], None, &mut out[..10]).is_err());
    }
}
