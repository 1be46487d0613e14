//! Errors of the sampling engine: one variant per failure, validated up front (after rand's
//! `WeightError`), each message naming the field and the offending value.

use thiserror::Error;

#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum SampleError {
    #[error("{field}: no entries; at least one is required")]
    Empty { field: String },
    #[error("{field}[{index}] is NaN; every entry must be a finite number >= 0")]
    NanWeight { field: String, index: usize },
    #[error("{field}[{index}] = {value} is negative; every entry must be >= 0")]
    NegativeWeight {
        field: String,
        index: usize,
        value: f64,
    },
    #[error("{field}[{index}] = {value} is infinite; every entry must be finite")]
    InfiniteWeight {
        field: String,
        index: usize,
        value: f64,
    },
    #[error("{field}: all {len} entries are zero; at least one must be > 0")]
    ZeroSum { field: String, len: usize },
    #[error("{field}: {len} entries, more than the supported maximum of {max}")]
    TooMany {
        field: String,
        len: usize,
        max: usize,
    },
    #[error("{field} = {value}: a temperature must be a finite number > 0")]
    InvalidTemperature { field: String, value: f64 },
    #[error("invalid schedule: {0}")]
    InvalidSchedule(String),
    #[error("invalid mixture: {0}")]
    InvalidMixture(String),
    #[error("invalid episode table: {0}")]
    InvalidEpisodeTable(String),
    #[error("{0}")]
    InvalidArgument(String),
}

pub type Result<T> = std::result::Result<T, SampleError>;

/// Checks a weight vector: non-empty, finite, non-negative, not all zero, at most `max` long.
pub fn validate_weights(field: &str, weights: &[f64], max: usize) -> Result<()> {
    if weights.is_empty() {
        return Err(SampleError::Empty {
            field: field.into(),
        });
    }
    if weights.len() > max {
        return Err(SampleError::TooMany {
            field: field.into(),
            len: weights.len(),
            max,
        });
    }
    let mut any_positive = false;
    for (index, &value) in weights.iter().enumerate() {
        if value.is_nan() {
            return Err(SampleError::NanWeight {
                field: field.into(),
                index,
            });
        }
        if value < 0.0 {
            return Err(SampleError::NegativeWeight {
                field: field.into(),
                index,
                value,
            });
        }
        if value.is_infinite() {
            return Err(SampleError::InfiniteWeight {
                field: field.into(),
                index,
                value,
            });
        }
        any_positive |= value > 0.0;
    }
    if !any_positive {
        return Err(SampleError::ZeroSum {
            field: field.into(),
            len: weights.len(),
        });
    }
    Ok(())
}
