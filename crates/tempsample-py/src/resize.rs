//! Binding of the core's antialiased bilinear resize (Pillow's BILINEAR) for uint8 images.

use numpy::{PyArray1, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use tempsample_core::resize::{Layout, Resizer};

use crate::errors::{py_error, IntoPy};

/// `"hwc"` or `"chw"` as the core's layout.
pub fn parse_layout(name: &str) -> PyResult<Layout> {
    match name {
        "hwc" => Ok(Layout::Hwc),
        "chw" => Ok(Layout::Chw),
        _ => Err(py_error(
            "InvalidArgumentError",
            format!("image layout must be 'chw' or 'hwc', got {name:?}"),
        )),
    }
}

/// Resizes uint8 images `[..., H, W, C]` to `[..., h, w, C]` (`layout="hwc"`) or
/// `[..., C, h, w]` (`"chw"`), with the GIL released, on up to `threads` threads.
#[pyfunction]
#[pyo3(signature = (images, height, width, layout = "hwc", threads = None))]
pub fn resize_images<'py>(
    py: Python<'py>,
    images: PyReadonlyArrayDyn<'py, u8>,
    height: usize,
    width: usize,
    layout: &str,
    threads: Option<usize>,
) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
    let layout = parse_layout(layout)?;
    let shape = images.shape().to_vec();
    if shape.len() < 3 {
        return Err(py_error(
            "InvalidArgumentError",
            format!("images must be [..., H, W, C], got shape {shape:?}"),
        ));
    }
    let (lead, hwc) = shape.split_at(shape.len() - 3);
    let resizer = Resizer::new(hwc[0], hwc[1], hwc[2], height, width).py()?;
    let src = images
        .as_slice()
        .map_err(|_| py_error("InvalidArgumentError", "images must be C-contiguous"))?;
    let n: usize = lead.iter().product();
    let mut out = vec![0u8; n * resizer.output_bytes()];
    py.detach(|| resizer.resize_batch(src, &mut out, layout, threads));
    let mut dims = lead.to_vec();
    match layout {
        Layout::Hwc => dims.extend([height, width, hwc[2]]),
        Layout::Chw => dims.extend([hwc[2], height, width]),
    }
    PyArray1::from_vec(py, out).reshape(dims)
}
