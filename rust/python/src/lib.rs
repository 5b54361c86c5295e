//! `ddso._core`: thin pyo3 bindings over `ddso-core`. This crate converts arrays, releases the GIL
//! around every call into the core, and maps core errors (and panics) to the `ddso.DdsoError`
//! hierarchy. No numerics live here.
use pyo3::prelude::*;

mod arrays;
mod camera;
mod errors;
mod geometry;
mod image;
mod lens;
mod odometry;
mod refine;
mod settings;
mod tracking;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    errors::register(m)?;
    geometry::register(m)?;
    camera::register(m)?;
    image::register(m)?;
    lens::register(m)?;
    settings::register(m)?;
    tracking::register(m)?;
    odometry::register(m)?;
    Ok(())
}
