//! `[coverage]`: the lawnmower baseline.

use serde::{Deserialize, Serialize};

use crate::ConfigError;
use crate::check::{if_present, positive};

/// How the lawnmower's waypoints are laid out.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CoverageLayout {
    /// The authors' `GP_coverage.m` of the IROS runs (flourish_ipp 5f5a181), in cell units: the
    /// first waypoint half a footprint edge (in whole cells, as the sensor model rounds it) in
    /// from the map's corner, legs along y of four equal steps spanning the map less one edge,
    /// legs one edge apart in x. With the paper's map and 0.78 m/s it reproduces Table I's
    /// time-averaged coverage Tr(P) (165.10 against 165.121). The paper preset's choice.
    Cells,
    /// The authors' later `GP_coverage.m` (5bdcc48), in metres from the exact footprint: the
    /// first waypoint half a footprint in from the flight bounds' corner, waypoints every half
    /// footprint along a leg, legs one footprint apart (or the configured spacings). The default
    /// when the key is absent, so files written before the key existed keep their meaning.
    #[default]
    Metres,
}

/// The lawnmower baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CoverageConfig {
    pub altitude_m: f64,
    /// Waypoint layout; absent: `metres` (what this project flew before the key existed).
    #[serde(default)]
    pub layout: CoverageLayout,
    /// Reference speed; absent: the speed at which the pattern takes the whole budget.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed_mps: Option<f64>,
    /// Distance between legs (`metres` layout only); absent: one footprint width.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub leg_spacing_m: Option<f64>,
    /// Distance between waypoints along a leg (`metres` layout only); absent: half a footprint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub waypoint_spacing_m: Option<f64>,
}

impl CoverageConfig {
    /// The section's own rules; [`crate::Config::validate`] checks `altitude_m` against the
    /// flight altitudes.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (key, v) in [
            ("coverage.speed_mps", self.speed_mps),
            ("coverage.leg_spacing_m", self.leg_spacing_m),
            ("coverage.waypoint_spacing_m", self.waypoint_spacing_m),
        ] {
            if_present(key, v, positive)?;
        }
        if self.layout == CoverageLayout::Cells {
            for (key, v) in [
                ("coverage.leg_spacing_m", self.leg_spacing_m),
                ("coverage.waypoint_spacing_m", self.waypoint_spacing_m),
            ] {
                if let Some(v) = v {
                    return Err(ConfigError::invalid(
                        key,
                        v,
                        "applies only to coverage.layout = \"metres\" (the \"cells\" layout \
                         derives its spacings from the footprint in cells)",
                    ));
                }
            }
        }
        Ok(())
    }
}
