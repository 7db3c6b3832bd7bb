//! Raw frames the simulator writes itself: the heartbeat of its other components, and the bad
//! input of a `garbage` event that a ground side must count and ignore.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use terrain_link::dialect::{
    HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, MavAutopilot, MavMessage, MavModeFlag, MavState,
    MavType,
};
use terrain_link::mavlink::{self, MavHeader};

/// The component id of the simulated gimbal (MAV_COMP_ID_GIMBAL).
pub const GIMBAL_COMPONENT: u8 = 154;
/// The component id of the camera heartbeat in a garbage burst (MAV_COMP_ID_CAMERA).
pub const CAMERA_COMPONENT: u8 = 100;
/// A message id that neither common nor ardupilotmega defines.
pub const UNKNOWN_MESSAGE_ID: u32 = 0x00FF_FFF0;

/// MAVLink 2 bytes of `message` from (`system_id`, `component_id`).
pub fn frame(system_id: u8, component_id: u8, sequence: u8, message: &MavMessage) -> Vec<u8> {
    let mut out = Vec::with_capacity(280);
    let header = MavHeader {
        system_id: system_id.into(),
        component_id,
        sequence,
    };
    // Writing to a Vec cannot fail; an empty frame would only be counted as nothing sent.
    let _ = mavlink::write_v2_msg(&mut out, header, message);
    out
}

/// A heartbeat of a component that is not the autopilot.
pub fn component_heartbeat(mavtype: MavType, custom_mode: u32) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode,
        mavtype,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// What a garbage event sends: raw byte chunks, plus messages for the link's own sender.
pub struct Burst {
    pub raw: Vec<Vec<u8>>,
    pub messages: Vec<MavMessage>,
}

/// Every kind of bad input once. `autopilot_heartbeat` is the simulator's own heartbeat (so
/// the copies from other ids look real: an executor that does not filter ids sees them).
pub fn burst(
    system_id: u8,
    autopilot_heartbeat: &MavMessage,
    decoy_custom_mode: u32,
    seed: u64,
) -> Burst {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut random = vec![0u8; 96];
    for b in &mut random {
        *b = rng.random();
    }
    let mut bad_crc = frame(system_id, 1, 0, autopilot_heartbeat);
    if let Some(last) = bad_crc.last_mut() {
        *last ^= 0xA5;
    }
    let mut decoy = autopilot_heartbeat.clone();
    if let MavMessage::HEARTBEAT(h) = &mut decoy {
        h.custom_mode = decoy_custom_mode;
    }
    let nan_position = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
        time_boot_ms: 0,
        x: f32::NAN,
        y: f32::NAN,
        z: f32::INFINITY,
        vx: f32::NAN,
        vy: 0.0,
        vz: 0.0,
    });
    Burst {
        raw: vec![
            random,
            bad_crc,
            unknown_message_frame(system_id),
            // Another vehicle on the link, in a hold mode: must not look like a mode change.
            frame(system_id.wrapping_add(100), 1, 0, &decoy),
            // A camera of this vehicle, likewise.
            frame(
                system_id,
                CAMERA_COMPONENT,
                0,
                &component_heartbeat(MavType::MAV_TYPE_CAMERA, decoy_custom_mode),
            ),
        ],
        messages: vec![nan_position],
    }
}

/// A well-formed MAVLink 2 frame with a message id nobody knows (its checksum uses an extra
/// byte of 0: a receiver cannot check it without knowing the message).
fn unknown_message_frame(system_id: u8) -> Vec<u8> {
    let payload = [1u8, 2, 3, 4, 5, 6, 7, 8];
    let id = UNKNOWN_MESSAGE_ID.to_le_bytes();
    let mut f = vec![
        0xFD,
        payload.len() as u8,
        0,
        0,
        0,
        system_id,
        1,
        id[0],
        id[1],
        id[2],
    ];
    f.extend_from_slice(&payload);
    let crc = mavlink::calculate_crc(&f[1..], 0);
    f.extend_from_slice(&crc.to_le_bytes());
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 6 << 16,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    /// Reads one frame back with the `mavlink` crate's own reader.
    fn read(bytes: &[u8]) -> Result<(MavHeader, MavMessage), String> {
        mavlink::MavlinkReader::new(bytes)
            .read_message::<MavMessage>(mavlink::MavlinkVersion::V2)
            .map_err(|e| e.to_string())
    }

    #[test]
    fn frames_decode_with_their_ids() {
        let bytes = frame(7, GIMBAL_COMPONENT, 3, &heartbeat());
        let (h, m) = read(&bytes).unwrap();
        assert_eq!((h.system_id, h.component_id, h.sequence), (7, 154, 3));
        assert!(matches!(m, MavMessage::HEARTBEAT(_)));
    }

    #[test]
    fn a_burst_holds_each_kind_of_bad_input() {
        let b = burst(1, &heartbeat(), 42, 9);
        assert_eq!(b.raw.len(), 5);
        assert_eq!(b.raw[0].len(), 96);
        assert!(read(&b.raw[1]).is_err(), "the bad-CRC frame decoded");
        assert_eq!(b.raw[2][0], 0xFD);
        assert_eq!(b.raw[2].len(), 10 + 8 + 2);
        let (h, m) = read(&b.raw[3]).unwrap();
        assert_eq!(h.system_id, 101);
        let MavMessage::HEARTBEAT(hb) = m else {
            panic!("not a heartbeat")
        };
        assert_eq!(hb.custom_mode, 42);
        let (h, _) = read(&b.raw[4]).unwrap();
        assert_eq!((h.system_id, h.component_id), (1, CAMERA_COMPONENT));
        let MavMessage::LOCAL_POSITION_NED(p) = &b.messages[0] else {
            panic!("not a position")
        };
        assert!(p.x.is_nan() && p.z.is_infinite());
    }
}
