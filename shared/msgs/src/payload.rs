//! The payloads: `#[repr(C)]`, `ZeroCopySend`, each named with an explicit `#[type_name]`.

use crate::{CONTRACT_VERSION, Role};
use iceoryx2::prelude::ZeroCopySend;

/// A capture the executor asks for: the camera fires at `pose` at mission time `t_s`.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("terrain_ipp::CaptureEvent")]
pub struct CaptureEvent {
    pub contract: u32,
    pub _reserved: u32,
    /// Frame number, 0, 1, ... in capture order.
    pub frame: u64,
    /// Plan during which the capture is taken.
    pub plan: u64,
    pub t_s: f64,
    /// x, y, altitude (m).
    pub pose: [f64; 3],
    /// When the camera fired (monotonic ns).
    pub capture_ns: u64,
}

/// Header of one measurement batch (one camera frame).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("terrain_ipp::BatchHeader")]
pub struct BatchHeader {
    pub contract: u32,
    pub _reserved: u32,
    pub frame: u64,
    /// Plan during which the frame was taken.
    pub plan: u64,
    pub t_s: f64,
    pub pose: [f64; 3],
    /// Must equal the payload's length.
    pub count: u64,
    /// The capture's time, carried along (monotonic ns).
    pub capture_ns: u64,
    /// When ingest published the batch (a resend carries the time of the resend).
    pub sent_ns: u64,
}

/// One measurement: a block of cells (lowest row and column, extent), its value and variance.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("terrain_ipp::WireMeasurement")]
pub struct WireMeasurement {
    pub row: u32,
    pub col: u32,
    pub rows: u32,
    pub cols: u32,
    pub value: f64,
    pub variance: f64,
}

/// Header of a fused frame's report to the recorder; payload: the mean, then the variances, of
/// the rectangle of cells the frame changed (`row`, `col`, `rows` x `cols`, row-major), then the
/// frame's measurements, [`MEASUREMENT_F64S`] values each (row, col, rows, cols, value,
/// variance): everything the run directory needs about a frame, in one message that fusion
/// can replay from its journal. On a dense map the rectangle is the whole map; on a tiled map
/// it is the tiles within the band of the frame's measurements, so a subscriber keeps the
/// whole map by applying every report in order (`frames_fused` counts them: 1 for the first).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("terrain_ipp::FrameHeader")]
pub struct FrameHeader {
    pub contract: u32,
    pub _reserved: u32,
    pub frame: u64,
    pub plan: u64,
    pub t_s: f64,
    pub pose: [f64; 3],
    /// Wall time of the Kalman update (s).
    pub update_s: f64,
    /// Cells of the whole map.
    pub cells: u64,
    pub measurements: u64,
    pub capture_ns: u64,
    /// When the frame was fused (monotonic ns).
    pub fused_ns: u64,
    /// Frames fused with this one (refused and skipped frames are not counted).
    pub frames_fused: u64,
    /// The rectangle of cells whose mean or variance the frame changed.
    pub row: u64,
    pub col: u64,
    pub rows: u64,
    pub cols: u64,
}

/// Header of one camera image; payload: its pixels as `[u8]`, row-major from the image's top
/// row, bands interleaved per pixel, 16-bit samples little-endian. A camera driver publishes
/// it; ingest in image mode (`camera.source = "images"`) measures image `frame` when the
/// executor's capture of that frame has arrived.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("terrain_ipp::ImageHeader")]
pub struct ImageHeader {
    pub contract: u32,
    /// Bits per sample: 8 or 16.
    pub bits: u32,
    /// The capture's frame number.
    pub frame: u64,
    pub t_s: f64,
    /// x, y, altitude (m), yaw, roll, pitch (degrees) of the vehicle when the image was taken
    /// (docs/IMAGERY.md gives the frames); NaN yaw, roll, pitch: level, heading north.
    pub pose: [f64; 6],
    pub width: u32,
    pub height: u32,
    /// Samples per pixel: 1 (grey), 2 (grey, alpha), 3 (RGB) or 4 (RGBA, or R, G, B, NIR).
    pub bands: u32,
    pub _reserved: u32,
    /// When the image was taken (monotonic ns).
    pub capture_ns: u64,
    /// When it was published (monotonic ns).
    pub sent_ns: u64,
}

/// f64 values per measurement in a frame report.
pub const MEASUREMENT_F64S: usize = 6;

/// How a snapshot's payload is laid out ([`SnapshotHeader::layout`]), as
/// `mapping.representation` says.
pub mod snapshot_layout {
    /// Mean (n), then the full covariance (n x n, row-major).
    pub const DENSE: u32 = 0;
    /// The mean, then the variances, of the cells that changed since the previous version
    /// (`SnapshotHeader::row`, `col`, `rect_rows` x `rect_cols`, row-major): a tiled map's
    /// covariance never crosses the bus whole (a planner asks fusion for the window it plans on,
    /// `window_request` and `window`), nor do its mean and variances every frame. The
    /// rectangle is the whole map (a key frame) for the prior, every [`KEYFRAME_EVERY`]
    /// versions, and whenever a process announces STARTED or asks with
    /// [`status::MAP_WANTED`](crate::status::MAP_WANTED); such a key frame may repeat the
    /// version before it, the map unchanged. A reader that holds version v - 1 (of the same
    /// `epoch`) applies version v; one that missed a version waits for a key frame.
    pub const TILED: u32 = 1;
}

/// A tiled map's snapshot is the whole map at least every this many versions.
pub const KEYFRAME_EVERY: u64 = 16;

/// Header of a map snapshot; payload as [`snapshot_layout`] says: mean then covariance (dense),
/// or the mean then the variances of the cells changed since the previous version (tiled).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("terrain_ipp::SnapshotHeader")]
pub struct SnapshotHeader {
    pub contract: u32,
    /// [`snapshot_layout::DENSE`] or [`snapshot_layout::TILED`].
    pub layout: u32,
    /// 0 for the prior, +1 per published snapshot (restarts at 0 when fusion restarts without
    /// a state directory; with one it continues where it left off, from its checkpoint and journal).
    pub version: u64,
    /// Batches fused into this map.
    pub frames_fused: u64,
    /// Frames handled in capture order: every frame below it is fused, refused or skipped. A
    /// lockstep planner waits for `next_frame >= frames_required`.
    pub next_frame: u64,
    /// Mission time of the last fused frame (0 for the prior).
    pub t_s: f64,
    pub rows: u64,
    pub cols: u64,
    pub resolution_m: f64,
    pub origin_m: [f64; 2],
    /// Batches fusion refused so far.
    pub rejected_batches: u64,
    /// Frames given up after `pipeline.gap_timeout_s` of waiting for them.
    pub skipped_frames: u64,
    /// Batches that arrived again after being handled (resends), dropped.
    pub duplicate_batches: u64,
    /// Fusion's incarnation: 0, +1 per restart.
    pub epoch: u64,
    /// Capture time of the newest fused frame (0 for the prior).
    pub capture_ns: u64,
    /// When the snapshot was sent, its payload already written (monotonic ns).
    pub published_ns: u64,
    /// Wall time fusion took to build the prior (s).
    pub prior_build_s: f64,
    /// A tiled map's rectangle of cells in the payload (a dense map's: the whole map).
    pub row: u64,
    pub col: u64,
    pub rect_rows: u64,
    pub rect_cols: u64,
}

/// The executor asks for plan `plan` from `start` once `frames_required` frames are fused.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("terrain_ipp::PlanRequest")]
pub struct PlanRequest {
    pub contract: u32,
    pub _reserved: u32,
    pub plan: u64,
    pub t_s: f64,
    pub start: [f64; 3],
    pub frames_required: u64,
    pub remaining_budget_s: f64,
}

/// A planner asks fusion for the dense mean and covariance of a window of a tiled map: cells
/// `row .. row + rows` by `col .. col + cols`, once `frames_required` frames are handled.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("terrain_ipp::WindowRequest")]
pub struct WindowRequest {
    pub contract: u32,
    pub _reserved: u32,
    /// The plan the window is for (echoed in the answer).
    pub plan: u64,
    pub frames_required: u64,
    pub row: u64,
    pub col: u64,
    pub rows: u64,
    pub cols: u64,
}

/// Fusion's answer to a [`WindowRequest`]; payload: the window's mean (w = rows x cols, the
/// window's cells row-major), then its covariance (w x w, row-major). A refused request is
/// answered with `rows` = `cols` = 0 and no values (fusion's log says why).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("terrain_ipp::WindowHeader")]
pub struct WindowHeader {
    pub contract: u32,
    pub _reserved: u32,
    pub plan: u64,
    /// The map's state: the version of the newest snapshot published, and its counters.
    pub snapshot_version: u64,
    pub frames_fused: u64,
    pub next_frame: u64,
    pub epoch: u64,
    pub row: u64,
    pub col: u64,
    pub rows: u64,
    pub cols: u64,
    /// Capture time of the newest fused frame (0 for the prior).
    pub capture_ns: u64,
    /// When the window was sent, its payload already written (monotonic ns).
    pub published_ns: u64,
}

/// Length of [`PlanHeader::note`].
pub const NOTE_BYTES: usize = 120;

/// Header of a plan; payload: waypoints (3 w), lattice waypoints (3 l), segment durations (s),
/// polynomial coefficients (s x 3 x coeffs, normalised time, as `Trajectory::coefficients`).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("terrain_ipp::PlanHeader")]
pub struct PlanHeader {
    pub contract: u32,
    /// 1: the mission ends with this plan (a coverage pattern spends the budget at once).
    pub last: u32,
    pub plan: u64,
    pub waypoints: u64,
    pub lattice_waypoints: u64,
    pub segments: u64,
    pub coeffs: u64,
    pub derivative: u64,
    /// Snapshot the plan was made on.
    pub snapshot_version: u64,
    /// Newest snapshot fusion had published when the plan was finished: larger than
    /// `snapshot_version` when the map moved on while the planner was evaluating.
    pub snapshot_newest: u64,
    pub evaluations: u64,
    pub lattice_evaluations: u64,
    pub objective: f64,
    pub lattice_objective: f64,
    pub gain: f64,
    pub precompute_s: f64,
    pub lattice_s: f64,
    pub optimise_s: f64,
    /// Wall time from request to publication (s).
    pub planning_s: f64,
    /// Capture time of the newest frame in the snapshot planned on (monotonic ns).
    pub snapshot_capture_ns: u64,
    /// When the plan was published.
    pub published_ns: u64,
    /// Set when a fallback plan was flown: why (UTF-8, zero-padded).
    pub note: [u8; NOTE_BYTES],
}

impl Default for PlanHeader {
    fn default() -> Self {
        Self {
            contract: CONTRACT_VERSION,
            last: 0,
            plan: 0,
            waypoints: 0,
            lattice_waypoints: 0,
            segments: 0,
            coeffs: 0,
            derivative: 0,
            snapshot_version: 0,
            snapshot_newest: 0,
            evaluations: 0,
            lattice_evaluations: 0,
            objective: f64::NAN,
            lattice_objective: f64::NAN,
            gain: f64::NAN,
            precompute_s: 0.0,
            lattice_s: 0.0,
            optimise_s: 0.0,
            planning_s: 0.0,
            snapshot_capture_ns: 0,
            published_ns: 0,
            note: [0; NOTE_BYTES],
        }
    }
}

impl PlanHeader {
    /// Payload length the header announces: 3 w + 3 l + s + 3 s c values; `None` when the counts
    /// overflow (no payload can be that long).
    pub fn checked_payload_len(&self) -> Option<usize> {
        let w = usize::try_from(self.waypoints).ok()?;
        let l = usize::try_from(self.lattice_waypoints).ok()?;
        let s = usize::try_from(self.segments).ok()?;
        let c = usize::try_from(self.coeffs).ok()?;
        let points = w.checked_add(l)?.checked_mul(3)?;
        let coefficients = s.checked_mul(3)?.checked_mul(c)?;
        points.checked_add(s)?.checked_add(coefficients)
    }

    /// Payload length the header announces; `usize::MAX` (longer than any payload) when the
    /// counts overflow.
    pub fn payload_len(&self) -> usize {
        self.checked_payload_len().unwrap_or(usize::MAX)
    }

    pub fn note_text(&self) -> Option<String> {
        let end = self.note.iter().position(|&b| b == 0).unwrap_or(NOTE_BYTES);
        (end > 0).then(|| String::from_utf8_lossy(&self.note[..end]).into_owned())
    }

    pub fn set_note(&mut self, text: &str) {
        self.note = [0; NOTE_BYTES];
        let mut end = text.len().min(NOTE_BYTES);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        self.note[..end].copy_from_slice(&text.as_bytes()[..end]);
    }
}

/// What an [`AckEvent`] acknowledges.
pub mod ack {
    /// The batch of `frame` is fused and journaled.
    pub const FUSED: u32 = 1;
    /// The batch of `frame` was refused (it will never be fused; resending cannot help).
    pub const REFUSED: u32 = 2;
    /// The batch of `frame` was handled before; this copy was dropped.
    pub const DUPLICATE: u32 = 3;
    /// Fusion's state (on start and when asked): every frame below `next_frame` is handled.
    pub const STATE: u32 = 4;
}

/// Fusion tells ingest what it has durably handled, so ingest can forget or resend batches.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("terrain_ipp::AckEvent")]
pub struct AckEvent {
    pub contract: u32,
    pub kind: u32,
    pub frame: u64,
    pub next_frame: u64,
    pub epoch: u64,
}

/// What a [`StatusEvent`] reports.
pub mod status {
    /// A plan was flown (to its end or cut by the budget): `plan`, `t_s` = its start,
    /// `value` = time flown, `frames` = frames captured so far.
    pub const PLAN_FLOWN: u32 = 1;
    /// The mission is over: `t_s` = mission time, `frames` = frames captured in all.
    pub const DONE: u32 = 2;
    /// The executor hovered waiting for a late plan (realtime): `plan` = the plan waited
    /// for, `value` = seconds.
    pub const HOVER: u32 = 3;
    /// A process (re)started: `role` = its [`Role`](crate::Role) code, `incarnation` = how many
    /// times it was started before (0 first), `frames` = where it resumes (ingest: next capture
    /// it needs; fusion: next frame; recorder: next frame report; planner: plans on record;
    /// executor: next frame); a recorder's `plan` = the first plan whose plan or end it lacks
    /// (0 from a recorder that does not say). Peers answer by resending what it may have
    /// missed: frame reports from `frames`, plans and plan statuses from `plan`.
    pub const STARTED: u32 = 4;
    /// The recorder wrote the run directory: everyone may exit.
    pub const FINISHED: u32 = 5;
    /// A plan was too fast for the vehicle's limits and is flown slowed down: `plan`, `value` =
    /// the factor its segment times were multiplied by (> 1).
    pub const PLAN_SLOWED: u32 = 6;
    /// A plan leaves the flight bounds and is not flown: `plan`, `t_s` = mission time, `value`
    /// = the plan's time at which it first leaves them.
    pub const PLAN_REFUSED: u32 = 7;
    /// The mission paused: `t_s` = mission time, `value` = the [`ending`](crate::ending) code
    /// of the cause (the pilot took the vehicle, or the link was lost).
    pub const PAUSED: u32 = 8;
    /// The mission resumed after a pause: `t_s` = mission time, `value` = seconds paused.
    pub const RESUMED: u32 = 9;
    /// The recorder holds every frame report below `frames` durably: fusion need not keep
    /// older ones for a replay (it compacts its journal at checkpoints).
    pub const RECORDED: u32 = 10;
    /// A reader of a tiled map's snapshots missed a version: fusion publishes the whole map.
    pub const MAP_WANTED: u32 = 11;
}

/// Why a mission ended: [`status::DONE`]'s `value` and [`ExecutorReport::ended`].
pub mod ending {
    /// The flight-time budget is spent (or the last plan flown).
    pub const BUDGET: u32 = 0;
    /// The pilot took the vehicle and did not give it back within `mavlink.resume_s`.
    pub const PILOT: u32 = 1;
    /// The link stayed lost longer than `mavlink.reconnect_s`.
    pub const LINK_LOST: u32 = 2;
    /// SIGINT or SIGTERM reached the executor.
    pub const INTERRUPTED: u32 = 3;

    /// The name written to `summary.json`.
    pub fn name(code: u32) -> Option<&'static str> {
        match code {
            BUDGET => Some("budget"),
            PILOT => Some("pilot"),
            LINK_LOST => Some("link-lost"),
            INTERRUPTED => Some("interrupted"),
            _ => None,
        }
    }
}

/// Where the vehicle was meant to be and where it said it was, at one setpoint.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("terrain_ipp::TrackingSample")]
pub struct TrackingSample {
    pub contract: u32,
    pub _reserved: u32,
    /// Sample number, 0, 1, ... (a resend carries the same one).
    pub sample: u64,
    pub plan: u64,
    /// Mission time (s).
    pub t_s: f64,
    /// x, y, altitude of the setpoint (m, map frame).
    pub planned: [f64; 3],
    /// x, y, altitude the vehicle reported at `t_s` (m, map frame).
    pub reported: [f64; 3],
}

/// Which executor flew: [`ExecutorReport::kind`].
pub mod executor_kind {
    pub const SIM: u32 = 0;
    pub const MAVLINK: u32 = 1;
    /// A folder of recorded images played at their timestamps.
    pub const IMAGES: u32 = 2;
}

/// The executor's account of the flight, sent before [`status::DONE`] (and again to a restarted
/// recorder). The link counters are zero for the simulated executor.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("terrain_ipp::ExecutorReport")]
pub struct ExecutorReport {
    pub contract: u32,
    /// [`executor_kind`].
    pub kind: u32,
    /// [`ending`].
    pub ended: u32,
    pub _reserved: u32,
    /// Mission time at the end (s).
    pub t_s: f64,
    /// Wall clock (UNIX ns) at mission time 0; 0 in simulated time.
    pub origin_unix_ns: u64,
    /// Tracking samples sent.
    pub tracking_samples: u64,
    /// Setpoints streamed (hold and plan).
    pub setpoints_sent: u64,
    /// Heartbeats heard from the autopilot.
    pub heartbeats: u64,
    /// Well-formed MAVLink frames received (any sender).
    pub frames_received: u64,
    /// Bytes that were not part of any frame.
    pub garbage_bytes: u64,
    /// Frames whose checksum was wrong.
    pub crc_errors: u64,
    /// Frames of messages outside the common and ardupilotmega dialects.
    pub unknown_messages: u64,
    /// Frames of known messages whose payload could not be decoded.
    pub malformed: u64,
    /// Position or attitude reports with a non-finite field.
    pub non_finite: u64,
    /// Frames from another system (or a non-autopilot component), ignored.
    pub foreign: u64,
    /// Times the link was lost.
    pub link_losses: u64,
    /// Times the pilot took the vehicle away.
    pub pilot_takeovers: u64,
    /// Camera trigger commands sent.
    pub camera_triggers: u64,
}

/// A mission event, or a process announcing itself; see [`status`] for what each field means
/// per kind.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("terrain_ipp::StatusEvent")]
pub struct StatusEvent {
    pub contract: u32,
    pub kind: u32,
    pub plan: u64,
    pub frames: u64,
    pub t_s: f64,
    pub value: f64,
    /// The sender's [`Role::code`].
    pub role: u32,
    pub _reserved: u32,
    /// The sender's incarnation: 0 the first time, +1 per restart.
    pub incarnation: u64,
}

impl StatusEvent {
    /// An event of `kind` from `role` (incarnation 0); fill in the rest with struct update.
    pub fn new(kind: u32, role: Role) -> Self {
        Self {
            contract: CONTRACT_VERSION,
            kind,
            role: role.code(),
            ..Self::default()
        }
    }

    /// The sender, if its role code is known.
    pub fn sender(&self) -> Option<Role> {
        Role::from_code(self.role)
    }
}
