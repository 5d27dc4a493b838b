//! Binding for fused feature matching.

use super::contiguous;
use crate::error::Error;
use crate::matching;
use numpy::ndarray::Array1;
use numpy::{IntoPyArray, PyArray1, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;

fn rows<'a>(
    name: &'static str,
    a: &'a PyReadonlyArrayDyn<'_, f32>,
) -> PyResult<(&'a [f32], usize)> {
    match a.shape() {
        [_, d] => Ok((contiguous(name, a)?, *d)),
        s => Err(Error::Shape {
            name,
            expected: "(rows, d)".into(),
            actual: format!("{s:?}"),
        }
        .into()),
    }
}

type Matched<'py> = (
    Bound<'py, PyArray1<i64>>,
    Bound<'py, PyArray1<f32>>,
    Option<Bound<'py, PyArray1<i64>>>,
);

/// Each pixel's best point by dot product, its score, and with `mutual` each point's
/// best pixel (-1 when there are no pixels).
#[pyfunction]
#[pyo3(signature = (pixel_features, point_features, mutual=false))]
fn match_features<'py>(
    py: Python<'py>,
    pixel_features: PyReadonlyArrayDyn<'py, f32>,
    point_features: PyReadonlyArrayDyn<'py, f32>,
    mutual: bool,
) -> PyResult<Matched<'py>> {
    let (px, d) = rows("pixel_features", &pixel_features)?;
    let (pt, d2) = rows("point_features", &point_features)?;
    if d != d2 {
        return Err(Error::Shape {
            name: "point_features",
            expected: format!("(N, {d}) like pixel_features"),
            actual: format!("{:?}", point_features.shape()),
        }
        .into());
    }
    let m = py.detach(|| matching::match_features(px, pt, d, mutual))?;
    let idx = |v: Vec<u32>| -> Bound<'py, PyArray1<i64>> {
        Array1::from_iter(
            v.into_iter()
                .map(|i| if i == u32::MAX { -1 } else { i as i64 }),
        )
        .into_pyarray(py)
    };
    let back = m.back.map(idx);
    Ok((idx(m.best), Array1::from(m.score).into_pyarray(py), back))
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(match_features, m)?)
}
