//! Density-weighted point sampling and projection labels (DESIGN.md "Correspondence").
//!
//! Under a pose, point `i` lands in pixel `p_i = round(v_i) * W + round(u_i)` when
//! inside the image; a pixel's positive set is `{i : p_i = p}`. All positive sets are
//! returned at once in CSR form so the training loss never loops in Python.

use crate::error::{Error, Result};
use crate::geometry::{Pose, Projector};
use crate::rng::Rng;
use crate::volume::VolumeView;
use nalgebra::Vector3;
use rayon::prelude::*;

/// Jitter scale: keeps a float32 point strictly inside its voxel (a point on a
/// face would be ambiguous about which voxel, and so which label, it came from).
const JITTER: f64 = 1.0 - 1e-4;

/// Points drawn with probability proportional to voxel attenuation (negative values
/// count as 0), each jittered uniformly inside its voxel. With `label_map` and
/// `label`, only voxels of that label are eligible. Returns bone-frame points (mm)
/// and the label-map value at each point's voxel (0 without a label map).
pub fn sample_points(
    vol: &VolumeView,
    n: usize,
    seed: u64,
    label_map: Option<&[u8]>,
    label: Option<u8>,
) -> Result<(Vec<[f32; 3]>, Vec<u8>)> {
    if n == 0 {
        return Err(Error::Invalid {
            name: "n",
            expected: "n > 0 points".into(),
            actual: "0".into(),
        });
    }
    if let Some(lm) = label_map {
        if lm.len() != vol.data.len() {
            return Err(Error::Shape {
                name: "label_map",
                expected: format!("the volume's shape {:?}", vol.shape),
                actual: format!("{} values", lm.len()),
            });
        }
    }
    if label.is_some() && label_map.is_none() {
        return Err(Error::Invalid {
            name: "label",
            expected: "a label_map to select the label from".into(),
            actual: "label_map=None".into(),
        });
    }
    // Cumulative weights; f64 keeps the CDF exact enough for ~1e8 voxels.
    let mut cdf = Vec::with_capacity(vol.data.len());
    let mut total = 0.0f64;
    for (i, &x) in vol.data.iter().enumerate() {
        let eligible = match (label_map, label) {
            (Some(lm), Some(l)) => lm[i] == l,
            _ => true,
        };
        if eligible && x > 0.0 && x.is_finite() {
            total += x as f64;
        }
        cdf.push(total);
    }
    if total <= 0.0 {
        return Err(Error::Invalid {
            name: "volume",
            expected: match label {
                Some(l) => format!("voxels of label {l} with attenuation > 0"),
                None => "voxels with attenuation > 0".into(),
            },
            actual: "none".into(),
        });
    }
    let mut rng = Rng::new(seed);
    let [_, n1, n2] = vol.shape;
    let mut points = Vec::with_capacity(n);
    let mut labs = Vec::with_capacity(n);
    for _ in 0..n {
        let target = rng.uniform() * total;
        // first voxel whose cumulative weight exceeds the target
        let idx = cdf.partition_point(|&c| c <= target).min(cdf.len() - 1);
        let (i, j, k) = (idx / (n1 * n2), (idx / n2) % n1, idx % n2);
        let c = vol.voxel_centre(i, j, k);
        let mut p = [0f32; 3];
        for a in 0..3 {
            p[a] = (c[a] + (rng.uniform() - 0.5) * JITTER * vol.spacing[a]) as f32;
        }
        points.push(p);
        labs.push(label_map.map_or(0, |lm| lm[idx]));
    }
    Ok((points, labs))
}

/// Projection of one point: pixel coordinates, depth (camera z, mm) and flat pixel
/// index (`None` outside the image or at/behind the source plane).
#[inline]
pub fn project_point(
    pose: &Pose,
    proj: &Projector,
    x: &[f32; 3],
) -> ([f64; 2], f64, Option<usize>) {
    let xc = pose.apply(&Vector3::new(x[0] as f64, x[1] as f64, x[2] as f64));
    match proj.project(&xc) {
        Some((u, v)) => ([u, v], xc.z, proj.pixel_index(u, v)),
        None => ([f64::NAN, f64::NAN], xc.z, None),
    }
}

fn check_points(points: &[[f32; 3]]) -> Result<()> {
    if points.iter().flatten().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(Error::NonFinite { name: "points" })
    }
}

/// `(uv, depth, pixel)` per point.
pub type Projections = (Vec<[f64; 2]>, Vec<f64>, Vec<i64>);

/// Project all points: `(uv, depth, pixel)` with `pixel = -1` outside the image.
pub fn project_points(points: &[[f32; 3]], pose: &Pose, proj: &Projector) -> Result<Projections> {
    check_points(points)?;
    let rows: Vec<_> = points
        .par_iter()
        .with_min_len(4096)
        .map(|x| project_point(pose, proj, x))
        .collect();
    let uv = rows.iter().map(|r| r.0).collect();
    let depth = rows.iter().map(|r| r.1).collect();
    let pix = rows.iter().map(|r| r.2.map_or(-1, |p| p as i64)).collect();
    Ok((uv, depth, pix))
}

/// Every pixel's positive set under each pose, as one CSR over `B * H * W` rows
/// (row `b * H * W + p` lists the points that land in pixel `p` under pose `b`, in
/// increasing point order). Returns `(indptr, indices)`.
pub fn positive_sets(
    points: &[[f32; 3]],
    poses: &[Pose],
    proj: &Projector,
) -> Result<(Vec<i64>, Vec<i64>)> {
    check_points(points)?;
    let npix = proj.n_pixels();
    // Counting sort per pose; poses are independent, so they run in parallel.
    let per_pose: Vec<(Vec<i64>, Vec<i64>)> = poses
        .par_iter()
        .map(|pose| {
            let pix: Vec<Option<usize>> = points
                .iter()
                .map(|x| project_point(pose, proj, x).2)
                .collect();
            let mut counts = vec![0i64; npix + 1];
            for p in pix.iter().flatten() {
                counts[p + 1] += 1;
            }
            for i in 0..npix {
                counts[i + 1] += counts[i];
            }
            let mut fill = counts.clone();
            let mut indices = vec![0i64; counts[npix] as usize];
            for (i, p) in pix.iter().enumerate() {
                if let Some(p) = p {
                    indices[fill[*p] as usize] = i as i64;
                    fill[*p] += 1;
                }
            }
            (counts, indices)
        })
        .collect();
    let total: usize = per_pose.iter().map(|(_, ix)| ix.len()).sum();
    let mut indptr = Vec::with_capacity(poses.len() * npix + 1);
    let mut indices = Vec::with_capacity(total);
    indptr.push(0);
    for (counts, ix) in per_pose {
        let base = indices.len() as i64;
        indptr.extend(counts[1..].iter().map(|c| c + base));
        indices.extend(ix);
    }
    Ok((indptr, indices))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_point_is_in_exactly_its_pixels_set() {
        let data = vec![1.0f32; 1000];
        let vol = VolumeView::new(&data, [10, 10, 10], [4.0; 3], [-18.0; 3]).unwrap();
        let (pts, _) = sample_points(&vol, 5000, 3, None, None).unwrap();
        let proj = Projector::new(1000.0, (1.6, 1.6), (32, 32), None).unwrap();
        let poses = [
            Pose::canonical_view(0.0, 700.0),
            Pose::canonical_view(1.0, 650.0),
        ];
        let (indptr, indices) = positive_sets(&pts, &poses, &proj).unwrap();
        assert_eq!(indptr.len(), 2 * 1024 + 1);
        for (b, pose) in poses.iter().enumerate() {
            let (_, _, pix) = project_points(&pts, pose, &proj).unwrap();
            let mut seen = vec![0usize; pts.len()];
            for p in 0..1024 {
                let row = b * 1024 + p;
                for &i in &indices[indptr[row] as usize..indptr[row + 1] as usize] {
                    assert_eq!(pix[i as usize], p as i64);
                    seen[i as usize] += 1;
                }
            }
            for (i, &s) in seen.iter().enumerate() {
                assert_eq!(s, (pix[i] >= 0) as usize);
            }
        }
    }

    #[test]
    fn sampling_is_seeded_and_respects_labels() {
        let data: Vec<f32> = (0..64).map(|i| if i < 32 { 1.0 } else { 3.0 }).collect();
        let lm: Vec<u8> = (0..64).map(|i| (i % 2) as u8 + 1).collect();
        let vol = VolumeView::new(&data, [4, 4, 4], [1.0; 3], [0.0; 3]).unwrap();
        let a = sample_points(&vol, 100, 9, Some(&lm), Some(2)).unwrap();
        let b = sample_points(&vol, 100, 9, Some(&lm), Some(2)).unwrap();
        assert_eq!(a, b);
        assert!(a.1.iter().all(|&l| l == 2));
        assert!(sample_points(&vol, 0, 0, None, None).is_err());
        assert!(sample_points(&vol, 10, 0, Some(&lm), Some(7)).is_err());
        assert!(sample_points(&vol, 10, 0, None, Some(1)).is_err());
    }
}
