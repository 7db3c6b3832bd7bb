//! `[planning]`: trajectories, the informative objective and the lattice.

use serde::{Deserialize, Serialize};

use crate::ConfigError;
use crate::check::{at_least, non_negative, positive, positive_count};

/// The informative objective's form.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObjectiveForm {
    /// gain / max(T, 1/f).
    Rate,
    /// gain * e^(-lambda T).
    Exponential,
}

/// Trajectories, the objective and the lattice (Sections V-A, V-B).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanningConfig {
    /// N control waypoints per plan, the UAV's position included.
    pub control_points: usize,
    /// Reference speed and acceleration of the segment-time heuristic.
    pub max_speed_mps: f64,
    pub max_accel_mps2: f64,
    /// Coefficients per polynomial segment (12 = degree 11, the paper's "order 12").
    pub polynomial_coeffs: usize,
    /// Minimised derivative: 2 = acceleration (the authors' code), 4 = snap (the paper's text).
    pub minimised_derivative: usize,
    /// Plans with more measurements are rejected.
    pub max_measurements: usize,
    pub objective: ObjectiveForm,
    /// lambda of the exponential form.
    pub exponential_lambda_per_s: f64,
    /// Count only cells whose mean is >= metrics.interesting_threshold in the objective.
    pub use_threshold: bool,
    /// The lattice search scores the thresholded trace too (the authors' search used the full trace).
    pub lattice_uses_threshold: bool,
    /// Fly the lattice solution when the refiner's result scores lower (a deviation; absent:
    /// false, the authors flew what the optimiser returned).
    #[serde(default)]
    pub never_worse_than_lattice: bool,
    /// Lattice levels; the point count falls linearly from `lattice_points_lowest` to 1.
    pub lattice_altitudes_m: Vec<f64>,
    pub lattice_points_lowest: usize,
    /// Spacing of the samples that keep a plan inside the flight bounds.
    pub bounds_check_dt_s: f64,
    /// Arithmetic of the planner's gain evaluations.
    pub objective_precision: Precision,
    /// On a tiled map, the side in cells of the window the lattice and the refiner plan on
    /// (default 40: the paper's whole field); a coarse stage picks where it goes.
    #[serde(default = "default_field_window_cells")]
    pub field_window_cells: usize,
}

fn default_field_window_cells() -> usize {
    40
}

/// Floating-point precision of the planner's objective.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Precision {
    F64,
    F32,
}

impl PlanningConfig {
    /// The section's own rules; [`crate::Config::validate`] checks the lattice altitudes against
    /// the flight's.
    pub fn validate(&self) -> Result<(), ConfigError> {
        at_least(
            "planning.control_points",
            self.control_points,
            2,
            "must be >= 2 (the UAV's position and at least one waypoint)",
        )?;
        positive("planning.max_speed_mps", self.max_speed_mps)?;
        positive("planning.max_accel_mps2", self.max_accel_mps2)?;
        if !(1..=6).contains(&self.minimised_derivative) {
            return Err(ConfigError::invalid(
                "planning.minimised_derivative",
                self.minimised_derivative,
                "must be 1..=6 (2 = acceleration, 4 = snap)",
            ));
        }
        if !self.polynomial_coeffs.is_multiple_of(2)
            || self.polynomial_coeffs < 2 * self.minimised_derivative
            || self.polynomial_coeffs > 14
        {
            return Err(ConfigError::invalid(
                "planning.polynomial_coeffs",
                self.polynomial_coeffs,
                format!(
                    "must be even, >= 2 x minimised_derivative ({}) and <= 14",
                    2 * self.minimised_derivative
                ),
            ));
        }
        positive_count("planning.max_measurements", self.max_measurements)?;
        non_negative(
            "planning.exponential_lambda_per_s",
            self.exponential_lambda_per_s,
        )?;
        if self.lattice_altitudes_m.is_empty() {
            return Err(ConfigError::invalid(
                "planning.lattice_altitudes_m",
                "[]",
                "needs at least one level",
            ));
        }
        positive_count("planning.lattice_points_lowest", self.lattice_points_lowest)?;
        at_least(
            "planning.field_window_cells",
            self.field_window_cells,
            8,
            "must be >= 8 cells (a plan needs room for its lattice)",
        )?;
        positive("planning.bounds_check_dt_s", self.bounds_check_dt_s)
    }
}
