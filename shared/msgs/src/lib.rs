//! The pipeline's IPC contract: the payloads its processes exchange over iceoryx2 shared memory,
//! the service names, and the contract version; plus [`bus`], the one place where services are
//! opened, so every process (and every swapped-in replacement built on this crate) uses the same
//! quality-of-service settings.
//!
//! Every payload is `#[repr(C)]`, `ZeroCopySend`, named with an explicit `#[type_name]`, and its
//! header carries [`CONTRACT_VERSION`]: a process built from another contract is refused at the
//! first message with an error naming both versions.
//!
//! | service | payload | publisher -> subscribers |
//! |---|---|---|
//! | `capture` | [`CaptureEvent`] | executor -> ingest |
//! | `measurements` | [`BatchHeader`] + `[WireMeasurement]` | ingest -> fusion, recorder |
//! | `frames` | [`FrameHeader`] + `[f64]` (mean, variances) | fusion -> recorder |
//! | `snapshot` | [`SnapshotHeader`] + `[f64]` (mean, then covariance row-major) | fusion -> planner, executor, recorder |
//! | `plan_request` | [`PlanRequest`] | executor -> planner |
//! | `plan` | [`PlanHeader`] + `[f64]` (waypoints, lattice waypoints, segment durations, coefficients) | planner -> executor, recorder |
//! | `ack` | [`AckEvent`] | fusion -> ingest |
//! | `status` | [`StatusEvent`] | executor (mission events), every process (STARTED), recorder (FINISHED) -> everyone |
//!
//! Timestamps named `*_ns` are `CLOCK_MONOTONIC` nanoseconds ([`monotonic_ns`]): one clock for
//! every process of a machine, so a hop's latency is a difference of two of them.

pub mod bus;

use iceoryx2::prelude::ZeroCopySend;
use terrain_mapping::{Block, Grid, Measurement};

/// Bumped whenever a payload's layout or meaning changes.
pub const CONTRACT_VERSION: u32 = 2;

/// Service names, under one root that includes the contract version.
pub mod service {
    pub const ROOT: &str = "terrain-ipp/v2";
    pub const CAPTURE: &str = "terrain-ipp/v2/capture";
    pub const MEASUREMENTS: &str = "terrain-ipp/v2/measurements";
    pub const FRAMES: &str = "terrain-ipp/v2/frames";
    pub const SNAPSHOT: &str = "terrain-ipp/v2/snapshot";
    pub const PLAN_REQUEST: &str = "terrain-ipp/v2/plan_request";
    pub const PLAN: &str = "terrain-ipp/v2/plan";
    pub const ACK: &str = "terrain-ipp/v2/ack";
    pub const STATUS: &str = "terrain-ipp/v2/status";
}

/// `CLOCK_MONOTONIC` in nanoseconds: shared by every process of one machine.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe {
        libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts);
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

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
    /// When the camera fired ([`monotonic_ns`]).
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
    /// The capture's time, carried along ([`monotonic_ns`]).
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

impl From<&Measurement> for WireMeasurement {
    fn from(m: &Measurement) -> Self {
        Self {
            row: m.block.row as u32,
            col: m.block.col as u32,
            rows: m.block.rows as u32,
            cols: m.block.cols as u32,
            value: m.value,
            variance: m.variance,
        }
    }
}

/// Header of a fused frame's report to the recorder; payload: mean (n), variances (n), then
/// the frame's measurements, [`MEASUREMENT_F64S`] values each (row, col, rows, cols, value,
/// variance): everything the run directory needs about a frame, in one message that fusion
/// can replay from its journal.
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
    pub cells: u64,
    pub measurements: u64,
    pub capture_ns: u64,
    /// When the frame was fused ([`monotonic_ns`]).
    pub fused_ns: u64,
}

/// f64 values per measurement in a frame report.
pub const MEASUREMENT_F64S: usize = 6;

/// Header of a map snapshot; payload: mean (n) then the full covariance (n x n, row-major).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("terrain_ipp::SnapshotHeader")]
pub struct SnapshotHeader {
    pub contract: u32,
    pub _reserved: u32,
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
    /// When the snapshot was published ([`monotonic_ns`]).
    pub published_ns: u64,
    /// Wall time fusion took to build the prior (s).
    pub prior_build_s: f64,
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

/// Length of [`PlanHeader::note`].
pub const NOTE_BYTES: usize = 120;
/// Length of [`PlanHeader::to_words`].
pub const PLAN_HEADER_WORDS: usize = 20 + NOTE_BYTES / 8;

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
    /// Capture time of the newest frame in the snapshot planned on ([`monotonic_ns`]).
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

    /// The header as 64-bit words (f64 by their bits), for a process's durable plan log.
    pub fn to_words(&self) -> Vec<u64> {
        let mut w = vec![
            u64::from(self.contract) | (u64::from(self.last) << 32),
            self.plan,
            self.waypoints,
            self.lattice_waypoints,
            self.segments,
            self.coeffs,
            self.derivative,
            self.snapshot_version,
            self.snapshot_newest,
            self.evaluations,
            self.lattice_evaluations,
        ];
        w.extend(
            [
                self.objective,
                self.lattice_objective,
                self.gain,
                self.precompute_s,
                self.lattice_s,
                self.optimise_s,
                self.planning_s,
            ]
            .map(f64::to_bits),
        );
        w.extend([self.snapshot_capture_ns, self.published_ns]);
        w.extend(
            self.note
                .chunks_exact(8)
                .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes"))),
        );
        w
    }

    /// Inverse of [`PlanHeader::to_words`]; None if the word count is wrong.
    pub fn from_words(w: &[u64]) -> Option<Self> {
        if w.len() != PLAN_HEADER_WORDS {
            return None;
        }
        let f = |i: usize| f64::from_bits(w[i]);
        let mut note = [0u8; NOTE_BYTES];
        for (chunk, word) in note.chunks_exact_mut(8).zip(&w[20..]) {
            chunk.copy_from_slice(&word.to_le_bytes());
        }
        Some(Self {
            contract: w[0] as u32,
            last: (w[0] >> 32) as u32,
            plan: w[1],
            waypoints: w[2],
            lattice_waypoints: w[3],
            segments: w[4],
            coeffs: w[5],
            derivative: w[6],
            snapshot_version: w[7],
            snapshot_newest: w[8],
            evaluations: w[9],
            lattice_evaluations: w[10],
            objective: f(11),
            lattice_objective: f(12),
            gain: f(13),
            precompute_s: f(14),
            lattice_s: f(15),
            optimise_s: f(16),
            planning_s: f(17),
            snapshot_capture_ns: w[18],
            published_ns: w[19],
            note,
        })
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
    /// A process (re)started: `plan` = its [`role`](super::role) code, `frames` = where it
    /// resumes (ingest: next capture it needs; fusion: next frame; recorder: next frame report),
    /// `value` = its incarnation (0 first). Peers answer by resending what it may have missed.
    pub const STARTED: u32 = 4;
    /// The recorder wrote the run directory: everyone may exit.
    pub const FINISHED: u32 = 5;
}

/// Role codes of [`status::STARTED`].
pub mod role {
    pub const INGEST: u64 = 1;
    pub const FUSION: u64 = 2;
    pub const PLANNER: u64 = 3;
    pub const EXECUTOR: u64 = 4;
    pub const RECORDER: u64 = 5;

    pub fn name(code: u64) -> &'static str {
        match code {
            INGEST => "ingest",
            FUSION => "fusion",
            PLANNER => "planner",
            EXECUTOR => "executor",
            RECORDER => "recorder",
            _ => "unknown",
        }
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
}

/// A message that breaks the contract.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    #[error("{what}: contract version {got}, this process speaks {CONTRACT_VERSION}")]
    Contract { what: &'static str, got: u32 },
    #[error("{what}: header says {field} = {header} but the payload holds {payload}")]
    Length {
        what: &'static str,
        field: &'static str,
        header: u64,
        payload: usize,
    },
    #[error("{what}: {field} = {value}: {reason}")]
    Field {
        what: &'static str,
        field: String,
        value: String,
        reason: &'static str,
    },
    #[error(
        "snapshot: header says rows = {rows}, cols = {cols} and the payload holds {len} values; this map is {want_rows} x {want_cols} ({want_len} values: mean, then covariance)"
    )]
    SnapshotSize {
        rows: u64,
        cols: u64,
        len: usize,
        want_rows: usize,
        want_cols: usize,
        want_len: usize,
    },
    #[error(
        "frame report: header says cells = {cells}, measurements = {measurements} and the payload holds {len} values; this map has {want_cells} cells ({want_len} values: mean, variances, then 6 per measurement)"
    )]
    FrameSize {
        cells: u64,
        measurements: u64,
        len: usize,
        want_cells: usize,
        want_len: usize,
    },
    #[error(
        "plan: header says waypoints = {waypoints}, lattice_waypoints = {lattice_waypoints}, segments = {segments}, coeffs = {coeffs} but the payload holds {len} values (needs segments >= 1, coeffs >= 1 and 3 waypoints + 3 lattice_waypoints + segments + 3 segments coeffs values)"
    )]
    PlanLength {
        waypoints: u64,
        lattice_waypoints: u64,
        segments: u64,
        coeffs: u64,
        len: usize,
    },
}

pub fn check_contract(what: &'static str, got: u32) -> Result<(), WireError> {
    if got == CONTRACT_VERSION {
        Ok(())
    } else {
        Err(WireError::Contract { what, got })
    }
}

/// Checks a received batch against the map and converts it: header consistent, every block on
/// the map, values finite, variances finite and > 0. Nothing is accepted unless all is.
pub fn decode_batch(
    header: &BatchHeader,
    payload: &[WireMeasurement],
    grid: &Grid,
) -> Result<Vec<Measurement>, WireError> {
    const WHAT: &str = "measurement batch";
    check_contract(WHAT, header.contract)?;
    if header.count != payload.len() as u64 {
        return Err(WireError::Length {
            what: WHAT,
            field: "count",
            header: header.count,
            payload: payload.len(),
        });
    }
    let field = |name: String, value: String, reason| WireError::Field {
        what: WHAT,
        field: name,
        value,
        reason,
    };
    if !header.t_s.is_finite() {
        return Err(field("t_s".into(), header.t_s.to_string(), "not finite"));
    }
    if let Some(k) = header.pose.iter().position(|v| !v.is_finite()) {
        return Err(field(
            format!("pose[{k}]"),
            header.pose[k].to_string(),
            "not finite",
        ));
    }
    // Every block covers at least one cell: a camera frame never holds more blocks than the map
    // has cells. A larger batch is a fault (or an attack on fusion's time), not a measurement.
    if payload.len() > grid.cells() {
        return Err(field(
            "count".into(),
            payload.len().to_string(),
            "more measurements than the map has cells",
        ));
    }
    payload
        .iter()
        .enumerate()
        .map(|(i, w)| {
            measurement(
                WHAT,
                i,
                [w.row, w.col, w.rows, w.cols],
                w.value,
                w.variance,
                grid,
            )
        })
        .collect()
}

/// One measurement checked against the map: block on it, value finite, variance finite and > 0.
fn measurement(
    what: &'static str,
    i: usize,
    [row, col, rows, cols]: [u32; 4],
    value: f64,
    variance: f64,
    grid: &Grid,
) -> Result<Measurement, WireError> {
    let field = |name: String, value: String, reason| WireError::Field {
        what,
        field: name,
        value,
        reason,
    };
    let block = Block {
        row: row as usize,
        col: col as usize,
        rows: rows as usize,
        cols: cols as usize,
    };
    if !block.fits(grid) {
        return Err(field(
            format!("measurement[{i}].block"),
            format!("rows {row}+{rows} cols {col}+{cols}"),
            "outside the map",
        ));
    }
    if !value.is_finite() {
        return Err(field(
            format!("measurement[{i}].value"),
            value.to_string(),
            "not finite",
        ));
    }
    if !(variance.is_finite() && variance > 0.0) {
        return Err(field(
            format!("measurement[{i}].variance"),
            variance.to_string(),
            "must be finite and > 0",
        ));
    }
    Ok(Measurement {
        block,
        value,
        variance,
    })
}

/// Checks a snapshot against the map it should describe; returns (mean, covariance).
pub fn decode_snapshot<'a>(
    header: &SnapshotHeader,
    payload: &'a [f64],
    grid: &Grid,
) -> Result<(&'a [f64], &'a [f64]), WireError> {
    check_contract("snapshot", header.contract)?;
    let n = grid.cells();
    if header.rows != grid.rows as u64
        || header.cols != grid.cols as u64
        || payload.len() != n + n * n
    {
        return Err(WireError::SnapshotSize {
            rows: header.rows,
            cols: header.cols,
            len: payload.len(),
            want_rows: grid.rows,
            want_cols: grid.cols,
            want_len: n + n * n,
        });
    }
    Ok(payload.split_at(n))
}

/// A frame report's payload, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameParts<'a> {
    pub mean: &'a [f64],
    pub variances: &'a [f64],
    pub measurements: Vec<Measurement>,
}

/// Checks a frame report against the map: sizes, and every measurement as in [`decode_batch`].
pub fn decode_frame<'a>(
    header: &FrameHeader,
    payload: &'a [f64],
    grid: &Grid,
) -> Result<FrameParts<'a>, WireError> {
    const WHAT: &str = "frame report";
    check_contract(WHAT, header.contract)?;
    let n = grid.cells();
    let want = (header.measurements as usize)
        .checked_mul(MEASUREMENT_F64S)
        .and_then(|m| m.checked_add(2 * n));
    if header.cells != n as u64 || want != Some(payload.len()) {
        return Err(WireError::FrameSize {
            cells: header.cells,
            measurements: header.measurements,
            len: payload.len(),
            want_cells: n,
            want_len: want.unwrap_or(usize::MAX),
        });
    }
    let (mean, rest) = payload.split_at(n);
    let (variances, wire) = rest.split_at(n);
    let measurements = wire
        .chunks_exact(MEASUREMENT_F64S)
        .enumerate()
        .map(|(i, m)| {
            let mut coords = [0u32; 4];
            for (k, (c, name)) in coords
                .iter_mut()
                .zip(["row", "col", "rows", "cols"])
                .enumerate()
            {
                let v = m[k];
                if !(v.fract() == 0.0 && (0.0..=f64::from(u32::MAX)).contains(&v)) {
                    return Err(WireError::Field {
                        what: WHAT,
                        field: format!("measurement[{i}].{name}"),
                        value: v.to_string(),
                        reason: "not a cell index",
                    });
                }
                *c = v as u32;
            }
            measurement(WHAT, i, coords, m[4], m[5], grid)
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(FrameParts {
        mean,
        variances,
        measurements,
    })
}

/// The inverse of [`measurement_f64s`], for values this project wrote itself (a journal, an
/// outbox); values from the wire go through [`decode_frame`], which checks them.
pub fn measurement_from_f64s(m: &[f64; MEASUREMENT_F64S]) -> Measurement {
    Measurement {
        block: Block {
            row: m[0] as usize,
            col: m[1] as usize,
            rows: m[2] as usize,
            cols: m[3] as usize,
        },
        value: m[4],
        variance: m[5],
    }
}

/// A measurement as the [`MEASUREMENT_F64S`] values of a frame report.
pub fn measurement_f64s(m: &Measurement) -> [f64; MEASUREMENT_F64S] {
    [
        m.block.row as f64,
        m.block.col as f64,
        m.block.rows as f64,
        m.block.cols as f64,
        m.value,
        m.variance,
    ]
}

/// A plan's payload split into its parts.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanParts {
    pub waypoints: Vec<[f64; 3]>,
    pub lattice_waypoints: Vec<[f64; 3]>,
    pub durations_s: Vec<f64>,
    pub coefficients: Vec<f64>,
}

pub fn decode_plan(header: &PlanHeader, payload: &[f64]) -> Result<PlanParts, WireError> {
    const WHAT: &str = "plan";
    check_contract(WHAT, header.contract)?;
    if header.segments == 0
        || header.coeffs == 0
        || header.checked_payload_len() != Some(payload.len())
    {
        return Err(WireError::PlanLength {
            waypoints: header.waypoints,
            lattice_waypoints: header.lattice_waypoints,
            segments: header.segments,
            coeffs: header.coeffs,
            len: payload.len(),
        });
    }
    if let Some(i) = payload.iter().position(|v| !v.is_finite()) {
        return Err(WireError::Field {
            what: WHAT,
            field: format!("payload[{i}]"),
            value: payload[i].to_string(),
            reason: "not finite",
        });
    }
    let points = |s: &[f64]| s.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let w = 3 * header.waypoints as usize;
    let l = 3 * header.lattice_waypoints as usize;
    let s = header.segments as usize;
    Ok(PlanParts {
        waypoints: points(&payload[..w]),
        lattice_waypoints: points(&payload[w..w + l]),
        durations_s: payload[w + l..w + l + s].to_vec(),
        coefficients: payload[w + l + s..].to_vec(),
    })
}

/// Encodes plan parts in payload order.
pub fn encode_plan(parts: &PlanParts) -> Vec<f64> {
    let mut out = Vec::new();
    out.extend(parts.waypoints.iter().flatten());
    out.extend(parts.lattice_waypoints.iter().flatten());
    out.extend(&parts.durations_s);
    out.extend(&parts.coefficients);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> Grid {
        Grid {
            rows: 4,
            cols: 5,
            resolution_m: 1.0,
            origin_x_m: 0.0,
            origin_y_m: 0.0,
        }
    }

    fn header(count: u64) -> BatchHeader {
        BatchHeader {
            contract: CONTRACT_VERSION,
            frame: 3,
            t_s: 1.0,
            pose: [0.0, 0.0, 5.0],
            count,
            ..Default::default()
        }
    }

    fn good() -> WireMeasurement {
        WireMeasurement {
            row: 1,
            col: 2,
            rows: 2,
            cols: 2,
            value: 0.4,
            variance: 0.01,
        }
    }

    #[test]
    fn a_good_batch_decodes() {
        let b = decode_batch(&header(2), &[good(), good()], &grid()).unwrap();
        assert_eq!(b.len(), 2);
        assert_eq!(b[0].block.rows, 2);
    }

    #[test]
    fn bad_batches_name_the_field_and_value() {
        let g = grid();
        let cases: Vec<(BatchHeader, WireMeasurement, &str)> = vec![
            (
                header(1),
                WireMeasurement {
                    value: f64::NAN,
                    ..good()
                },
                "measurement[0].value = NaN",
            ),
            (
                header(1),
                WireMeasurement {
                    variance: -1.0,
                    ..good()
                },
                "measurement[0].variance = -1",
            ),
            (
                header(1),
                WireMeasurement {
                    variance: 0.0,
                    ..good()
                },
                "measurement[0].variance = 0",
            ),
            (
                header(1),
                WireMeasurement { row: 3, ..good() },
                "measurement[0].block",
            ),
            (
                BatchHeader {
                    contract: 99,
                    ..header(1)
                },
                good(),
                "contract version 99",
            ),
            (header(5), good(), "count = 5"),
            (
                BatchHeader {
                    pose: [0.0, f64::INFINITY, 1.0],
                    ..header(1)
                },
                good(),
                "pose[1] = inf",
            ),
        ];
        for (h, m, want) in cases {
            let e = decode_batch(&h, &[m], &g).unwrap_err().to_string();
            assert!(e.contains(want), "{e} lacks {want}");
        }
    }

    #[test]
    fn oversized_batches_are_refused() {
        let g = grid();
        let many = vec![good(); g.cells() + 1];
        let e = decode_batch(&header(many.len() as u64), &many, &g)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("count = 21: more measurements than the map has cells"),
            "{e}"
        );
        assert!(decode_batch(&header(20), &many[..20], &g).is_ok());
    }

    #[test]
    fn frame_reports_carry_their_measurements_and_are_checked() {
        let g = grid();
        let n = g.cells();
        let m = decode_batch(&header(1), &[good()], &g).unwrap();
        let mut payload = vec![0.5; 2 * n];
        payload.extend(measurement_f64s(&m[0]));
        let h = FrameHeader {
            contract: CONTRACT_VERSION,
            cells: n as u64,
            measurements: 1,
            ..Default::default()
        };
        let parts = decode_frame(&h, &payload, &g).unwrap();
        assert_eq!(parts.measurements, m);
        assert_eq!(measurement_from_f64s(&measurement_f64s(&m[0])), m[0]);
        assert_eq!(parts.mean.len(), n);
        let mut frac = payload.clone();
        frac[2 * n] = 1.5;
        let e = decode_frame(&h, &frac, &g).unwrap_err().to_string();
        assert!(e.contains("measurement[0].row = 1.5"), "{e}");
        let mut var = payload.clone();
        var[2 * n + 5] = 0.0;
        let e = decode_frame(&h, &var, &g).unwrap_err().to_string();
        assert!(e.contains("measurement[0].variance = 0"), "{e}");
        let long = FrameHeader {
            measurements: u64::MAX,
            ..h
        };
        assert!(decode_frame(&long, &payload, &g).is_err());
    }

    #[test]
    fn snapshots_of_the_wrong_size_are_refused() {
        let g = grid();
        let n = g.cells();
        let h = SnapshotHeader {
            contract: CONTRACT_VERSION,
            _reserved: 0,
            version: 1,
            frames_fused: 0,
            t_s: 0.0,
            rows: 4,
            cols: 5,
            resolution_m: 1.0,
            origin_m: [0.0, 0.0],
            rejected_batches: 0,
            prior_build_s: 0.0,
            ..Default::default()
        };
        let ok = vec![0.0; n + n * n];
        let (mean, cov) = decode_snapshot(&h, &ok, &g).unwrap();
        assert_eq!((mean.len(), cov.len()), (n, n * n));
        assert!(decode_snapshot(&h, &ok[1..], &g).is_err());
        let wrong = SnapshotHeader { rows: 5, ..h };
        let e = decode_snapshot(&wrong, &ok, &g).unwrap_err().to_string();
        assert!(e.contains("rows = 5, cols = 5"), "{e}");
    }

    #[test]
    fn plans_round_trip_and_notes_truncate_on_char_boundaries() {
        let parts = PlanParts {
            waypoints: vec![[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]],
            lattice_waypoints: vec![[1.0, 1.0, 1.0]],
            durations_s: vec![2.5],
            coefficients: (0..3 * 4).map(f64::from).collect(),
        };
        let mut h = PlanHeader {
            contract: CONTRACT_VERSION,
            last: 0,
            plan: 0,
            waypoints: 2,
            lattice_waypoints: 1,
            segments: 1,
            coeffs: 4,
            derivative: 2,
            snapshot_version: 0,
            snapshot_newest: 0,
            evaluations: 0,
            lattice_evaluations: 0,
            objective: 0.0,
            lattice_objective: 0.0,
            gain: 0.0,
            precompute_s: 0.0,
            lattice_s: 0.0,
            optimise_s: 0.0,
            planning_s: 0.0,
            note: [0; NOTE_BYTES],
            ..Default::default()
        };
        let payload = encode_plan(&parts);
        h.set_note("fallback: lattice");
        assert_eq!(PlanHeader::from_words(&h.to_words()), Some(h));
        h.note = [0; NOTE_BYTES];
        assert_eq!(decode_plan(&h, &payload).unwrap(), parts);
        assert!(decode_plan(&h, &payload[1..]).is_err());
        assert_eq!(h.note_text(), None);
        h.set_note(&"é".repeat(100));
        assert!(h.note_text().unwrap().chars().all(|c| c == 'é'));
    }
}
