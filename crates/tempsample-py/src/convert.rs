//! Python -> Rust argument conversion: any numpy array or sequence, checked, with field names.

use crate::errors::py_error;
use pyo3::prelude::*;

fn as_numpy<'py>(
    py: Python<'py>,
    obj: &Bound<'py, PyAny>,
    field: &str,
) -> PyResult<Bound<'py, PyAny>> {
    let np = py.import("numpy")?;
    let arr = np.call_method1("asarray", (obj,)).map_err(|e| {
        py_error(
            "InvalidArgumentError",
            format!("{field}: cannot be read as an array ({e})"),
        )
    })?;
    let ndim: usize = arr.getattr("ndim")?.extract()?;
    if ndim != 1 {
        let shape = arr.getattr("shape")?.str()?.to_string();
        return Err(py_error(
            "InvalidArgumentError",
            format!("{field}: expected a 1-D array, got shape {shape}"),
        ));
    }
    Ok(arr)
}

fn dtype_kind(arr: &Bound<'_, PyAny>) -> PyResult<(String, String)> {
    let dtype = arr.getattr("dtype")?;
    Ok((dtype.getattr("kind")?.extract()?, dtype.str()?.to_string()))
}

/// A 1-D float vector from any int/float array or sequence.
pub fn f64_vec(py: Python<'_>, obj: &Bound<'_, PyAny>, field: &str) -> PyResult<Vec<f64>> {
    let arr = as_numpy(py, obj, field)?;
    let (kind, name) = dtype_kind(&arr)?;
    if !matches!(kind.as_str(), "f" | "i" | "u" | "b") {
        return Err(py_error(
            "InvalidArgumentError",
            format!("{field}: dtype {name} is not numeric; expected integers or floats"),
        ));
    }
    let as_f64 = arr.call_method1("astype", ("float64",))?;
    as_f64.call_method0("tolist")?.extract()
}

/// A 1-D int64 vector; floats must hold whole numbers.
pub fn i64_vec(py: Python<'_>, obj: &Bound<'_, PyAny>, field: &str) -> PyResult<Vec<i64>> {
    let arr = as_numpy(py, obj, field)?;
    let (kind, name) = dtype_kind(&arr)?;
    match kind.as_str() {
        "i" | "u" | "b" => {}
        "f" => {
            let values: Vec<f64> = arr.call_method0("tolist")?.extract()?;
            if let Some((i, v)) = values
                .iter()
                .enumerate()
                .find(|(_, v)| !v.is_finite() || v.fract() != 0.0)
            {
                return Err(py_error(
                    "InvalidArgumentError",
                    format!("{field}[{i}] = {v} is not a whole number"),
                ));
            }
        }
        _ => {
            return Err(py_error(
                "InvalidArgumentError",
                format!("{field}: dtype {name} is not an integer type"),
            ))
        }
    }
    if kind == "u" {
        let max: u64 = arr.call_method0("max")?.extract().unwrap_or(0);
        if max > i64::MAX as u64 {
            return Err(py_error(
                "InvalidArgumentError",
                format!("{field}: value {max} does not fit in int64"),
            ));
        }
    }
    arr.call_method1("astype", ("int64",))?
        .call_method0("tolist")?
        .extract()
}

/// A non-negative integer argument.
pub fn non_negative(value: i64, field: &str) -> PyResult<u64> {
    u64::try_from(value).map_err(|_| {
        py_error(
            "InvalidArgumentError",
            format!("{field} = {value}; expected an integer >= 0"),
        )
    })
}
