//! # ddso-core
//!
//! Direct Sparse Odometry (Engel, Koltun, Cremers, TPAMI 2017) with learned relative-pose priors
//! (DDSO, Zhao et al., "Deep Direct Visual Odometry"). Pure Rust: this crate knows nothing of
//! Python; `ddso-python` wraps it as `ddso._core`.
//!
//! Modules follow the data flow of the tracker: [`geometry`] and [`camera`] model motion and
//! projection ([`lens`] rectifies real cameras to the pinhole model), [`image`] holds pyramids.

pub mod camera;
pub mod cpu;
pub mod diagnostics;
pub mod error;
pub mod geometry;
pub mod image;
pub mod init;
pub mod lens;
pub mod loops;
pub mod map;
pub mod motion;
pub mod normal_equations;
pub mod odometry;
pub mod photometric;
pub mod points;
pub mod prior;
pub mod refine;
pub mod resample;
pub mod residual;
pub mod select;
pub mod settings;
pub mod track;
pub mod window;
#[cfg(any(test, feature = "testing"))]
pub mod testing;

pub use camera::PinholeCamera;
pub use error::{Error, Result};
pub use geometry::{Se3, Sim3, So3};
pub use image::{Image, ImageLevel, Pyramid};
pub use lens::{DistortedCamera, LensModel, Rectification, Undistorter};
pub use settings::Settings;
