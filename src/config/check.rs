//! The checks the settings tables share; every message names the field as a scenario file
//! writes it (`train.TABLE.KEY`).

use anyhow::{ensure, Result};

/// Each `(key, value)` of `[train.table]` lies in [0, 1].
pub fn in_unit(table: &str, values: &[(&str, f64)]) -> Result<()> {
    for (key, v) in values {
        ensure!((0.0..=1.0).contains(v), "train.{table}.{key} = {v}: must be in [0, 1]");
    }
    Ok(())
}

/// Each is a positive finite number.
pub fn positive(table: &str, values: &[(&str, f64)]) -> Result<()> {
    for (key, v) in values {
        ensure!(*v > 0.0 && v.is_finite(), "train.{table}.{key} = {v}: must be a positive number");
    }
    Ok(())
}

/// Each is a non-negative finite number.
pub fn non_negative(table: &str, values: &[(&str, f64)]) -> Result<()> {
    for (key, v) in values {
        ensure!(*v >= 0.0 && v.is_finite(), "train.{table}.{key} = {v}: must be a non-negative number");
    }
    Ok(())
}

/// Each count (a size, a number of steps or items) is positive.
pub fn counts(table: &str, values: &[(&str, usize)]) -> Result<()> {
    for (key, v) in values {
        ensure!(*v > 0, "train.{table}.{key} must be positive");
    }
    Ok(())
}
