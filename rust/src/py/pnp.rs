//! Bindings for the PnP solvers: validation and conversion only (see `crate::pnp`).
//!
//! Arrays are float64 and C-contiguous (the Python layer converts float32 once);
//! results come back as plain numpy arrays in a dict the Python layer wraps.

use super::contiguous;
use crate::error::Error;
use crate::geometry::Pose;
use crate::pnp::{self, Loss, PnpResult, RansacOptions, View};
use nalgebra::{Matrix3, Vector3};
use numpy::{IntoPyArray, PyArray2, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

/// Dedicated rayon pools by thread count, built once and reused: `num_threads=None`
/// runs on the global pool (`RAYON_NUM_THREADS`); results are the same either way.
static POOLS: OnceLock<Mutex<HashMap<usize, Arc<rayon::ThreadPool>>>> = OnceLock::new();

/// `num_threads == 1` runs on the calling thread (no pool hand-off to wait for).
fn serial_if_one(mut opts: RansacOptions, num_threads: Option<usize>) -> RansacOptions {
    if num_threads == Some(1) {
        opts.parallel = false;
    }
    opts
}

fn with_threads<R: Send>(num_threads: Option<usize>, f: impl FnOnce() -> R + Send) -> PyResult<R> {
    let Some(k) = num_threads.filter(|&k| k != 1) else {
        return Ok(f());
    };
    if k == 0 {
        // (k == 1 was handled above: serial on the calling thread.)
        return Err(Error::Invalid {
            name: "num_threads",
            expected: "None or an integer >= 1".into(),
            actual: "0".into(),
        }
        .into());
    }
    let pool = {
        let mut pools = POOLS
            .get_or_init(Default::default)
            .lock()
            .map_err(|_| PyRuntimeError::new_err("num_threads: thread-pool cache poisoned"))?;
        match pools.get(&k) {
            Some(p) => p.clone(),
            None => {
                let p = Arc::new(
                    rayon::ThreadPoolBuilder::new()
                        .num_threads(k)
                        .build()
                        .map_err(|e| PyRuntimeError::new_err(format!("num_threads: {e}")))?,
                );
                pools.insert(k, p.clone());
                p
            }
        }
    };
    Ok(pool.install(f))
}

fn check_shape(
    name: &'static str,
    a: &PyReadonlyArrayDyn<'_, f64>,
    cols: usize,
) -> PyResult<usize> {
    match a.shape() {
        [n, c] if *c == cols => Ok(*n),
        s => Err(Error::Shape {
            name,
            expected: format!("(N, {cols})"),
            actual: format!("{s:?}"),
        }
        .into()),
    }
}

fn matrix3(name: &'static str, a: &PyReadonlyArrayDyn<'_, f64>) -> PyResult<Matrix3<f64>> {
    if a.shape() != [3, 3] {
        return Err(Error::Shape {
            name,
            expected: "(3, 3)".into(),
            actual: format!("{:?}", a.shape()),
        }
        .into());
    }
    let s = contiguous(name, a)?;
    Ok(Matrix3::from_row_slice(s))
}

fn weights_of<'a>(
    w: &'a Option<PyReadonlyArrayDyn<'_, f64>>,
    n: usize,
) -> PyResult<Option<&'a [f64]>> {
    match w {
        None => Ok(None),
        Some(a) => {
            if a.shape() != [n] {
                return Err(Error::Shape {
                    name: "weights",
                    expected: format!("({n},)"),
                    actual: format!("{:?}", a.shape()),
                }
                .into());
            }
            Ok(Some(contiguous("weights", a)?))
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn options(
    threshold: f64,
    confidence: f64,
    min_iterations: usize,
    max_iterations: usize,
    seed: u64,
    local_optimization: bool,
    refine: bool,
    loss: &str,
    loss_scale: Option<f64>,
    refine_iterations: usize,
    min_inliers: usize,
    sprt: bool,
) -> PyResult<RansacOptions> {
    let scale = loss_scale.unwrap_or(threshold);
    let loss = match loss {
        "huber" => Loss::Huber(scale),
        "cauchy" => Loss::Cauchy(scale),
        "squared" => Loss::Squared,
        other => {
            return Err(Error::Invalid {
                name: "loss",
                expected: "'huber', 'cauchy' or 'squared'".into(),
                actual: format!("'{other}'"),
            }
            .into())
        }
    };
    Ok(RansacOptions {
        threshold,
        confidence,
        min_iterations,
        max_iterations,
        seed,
        local_optimization,
        refine,
        loss,
        refine_iterations,
        min_inliers,
        sprt,
        parallel: true,
    })
}

fn pose_array<'py>(py: Python<'py>, p: &Pose) -> PyResult<Bound<'py, PyArray2<f64>>> {
    p.to_row_major().to_vec().into_pyarray(py).reshape([4, 4])
}

fn result_dict<'py>(py: Python<'py>, r: PnpResult) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("success", r.success)?;
    d.set_item("reason", r.reason)?;
    d.set_item("pose", pose_array(py, &r.pose)?)?;
    d.set_item("inliers", r.inliers.into_pyarray(py))?;
    match r.covariance {
        Some(c) => {
            let mut v = Vec::with_capacity(36);
            for i in 0..6 {
                for j in 0..6 {
                    v.push(c[(i, j)]);
                }
            }
            d.set_item("covariance", v.into_pyarray(py).reshape([6, 6])?)?;
        }
        None => d.set_item("covariance", py.None())?,
    }
    let s = PyDict::new(py);
    let st = r.stats;
    s.set_item("iterations", st.iterations)?;
    s.set_item("hypotheses", st.hypotheses)?;
    s.set_item("local_optimizations", st.local_optimizations)?;
    s.set_item("refine_iterations", st.refine_iterations)?;
    s.set_item("num_inliers", st.num_inliers)?;
    s.set_item("inlier_ratio", st.inlier_ratio)?;
    s.set_item("score", st.score)?;
    s.set_item("time_s", st.time_s)?;
    d.set_item("stats", s)?;
    Ok(d)
}

/// Robust single-view PnP. `points_2d` `(N, 2)` px, `points_3d` `(N, 3)` bone frame
/// mm, `K` `(3, 3)`, `weights` `(N,)` or None; all float64. Returns a dict with
/// `success, reason, pose (4, 4), inliers (N,) bool, covariance (6, 6) | None, stats`.
#[pyfunction]
#[pyo3(signature = (points_2d, points_3d, K, weights=None, *, threshold=2.0, confidence=0.999,
    min_iterations=50, max_iterations=10000, seed=0, local_optimization=true, refine=true,
    loss="huber", loss_scale=None, refine_iterations=50, min_inliers=6, sprt=true,
    num_threads=None))]
#[allow(clippy::too_many_arguments, non_snake_case)]
fn solve_pnp<'py>(
    py: Python<'py>,
    points_2d: PyReadonlyArrayDyn<'py, f64>,
    points_3d: PyReadonlyArrayDyn<'py, f64>,
    K: PyReadonlyArrayDyn<'py, f64>,
    weights: Option<PyReadonlyArrayDyn<'py, f64>>,
    threshold: f64,
    confidence: f64,
    min_iterations: usize,
    max_iterations: usize,
    seed: u64,
    local_optimization: bool,
    refine: bool,
    loss: &str,
    loss_scale: Option<f64>,
    refine_iterations: usize,
    min_inliers: usize,
    sprt: bool,
    num_threads: Option<usize>,
) -> PyResult<Bound<'py, PyDict>> {
    let opts = options(
        threshold,
        confidence,
        min_iterations,
        max_iterations,
        seed,
        local_optimization,
        refine,
        loss,
        loss_scale,
        refine_iterations,
        min_inliers,
        sprt,
    )?;
    let n = check_shape("points_2d", &points_2d, 2)?;
    let n3 = check_shape("points_3d", &points_3d, 3)?;
    if n3 != n {
        return Err(Error::Shape {
            name: "points_3d",
            expected: format!("({n}, 3) to match points_2d"),
            actual: format!("({n3}, 3)"),
        }
        .into());
    }
    let k = matrix3("K", &K)?;
    let p2 = contiguous("points_2d", &points_2d)?;
    let p3 = contiguous("points_3d", &points_3d)?;
    let w = weights_of(&weights, n)?;
    let opts = serial_if_one(opts, num_threads);
    let r = py.detach(|| with_threads(num_threads, || pnp::solve_pnp(p2, p3, &k, w, &opts)))??;
    result_dict(py, r)
}

type ViewArgs<'py> = (
    PyReadonlyArrayDyn<'py, f64>,
    PyReadonlyArrayDyn<'py, f64>,
    PyReadonlyArrayDyn<'py, f64>,
    PyReadonlyArrayDyn<'py, f64>,
    Option<PyReadonlyArrayDyn<'py, f64>>,
);

/// Robust PnP over several views: `views` is a list of
/// `(points_2d (N_v, 2), points_3d (N_v, 3), K (3, 3), T_view_ref (4, 4), weights (N_v,) | None)`,
/// `T_view_ref` mapping the reference camera frame to view `v`'s camera frame. The
/// returned pose is bone -> reference camera; `inliers` is concatenated over views.
#[pyfunction]
#[pyo3(signature = (views, *, threshold=2.0, confidence=0.999, min_iterations=50,
    max_iterations=10000, seed=0, local_optimization=true, refine=true, loss="huber",
    loss_scale=None, refine_iterations=50, min_inliers=6, sprt=true, num_threads=None))]
#[allow(clippy::too_many_arguments)]
fn solve_pnp_multiview<'py>(
    py: Python<'py>,
    views: Vec<ViewArgs<'py>>,
    threshold: f64,
    confidence: f64,
    min_iterations: usize,
    max_iterations: usize,
    seed: u64,
    local_optimization: bool,
    refine: bool,
    loss: &str,
    loss_scale: Option<f64>,
    refine_iterations: usize,
    min_inliers: usize,
    sprt: bool,
    num_threads: Option<usize>,
) -> PyResult<Bound<'py, PyDict>> {
    let opts = options(
        threshold,
        confidence,
        min_iterations,
        max_iterations,
        seed,
        local_optimization,
        refine,
        loss,
        loss_scale,
        refine_iterations,
        min_inliers,
        sprt,
    )?;
    let mut vs = Vec::with_capacity(views.len());
    for (p2a, p3a, ka, ta, wa) in &views {
        let n = check_shape("points_2d", p2a, 2)?;
        let n3 = check_shape("points_3d", p3a, 3)?;
        if n3 != n {
            return Err(Error::Shape {
                name: "points_3d",
                expected: format!("({n}, 3) to match points_2d"),
                actual: format!("({n3}, 3)"),
            }
            .into());
        }
        if ta.shape() != [4, 4] {
            return Err(Error::Shape {
                name: "T_view_ref",
                expected: "(4, 4)".into(),
                actual: format!("{:?}", ta.shape()),
            }
            .into());
        }
        vs.push(View {
            points_2d: contiguous("points_2d", p2a)?,
            points_3d: contiguous("points_3d", p3a)?,
            k: matrix3("K", ka)?,
            weights: weights_of(wa, n)?,
            t_view_ref: Pose::from_row_major(contiguous("T_view_ref", ta)?)?,
        });
    }
    let opts = serial_if_one(opts, num_threads);
    let r = py.detach(|| with_threads(num_threads, || pnp::solve_pnp_multiview(&vs, &opts)))??;
    result_dict(py, r)
}

/// EPnP (with Gauss-Newton on the betas) on all-inlier data: `(4, 4)` bone -> camera.
#[pyfunction]
#[allow(non_snake_case)]
fn epnp<'py>(
    py: Python<'py>,
    points_2d: PyReadonlyArrayDyn<'py, f64>,
    points_3d: PyReadonlyArrayDyn<'py, f64>,
    K: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let n = check_shape("points_2d", &points_2d, 2)?;
    if check_shape("points_3d", &points_3d, 3)? != n {
        return Err(Error::Shape {
            name: "points_3d",
            expected: format!("({n}, 3) to match points_2d"),
            actual: format!("{:?}", points_3d.shape()),
        }
        .into());
    }
    let k = matrix3("K", &K)?;
    let p2 = contiguous("points_2d", &points_2d)?;
    let p3 = contiguous("points_3d", &points_3d)?;
    let pose = py.detach(|| pnp::epnp::solve(p2, p3, &k))?;
    pose_array(py, &pose)
}

/// All real P3P solutions (Lambda Twist) for unit `bearings` `(3, 3)` (camera frame,
/// one per row) and `points` `(3, 3)`: `(S, 4, 4)` poses, `S <= 4`.
#[pyfunction]
fn p3p<'py>(
    py: Python<'py>,
    bearings: PyReadonlyArrayDyn<'py, f64>,
    points: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, numpy::PyArray3<f64>>> {
    let b = matrix3("bearings", &bearings)?;
    let x = matrix3("points", &points)?;
    crate::error::check_finite("bearings", b.iter().copied())?;
    crate::error::check_finite("points", x.iter().copied())?;
    let mut f = [Vector3::zeros(); 3];
    let mut xs = [Vector3::zeros(); 3];
    for i in 0..3 {
        let row = b.row(i).transpose();
        let norm = row.norm();
        if norm.is_nan() || norm <= 0.0 {
            return Err(Error::Invalid {
                name: "bearings",
                expected: "non-zero rows".into(),
                actual: format!("row {i} is zero"),
            }
            .into());
        }
        f[i] = row / norm;
        xs[i] = x.row(i).transpose();
    }
    let mut out = [Pose::identity(); 4];
    let n = pnp::p3p::solve(&f, &xs, &mut out);
    let mut v = Vec::with_capacity(16 * n);
    for p in out.iter().take(n) {
        v.extend_from_slice(&p.to_row_major());
    }
    v.into_pyarray(py).reshape([n, 4, 4])
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(solve_pnp, m)?)?;
    m.add_function(wrap_pyfunction!(solve_pnp_multiview, m)?)?;
    m.add_function(wrap_pyfunction!(epnp, m)?)?;
    m.add_function(wrap_pyfunction!(p3p, m)?)?;
    Ok(())
}
