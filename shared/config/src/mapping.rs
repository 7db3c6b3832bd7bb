//! `[mapping]`: how the map is computed (not what it holds).

use serde::{Deserialize, Serialize};

use crate::ConfigError;

/// Threads beyond this are refused: more than any companion computer has, and surely a typo.
const MAX_THREADS: usize = 1024;

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MappingConfig {
    /// Threads of the Kalman update's dense kernels (0: every core). The map is bit for bit the
    /// same for any count; the pieces are handed out as threads come free, so a busy planner
    /// beside fusion slows it without stalling it.
    #[serde(default)]
    pub threads: usize,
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
        Ok(())
    }
}
