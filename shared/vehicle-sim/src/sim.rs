//! The simulator's loop on the wall clock: physics at 100 Hz, reports at --rate-hz, heartbeats
//! at 1 Hz, the link read with short timeouts in between.

use crate::events::{Action, Schedule};
use crate::faults::{FaultCounters, Faults};
use crate::garbage::{self, GIMBAL_COMPONENT};
use crate::model::{Limits, PointMass, Target};
use crate::modes::{ModeLogic, Profile, Refusal};
use crate::truth::{Row, TruthLog};
use crate::{PilotEngage, VehicleSimArgs};
use anyhow::{Context, Result};
use std::fmt;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use terrain_link::dialect::{
    ATTITUDE_DATA, COMMAND_ACK_DATA, COMMAND_LONG_DATA, GLOBAL_POSITION_INT_DATA, HEARTBEAT_DATA,
    HOME_POSITION_DATA, LOCAL_POSITION_NED_DATA, MavCmd, MavFrame, MavModeFlag, MavResult,
    MavState, MavType, PositionTargetTypemask, SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use terrain_link::{
    Autopilot, Geodetic, Link, LinkCounters, MapFrame, Message, Received, enu_to_geodetic,
};

const PHYSICS_DT_S: f64 = 0.01;
const GLOBAL_PERIOD_S: f64 = 0.1;
const HEARTBEAT_PERIOD_S: f64 = 1.0;
/// The longest the loop waits on the link, so deadlines are met to a few milliseconds.
const MAX_WAIT_S: f64 = 0.005;
/// PX4's default takeoff altitude (m above home) when NAV_TAKEOFF gives none.
const PX4_DEFAULT_TAKEOFF_ALT_M: f64 = 2.5;
const GRAVITY_MPS2: f64 = 9.81;

/// What a run saw and did, for its last log line and for tests.
#[derive(Debug, Clone, Default)]
pub struct SimSummary {
    pub link: LinkCounters,
    /// Setpoints used, and those ignored: not finite, unsupported (frame or type mask), or for
    /// another system.
    pub setpoints: u64,
    pub bad_setpoints: u64,
    pub unsupported_setpoints: u64,
    pub other_target: u64,
    pub commands: u64,
    pub captures: u64,
    pub mode_changes: u64,
    pub truth_rows: u64,
    pub send_errors: u64,
    pub recv_errors: u64,
    pub outgoing: FaultCounters,
    pub incoming: FaultCounters,
    /// Seconds after start of the first engagement (None: never engaged).
    pub engaged_at_s: Option<f64>,
    pub final_mode: String,
}

impl fmt::Display for SimSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} setpoints ({} not finite, {} unsupported, {} for another system), {} commands, \
             {} captures, {} mode changes, final mode {}; link: {} frames in, {} garbage bytes, \
             {} CRC errors, {} unknown; faults: {} lost, {} dropped",
            self.setpoints,
            self.bad_setpoints,
            self.unsupported_setpoints,
            self.other_target,
            self.commands,
            self.captures,
            self.mode_changes,
            self.final_mode,
            self.link.frames,
            self.link.garbage_bytes,
            self.link.crc_errors,
            self.link.unknown_messages,
            self.outgoing.lost + self.incoming.lost,
            self.outgoing.dropped + self.incoming.dropped,
        )
    }
}

/// What goes out through the fault layer.
enum Out {
    Message(Box<Message>),
    Raw(Vec<u8>),
}

struct Sim<'a> {
    args: &'a VehicleSimArgs,
    autopilot: Autopilot,
    link: Link,
    logic: ModeLogic,
    mass: PointMass,
    out: Faults<Out>,
    incoming: Faults<Received>,
    log: Option<TruthLog>,
    schedule: Schedule,
    home: Geodetic,
    t0: Instant,
    t0_unix_ns: u128,
    gimbal_seq: u8,
    garbage_bursts: u64,
    last_mode: u32,
    peer_heard: bool,
    summary: SimSummary,
}

/// Runs the simulator until `stop` is set or --exit-after passes.
pub fn run_until(args: &VehicleSimArgs, stop: &AtomicBool) -> Result<SimSummary> {
    args.validate()?;
    let autopilot = args.autopilot.autopilot();
    let link = Link::open(&args.connect, args.system_id, 1)?;
    let log = args
        .log
        .as_deref()
        .map(TruthLog::create)
        .transpose()
        .context("--log")?;
    let [x, y, alt] = args.start.0;
    let start_ned = MapFrame { offset_m: [0.0; 3] }.map_to_ned([x, y, alt]);
    let profile = Profile {
        commanded: autopilot.commanded_mode(),
        hold: autopilot.hold_mode(),
        needs_stream: autopilot == Autopilot::Px4,
        takeoff_in_commanded: autopilot == Autopilot::ArduPilot,
    };
    let engage = match args.pilot_engage {
        PilotEngage::After => Some(args.pilot_engage_after),
        PilotEngage::Never => None,
    };
    let latency_s = args.latency_ms / 1000.0;
    let logic = ModeLogic::new(profile, start_ned, engage);
    let mut sim = Sim {
        args,
        autopilot,
        link,
        last_mode: logic.mode(),
        logic,
        mass: PointMass::new(
            start_ned,
            Limits {
                max_speed_mps: args.max_speed_mps,
                max_accel_mps2: args.max_accel_mps2,
            },
        ),
        out: Faults::new(args.loss, latency_s, args.seed),
        incoming: Faults::new(args.loss, latency_s, args.seed.wrapping_add(1)),
        log,
        schedule: Schedule::new(&args.events),
        home: args.home(),
        t0: Instant::now(),
        t0_unix_ns: SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos()),
        gimbal_seq: 0,
        garbage_bursts: 0,
        peer_heard: false,
        summary: SimSummary::default(),
    };
    tracing::info!(
        "vehicle-sim: {:?} system {} on {}, at {:?} in {}",
        autopilot,
        args.system_id,
        args.connect,
        args.start.0,
        autopilot.mode_name(sim.logic.mode())
    );
    sim.run(stop)?;
    Ok(sim.finish())
}

impl Sim<'_> {
    fn now(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    fn run(&mut self, stop: &AtomicBool) -> Result<()> {
        let report_period = 1.0 / self.args.rate_hz;
        let mut steps: u64 = 0;
        let (mut next_report, mut next_global, mut next_heartbeat) = (0.0, 0.0, 0.0);
        loop {
            let now = self.now();
            if stop.load(Ordering::Relaxed) || self.args.exit_after.is_some_and(|s| now >= s) {
                return Ok(());
            }
            while let Some(r) = self.incoming.take_due(now) {
                self.handle(now, r);
            }
            // Catch up on physics, a bounded number of steps per pass to stay responsive.
            let mut budget = 50;
            while (steps as f64 + 1.0) * PHYSICS_DT_S <= now && budget > 0 {
                self.step(steps as f64 * PHYSICS_DT_S)?;
                steps += 1;
                budget -= 1;
            }
            if now >= next_heartbeat {
                self.send_heartbeats(now);
                next_heartbeat = advance(next_heartbeat, HEARTBEAT_PERIOD_S, now);
            }
            if now >= next_report {
                self.send_position(now);
                next_report = advance(next_report, report_period, now);
            }
            if now >= next_global {
                self.send_global(now);
                next_global = advance(next_global, GLOBAL_PERIOD_S, now);
            }
            while let Some(o) = self.out.take_due(now) {
                self.transmit(o);
            }
            let mut until = (steps as f64 + 1.0) * PHYSICS_DT_S;
            for t in [
                Some(next_report),
                self.out.next_due(),
                self.incoming.next_due(),
            ]
            .into_iter()
            .flatten()
            {
                until = until.min(t);
            }
            let wait = (until - self.now()).clamp(0.0, MAX_WAIT_S);
            match self.link.recv(Duration::from_secs_f64(wait)) {
                Ok(Some(r)) => self.incoming.offer(self.now(), r),
                Ok(None) => {}
                Err(e) => {
                    self.summary.recv_errors += 1;
                    if self.summary.recv_errors == 1 {
                        tracing::warn!("vehicle-sim: receive: {e} (counting further errors)");
                    }
                    std::thread::sleep(Duration::from_secs_f64(MAX_WAIT_S));
                }
            }
        }
    }

    /// One physics step from `t` to `t + dt`: mode logic, the event script, the point mass and
    /// the truth row of the state at `t + dt`.
    fn step(&mut self, t: f64) -> Result<()> {
        self.logic.tick(t, &self.mass);
        if let Some(engaged) = self.logic.engaged_at() {
            for action in self.schedule.due(t - engaged) {
                self.act(t, action);
            }
        }
        self.note_mode(t);
        let target = self.logic.target(t);
        self.mass.step(target.as_ref(), PHYSICS_DT_S);
        let t1 = t + PHYSICS_DT_S;
        if let Some(log) = &mut self.log {
            let mode = self.autopilot.mode_name(self.logic.mode());
            log.write(&Row {
                unix_ns: self.t0_unix_ns + (t1 * 1e9) as u128,
                time_boot_ms: (t1 * 1000.0).round() as u32,
                pos_map: MapFrame { offset_m: [0.0; 3] }.ned_to_map(self.mass.pos_ned),
                vel_map: MapFrame::ned_vector_to_map(self.mass.vel_ned),
                mode: &mode,
                armed: self.logic.armed(),
                setpoints: self.summary.setpoints,
            })?;
            self.summary.truth_rows += 1;
        }
        Ok(())
    }

    fn act(&mut self, t: f64, action: Action) {
        let now = self.now();
        match action {
            Action::PilotSwitch(commanded) => {
                tracing::info!(
                    "vehicle-sim: event: the pilot switches to {}",
                    if commanded {
                        "the commanded mode"
                    } else {
                        "hold"
                    }
                );
                self.logic.pilot_switch(t, commanded, &self.mass);
            }
            Action::DropFor(d) => {
                tracing::info!("vehicle-sim: event: the link goes silent for {d} s");
                self.out.silence(now, d);
                self.incoming.silence(now, d);
            }
            Action::Garbage => {
                tracing::info!("vehicle-sim: event: garbage on the link");
                let burst = garbage::burst(
                    self.args.system_id,
                    &self.heartbeat(),
                    self.autopilot.hold_mode(),
                    self.args.seed.wrapping_add(self.garbage_bursts),
                );
                self.garbage_bursts += 1;
                for raw in burst.raw {
                    self.out.offer(now, Out::Raw(raw));
                }
                for m in burst.messages {
                    self.out.offer(now, Out::Message(Box::new(m)));
                }
            }
        }
    }

    fn note_mode(&mut self, t: f64) {
        let mode = self.logic.mode();
        if mode != self.last_mode {
            tracing::info!(
                "vehicle-sim: t = {t:.2} s: mode {} -> {}",
                self.autopilot.mode_name(self.last_mode),
                self.autopilot.mode_name(mode)
            );
            self.last_mode = mode;
            self.summary.mode_changes += 1;
            // Autopilots beat at 1 Hz; one heartbeat at once lets the companion see the change
            // when it happens, so a test measures the executor, not the heartbeat period.
            self.offer(self.heartbeat());
        }
    }

    fn handle(&mut self, now: f64, r: Received) {
        let sysid = self.args.system_id;
        match r.message {
            Message::SET_POSITION_TARGET_LOCAL_NED(sp) => {
                if sp.target_system != 0 && sp.target_system != sysid {
                    self.summary.other_target += 1;
                } else {
                    self.setpoint(now, &sp);
                }
            }
            Message::COMMAND_LONG(c) => {
                let for_us = (c.target_system == 0 || c.target_system == sysid)
                    && (c.target_component == 0 || c.target_component == 1);
                if !for_us {
                    self.summary.other_target += 1;
                    return;
                }
                self.summary.commands += 1;
                let result = self.command(now, &c);
                tracing::info!(
                    "vehicle-sim: {:?} ({}, {}, {}) -> {result:?}",
                    c.command,
                    c.param1,
                    c.param2,
                    c.param7
                );
                self.offer(Message::COMMAND_ACK(COMMAND_ACK_DATA {
                    command: c.command,
                    result,
                }));
                self.note_mode(now);
            }
            Message::HEARTBEAT(_) if !self.peer_heard => {
                self.peer_heard = true;
                tracing::info!(
                    "vehicle-sim: ground side heard (system {}, component {})",
                    r.header.system_id,
                    r.header.component_id
                );
            }
            _ => {}
        }
    }

    fn setpoint(&mut self, now: f64, sp: &SET_POSITION_TARGET_LOCAL_NED_DATA) {
        use PositionTargetTypemask as M;
        let mask = sp.type_mask;
        let position_ignored = mask.intersects(
            M::POSITION_TARGET_TYPEMASK_X_IGNORE
                | M::POSITION_TARGET_TYPEMASK_Y_IGNORE
                | M::POSITION_TARGET_TYPEMASK_Z_IGNORE,
        );
        if sp.coordinate_frame != MavFrame::MAV_FRAME_LOCAL_NED || position_ignored {
            self.summary.unsupported_setpoints += 1;
            return;
        }
        let used = |bit: M, v: f32| {
            if mask.contains(bit) {
                0.0
            } else {
                f64::from(v)
            }
        };
        let target = Target {
            pos_ned: [sp.x, sp.y, sp.z].map(f64::from),
            vel_ned: [
                used(M::POSITION_TARGET_TYPEMASK_VX_IGNORE, sp.vx),
                used(M::POSITION_TARGET_TYPEMASK_VY_IGNORE, sp.vy),
                used(M::POSITION_TARGET_TYPEMASK_VZ_IGNORE, sp.vz),
            ],
            acc_ned: [
                used(M::POSITION_TARGET_TYPEMASK_AX_IGNORE, sp.afx),
                used(M::POSITION_TARGET_TYPEMASK_AY_IGNORE, sp.afy),
                used(M::POSITION_TARGET_TYPEMASK_AZ_IGNORE, sp.afz),
            ],
        };
        if self.logic.on_setpoint(now, target) {
            self.summary.setpoints += 1;
        } else {
            self.summary.bad_setpoints += 1;
        }
    }

    fn command(&mut self, now: f64, c: &COMMAND_LONG_DATA) -> MavResult {
        let outcome = match c.command {
            MavCmd::MAV_CMD_DO_SET_MODE => {
                match self
                    .autopilot
                    .custom_mode_from_command(c.param1, c.param2, c.param3)
                {
                    Some(mode) => self.logic.set_mode(now, mode, &self.mass),
                    None => Err(Refusal::Denied),
                }
            }
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                if c.param1 == 1.0 || c.param1 == 0.0 {
                    self.logic.arm(c.param1 == 1.0, c.param2, &self.mass)
                } else {
                    Err(Refusal::Denied)
                }
            }
            MavCmd::MAV_CMD_NAV_TAKEOFF => {
                // PX4 reads param7 as AMSL, ArduPilot as above home.
                let alt = match self.autopilot {
                    Autopilot::Px4 if c.param7.is_finite() => {
                        f64::from(c.param7) - self.home.altitude_m
                    }
                    Autopilot::Px4 => PX4_DEFAULT_TAKEOFF_ALT_M,
                    Autopilot::ArduPilot => f64::from(c.param7),
                };
                self.logic.takeoff(now, alt, &self.mass)
            }
            MavCmd::MAV_CMD_DO_DIGICAM_CONTROL | MavCmd::MAV_CMD_IMAGE_START_CAPTURE => {
                self.summary.captures += 1;
                Ok(())
            }
            _ => return MavResult::MAV_RESULT_UNSUPPORTED,
        };
        match outcome {
            Ok(()) => MavResult::MAV_RESULT_ACCEPTED,
            Err(Refusal::TemporarilyRejected) => MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
            Err(Refusal::Denied) => MavResult::MAV_RESULT_DENIED,
        }
    }

    fn heartbeat(&self) -> Message {
        let mut base_mode = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED
            | MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED;
        if self.logic.armed() {
            base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        Message::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: self.logic.mode(),
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: self.autopilot.heartbeat_autopilot(),
            base_mode,
            system_status: if self.logic.armed() {
                MavState::MAV_STATE_ACTIVE
            } else {
                MavState::MAV_STATE_STANDBY
            },
            mavlink_version: 3,
        })
    }

    fn send_heartbeats(&mut self, now: f64) {
        self.offer(self.heartbeat());
        let gimbal = garbage::frame(
            self.args.system_id,
            GIMBAL_COMPONENT,
            self.gimbal_seq,
            &garbage::component_heartbeat(MavType::MAV_TYPE_GIMBAL, 0),
        );
        self.gimbal_seq = self.gimbal_seq.wrapping_add(1);
        self.out.offer(now, Out::Raw(gimbal));
        let [lat, lon, alt] = geo_int(&self.home);
        self.offer(Message::HOME_POSITION(HOME_POSITION_DATA {
            latitude: lat,
            longitude: lon,
            altitude: alt,
            x: 0.0,
            y: 0.0,
            z: 0.0,
            q: [1.0, 0.0, 0.0, 0.0],
            approach_x: 0.0,
            approach_y: 0.0,
            approach_z: 0.0,
        }));
    }

    fn send_position(&mut self, now: f64) {
        let time_boot_ms = boot_ms(now);
        let [x, y, z] = self.mass.pos_ned.map(|v| v as f32);
        let [vx, vy, vz] = self.mass.vel_ned.map(|v| v as f32);
        self.offer(Message::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms,
            x,
            y,
            z,
            vx,
            vy,
            vz,
        }));
        // A multicopter tilts its thrust along its acceleration; heading stays north.
        let [an, ae, _] = self.mass.acc_ned;
        self.offer(Message::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms,
            roll: (ae / GRAVITY_MPS2).atan() as f32,
            pitch: (-an / GRAVITY_MPS2).atan() as f32,
            yaw: 0.0,
            rollspeed: 0.0,
            pitchspeed: 0.0,
            yawspeed: 0.0,
        }));
    }

    fn send_global(&mut self, now: f64) {
        let [n, e, d] = self.mass.pos_ned;
        let here = enu_to_geodetic(&self.home, [e, n, -d]);
        let [lat, lon, alt] = geo_int(&here);
        let cm_s = |v: f64| (v * 100.0).round().clamp(i16::MIN.into(), i16::MAX.into()) as i16;
        let [vn, ve, vd] = self.mass.vel_ned;
        self.offer(Message::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
            time_boot_ms: boot_ms(now),
            lat,
            lon,
            alt,
            relative_alt: (-d * 1000.0).round() as i32,
            vx: cm_s(vn),
            vy: cm_s(ve),
            vz: cm_s(vd),
            hdg: u16::MAX,
        }));
    }

    fn offer(&mut self, m: Message) {
        let now = self.now();
        self.out.offer(now, Out::Message(Box::new(m)));
    }

    fn transmit(&mut self, o: Out) {
        let result = match &o {
            Out::Message(m) => self.link.send(m),
            Out::Raw(bytes) => self.link.send_raw(bytes),
        };
        if let Err(e) = result {
            self.summary.send_errors += 1;
            if self.summary.send_errors == 1 {
                tracing::warn!("vehicle-sim: send: {e} (counting further errors)");
            }
        }
    }

    fn finish(mut self) -> SimSummary {
        self.summary.link = self.link.counters();
        self.summary.outgoing = self.out.counters();
        self.summary.incoming = self.incoming.counters();
        self.summary.engaged_at_s = self.logic.engaged_at();
        self.summary.final_mode = self.autopilot.mode_name(self.logic.mode());
        self.summary
    }
}

/// The next deadline of a periodic task after `now`, skipping periods missed while late.
fn advance(deadline: f64, period: f64, now: f64) -> f64 {
    let next = deadline + period;
    if next <= now { now + period } else { next }
}

fn boot_ms(now: f64) -> u32 {
    (now * 1000.0) as u32
}

/// (lat degE7, lon degE7, alt mm): the integer fields of GLOBAL_POSITION_INT and HOME_POSITION.
fn geo_int(g: &Geodetic) -> [i32; 3] {
    [
        (g.latitude_deg * 1e7).round() as i32,
        (g.longitude_deg * 1e7).round() as i32,
        (g.altitude_m * 1000.0).round() as i32,
    ]
}
