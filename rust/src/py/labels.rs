//! Bindings for point sampling and projection labels.

use super::drr::{label_map_view, volume_view};
use super::{contiguous, poses_from_array, projector};
use crate::error::Error;
use crate::labels;
use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;

/// View an `(N, 3)` float32 array as points.
fn points_view<'a>(points: &'a PyReadonlyArrayDyn<'_, f32>) -> PyResult<&'a [[f32; 3]]> {
    let shape = points.shape();
    if shape.len() != 2 || shape[1] != 3 {
        return Err(Error::Shape {
            name: "points",
            expected: "(N, 3)".into(),
            actual: format!("{shape:?}"),
        }
        .into());
    }
    let flat = contiguous("points", points)?;
    let (chunks, rest) = flat.as_chunks::<3>();
    debug_assert!(rest.is_empty());
    Ok(chunks)
}

type Sampled<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray1<u8>>);

/// Density-weighted points `(n, 3)` float32 and their labels `(n,)` uint8.
#[pyfunction]
#[pyo3(signature = (volume, spacing, origin, n, seed, label_map=None, label=None))]
#[allow(clippy::too_many_arguments)]
fn sample_points<'py>(
    py: Python<'py>,
    volume: PyReadonlyArrayDyn<'py, f32>,
    spacing: (f64, f64, f64),
    origin: (f64, f64, f64),
    n: i64,
    seed: u64,
    label_map: Option<PyReadonlyArrayDyn<'py, u8>>,
    label: Option<u8>,
) -> PyResult<Sampled<'py>> {
    let vol = volume_view(&volume, spacing, origin)?;
    if n <= 0 {
        return Err(Error::Invalid {
            name: "n",
            expected: "n > 0 points".into(),
            actual: format!("{n}"),
        }
        .into());
    }
    let lm = match &label_map {
        Some(a) => Some(label_map_view(a, &volume)?),
        None => None,
    };
    let (pts, labs) = py.detach(|| labels::sample_points(&vol, n as usize, seed, lm, label))?;
    let flat: Vec<f32> = pts.into_iter().flatten().collect();
    let pts = Array2::from_shape_vec((n as usize, 3), flat)
        .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(e.to_string()))?;
    Ok((
        pts.into_pyarray(py),
        Array1::from_vec(labs).into_pyarray(py),
    ))
}

type Projected<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<i64>>,
);

/// `(uv (N, 2), depth (N,), pixel (N,))` of points under one pose.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn project_points<'py>(
    py: Python<'py>,
    points: PyReadonlyArrayDyn<'py, f32>,
    pose: PyReadonlyArrayDyn<'py, f64>,
    sdd: f64,
    pixel_spacing: (f64, f64),
    shape: (usize, usize),
    principal_point: (f64, f64),
) -> PyResult<Projected<'py>> {
    let pts = points_view(&points)?;
    let (poses, batched) = poses_from_array(&pose)?;
    if batched {
        return Err(Error::Shape {
            name: "pose",
            expected: "a single (4, 4) pose".into(),
            actual: format!("{:?}", pose.shape()),
        }
        .into());
    }
    let proj = projector(sdd, pixel_spacing, shape, principal_point)?;
    let (uv, depth, pix) = py.detach(|| labels::project_points(pts, &poses[0], &proj))?;
    let n = uv.len();
    let uv = Array2::from_shape_vec((n, 2), uv.into_iter().flatten().collect())
        .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(e.to_string()))?;
    Ok((
        uv.into_pyarray(py),
        Array1::from_vec(depth).into_pyarray(py),
        Array1::from_vec(pix).into_pyarray(py),
    ))
}

type Csr<'py> = (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>);

/// CSR `(indptr (B*H*W + 1,), indices)` of every pixel's positive set.
#[pyfunction]
fn positive_sets<'py>(
    py: Python<'py>,
    points: PyReadonlyArrayDyn<'py, f32>,
    poses: PyReadonlyArrayDyn<'py, f64>,
    sdd: f64,
    pixel_spacing: (f64, f64),
    shape: (usize, usize),
    principal_point: (f64, f64),
) -> PyResult<Csr<'py>> {
    let pts = points_view(&points)?;
    let (poses, _) = poses_from_array(&poses)?;
    let proj = projector(sdd, pixel_spacing, shape, principal_point)?;
    let (indptr, indices) = py.detach(|| labels::positive_sets(pts, &poses, &proj))?;
    Ok((
        Array1::from_vec(indptr).into_pyarray(py),
        Array1::from_vec(indices).into_pyarray(py),
    ))
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(sample_points, m)?)?;
    m.add_function(wrap_pyfunction!(project_points, m)?)?;
    m.add_function(wrap_pyfunction!(positive_sets, m)?)?;
    Ok(())
}
