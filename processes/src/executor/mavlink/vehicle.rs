//! What the autopilot says about the vehicle, read off the link: who it is, its mode, where it
//! is (stamped on our clock), and the counters of everything ignored on the way.

use super::super::Tally;
use std::collections::VecDeque;
use std::time::{Duration, Instant};
use terrain_config::MavlinkConfig;
use terrain_link::dialect::{MavCmd, MavModeFlag};
use terrain_link::{
    Autopilot, Geodetic, Link, LinkCounters, LinkUrl, MapFrame, Message, Received, enu_to_geodetic,
    geodetic_to_enu, messages,
};

/// Position reports kept for interpolation: a few seconds at 50 Hz.
const REPORTS_KEPT: usize = 256;

/// MAV_COMP_ID_AUTOPILOT1: the only component whose heartbeat is the autopilot's.
const AUTOPILOT_COMPONENT: u8 = 1;

/// The autopilot we fly with, once its heartbeat was heard.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Peer {
    pub system: u8,
    pub component: u8,
    pub autopilot: Autopilot,
}

pub(super) struct Vehicle {
    link: Link,
    target_system: u8,
    frame: MapFrame,
    map_origin: Option<Geodetic>,
    pub peer: Option<Peer>,
    last_heartbeat: Option<Instant>,
    pub custom_mode: u32,
    pub armed: bool,
    /// (UNIX seconds on our clock, map position), oldest first.
    reports: VecDeque<(f64, [f64; 3])>,
    /// Smallest (our receive time - autopilot boot time) seen: the autopilot's clock on ours.
    boot_offset_s: Option<f64>,
    last_boot_s: f64,
    /// The autopilot's local origin on the Earth (from HOME_POSITION), for a geodetic map.
    local_origin: Option<Geodetic>,
    pub attitude_rad: Option<[f32; 3]>,
    seen: LinkCounters,
    pub tally: Tally,
    boot: Instant,
}

fn unix_s() -> f64 {
    super::super::unix_ns() as f64 * 1e-9
}

fn finite3(v: [f32; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl Vehicle {
    pub fn open(config: &MavlinkConfig, tally: Tally) -> anyhow::Result<Self> {
        let url: LinkUrl = config
            .url
            .parse()
            .map_err(|e| anyhow::anyhow!("mavlink.url: {e}"))?;
        let link = Link::open(&url, config.system_id, config.component_id)?;
        tracing::info!("executor: MAVLink link open on {url}");
        Ok(Self {
            link,
            target_system: config.target_system,
            frame: MapFrame {
                offset_m: config.map_offset_m,
            },
            map_origin: config.geodetic_origin.map(|g| Geodetic {
                latitude_deg: g.latitude_deg,
                longitude_deg: g.longitude_deg,
                altitude_m: g.altitude_m,
            }),
            peer: None,
            last_heartbeat: None,
            custom_mode: 0,
            armed: false,
            reports: VecDeque::with_capacity(REPORTS_KEPT),
            boot_offset_s: None,
            last_boot_s: 0.0,
            local_origin: None,
            attitude_rad: None,
            seen: LinkCounters::default(),
            tally,
            boot: Instant::now(),
        })
    }

    /// Reads and handles frames until `deadline`.
    pub fn pump_until(&mut self, deadline: Instant) -> anyhow::Result<()> {
        loop {
            let now = Instant::now();
            if now >= deadline {
                break;
            }
            if let Some(r) = self.link.recv(deadline - now)? {
                self.handle(r);
            }
        }
        self.count_link();
        Ok(())
    }

    fn count_link(&mut self) {
        let c = self.link.counters();
        let (t, was) = (&mut self.tally, &self.seen);
        // The link's counters only grow; saturate anyway so no counter can ever panic.
        t.frames_received += c.frames.saturating_sub(was.frames);
        t.garbage_bytes += c.garbage_bytes.saturating_sub(was.garbage_bytes);
        t.crc_errors += c.crc_errors.saturating_sub(was.crc_errors);
        t.unknown_messages += c.unknown_messages.saturating_sub(was.unknown_messages);
        t.malformed += c.malformed.saturating_sub(was.malformed);
        self.seen = c;
    }

    fn is_autopilot(&self, r: &Received) -> bool {
        let h = &r.header;
        match self.peer {
            Some(p) => h.system_id == u32::from(p.system) && h.component_id == p.component,
            None => false,
        }
    }

    fn handle(&mut self, r: Received) {
        let h = r.header;
        if self.target_system != 0 && h.system_id != u32::from(self.target_system)
            || self
                .peer
                .is_some_and(|p| u32::from(p.system) != h.system_id)
        {
            self.tally.foreign += 1;
            return;
        }
        if let Message::HEARTBEAT(hb) = &r.message {
            let autopilot = Autopilot::from_heartbeat(hb.autopilot);
            let system = u8::try_from(h.system_id).ok();
            match (autopilot, system, h.component_id == AUTOPILOT_COMPONENT) {
                (Some(autopilot), Some(system), true) => {
                    let peer = Peer {
                        system,
                        component: h.component_id,
                        autopilot,
                    };
                    if self.peer.is_none() {
                        tracing::info!(
                            "executor: autopilot {autopilot:?} is system {}, component {}",
                            peer.system,
                            peer.component
                        );
                    }
                    self.peer = Some(peer);
                    self.last_heartbeat = Some(Instant::now());
                    self.tally.heartbeats += 1;
                    self.custom_mode = hb.custom_mode;
                    self.armed = hb
                        .base_mode
                        .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                }
                // A gimbal, a camera, a ground station: not the vehicle.
                _ => self.tally.foreign += 1,
            }
            return;
        }
        if !self.is_autopilot(&r) {
            self.tally.foreign += 1;
            return;
        }
        match &r.message {
            Message::LOCAL_POSITION_NED(p) if self.map_origin.is_none() => {
                if !finite3([p.x, p.y, p.z]) {
                    self.tally.non_finite += 1;
                    return;
                }
                let ned = [p.x as f64, p.y as f64, p.z as f64];
                self.report(p.time_boot_ms, self.frame.ned_to_map(ned));
            }
            Message::GLOBAL_POSITION_INT(g) if self.map_origin.is_some() => {
                let point = Geodetic {
                    latitude_deg: g.lat as f64 * 1e-7,
                    longitude_deg: g.lon as f64 * 1e-7,
                    altitude_m: g.alt as f64 * 1e-3,
                };
                if let Some(origin) = self.map_origin {
                    let enu = geodetic_to_enu(&origin, &point);
                    let o = self.frame.offset_m;
                    self.report(
                        g.time_boot_ms,
                        [enu[0] + o[0], enu[1] + o[1], enu[2] + o[2]],
                    );
                }
            }
            Message::HOME_POSITION(hp) => {
                let home = Geodetic {
                    latitude_deg: hp.latitude as f64 * 1e-7,
                    longitude_deg: hp.longitude as f64 * 1e-7,
                    altitude_m: hp.altitude as f64 * 1e-3,
                };
                if !finite3([hp.x, hp.y, hp.z]) {
                    self.tally.non_finite += 1;
                    return;
                }
                // Home sits at (x, y, z) NED in the local frame: step back to the local origin.
                let enu = [-(hp.y as f64), -(hp.x as f64), hp.z as f64];
                self.local_origin = Some(enu_to_geodetic(&home, enu));
            }
            Message::ATTITUDE(a) => {
                if finite3([a.roll, a.pitch, a.yaw]) {
                    self.attitude_rad = Some([a.roll, a.pitch, a.yaw]);
                } else {
                    self.tally.non_finite += 1;
                }
            }
            _ => {}
        }
    }

    fn report(&mut self, time_boot_ms: u32, map: [f64; 3]) {
        if !map.iter().all(|v| v.is_finite()) {
            self.tally.non_finite += 1;
            return;
        }
        let now = unix_s();
        let boot_s = time_boot_ms as f64 * 1e-3;
        if boot_s + 1.0 < self.last_boot_s {
            // The autopilot rebooted: its clock starts again.
            self.boot_offset_s = None;
            self.reports.clear();
        }
        self.last_boot_s = boot_s;
        let offset = now - boot_s;
        let best = self.boot_offset_s.map_or(offset, |o: f64| o.min(offset));
        self.boot_offset_s = Some(best);
        let t = boot_s + best;
        if self.reports.back().is_some_and(|&(last, _)| t <= last) {
            return;
        }
        if self.reports.len() == REPORTS_KEPT {
            self.reports.pop_front();
        }
        self.reports.push_back((t, map));
    }

    /// A heartbeat came within `timeout`.
    pub fn link_up(&self, timeout: Duration) -> bool {
        self.last_heartbeat.is_some_and(|t| t.elapsed() < timeout)
    }

    pub fn commanded(&self) -> bool {
        self.peer
            .is_some_and(|p| p.autopilot.is_commanded(self.custom_mode))
    }

    pub fn mode_name(&self) -> String {
        self.peer.map_or("unknown".into(), |p| {
            p.autopilot.mode_name(self.custom_mode)
        })
    }

    /// The newest reported position.
    pub fn latest(&self) -> Option<[f64; 3]> {
        self.reports.back().map(|&(_, p)| p)
    }

    /// The reported position at UNIX time `t`, interpolated between the reports around it;
    /// None until a report at or after `t` has arrived.
    pub fn position_at(&self, t: f64) -> Option<[f64; 3]> {
        let &(last, p_last) = self.reports.back()?;
        if t > last {
            return None;
        }
        let i = self.reports.partition_point(|&(ti, _)| ti < t);
        if i == 0 {
            return Some(self.reports[0].1);
        }
        let (t0, p0) = self.reports[i - 1];
        let (t1, p1) = self.reports[i];
        if t1 <= t0 {
            return Some(p_last);
        }
        let w = (t - t0) / (t1 - t0);
        Some(std::array::from_fn(|k| p0[k] + w * (p1[k] - p0[k])))
    }

    /// Map coordinates to the autopilot's local NED frame; None for a geodetic map before the
    /// vehicle's home is known.
    fn to_ned(&self, map: [f64; 3]) -> Option<[f64; 3]> {
        match (self.map_origin, self.local_origin) {
            (None, _) => Some(self.frame.map_to_ned(map)),
            (Some(origin), Some(local)) => {
                let o = self.frame.offset_m;
                let enu = [map[0] - o[0], map[1] - o[1], map[2] - o[2]];
                let p = enu_to_geodetic(&origin, enu);
                let l = geodetic_to_enu(&local, &p);
                Some([l[1], l[0], -l[2]])
            }
            (Some(_), None) => None,
        }
    }

    /// Streams one setpoint (map frame); false when it could not be expressed yet.
    pub fn setpoint(
        &mut self,
        position: [f64; 3],
        velocity: [f64; 3],
        acceleration: [f64; 3],
    ) -> anyhow::Result<bool> {
        let (Some(peer), Some(ned)) = (self.peer, self.to_ned(position)) else {
            return Ok(false);
        };
        let f = |v: [f64; 3]| v.map(|x| x as f32);
        let msg = messages::position_target(
            peer.system,
            peer.component,
            self.boot.elapsed().as_millis() as u32,
            f(ned),
            f(MapFrame::map_vector_to_ned(velocity)),
            f(MapFrame::map_vector_to_ned(acceleration)),
        );
        self.link.send(&msg)?;
        self.tally.setpoints_sent += 1;
        Ok(true)
    }

    pub fn heartbeat(&mut self) -> anyhow::Result<()> {
        self.link.send(&messages::onboard_heartbeat())?;
        Ok(())
    }

    fn command(&mut self, command: MavCmd, params: [f32; 7]) -> anyhow::Result<()> {
        if let Some(p) = self.peer {
            self.link.send(&messages::command_long(
                p.system,
                p.component,
                command,
                params,
            ))?;
        }
        Ok(())
    }

    /// take_control: arm, and switch to OFFBOARD / GUIDED (ArduPilot on the ground also takes
    /// off to `altitude_m` above its position).
    pub fn take_control(&mut self, on_ground: bool, climb_m: f64) -> anyhow::Result<()> {
        let Some(p) = self.peer else {
            return Ok(());
        };
        if !self.armed {
            self.command(
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            )?;
        }
        if !self.commanded() {
            let msg =
                p.autopilot
                    .set_mode_command(p.system, p.component, p.autopilot.commanded_mode());
            self.link.send(&msg)?;
        }
        if on_ground && self.armed && p.autopilot == Autopilot::ArduPilot {
            self.command(
                MavCmd::MAV_CMD_NAV_TAKEOFF,
                [0.0, 0.0, 0.0, f32::NAN, 0.0, 0.0, climb_m as f32],
            )?;
        }
        Ok(())
    }

    /// Fires the vehicle's camera, as configured.
    pub fn trigger_camera(&mut self, how: terrain_config::CameraTrigger) -> anyhow::Result<()> {
        use terrain_config::CameraTrigger;
        let (cmd, params) = match how {
            CameraTrigger::None => return Ok(()),
            CameraTrigger::Digicam => (
                MavCmd::MAV_CMD_DO_DIGICAM_CONTROL,
                [0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0],
            ),
            CameraTrigger::ImageCapture => (
                MavCmd::MAV_CMD_IMAGE_START_CAPTURE,
                [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
            ),
        };
        self.command(cmd, params)?;
        self.tally.camera_triggers += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use terrain_link::dialect::{
        HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, MavAutopilot, MavState, MavType,
    };
    use terrain_link::mavlink::MavHeader;
    use terrain_link::modes::px4_custom_mode;

    fn vehicle(target_system: u8) -> Vehicle {
        let config = MavlinkConfig {
            url: "udpin:127.0.0.1:0".into(),
            target_system,
            ..MavlinkConfig::default()
        };
        Vehicle::open(&config, Tally::default()).unwrap()
    }

    fn from(system: u32, component: u8, message: Message) -> Received {
        Received {
            header: MavHeader {
                system_id: system,
                component_id: component,
                sequence: 0,
            },
            message,
        }
    }

    fn heartbeat(autopilot: MavAutopilot, mavtype: MavType, custom_mode: u32) -> Message {
        Message::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode,
            mavtype,
            autopilot,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    fn position(ms: u32, ned: [f32; 3]) -> Message {
        Message::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: ms,
            x: ned[0],
            y: ned[1],
            z: ned[2],
            ..Default::default()
        })
    }

    const OFFBOARD: u32 = 6 << 16;

    /// A vehicle that has heard a PX4 (system 1) in OFFBOARD.
    fn px4_in_offboard() -> Vehicle {
        let mut v = vehicle(0);
        let px4 = heartbeat(
            MavAutopilot::MAV_AUTOPILOT_PX4,
            MavType::MAV_TYPE_QUADROTOR,
            OFFBOARD,
        );
        v.handle(from(1, 1, px4));
        v
    }

    #[test]
    fn only_the_autopilot_component_of_the_target_system_is_the_vehicle() {
        let mut v = vehicle(0);
        let gimbal = heartbeat(
            MavAutopilot::MAV_AUTOPILOT_INVALID,
            MavType::MAV_TYPE_GIMBAL,
            0,
        );
        v.handle(from(1, 154, gimbal));
        assert!(v.peer.is_none());
        assert_eq!(v.tally.foreign, 1);
        let px4 = heartbeat(
            MavAutopilot::MAV_AUTOPILOT_PX4,
            MavType::MAV_TYPE_QUADROTOR,
            OFFBOARD,
        );
        v.handle(from(1, 1, px4.clone()));
        assert_eq!(v.peer.unwrap().autopilot, Autopilot::Px4);
        assert!(v.commanded() && v.armed && v.link_up(Duration::from_secs(1)));
        // Another system's heartbeat and position change nothing.
        let hold = px4_custom_mode(4, 3);
        v.handle(from(
            2,
            1,
            heartbeat(
                MavAutopilot::MAV_AUTOPILOT_PX4,
                MavType::MAV_TYPE_QUADROTOR,
                hold,
            ),
        ));
        v.handle(from(2, 1, position(10, [5.0, 5.0, -5.0])));
        assert!(v.commanded());
        assert!(v.latest().is_none());
        assert_eq!(v.tally.foreign, 3);
        assert_eq!(v.tally.heartbeats, 1);
        // A configured target ignores the first autopilot heard if it is another one.
        let mut t = vehicle(7);
        t.handle(from(1, 1, px4));
        assert!(t.peer.is_none());
    }

    #[test]
    fn positions_become_map_coordinates_and_nan_is_counted_not_kept() {
        let mut v = px4_in_offboard();
        // Before the heartbeat nothing is the autopilot's; after it, NED (1, 2, -3) is map
        // (x = E = 2, y = N = 1, altitude = 3).
        v.handle(from(1, 1, position(100, [1.0, 2.0, -3.0])));
        assert_eq!(v.latest(), Some([2.0, 1.0, 3.0]));
        v.handle(from(1, 1, position(120, [f32::NAN, 2.0, -3.0])));
        assert_eq!(v.tally.non_finite, 1);
        assert_eq!(v.latest(), Some([2.0, 1.0, 3.0]));
    }

    #[test]
    fn a_position_between_reports_is_interpolated_and_a_later_one_waits() {
        let mut v = vehicle(0);
        v.reports.push_back((100.0, [0.0, 0.0, 4.0]));
        v.reports.push_back((100.1, [1.0, 0.0, 4.0]));
        v.reports.push_back((100.2, [1.0, 2.0, 4.0]));
        let p = v.position_at(100.05).unwrap();
        assert!((p[0] - 0.5).abs() < 1e-9 && p[1] == 0.0, "{p:?}");
        let q = v.position_at(100.15).unwrap();
        assert!((q[1] - 1.0).abs() < 1e-9, "{q:?}");
        assert_eq!(v.position_at(100.2), Some([1.0, 2.0, 4.0]));
        assert_eq!(v.position_at(100.21), None, "not covered by a report yet");
        assert_eq!(
            v.position_at(50.0),
            Some([0.0, 0.0, 4.0]),
            "older than kept"
        );
    }

    #[test]
    fn reports_are_stamped_with_the_least_delayed_clock_offset() {
        let mut v = px4_in_offboard();
        v.handle(from(1, 1, position(1_000, [0.0, 0.0, -4.0])));
        let first = v.reports[0].0;
        std::thread::sleep(Duration::from_millis(30));
        // Sent 10 ms after the first but received 30 ms later: a delayed report is stamped by
        // the autopilot's clock, not by when it arrived.
        v.handle(from(1, 1, position(1_010, [0.0, 1.0, -4.0])));
        let second = v.reports[1].0;
        assert!((second - first - 0.010).abs() < 1e-6, "{}", second - first);
        // An autopilot reboot (its clock going back) starts the history again.
        v.handle(from(1, 1, position(5, [0.0, 2.0, -4.0])));
        assert_eq!(v.reports.len(), 1);
    }
}
