//! Binding for the fused similarity features.

use super::contiguous;
use crate::error::Error;
use crate::features::{self, FeatureSpec, Kind};
use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;

fn kind(name: &str) -> PyResult<Kind> {
    match name {
        "i" => Ok(Kind::Intensity),
        "gx" => Ok(Kind::GradX),
        "gy" => Ok(Kind::GradY),
        other => Err(Error::Invalid {
            name: "kinds",
            expected: "'i', 'gx' or 'gy'".into(),
            actual: format!("'{other}'"),
        }
        .into()),
    }
}

type Features<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<bool>>);

/// Weighted z-scored feature vectors `(B, len(kinds) * M)` of a `(B, h, w)` float64
/// batch on a `(h, w)` bool mask, and per image whether every part had spread; `psf`
/// blurs each image first like the detector (of `exp(-x)` when `psf_counts`).
#[pyfunction]
#[pyo3(signature = (images, mask, kinds, weights, blur=0.0, local_sigma=0.0, local_floor=0.1, psf=0.0, psf_counts=true))]
#[allow(clippy::too_many_arguments)]
fn similarity_features<'py>(
    py: Python<'py>,
    images: PyReadonlyArrayDyn<'py, f64>,
    mask: PyReadonlyArrayDyn<'py, bool>,
    kinds: Vec<String>,
    weights: Vec<f64>,
    blur: f64,
    local_sigma: f64,
    local_floor: f64,
    psf: f64,
    psf_counts: bool,
) -> PyResult<Features<'py>> {
    let (b, h, w) = match images.shape() {
        [b, h, w] => (*b, *h, *w),
        s => {
            return Err(Error::Shape {
                name: "images",
                expected: "(B, h, w)".into(),
                actual: format!("{s:?}"),
            }
            .into())
        }
    };
    if mask.shape() != [h, w] {
        return Err(Error::Shape {
            name: "mask",
            expected: format!("({h}, {w}) like the images"),
            actual: format!("{:?}", mask.shape()),
        }
        .into());
    }
    if kinds.len() != weights.len() {
        return Err(Error::Shape {
            name: "weights",
            expected: format!("one per kind ({})", kinds.len()),
            actual: format!("{}", weights.len()),
        }
        .into());
    }
    let parts = kinds
        .iter()
        .map(|k| kind(k))
        .collect::<PyResult<Vec<_>>>()?
        .into_iter()
        .zip(weights)
        .collect();
    let spec = FeatureSpec {
        psf,
        psf_counts,
        blur,
        local_sigma,
        local_floor,
        parts,
    };
    let (img, m) = (contiguous("images", &images)?, contiguous("mask", &mask)?);
    let (out, ok) = py.detach(|| features::features(img, h, w, m, &spec))?;
    let row = out.len().checked_div(b).unwrap_or(0);
    let arr = Array2::from_shape_vec((b, row), out)
        .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(e.to_string()))?;
    Ok((arr.into_pyarray(py), Array1::from(ok).into_pyarray(py)))
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(similarity_features, m)?)
}
