//! **fusion**: owns the map. Builds the GP prior, validates every measurement batch and fuses
//! them in frame order, and after each one publishes a frame report (the mean and variances of
//! the cells the frame changed, and its measurements, for the recorder), a map snapshot (mean
//! and full covariance) written into loaned shared memory, and an acknowledgement to ingest.
//!
//! Supervised (`--state-dir`), every handled batch is appended to a journal before it is
//! acknowledged, and a checkpoint of mean and covariance replaces the last one every
//! `pipeline.checkpoint_every` fused frames. A restarted fusion loads the checkpoint, re-fuses
//! the journal's later records and carries on: every acknowledged batch is in the map exactly
//! once. It also replays frame reports from its journal to a restarted recorder.
//!
//! On a tiled map (`mapping.representation = "tiled"`) a snapshot is the mean and the variances
//! of the cells changed since the previous one (the whole map in a key frame: for the prior,
//! every `KEYFRAME_EVERY` versions, and when a process announces STARTED or asks with
//! MAP_WANTED), a planner's window request is answered with that window's dense covariance, and
//! no checkpoint is written: a restart re-fuses the whole journal.
//!
//! Subscribes `measurements`, `status` (and `window_request`); publishes `frames`, `snapshot`,
//! `ack`, `status` (and `window`).

use crate::convert::{measurements, shape};
use crate::durable::{LogWriter, read_log, read_state, write_state};
use iceoryx2::port::update_connections::UpdateConnections as _;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};
use terrain_config::Config;
use terrain_mapping::{CellRect, FieldMap, GaussianMap, Measurement, Par, field_map};
use terrain_msgs::{
    AckEvent, BatchHeader, CONTRACT_VERSION, FrameHeader, KEYFRAME_EVERY, MEASUREMENT_F64S,
    MapShape, Role, SnapshotHeader, StatusEvent, WindowHeader, WindowRequest, WireMeasurement, ack,
    check_window_request, decode_batch, measurement_f64s, measurement_from_f64s, snapshot_layout,
    status,
};
use terrain_node::bus::{Pub, Sub, slice_publisher, stream_publisher, subscriber};
use terrain_node::{CommonArgs, Flow, Node, Outcome, Process, monotonic_ns};

const ABOUT: &str =
    "Pipeline process: Kalman fusion of measurement batches; publishes map snapshots";
const LONG_ABOUT: &str = "Subscribes `measurements` and `status`; publishes \
                  `frames` (FrameHeader + the changed cells' mean and variances, and the \
                  measurements, after each fused batch), `snapshot` (SnapshotHeader + mean then \
                  covariance, history 1, safe overflow: subscribers always see the newest map and \
                  can never block fusion), `ack` and `status`. \
                  Batches are fused in frame order (later ones wait, up to \
                  pipeline.gap_timeout_s, for a missing one); a batch that breaks the contract \
                  (version, count, block outside the map, NaN value, variance <= 0) is refused \
                  whole, logged with the field and value, and counted; a batch seen before is \
                  dropped. With --state-dir: journal and checkpoints, restored on restart. \
                  On a tiled map a snapshot is the mean then the variances of the cells changed \
                  since the previous one (the whole map every KEYFRAME_EVERY versions, and on a \
                  process's STARTED or MAP_WANTED), and `window_request`s are answered on \
                  `window` (the window's mean, then its covariance).";

pub fn main_from(args: impl IntoIterator<Item = OsString>) -> ExitCode {
    terrain_node::main_common("terrain-fusion", ABOUT, LONG_ABOUT, args, run)
}

/// Kind tag of fusion's journal.
pub const JOURNAL_KIND: &[u8; 4] = b"FJRN";
/// Kind tag of fusion's checkpoint.
pub const CHECKPOINT_KIND: &[u8; 4] = b"FCKP";
pub const JOURNAL_FILE: &str = "journal.bin";
pub const CHECKPOINT_FILE: &str = "checkpoint.bin";
/// Batches held while waiting for a missing earlier frame; more are refused.
const MAX_HELD: usize = 4096;

/// One handled batch, as journaled.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum JournalRecord {
    /// Fused; with the mean and variances after it of the cells it changed, `rect` (row, col,
    /// rows, cols: the whole map when dense), replayed to a restarted recorder.
    Fused {
        frame: u64,
        plan: u64,
        t_s: f64,
        pose: [f64; 3],
        capture_ns: u64,
        update_s: f64,
        measurements: Vec<[f64; MEASUREMENT_F64S]>,
        /// Frames fused with this one.
        frames_fused: u64,
        rect: [u64; 4],
        mean: Vec<f64>,
        variances: Vec<f64>,
    },
    /// Refused; `in_sequence`: it was the next frame, which counts as handled.
    Refused { frame: u64, in_sequence: bool },
    /// Frames `from..to` never arrived within the gap timeout and were given up.
    Skipped { from: u64, to: u64 },
    /// First record of a compacted journal: the records after it are numbered from `first`
    /// (the ones before were dropped at a checkpoint).
    Compacted { first: u64 },
}

/// A journal as read: the records (without a compaction marker) and the number of the first.
struct Numbered {
    first: u64,
    records: Vec<JournalRecord>,
}

impl Numbered {
    fn from(mut records: Vec<JournalRecord>) -> Self {
        match records.first() {
            Some(JournalRecord::Compacted { first }) => {
                let first = *first;
                records.remove(0);
                Self { first, records }
            }
            _ => Self { first: 0, records },
        }
    }

    /// Records in all, counting the dropped ones.
    fn end(&self) -> u64 {
        self.first + self.records.len() as u64
    }
}

/// Counters that travel in every snapshot header.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Sequence {
    pub next_frame: u64,
    pub rejected: u64,
    pub skipped: u64,
    pub duplicates: u64,
    pub last_t: f64,
    pub last_capture_ns: u64,
}

/// Mean and full covariance after `journal_records` journal records.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Checkpoint {
    pub rows: u64,
    pub cols: u64,
    pub journal_records: u64,
    pub frames_fused: u64,
    pub measurements_fused: u64,
    pub snapshot_version: u64,
    pub sequence: Sequence,
    pub mean: Vec<f64>,
    pub cov: Vec<f64>,
}

struct Ports {
    frames: Pub<[f64], FrameHeader>,
    snapshots: Pub<[f64], SnapshotHeader>,
    acks: Pub<AckEvent>,
    /// Tiled maps only.
    windows: Option<WindowPorts>,
}

/// The planner's window requests and fusion's answers.
type WindowPorts = (Sub<WindowRequest>, Pub<[f64], WindowHeader>);

struct Fusion {
    map: FieldMap,
    /// Every cell's variance, kept up to date a frame's rectangle at a time.
    variances: Vec<f64>,
    /// The snapshot published last was the whole map.
    last_whole: bool,
    seq: Sequence,
    version: u64,
    epoch: u64,
    prior_build_s: f64,
    journal: Option<LogWriter>,
    /// Number of the journal file's first record; above 0 the file starts with a
    /// [`JournalRecord::Compacted`] marker (compaction always drops something).
    journal_first: u64,
    /// The recorder's durable watermark (RECORDED): frame reports below it need no replay.
    recorded: Option<u64>,
    checkpoint: Option<PathBuf>,
    since_checkpoint: u64,
    checkpoint_every: u64,
    fsync: bool,
}

impl Fusion {
    /// Publishes the next version of the map; on a tiled map, the cells of `changed` (those
    /// that changed since the previous version), or the whole map every [`KEYFRAME_EVERY`].
    fn snapshot(&mut self, ports: &Ports, changed: CellRect) -> anyhow::Result<()> {
        let whole = self.version.is_multiple_of(KEYFRAME_EVERY);
        let rect = if whole {
            CellRect::whole(&self.map.grid())
        } else {
            changed
        };
        self.publish_snapshot(ports, self.version, rect)?;
        self.version += 1;
        Ok(())
    }

    /// A tiled map's reader missed a version, or a process (re)started: the whole map again,
    /// as the version last published, unless that one was whole already (the newest sample is
    /// never dropped, and history hands it to a late reader).
    fn keyframe(&mut self, ports: &Ports) -> anyhow::Result<()> {
        if matches!(self.map, FieldMap::Tiled(_)) && self.version > 0 && !self.last_whole {
            let whole = CellRect::whole(&self.map.grid());
            self.publish_snapshot(ports, self.version - 1, whole)?;
        }
        Ok(())
    }

    fn publish_snapshot(
        &mut self,
        ports: &Ports,
        version: u64,
        rect: CellRect,
    ) -> anyhow::Result<()> {
        let grid = self.map.grid();
        let frames_fused = self.map.frames_fused();
        let gathered;
        let (layout, first, second, rect): (_, &[f64], &[f64], _) = match &mut self.map {
            FieldMap::Dense(m) => {
                let (mean, cov) = m.mean_and_covariance();
                (snapshot_layout::DENSE, mean, cov, CellRect::whole(&grid))
            }
            // A tiled map's covariance goes out by windows.
            FieldMap::Tiled(m) => {
                gathered = (
                    rect.gather(&m.mean, grid.cols),
                    rect.gather(&self.variances, grid.cols),
                );
                (snapshot_layout::TILED, &gathered.0, &gathered.1, rect)
            }
        };
        let k = first.len();
        let mut sample = ports.snapshots.loan_slice_uninit(k + second.len())?;
        *sample.user_header_mut() = SnapshotHeader {
            contract: CONTRACT_VERSION,
            layout,
            version,
            frames_fused,
            next_frame: self.seq.next_frame,
            t_s: self.seq.last_t,
            rows: grid.rows as u64,
            cols: grid.cols as u64,
            resolution_m: grid.resolution_m,
            origin_m: [grid.origin_x_m, grid.origin_y_m],
            rejected_batches: self.seq.rejected,
            skipped_frames: self.seq.skipped,
            duplicate_batches: self.seq.duplicates,
            epoch: self.epoch,
            capture_ns: self.seq.last_capture_ns,
            published_ns: 0,
            prior_build_s: self.prior_build_s,
            row: rect.row as u64,
            col: rect.col as u64,
            rect_rows: rect.rows as u64,
            rect_cols: rect.cols as u64,
        };
        let mut sample = sample.write_from_fn(|i| if i < k { first[i] } else { second[i - k] });
        // Stamped once the payload is written: readers measure the hand-over alone.
        sample.user_header_mut().published_ns = monotonic_ns();
        sample.send()?;
        terrain_node::wake_peers();
        self.last_whole = rect.cells() == grid.cells();
        Ok(())
    }

    /// Answers a planner's window request with the window's mean and dense covariance.
    fn window(&self, ports: &Ports, r: &WindowRequest) -> anyhow::Result<()> {
        let (FieldMap::Tiled(m), Some((_, windows))) = (&self.map, &ports.windows) else {
            return Ok(());
        };
        if !m.holds_covariance() {
            // Asked as the mission ended: no plan is flown any more, so none is answered (a
            // refusal would stop the planner).
            tracing::info!(
                "fusion: window request for plan {} dropped: the mission is over",
                r.plan
            );
            return Ok(());
        }
        let (origin, size) = (
            (r.row as usize, r.col as usize),
            (r.rows as usize, r.cols as usize),
        );
        let (mean, cov) = m.window(origin, size);
        let w = mean.len();
        let mut sample = windows.loan_slice_uninit(w + cov.len())?;
        *sample.user_header_mut() = WindowHeader {
            contract: CONTRACT_VERSION,
            _reserved: 0,
            plan: r.plan,
            // The snapshot of this state is the one published last.
            snapshot_version: self.version.saturating_sub(1),
            frames_fused: m.frames_fused,
            next_frame: self.seq.next_frame,
            epoch: self.epoch,
            row: r.row,
            col: r.col,
            rows: r.rows,
            cols: r.cols,
            capture_ns: self.seq.last_capture_ns,
            published_ns: 0,
        };
        let mut sample = sample.write_from_fn(|i| if i < w { mean[i] } else { cov[i - w] });
        sample.user_header_mut().published_ns = monotonic_ns();
        sample.send()?;
        terrain_node::wake_peers();
        tracing::info!(
            "fusion: window {} x {} at ({}, {}) for plan {} sent",
            r.rows,
            r.cols,
            r.row,
            r.col,
            r.plan
        );
        Ok(())
    }

    /// Tells the planner its window request was refused: a window of no cells.
    fn refuse_window(&self, ports: &Ports, r: &WindowRequest) -> anyhow::Result<()> {
        let Some((_, windows)) = &ports.windows else {
            return Ok(());
        };
        let sample = windows.loan_slice_uninit(0)?;
        let mut sample = sample.write_from_fn(|_| 0.0);
        *sample.user_header_mut() = WindowHeader {
            contract: CONTRACT_VERSION,
            plan: r.plan,
            row: r.row,
            col: r.col,
            published_ns: monotonic_ns(),
            ..WindowHeader::default()
        };
        sample.send()?;
        terrain_node::wake_peers();
        Ok(())
    }

    fn ack(&self, ports: &Ports, kind: u32, frame: u64) -> anyhow::Result<()> {
        ports.acks.send_copy(AckEvent {
            contract: CONTRACT_VERSION,
            kind,
            frame,
            next_frame: self.seq.next_frame,
            epoch: self.epoch,
        })?;
        terrain_node::wake_peers();
        Ok(())
    }

    fn journal(&mut self, record: &JournalRecord) -> anyhow::Result<()> {
        if let Some(j) = &mut self.journal {
            j.append(record)?;
        }
        Ok(())
    }

    fn refuse(&mut self, ports: &Ports, header: &BatchHeader, why: &str) -> anyhow::Result<()> {
        self.seq.rejected += 1;
        let in_sequence = header.frame == self.seq.next_frame;
        tracing::error!("fusion: refused batch (frame {}): {why}", header.frame);
        self.journal(&JournalRecord::Refused {
            frame: header.frame,
            in_sequence,
        })?;
        if in_sequence {
            self.seq.next_frame += 1;
        }
        self.ack(ports, ack::REFUSED, header.frame)?;
        // Subscribers count refusals too, so waiting on frames never hangs.
        self.snapshot(ports, CellRect::default())
    }

    /// Fuses the next frame: journal, frame report, snapshot, acknowledgement, checkpoint.
    fn fuse(
        &mut self,
        ports: &Ports,
        header: &BatchHeader,
        batch: &[WireMeasurement],
    ) -> anyhow::Result<()> {
        let tu = Instant::now();
        if let Err(e) = self.map.fuse(&measurements(batch)) {
            return self.refuse(ports, header, &e.to_string());
        }
        let update_s = tu.elapsed().as_secs_f64();
        self.seq.next_frame += 1;
        self.seq.last_t = header.t_s;
        self.seq.last_capture_ns = header.capture_ns;
        let rect = self.map.last_changed();
        let variances = self.map.variances_in(rect);
        let cols = self.map.grid().cols;
        rect.scatter(&variances, &mut self.variances, cols);
        let measurements: Vec<[f64; MEASUREMENT_F64S]> =
            batch.iter().map(measurement_f64s).collect();
        let record = JournalRecord::Fused {
            frame: header.frame,
            plan: header.plan,
            t_s: header.t_s,
            pose: header.pose,
            capture_ns: header.capture_ns,
            update_s,
            measurements,
            frames_fused: self.map.frames_fused(),
            rect: rect_words(rect),
            mean: rect.gather(self.map.mean(), cols),
            variances,
        };
        self.journal(&record)?;
        if abort_after_journal() == Some(header.frame) {
            tracing::warn!(
                "fusion: {ABORT_AFTER_JOURNAL_ENV} = {}: aborting before its report",
                header.frame
            );
            std::process::abort();
        }
        publish_report(ports, &record, self.map.grid().cells())?;
        self.snapshot(ports, rect)?;
        self.ack(ports, ack::FUSED, header.frame)?;
        self.since_checkpoint += 1;
        if self.since_checkpoint >= self.checkpoint_every {
            self.write_checkpoint()?;
        }
        tracing::debug!(
            "fusion: frame {} fused in {:.1} ms",
            header.frame,
            update_s * 1e3
        );
        Ok(())
    }

    /// Journal records in all, counting the ones compaction dropped.
    fn journal_end(&self) -> u64 {
        self.journal.as_ref().map_or(0, |j| {
            self.journal_first + j.records - u64::from(self.journal_first > 0)
        })
    }

    /// A dense map's checkpoint; a tiled map is restored from its journal alone (re-fusing a
    /// frame costs milliseconds, writing its blocks would cost more than the frames since).
    fn write_checkpoint(&mut self) -> anyhow::Result<()> {
        let journal_records = self.journal_end();
        let (Some(path), Some(_), FieldMap::Dense(map)) =
            (&self.checkpoint, &self.journal, &mut self.map)
        else {
            return Ok(());
        };
        let t0 = Instant::now();
        let grid = map.grid;
        let (frames_fused, measurements_fused) = (map.frames_fused, map.measurements_fused);
        let (mean, cov) = map.mean_and_covariance();
        let c = Checkpoint {
            rows: grid.rows as u64,
            cols: grid.cols as u64,
            journal_records,
            frames_fused,
            measurements_fused,
            snapshot_version: self.version,
            sequence: self.seq,
            mean: mean.to_vec(),
            cov: cov.to_vec(),
        };
        write_state(path, CHECKPOINT_KIND, &c, self.fsync)?;
        self.since_checkpoint = 0;
        // The record and its encoding were map-sized.
        terrain_node::memory::release_freed();
        tracing::debug!(
            "fusion: checkpoint after {} journal records in {:.0} ms",
            c.journal_records,
            t0.elapsed().as_secs_f64() * 1e3
        );
        self.compact_journal()
    }

    /// After a checkpoint, drops the journal records that neither a restore (they precede the
    /// checkpoint) nor a replay to the recorder (their frames are below its watermark) needs.
    /// Until the recorder has reported a watermark, everything stays.
    fn compact_journal(&mut self) -> anyhow::Result<()> {
        let end = self.journal_end();
        let (Some(journal), Some(watermark)) = (&mut self.journal, self.recorded) else {
            return Ok(());
        };
        let contents = read_log::<JournalRecord>(journal.path(), JOURNAL_KIND)?;
        let numbered = Numbered::from(contents.records);
        let needed = numbered
            .records
            .iter()
            .position(|r| matches!(r, JournalRecord::Fused { frame, .. } if *frame >= watermark))
            .map_or(end, |k| numbered.first + k as u64);
        if needed <= numbered.first {
            return Ok(());
        }
        let skip = (needed - numbered.first) as usize;
        let mut kept = Vec::with_capacity(1 + numbered.records.len() - skip);
        kept.push(JournalRecord::Compacted { first: needed });
        kept.extend(numbered.records.into_iter().skip(skip));
        journal.compact(&kept)?;
        self.journal_first = needed;
        tracing::debug!(
            "fusion: journal compacted to records {needed}..{end} ({} bytes)",
            journal.len_bytes()
        );
        Ok(())
    }
}

/// Fault injection for the recovery tests: fusion aborts right after journaling this frame,
/// before its frame report goes out (the narrowest window a crash can hit).
pub const ABORT_AFTER_JOURNAL_ENV: &str = "TERRAIN_IPP_FAULT_FUSION_ABORT_AFTER_JOURNAL";

fn abort_after_journal() -> Option<u64> {
    static FRAME: std::sync::OnceLock<Option<u64>> = std::sync::OnceLock::new();
    *FRAME.get_or_init(|| std::env::var(ABORT_AFTER_JOURNAL_ENV).ok()?.parse().ok())
}

/// A rectangle as journaled and sent: row, col, rows, cols.
fn rect_words(r: CellRect) -> [u64; 4] {
    [r.row, r.col, r.rows, r.cols].map(|v| v as u64)
}

fn publish_report(ports: &Ports, record: &JournalRecord, n: usize) -> anyhow::Result<()> {
    let JournalRecord::Fused {
        frame,
        plan,
        t_s,
        pose,
        capture_ns,
        update_s,
        measurements,
        frames_fused,
        rect,
        mean,
        variances,
    } = record
    else {
        return Ok(());
    };
    let k = mean.len();
    let len = 2 * k + MEASUREMENT_F64S * measurements.len();
    let mut report = ports.frames.loan_slice_uninit(len)?;
    *report.user_header_mut() = FrameHeader {
        contract: CONTRACT_VERSION,
        _reserved: 0,
        frame: *frame,
        plan: *plan,
        t_s: *t_s,
        pose: *pose,
        update_s: *update_s,
        cells: n as u64,
        measurements: measurements.len() as u64,
        capture_ns: *capture_ns,
        fused_ns: monotonic_ns(),
        frames_fused: *frames_fused,
        row: rect[0],
        col: rect[1],
        rows: rect[2],
        cols: rect[3],
    };
    report
        .write_from_fn(|i| {
            if i < k {
                mean[i]
            } else if i < 2 * k {
                variances[i - k]
            } else {
                let j = i - 2 * k;
                measurements[j / MEASUREMENT_F64S][j % MEASUREMENT_F64S]
            }
        })
        .send()?;
    terrain_node::wake_peers();
    Ok(())
}

/// Restores the map: the checkpoint if it is sound (otherwise the prior), then every later
/// journal record re-applied exactly as it was the first time.
fn restore(
    config: &Config,
    dir: &Path,
    fsync: bool,
) -> anyhow::Result<(FieldMap, Sequence, u64, Journal, f64)> {
    let t0 = Instant::now();
    let (journal, contents) =
        LogWriter::open::<JournalRecord>(&dir.join(JOURNAL_FILE), JOURNAL_KIND, fsync)?;
    let numbered = Numbered::from(contents.records);
    let (first, end) = (numbered.first, numbered.end());
    let records = numbered.records;
    let mut map = field_map(config, Par::Seq)?;
    let prior_build_s = t0.elapsed().as_secs_f64();
    let grid = map.grid();
    let n = grid.cells();
    let dense = matches!(map, FieldMap::Dense(_));
    let checkpoint = match read_state::<Checkpoint>(&dir.join(CHECKPOINT_FILE), CHECKPOINT_KIND) {
        // A tiled map writes none; one found is another config's.
        Ok(Some(_)) if !dense => {
            tracing::error!(
                "fusion: ignoring a dense map's checkpoint: this map is tiled; rebuilding from the prior and the whole journal"
            );
            None
        }
        Ok(Some(c))
            if c.rows == grid.rows as u64
                && c.cols == grid.cols as u64
                && c.mean.len() == n
                && c.cov.len() == n * n
                && (first..=end).contains(&c.journal_records) =>
        {
            Some(c)
        }
        Ok(Some(c)) => {
            tracing::error!(
                "fusion: ignoring checkpoint of a {} x {} map after {} journal records (map {} x {}, journal holds records {first}..{end}): rebuilding from the prior and the whole journal",
                c.rows,
                c.cols,
                c.journal_records,
                grid.rows,
                grid.cols,
            );
            None
        }
        Ok(None) => None,
        Err(e) => {
            tracing::error!(
                "fusion: ignoring checkpoint: {e:#}; rebuilding from the prior and the whole journal"
            );
            None
        }
    };
    if checkpoint.is_none() && first > 0 {
        anyhow::bail!(
            "{}: no usable checkpoint, and the journal was compacted (it starts at record {first}): the map cannot be rebuilt; remove the state folder to start the mission afresh",
            dir.display()
        );
    }
    let (mut seq, version, from) = match checkpoint {
        Some(c) => {
            let mut m = GaussianMap::new(grid, 0.0, c.cov).with_threads(config.mapping.threads);
            m.mean = c.mean;
            m.frames_fused = c.frames_fused;
            m.measurements_fused = c.measurements_fused;
            map = FieldMap::Dense(m);
            (
                c.sequence,
                c.snapshot_version,
                (c.journal_records - first) as usize,
            )
        }
        // The prior's snapshot was version 0.
        None => (Sequence::default(), 1, 0),
    };
    for (k, record) in records.iter().enumerate().skip(from) {
        let k = first + k as u64;
        match record {
            JournalRecord::Fused {
                frame,
                t_s,
                capture_ns,
                measurements,
                frames_fused,
                rect,
                mean,
                ..
            } => {
                let batch: Vec<Measurement> = measurements
                    .iter()
                    .map(|m| crate::convert::measurement(&measurement_from_f64s(m)))
                    .collect();
                map.fuse(&batch).map_err(|e| {
                    anyhow::anyhow!("journal record {k} (frame {frame}) does not fuse: {e}")
                })?;
                // As live: every fused frame was followed by a snapshot, which mirrors P.
                if let FieldMap::Dense(m) = &mut map {
                    m.covariance();
                }
                let changed = map.last_changed();
                if rect_words(changed) != *rect
                    || map.frames_fused() != *frames_fused
                    || changed.gather(map.mean(), grid.cols) != *mean
                {
                    anyhow::bail!(
                        "journal record {k} (frame {frame}): re-fusing gives another map than recorded (the changed cells, their mean, or the count of fused frames): the journal does not belong to this config"
                    );
                }
                seq.next_frame = frame + 1;
                seq.last_t = *t_s;
                seq.last_capture_ns = *capture_ns;
            }
            JournalRecord::Refused { in_sequence, .. } => {
                seq.rejected += 1;
                if *in_sequence {
                    seq.next_frame += 1;
                }
            }
            JournalRecord::Skipped { from, to } => {
                seq.skipped += to - from;
                seq.next_frame = *to;
            }
            JournalRecord::Compacted { .. } => {
                anyhow::bail!("journal record {k}: a compaction marker inside the journal")
            }
        }
    }
    tracing::info!(
        "fusion: restored {} frames ({} journal records, {} from the checkpoint) in {:.2} s; next frame {}",
        map.frames_fused(),
        end,
        first + from as u64,
        t0.elapsed().as_secs_f64(),
        seq.next_frame
    );
    let version = next_version(version, &records[from.min(records.len())..]);
    Ok((
        map,
        seq,
        version,
        Journal {
            writer: journal,
            first,
        },
        prior_build_s,
    ))
}

/// Fusion's journal as restored: its writer and the number of its first record.
struct Journal {
    writer: LogWriter,
    first: u64,
}

/// The snapshot version to publish next, from the one due when `records` began: a snapshot
/// followed each fused or refused batch, none a skipped gap.
fn next_version(due: u64, records: &[JournalRecord]) -> u64 {
    let published = records
        .iter()
        .filter(|r| !matches!(r, JournalRecord::Skipped { .. }))
        .count();
    due + published as u64
}

/// Replays the frame reports of journaled frames `from` onwards (for a restarted recorder).
fn replay_reports(ports: &Ports, dir: &Path, from: u64, n: usize) -> anyhow::Result<usize> {
    let contents = read_log::<JournalRecord>(&dir.join(JOURNAL_FILE), JOURNAL_KIND)?;
    let records = Numbered::from(contents.records).records;
    let oldest = records.iter().find_map(|r| match r {
        JournalRecord::Fused { frame, .. } => Some(*frame),
        _ => None,
    });
    if let Some(oldest) = oldest.filter(|o| *o > from) {
        tracing::warn!(
            "fusion: frame reports {from}..{oldest} are no longer in the journal (compacted below the recorder's watermark): not replayed"
        );
    }
    let mut sent = 0;
    for r in &records {
        if let JournalRecord::Fused { frame, .. } = r
            && *frame >= from
        {
            publish_report(ports, r, n)?;
            sent += 1;
        }
    }
    Ok(sent)
}

/// The fusion process: the map and its durable state, its ports, the batches that wait for an
/// earlier frame.
struct FusionProcess {
    f: Fusion,
    ports: Ports,
    batches: Sub<[WireMeasurement], BatchHeader>,
    shape: MapShape,
    held: BTreeMap<u64, (BatchHeader, Vec<WireMeasurement>)>,
    /// The window request waiting for the frames it requires.
    window_request: Option<WindowRequest>,
    /// A process asked for the whole map (STARTED, MAP_WANTED): sent once per step, however
    /// many asked meanwhile.
    keyframe_due: bool,
    /// Cells of the largest window the `window` service holds.
    window_cells: usize,
    gap_since: Option<Instant>,
    gap_timeout: Duration,
    grace: Duration,
}

pub fn run(common: &CommonArgs, config: &Config) -> anyhow::Result<Outcome> {
    let mut node = Node::open(Role::Fusion, common, config)?;
    let fsync = config.pipeline.fsync;
    let (map, seq, version, journal, prior_build_s) = open_map(config, node.state.as_deref())?;
    // A restore held the prior, the checkpoint and the journal at once.
    terrain_node::memory::release_freed();
    let n = map.grid().cells();
    let bus = &node.bus;
    let windows = match map {
        FieldMap::Dense(_) => None,
        FieldMap::Tiled(_) => Some((
            subscriber(&bus.window_requests()?, "window_request")?,
            slice_publisher(
                &bus.windows()?,
                "window",
                bus.sizing.max_len(terrain_msgs::Service::Window),
                true,
            )?,
        )),
    };
    let mut p = FusionProcess {
        shape: shape(&map.grid()),
        batches: subscriber(&bus.measurements()?, "measurements")?,
        ports: Ports {
            // Mean, variances and at most one measurement per cell.
            frames: slice_publisher(&bus.frames()?, "frames", (2 + MEASUREMENT_F64S) * n, true)?,
            snapshots: slice_publisher(
                &bus.snapshots()?,
                "snapshot",
                bus.sizing.max_len(terrain_msgs::Service::Snapshot),
                false,
            )?,
            acks: stream_publisher(&bus.acks()?, "ack")?,
            windows,
        },
        f: Fusion {
            variances: map.variances(),
            last_whole: false,
            map,
            seq,
            version,
            epoch: node.incarnation,
            prior_build_s,
            journal_first: journal.as_ref().map_or(0, |j| j.first),
            journal: journal.map(|j| j.writer),
            recorded: None,
            checkpoint: node.state.as_ref().map(|d| d.join(CHECKPOINT_FILE)),
            since_checkpoint: 0,
            checkpoint_every: config.pipeline.checkpoint_every,
            fsync,
        },
        held: BTreeMap::new(),
        window_request: None,
        keyframe_due: false,
        window_cells: node.bus.sizing.window_cells,
        gap_since: None,
        gap_timeout: Duration::from_secs_f64(config.pipeline.gap_timeout_s),
        grace: Duration::from_secs_f64(config.pipeline.startup_timeout_s),
    };
    // The whole map, whatever the version a restart continues from.
    p.f.snapshot(&p.ports, CellRect::whole(&p.f.map.grid()))?;
    p.f.ack(&p.ports, ack::STATE, 0)?;
    node.announce(p.f.seq.next_frame)?;
    tracing::info!(
        "fusion: prior of {n} cells built in {prior_build_s:.2} s, snapshot {} published",
        p.f.version - 1
    );
    let outcome = terrain_node::run(&mut node, &mut p)?;
    if outcome == Outcome::Done {
        p.close(&node)?;
    }
    Ok(outcome)
}

/// The map to start from: restored from the state folder (checkpoint and journal), or the
/// prior; with the sequence, the next snapshot version, the journal and the prior's build time.
#[allow(clippy::type_complexity)]
fn open_map(
    config: &Config,
    state: Option<&Path>,
) -> anyhow::Result<(FieldMap, Sequence, u64, Option<Journal>, f64)> {
    Ok(match state {
        Some(dir) => {
            let (m, s, v, j, p) = restore(config, dir, config.pipeline.fsync)?;
            (m, s, v, Some(j), p)
        }
        None => {
            let t0 = Instant::now();
            let m = field_map(config, Par::Seq)?;
            (m, Sequence::default(), 0, None, t0.elapsed().as_secs_f64())
        }
    })
}

impl FusionProcess {
    /// Once the mission is over and every frame handled, a tiled map's covariance blocks go: no
    /// plan is flown any more (a window asked for later is dropped), and the recorder is about to
    /// rebuild its own blocks, so the two maps are not held at once. The mean, and fusion's copy
    /// of the variances, stay for snapshots.
    fn release_when_done(&mut self, node: &Node) {
        if let FieldMap::Tiled(m) = &mut self.f.map
            && m.holds_covariance()
            && node
                .done()
                .is_some_and(|d| self.f.seq.next_frame >= d.frames)
        {
            let bytes = m.stored_bytes();
            m.release_covariance();
            terrain_node::memory::release_freed();
            tracing::info!(
                "fusion: mission over, every frame handled: {} MB of covariance blocks let go",
                bytes >> 20
            );
        }
    }

    /// The mission is over: the last checkpoint and the counts.
    fn close(&mut self, node: &Node) -> anyhow::Result<()> {
        let f = &mut self.f;
        if let Some(d) = node.done()
            && f.seq.next_frame < d.frames
        {
            tracing::warn!(
                "fusion: {} of {} batches arrived",
                f.seq.next_frame,
                d.frames
            );
        }
        f.write_checkpoint()?;
        tracing::info!(
            "fusion: {} frames fused, {} batches refused, {} skipped, {} duplicates dropped",
            f.map.frames_fused(),
            f.seq.rejected,
            f.seq.skipped,
            f.seq.duplicates
        );
        Ok(())
    }
}

impl Process for FusionProcess {
    fn on_status(&mut self, node: &Node, s: &StatusEvent) -> anyhow::Result<()> {
        // A process that (re)started, or a reader that missed a version, needs the whole map.
        if s.kind == status::MAP_WANTED
            || (s.kind == status::STARTED && s.sender() != Some(Role::Fusion))
        {
            self.keyframe_due = true;
        }
        match (s.kind, s.sender()) {
            (status::STARTED, Some(Role::Ingest)) => self.f.ack(&self.ports, ack::STATE, 0)?,
            (status::RECORDED, Some(Role::Recorder)) => self.f.recorded = Some(s.frames),
            (status::STARTED, Some(Role::Recorder)) => {
                // What a restarted recorder has is its watermark too.
                self.f.recorded = Some(s.frames);
                if let Some(dir) = &node.state {
                    let sent = replay_reports(&self.ports, dir, s.frames, self.shape.cells())?;
                    tracing::info!(
                        "fusion: replayed {sent} frame reports from frame {} to the restarted recorder",
                        s.frames
                    );
                }
            }
            _ => {}
        }
        Ok(())
    }

    fn step(&mut self, node: &mut Node) -> anyhow::Result<Flow> {
        self.release_when_done(node);
        let (f, ports) = (&mut self.f, &self.ports);
        while let Some(sample) = self.batches.receive()? {
            let header = *sample.user_header();
            let batch = match decode_batch(&header, sample.payload(), &self.shape) {
                Ok(b) => b.to_vec(),
                Err(e) => {
                    f.refuse(ports, &header, &e.to_string())?;
                    continue;
                }
            };
            drop(sample);
            if header.frame < f.seq.next_frame {
                f.seq.duplicates += 1;
                tracing::debug!("fusion: frame {} seen before, dropped", header.frame);
                f.ack(ports, ack::DUPLICATE, header.frame)?;
                continue;
            }
            if header.frame > f.seq.next_frame {
                if self.held.len() >= MAX_HELD && !self.held.contains_key(&header.frame) {
                    f.refuse(
                        ports,
                        &header,
                        &format!(
                            "{MAX_HELD} later frames already wait for frame {}",
                            f.seq.next_frame
                        ),
                    )?;
                } else {
                    self.held.insert(header.frame, (header, batch));
                    self.gap_since.get_or_insert_with(Instant::now);
                }
                continue;
            }
            f.fuse(ports, &header, &batch)?;
            self.gap_since = None;
        }
        // Frames that waited for this one, in order; a gap that outlived its timeout is skipped.
        loop {
            let next = f.seq.next_frame;
            if let Some((h, b)) = self.held.remove(&next) {
                f.fuse(ports, &h, &b)?;
                self.gap_since = None;
                continue;
            }
            let Some(&first) = self.held.keys().next() else {
                break;
            };
            if first < next {
                self.held.remove(&first);
                f.seq.duplicates += 1;
                continue;
            }
            if self
                .gap_since
                .is_some_and(|t| t.elapsed() > self.gap_timeout)
            {
                tracing::warn!(
                    "fusion: frames {next}..{first} never arrived within {:.1} s: skipped",
                    self.gap_timeout.as_secs_f64()
                );
                f.journal(&JournalRecord::Skipped {
                    from: next,
                    to: first,
                })?;
                f.seq.skipped += first - next;
                f.seq.next_frame = first;
                self.gap_since = None;
                continue;
            }
            break;
        }
        // The newest window request (a planner waits on one at a time), answered once the map
        // holds the frames it requires; a refused one is answered with an empty window.
        if let Some((requests, _)) = &ports.windows {
            while let Some(r) = requests.receive()? {
                let r = *r.payload();
                match check_window_request(&r, &self.shape, self.window_cells) {
                    // Sent again while it waits (the planner heard fusion restart): answered once.
                    Ok(()) if self.window_request == Some(r) => {}
                    Ok(()) => self.window_request = Some(r),
                    Err(e) => {
                        tracing::error!("fusion: refused window request: {e}");
                        f.refuse_window(ports, &r)?;
                    }
                }
            }
        }
        if let Some(r) = self.window_request
            && r.frames_required <= f.seq.next_frame
        {
            self.window_request = None;
            f.window(ports, &r)?;
        }
        // The last frame may have been fused just now.
        self.release_when_done(node);
        let (f, ports) = (&mut self.f, &self.ports);
        if std::mem::take(&mut self.keyframe_due) {
            f.keyframe(ports)?;
        }
        // Hands the newest snapshot (history 1) to subscribers that connected since.
        ports.snapshots.update_connections()?;
        Ok(Flow::Wait)
    }

    fn own_part_done(&self, node: &Node) -> bool {
        // DONE carries the number of captures; their batches may still be on the way via
        // ingest, and a capture that ingest refused never becomes a batch: give up after a while.
        node.done()
            .is_some_and(|d| self.f.seq.next_frame >= d.frames || d.since.elapsed() > self.grace)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fuses `frames` captures of the quick mission into a fusion with a state folder, with a
    /// checkpoint every `every` frames and a recorder `lag` frames behind.
    fn fly(dir: &Path, frames: u64, every: u64, lag: u64) -> Fusion {
        use terrain_sim::camera::Camera;
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let config = Config::load(&root.join("configs/quick.toml")).unwrap();
        let truth = terrain_sim::ground_truth::GroundTruth::from_config(&config, 5).unwrap();
        let mut camera = Camera::new(
            terrain_mapping::SensorModel::from_config(&config.sensor),
            config.sensor.noise_model,
            5,
        );
        let (journal, _) =
            LogWriter::open::<JournalRecord>(&dir.join(JOURNAL_FILE), JOURNAL_KIND, false).unwrap();
        let map = field_map(&config, Par::Seq).unwrap();
        let mut f = Fusion {
            variances: map.variances(),
            last_whole: false,
            map,
            seq: Sequence::default(),
            version: 1,
            epoch: 0,
            prior_build_s: 0.0,
            journal: Some(journal),
            journal_first: 0,
            recorded: None,
            checkpoint: Some(dir.join(CHECKPOINT_FILE)),
            since_checkpoint: 0,
            checkpoint_every: every,
            fsync: false,
        };
        let grid = f.map.grid();
        for frame in 0..frames {
            let x = 2.0 + (frame % 7) as f64 * 3.0;
            let batch = camera.capture(&grid, &truth.values, x, 10.0, 8.0 + (frame % 3) as f64);
            f.map.fuse(&batch).unwrap();
            f.seq.next_frame += 1;
            let record = JournalRecord::Fused {
                frame,
                plan: 0,
                t_s: frame as f64,
                pose: [x, 10.0, 8.0],
                capture_ns: frame,
                update_s: 0.0,
                measurements: batch
                    .iter()
                    .map(|m| measurement_f64s(&crate::convert::wire(m)))
                    .collect(),
                frames_fused: f.map.frames_fused(),
                rect: rect_words(f.map.last_changed()),
                mean: f.map.mean().to_vec(),
                variances: f.map.variances(),
            };
            f.journal(&record).unwrap();
            f.version += 1;
            f.recorded = frame.checked_sub(lag);
            f.since_checkpoint += 1;
            if f.since_checkpoint >= f.checkpoint_every {
                f.write_checkpoint().unwrap();
            }
        }
        f
    }

    fn frames_in(dir: &Path) -> Vec<u64> {
        let c = read_log::<JournalRecord>(&dir.join(JOURNAL_FILE), JOURNAL_KIND).unwrap();
        Numbered::from(c.records)
            .records
            .iter()
            .filter_map(|r| match r {
                JournalRecord::Fused { frame, .. } => Some(*frame),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn a_journal_compacted_at_every_checkpoint_still_restores_exactly() {
        let dir = std::env::temp_dir().join(format!("tipp-compact-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let mut f = fly(&dir, 40, 4, 6);
        // Only what a restore (after the last checkpoint) or a replay (from the recorder's
        // watermark, 39 - 6) needs is left: frames 33..40, not 40 frames.
        assert_eq!(frames_in(&dir), (33..40).collect::<Vec<u64>>());
        let config =
            Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/quick.toml"))
                .unwrap();
        let (restored, seq, version, journal, _) = restore(&config, &dir, false).unwrap();
        let (FieldMap::Dense(mut restored), FieldMap::Dense(map)) = (restored, &mut f.map) else {
            panic!("the quick config is dense");
        };
        assert_eq!(restored.mean, map.mean);
        assert_eq!(restored.covariance(), map.covariance());
        assert_eq!(seq, f.seq);
        assert_eq!(version, f.version);
        assert_eq!(journal.first, 33);
        assert_eq!(restored.frames_fused, 40);
        std::fs::remove_dir_all(&dir).unwrap();

        // Without a watermark from the recorder nothing is dropped.
        std::fs::create_dir_all(&dir).unwrap();
        let f = fly(&dir, 12, 4, u64::MAX);
        assert_eq!(frames_in(&dir), (0..12).collect::<Vec<u64>>());
        drop(f);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn restored_version_counts_the_snapshots_published_not_the_records() {
        let records = [
            JournalRecord::Refused {
                frame: 0,
                in_sequence: true,
            },
            JournalRecord::Skipped { from: 1, to: 3 },
            JournalRecord::Refused {
                frame: 9,
                in_sequence: false,
            },
        ];
        // Prior (0), then two refusals: 1 and 2 published, 3 is next.
        assert_eq!(next_version(1, &records), 3);
        assert_eq!(next_version(7, &records[1..2]), 7);
        assert_eq!(next_version(5, &[]), 5);
    }
}
