//! What every settings table shares, its own or a family's: the range checks (every message
//! names the field as a scenario file writes it, `train.TABLE.KEY`) and a value read in TOML
//! syntax.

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

/// A value in TOML syntax; a bare word is taken as a string.
pub fn parse_value(text: &str) -> toml::Value {
    toml::from_str::<toml::Table>(&format!("v = {}", text.trim()))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(text.trim().to_string()))
}
