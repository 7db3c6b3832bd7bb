//! `[rig_tree]`: the RIG-tree baseline.

use serde::{Deserialize, Serialize};

use crate::ConfigError;
use crate::check::{if_present, non_negative, positive, positive_count};

/// Which open nodes near a new sample get a child in the RIG-tree.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RigTreeExpansion {
    /// Only the nearest open node (what the authors' code ran): one evaluation per iteration.
    NearestOnly,
    /// Every open node within the near radius (Hollinger and Sukhatme's algorithm).
    EveryNear,
}

/// The RIG-tree baseline (`--planner rig-tree`): a tree grown from the UAV's position each
/// replan, its best root path flown, then a new tree from where it ends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigTreeConfig {
    /// Sampling iterations per tree.
    pub iterations: usize,
    /// Longest edge.
    pub steer_step_m: f64,
    /// The near radius of a tree of n nodes is this times (ln(n + 1) / n + 1).
    pub near_radius_scale_m: f64,
    /// lambda of RIG-tree's objective gain * e^(-lambda T).
    pub lambda_per_s: f64,
    pub expansion: RigTreeExpansion,
    /// Stop growing a tree after this many evaluations; absent: no limit.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_evaluations: Option<usize>,
}

impl Default for RigTreeConfig {
    /// The paper preset: 500 iterations, 10 m steps, the authors' radius (50 / 3) m, lambda 0.01,
    /// the authors' nearest-only expansion.
    fn default() -> Self {
        Self {
            iterations: 500,
            steer_step_m: 10.0,
            near_radius_scale_m: 50.0 / 3.0,
            lambda_per_s: 0.01,
            expansion: RigTreeExpansion::NearestOnly,
            max_evaluations: None,
        }
    }
}

impl RigTreeConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive_count("rig_tree.iterations", self.iterations)?;
        positive("rig_tree.steer_step_m", self.steer_step_m)?;
        positive("rig_tree.near_radius_scale_m", self.near_radius_scale_m)?;
        non_negative("rig_tree.lambda_per_s", self.lambda_per_s)?;
        if_present(
            "rig_tree.max_evaluations",
            self.max_evaluations,
            positive_count,
        )
    }
}
