//! Digitally reconstructed radiographs: Siddon's exact radiological path (Jacobs'
//! incremental form, [`siddon`]), a trilinear ray-march and its slice-aligned form
//! ([`slices`]: the same interpolant sampled on the dominant axis's voxel planes,
//! half the gathers) and that march on a slab stack ([`slabs`]: copies pre-averaged
//! along each axis over the planes a sample stands for, far fewer samples); the slice
//! march's derivative with respect to a rigid motion ([`jacobian`]).
//!
//! A DRR pixel `img[v, u]` is the line integral of the volume along the segment of
//! the ray from the source (camera origin) to the detector point of pixel centre
//! `(u, v)` that lies inside the volume box (attenuation/mm x mm). Rays are traced in
//! continuous voxel-index space, where the box is `[0, n]` per axis (voxel `i` covers
//! `[i, i + 1)` there: centres shifted by +0.5), and lengths are scaled back to mm.

use crate::error::{Error, Result};
use crate::geometry::{Pose, Projector};
use crate::volume::VolumeView;
use nalgebra::Vector3;
use rayon::prelude::*;
use siddon::{Walk, LANES};
use slices::{Plan, Slices};
use trilinear::March;

pub mod jacobian;
mod siddon;
pub mod slabs;
mod slices;
#[cfg(target_arch = "x86_64")]
mod sums;
mod trilinear;

/// `ceil(x)` for a finite `x >= 0`, without libm: `f64::ceil` is a call, not an
/// instruction, in the baseline x86-64 target (no SSE4.1), and ray set-up runs it per ray.
fn ceil_nonneg(x: f64) -> usize {
    let t = x as usize;
    t + ((t as f64) < x) as usize
}

/// Whether the packet loops can run (checked once).
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx2_fma() -> bool {
    use std::sync::OnceLock;
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    })
}

/// Which line-integral estimator to use.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Method {
    /// Exact path lengths through constant voxels.
    Siddon,
    /// Midpoint-rule samples of the trilinear interpolant, about `step` mm apart.
    Trilinear { step: f64 },
    /// Samples of the trilinear interpolant on every k-th voxel-centre plane of each
    /// ray's dominant axis, k = `step` / that axis's spacing rounded (>= 1).
    Slices { step: f64 },
    /// The slice march on a slab stack built for the same `step`
    /// ([`slabs::stack`], rendered by [`render_slabs`]).
    Slabs { step: f64 },
}

/// One ray in shifted voxel-index space, clipped to the box.
struct Ray {
    /// Source point and direction per unit parameter (index units), and the
    /// direction's reciprocal (+-inf on an axis it does not move along).
    p0: Vector3<f64>,
    dir: Vector3<f64>,
    inv: Vector3<f64>,
    /// Parameter interval inside the box (a in [0, 1] spans source to detector).
    a_min: f64,
    a_max: f64,
    /// Physical length (mm) per unit parameter.
    length: f64,
}

/// Per-pose, per-volume constants: the source and the detector mapping in shifted
/// index space. The direction to pixel `(u, v)` is affine in `(u, v)`, so a ray
/// costs a few multiply-adds and three divisions (sampled with perf: ray set-up with
/// two dozen divisions and libm calls per ray was ~30% of a 128x128 bone DRR).
struct RayFrame {
    p0: Vector3<f64>,
    /// Direction (index units) = `d0 + u du + v dv`.
    d0: Vector3<f64>,
    du: Vector3<f64>,
    dv: Vector3<f64>,
    spacing: Vector3<f64>,
}

impl RayFrame {
    fn new(pose: &Pose, vol: &VolumeView, proj: &Projector) -> Self {
        let r_inv = pose.r.transpose();
        let source = -(r_inv * pose.t);
        let spacing = Vector3::from(vol.spacing);
        let to_index = |x: Vector3<f64>| x.component_div(&spacing);
        let det = |u: f64, v: f64| r_inv * (proj.detector_point(u, v) - pose.t);
        let origin = Vector3::from(vol.origin);
        RayFrame {
            p0: to_index(source - origin).add_scalar(0.5),
            d0: to_index(det(0.0, 0.0) - source),
            du: to_index(det(1.0, 0.0) - det(0.0, 0.0)),
            dv: to_index(det(0.0, 1.0) - det(0.0, 0.0)),
            spacing,
        }
    }

    /// The ray of pixel `(u, v)` clipped to `clip` (a box inside the volume, shifted
    /// index space), or `None` if it misses.
    #[inline(always)]
    fn ray(&self, clip: &Clip, u: f64, v: f64) -> Option<Ray> {
        let dir = self.d0 + self.du * u + self.dv * v;
        let p0 = self.p0;
        let mut inv = Vector3::zeros();
        let (mut a_min, mut a_max) = (0.0f64, 1.0f64);
        for a in 0..3 {
            let (lo, hi) = (clip.lo[a], clip.hi[a]);
            if dir[a].abs() < 1e-300 {
                inv[a] = f64::INFINITY;
                if p0[a] < lo || p0[a] > hi {
                    return None;
                }
            } else {
                inv[a] = 1.0 / dir[a];
                let t0 = (lo - p0[a]) * inv[a];
                let t1 = (hi - p0[a]) * inv[a];
                a_min = a_min.max(t0.min(t1));
                a_max = a_max.min(t0.max(t1));
            }
        }
        (a_min < a_max).then(|| Ray {
            p0,
            dir,
            inv,
            a_min,
            a_max,
            length: dir.component_mul(&self.spacing).norm(),
        })
    }
}

/// The box rays are clipped to, in shifted index space (voxel `i` spans `[i, i+1)`).
///
/// Zero voxels add nothing to a line integral, so rays only need to cross the
/// bounding box of the non-zero voxels (grown by `margin` voxels, the reach of the
/// trilinear interpolant): exact, and a large saving for a masked bone in a padded
/// grid. The box is found by peeling all-zero slabs off each face, each slab scan
/// stopping at its first non-zero voxel: the cost is the zero margin that rays then
/// skip, plus one partial slab per face, rather than a full pass over the volume
/// (a full pass alone reads 140 MB for a 512x512x133 CT, ~20 ms, per render).
struct Clip {
    lo: [f64; 3],
    hi: [f64; 3],
}

impl Clip {
    /// `None` when every voxel is zero (every DRR is then zero).
    fn occupied(vol: &VolumeView, margin: usize) -> Option<Clip> {
        let n = vol.shape;
        let d = vol.data;
        // `lo..hi` per axis: the part of the grid not yet known to be zero.
        let (mut lo, mut hi) = ([0usize; 3], n);
        let row = |i: usize, j: usize| &d[(i * n[1] + j) * n[2]..][..n[2]];
        // Any non-zero voxel (NaN counts) in the contiguous k-rows of the slab
        // `index[axis] == at` (axis 0 or 1) within `lo..hi` on the other axes?
        // 16-value blocks vectorise; the scan stops at the first occupied block.
        let occupied = |axis: usize, at: usize, lo: &[usize; 3], hi: &[usize; 3]| {
            let others = if axis == 0 {
                lo[1]..hi[1]
            } else {
                lo[0]..hi[0]
            };
            others.into_iter().any(|x| {
                let r = if axis == 0 { row(at, x) } else { row(x, at) };
                r.chunks(16)
                    .any(|c| c.iter().fold(false, |acc, &v| acc | (v != 0.0)))
            })
        };
        for axis in 0..2 {
            while lo[axis] < hi[axis] && !occupied(axis, lo[axis], &lo, &hi) {
                lo[axis] += 1;
            }
            if lo[axis] == hi[axis] {
                return None;
            }
            while !occupied(axis, hi[axis] - 1, &lo, &hi) {
                hi[axis] -= 1;
            }
        }
        // Axis 2 along the remaining rows: each row is only searched below the
        // lowest first non-zero and above the highest last non-zero found so far.
        let (mut k_lo, mut k_hi) = (n[2], 0);
        'rows: for i in lo[0]..hi[0] {
            for j in lo[1]..hi[1] {
                if k_lo == 0 && k_hi == n[2] {
                    break 'rows; // the whole axis is occupied: no row can widen it
                }
                let r = row(i, j);
                if let Some(p) = r[..k_lo].iter().position(|&v| v != 0.0) {
                    k_lo = p;
                }
                if let Some(p) = r[k_hi..].iter().rposition(|&v| v != 0.0) {
                    k_hi += p + 1;
                }
            }
        }
        if k_lo >= k_hi {
            return None;
        }
        (lo[2], hi[2]) = (k_lo, k_hi);
        let mut clip = Clip {
            lo: [0.0; 3],
            hi: [0.0; 3],
        };
        for a in 0..3 {
            clip.lo[a] = lo[a].saturating_sub(margin) as f64;
            clip.hi[a] = ((hi[a] + margin).min(n[a])) as f64;
        }
        Some(clip)
    }
}

pub(crate) fn check_method(method: Method, vol: &VolumeView) -> Result<()> {
    if let Method::Trilinear { step } | Method::Slices { step } | Method::Slabs { step } = method {
        if !(step.is_finite() && step > 0.0) {
            return Err(Error::Invalid {
                name: "step",
                expected: "a finite step > 0 mm".into(),
                actual: format!("{step}"),
            });
        }
        // Guard against a step so small a single image would take forever.
        let diag = (0..3)
            .map(|a| (vol.shape[a] as f64 * vol.spacing[a]).powi(2))
            .sum::<f64>()
            .sqrt();
        if diag / step > 1e6 {
            return Err(Error::Invalid {
                name: "step",
                expected: format!("at least {:.3e} mm for this volume", diag / 1e6),
                actual: format!("{step}"),
            });
        }
    }
    Ok(())
}

/// The detector pixels a render traces: `None` all of them, else a `(H, W)` row-major
/// flag per pixel; the others are 0 without a ray cast. What a caller that reads only
/// some pixels (the refinement's region of interest and its filters' reach) passes.
pub type PixelMask<'a> = Option<&'a [bool]>;

/// `mask` checked against the detector: `H * W` flags or none.
pub(crate) fn check_mask(mask: PixelMask, proj: &Projector) -> Result<()> {
    match mask {
        Some(m) if m.len() != proj.n_pixels() => Err(Error::Shape {
            name: "mask",
            expected: format!(
                "({}, {}) pixel flags, the detector's",
                proj.height, proj.width
            ),
            actual: format!("{} flags", m.len()),
        }),
        _ => Ok(()),
    }
}

/// Whether pixel (row `v`, column `u`) of a `w`-wide detector is traced under `mask`.
#[inline(always)]
pub(crate) fn traced(mask: PixelMask, w: usize, v: usize, u: usize) -> bool {
    mask.is_none_or(|m| m[v * w + u])
}

/// Render `poses.len()` DRRs into `out`, laid out `(B, H, W)` row-major, the pixels
/// `mask` leaves out set to 0 ([`PixelMask`]).
///
/// Volume values are not scanned up front; if a NaN or inf voxel reaches a ray (or a
/// line integral overflows float32) the render fails with [`Error::Invalid`].
pub fn render(
    vol: &VolumeView,
    poses: &[Pose],
    proj: &Projector,
    method: Method,
    mask: PixelMask,
    out: &mut [f32],
) -> Result<()> {
    if let Method::Slabs { .. } = method {
        return Err(Error::Invalid {
            name: "method",
            expected: "siddon, trilinear or slices here (slabs need their stack: render_slabs)"
                .into(),
            actual: "slabs".into(),
        });
    }
    check_method(method, vol)?;
    render_on(vol, None, poses, proj, method, mask, out)
}

/// [`render`] with [`Method::Slabs`]: `stack` is [`slabs::stack`] of `vol` built for
/// the planes per sample of `step` ([`slabs::planes_per_sample`]).
pub fn render_slabs(
    vol: &VolumeView,
    stack: &[f32],
    poses: &[Pose],
    proj: &Projector,
    step: f64,
    mask: PixelMask,
    out: &mut [f32],
) -> Result<()> {
    check_method(Method::Slabs { step }, vol)?;
    let layout = slabs::Layout::new(vol.shape, slabs::planes_per_sample(step, &vol.spacing))?;
    if stack.len() != layout.len {
        return Err(Error::Shape {
            name: "slabs",
            expected: format!(
                "{} values (the stack of this volume for step {step} mm)",
                layout.len
            ),
            actual: format!("{} values", stack.len()),
        });
    }
    render_on(
        vol,
        Some((stack, layout)),
        poses,
        proj,
        Method::Slabs { step },
        mask,
        out,
    )
}

/// The renderers' shared body (its caller checked `method`): rays clipped to `vol`'s
/// occupied box, gathers from the volume itself, or from its slab stack for
/// [`Method::Slabs`].
fn render_on(
    vol: &VolumeView,
    stack: Option<(&[f32], slabs::Layout)>,
    poses: &[Pose],
    proj: &Projector,
    method: Method,
    mask: PixelMask,
    out: &mut [f32],
) -> Result<()> {
    let (h, w) = (proj.height, proj.width);
    if out.len() != poses.len() * h * w {
        return Err(Error::Shape {
            name: "out",
            expected: format!("{} values", poses.len() * h * w),
            actual: format!("{}", out.len()),
        });
    }
    check_mask(mask, proj)?;
    // the reach of each interpolant beyond the non-zero voxels; for slabs, enough
    // that an end sample's whole slab lies in the zeros when a ray starts or stops
    // at the clip box rather than at the grid's face (its slab covers only that part,
    // and a sheared slab reaches up to k/2 + 1 planes sideways)
    let margin = match method {
        Method::Siddon => 0,
        Method::Trilinear { .. } | Method::Slices { .. } => 1,
        Method::Slabs { step } => {
            let k = slabs::planes_per_sample(step, &vol.spacing)
                .into_iter()
                .max()
                .unwrap_or(1);
            k + 2 + k / 2 + 1
        }
    };
    let Some(clip) = Clip::occupied(vol, margin) else {
        out.iter_mut().for_each(|x| *x = 0.0);
        return Ok(());
    };
    let (data, layout) = match stack {
        Some((d, l)) => (d, Some(l)),
        None => (vol.data, None),
    };
    let src = VolumeView { data, ..*vol };
    let plan = match method {
        Method::Slices { step } | Method::Slabs { step } => Plan::new(step, &vol.spacing),
        _ => Plan::new(1.0, &vol.spacing),
    };
    let frames: Vec<RayFrame> = poses.iter().map(|p| RayFrame::new(p, vol, proj)).collect();
    let column = |b: usize, u: usize, v0: usize, out: &mut [f32]| {
        let rays = ColumnRays {
            frame: &frames[b],
            clip: &clip,
            mask,
            w,
            u,
            v0,
        };
        // Rays in packets of consecutive pixels: neighbours, so their gathers share
        // cache lines and their step counts nearly agree.
        match method {
            Method::Siddon => column_packets::<_, LANES>(out, &rays, &SiddonKernel { vol }),
            Method::Trilinear { step } => column_packets::<_, { trilinear::LANES }>(
                out,
                &rays,
                &TrilinearKernel { vol, step },
            ),
            Method::Slices { .. } => column_packets::<_, { slices::LANES }>(
                out,
                &rays,
                &SlicesKernel {
                    vol,
                    plan,
                    layout: None,
                },
            ),
            Method::Slabs { .. } => column_packets::<_, { slices::LANES }>(
                out,
                &rays,
                &SlicesKernel {
                    vol: &src,
                    plan,
                    layout,
                },
            ),
        }
    };
    for_each_column_tiled(poses.len(), h, w, out, column);
    check_output(out)
}

/// The rays of one column segment: pixels `(v0 + v, u)` of one pose's detector.
struct ColumnRays<'a> {
    frame: &'a RayFrame,
    clip: &'a Clip,
    mask: PixelMask<'a>,
    w: usize,
    u: usize,
    v0: usize,
}

impl ColumnRays<'_> {
    /// The ray of pixel `v` of the segment, `None` where it misses or is masked out.
    #[inline(always)]
    fn ray(&self, v: usize) -> Option<Ray> {
        if traced(self.mask, self.w, self.v0 + v, self.u) {
            self.frame
                .ray(self.clip, self.u as f64, (self.v0 + v) as f64)
        } else {
            None
        }
    }
}

/// One method's set-up of a ray and integration of a packet of them. Methods, not
/// closures, so that they inline into the packet loop and compile with it.
trait Kernel {
    type Item: Copy + Default;
    fn setup(&self, ray: &Ray) -> Self::Item;
    fn integrate(&self, items: &[Self::Item], sums: &mut [f64]);
}

struct SiddonKernel<'a> {
    vol: &'a VolumeView<'a>,
}

impl Kernel for SiddonKernel<'_> {
    type Item = Walk;
    #[inline(always)]
    fn setup(&self, ray: &Ray) -> Walk {
        Walk::new(self.vol, ray)
    }
    #[inline(always)]
    fn integrate(&self, items: &[Walk], sums: &mut [f64]) {
        siddon::integrate(self.vol.data, items, sums)
    }
}

struct TrilinearKernel<'a> {
    vol: &'a VolumeView<'a>,
    step: f64,
}

impl Kernel for TrilinearKernel<'_> {
    type Item = March;
    #[inline(always)]
    fn setup(&self, ray: &Ray) -> March {
        March::new(ray, self.step)
    }
    #[inline(always)]
    fn integrate(&self, items: &[March], sums: &mut [f64]) {
        trilinear::integrate(self.vol, items, sums)
    }
}

/// The slice march on `vol` itself, or on its slab stack (`vol` then holds the stack's
/// values, `layout` its copies).
struct SlicesKernel<'a> {
    vol: &'a VolumeView<'a>,
    plan: Plan,
    layout: Option<slabs::Layout>,
}

impl Kernel for SlicesKernel<'_> {
    type Item = Slices;
    #[inline(always)]
    fn setup(&self, ray: &Ray) -> Slices {
        let sl = Slices::new(ray, &self.plan, self.vol.shape);
        self.layout.as_ref().map_or(sl, |l| sl.on_stack(l))
    }
    #[inline(always)]
    fn integrate(&self, items: &[Slices], sums: &mut [f64]) {
        slices::integrate(self.vol, items, sums)
    }
}

/// [`packet_column`], compiled for AVX2 + FMA where the CPU has them: the ray set-up
/// (clipping, the march's lattice) is scalar f64 code, which the baseline x86-64
/// target compiles to SSE2 only; inlined here it compiles with the packet loop. The
/// same operations in the same order (Rust never fuses a multiply and an add on its
/// own), so the same bits.
#[inline]
fn column_packets<K: Kernel, const L: usize>(out: &mut [f32], rays: &ColumnRays, kernel: &K) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU supports AVX2 and FMA (checked above).
        unsafe { packet_column_avx2::<K, L>(out, rays, kernel) };
        return;
    }
    packet_column::<K, L>(out, rays, kernel)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn packet_column_avx2<K: Kernel, const L: usize>(
    out: &mut [f32],
    rays: &ColumnRays,
    kernel: &K,
) {
    packet_column::<K, L>(out, rays, kernel)
}

/// Fill a column segment `out` (pixel `v` has ray `rays.ray(v)`) in chunks of `L`
/// rays: each hit is set up by the kernel, a chunk's parametric integrals come from
/// its `integrate`, and pixels get them times their ray's mm per unit parameter.
#[inline(always)]
fn packet_column<K: Kernel, const L: usize>(out: &mut [f32], rays: &ColumnRays, kernel: &K) {
    for (c, chunk) in out.chunks_mut(L).enumerate() {
        let mut items = [K::Item::default(); L];
        let mut at = [(0usize, 0f64); L];
        let mut k = 0;
        for (j, px) in chunk.iter_mut().enumerate() {
            *px = 0.0;
            if let Some(r) = rays.ray(c * L + j) {
                items[k] = kernel.setup(&r);
                at[k] = (j, r.length);
                k += 1;
            }
        }
        let mut sums = [0f64; L];
        kernel.integrate(&items[..k], &mut sums);
        for (&(j, length), s) in at[..k].iter().zip(sums) {
            chunk[j] = (s * length) as f32;
        }
    }
}

/// Pixel tiles rays are scheduled in: `TILE_U` detector columns by `TILE_V` rows.
/// Neighbouring rays cross neighbouring voxels, so a tile reuses the cache lines
/// its first rays brought in. In the canonical views the detector's v axis runs
/// along volume axis 2, the contiguous one, so a tall tile's rays share most lines
/// (and a packet of consecutive v rays gathers from few lines); tiles are ordered
/// down the image first, so the next tile a thread takes continues the same voxel
/// columns while they are still in its cache. Measured on the chest CT at 128^2
/// (1 thread, scalar loop, no prefetch): 8x8 row-major tiles 57 ms, 4x32 column-major
/// 47 ms. A column segment of TILE_V = LANES rays is one packet call.
const TILE_U: usize = 4;
const TILE_V: usize = LANES;

/// Fill `out` (`(B, H, W)` row-major) by calling `column(b, u, v0, seg)` for the
/// column segments `seg` = pixels `(v0.., u)` of each tile, in parallel over tiles.
/// A tile is computed column-major on the stack, then written to its own pixels of
/// `out` (no image-sized scratch buffer to allocate and copy per render).
fn for_each_column_tiled(
    batch: usize,
    h: usize,
    w: usize,
    out: &mut [f32],
    column: impl Fn(usize, usize, usize, &mut [f32]) + Sync,
) {
    let (tv, tu) = (h.div_ceil(TILE_V), w.div_ceil(TILE_U));
    assert_eq!(out.len(), batch * h * w, "out holds (B, H, W) pixels");
    let dst = Pixels(out.as_mut_ptr());
    (0..batch * tv * tu).into_par_iter().for_each(|t| {
        let (b, r) = (t / (tv * tu), t % (tv * tu));
        let (v0, u0) = (r % tv * TILE_V, r / tv * TILE_U);
        let rows = TILE_V.min(h - v0);
        let mut tile = [0f32; TILE_U * TILE_V];
        for du in 0..TILE_U.min(w - u0) {
            let seg = &mut tile[du * TILE_V..][..rows];
            column(b, u0 + du, v0, seg);
            for (dv, &x) in seg.iter().enumerate() {
                // SAFETY: pixel (b, v0 + dv, u0 + du) is inside `out` (dv < rows,
                // du < the tile's width) and belongs to this tile alone.
                unsafe { dst.write((b * h + v0 + dv) * w + u0 + du, x) };
            }
        }
    });
}

/// The output image shared by the tile tasks, each writing only its own pixels.
#[derive(Clone, Copy)]
struct Pixels(*mut f32);

// SAFETY: tasks write disjoint pixels of one live buffer (see for_each_column_tiled).
unsafe impl Send for Pixels {}
unsafe impl Sync for Pixels {}

impl Pixels {
    /// # Safety
    /// `i` must be in bounds of the buffer and written by no other task.
    unsafe fn write(self, i: usize, x: f32) {
        // SAFETY: the caller's contract.
        unsafe { *self.0.add(i) = x };
    }
}

/// Volume values are not scanned up front (that alone would read the whole grid per
/// render); a NaN or inf voxel that any ray reaches makes its pixel non-finite, and
/// that is reported here. Voxels no ray reaches cannot affect the images.
fn check_output(out: &[f32]) -> Result<()> {
    const EXP: u32 = 0x7f80_0000;
    let bad = out.chunks(4096).any(|c| {
        c.iter()
            .fold(false, |acc, v| acc | (v.to_bits() & EXP == EXP))
    });
    if bad {
        Err(Error::Invalid {
            name: "volume",
            expected: "finite attenuation values".into(),
            actual: "non-finite DRR pixels (a ray crossed a NaN or inf voxel, or its line \
                     integral overflowed float32)"
                .into(),
        })
    } else {
        Ok(())
    }
}

/// Render one Siddon DRR per label in `labels` in a single traversal: channel `c`
/// integrates the volume over voxels whose `label_map` value is `labels[c]`.
/// `out` is laid out `(B, L, H, W)`.
pub fn render_labels(
    vol: &VolumeView,
    label_map: &[u8],
    labels: &[u8],
    poses: &[Pose],
    proj: &Projector,
    out: &mut [f32],
) -> Result<()> {
    if label_map.len() != vol.data.len() {
        return Err(Error::Shape {
            name: "label_map",
            expected: format!("the volume's shape {:?}", vol.shape),
            actual: format!("{} values", label_map.len()),
        });
    }
    let nl = labels.len();
    if nl == 0 {
        return Err(Error::Invalid {
            name: "labels",
            expected: "at least one label".into(),
            actual: "[]".into(),
        });
    }
    let mut lut = [usize::MAX; 256];
    for (c, &l) in labels.iter().enumerate() {
        if lut[l as usize] != usize::MAX {
            return Err(Error::Invalid {
                name: "labels",
                expected: "distinct label values".into(),
                actual: format!("{labels:?}"),
            });
        }
        lut[l as usize] = c;
    }
    let (h, w) = (proj.height, proj.width);
    let npix = h * w;
    if out.len() != poses.len() * nl * npix {
        return Err(Error::Shape {
            name: "out",
            expected: format!("{} values", poses.len() * nl * npix),
            actual: format!("{}", out.len()),
        });
    }
    let Some(clip) = Clip::occupied(vol, 0) else {
        out.iter_mut().for_each(|x| *x = 0.0);
        return Ok(());
    };
    let frames: Vec<RayFrame> = poses.iter().map(|p| RayFrame::new(p, vol, proj)).collect();
    // Pixel-major scratch (B, H, W, L) so each row task owns a contiguous chunk;
    // transposed to (B, L, H, W) afterwards (cheap next to the traversal).
    let mut scratch = vec![0f32; out.len()];
    scratch
        .par_chunks_mut(w * nl)
        .enumerate()
        .for_each(|(row, line)| {
            let (b, v) = (row / h, row % h);
            let frame = &frames[b];
            let mut acc = vec![0f64; nl];
            for u in 0..w {
                let Some(ray) = frame.ray(&clip, u as f64, v as f64) else {
                    continue;
                };
                acc.iter_mut().for_each(|a| *a = 0.0);
                Walk::new(vol, &ray).visit(vol.data, |i, len| {
                    let c = lut[label_map[i] as usize];
                    if c != usize::MAX {
                        acc[c] += vol.data[i] as f64 * len;
                    }
                });
                for c in 0..nl {
                    line[u * nl + c] = (acc[c] * ray.length) as f32;
                }
            }
        });
    check_output(&scratch)?;
    out.par_chunks_mut(nl * npix)
        .zip(scratch.par_chunks(nl * npix))
        .for_each(|(dst, src)| {
            for p in 0..npix {
                for c in 0..nl {
                    dst[c * npix + p] = src[p * nl + c];
                }
            }
        });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn projector(n: usize) -> Projector {
        Projector::new(1000.0, (1.6, 1.6), (n, n), None).unwrap()
    }

    /// One `n x n` DRR of `vol` under `pose` by `method`.
    fn render_one(vol: &VolumeView, pose: Pose, n: usize, method: Method) -> Vec<f32> {
        let mut img = vec![0f32; n * n];
        render(vol, &[pose], &projector(n), method, None, &mut img).unwrap();
        img
    }

    /// Relative L1 distance of `a` from `b`.
    fn rel_l1(a: &[f32], b: &[f32]) -> f64 {
        let l1: f64 = b.iter().map(|x| x.abs() as f64).sum();
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs() as f64)
            .sum::<f64>()
            / l1
    }

    /// Chord length of the ray source->det through the axis-aligned box [lo, hi].
    fn box_chord(src: Vector3<f64>, det: Vector3<f64>, lo: Vector3<f64>, hi: Vector3<f64>) -> f64 {
        let d = det - src;
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        for a in 0..3 {
            if d[a].abs() < 1e-15 {
                if src[a] < lo[a] || src[a] > hi[a] {
                    return 0.0;
                }
                continue;
            }
            let (p, q) = ((lo[a] - src[a]) / d[a], (hi[a] - src[a]) / d[a]);
            t0 = t0.max(p.min(q));
            t1 = t1.min(p.max(q));
        }
        (t1 - t0).max(0.0) * d.norm()
    }

    #[test]
    fn siddon_uniform_box_equals_chord_length() {
        // a 3 x 4 x 5 mm-spaced box, uniform mu, under an oblique pose
        let shape = [10, 12, 9];
        let spacing = [3.0, 4.0, 5.0];
        let data = vec![0.02f32; 10 * 12 * 9];
        let vol = VolumeView::new(&data, shape, spacing, [-13.5, -22.0, -20.0]).unwrap();
        let pose =
            Pose::from_axis_angle(Vector3::new(0.4, -0.7, 0.2), Vector3::new(3.0, -4.0, 700.0));
        let proj = projector(32);
        let mut img = vec![0f32; 32 * 32];
        render(&vol, &[pose], &proj, Method::Siddon, None, &mut img).unwrap();
        let inv = pose.inverse();
        let lo = Vector3::new(-15.0, -24.0, -22.5);
        let hi = lo + Vector3::new(30.0, 48.0, 45.0);
        let mut hit = 0;
        for v in 0..32 {
            for u in 0..32 {
                let det = inv.apply(&proj.detector_point(u as f64, v as f64));
                let want = 0.02 * box_chord(inv.t, det, lo, hi);
                assert_relative_eq!(
                    img[v * 32 + u] as f64,
                    want,
                    epsilon = 1e-4,
                    max_relative = 1e-5
                );
                hit += (want > 0.0) as usize;
            }
        }
        assert!(hit > 100, "the box must cover part of the image ({hit} px)");
        // trilinear with the clamped-edge interpolant is exact on a uniform box too
        let mut tri = vec![0f32; 32 * 32];
        render(
            &vol,
            &[pose],
            &proj,
            Method::Trilinear { step: 0.7 },
            None,
            &mut tri,
        )
        .unwrap();
        for (a, b) in tri.iter().zip(&img) {
            assert_relative_eq!(*a, *b, epsilon = 1e-4, max_relative = 1e-5);
        }
        // and the slice march, on every plane and on every other / third plane: the end
        // samples stand for their part of the clipped segment, so the chord is exact
        for step in [1.0, 8.0, 13.0] {
            let mut sl = vec![0f32; 32 * 32];
            render(&vol, &[pose], &proj, Method::Slices { step }, None, &mut sl).unwrap();
            for (a, b) in sl.iter().zip(&img) {
                assert_relative_eq!(*a, *b, epsilon = 1e-4, max_relative = 1e-5);
            }
        }
    }

    #[test]
    fn slices_agree_with_a_fine_trilinear_march_on_a_smooth_volume() {
        // a smooth blob: one plane per sample integrates the same interpolant as a
        // 0.05-voxel trilinear march, to the midpoint rule's O(h^2)
        let shape = [40, 36, 30];
        let spacing = [1.0, 1.2, 1.5];
        let mut data = vec![0f32; 40 * 36 * 30];
        for i in 0..40 {
            for j in 0..36 {
                for k in 0..30 {
                    let r2 = ((i as f64 - 20.0) / 9.0).powi(2)
                        + ((j as f64 - 17.0) / 8.0).powi(2)
                        + ((k as f64 - 14.0) / 7.0).powi(2);
                    data[(i * 36 + j) * 30 + k] = (0.03 * (-r2).exp()) as f32;
                }
            }
        }
        let vol = VolumeView::new(&data, shape, spacing, [-20.0, -21.0, -22.0]).unwrap();
        for pose in [
            Pose::from_axis_angle(Vector3::new(0.4, -0.7, 0.2), Vector3::new(1.0, -2.0, 700.0)),
            Pose::canonical_view(0.0, 700.0),
            Pose::canonical_view(45.0, 700.0),
        ] {
            let fine = render_one(&vol, pose, 32, Method::Trilinear { step: 0.05 });
            let sl = render_one(&vol, pose, 32, Method::Slices { step: 1.0 });
            let err = rel_l1(&sl, &fine);
            assert!(err < 2e-3, "rel. L1 {err}");
        }
    }

    #[test]
    fn slabs_keep_the_accuracy_the_slice_march_loses_at_large_steps() {
        // random voxels (the midpoint rule's worst case), near-axis-parallel rays: at
        // k = 4 planes a sample the slab march is several times closer to a fine
        // trilinear march than the plain slice march (measured ~10x; what is left is
        // mostly the end samples, whose slab reaches past the ray's ends)
        let shape = [30, 26, 22];
        let mut rng = crate::rng::Rng::new(11);
        let data: Vec<f32> = (0..30 * 26 * 22).map(|_| rng.uniform() as f32).collect();
        let vol = VolumeView::new(&data, shape, [1.0; 3], [-15.0, -12.0, -10.0]).unwrap();
        let proj = projector(24);
        let k = 4.0;
        let planes = slabs::planes_per_sample(k, &vol.spacing);
        let mut stack = vec![0f32; slabs::Layout::new(shape, planes).unwrap().len];
        slabs::stack(&vol, planes, &slabs::NO_SHEAR, &mut stack).unwrap();
        for azimuth in [0.0, std::f64::consts::FRAC_PI_2] {
            let pose = Pose::canonical_view(azimuth, 700.0);
            let fine = render_one(&vol, pose, 24, Method::Trilinear { step: 0.05 });
            let sl = render_one(&vol, pose, 24, Method::Slices { step: k });
            let mut sb = vec![0f32; 24 * 24];
            render_slabs(&vol, &stack, &[pose], &proj, k, None, &mut sb).unwrap();
            let (e_sl, e_sb) = (rel_l1(&sl, &fine), rel_l1(&sb, &fine));
            assert!(
                e_sb < 1.5e-2 && e_sb * 5.0 < e_sl,
                "azimuth {azimuth}: slabs {e_sb}, slices {e_sl}"
            );
        }
        // a view 30 deg off an axis: a stack sheared along its central ray keeps the
        // accuracy, the axis-aligned one loses it to the rays' tilt within their slabs
        // (random voxels, k = 4: measured 2.7x closer)
        let pose = Pose::canonical_view(std::f64::consts::PI / 6.0, 700.0);
        let d = pose.r.transpose() * Vector3::z();
        let [m, a, b] = slices::dominant_axes(&d);
        let mut shear = slabs::NO_SHEAR;
        shear[m] = [d[a] / d[m], d[b] / d[m]];
        let mut sheared = vec![0f32; stack.len()];
        slabs::stack(&vol, planes, &shear, &mut sheared).unwrap();
        let fine = render_one(&vol, pose, 24, Method::Trilinear { step: 0.05 });
        let (mut sa, mut ss) = (vec![0f32; 24 * 24], vec![0f32; 24 * 24]);
        render_slabs(&vol, &stack, &[pose], &proj, k, None, &mut sa).unwrap();
        render_slabs(&vol, &sheared, &[pose], &proj, k, None, &mut ss).unwrap();
        let (e_a, e_s) = (rel_l1(&sa, &fine), rel_l1(&ss, &fine));
        assert!(e_s * 2.0 < e_a, "30 deg: sheared {e_s}, axis-aligned {e_a}");
        // a stack of the wrong size, and slabs through `render`, are errors
        let mut img = vec![0f32; 24 * 24];
        let pose = Pose::canonical_view(0.0, 700.0);
        assert!(render_slabs(&vol, &stack[1..], &[pose], &proj, k, None, &mut img).is_err());
        assert!(render(
            &vol,
            &[pose],
            &proj,
            Method::Slabs { step: k },
            None,
            &mut img
        )
        .is_err());
    }

    #[test]
    fn rays_missing_the_volume_are_zero_and_batches_match() {
        let data = vec![1.0f32; 8];
        let vol = VolumeView::new(&data, [2, 2, 2], [1.0; 3], [-0.5; 3]).unwrap();
        let far = Pose::from_axis_angle(Vector3::zeros(), Vector3::new(5000.0, 0.0, 700.0));
        let near = Pose::from_axis_angle(Vector3::zeros(), Vector3::new(0.0, 0.0, 700.0));
        let proj = projector(8);
        let mut out = vec![0f32; 2 * 64];
        render(&vol, &[far, near], &proj, Method::Siddon, None, &mut out).unwrap();
        assert!(out[..64].iter().all(|&x| x == 0.0));
        assert!(out[64..].iter().any(|&x| x > 0.0));
        let mut single = vec![0f32; 64];
        render(&vol, &[near], &proj, Method::Siddon, None, &mut single).unwrap();
        assert_eq!(&out[64..], &single[..]);
    }

    #[test]
    fn masked_pixels_are_zero_and_the_rest_unchanged() {
        let shape = [9, 10, 11];
        let data: Vec<f32> = (0..990).map(|i| ((i * 37) % 11) as f32 * 0.01).collect();
        let vol = VolumeView::new(&data, shape, [2.0, 1.5, 1.0], [-9.0, -7.5, -5.5]).unwrap();
        let poses = [
            Pose::canonical_view(0.3, 700.0),
            Pose::canonical_view(1.9, 690.0),
        ];
        let proj = projector(16);
        // a diamond of traced pixels, not aligned with the tiles
        let mask: Vec<bool> = (0..256i32)
            .map(|p| (p / 16 - 7).abs() + (p % 16 - 9).abs() < 6)
            .collect();
        let k = 2.0;
        let planes = slabs::planes_per_sample(k, &vol.spacing);
        let mut stack = vec![0f32; slabs::Layout::new(shape, planes).unwrap().len];
        slabs::stack(&vol, planes, &slabs::NO_SHEAR, &mut stack).unwrap();
        for m in [
            Method::Siddon,
            Method::Trilinear { step: 0.7 },
            Method::Slices { step: 1.5 },
            Method::Slabs { step: k },
        ] {
            let (mut full, mut part) = (vec![0f32; 512], vec![1f32; 512]);
            if let Method::Slabs { step } = m {
                render_slabs(&vol, &stack, &poses, &proj, step, None, &mut full).unwrap();
                render_slabs(&vol, &stack, &poses, &proj, step, Some(&mask), &mut part).unwrap();
            } else {
                render(&vol, &poses, &proj, m, None, &mut full).unwrap();
                render(&vol, &poses, &proj, m, Some(&mask), &mut part).unwrap();
            }
            for (i, (&a, &b)) in full.iter().zip(&part).enumerate() {
                assert_eq!(b, if mask[i % 256] { a } else { 0.0 }, "{m:?} pixel {i}");
            }
            assert!(full
                .iter()
                .zip(&mask.repeat(2))
                .any(|(&a, &t)| t && a > 0.0));
        }
        let mut jf = vec![0f32; 2 * jacobian::DOF * 256];
        let mut jp = vec![1f32; 2 * jacobian::DOF * 256];
        jacobian::jacobian(&vol, &poses, &proj, [0.0; 3], None, &mut jf).unwrap();
        jacobian::jacobian(&vol, &poses, &proj, [0.0; 3], Some(&mask), &mut jp).unwrap();
        for (i, (&a, &b)) in jf.iter().zip(&jp).enumerate() {
            assert_eq!(b, if mask[i % 256] { a } else { 0.0 }, "jacobian value {i}");
        }
        // a mask of another detector's size is an error, not a panic
        let mut img = vec![0f32; 256];
        assert!(render(
            &vol,
            &poses[..1],
            &proj,
            Method::Siddon,
            Some(&mask[1..]),
            &mut img
        )
        .is_err());
        assert!(jacobian::jacobian(
            &vol,
            &poses[..1],
            &proj,
            [0.0; 3],
            Some(&mask[1..]),
            &mut jf[..1536]
        )
        .is_err());
    }

    #[test]
    fn label_channels_sum_to_the_full_drr() {
        let shape = [6, 6, 6];
        let data: Vec<f32> = (0..216).map(|i| (i % 7) as f32 * 0.01).collect();
        let labels: Vec<u8> = (0..216).map(|i| (i % 3) as u8).collect();
        let vol = VolumeView::new(&data, shape, [2.0; 3], [-5.0; 3]).unwrap();
        let pose = Pose::canonical_view(0.3, 700.0);
        let proj = projector(16);
        let mut full = vec![0f32; 256];
        render(&vol, &[pose], &proj, Method::Siddon, None, &mut full).unwrap();
        let mut per = vec![0f32; 3 * 256];
        render_labels(&vol, &labels, &[0, 1, 2], &[pose], &proj, &mut per).unwrap();
        for p in 0..256 {
            let s = per[p] + per[256 + p] + per[512 + p];
            assert_relative_eq!(s, full[p], epsilon = 1e-5, max_relative = 1e-5);
        }
        assert!(render_labels(&vol, &labels, &[1, 1], &[pose], &proj, &mut per).is_err());
    }

    /// Rays of random poses through a random volume, and the volume.
    fn random_rays(seed: u64) -> (Vec<f32>, [usize; 3], Vec<Vec<Ray>>) {
        let shape = [21, 17, 13];
        let mut rng = crate::rng::Rng::new(seed);
        let data: Vec<f32> = (0..21 * 17 * 13).map(|_| rng.uniform() as f32).collect();
        let vol = VolumeView::new(&data, shape, [1.3, 0.9, 2.1], [-13.0, -7.5, -12.0]).unwrap();
        let proj = Projector::new(1000.0, (1.1, 0.7), (24, 40), None).unwrap();
        let mut poses = vec![
            Pose::canonical_view(0.0, 700.0),
            Pose::canonical_view(90.0, 650.0),
        ];
        for _ in 0..6 {
            let w = Vector3::new(
                rng.uniform() - 0.5,
                rng.uniform() - 0.5,
                rng.uniform() - 0.5,
            );
            let t = Vector3::new(
                rng.uniform() * 6.0 - 3.0,
                rng.uniform() * 6.0 - 3.0,
                600.0 + rng.uniform() * 200.0,
            );
            poses.push(Pose::from_axis_angle(w * 2.0, t));
        }
        let rays = poses
            .iter()
            .map(|pose| {
                let frame = RayFrame::new(pose, &vol, &proj);
                let clip = Clip::occupied(&vol, 1).unwrap();
                (0..proj.width * proj.height)
                    .filter_map(|p| {
                        frame.ray(&clip, (p % proj.width) as f64, (p / proj.width) as f64)
                    })
                    .collect()
            })
            .collect();
        (data, shape, rays)
    }

    #[test]
    fn packet_and_scalar_loops_agree() {
        // packets of every size (idle lanes, rays of unequal length, axis-parallel rays
        // through the canonical views) against the scalar loops, Siddon and trilinear
        let (data, shape, rays) = random_rays(7);
        let vol = VolumeView::new(&data, shape, [1.3, 0.9, 2.1], [-13.0, -7.5, -12.0]).unwrap();
        let mut checked = 0;
        for (i, rays) in rays.iter().enumerate() {
            assert!(rays.len() > 100, "pose {i}: {} rays hit", rays.len());
            let walks: Vec<Walk> = rays.iter().map(|r| Walk::new(&vol, r)).collect();
            for chunk in walks.chunks(1 + i % LANES) {
                let mut got = [0f64; LANES];
                siddon::integrate(vol.data, chunk, &mut got);
                for (w, g) in chunk.iter().zip(got) {
                    let mut want = 0.0;
                    w.visit(vol.data, |i, len| want += vol.data[i] as f64 * len);
                    assert_relative_eq!(g, want, epsilon = 1e-9, max_relative = 2e-6);
                    checked += 1;
                }
            }
            let sl: Vec<Slices> = rays
                .iter()
                .map(|r| Slices::new(r, &Plan::new(1.0 + (i % 3) as f64, &vol.spacing), vol.shape))
                .collect();
            for chunk in sl.chunks(1 + i % slices::LANES) {
                let mut got = [0f64; slices::LANES];
                slices::integrate(&vol, chunk, &mut got);
                for (r, g) in chunk.iter().zip(got) {
                    // f32 positions in the packets: a grazing ray's small integral differs most
                    assert_relative_eq!(g, r.scalar(&vol), epsilon = 1e-8, max_relative = 1e-4);
                    checked += 1;
                }
            }
            // the same march on a slab stack: each lane gathers from its own axis's copy
            let step = 1.0 + (i % 4) as f64;
            let k = slabs::planes_per_sample(step, &vol.spacing);
            let layout = slabs::Layout::new(vol.shape, k).unwrap();
            let mut stack = vec![0f32; layout.len];
            slabs::stack(&vol, k, &slabs::NO_SHEAR, &mut stack).unwrap();
            let on_stack = VolumeView {
                data: &stack,
                ..vol
            };
            let plan = Plan::new(step, &vol.spacing);
            let sl: Vec<Slices> = rays
                .iter()
                .map(|r| Slices::new(r, &plan, vol.shape).on_stack(&layout))
                .collect();
            for chunk in sl.chunks(1 + (i + 3) % slices::LANES) {
                let mut got = [0f64; slices::LANES];
                slices::integrate(&on_stack, chunk, &mut got);
                for (r, g) in chunk.iter().zip(got) {
                    assert_relative_eq!(
                        g,
                        r.scalar(&on_stack),
                        epsilon = 1e-8,
                        max_relative = 1e-4
                    );
                    checked += 1;
                }
            }
            let marches: Vec<March> = rays.iter().map(|r| March::new(r, 0.7)).collect();
            for chunk in marches.chunks(1 + i % trilinear::LANES) {
                let mut got = [0f64; trilinear::LANES];
                trilinear::integrate(&vol, chunk, &mut got);
                for (m, g) in chunk.iter().zip(got) {
                    assert_relative_eq!(g, m.scalar(&vol), epsilon = 1e-9, max_relative = 2e-5);
                    checked += 1;
                }
            }
        }
        assert!(checked > 6000, "{checked}");
    }

    #[test]
    fn ceil_without_libm() {
        for x in [0.0, 1e-12, 0.5, 1.0, 1.0 + 1e-12, 2.5, 7.0, 1e6 + 0.25] {
            assert_eq!(ceil_nonneg(x), x.ceil() as usize, "{x}");
        }
    }

    #[test]
    fn clip_box_is_the_non_zero_bounding_box() {
        // sparse random volumes, including empty ones and non-zeros on the faces
        let shape = [7, 9, 11];
        let mut seed = 1u64;
        let mut rnd = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) as usize
        };
        for trial in 0..200 {
            let mut data = vec![0f32; 7 * 9 * 11];
            for _ in 0..trial % 5 {
                let i = rnd() % data.len();
                data[i] = if trial % 7 == 0 { f32::NAN } else { 0.5 };
            }
            let vol = VolumeView::new(&data, shape, [1.0; 3], [0.0; 3]).unwrap();
            let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
            for i in 0..7 {
                for j in 0..9 {
                    for k in 0..11 {
                        if data[vol.index(i, j, k)] != 0.0 {
                            for (a, x) in [i, j, k].into_iter().enumerate() {
                                lo[a] = lo[a].min(x);
                                hi[a] = hi[a].max(x + 1);
                            }
                        }
                    }
                }
            }
            match Clip::occupied(&vol, 0) {
                None => assert_eq!(lo[0], usize::MAX, "trial {trial}"),
                Some(c) => {
                    for a in 0..3 {
                        assert_eq!(
                            (c.lo[a], c.hi[a]),
                            (lo[a] as f64, hi[a] as f64),
                            "trial {trial}"
                        );
                    }
                    let m = Clip::occupied(&vol, 1).unwrap();
                    for a in 0..3 {
                        assert_eq!(m.lo[a], lo[a].saturating_sub(1) as f64);
                        assert_eq!(m.hi[a], (hi[a] + 1).min(shape[a]) as f64);
                    }
                }
            }
        }
    }

    #[test]
    fn tiles_cover_odd_image_shapes() {
        // every pixel of a detector whose sides are not multiples of the tile equals
        // its own single-ray integral (uniform box: mu x chord)
        let data = vec![0.03f32; 6 * 7 * 8];
        let vol = VolumeView::new(&data, [6, 7, 8], [4.0; 3], [-10.0, -12.0, -14.0]).unwrap();
        let pose =
            Pose::from_axis_angle(Vector3::new(0.2, 0.9, -0.3), Vector3::new(1.0, 2.0, 700.0));
        let (h, w) = (TILE_V + 5, 2 * TILE_U + 3);
        let proj = Projector::new(1000.0, (3.0, 3.0), (h, w), None).unwrap();
        let mut img = vec![0f32; 2 * h * w];
        let far = Pose::from_axis_angle(Vector3::zeros(), Vector3::new(9000.0, 0.0, 700.0));
        render(&vol, &[far, pose], &proj, Method::Siddon, None, &mut img).unwrap();
        assert!(img[..h * w].iter().all(|&x| x == 0.0));
        let inv = pose.inverse();
        let lo = Vector3::new(-12.0, -14.0, -16.0);
        let hi = lo + Vector3::new(24.0, 28.0, 32.0);
        let mut hit = 0;
        for v in 0..h {
            for u in 0..w {
                let det = inv.apply(&proj.detector_point(u as f64, v as f64));
                let want = 0.03 * box_chord(inv.t, det, lo, hi);
                let got = img[h * w + v * w + u] as f64;
                assert_relative_eq!(got, want, epsilon = 1e-4, max_relative = 1e-5);
                hit += (want > 0.0) as usize;
            }
        }
        assert!(hit > 20, "{hit}");
    }

    #[test]
    fn non_finite_voxels_on_a_ray_are_reported() {
        let mut data = vec![0.01f32; 4 * 4 * 4];
        let proj = projector(8);
        let pose = Pose::canonical_view(0.0, 700.0);
        let mut out = vec![0f32; 64];
        let mut labels_out = vec![0f32; 64];
        let lm = vec![1u8; 64];
        for bad in [f32::NAN, f32::INFINITY, f32::MAX] {
            data[21] = bad;
            let vol = VolumeView::new(&data, [4, 4, 4], [2.0; 3], [-3.0; 3]).unwrap();
            for m in [Method::Siddon, Method::Trilinear { step: 0.5 }] {
                let err = render(&vol, &[pose], &proj, m, None, &mut out).unwrap_err();
                assert!(err.to_string().contains("non-finite"), "{err}");
            }
            assert!(render_labels(&vol, &lm, &[1], &[pose], &proj, &mut labels_out).is_err());
        }
    }

    #[test]
    fn rejects_bad_step() {
        let data = vec![1.0f32; 8];
        let vol = VolumeView::new(&data, [2, 2, 2], [1.0; 3], [0.0; 3]).unwrap();
        let mut out = vec![0f32; 16];
        let pose = Pose::canonical_view(0.0, 700.0);
        for step in [0.0, -1.0, f64::NAN, 1e-9] {
            assert!(render(
                &vol,
                &[pose],
                &projector(4),
                Method::Trilinear { step },
                None,
                &mut out
            )
            .is_err());
        }
    }
}
