//! `[bo]`: the Bayesian-optimisation baseline.

use serde::{Deserialize, Serialize};

use crate::ConfigError;
use crate::check::at_least;

/// What the time weighting of BO's expected improvement divides by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BoCost {
    /// The number of captures the candidate predicts (what an evaluation's time grows with):
    /// deterministic, so a mission repeats exactly.
    Captures,
    /// Every evaluation costs 1: plain expected improvement.
    Unit,
}

/// The Bayesian-optimisation baseline (`--planner bo`): a GP surrogate over the waypoint
/// coordinates, time-weighted expected improvement, started from the lattice solution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BoConfig {
    /// Objective evaluations per replan (the lattice solution and the initial design included);
    /// one more checks the surrogate's optimum.
    pub max_evaluations: usize,
    /// Latin-hypercube points after the lattice solution; less than `max_evaluations`.
    pub initial_points: usize,
    /// Cost model of the time weighting.
    pub cost: BoCost,
}

impl Default for BoConfig {
    /// The paper preset: 60 evaluations, 4 seed points, captures as the cost.
    fn default() -> Self {
        Self {
            max_evaluations: 60,
            initial_points: 4,
            cost: BoCost::Captures,
        }
    }
}

impl BoConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        at_least(
            "bo.max_evaluations",
            self.max_evaluations,
            2,
            "must be >= 2 (the lattice solution and at least one more point)",
        )?;
        if self.initial_points >= self.max_evaluations {
            return Err(ConfigError::invalid(
                "bo.initial_points",
                self.initial_points,
                format!(
                    "must be less than `bo.max_evaluations` = {} (the lattice solution is evaluated too)",
                    self.max_evaluations
                ),
            ));
        }
        Ok(())
    }
}
