//! Thin PyO3 binding over `tempsample-core`: conversions, GIL release and exceptions only.

use pyo3::prelude::*;

mod batch;
mod checksum;
mod column_pool;
mod convert;
mod engine;
mod errors;
mod resize;
mod store;

#[pymodule(gil_used = false)]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("SAMPLER_FORMAT", tempsample_core::sampler::SAMPLER_FORMAT)?;
    m.add("VECTOR_KERNELS", tempsample_core::simd::available())?;
    m.add_function(wrap_pyfunction!(column_pool::_column_pool_bytes, m)?)?;
    m.add_function(wrap_pyfunction!(column_pool::_column_pool_clear, m)?)?;
    m.add_function(wrap_pyfunction!(checksum::crc32c, m)?)?;
    engine::register(m)?;
    store::register(m)?;
    batch::register(m)?;
    m.add_function(wrap_pyfunction!(resize::resize_images, m)?)?;
    Ok(())
}
