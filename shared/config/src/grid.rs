//! `[grid]`: the map's cells.

use serde::{Deserialize, Serialize};

use crate::ConfigError;
use crate::check::{finite, positive, positive_count};

/// Regular grid over the field. Cells are row-major (`index = row * cols + col`); columns run
/// along +x (east), rows along +y (north), cell (0, 0) sits at the lowest x and y.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridConfig {
    pub rows: usize,
    pub cols: usize,
    pub resolution_m: f64,
    /// World x of the centre of cell (row 0, col 0).
    pub origin_x_m: f64,
    /// World y of the centre of cell (row 0, col 0).
    pub origin_y_m: f64,
}

impl GridConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive_count("grid.rows", self.rows)?;
        positive_count("grid.cols", self.cols)?;
        // The fusion stores the n x n covariance: n^2 f64 must be addressable at all.
        if self
            .rows
            .checked_mul(self.cols)
            .and_then(|n| n.checked_mul(n))
            .and_then(|n2| n2.checked_mul(std::mem::size_of::<f64>()))
            .is_none_or(|bytes| bytes > isize::MAX as usize)
        {
            return Err(ConfigError::invalid(
                "grid.rows",
                self.rows,
                format!(
                    "with `grid.cols` = {} the map's n x n covariance cannot be stored",
                    self.cols
                ),
            ));
        }
        positive("grid.resolution_m", self.resolution_m)?;
        finite("grid.origin_x_m", self.origin_x_m)?;
        finite("grid.origin_y_m", self.origin_y_m)
    }
}
