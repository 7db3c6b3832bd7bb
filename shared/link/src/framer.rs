//! MAVLink 1 and 2 frame scanning over a byte stream, counting everything it drops.
//!
//! The scanner looks for a start marker (0xFE for MAVLink 1, 0xFD for MAVLink 2), checks the
//! frame's checksum with the message's CRC extra and decodes the payload with the dialect.
//! A marker whose frame fails the checksum is only one garbage byte: scanning resumes right
//! after it, so a false marker in noise cannot swallow the valid frame that follows.

use mavlink::{MavHeader, MavlinkVersion, Message as _};

use crate::Message;

/// The most bytes the framer holds; pushing more without draining the framer (its `next`) drops the
/// oldest (counted as garbage). Eight maximal frames fit, so a caller pushing at most
/// [`Framer::PUSH_CHUNK`] bytes between drains never loses data.
const CAPACITY: usize = 4096;

const STX_V1: u8 = 0xFE;
const STX_V2: u8 = 0xFD;
const V1_HEADER: usize = 6; // marker, len, seq, sys, comp, msgid
const V2_HEADER: usize = 10; // marker, len, incompat, compat, seq, sys, comp, msgid x3
const CHECKSUM: usize = 2;
const SIGNATURE: usize = 13;
const IFLAG_SIGNED: u8 = 0x01;

/// What the link has seen so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkCounters {
    pub bytes_in: u64,
    pub bytes_out: u64,
    /// Well-formed frames decoded (MAVLink 1 or 2).
    pub frames: u64,
    /// Bytes skipped that were not part of a frame (including those of CRC-failed frames).
    pub garbage_bytes: u64,
    /// Frames with a wrong checksum.
    pub crc_errors: u64,
    /// Frames with an id outside common + ardupilotmega.
    pub unknown_messages: u64,
    /// Frames with a known id and a valid checksum whose payload does not decode.
    pub malformed: u64,
}

/// One decoded frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Received {
    pub header: MavHeader,
    pub message: Message,
}

/// Incremental frame scanner over a bounded buffer.
#[derive(Debug, Default)]
pub struct Framer {
    buf: Vec<u8>,
    /// First byte not yet scanned.
    start: usize,
    /// End of the current datagram: no frame may extend past it.
    packet_end: Option<usize>,
    counters: LinkCounters,
    /// Bytes of frames consumed whole (decoded, unknown or malformed); with the garbage and the
    /// bytes still buffered they make up `bytes_in`.
    frame_bytes: u64,
}

/// What a start marker at the front of a slice turns out to be.
#[derive(Debug, PartialEq, Eq)]
enum Candidate {
    /// Not a frame start (unsupported MAVLink 2 incompatibility flags).
    NotFrame,
    /// A frame of `total` bytes, not all of which are here yet.
    Incomplete,
    /// A complete frame whose checksum does not match.
    BadCrc,
    /// A complete frame with an id this dialect does not know: its checksum cannot be checked.
    Unknown { total: usize },
    /// A complete frame with a valid checksum.
    Valid(Layout),
}

/// Where the parts of a frame are.
#[derive(Debug, PartialEq, Eq)]
struct Layout {
    total: usize,
    version: MavlinkVersion,
    id: u32,
    header_len: usize,
    payload_len: usize,
}

fn is_known(id: u32) -> bool {
    // The generated extra_crc returns 0 for unknown ids, but 0 is also a real CRC extra.
    Message::extra_crc(id) != 0 || Message::default_message_from_id(id).is_some()
}

/// Classifies the frame starting at `bytes[0]`, which must be a start marker.
fn inspect(bytes: &[u8]) -> Candidate {
    let (version, header_len, trailer) = match bytes.first() {
        Some(&STX_V1) => (MavlinkVersion::V1, V1_HEADER, CHECKSUM),
        Some(&STX_V2) => {
            let Some(&flags) = bytes.get(2) else {
                return Candidate::Incomplete;
            };
            if flags & !IFLAG_SIGNED != 0 {
                return Candidate::NotFrame;
            }
            let signature = if flags & IFLAG_SIGNED != 0 {
                SIGNATURE
            } else {
                0
            };
            (MavlinkVersion::V2, V2_HEADER, CHECKSUM + signature)
        }
        _ => return Candidate::NotFrame,
    };
    let Some(&len) = bytes.get(1) else {
        return Candidate::Incomplete;
    };
    let payload_len = usize::from(len);
    let total = header_len + payload_len + trailer;
    if bytes.len() < total {
        return Candidate::Incomplete;
    }
    let id = match version {
        MavlinkVersion::V1 => u32::from(bytes[5]),
        MavlinkVersion::V2 => u32::from_le_bytes([bytes[7], bytes[8], bytes[9], 0]),
    };
    if !is_known(id) {
        return Candidate::Unknown { total };
    }
    let crc_end = header_len + payload_len;
    let sent = u16::from_le_bytes([bytes[crc_end], bytes[crc_end + 1]]);
    if mavlink::calculate_crc(&bytes[1..crc_end], Message::extra_crc(id)) != sent {
        return Candidate::BadCrc;
    }
    Candidate::Valid(Layout {
        total,
        version,
        id,
        header_len,
        payload_len,
    })
}

fn is_marker(byte: u8) -> bool {
    byte == STX_V1 || byte == STX_V2
}

/// How the markers at `window[1..span]` resolve: a valid frame starting there means the
/// marker at `window[0]` was noise.
#[derive(Debug, PartialEq, Eq)]
enum Inside {
    ValidFrame,
    Incomplete,
    Nothing,
}

fn look_inside(window: &[u8], span: usize) -> Inside {
    let mut incomplete = false;
    for p in 1..span.min(window.len()) {
        if !is_marker(window[p]) {
            continue;
        }
        match inspect(&window[p..]) {
            Candidate::Valid(_) => return Inside::ValidFrame,
            Candidate::Incomplete => incomplete = true,
            _ => {}
        }
    }
    if incomplete {
        Inside::Incomplete
    } else {
        Inside::Nothing
    }
}

impl Framer {
    /// The most bytes to push between drains (`next` until `None`) without losing any.
    pub const PUSH_CHUNK: usize = CAPACITY / 2;

    pub fn new() -> Self {
        Self::default()
    }

    /// Appends received bytes. Never panics; beyond the capacity the oldest bytes are dropped
    /// and counted as garbage.
    pub fn push(&mut self, bytes: &[u8]) {
        self.counters.bytes_in += bytes.len() as u64;
        self.compact();
        self.buf.extend_from_slice(bytes);
        let held = self.buf.len() - self.start;
        if held > CAPACITY {
            self.skip(held - CAPACITY);
            self.compact();
        }
    }

    /// Marks the end of a datagram: a frame never spans two UDP datagrams, so whatever is left
    /// of this one when the scan reaches its end is garbage, not the start of a later frame.
    pub fn end_of_packet(&mut self) {
        if self.buf.len() > self.start {
            self.packet_end = Some(self.buf.len());
        }
    }

    pub fn counters(&self) -> LinkCounters {
        self.counters
    }

    /// Bytes held that are not yet resolved into frames or garbage.
    pub fn buffered(&self) -> usize {
        self.buf.len() - self.start
    }

    fn skip(&mut self, n: usize) {
        self.counters.garbage_bytes += n as u64;
        self.start += n;
    }

    fn consume(&mut self, n: usize) {
        self.frame_bytes += n as u64;
        self.start += n;
    }

    fn compact(&mut self) {
        if self.start == 0 {
            return;
        }
        self.buf.drain(..self.start);
        self.packet_end = self
            .packet_end
            .and_then(|e| e.checked_sub(self.start))
            .filter(|&e| e > 0);
        self.start = 0;
    }
}

/// Draining a framer yields its decoded frames; it yields more after the next push.
impl Iterator for Framer {
    type Item = Received;

    /// The next decoded frame, or `None` when the buffer holds no complete frame. Everything
    /// skipped on the way is counted.
    fn next(&mut self) -> Option<Received> {
        loop {
            let end = match self.packet_end {
                Some(e) if e > self.start => e,
                Some(_) => {
                    self.packet_end = None;
                    self.buf.len()
                }
                None => self.buf.len(),
            };
            let bounded = self.packet_end.is_some();
            let Some(offset) = self.buf[self.start..end].iter().position(|&b| is_marker(b)) else {
                self.skip(end - self.start);
                if bounded {
                    continue; // bytes pushed after this datagram may follow
                }
                return None;
            };
            self.skip(offset);
            let window = &self.buf[self.start..end];
            match inspect(window) {
                Candidate::NotFrame => self.skip(1),
                Candidate::BadCrc => {
                    self.counters.crc_errors += 1;
                    self.skip(1);
                }
                Candidate::Incomplete => {
                    if bounded || look_inside(window, window.len()) == Inside::ValidFrame {
                        self.skip(1);
                    } else {
                        return None;
                    }
                }
                Candidate::Unknown { total } => match look_inside(window, total) {
                    Inside::ValidFrame => self.skip(1),
                    Inside::Incomplete if !bounded => return None,
                    _ => {
                        self.counters.unknown_messages += 1;
                        self.consume(total);
                    }
                },
                Candidate::Valid(frame) => {
                    let bytes = &window[..frame.total];
                    let payload = &bytes[frame.header_len..frame.header_len + frame.payload_len];
                    let (sequence, system_id, component_id) = match frame.version {
                        MavlinkVersion::V1 => (bytes[2], bytes[3], bytes[4]),
                        MavlinkVersion::V2 => (bytes[4], bytes[5], bytes[6]),
                    };
                    let parsed = Message::parse(frame.version, frame.id, payload);
                    self.consume(frame.total);
                    match parsed {
                        Ok(message) => {
                            self.counters.frames += 1;
                            return Some(Received {
                                header: MavHeader {
                                    system_id: u32::from(system_id),
                                    component_id,
                                    sequence,
                                },
                                message,
                            });
                        }
                        Err(mavlink::error::ParserError::UnknownMessage { .. }) => {
                            self.counters.unknown_messages += 1;
                        }
                        Err(_) => self.counters.malformed += 1,
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[allow(deprecated)]
    use crate::dialect::COMPONENT_INFORMATION_DATA;
    use crate::dialect::{
        ATTITUDE_DATA, COMMAND_LONG_DATA, HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, MavCmd, MavType,
    };
    use mavlink::{MAVLinkV1MessageRaw, MAVLinkV2MessageRaw};
    use proptest::prelude::*;
    use proptest::test_runner::RngSeed;

    #[derive(Debug, Clone, Copy, PartialEq)]
    enum Wire {
        V1,
        V2,
        V2Signed,
    }

    fn header(sys: u8, comp: u8, seq: u8) -> MavHeader {
        MavHeader {
            system_id: u32::from(sys),
            component_id: comp,
            sequence: seq,
        }
    }

    /// A frame built by hand from the message's payload, so the test does not lean on the
    /// framing code of the `mavlink` crate (cross-checked against it below).
    fn frame(wire: Wire, h: MavHeader, msg: &Message) -> Vec<u8> {
        let mut payload = [0u8; 255];
        let version = match wire {
            Wire::V1 => MavlinkVersion::V1,
            _ => MavlinkVersion::V2,
        };
        let len = msg.ser(version, &mut payload);
        let id = msg.message_id().to_le_bytes();
        let mut out = match wire {
            Wire::V1 => vec![
                STX_V1,
                len as u8,
                h.sequence,
                h.system_id as u8,
                h.component_id,
                id[0],
            ],
            Wire::V2 | Wire::V2Signed => {
                let flags = u8::from(wire == Wire::V2Signed);
                let (seq, sys, comp) = (h.sequence, h.system_id as u8, h.component_id);
                vec![
                    STX_V2, len as u8, flags, 0, seq, sys, comp, id[0], id[1], id[2],
                ]
            }
        };
        out.extend_from_slice(&payload[..len]);
        let crc = mavlink::calculate_crc(&out[1..], Message::extra_crc(msg.message_id()));
        out.extend_from_slice(&crc.to_le_bytes());
        if wire == Wire::V2Signed {
            out.extend_from_slice(&[7; SIGNATURE]); // link id, timestamp, signature
        }
        out
    }

    fn heartbeat(custom_mode: u32) -> Message {
        Message::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            mavlink_version: 3,
            ..Default::default()
        })
    }

    fn attitude(t: u32, roll: f32) -> Message {
        Message::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: t,
            roll,
            yawspeed: -roll,
            ..Default::default()
        })
    }

    fn drain(framer: &mut Framer) -> Vec<Received> {
        framer.by_ref().collect()
    }

    fn accounted(framer: &Framer) -> u64 {
        let c = framer.counters();
        c.garbage_bytes + framer.frame_bytes + framer.buffered() as u64
    }

    #[test]
    fn hand_built_frames_match_the_mavlink_crate() {
        let (h, msg) = (header(1, 1, 9), attitude(5, 0.25));
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message(h, &msg);
        assert_eq!(raw.raw_bytes(), frame(Wire::V2, h, &msg).as_slice());
        let mut raw = MAVLinkV1MessageRaw::new();
        raw.serialize_message(h, &msg);
        assert_eq!(raw.raw_bytes(), frame(Wire::V1, h, &msg).as_slice());
    }

    #[test]
    fn decodes_mavlink_1_2_and_signed_frames_with_their_headers() {
        let mut framer = Framer::new();
        let frames = [
            (Wire::V1, header(1, 1, 0), heartbeat(6 << 16)),
            (Wire::V2, header(2, 154, 255), attitude(100, 0.5)),
            (Wire::V2Signed, header(3, 1, 7), attitude(200, -0.5)),
        ];
        for (wire, h, msg) in &frames {
            framer.push(&frame(*wire, *h, msg));
        }
        let out = drain(&mut framer);
        let want: Vec<Received> = frames
            .iter()
            .map(|(_, h, m)| Received {
                header: *h,
                message: m.clone(),
            })
            .collect();
        assert_eq!(out, want);
        let c = framer.counters();
        assert_eq!((c.frames, c.garbage_bytes, c.crc_errors), (3, 0, 0));
        assert_eq!(accounted(&framer), c.bytes_in);
    }

    #[test]
    fn truncated_mavlink_2_payload_decodes_with_zeros() {
        // Trailing zero fields (target ids, confirmation) are stripped on the wire.
        let msg = Message::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: 1.0,
            command: MavCmd::MAV_CMD_DO_SET_MODE,
            ..Default::default()
        });
        let bytes = frame(Wire::V2, header(1, 1, 0), &msg);
        assert!(
            usize::from(bytes[1]) < 33,
            "payload not truncated: {}",
            bytes[1]
        );
        let mut framer = Framer::new();
        framer.push(&bytes);
        assert_eq!(drain(&mut framer)[0].message, msg);
    }

    // The one message whose CRC extra is 0 is deprecated, yet still valid on the wire.
    #[allow(deprecated)]
    #[test]
    fn a_message_whose_crc_extra_is_zero_is_known() {
        let msg = Message::COMPONENT_INFORMATION(COMPONENT_INFORMATION_DATA::default());
        assert_eq!(Message::extra_crc(msg.message_id()), 0);
        let mut framer = Framer::new();
        framer.push(&frame(Wire::V2, header(1, 1, 0), &msg));
        assert_eq!(drain(&mut framer).len(), 1);
        assert_eq!(framer.counters().unknown_messages, 0);
    }

    #[test]
    fn crc_failure_is_counted_and_the_next_frame_survives() {
        let good = frame(Wire::V2, header(1, 1, 1), &attitude(1, 0.1));
        let mut bad = frame(Wire::V2, header(1, 1, 0), &attitude(0, 0.1));
        let last = bad.len() - 1;
        bad[last] ^= 0xFF;
        let mut framer = Framer::new();
        framer.push(&bad);
        framer.push(&good);
        let out = drain(&mut framer);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].header.sequence, 1);
        let c = framer.counters();
        assert_eq!(c.crc_errors, 1);
        assert_eq!(c.garbage_bytes, bad.len() as u64);
        assert_eq!(accounted(&framer), c.bytes_in);
    }

    #[test]
    fn a_false_marker_does_not_swallow_the_frame_behind_it() {
        let good = frame(Wire::V2, header(1, 1, 3), &heartbeat(1));
        for marker in [
            vec![STX_V2, 200, 0, 0],  // claims a long frame, more than is buffered
            vec![STX_V1, 250],        // the same in MAVLink 1
            vec![0x55, STX_V2, 1, 0], // claims a short frame ending inside the good one
        ] {
            let mut framer = Framer::new();
            framer.push(&marker);
            framer.push(&good);
            let out = drain(&mut framer);
            assert_eq!(out.len(), 1, "{marker:?}");
            assert_eq!(out[0].message, heartbeat(1));
            assert_eq!(framer.counters().garbage_bytes, marker.len() as u64);
            assert_eq!(framer.buffered(), 0, "{marker:?}");
        }
    }

    #[test]
    fn unknown_message_ids_are_counted_and_skipped_whole() {
        let mut unknown = vec![STX_V2, 4, 0, 0, 0, 1, 1, 0xAB, 0xCD, 0xEF, 1, 2, 3, 4, 0, 0];
        let id = u32::from_le_bytes([0xAB, 0xCD, 0xEF, 0]);
        assert!(!is_known(id));
        let crc = mavlink::calculate_crc(&unknown[1..14], 0x42);
        unknown[14..].copy_from_slice(&crc.to_le_bytes());
        let mut framer = Framer::new();
        framer.push(&unknown);
        framer.push(&frame(Wire::V1, header(1, 1, 0), &heartbeat(2)));
        assert_eq!(drain(&mut framer).len(), 1);
        let c = framer.counters();
        assert_eq!((c.unknown_messages, c.garbage_bytes, c.frames), (1, 0, 1));
    }

    #[test]
    fn a_payload_that_does_not_decode_is_malformed() {
        let mut bytes = frame(Wire::V1, header(1, 1, 0), &heartbeat(0));
        // HEARTBEAT.type at payload offset 4: 250 is no MAV_TYPE.
        bytes[V1_HEADER + 4] = 250;
        let end = bytes.len() - CHECKSUM;
        let crc = mavlink::calculate_crc(&bytes[1..end], Message::extra_crc(0));
        bytes[end..].copy_from_slice(&crc.to_le_bytes());
        let mut framer = Framer::new();
        framer.push(&bytes);
        assert!(drain(&mut framer).is_empty());
        let c = framer.counters();
        assert_eq!((c.malformed, c.frames, c.garbage_bytes), (1, 0, 0));
        assert_eq!(accounted(&framer), c.bytes_in);
    }

    #[test]
    fn frames_split_byte_by_byte_come_out_whole() {
        let mut stream = frame(Wire::V2Signed, header(1, 1, 0), &attitude(3, 1.5));
        stream.extend(frame(Wire::V1, header(1, 1, 1), &heartbeat(3)));
        let mut framer = Framer::new();
        let mut out = Vec::new();
        for b in &stream {
            framer.push(std::slice::from_ref(b));
            out.extend(drain(&mut framer));
        }
        assert_eq!(out.len(), 2);
        assert_eq!(framer.counters().garbage_bytes, 0);
    }

    #[test]
    fn the_buffer_stays_bounded_when_nobody_drains_it() {
        let mut framer = Framer::new();
        // A marker claiming a long frame first, so the scan would have to wait for it.
        framer.push(&[STX_V2, 255, 0]);
        for _ in 0..100 {
            framer.push(&[0x11; 1000]);
        }
        assert!(framer.buffered() <= CAPACITY);
        assert!(drain(&mut framer).is_empty());
        assert_eq!(accounted(&framer), framer.counters().bytes_in);
        assert_eq!(framer.buffered(), 0);
    }

    #[test]
    fn the_tail_of_a_datagram_does_not_join_the_next_one() {
        let good = frame(Wire::V2, header(1, 1, 0), &heartbeat(4));
        let mut framer = Framer::new();
        framer.push(&good[..good.len() - 3]);
        framer.end_of_packet();
        assert!(drain(&mut framer).is_empty());
        assert_eq!(framer.buffered(), 0);
        assert_eq!(framer.counters().garbage_bytes, good.len() as u64 - 3);
        framer.push(&good);
        framer.end_of_packet();
        assert_eq!(drain(&mut framer).len(), 1);
    }

    fn message() -> impl Strategy<Value = Message> {
        prop_oneof![
            any::<u32>().prop_map(heartbeat),
            (any::<u32>(), -4.0f32..4.0).prop_map(|(t, r)| attitude(t, r)),
            (any::<u32>(), -1e4f32..1e4).prop_map(|(t, x)| {
                Message::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                    time_boot_ms: t,
                    x,
                    z: -x,
                    ..Default::default()
                })
            }),
            // Mostly zeros: truncated on MAVLink 2.
            (0f32..10.0).prop_map(|p| Message::COMMAND_LONG(COMMAND_LONG_DATA {
                param2: p,
                command: MavCmd::MAV_CMD_DO_SET_MODE,
                ..Default::default()
            })),
        ]
    }

    fn wire() -> impl Strategy<Value = Wire> {
        prop_oneof![Just(Wire::V1), Just(Wire::V2), Just(Wire::V2Signed)]
    }

    fn config() -> ProptestConfig {
        ProptestConfig {
            cases: 256,
            // Noise passes a 16-bit checksum once in 65536 tries and may then eat a real frame
            // (as on any MAVLink link): a fixed seed keeps the test from flaking on that.
            rng_seed: RngSeed::Fixed(0x4D41_564C),
            ..ProptestConfig::default()
        }
    }

    /// Pushes `stream` in chunks cycling through `splits`, drains after each push, and
    /// finally ends the "datagram" so nothing stays buffered.
    fn feed(framer: &mut Framer, stream: &[u8], splits: &[usize]) -> Vec<Received> {
        let mut out = Vec::new();
        let mut rest = stream;
        for &n in splits.iter().cycle() {
            if rest.is_empty() {
                break;
            }
            let (chunk, tail) = rest.split_at(n.min(rest.len()));
            framer.push(chunk);
            out.extend(drain(framer));
            rest = tail;
        }
        framer.end_of_packet();
        out.extend(drain(framer));
        out
    }

    proptest! {
        #![proptest_config(config())]

        #[test]
        fn every_valid_frame_survives_arbitrary_noise(
            parts in prop::collection::vec(
                (prop::collection::vec(any::<u8>(), 0..64), wire(), message(), any::<(u8, u8, u8)>()),
                1..10,
            ),
            tail in prop::collection::vec(any::<u8>(), 0..64),
            splits in prop::collection::vec(1usize..300, 1..6),
        ) {
            let mut stream = Vec::new();
            let mut want = Vec::new();
            for (noise, wire, msg, (sys, comp, seq)) in &parts {
                stream.extend_from_slice(noise);
                let h = header(*sys, *comp, *seq);
                stream.extend(frame(*wire, h, msg));
                want.push(Received { header: h, message: msg.clone() });
            }
            stream.extend_from_slice(&tail);
            let mut framer = Framer::new();
            let out = feed(&mut framer, &stream, &splits);
            // Noise may by chance hold a frame of its own; every real one must be there, in order.
            let mut found = 0;
            for r in &out {
                if found < want.len() && *r == want[found] {
                    found += 1;
                }
            }
            prop_assert_eq!(found, want.len(), "out: {:?}", out);
            let c = framer.counters();
            prop_assert_eq!(c.frames, out.len() as u64);
            prop_assert_eq!(c.bytes_in, stream.len() as u64);
            prop_assert_eq!(framer.buffered(), 0);
            prop_assert_eq!(accounted(&framer), c.bytes_in);
        }

        #[test]
        fn marker_free_noise_is_counted_exactly(
            parts in prop::collection::vec(
                (prop::collection::vec(0u8..0xFD, 0..64), wire(), message()),
                0..10,
            ),
            splits in prop::collection::vec(1usize..300, 1..6),
        ) {
            let mut stream = Vec::new();
            let mut noise_bytes = 0;
            for (noise, wire, msg) in &parts {
                stream.extend_from_slice(noise);
                noise_bytes += noise.len() as u64;
                stream.extend(frame(*wire, header(1, 1, 0), msg));
            }
            let mut framer = Framer::new();
            let out = feed(&mut framer, &stream, &splits);
            prop_assert_eq!(out.len(), parts.len());
            for (r, (_, _, msg)) in out.iter().zip(&parts) {
                prop_assert_eq!(&r.message, msg);
            }
            let c = framer.counters();
            prop_assert_eq!(c.garbage_bytes, noise_bytes);
            prop_assert_eq!((c.crc_errors, c.unknown_messages, c.malformed), (0, 0, 0));
        }

        #[test]
        fn any_bytes_are_accounted_for_and_never_panic(
            bytes in prop::collection::vec(any::<u8>(), 0..3000),
            splits in prop::collection::vec(1usize..5000, 1..6),
        ) {
            let mut framer = Framer::new();
            let out = feed(&mut framer, &bytes, &splits);
            let c = framer.counters();
            prop_assert_eq!(c.frames, out.len() as u64);
            prop_assert_eq!(framer.buffered(), 0);
            prop_assert_eq!(accounted(&framer), bytes.len() as u64);
        }
    }
}
