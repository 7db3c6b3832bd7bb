//! The mapping core of terrain-ipp: grid geometry, the GP prior, the multiresolution sensor model,
//! Kalman fusion and the map metrics. See Section IV of Popovic et al. (IROS 2017).

pub mod fusion;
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
