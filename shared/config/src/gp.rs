//! `[gp]`: the GP prior of the map.

use serde::{Deserialize, Serialize};
use std::fmt;

use crate::ConfigError;
use crate::check::{finite, if_present, positive};

/// Covariance function of the GP prior.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum KernelKind {
    Matern32,
    Matern52,
    SquaredExponential,
}

impl fmt::Display for KernelKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            KernelKind::Matern32 => "matern32",
            KernelKind::Matern52 => "matern52",
            KernelKind::SquaredExponential => "squared-exponential",
        })
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GpConfig {
    pub kernel: KernelKind,
    pub length_scale_m: f64,
    pub signal_variance: f64,
    /// Pseudo-observation noise sigma_n^2 of Eq. (gp_cov).
    pub noise_variance: f64,
    /// Constant prior mean of every cell.
    pub prior_mean: f64,
    /// Resolution of the training inputs X when it differs from the map's (the paper's footnote).
    /// Absent: X* = X.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training_resolution_m: Option<f64>,
}

impl GpConfig {
    /// The section's own rules; [`crate::Config::validate`] checks `training_resolution_m`
    /// against the grid.
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("gp.length_scale_m", self.length_scale_m)?;
        positive("gp.signal_variance", self.signal_variance)?;
        positive("gp.noise_variance", self.noise_variance)?;
        finite("gp.prior_mean", self.prior_mean)?;
        if_present(
            "gp.training_resolution_m",
            self.training_resolution_m,
            positive,
        )
    }
}
