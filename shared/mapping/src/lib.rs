//! The mapping core of terrain-ipp: grid geometry, the GP prior, the multiresolution sensor model,
//! Kalman fusion and the map metrics. See Section IV of Popovic et al. (IROS 2017).

pub mod fusion;
pub mod gp_train;
pub mod grid;
pub mod kernel;
pub mod metrics;
pub mod sensor;
pub mod tiled;

pub use fusion::{FusionError, GaussianMap, Observation, Workspace};
pub use grid::{CellRect, Grid};
pub use kernel::{Kernel, PriorError, prior_covariance};
pub use sensor::{Block, Measurement, SensorModel};
pub use tiled::{TiledMap, TiledSpec};

/// Re-exported so callers can choose threading without depending on faer themselves.
pub use faer::Par;

/// The prior map of a config: constant mean, covariance of Eq. (gp_cov) over the config's grid
/// (built with `par`), fusing on `mapping.threads` threads.
pub fn prior_map(config: &terrain_config::Config, par: Par) -> Result<GaussianMap, PriorError> {
    if config.mapping.representation != terrain_config::Representation::Dense {
        return Err(PriorError::NotDense);
    }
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

/// A map held the way `[mapping] representation` says.
#[derive(Debug, Clone)]
pub enum FieldMap {
    Dense(GaussianMap),
    Tiled(TiledMap),
}

/// The prior map of a config in its chosen representation (`par`: threads of the dense prior).
pub fn field_map(config: &terrain_config::Config, par: Par) -> Result<FieldMap, PriorError> {
    use terrain_config::Representation;
    match config.mapping.representation {
        Representation::Dense => prior_map(config, par).map(FieldMap::Dense),
        Representation::Tiled => {
            let grid = Grid::from_config(&config.grid);
            let spec = TiledSpec {
                tile_cells: config.mapping.tile(),
                band_cells: config.mapping.band(config.gp.length_scale_m) / grid.resolution_m,
            };
            TiledMap::new(
                grid,
                &Kernel::from_config(&config.gp),
                config.gp.noise_variance,
                config.gp.prior_mean,
                spec,
                config.mapping.threads,
            )
            .map(FieldMap::Tiled)
        }
    }
}

impl FieldMap {
    pub fn grid(&self) -> Grid {
        match self {
            FieldMap::Dense(m) => m.grid,
            FieldMap::Tiled(m) => m.grid,
        }
    }

    pub fn mean(&self) -> &[f64] {
        match self {
            FieldMap::Dense(m) => &m.mean,
            FieldMap::Tiled(m) => &m.mean,
        }
    }

    pub fn variances(&self) -> Vec<f64> {
        match self {
            FieldMap::Dense(m) => m.variances(),
            FieldMap::Tiled(m) => m.variances(),
        }
    }

    /// Variances of the cells of `rect`, row by row.
    pub fn variances_in(&self, rect: CellRect) -> Vec<f64> {
        match self {
            FieldMap::Dense(m) => rect.gather(&m.variances(), m.grid.cols),
            FieldMap::Tiled(m) => m.variances_in(rect),
        }
    }

    /// The cells whose mean or variance the last fused frame may have changed: a dense map's
    /// every cell; on a tiled map the tiles within the band of the frame's measurements.
    pub fn last_changed(&self) -> CellRect {
        match self {
            FieldMap::Dense(m) => CellRect::whole(&m.grid),
            FieldMap::Tiled(m) => m.last_changed,
        }
    }

    /// Batches fused so far.
    pub fn frames_fused(&self) -> u64 {
        match self {
            FieldMap::Dense(m) => m.frames_fused,
            FieldMap::Tiled(m) => m.frames_fused,
        }
    }

    /// Fuses one frame; on error the map is unchanged.
    pub fn fuse(&mut self, batch: &[Measurement]) -> Result<(), FusionError> {
        match self {
            FieldMap::Dense(m) => m.fuse(batch),
            FieldMap::Tiled(m) => m.fuse(batch),
        }
    }
}
