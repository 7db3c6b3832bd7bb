//! `[metrics]`: what the map metrics count as interesting.

use serde::{Deserialize, Serialize};

use crate::ConfigError;
use crate::check::finite;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetricsConfig {
    /// Cells whose mean is >= this are "interesting" (mu_th); the thresholded trace sums only them.
    pub interesting_threshold: f64,
}

impl MetricsConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        finite("metrics.interesting_threshold", self.interesting_threshold)
    }
}
