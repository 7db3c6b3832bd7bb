//! The planners' settings from a config: one translation for `sim`, the planner process and the
//! executor.

use terrain_config::Config;
use terrain_mapping::SensorModel;
use terrain_planning::lattice::build_lattice;
use terrain_planning::objective::{Bounds, GainMethod, ObjectiveOptions};
use terrain_planning::planner::{CmaesSettings, ReplanSettings};
use terrain_planning::rigtree::RigTreeSettings;
use terrain_planning::trajectory::TrajectoryOptions;

/// The planner's settings from a config.
pub fn replan_settings(
    config: &Config,
    grid: &terrain_mapping::Grid,
    sensor: &SensorModel,
) -> ReplanSettings {
    replan_settings_within(config, grid, sensor, flight_bounds(config))
}

/// The planner's settings for planning on `grid` (the map, or a window of it) within `bounds`:
/// the lattice, the search box and the trajectory check all keep to them.
pub fn replan_settings_within(
    config: &Config,
    grid: &terrain_mapping::Grid,
    sensor: &SensorModel,
    bounds: Bounds,
) -> ReplanSettings {
    let p = &config.planning;
    let f = &config.flight;
    ReplanSettings {
        waypoints: p.control_points,
        lattice: build_lattice(
            grid,
            sensor,
            &bounds,
            &p.lattice_altitudes_m,
            p.lattice_points_lowest,
        ),
        objective: ObjectiveOptions {
            form: p.objective,
            lambda_per_s: p.exponential_lambda_per_s,
            threshold: p
                .use_threshold
                .then_some(config.metrics.interesting_threshold),
            max_measurements: p.max_measurements,
            camera_rate_hz: f.camera_rate_hz,
            bounds,
            bounds_check_dt_s: p.bounds_check_dt_s,
            precision: p.objective_precision,
        },
        trajectory: trajectory_options(config),
        lattice_uses_threshold: p.lattice_uses_threshold,
        never_worse_than_lattice: p.never_worse_than_lattice,
        cmaes: CmaesSettings {
            population: config.cmaes.population,
            max_iterations: config.cmaes.max_iterations,
            step_m: [
                config.cmaes.step_xy_m,
                config.cmaes.step_xy_m,
                config.cmaes.step_altitude_m,
            ],
            threads: config.cmaes.threads,
            result: config.cmaes.result,
        },
        ip: config.ip.clone(),
        bo: config.bo.clone(),
        gain_method: if grid.cells() <= 4096 {
            GainMethod::Gram
        } else {
            GainMethod::Direct
        },
    }
}

/// One RIG-tree's settings from a config: its tree closes nodes beyond `remaining_budget_s` and
/// samples in the flight bounds.
pub fn rig_tree_settings(config: &Config, remaining_budget_s: f64, seed: u64) -> RigTreeSettings {
    let r = &config.rig_tree;
    RigTreeSettings {
        iterations: r.iterations,
        steer_step_m: r.steer_step_m,
        near_radius_scale_m: r.near_radius_scale_m,
        lambda_per_s: r.lambda_per_s,
        budget_s: remaining_budget_s,
        sampling_bounds: flight_bounds(config),
        expansion: r.expansion,
        max_evaluations: r.max_evaluations,
        seed,
    }
}

pub fn flight_bounds(config: &Config) -> Bounds {
    let f = &config.flight;
    Bounds {
        min: [f.x_min_m, f.y_min_m, f.altitude_min_m],
        max: [f.x_max_m, f.y_max_m, f.altitude_max_m],
    }
}

pub fn trajectory_options(config: &Config) -> TrajectoryOptions {
    let p = &config.planning;
    TrajectoryOptions {
        coeffs: p.polynomial_coeffs,
        derivative: p.minimised_derivative,
        max_speed_mps: p.max_speed_mps,
        max_accel_mps2: p.max_accel_mps2,
    }
}

/// A replan's seed: the mission seed and the plan index mixed (splitmix64), so plans differ but
/// the mission is reproducible.
pub fn plan_seed(seed: u64, plan: usize) -> u64 {
    let mut z = seed ^ (plan as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
