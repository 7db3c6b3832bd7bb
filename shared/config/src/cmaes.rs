//! `[cmaes]`: the planner's CMA-ES refinement.

use serde::{Deserialize, Serialize};

use crate::ConfigError;
use crate::check::{at_least, positive, positive_count};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CmaesConfig {
    pub population: usize,
    pub max_iterations: usize,
    /// Initial step sizes per waypoint coordinate.
    pub step_xy_m: f64,
    pub step_altitude_m: f64,
    /// Threads evaluating a population (0: all cores).
    pub threads: usize,
    /// Which point of the search a replan flies; absent: `last-generation`, as the authors ran.
    #[serde(default)]
    pub result: CmaesResult,
}

/// The point a CMA-ES replan returns.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CmaesResult {
    /// What MATLAB `cmaes.m` returns as `xmin` and the authors flew: the last generation's best
    /// point, or the final mean (projected into the bounds, one more evaluation) if it scores
    /// higher.
    #[default]
    LastGeneration,
    /// The best point evaluated in the whole search (a deviation). It never scores lower than
    /// `last-generation` in one replan, but over a mission that is not better (README).
    BestEvaluated,
}

impl CmaesConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        at_least("cmaes.population", self.population, 2, "must be >= 2")?;
        positive_count("cmaes.max_iterations", self.max_iterations)?;
        positive("cmaes.step_xy_m", self.step_xy_m)?;
        positive("cmaes.step_altitude_m", self.step_altitude_m)
    }
}
