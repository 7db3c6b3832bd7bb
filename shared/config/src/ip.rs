//! `[ip]`: the interior-point baseline.

use serde::{Deserialize, Serialize};

use crate::check::positive_count;
use crate::{ConfigError, Precision};

/// The interior-point baseline (`--planner ip`): refines the lattice solution by a log-barrier
/// method with forward finite differences and a dense BFGS Hessian (the paper's `fmincon`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IpConfig {
    /// Objective evaluations per replan, line-search trials and finite-difference probes
    /// included (a hard limit; the method may stop earlier when it converges).
    pub max_evaluations: usize,
    /// Relative finite-difference step; absent: `fmincon`'s sqrt(machine epsilon).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fd_step: Option<f64>,
    /// Arithmetic of IP's objective evaluations; absent: `planning.objective_precision`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub objective_precision: Option<Precision>,
}

impl Default for IpConfig {
    /// The paper preset: as many evaluations as CMA-ES's 25 x 45, f64 gains.
    fn default() -> Self {
        Self {
            max_evaluations: 1125,
            fd_step: None,
            objective_precision: Some(Precision::F64),
        }
    }
}

impl IpConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive_count("ip.max_evaluations", self.max_evaluations)?;
        if let Some(h) = self.fd_step
            && !(h.is_finite() && h > 0.0 && h < 1.0)
        {
            return Err(ConfigError::invalid(
                "ip.fd_step",
                h,
                "must be in (0, 1) (relative to max(|x|, 1))",
            ));
        }
        Ok(())
    }
}
