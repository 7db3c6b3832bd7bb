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
    Valid {
        total: usize,
        version: MavlinkVersion,
        id: u32,
        header_len: usize,
        payload_len: usize,
    },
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
    Candidate::Valid {
        total,
        version,
        id,
        header_len,
        payload_len,
    }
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
            Candidate::Valid { .. } => return Inside::ValidFrame,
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
                Candidate::Valid {
                    total,
                    version,
                    id,
                    header_len,
                    payload_len,
                } => {
                    let frame = &window[..total];
                    let payload = &frame[header_len..header_len + payload_len];
                    let (sequence, system_id, component_id) = match version {
                        MavlinkVersion::V1 => (frame[2], frame[3], frame[4]),
                        MavlinkVersion::V2 => (frame[4], frame[5], frame[6]),
                    };
                    let parsed = Message::parse(version, id, payload);
                    self.consume(total);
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
