//! kneereg's compiled core: DRR rendering, projection labels, RANSAC-PnP and the
//! refinement's similarity features.
//!
//! The algorithm modules take slices and nalgebra types and return
//! [`error::Result`]; only [`py`] (behind the `python` feature) touches PyO3.
//! Conventions (frames, intrinsics, poses) are written once, in [`geometry`].

pub mod drr;
pub mod error;
pub mod features;
pub mod geometry;
pub mod labels;
pub mod matching;
pub mod pnp;
pub mod rng;
pub mod volume;

#[cfg(feature = "python")]
mod py;

pub use error::{Error, Result};
pub use geometry::{Pose, Projector};
pub use volume::VolumeView;
