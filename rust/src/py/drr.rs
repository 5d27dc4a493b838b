//! Bindings for the DRR renderers.

use super::{contiguous, poses_from_array, projector};
use crate::drr::{self, Method};
use crate::error::Error;
use crate::volume::VolumeView;
use numpy::ndarray::{ArrayD, IxDyn};
use numpy::{
    IntoPyArray, PyArray1, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods,
};
use pyo3::prelude::*;

/// Borrow a `(I, J, K)` float32 volume with its grid, validated (values included).
pub(crate) fn volume_view<'a>(
    data: &'a PyReadonlyArrayDyn<'_, f32>,
    spacing: (f64, f64, f64),
    origin: (f64, f64, f64),
) -> PyResult<VolumeView<'a>> {
    let view = grid_view(data, spacing, origin)?;
    view.check_values()?;
    Ok(view)
}

/// Borrow a `(I, J, K)` float32 volume with its grid validated but its values not
/// scanned: the DRR renderers report a NaN or inf voxel that reaches a pixel (see
/// `drr::render`), and a scan of every voxel would cost as much as a whole render of
/// a large CT (~20 ms for 512x512x133).
fn grid_view<'a>(
    data: &'a PyReadonlyArrayDyn<'_, f32>,
    spacing: (f64, f64, f64),
    origin: (f64, f64, f64),
) -> PyResult<VolumeView<'a>> {
    let shape = data.shape();
    if shape.len() != 3 {
        return Err(Error::Shape {
            name: "volume",
            expected: "(I, J, K)".into(),
            actual: format!("{shape:?}"),
        }
        .into());
    }
    let view = VolumeView::new(
        contiguous("volume", data)?,
        [shape[0], shape[1], shape[2]],
        [spacing.0, spacing.1, spacing.2],
        [origin.0, origin.1, origin.2],
    )?;
    Ok(view)
}

/// Borrow a uint8 label map that must share the volume's shape.
pub(crate) fn label_map_view<'a>(
    label_map: &'a PyReadonlyArrayDyn<'_, u8>,
    volume: &PyReadonlyArrayDyn<'_, f32>,
) -> PyResult<&'a [u8]> {
    if label_map.shape() != volume.shape() {
        return Err(Error::Shape {
            name: "label_map",
            expected: format!("the volume's shape {:?}", volume.shape()),
            actual: format!("{:?}", label_map.shape()),
        }
        .into());
    }
    contiguous("label_map", label_map)
}

fn method(name: &str, step: Option<f64>, spacing: (f64, f64, f64)) -> PyResult<Method> {
    match (name, step) {
        ("siddon", None) => Ok(Method::Siddon),
        ("siddon", Some(_)) => Err(Error::Invalid {
            name: "step",
            expected: "None for method='siddon' (it is exact)".into(),
            actual: format!("{step:?}"),
        }
        .into()),
        // Default step: half the finest voxel spacing (Nyquist for the interpolant).
        ("trilinear", s) => Ok(Method::Trilinear {
            step: s.unwrap_or(0.5 * spacing.0.min(spacing.1).min(spacing.2)),
        }),
        // Default step: every plane of the dominant axis.
        ("slices", s) => Ok(Method::Slices {
            step: s.unwrap_or(spacing.0.min(spacing.1).min(spacing.2)),
        }),
        // No default: the stack and the render must agree on it (Volume.slab_step).
        ("slabs", Some(step)) => Ok(Method::Slabs { step }),
        ("slabs", None) => Err(Error::Invalid {
            name: "step",
            expected: "a step (mm) for method='slabs', the one its stack was built for".into(),
            actual: "None".into(),
        }
        .into()),
        (other, _) => Err(Error::Invalid {
            name: "method",
            expected: "'siddon', 'trilinear', 'slices' or 'slabs'".into(),
            actual: format!("'{other}'"),
        }
        .into()),
    }
}

/// The `(H, W)` bool pixel mask of a render (`drr::PixelMask`), its shape the detector's.
fn pixel_mask<'a>(
    mask: &'a Option<PyReadonlyArrayDyn<'_, bool>>,
    shape: (usize, usize),
) -> PyResult<Option<&'a [bool]>> {
    let Some(m) = mask else { return Ok(None) };
    if m.shape() != [shape.0, shape.1] {
        return Err(Error::Shape {
            name: "mask",
            expected: format!("({}, {}), the detector's shape", shape.0, shape.1),
            actual: format!("{:?}", m.shape()),
        }
        .into());
    }
    Ok(Some(contiguous("mask", m)?))
}

/// DRRs of `volume` under each pose: `(B, H, W)` float32, 0 where `mask` is false.
/// `method="slabs"` reads `slabs`, the volume's `slab_stack` for the same step.
#[pyfunction]
#[pyo3(signature = (volume, spacing, origin, poses, sdd, pixel_spacing, shape, principal_point, method="siddon", step=None, slabs=None, mask=None))]
#[allow(clippy::too_many_arguments)]
fn render_drr<'py>(
    py: Python<'py>,
    volume: PyReadonlyArrayDyn<'py, f32>,
    spacing: (f64, f64, f64),
    origin: (f64, f64, f64),
    poses: PyReadonlyArrayDyn<'py, f64>,
    sdd: f64,
    pixel_spacing: (f64, f64),
    shape: (usize, usize),
    principal_point: (f64, f64),
    method: &str,
    step: Option<f64>,
    slabs: Option<PyReadonlyArrayDyn<'py, f32>>,
    mask: Option<PyReadonlyArrayDyn<'py, bool>>,
) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let vol = grid_view(&volume, spacing, origin)?;
    let (poses, _) = poses_from_array(&poses)?;
    let proj = projector(sdd, pixel_spacing, shape, principal_point)?;
    let mask = pixel_mask(&mask, shape)?;
    let m = self::method(method, step, spacing)?;
    let mut out = vec![0f32; poses.len() * proj.n_pixels()];
    match (m, &slabs) {
        (Method::Slabs { step }, Some(stack)) => {
            if stack.ndim() != 1 {
                return Err(Error::Shape {
                    name: "slabs",
                    expected: "the volume's 1-D slab_stack".into(),
                    actual: format!("shape {:?}", stack.shape()),
                }
                .into());
            }
            let stack = contiguous("slabs", stack)?;
            py.detach(|| drr::render_slabs(&vol, stack, &poses, &proj, step, mask, &mut out))?
        }
        (Method::Slabs { .. }, None) => {
            return Err(Error::Invalid {
                name: "slabs",
                expected: "the volume's slab_stack for method='slabs'".into(),
                actual: "None".into(),
            }
            .into())
        }
        (_, Some(_)) => {
            return Err(Error::Invalid {
                name: "slabs",
                expected: "None unless method='slabs'".into(),
                actual: format!("a stack with method='{method}'"),
            }
            .into())
        }
        (_, None) => py.detach(|| drr::render(&vol, &poses, &proj, m, mask, &mut out))?,
    }
    let arr = ArrayD::from_shape_vec(IxDyn(&[poses.len(), shape.0, shape.1]), out)
        .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}

/// The slab stack of `volume` for the slab march at `step` mm, flat: copy `a` holds the
/// multiples of `k_a` planes along axis `a`, each averaged over the planes a sample of
/// a ray dominant along `a` stands for (`drr::slabs::Layout`), along the line of slopes
/// `shear[a]` (`drr::slabs::Shear`; default none).
#[pyfunction]
#[pyo3(signature = (volume, spacing, origin, step, shear=None))]
fn slab_stack<'py>(
    py: Python<'py>,
    volume: PyReadonlyArrayDyn<'py, f32>,
    spacing: (f64, f64, f64),
    origin: (f64, f64, f64),
    step: f64,
    shear: Option<[[f64; 2]; 3]>,
) -> PyResult<Bound<'py, PyArray1<f32>>> {
    let shear = shear.unwrap_or(drr::slabs::NO_SHEAR);
    drr::slabs::check_shear(&shear)?;
    let vol = grid_view(&volume, spacing, origin)?;
    drr::check_method(Method::Slabs { step }, &vol)?;
    let k = drr::slabs::planes_per_sample(step, &vol.spacing);
    let layout = drr::slabs::Layout::new(vol.shape, k)?;
    // numpy's allocator, not a Vec: it asks for transparent huge pages on large buffers
    let arr = PyArray1::<f32>::zeros(py, layout.len, false);
    {
        let mut rw = arr.readwrite();
        let out = rw.as_slice_mut()?;
        py.detach(|| drr::slabs::stack(&vol, k, &shear, out))?;
    }
    Ok(arr)
}

/// One Siddon DRR per label: `(B, L, H, W)` float32.
#[pyfunction]
#[pyo3(signature = (volume, label_map, labels, spacing, origin, poses, sdd, pixel_spacing, shape, principal_point))]
#[allow(clippy::too_many_arguments)]
fn render_drr_labels<'py>(
    py: Python<'py>,
    volume: PyReadonlyArrayDyn<'py, f32>,
    label_map: PyReadonlyArrayDyn<'py, u8>,
    labels: Vec<u8>,
    spacing: (f64, f64, f64),
    origin: (f64, f64, f64),
    poses: PyReadonlyArrayDyn<'py, f64>,
    sdd: f64,
    pixel_spacing: (f64, f64),
    shape: (usize, usize),
    principal_point: (f64, f64),
) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let vol = grid_view(&volume, spacing, origin)?;
    let lm = label_map_view(&label_map, &volume)?;
    let (poses, _) = poses_from_array(&poses)?;
    let proj = projector(sdd, pixel_spacing, shape, principal_point)?;
    let mut out = vec![0f32; poses.len() * labels.len() * proj.n_pixels()];
    py.detach(|| drr::render_labels(&vol, lm, &labels, &poses, &proj, &mut out))?;
    let arr = ArrayD::from_shape_vec(IxDyn(&[poses.len(), labels.len(), shape.0, shape.1]), out)
        .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}

/// The slice-march DRR's derivative with respect to a rigid motion of `volume` under
/// each pose: `(B, 6, H, W)` float32, per radian of rotation about `centre` (volume
/// frame, mm; camera axes) and per mm of translation (camera axes); 0 where `mask` is false.
#[pyfunction]
#[pyo3(signature = (volume, spacing, origin, poses, sdd, pixel_spacing, shape, principal_point, centre, mask=None))]
#[allow(clippy::too_many_arguments)]
fn render_drr_jacobian<'py>(
    py: Python<'py>,
    volume: PyReadonlyArrayDyn<'py, f32>,
    spacing: (f64, f64, f64),
    origin: (f64, f64, f64),
    poses: PyReadonlyArrayDyn<'py, f64>,
    sdd: f64,
    pixel_spacing: (f64, f64),
    shape: (usize, usize),
    principal_point: (f64, f64),
    centre: (f64, f64, f64),
    mask: Option<PyReadonlyArrayDyn<'py, bool>>,
) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let vol = grid_view(&volume, spacing, origin)?;
    let (poses, _) = poses_from_array(&poses)?;
    let proj = projector(sdd, pixel_spacing, shape, principal_point)?;
    let mask = pixel_mask(&mask, shape)?;
    let dof = drr::jacobian::DOF;
    let mut out = vec![0f32; poses.len() * dof * proj.n_pixels()];
    let c = [centre.0, centre.1, centre.2];
    py.detach(|| drr::jacobian::jacobian(&vol, &poses, &proj, c, mask, &mut out))?;
    let arr = ArrayD::from_shape_vec(IxDyn(&[poses.len(), dof, shape.0, shape.1]), out)
        .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(render_drr, m)?)?;
    m.add_function(wrap_pyfunction!(render_drr_jacobian, m)?)?;
    m.add_function(wrap_pyfunction!(render_drr_labels, m)?)?;
    m.add_function(wrap_pyfunction!(slab_stack, m)?)?;
    Ok(())
}
