//! `[ground_truth]`: where the simulated terrain comes from.

use serde::{Deserialize, Serialize};
use std::path::PathBuf;

use crate::ConfigError;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GroundTruthSource {
    /// The authors' generator: disk moving average of white noise, min-max normalised.
    RandomField,
    /// A rows x cols array of f64 or f32 in a `.npy` file.
    Npy,
    /// A grayscale (or RGB, converted by luma) PNG of rows x cols pixels, scaled to [0, 1];
    /// the top image row is the map's northmost row.
    Png,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroundTruthConfig {
    pub source: GroundTruthSource,
    /// Disk radii the random field draws from, one per seed.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cluster_radii_cells: Vec<usize>,
    /// File for the `npy` and `png` sources; relative paths resolve against the config file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub path: Option<PathBuf>,
}

impl GroundTruthConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        match self.source {
            GroundTruthSource::RandomField => {
                if self.cluster_radii_cells.is_empty() {
                    return Err(ConfigError::invalid(
                        "ground_truth.cluster_radii_cells",
                        "[]",
                        "the random-field source needs at least one radius",
                    ));
                }
                if let Some(i) = self.cluster_radii_cells.iter().position(|&r| r == 0) {
                    return Err(ConfigError::invalid(
                        &format!("ground_truth.cluster_radii_cells[{i}]"),
                        self.cluster_radii_cells[i],
                        "radii must be >= 1 cell",
                    ));
                }
            }
            GroundTruthSource::Npy | GroundTruthSource::Png => {
                if self.path.is_none() {
                    return Err(ConfigError::invalid(
                        "ground_truth.path",
                        "(missing)",
                        format!(
                            "required for source = \"{}\"",
                            if self.source == GroundTruthSource::Npy {
                                "npy"
                            } else {
                                "png"
                            }
                        ),
                    ));
                }
            }
        }
        Ok(())
    }
}
