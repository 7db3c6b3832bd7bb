//! `[sensor]`: the camera's noise, field of view and resolution envelopes.

use serde::{Deserialize, Serialize};
use std::fmt;

use crate::ConfigError;
use crate::check::{at_least, positive};

/// How the simulated camera draws its noise.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum NoiseModel {
    /// Standard deviation = sqrt(variance): what the filter assumes.
    Correct,
    /// The authors' simulator: the variance used as the standard deviation.
    AuthorsBug,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// sigma^2(h) = noise_a * (1 - exp(-noise_b_per_m * h)).
    pub noise_a: f64,
    pub noise_b_per_m: f64,
    /// Full field-of-view angle along x (columns); may be left out when `[camera]` gives it.
    #[serde(default = "unset")]
    pub fov_x_deg: f64,
    /// Full field-of-view angle along y (rows); may be left out when `[camera]` gives it.
    #[serde(default = "unset")]
    pub fov_y_deg: f64,
    pub noise_model: NoiseModel,
    /// Resolution envelopes, lowest altitude first. Empty: full resolution at every altitude.
    #[serde(default)]
    pub envelopes: Vec<EnvelopeConfig>,
}

/// A field of view left out: filled in from `[camera]`, else refused (`Config::from_toml_str`).
fn unset() -> f64 {
    f64::NAN
}

/// Above `above_altitude_m` one measurement averages a `downsample` x `downsample` block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvelopeConfig {
    pub above_altitude_m: f64,
    pub downsample: usize,
}

impl SensorConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("sensor.noise_a", self.noise_a)?;
        positive("sensor.noise_b_per_m", self.noise_b_per_m)?;
        for (key, v) in [
            ("sensor.fov_x_deg", self.fov_x_deg),
            ("sensor.fov_y_deg", self.fov_y_deg),
        ] {
            if !(v.is_finite() && v > 0.0 && v < 180.0) {
                return Err(ConfigError::invalid(key, v, "must be in (0, 180) degrees"));
            }
        }
        let mut last: Option<&EnvelopeConfig> = None;
        for (i, e) in self.envelopes.iter().enumerate() {
            e.validate(i, last)?;
            last = Some(e);
        }
        Ok(())
    }
}

impl EnvelopeConfig {
    /// Envelope `i` of the list, after `prev`.
    fn validate(&self, i: usize, prev: Option<&EnvelopeConfig>) -> Result<(), ConfigError> {
        let key = format!("sensor.envelopes[{i}]");
        if !(self.above_altitude_m.is_finite() && self.above_altitude_m >= 0.0) {
            return Err(ConfigError::invalid(
                &format!("{key}.above_altitude_m"),
                self.above_altitude_m,
                "must be a finite altitude >= 0",
            ));
        }
        at_least(
            &format!("{key}.downsample"),
            self.downsample,
            2,
            "must be >= 2 (1 is full resolution, which needs no envelope)",
        )?;
        let Some(prev) = prev else { return Ok(()) };
        increasing(
            &format!("{key}.above_altitude_m"),
            self.above_altitude_m,
            prev.above_altitude_m,
            "envelopes must be listed by increasing altitude",
        )?;
        increasing(
            &format!("{key}.downsample"),
            self.downsample,
            prev.downsample,
            "a higher envelope must downsample more",
        )
    }
}

/// `v` of `key` above the previous envelope's `before`.
fn increasing<T: PartialOrd + fmt::Display>(
    key: &str,
    v: T,
    before: T,
    rule: &str,
) -> Result<(), ConfigError> {
    if v > before {
        Ok(())
    } else {
        Err(ConfigError::invalid(
            key,
            v,
            format!("{rule} (previous: {before})"),
        ))
    }
}
