//! The mapping core of terrain-ipp: grid geometry, the GP prior, the multiresolution sensor model,
//! Kalman fusion and the map metrics. See Section IV of Popovic et al. (IROS 2017).

pub mod fusion;
pub mod gp_train;
pub mod grid;
pub mod kernel;
pub mod metrics;
pub mod sensor;

pub use fusion::{FusionError, GaussianMap, Observation, Workspace};
pub use grid::Grid;
pub use kernel::{Kernel, PriorError, prior_covariance};
pub use sensor::{Block, Measurement, SensorModel};

/// Re-exported so callers can choose threading without depending on faer themselves.
pub use faer::Par;

/// The prior map of a config: constant mean, covariance of Eq. (gp_cov) over the config's grid
/// (built with `par`), fusing on `mapping.threads` threads.
pub fn prior_map(config: &terrain_config::Config, par: Par) -> Result<GaussianMap, PriorError> {
    let grid = Grid::from_config(&config.grid);
    let cov = prior_covariance(
        &grid,
        &Kernel::from_config(&config.gp),
        config.gp.noise_variance,
        config.gp.training_resolution_m,
        par,
    )?;
    Ok(GaussianMap::new(grid, config.gp.prior_mean, cov).with_threads(config.mapping.threads))
}
