//! The PyO3 module `kneereg._core`: conversion and validation only, no algorithms.
//!
//! Every wrapper (1) checks shapes and dtypes, (2) borrows the numpy buffer with
//! `as_slice()` (a non-contiguous array is a `ValueError`; the Python layer makes
//! arrays contiguous once, so a C-contiguous float32 volume is never copied),
//! (3) releases the GIL around the core call, (4) returns with `into_pyarray`.

use crate::error::Error;
use crate::geometry::{Pose, Projector};
use numpy::{PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

mod drr;
mod features;
mod labels;
mod matching;
mod pnp;

impl From<Error> for PyErr {
    fn from(e: Error) -> PyErr {
        PyValueError::new_err(e.to_string())
    }
}

/// Borrow a numpy array as a contiguous slice or fail naming the argument.
pub(crate) fn contiguous<'a, T: numpy::Element>(
    name: &str,
    a: &'a PyReadonlyArrayDyn<'_, T>,
) -> PyResult<&'a [T]> {
    a.as_slice().map_err(|_| {
        PyValueError::new_err(format!(
            "{name}: expected a C-contiguous array (use numpy.ascontiguousarray)"
        ))
    })
}

/// Poses from a `(4, 4)` or `(B, 4, 4)` float64 array (row-major, bone -> camera).
pub(crate) fn poses_from_array(a: &PyReadonlyArrayDyn<'_, f64>) -> PyResult<(Vec<Pose>, bool)> {
    let shape = a.shape().to_vec();
    let batched = match shape.as_slice() {
        [4, 4] => false,
        [_, 4, 4] => true,
        _ => {
            return Err(Error::Shape {
                name: "pose",
                expected: "(4, 4) or (B, 4, 4)".into(),
                actual: format!("{shape:?}"),
            }
            .into())
        }
    };
    let flat = contiguous("pose", a)?;
    let poses = flat
        .chunks_exact(16)
        .map(Pose::from_row_major)
        .collect::<Result<Vec<_>, _>>()?;
    if poses.is_empty() {
        return Err(Error::Invalid {
            name: "pose",
            expected: "at least one pose".into(),
            actual: "B = 0".into(),
        }
        .into());
    }
    Ok((poses, batched))
}

/// A projector from the plain values the Python `Projector` carries.
pub(crate) fn projector(
    sdd: f64,
    pixel_spacing: (f64, f64),
    shape: (usize, usize),
    principal_point: (f64, f64),
) -> PyResult<Projector> {
    Ok(Projector::new(
        sdd,
        pixel_spacing,
        shape,
        Some(principal_point),
    )?)
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    drr::register(m)?;
    features::register(m)?;
    labels::register(m)?;
    matching::register(m)?;
    pnp::register(m)?;
    Ok(())
}
