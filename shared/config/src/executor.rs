//! `[executor]` and `[mavlink]`: what flies the plans, and the link to a real autopilot.

use serde::{Deserialize, Serialize};

use crate::ConfigError;
use crate::check::{finite, positive};

/// Which executor flies the mission.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum ExecutorKind {
    /// Simulated time: the plan's own positions are the vehicle's.
    #[default]
    Sim,
    /// A PX4 or ArduPilot autopilot over MAVLink 2, on the wall clock.
    Mavlink,
    /// Flies nothing: plays a folder of recorded images (`images_dir`) at their timestamps.
    Images,
}

/// `[executor]`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExecutorConfig {
    #[serde(default)]
    pub kind: ExecutorKind,
    /// The folder the `images` executor plays: images and a poses.csv (docs/IMAGERY.md);
    /// relative paths resolve against the config file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub images_dir: Option<std::path::PathBuf>,
}

/// How a capture also triggers the vehicle's camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CameraTrigger {
    /// Captures are the pipeline's own (the simulated camera, or an image feed).
    #[default]
    None,
    /// MAV_CMD_DO_DIGICAM_CONTROL, shot = 1.
    Digicam,
    /// MAV_CMD_IMAGE_START_CAPTURE, one image.
    ImageCapture,
}

/// A geodetic point: the map's origin on the Earth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeodeticOrigin {
    pub latitude_deg: f64,
    pub longitude_deg: f64,
    /// Altitude above mean sea level of the map's altitude 0 (m).
    pub altitude_m: f64,
}

/// `[mavlink]`: the link to the autopilot (used when `executor.kind = "mavlink"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MavlinkConfig {
    /// `udpin:ADDR:PORT`, `udpout:HOST:PORT`, `tcpout:HOST:PORT`, `tcpin:ADDR:PORT` or
    /// `serial:DEVICE:BAUD`.
    #[serde(default = "default_url")]
    pub url: String,
    /// Our own MAVLink system id (1-255).
    #[serde(default = "default_system_id")]
    pub system_id: u8,
    /// Our own component id (1-255); 191 is MAV_COMP_ID_ONBOARD_COMPUTER.
    #[serde(default = "default_component_id")]
    pub component_id: u8,
    /// The autopilot's system id; 0: the first autopilot heard.
    #[serde(default)]
    pub target_system: u8,
    /// Setpoint stream rate, 5-50 Hz.
    #[serde(default = "default_setpoint_hz")]
    pub setpoint_hz: f64,
    /// Arm, take off and switch to OFFBOARD/GUIDED ourselves; false: the pilot does.
    #[serde(default)]
    pub take_control: bool,
    /// A mission paused by the pilot ends unless the mode comes back within this (s).
    #[serde(default = "default_resume_s")]
    pub resume_s: f64,
    /// No heartbeat for this long: the link is lost (s).
    #[serde(default = "default_link_timeout_s")]
    pub link_timeout_s: f64,
    /// How long a lost link may take to come back before the mission ends (s).
    #[serde(default = "default_reconnect_s")]
    pub reconnect_s: f64,
    /// Map position of the autopilot's local origin: map = (East, North, -Down) + offset (m).
    #[serde(default)]
    pub map_offset_m: [f64; 3],
    /// The map's origin on the Earth; when given, positions come from GLOBAL_POSITION_INT
    /// instead of LOCAL_POSITION_NED, and setpoints are converted back to the local frame
    /// through the vehicle's home.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub geodetic_origin: Option<GeodeticOrigin>,
    #[serde(default)]
    pub camera_trigger: CameraTrigger,
}

fn default_url() -> String {
    "udpin:0.0.0.0:14540".into()
}
fn default_system_id() -> u8 {
    1
}
fn default_component_id() -> u8 {
    191
}
fn default_setpoint_hz() -> f64 {
    20.0
}
fn default_resume_s() -> f64 {
    10.0
}
fn default_link_timeout_s() -> f64 {
    // Autopilots beat at 1 Hz: one lost heartbeat must not end a mission.
    3.5
}
fn default_reconnect_s() -> f64 {
    10.0
}

impl Default for MavlinkConfig {
    fn default() -> Self {
        Self {
            url: default_url(),
            system_id: default_system_id(),
            component_id: default_component_id(),
            target_system: 0,
            setpoint_hz: default_setpoint_hz(),
            take_control: false,
            resume_s: default_resume_s(),
            link_timeout_s: default_link_timeout_s(),
            reconnect_s: default_reconnect_s(),
            map_offset_m: [0.0; 3],
            geodetic_origin: None,
            camera_trigger: CameraTrigger::None,
        }
    }
}

impl MavlinkConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        let scheme = self.url.split(':').next().unwrap_or("");
        if !["udpin", "udpout", "tcpout", "tcpin", "serial"].contains(&scheme)
            || self.url.split(':').count() < 3
        {
            return Err(ConfigError::invalid(
                "mavlink.url",
                format!("\"{}\"", self.url),
                "must be udpin:ADDR:PORT, udpout:HOST:PORT, tcpout:HOST:PORT, tcpin:ADDR:PORT \
                 or serial:DEVICE:BAUD",
            ));
        }
        for (key, v) in [
            ("mavlink.system_id", self.system_id),
            ("mavlink.component_id", self.component_id),
        ] {
            if v == 0 {
                return Err(ConfigError::invalid(key, v, "must be 1-255"));
            }
        }
        if !(5.0..=50.0).contains(&self.setpoint_hz) {
            return Err(ConfigError::invalid(
                "mavlink.setpoint_hz",
                self.setpoint_hz,
                "must be 5-50 Hz",
            ));
        }
        positive("mavlink.resume_s", self.resume_s)?;
        positive("mavlink.link_timeout_s", self.link_timeout_s)?;
        positive("mavlink.reconnect_s", self.reconnect_s)?;
        for (i, v) in self.map_offset_m.iter().enumerate() {
            finite(&format!("mavlink.map_offset_m[{i}]"), *v)?;
        }
        if let Some(g) = &self.geodetic_origin {
            if !(g.latitude_deg > -90.0 && g.latitude_deg < 90.0) {
                return Err(ConfigError::invalid(
                    "mavlink.geodetic_origin.latitude_deg",
                    g.latitude_deg,
                    "must lie in (-90, 90)",
                ));
            }
            if !(-180.0..=180.0).contains(&g.longitude_deg) {
                return Err(ConfigError::invalid(
                    "mavlink.geodetic_origin.longitude_deg",
                    g.longitude_deg,
                    "must lie in [-180, 180]",
                ));
            }
            finite("mavlink.geodetic_origin.altitude_m", g.altitude_m)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_bad_values_are_named() {
        MavlinkConfig::default().validate().unwrap();
        let bad = |edit: fn(&mut MavlinkConfig)| {
            let mut c = MavlinkConfig::default();
            edit(&mut c);
            c.validate().unwrap_err().to_string()
        };
        let e = bad(|c| c.setpoint_hz = 60.0);
        assert!(e.contains("`mavlink.setpoint_hz` = 60"), "{e}");
        let e = bad(|c| c.url = "udp://x".into());
        assert!(e.contains("`mavlink.url` = \"udp://x\""), "{e}");
        let e = bad(|c| c.system_id = 0);
        assert!(e.contains("`mavlink.system_id` = 0"), "{e}");
        let e = bad(|c| c.map_offset_m[1] = f64::NAN);
        assert!(e.contains("mavlink.map_offset_m[1]"), "{e}");
        let e = bad(|c| {
            c.geodetic_origin = Some(GeodeticOrigin {
                latitude_deg: 95.0,
                longitude_deg: 8.0,
                altitude_m: 400.0,
            })
        });
        assert!(e.contains("latitude_deg` = 95"), "{e}");
    }
}
