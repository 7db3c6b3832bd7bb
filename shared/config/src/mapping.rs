//! `[mapping]`: how the map is computed (not what it holds).

use serde::{Deserialize, Serialize};

use crate::ConfigError;

/// Threads beyond this are refused: more than any companion computer has, and surely a typo.
const MAX_THREADS: usize = 1024;

/// Cells beyond which the dense covariance is refused: 16,384 cells are a 2.1 GB matrix, and one
/// capture's update already takes about half a second on a companion computer.
pub const DENSE_MAX_CELLS: usize = 16_384;

/// The band of the tiled map, in length scales, when `band_m` is left out: the Matern 3/2
/// correlation there is 7e-5 (docs/LARGE-FIELDS.md).
pub const DEFAULT_BAND_LENGTH_SCALES: f64 = 7.0;

/// The widest band accepted, in length scales.
pub const MAX_BAND_LENGTH_SCALES: f64 = 20.0;

/// The tile edge, in cells, when `tile_cells` is left out.
pub const DEFAULT_TILE_CELLS: usize = 6;

/// How the map's covariance is held.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Representation {
    /// Every pair of cells: the paper's filter, exact, up to [`DENSE_MAX_CELLS`].
    #[default]
    Dense,
    /// Pairs within `band_m` only, in tiles of `tile_cells`; memory follows the area flown.
    Tiled,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MappingConfig {
    /// Threads of the Kalman update's dense kernels (0: every core). The map is bit for bit the
    /// same for any count; the pieces are handed out as threads come free, so a busy planner
    /// beside fusion slows it without stalling it.
    #[serde(default)]
    pub threads: usize,
    #[serde(default)]
    pub representation: Representation,
    /// Tiled: the tile edge in cells (default 6).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tile_cells: Option<usize>,
    /// Tiled: cells further apart than this are taken as uncorrelated (default seven length
    /// scales).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub band_m: Option<f64>,
}

impl MappingConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.threads > MAX_THREADS {
            return Err(ConfigError::invalid(
                "mapping.threads",
                self.threads,
                "must be at most 1024 (0: every core)",
            ));
        }
        if let Some(t) = self.tile_cells
            && !(2..=32).contains(&t)
        {
            return Err(ConfigError::invalid(
                "mapping.tile_cells",
                t,
                "must be 2 to 32 cells",
            ));
        }
        if let Some(b) = self.band_m
            && !(b.is_finite() && b > 0.0)
        {
            return Err(ConfigError::invalid(
                "mapping.band_m",
                b,
                "must be a positive number of metres",
            ));
        }
        let stray = [
            ("mapping.tile_cells", self.tile_cells.map(|t| t.to_string())),
            ("mapping.band_m", self.band_m.map(|b| b.to_string())),
        ];
        if self.representation == Representation::Dense
            && let Some((key, Some(value))) = stray.iter().find(|(_, v)| v.is_some())
        {
            return Err(ConfigError::invalid(
                key,
                value,
                "only the tiled representation has it; set mapping.representation = \"tiled\" or remove it",
            ));
        }
        Ok(())
    }

    /// The tile edge in cells.
    pub fn tile(&self) -> usize {
        self.tile_cells.unwrap_or(DEFAULT_TILE_CELLS)
    }

    /// The band in metres, for a kernel of `length_scale_m`.
    pub fn band(&self, length_scale_m: f64) -> f64 {
        self.band_m
            .unwrap_or(DEFAULT_BAND_LENGTH_SCALES * length_scale_m)
    }
}
