//! CRC32C (Castagnoli) for the TFRecord reader, from the `crc32c` crate (SSE 4.2 / ARMv8 CRC
//! instructions where the CPU has them, a table otherwise).

use pyo3::buffer::PyBuffer;
use pyo3::prelude::*;

use crate::errors::py_error;

/// Inputs at least this long are checksummed with the GIL released.
const DETACH_BYTES: usize = 1 << 16;

/// `crc32c(data)`: the CRC32C of any C-contiguous bytes-like object.
#[pyfunction]
pub fn crc32c(py: Python<'_>, data: &Bound<'_, PyAny>) -> PyResult<u32> {
    let buffer = PyBuffer::<u8>::get(data)?;
    if !buffer.is_c_contiguous() {
        return Err(py_error(
            "InvalidArgumentError",
            "crc32c: data must be a C-contiguous bytes-like object",
        ));
    }
    let len = buffer.len_bytes();
    let ptr = buffer.buf_ptr() as usize;
    // SAFETY: the buffer is C-contiguous, `len` bytes long, and stays exported (so its memory
    // cannot move or be freed) until `buffer` is dropped at the end of this function.
    let checksum =
        move || ::crc32c::crc32c(unsafe { std::slice::from_raw_parts(ptr as *const u8, len) });
    if len >= DETACH_BYTES {
        Ok(py.detach(checksum))
    } else {
        Ok(checksum())
    }
}
