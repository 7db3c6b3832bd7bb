//! `terrain-ipp vehicle-sim`: a vehicle that speaks MAVLink on a socket like an autopilot, for
//! tests and for users without a drone.
//!
//! A point mass limited in speed and acceleration ([`model`]) flies under PX4-like or
//! ArduPilot-like mode logic ([`modes`]); the link can lose, delay and drop packets
//! ([`faults`]) and a script of events ([`events`]) makes the pilot take over, the link go
//! silent or garbage arrive. Its own truth is logged per physics step ([`truth`]).

pub mod events;
pub mod faults;
pub mod garbage;
pub mod model;
pub mod modes;
mod sim;
pub mod truth;

use anyhow::{Result, bail};
use std::path::PathBuf;
use std::str::FromStr;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use terrain_link::{Autopilot, Geodetic, LinkUrl};

pub use sim::{SimSummary, run_until};

/// Which autopilot to imitate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum AutopilotArg {
    Px4,
    Ardupilot,
}

impl AutopilotArg {
    pub fn autopilot(self) -> Autopilot {
        match self {
            Self::Px4 => Autopilot::Px4,
            Self::Ardupilot => Autopilot::ArduPilot,
        }
    }
}

/// Who switches to the commanded mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PilotEngage {
    /// The simulated pilot, --pilot-engage-after seconds after the first setpoint.
    After,
    /// Nobody: it takes a MAV_CMD_DO_SET_MODE (the executor's take_control, or a GCS).
    Never,
}

/// Three comma-separated numbers (`--start`, `--home`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Triple(pub [f64; 3]);

impl FromStr for Triple {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.split(',').collect();
        if parts.len() != 3 {
            return Err(format!(
                "{s:?}: expected 3 comma-separated numbers, got {}",
                parts.len()
            ));
        }
        let mut v = [0.0; 3];
        for (slot, p) in v.iter_mut().zip(&parts) {
            let x: f64 = p
                .trim()
                .parse()
                .map_err(|_| format!("{s:?}: {p:?} is not a number"))?;
            if !x.is_finite() {
                return Err(format!("{s:?}: {p} is not finite"));
            }
            *slot = x;
        }
        Ok(Triple(v))
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct VehicleSimArgs {
    /// The link to the ground side: udpout:HOST:PORT (an autopilot's usual side of
    /// udpin:0.0.0.0:14540), udpin:, tcpin:, tcpout: or serial:DEVICE:BAUD.
    #[arg(long)]
    pub connect: LinkUrl,
    /// The autopilot to imitate: its heartbeat, mode numbers and mode logic.
    #[arg(long, value_enum, default_value = "px4")]
    pub autopilot: AutopilotArg,
    /// The vehicle's MAVLink system id (its autopilot is component 1).
    #[arg(long, default_value_t = 1)]
    pub system_id: u8,
    /// Start position `x,y,altitude` in the local frame as map coordinates (x = East,
    /// y = North, altitude = -Down, metres); airborne and in the hold mode above the ground,
    /// landed and disarmed at altitude 0.
    #[arg(long, default_value = "0,0,5", allow_hyphen_values = true)]
    pub start: Triple,
    /// Speed limit of the point mass (m/s).
    #[arg(long, default_value_t = 8.0, allow_negative_numbers = true)]
    pub max_speed_mps: f64,
    /// Acceleration limit of the point mass (m/s^2).
    #[arg(long, default_value_t = 6.0, allow_negative_numbers = true)]
    pub max_accel_mps2: f64,
    /// LOCAL_POSITION_NED and ATTITUDE report rate, 30-50 Hz.
    #[arg(long, default_value_t = 40.0, allow_negative_numbers = true)]
    pub rate_hz: f64,
    /// Who switches to OFFBOARD/GUIDED: the simulated pilot (after) or a DO_SET_MODE (never).
    #[arg(long, value_enum, default_value = "after")]
    pub pilot_engage: PilotEngage,
    /// The simulated pilot switches to OFFBOARD/GUIDED this many seconds after the first
    /// setpoint (PX4 refuses unless a setpoint came within the last 0.5 s; the pilot retries).
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    pub pilot_engage_after: f64,
    /// Packet loss in each direction (0-1).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub loss: f64,
    /// One-way delay of every packet, both directions (ms).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub latency_ms: f64,
    /// T:KIND[:ARG], T seconds after the first engagement: `T:mode-away[:D]` (the pilot holds
    /// for D s, or for good), `T:drop:D` (the link is silent both ways for D s), `T:garbage`.
    /// Repeatable.
    #[arg(long = "event", value_name = "T:KIND[:ARG]")]
    pub events: Vec<events::Event>,
    /// CSV of the simulator's own truth, one row per physics step (100 Hz).
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// Geodetic position of the local origin `lat,lon,alt` (degrees, degrees, metres AMSL):
    /// GLOBAL_POSITION_INT and HOME_POSITION.
    #[arg(long, default_value = "47.3977,8.5456,488", allow_hyphen_values = true)]
    pub home: Triple,
    /// Stop after this many wall-clock seconds (default: until SIGINT/SIGTERM).
    #[arg(long, allow_negative_numbers = true)]
    pub exit_after: Option<f64>,
    /// Seed of the packet loss and of the garbage bytes.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

impl VehicleSimArgs {
    /// The options as the `terrain-ipp vehicle-sim` command line would give them (without the
    /// program and subcommand names), for tests and embedding.
    pub fn parse_from<I, T>(args: I) -> Result<Self, clap::Error>
    where
        I: IntoIterator<Item = T>,
        T: Into<std::ffi::OsString> + Clone,
    {
        use clap::Parser as _;
        #[derive(clap::Parser)]
        struct Wrapper {
            #[command(flatten)]
            args: VehicleSimArgs,
        }
        let all = std::iter::once(std::ffi::OsString::from("vehicle-sim"))
            .chain(args.into_iter().map(Into::into));
        Wrapper::try_parse_from(all).map(|w| w.args)
    }

    /// Every numeric option in range; errors name the option and the value.
    pub fn validate(&self) -> Result<()> {
        let positive = |name: &str, v: f64| -> Result<()> {
            if !(v.is_finite() && v > 0.0) {
                bail!("{name} = {v}: must be finite and > 0");
            }
            Ok(())
        };
        let non_negative = |name: &str, v: f64| -> Result<()> {
            if !(v.is_finite() && v >= 0.0) {
                bail!("{name} = {v}: must be finite and >= 0");
            }
            Ok(())
        };
        positive("--max-speed-mps", self.max_speed_mps)?;
        positive("--max-accel-mps2", self.max_accel_mps2)?;
        if !(30.0..=50.0).contains(&self.rate_hz) {
            bail!("--rate-hz = {}: must be within 30-50", self.rate_hz);
        }
        non_negative("--pilot-engage-after", self.pilot_engage_after)?;
        if !(0.0..=1.0).contains(&self.loss) {
            bail!("--loss = {}: must be within 0-1", self.loss);
        }
        non_negative("--latency-ms", self.latency_ms)?;
        if let Some(s) = self.exit_after {
            positive("--exit-after", s)?;
        }
        if self.start.0[2] < 0.0 {
            bail!(
                "--start altitude = {}: must be >= 0 (the ground)",
                self.start.0[2]
            );
        }
        let [lat, lon, _] = self.home.0;
        if !(-90.0..=90.0).contains(&lat) || !(-180.0..=180.0).contains(&lon) {
            bail!("--home = {lat},{lon}: latitude must be within ±90, longitude within ±180");
        }
        Ok(())
    }

    pub(crate) fn home(&self) -> Geodetic {
        let [latitude_deg, longitude_deg, altitude_m] = self.home.0;
        Geodetic {
            latitude_deg,
            longitude_deg,
            altitude_m,
        }
    }
}

/// `terrain-ipp vehicle-sim`: runs until SIGINT, SIGTERM or --exit-after; Ok on each of them.
pub fn run(args: &VehicleSimArgs) -> Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    let mut ids = Vec::new();
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        ids.push(signal_hook::flag::register(sig, Arc::clone(&stop))?);
    }
    let result = run_until(args, &stop);
    for id in ids {
        signal_hook::low_level::unregister(id);
    }
    let summary = result?;
    tracing::info!("vehicle-sim: {summary}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(extra: &[&str]) -> Result<VehicleSimArgs, String> {
        let mut a = vec!["--connect", "udpout:127.0.0.1:14540"];
        a.extend_from_slice(extra);
        let args = VehicleSimArgs::parse_from(a).map_err(|e| e.to_string())?;
        args.validate().map_err(|e| e.to_string())?;
        Ok(args)
    }

    #[test]
    fn defaults_are_the_documented_ones() {
        let a = parse(&[]).unwrap();
        assert_eq!(a.autopilot, AutopilotArg::Px4);
        assert_eq!(a.system_id, 1);
        assert_eq!(a.start, Triple([0.0, 0.0, 5.0]));
        assert_eq!(
            (a.max_speed_mps, a.max_accel_mps2, a.rate_hz),
            (8.0, 6.0, 40.0)
        );
        assert_eq!(a.pilot_engage, PilotEngage::After);
        assert_eq!(a.pilot_engage_after, 1.0);
        assert_eq!((a.loss, a.latency_ms), (0.0, 0.0));
        assert!(a.events.is_empty() && a.log.is_none() && a.exit_after.is_none());
        assert_eq!(a.home, Triple([47.3977, 8.5456, 488.0]));
    }

    #[test]
    fn every_option_parses() {
        let a = parse(&[
            "--autopilot",
            "ardupilot",
            "--system-id",
            "7",
            "--start",
            "-10,20.5,30",
            "--rate-hz",
            "50",
            "--pilot-engage",
            "never",
            "--loss",
            "0.1",
            "--latency-ms",
            "30",
            "--event",
            "5:mode-away:2",
            "--event",
            "8:drop:3",
            "--log",
            "/tmp/x.csv",
            "--home",
            "-33.9,151.2,10",
            "--exit-after",
            "4",
            "--seed",
            "3",
        ])
        .unwrap();
        assert_eq!(a.autopilot.autopilot(), Autopilot::ArduPilot);
        assert_eq!(a.start, Triple([-10.0, 20.5, 30.0]));
        assert_eq!(a.events.len(), 2);
        assert_eq!(a.events[1].kind, events::EventKind::Drop(3.0));
        assert_eq!(a.home.0[0], -33.9);
        assert_eq!(a.exit_after, Some(4.0));
    }

    #[test]
    fn bad_values_name_the_option_and_the_value() {
        for (extra, needle) in [
            (&["--rate-hz", "20"][..], "--rate-hz = 20"),
            (&["--loss", "1.5"], "--loss = 1.5"),
            (&["--latency-ms", "-3"], "--latency-ms = -3"),
            (&["--max-speed-mps", "0"], "--max-speed-mps = 0"),
            (&["--start", "1,2"], "expected 3"),
            (&["--start", "1,x,3"], "\"x\" is not a number"),
            (&["--start", "0,0,-1"], "--start altitude = -1"),
            (&["--home", "95,0,0"], "--home = 95,0"),
            (&["--event", "1:warp"], "unknown kind"),
            (&["--exit-after", "nan"], "--exit-after = NaN"),
        ] {
            let e = parse(extra).unwrap_err();
            assert!(e.contains(needle), "{extra:?}: {e}");
        }
        let e = VehicleSimArgs::parse_from(["--connect", "bogus:1"]).unwrap_err();
        assert!(e.to_string().contains("bogus:1"), "{e}");
    }
}
