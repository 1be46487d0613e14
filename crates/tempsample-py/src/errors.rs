//! Maps core errors onto the Python classes in `tempsample_rs.errors`.
//!
//! The classes live in Python so that each one can also derive from the matching builtin
//! (`ValueError`, `KeyError`, ...); here we only look them up by name.

use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use tempsample_core::SampleError;

/// Builds an instance of `tempsample_rs.errors.<class>` carrying `message`.
pub fn py_error(class: &str, message: impl Into<String>) -> PyErr {
    let message = message.into();
    Python::attach(|py| {
        let made = py
            .import("tempsample_rs.errors")
            .and_then(|m| m.getattr(class))
            .and_then(|cls| cls.call1((message.clone(),)));
        match made {
            Ok(instance) => PyErr::from_value(instance),
            Err(_) => PyRuntimeError::new_err(format!("{class}: {message}")),
        }
    })
}

/// The Python class for each engine error.
pub fn sample_error(err: SampleError) -> PyErr {
    let class = match &err {
        SampleError::Empty { .. }
        | SampleError::NanWeight { .. }
        | SampleError::NegativeWeight { .. }
        | SampleError::InfiniteWeight { .. }
        | SampleError::ZeroSum { .. }
        | SampleError::TooMany { .. } => "InvalidWeightsError",
        SampleError::InvalidTemperature { .. } => "InvalidTemperatureError",
        SampleError::InvalidSchedule(_) => "InvalidScheduleError",
        SampleError::InvalidMixture(_) => "InvalidMixtureError",
        SampleError::InvalidEpisodeTable(_) => "InvalidEpisodeTableError",
        _ => "InvalidArgumentError",
    };
    py_error(class, err.to_string())
}

/// `Result<T, SampleError>` -> `PyResult<T>`.
pub trait IntoPy<T> {
    fn py(self) -> PyResult<T>;
}

impl<T> IntoPy<T> for Result<T, SampleError> {
    fn py(self) -> PyResult<T> {
        self.map_err(sample_error)
    }
}
