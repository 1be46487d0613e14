//! Maps core errors onto the Python classes in `tempsample_rs.errors`.
//!
//! The classes live in Python so that each one can also derive from the matching builtin
//! (`ValueError`, `KeyError`, ...); here we only look them up by name.

use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;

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
