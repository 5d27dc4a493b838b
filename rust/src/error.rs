//! The one error type of the core. Every input-dependent failure is a variant that
//! carries the offending value; the binding layer maps it to a Python `ValueError`.

use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum Error {
    /// An argument had the wrong shape: `name` expected `expected`, got `actual`.
    #[error("{name}: expected shape {expected}, got {actual}")]
    Shape {
        name: &'static str,
        expected: String,
        actual: String,
    },
    /// A value was NaN or infinite.
    #[error("{name}: contains a non-finite value (NaN or inf)")]
    NonFinite { name: &'static str },
    /// A value violated a numeric constraint (e.g. spacing must be > 0).
    #[error("{name}: expected {expected}, got {actual}")]
    Invalid {
        name: &'static str,
        expected: String,
        actual: String,
    },
    /// A rotation matrix was not orthonormal with determinant +1.
    #[error("{name}: rotation is not orthonormal with det +1 (max |R^T R - I| = {deviation:.3e})")]
    NotRotation { name: &'static str, deviation: f64 },
    /// Too few correspondences to estimate a pose.
    #[error("need at least {required} correspondences, got {actual}")]
    InsufficientCorrespondences { required: usize, actual: usize },
    /// A geometric configuration that admits no unique solution.
    #[error("degenerate configuration: {0}")]
    Degenerate(String),
}

pub type Result<T> = std::result::Result<T, Error>;

/// Fail with [`Error::NonFinite`] unless every value is finite.
pub fn check_finite(name: &'static str, values: impl IntoIterator<Item = f64>) -> Result<()> {
    if values.into_iter().all(f64::is_finite) {
        Ok(())
    } else {
        Err(Error::NonFinite { name })
    }
}

/// Fail with [`Error::Invalid`] unless `value > 0` and finite.
pub fn check_positive(name: &'static str, value: f64) -> Result<()> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(Error::Invalid {
            name,
            expected: "a finite value > 0".into(),
            actual: format!("{value}"),
        })
    }
}
