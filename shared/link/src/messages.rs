//! Message builders both ends of the link use.

use crate::dialect::{
    COMMAND_LONG_DATA, HEARTBEAT_DATA, MavAutopilot, MavCmd, MavFrame, MavModeFlag, MavState,
    MavType, PositionTargetTypemask, SET_POSITION_TARGET_LOCAL_NED_DATA,
};

use crate::Message;

/// The companion computer's HEARTBEAT: an onboard controller, not an autopilot.
pub fn onboard_heartbeat() -> Message {
    Message::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED with position, velocity and
/// acceleration used; yaw and yaw rate ignored.
pub fn position_target(
    target_system: u8,
    target_component: u8,
    time_boot_ms: u32,
    pos_ned: [f32; 3],
    vel_ned: [f32; 3],
    acc_ned: [f32; 3],
) -> Message {
    Message::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms,
        x: pos_ned[0],
        y: pos_ned[1],
        z: pos_ned[2],
        vx: vel_ned[0],
        vy: vel_ned[1],
        vz: vel_ned[2],
        afx: acc_ned[0],
        afy: acc_ned[1],
        afz: acc_ned[2],
        yaw: 0.0,
        yaw_rate: 0.0,
        type_mask: PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_IGNORE
            | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE,
        target_system,
        target_component,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
    })
}

/// COMMAND_LONG (first transmission: confirmation 0).
pub fn command_long(
    target_system: u8,
    target_component: u8,
    command: MavCmd,
    params: [f32; 7],
) -> Message {
    Message::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: params[0],
        param2: params[1],
        param3: params[2],
        param4: params[3],
        param5: params[4],
        param6: params[5],
        param7: params[6],
        command,
        target_system,
        target_component,
        confirmation: 0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heartbeat_is_an_onboard_controller() {
        let Message::HEARTBEAT(h) = onboard_heartbeat() else {
            panic!("not a heartbeat");
        };
        assert_eq!(h.mavtype, MavType::MAV_TYPE_ONBOARD_CONTROLLER);
        assert_eq!(h.autopilot, MavAutopilot::MAV_AUTOPILOT_INVALID);
    }

    #[test]
    fn position_target_uses_position_velocity_acceleration_only() {
        let m = position_target(
            1,
            1,
            1234,
            [1.0, 2.0, -3.0],
            [0.5, 0.0, 0.0],
            [0.0, 0.1, 0.0],
        );
        let Message::SET_POSITION_TARGET_LOCAL_NED(t) = m else {
            panic!("not a position target");
        };
        assert_eq!(
            (t.target_system, t.target_component, t.time_boot_ms),
            (1, 1, 1234)
        );
        assert_eq!((t.x, t.y, t.z, t.vx, t.afy), (1.0, 2.0, -3.0, 0.5, 0.1));
        assert_eq!(t.coordinate_frame, MavFrame::MAV_FRAME_LOCAL_NED);
        // Bits 0-8 clear (all of position, velocity, acceleration used), 10 and 11 set.
        assert_eq!(t.type_mask.bits(), 0b1100_0000_0000);
    }

    #[test]
    fn command_long_carries_its_parameters() {
        let m = command_long(
            2,
            100,
            MavCmd::MAV_CMD_DO_DIGICAM_CONTROL,
            [0., 0., 0., 0., 1., 0., 0.],
        );
        let Message::COMMAND_LONG(c) = m else {
            panic!("not a command");
        };
        assert_eq!((c.target_system, c.target_component), (2, 100));
        assert_eq!(
            (c.command, c.param5, c.confirmation),
            (MavCmd::MAV_CMD_DO_DIGICAM_CONTROL, 1.0, 0)
        );
    }
}
