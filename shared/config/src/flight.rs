//! `[flight]`: the start, the budget, the flight box and the camera rate.

use serde::{Deserialize, Serialize};

use crate::ConfigError;
use crate::check::{ALTITUDE_KEYS, ordered, positive, within};

/// The flight: where it starts, what it may spend, where it may go, how often it captures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlightConfig {
    pub start_x_m: f64,
    pub start_y_m: f64,
    pub start_altitude_m: f64,
    pub budget_s: f64,
    pub camera_rate_hz: f64,
    pub x_min_m: f64,
    pub x_max_m: f64,
    pub y_min_m: f64,
    pub y_max_m: f64,
    pub altitude_min_m: f64,
    pub altitude_max_m: f64,
}

impl FlightConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("flight.budget_s", self.budget_s)?;
        positive("flight.camera_rate_hz", self.camera_rate_hz)?;
        ordered(
            "flight.x_min_m",
            self.x_min_m,
            "flight.x_max_m",
            self.x_max_m,
        )?;
        ordered(
            "flight.y_min_m",
            self.y_min_m,
            "flight.y_max_m",
            self.y_max_m,
        )?;
        ordered(
            "flight.altitude_min_m",
            self.altitude_min_m,
            "flight.altitude_max_m",
            self.altitude_max_m,
        )?;
        if self.altitude_min_m <= 0.0 {
            return Err(ConfigError::invalid(
                "flight.altitude_min_m",
                self.altitude_min_m,
                "must be > 0 (the camera needs height above the ground)",
            ));
        }
        within(
            "flight.start_x_m",
            self.start_x_m,
            ["flight.x_min_m", "flight.x_max_m"],
            self.x_min_m,
            self.x_max_m,
        )?;
        within(
            "flight.start_y_m",
            self.start_y_m,
            ["flight.y_min_m", "flight.y_max_m"],
            self.y_min_m,
            self.y_max_m,
        )?;
        self.within_altitudes("flight.start_altitude_m", self.start_altitude_m)
    }

    /// `value` (of `key`) lies within the flight altitudes.
    pub(crate) fn within_altitudes(&self, key: &str, value: f64) -> Result<(), ConfigError> {
        within(
            key,
            value,
            ALTITUDE_KEYS,
            self.altitude_min_m,
            self.altitude_max_m,
        )
    }
}
