//! Range checks shared by the sections, each naming the key and the value it refuses.

use crate::ConfigError;

pub(crate) fn positive(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::invalid(key, v, "must be a finite number > 0"))
    }
}

/// `check` of an optional key's value when the key is present.
pub(crate) fn if_present<T>(
    key: &str,
    v: Option<T>,
    check: fn(&str, T) -> Result<(), ConfigError>,
) -> Result<(), ConfigError> {
    v.map_or(Ok(()), |v| check(key, v))
}

pub(crate) fn positive_count(key: &str, v: usize) -> Result<(), ConfigError> {
    at_least(key, v, 1, "must be >= 1")
}

/// A count of at least `min`; `reason` is the whole refusal ("must be >= 2 (...)").
pub(crate) fn at_least(key: &str, v: usize, min: usize, reason: &str) -> Result<(), ConfigError> {
    if v >= min {
        Ok(())
    } else {
        Err(ConfigError::invalid(key, v, reason))
    }
}

pub(crate) fn non_negative(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(ConfigError::invalid(key, v, "must be a finite number >= 0"))
    }
}

pub(crate) fn finite(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::invalid(key, v, "must be a finite number"))
    }
}

pub(crate) fn ordered(lo_key: &str, lo: f64, hi_key: &str, hi: f64) -> Result<(), ConfigError> {
    finite(lo_key, lo)?;
    finite(hi_key, hi)?;
    if lo < hi {
        Ok(())
    } else {
        Err(ConfigError::invalid(
            lo_key,
            lo,
            format!("must be below `{hi_key}` = {hi}"),
        ))
    }
}

pub(crate) const ALTITUDE_KEYS: [&str; 2] = ["flight.altitude_min_m", "flight.altitude_max_m"];

pub(crate) fn within(
    key: &str,
    v: f64,
    bounds: [&str; 2],
    lo: f64,
    hi: f64,
) -> Result<(), ConfigError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(ConfigError::invalid(
            key,
            v,
            format!(
                "must lie within the flight bounds [{lo}, {hi}] (`{}`, `{}`)",
                bounds[0], bounds[1]
            ),
        ))
    }
}
