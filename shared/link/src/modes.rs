//! Flight-mode numbers of the two autopilots, as they appear in HEARTBEAT.custom_mode and in
//! MAV_CMD_DO_SET_MODE.
//!
//! PX4 packs its mode into custom_mode: main mode in bits 16-23, sub mode (of AUTO) in bits
//! 24-31. ArduCopter's custom_mode is the plain mode number.

use crate::dialect::{MavAutopilot, MavCmd, MavModeFlag};

use crate::Message;
use crate::messages::command_long;

/// The autopilot firmware on the other end of the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Autopilot {
    Px4,
    ArduPilot,
}

const PX4_MAIN: [(u8, &str); 7] = [
    (1, "MANUAL"),
    (2, "ALTCTL"),
    (3, "POSCTL"),
    (4, "AUTO"),
    (5, "ACRO"),
    (6, "OFFBOARD"),
    (7, "STABILIZED"),
];
const PX4_AUTO_SUB: [(u8, &str); 6] = [
    (1, "READY"),
    (2, "TAKEOFF"),
    (3, "LOITER"),
    (4, "MISSION"),
    (5, "RTL"),
    (6, "LAND"),
];
const PX4_AUTO: u8 = 4;
const PX4_OFFBOARD: u8 = 6;
const PX4_AUTO_LOITER: u8 = 3;

const COPTER_MODES: [(u32, &str); 10] = [
    (0, "STABILIZE"),
    (1, "ACRO"),
    (2, "ALT_HOLD"),
    (3, "AUTO"),
    (4, "GUIDED"),
    (5, "LOITER"),
    (6, "RTL"),
    (9, "LAND"),
    (16, "POSHOLD"),
    (17, "BRAKE"),
];
const COPTER_GUIDED: u32 = 4;
const COPTER_LOITER: u32 = 5;

/// A PX4 custom_mode from its main and sub mode.
pub fn px4_custom_mode(main: u8, sub: u8) -> u32 {
    (u32::from(main) << 16) | (u32::from(sub) << 24)
}

/// PX4's (main, sub) mode of a custom_mode.
pub fn px4_main_sub(custom_mode: u32) -> (u8, u8) {
    (
        ((custom_mode >> 16) & 0xFF) as u8,
        ((custom_mode >> 24) & 0xFF) as u8,
    )
}

/// A DO_SET_MODE parameter as a whole number in `0..=max`, or `None`.
fn whole(param: f32, max: u32) -> Option<u32> {
    let p = f64::from(param);
    (p.is_finite() && p >= 0.0 && p <= f64::from(max) && p.fract() == 0.0).then_some(p as u32)
}

impl Autopilot {
    /// The firmware a HEARTBEAT's autopilot field names, if it is one we fly.
    pub fn from_heartbeat(autopilot: MavAutopilot) -> Option<Autopilot> {
        match autopilot {
            MavAutopilot::MAV_AUTOPILOT_PX4 => Some(Autopilot::Px4),
            MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA => Some(Autopilot::ArduPilot),
            _ => None,
        }
    }

    /// The HEARTBEAT autopilot field this firmware sends.
    pub fn heartbeat_autopilot(self) -> MavAutopilot {
        match self {
            Autopilot::Px4 => MavAutopilot::MAV_AUTOPILOT_PX4,
            Autopilot::ArduPilot => MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        }
    }

    /// The mode in which the vehicle follows our setpoints: PX4 OFFBOARD, ArduCopter GUIDED.
    pub fn commanded_mode(self) -> u32 {
        match self {
            Autopilot::Px4 => px4_custom_mode(PX4_OFFBOARD, 0),
            Autopilot::ArduPilot => COPTER_GUIDED,
        }
    }

    /// The mode that holds position: PX4 AUTO.LOITER, ArduCopter LOITER.
    pub fn hold_mode(self) -> u32 {
        match self {
            Autopilot::Px4 => px4_custom_mode(PX4_AUTO, PX4_AUTO_LOITER),
            Autopilot::ArduPilot => COPTER_LOITER,
        }
    }

    /// Whether `custom_mode` is the commanded mode (PX4 ignores the sub mode outside AUTO).
    pub fn is_commanded(self, custom_mode: u32) -> bool {
        match self {
            Autopilot::Px4 => px4_main_sub(custom_mode).0 == PX4_OFFBOARD,
            Autopilot::ArduPilot => custom_mode == COPTER_GUIDED,
        }
    }

    /// A readable name: "OFFBOARD", "AUTO.LOITER", "GUIDED"; unknown numbers are spelled out.
    pub fn mode_name(self, custom_mode: u32) -> String {
        let lookup = |table: &[(u8, &'static str)], key: u8| {
            table.iter().find(|(k, _)| *k == key).map(|(_, n)| *n)
        };
        match self {
            Autopilot::Px4 => {
                let (main, sub) = px4_main_sub(custom_mode);
                match (lookup(&PX4_MAIN, main), main) {
                    (Some(name), PX4_AUTO) => match lookup(&PX4_AUTO_SUB, sub) {
                        Some(sub_name) => format!("{name}.{sub_name}"),
                        None => format!("{name}.{sub}"),
                    },
                    (Some(name), _) => name.to_string(),
                    (None, _) => format!("PX4 mode {main}.{sub}"),
                }
            }
            Autopilot::ArduPilot => COPTER_MODES
                .iter()
                .find(|(k, _)| *k == custom_mode)
                .map_or_else(|| format!("mode {custom_mode}"), |(_, n)| n.to_string()),
        }
    }

    /// COMMAND_LONG MAV_CMD_DO_SET_MODE with this autopilot's parameter layout: param1 the
    /// custom-mode flag; PX4 param2 main mode, param3 sub mode; ArduPilot param2 the mode.
    pub fn set_mode_command(
        self,
        target_system: u8,
        target_component: u8,
        custom_mode: u32,
    ) -> Message {
        let flag = f32::from(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits());
        let params = match self {
            Autopilot::Px4 => {
                let (main, sub) = px4_main_sub(custom_mode);
                [flag, f32::from(main), f32::from(sub), 0.0, 0.0, 0.0, 0.0]
            }
            // f32 holds every mode number exactly (they are far below 2^24).
            Autopilot::ArduPilot => [flag, custom_mode as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
        };
        command_long(
            target_system,
            target_component,
            MavCmd::MAV_CMD_DO_SET_MODE,
            params,
        )
    }

    /// The custom_mode a MAV_CMD_DO_SET_MODE asks for, or `None` if the parameters do not
    /// select a custom mode (flag missing, non-finite or out-of-range numbers).
    pub fn custom_mode_from_command(self, param1: f32, param2: f32, param3: f32) -> Option<u32> {
        let base = whole(param1, 255)?;
        if base & u32::from(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits()) == 0 {
            return None;
        }
        match self {
            Autopilot::Px4 => {
                let main = whole(param2, 255)?;
                let sub = whole(param3, 255)?;
                Some(px4_custom_mode(main as u8, sub as u8))
            }
            Autopilot::ArduPilot => whole(param2, 1 << 24),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Message;

    #[test]
    fn px4_layout_puts_main_in_bits_16_to_23_and_sub_above() {
        assert_eq!(Autopilot::Px4.commanded_mode(), 6 << 16);
        assert_eq!(Autopilot::Px4.hold_mode(), (4 << 16) | (3 << 24));
        assert_eq!(px4_main_sub(0x0304_0000), (4, 3));
        assert!(Autopilot::Px4.is_commanded(6 << 16));
        assert!(!Autopilot::Px4.is_commanded(Autopilot::Px4.hold_mode()));
        assert_eq!(Autopilot::Px4.mode_name(6 << 16), "OFFBOARD");
        assert_eq!(Autopilot::Px4.mode_name(0x0304_0000), "AUTO.LOITER");
        assert_eq!(Autopilot::Px4.mode_name(0x0604_0000), "AUTO.LAND");
        assert_eq!(Autopilot::Px4.mode_name(7 << 16), "STABILIZED");
        assert_eq!(Autopilot::Px4.mode_name(3 << 16), "POSCTL");
        assert_eq!(Autopilot::Px4.mode_name(0x0904_0000), "AUTO.9");
        assert_eq!(Autopilot::Px4.mode_name(42 << 16), "PX4 mode 42.0");
    }

    #[test]
    fn arducopter_numbers() {
        let a = Autopilot::ArduPilot;
        assert_eq!(a.commanded_mode(), 4);
        assert_eq!(a.hold_mode(), 5);
        assert!(a.is_commanded(4) && !a.is_commanded(5));
        assert_eq!(a.mode_name(4), "GUIDED");
        assert_eq!(a.mode_name(5), "LOITER");
        assert_eq!(a.mode_name(16), "POSHOLD");
        assert_eq!(a.mode_name(17), "BRAKE");
        assert_eq!(a.mode_name(9), "LAND");
        assert_eq!(a.mode_name(8), "mode 8");
    }

    #[test]
    fn heartbeat_autopilot_round_trips() {
        for a in [Autopilot::Px4, Autopilot::ArduPilot] {
            assert_eq!(Autopilot::from_heartbeat(a.heartbeat_autopilot()), Some(a));
        }
        assert_eq!(
            Autopilot::from_heartbeat(MavAutopilot::MAV_AUTOPILOT_INVALID),
            None
        );
    }

    fn set_mode_params(m: &Message) -> [f32; 3] {
        match m {
            Message::COMMAND_LONG(c) => {
                assert_eq!(c.command, MavCmd::MAV_CMD_DO_SET_MODE);
                assert_eq!((c.target_system, c.target_component), (1, 1));
                [c.param1, c.param2, c.param3]
            }
            other => panic!("not a COMMAND_LONG: {other:?}"),
        }
    }

    #[test]
    fn set_mode_command_layouts_and_their_inverse() {
        let px4 = Autopilot::Px4;
        let m = px4.set_mode_command(1, 1, px4.hold_mode());
        assert_eq!(set_mode_params(&m), [1.0, 4.0, 3.0]);
        let m = px4.set_mode_command(1, 1, px4.commanded_mode());
        assert_eq!(set_mode_params(&m), [1.0, 6.0, 0.0]);
        let ardu = Autopilot::ArduPilot;
        let m = ardu.set_mode_command(1, 1, 4);
        assert_eq!(set_mode_params(&m), [1.0, 4.0, 0.0]);

        for a in [px4, ardu] {
            for mode in [a.commanded_mode(), a.hold_mode()] {
                let [p1, p2, p3] = set_mode_params(&a.set_mode_command(1, 1, mode));
                assert_eq!(a.custom_mode_from_command(p1, p2, p3), Some(mode), "{a:?}");
            }
        }
    }

    #[test]
    fn custom_mode_from_command_rejects_bad_parameters() {
        let px4 = Autopilot::Px4;
        assert_eq!(px4.custom_mode_from_command(0.0, 6.0, 0.0), None); // no custom flag
        assert_eq!(px4.custom_mode_from_command(f32::NAN, 6.0, 0.0), None);
        assert_eq!(px4.custom_mode_from_command(1.0, 6.5, 0.0), None);
        assert_eq!(px4.custom_mode_from_command(1.0, 300.0, 0.0), None);
        assert_eq!(px4.custom_mode_from_command(1.0, 4.0, -1.0), None);
        // Other base-mode flags (here: armed) may come along with the custom one.
        assert_eq!(px4.custom_mode_from_command(129.0, 6.0, 0.0), Some(6 << 16));
        let ardu = Autopilot::ArduPilot;
        assert_eq!(ardu.custom_mode_from_command(1.0, f32::INFINITY, 0.0), None);
        assert_eq!(ardu.custom_mode_from_command(1.0, 5.0, 7.0), Some(5));
    }
}
