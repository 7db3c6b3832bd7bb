//! The autopilot's mode logic as a pure state machine over simulated time (seconds).
//!
//! PX4: OFFBOARD is entered only while setpoints are live (one within the last 0.5 s) and is
//! left for AUTO.LOITER when none came for 0.5 s. ArduPilot: GUIDED flies the latest setpoint
//! and holds it when none arrive. Any other mode holds where the vehicle comes to rest.

use crate::model::{PointMass, Target};

/// A setpoint older than this is no longer "live": PX4 leaves OFFBOARD, and neither autopilot
/// propagates it along its velocity any more.
pub const SETPOINT_LIVE_S: f64 = 0.5;

/// What makes an autopilot's mode logic differ.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Profile {
    /// custom_mode of OFFBOARD (PX4) or GUIDED (ArduPilot).
    pub commanded: u32,
    /// custom_mode of AUTO.LOITER (PX4) or LOITER (ArduPilot).
    pub hold: u32,
    /// PX4: the commanded mode needs a live setpoint stream to be entered and to stay in.
    pub needs_stream: bool,
    /// ArduPilot: NAV_TAKEOFF only in the commanded mode (GUIDED); PX4 takes off in AUTO.
    pub takeoff_in_commanded: bool,
}

/// Why a command was refused (sent back as COMMAND_ACK's result).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// Could work later (PX4 OFFBOARD without a setpoint stream, takeoff while disarmed).
    TemporarilyRejected,
    /// Will not work in this state (disarm in the air).
    Denied,
}

/// Below this altitude (m above the local origin) the vehicle is on the ground.
pub const GROUND_ALT_M: f64 = 0.1;

/// The magic param2 of COMPONENT_ARM_DISARM that forces a disarm in the air.
pub const FORCE_DISARM: f32 = 21196.0;

#[derive(Debug, Clone)]
pub struct ModeLogic {
    profile: Profile,
    mode: u32,
    armed: bool,
    /// Arrival time and value of the newest finite setpoint.
    setpoint: Option<(f64, Target)>,
    first_setpoint_at: Option<f64>,
    /// The simulated pilot engages this long after the first setpoint (None: never).
    engage_after_s: Option<f64>,
    /// The pilot wants the commanded mode and retries until the autopilot accepts it.
    pilot_wants_commanded: bool,
    engaged_at: Option<f64>,
    /// Entry time of the current stay in the commanded mode: older setpoints do not count.
    commanded_since: f64,
    /// Where the vehicle holds outside the commanded mode (and in it before a setpoint).
    hold_target: Target,
}

impl ModeLogic {
    /// Starts in the hold mode at `start_ned`: armed and flying when above the ground,
    /// disarmed on it.
    pub fn new(profile: Profile, start_ned: [f64; 3], engage_after_s: Option<f64>) -> Self {
        Self {
            profile,
            mode: profile.hold,
            armed: -start_ned[2] > GROUND_ALT_M,
            setpoint: None,
            first_setpoint_at: None,
            engage_after_s,
            pilot_wants_commanded: false,
            engaged_at: None,
            commanded_since: 0.0,
            hold_target: Target::hold(start_ned),
        }
    }

    pub fn mode(&self) -> u32 {
        self.mode
    }

    pub fn armed(&self) -> bool {
        self.armed
    }

    pub fn in_commanded(&self) -> bool {
        self.mode == self.profile.commanded
    }

    /// When the vehicle first entered the commanded mode (the clock of `--event`).
    pub fn engaged_at(&self) -> Option<f64> {
        self.engaged_at
    }

    fn stream_live(&self, now: f64) -> bool {
        self.setpoint
            .is_some_and(|(t, _)| now - t <= SETPOINT_LIVE_S)
    }

    /// A SET_POSITION_TARGET_LOCAL_NED arrived. False (ignored) when a field is not finite.
    pub fn on_setpoint(&mut self, now: f64, target: Target) -> bool {
        if !target.is_finite() {
            return false;
        }
        self.setpoint = Some((now, target));
        self.first_setpoint_at.get_or_insert(now);
        true
    }

    fn enter(&mut self, now: f64, mode: u32, vehicle: &PointMass) {
        if mode == self.mode {
            return;
        }
        self.mode = mode;
        if mode == self.profile.commanded {
            self.commanded_since = now;
            self.engaged_at.get_or_insert(now);
        }
        self.hold_target = Target::hold(vehicle.stopping_point());
    }

    fn try_commanded(&mut self, now: f64, vehicle: &PointMass) -> Result<(), Refusal> {
        if self.profile.needs_stream && !self.stream_live(now) {
            return Err(Refusal::TemporarilyRejected);
        }
        self.enter(now, self.profile.commanded, vehicle);
        Ok(())
    }

    /// MAV_CMD_DO_SET_MODE (from a ground station or the executor's take_control).
    pub fn set_mode(&mut self, now: f64, mode: u32, vehicle: &PointMass) -> Result<(), Refusal> {
        if mode == self.profile.commanded {
            self.try_commanded(now, vehicle)
        } else {
            self.enter(now, mode, vehicle);
            Ok(())
        }
    }

    /// The pilot flips the mode switch: to the hold mode at once, or (again) to the commanded
    /// mode, which PX4 may refuse; the pilot then keeps trying at every tick.
    pub fn pilot_switch(&mut self, now: f64, commanded: bool, vehicle: &PointMass) {
        self.pilot_wants_commanded = commanded;
        if !commanded {
            self.enter(now, self.profile.hold, vehicle);
        }
    }

    /// MAV_CMD_COMPONENT_ARM_DISARM. Disarming in the air needs the force code.
    pub fn arm(&mut self, arm: bool, force_code: f32, vehicle: &PointMass) -> Result<(), Refusal> {
        let airborne = -vehicle.pos_ned[2] > GROUND_ALT_M;
        if !arm && airborne && force_code != FORCE_DISARM {
            return Err(Refusal::Denied);
        }
        if arm && !self.armed {
            self.hold_target = Target::hold(vehicle.pos_ned);
        }
        self.armed = arm;
        Ok(())
    }

    /// MAV_CMD_NAV_TAKEOFF to `altitude_m` above the local origin. Accepted without effect
    /// when already flying.
    pub fn takeoff(
        &mut self,
        now: f64,
        altitude_m: f64,
        vehicle: &PointMass,
    ) -> Result<(), Refusal> {
        if -vehicle.pos_ned[2] > GROUND_ALT_M {
            return Ok(());
        }
        if !self.armed || !altitude_m.is_finite() || altitude_m <= GROUND_ALT_M {
            return Err(Refusal::TemporarilyRejected);
        }
        if self.profile.takeoff_in_commanded && !self.in_commanded() {
            return Err(Refusal::TemporarilyRejected);
        }
        if !self.profile.takeoff_in_commanded {
            self.enter(now, self.profile.hold, vehicle);
        }
        let p = vehicle.pos_ned;
        self.hold_target = Target::hold([p[0], p[1], -altitude_m]);
        // The climb is the target now, not a setpoint that came before it.
        self.setpoint = None;
        Ok(())
    }

    /// Advances the logic to `now`: the pilot's engagement and the PX4 stream failsafe.
    pub fn tick(&mut self, now: f64, vehicle: &PointMass) {
        if let (Some(after), Some(first), None) =
            (self.engage_after_s, self.first_setpoint_at, self.engaged_at)
            && now - first >= after
        {
            self.pilot_wants_commanded = true;
        }
        if self.pilot_wants_commanded
            && (self.in_commanded() || self.try_commanded(now, vehicle).is_ok())
        {
            self.pilot_wants_commanded = false;
        }
        if self.profile.needs_stream && self.in_commanded() && !self.stream_live(now) {
            self.enter(now, self.profile.hold, vehicle);
        }
    }

    /// What the position controller flies now; None while disarmed.
    pub fn target(&self, now: f64) -> Option<Target> {
        if !self.armed {
            return None;
        }
        if self.in_commanded()
            && let Some((t, sp)) = self.setpoint
            && t >= self.commanded_since - SETPOINT_LIVE_S
        {
            let age = now - t;
            return Some(if age <= SETPOINT_LIVE_S {
                sp.propagated(age.max(0.0))
            } else {
                Target::hold(sp.pos_ned)
            });
        }
        Some(self.hold_target)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Limits;

    const PX4: Profile = Profile {
        commanded: 6 << 16,
        hold: (4 << 16) | (3 << 24),
        needs_stream: true,
        takeoff_in_commanded: false,
    };
    const APM: Profile = Profile {
        commanded: 4,
        hold: 5,
        needs_stream: false,
        takeoff_in_commanded: true,
    };

    fn vehicle(alt: f64) -> PointMass {
        PointMass::new(
            [0.0, 0.0, -alt],
            Limits {
                max_speed_mps: 8.0,
                max_accel_mps2: 6.0,
            },
        )
    }

    fn sp(n: f64) -> Target {
        Target {
            pos_ned: [n, 0.0, -5.0],
            vel_ned: [1.0, 0.0, 0.0],
            acc_ned: [0.0; 3],
        }
    }

    /// Streams setpoints at 20 Hz over [from, to), ticking at 100 Hz.
    fn stream(m: &mut ModeLogic, v: &PointMass, from: f64, to: f64) {
        let mut t = from;
        let mut k = 0;
        while t < to {
            if k % 5 == 0 {
                assert!(m.on_setpoint(t, sp(t)));
            }
            m.tick(t, v);
            k += 1;
            t = from + k as f64 * 0.01;
        }
    }

    #[test]
    fn px4_starts_in_hold_armed_in_the_air_and_engages_after_the_delay() {
        let v = vehicle(5.0);
        let mut m = ModeLogic::new(PX4, v.pos_ned, Some(1.0));
        assert_eq!(m.mode(), PX4.hold);
        assert!(m.armed());
        stream(&mut m, &v, 0.0, 0.95);
        assert_eq!(m.mode(), PX4.hold, "engaged too early");
        stream(&mut m, &v, 0.95, 1.2);
        assert!(m.in_commanded());
        assert_eq!(m.engaged_at(), Some(1.0));
        // The live setpoint is flown, propagated along its velocity.
        let t = m.target(1.22).unwrap();
        assert!((t.pos_ned[0] - 1.22).abs() < 1e-9, "{t:?}");
    }

    #[test]
    fn px4_refuses_offboard_without_a_stream_and_the_pilot_retries() {
        let v = vehicle(5.0);
        let mut m = ModeLogic::new(PX4, v.pos_ned, Some(0.5));
        assert_eq!(
            m.set_mode(0.0, PX4.commanded, &v),
            Err(Refusal::TemporarilyRejected)
        );
        m.on_setpoint(0.0, sp(0.0));
        // The pilot's switch at 0.5 s is first tried at 0.6 s: the stream died at 0.5 s.
        m.tick(0.6, &v);
        assert_eq!(m.mode(), PX4.hold, "entered OFFBOARD on a dead stream");
        // The pilot keeps the switch there: the next live setpoint lets it in.
        m.on_setpoint(2.0, sp(2.0));
        m.tick(2.0, &v);
        assert!(m.in_commanded());
        assert_eq!(m.set_mode(2.1, PX4.commanded, &v), Ok(()));
    }

    #[test]
    fn px4_falls_to_loiter_half_a_second_after_the_stream_stops() {
        let mut v = vehicle(5.0);
        let mut m = ModeLogic::new(PX4, v.pos_ned, Some(0.0));
        stream(&mut m, &v, 0.0, 2.0);
        assert!(m.in_commanded());
        let last = 1.95;
        v.vel_ned = [2.0, 0.0, 0.0];
        m.tick(last + 0.49, &v);
        assert!(m.in_commanded());
        m.tick(last + 0.51, &v);
        assert_eq!(m.mode(), PX4.hold);
        // Hold where the vehicle comes to rest, not at the stale setpoint.
        let hold = m.target(3.0).unwrap();
        assert_eq!(hold.pos_ned, v.stopping_point());
        assert_eq!(hold.vel_ned, [0.0; 3]);
        // A new stream does not re-enter by itself once the pilot's engagement is spent.
        stream(&mut m, &v, 3.0, 4.0);
        assert_eq!(m.mode(), PX4.hold);
    }

    #[test]
    fn ardupilot_guided_holds_the_last_setpoint_and_needs_no_stream() {
        let v = vehicle(5.0);
        let mut m = ModeLogic::new(APM, v.pos_ned, None);
        // GUIDED is accepted over no stream; before a setpoint it holds where it is.
        assert_eq!(m.set_mode(0.0, APM.commanded, &v), Ok(()));
        assert!(m.in_commanded());
        assert_eq!(m.target(0.1).unwrap().pos_ned, v.pos_ned);
        m.on_setpoint(1.0, sp(7.0));
        m.tick(1.0, &v);
        assert!((m.target(1.2).unwrap().pos_ned[0] - 7.2).abs() < 1e-9);
        // Long after the last setpoint: still GUIDED, holding the setpoint's position.
        m.tick(10.0, &v);
        assert!(m.in_commanded());
        let t = m.target(10.0).unwrap();
        assert_eq!(t.pos_ned, [7.0, 0.0, -5.0]);
        assert_eq!(t.vel_ned, [0.0; 3]);
    }

    #[test]
    fn pilot_mode_away_holds_and_switching_back_resumes_the_stream() {
        let v = vehicle(5.0);
        let mut m = ModeLogic::new(PX4, v.pos_ned, Some(0.0));
        stream(&mut m, &v, 0.0, 1.0);
        assert!(m.in_commanded());
        m.pilot_switch(1.0, false, &v);
        stream(&mut m, &v, 1.0, 2.0);
        assert_eq!(m.mode(), PX4.hold, "setpoints must not override the pilot");
        assert_eq!(m.target(1.5).unwrap().vel_ned, [0.0; 3]);
        m.pilot_switch(2.0, true, &v);
        stream(&mut m, &v, 2.0, 2.1);
        assert!(m.in_commanded());
        assert_eq!(
            m.engaged_at(),
            Some(0.0),
            "the first engagement stays the clock"
        );
    }

    #[test]
    fn non_finite_setpoints_are_ignored() {
        let v = vehicle(5.0);
        let mut m = ModeLogic::new(PX4, v.pos_ned, Some(0.0));
        let mut bad = sp(1.0);
        bad.vel_ned[2] = f64::NAN;
        assert!(!m.on_setpoint(0.0, bad));
        m.tick(0.0, &v);
        assert_eq!(m.mode(), PX4.hold, "a NaN setpoint started the stream");
    }

    #[test]
    fn disarm_in_the_air_needs_force_and_a_disarmed_vehicle_has_no_target() {
        let v = vehicle(5.0);
        let mut m = ModeLogic::new(APM, v.pos_ned, None);
        assert_eq!(m.arm(false, 0.0, &v), Err(Refusal::Denied));
        assert!(m.armed());
        assert_eq!(m.arm(false, FORCE_DISARM, &v), Ok(()));
        assert!(m.target(0.0).is_none());
    }

    #[test]
    fn ardupilot_takes_off_in_guided_only_when_armed() {
        let v = vehicle(0.0);
        let mut m = ModeLogic::new(APM, v.pos_ned, None);
        assert!(!m.armed(), "on the ground the vehicle starts disarmed");
        assert!(m.target(0.0).is_none());
        assert_eq!(m.takeoff(0.0, 10.0, &v), Err(Refusal::TemporarilyRejected));
        m.set_mode(0.0, APM.commanded, &v).unwrap();
        assert_eq!(m.takeoff(0.0, 10.0, &v), Err(Refusal::TemporarilyRejected));
        m.arm(true, 0.0, &v).unwrap();
        assert_eq!(m.takeoff(0.1, 10.0, &v), Ok(()));
        assert!(m.in_commanded());
        assert_eq!(m.target(0.2).unwrap().pos_ned, [0.0, 0.0, -10.0]);
    }

    #[test]
    fn px4_takes_off_in_its_hold_mode_and_ignores_takeoff_in_the_air() {
        let v = vehicle(0.0);
        let mut m = ModeLogic::new(PX4, v.pos_ned, None);
        m.arm(true, 0.0, &v).unwrap();
        assert_eq!(m.takeoff(0.0, 3.0, &v), Ok(()));
        assert_eq!(m.mode(), PX4.hold);
        assert_eq!(m.target(0.0).unwrap().pos_ned, [0.0, 0.0, -3.0]);
        let flying = vehicle(5.0);
        assert_eq!(m.takeoff(1.0, 3.0, &flying), Ok(()));
        assert_eq!(m.target(1.0).unwrap().pos_ned, [0.0, 0.0, -3.0]);
    }
}
