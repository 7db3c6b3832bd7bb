//! The lawnmower baseline's plan.

use crate::settings::{flight_bounds, trajectory_options};
use terrain_config::{Config, CoverageLayout};
use terrain_mapping::{Grid, SensorModel};
use terrain_planning::coverage::{
    CoveragePattern, cells_waypoints, coverage_trajectory, speed_for_budget,
};
use terrain_planning::trajectory::{Trajectory, TrajectoryError};

/// The lawnmower's waypoints in the configured layout.
pub fn coverage_waypoints(config: &Config) -> Vec<[f64; 3]> {
    let c = &config.coverage;
    let bounds = flight_bounds(config);
    match c.layout {
        CoverageLayout::Cells => cells_waypoints(
            &Grid::from_config(&config.grid),
            &SensorModel::from_config(&config.sensor),
            c.altitude_m,
            &bounds,
        ),
        CoverageLayout::Metres => {
            let mut pattern = CoveragePattern::authors(
                c.altitude_m,
                config.sensor.fov_x_deg,
                config.sensor.fov_y_deg,
            );
            if let Some(s) = c.leg_spacing_m {
                pattern.leg_spacing_m = s;
            }
            if let Some(s) = c.waypoint_spacing_m {
                pattern.waypoint_spacing_m = s;
            }
            pattern.waypoints(&bounds)
        }
    }
}

/// The coverage plan of a config: the lawnmower in the configured layout at the
/// configured speed, or at the speed that spends the budget.
pub fn coverage_plan(config: &Config) -> Result<Trajectory, TrajectoryError> {
    let waypoints = coverage_waypoints(config);
    let c = &config.coverage;
    let opts = trajectory_options(config);
    let speed = match c.speed_mps {
        Some(v) => v,
        None => speed_for_budget(
            &waypoints,
            config.flight.budget_s,
            opts.max_speed_mps,
            &opts,
        )?,
    };
    coverage_trajectory(&waypoints, speed, &opts)
}
