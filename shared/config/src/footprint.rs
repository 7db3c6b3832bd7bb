//! What a config needs of the machine, estimated before anything is allocated: memory (process
//! heaps and iceoryx2 shared memory) and disk (state folder and run directory). Pure arithmetic
//! on the config; the caller supplies the shared-memory segments (the bus knows its QoS) and
//! compares the result with what the machine has ([`Footprint::check`]).
//!
//! The dominant term is the covariance: n^2 f64 for n = `grid.rows` x `grid.cols` cells. The
//! copies of it each process holds at its peak are counted in [`copies`]; docs/PERFORMANCE.md
//! gives the whole formula.

use std::fmt;

use crate::Config;

/// Bytes of one f64.
const F64: u128 = 8;
/// Code, stacks, allocator slack and small buffers of one process besides what is counted.
pub const PROCESS_BASE_BYTES: u128 = 24 << 20;
/// Plots, CSVs and summaries of a run directory besides the arrays and per-frame rows.
const RUN_DIR_BASE_BYTES: u128 = 8 << 20;
/// One row of measurements.csv (frame, cell block, value, variance, pose), bytes.
const MEASUREMENT_ROW_BYTES: u128 = 96;
/// The planner's pre-summed boxes are built only while they stay below this (objective/gain.rs).
const PLANNER_BOXES_MAX_BYTES: u128 = 256 << 20;

/// How many n x n f64 matrices a process holds at its peak.
pub mod copies {
    /// Fusion: the covariance; writing a checkpoint copies it into the record, encodes it and
    /// frames the encoding (restoring holds the file, the decoded record and the prior: fewer).
    pub const FUSION: u128 = 4;
    /// A planner: its copy of the snapshot's covariance, Q = P D_I P and the columns it is made
    /// of, and the interleaved (P, Q) pairs of the gain (two values per cell pair).
    pub const PLANNER: u128 = 5;
    /// A planner's pre-summed boxes (two interleaved n x n pairs) when they fit their cap.
    pub const PLANNER_BOXES: u128 = 4;
    /// The recorder: the final map it copies out of shared memory, and the map of `sim`.
    pub const MAP: u128 = 1;
}

/// Which command the estimate is for: they run different processes and write different files.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Workload {
    /// `mission`: the five pipeline processes, shared memory, the state folder, a run directory.
    Mission,
    /// `sim`: one process (map, planner, recorder) and a run directory.
    Sim,
    /// `survey`: one process fusing given poses (no planner) and a run directory.
    Survey { frames: u64 },
    /// `bench`: `jobs` simulated missions at once, `runs` run directories in all.
    Bench { jobs: u64, runs: u64 },
    /// `stress`: fusion, ingest, the planner and `probes` snapshot holders, no run directory
    /// beyond CSVs and plots.
    Stress { probes: u64 },
}

/// An iceoryx2 publisher's quality of service, as far as it sizes the data segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    pub max_subscribers: u64,
    pub subscriber_buffer: u64,
    pub subscriber_borrowed: u64,
    pub history: u64,
    pub publisher_loans: u64,
    /// A full buffer drops its oldest sample (the snapshot) instead of making the publisher wait.
    pub safe_overflow: bool,
}

impl Qos {
    /// Samples reserved per publisher. iceoryx2's worst case: every subscriber may hold a full
    /// buffer and its borrowed samples, the history keeps its own, the publisher its loans.
    /// Under safe overflow every buffer holds the newest samples sent, the same ones the
    /// history keeps, so the buffers need only `max(buffer, history)` samples between them and
    /// the bus's publishers reserve just that ([`Qos::safe_overflow_samples`]).
    pub fn samples(&self) -> u64 {
        if self.safe_overflow {
            self.safe_overflow_samples()
        } else {
            self.worst_case_samples()
        }
    }

    /// iceoryx2's own count, what it reserves unless told otherwise.
    pub fn worst_case_samples(&self) -> u64 {
        self.max_subscribers * (self.subscriber_buffer + self.subscriber_borrowed)
            + self.history
            + self.publisher_loans
    }

    /// Distinct samples in use at once under safe overflow: the newest `max(buffer, history)`
    /// sent, every subscriber's borrowed samples and the publisher's loans.
    pub fn safe_overflow_samples(&self) -> u64 {
        (self.subscriber_buffer.max(self.history)
            + self.max_subscribers * self.subscriber_borrowed
            + self.publisher_loans)
            .min(self.worst_case_samples())
    }
}

/// One service's data segments: each publisher reserves `qos.samples()` chunks of
/// `chunk_bytes` (virtual: tmpfs pages exist only once written).
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    pub service: String,
    pub publishers: u64,
    pub qos: Qos,
    /// One sample: iceoryx2's header, the user header and the payload, aligned.
    pub chunk_bytes: u64,
    /// Subscribers connected during the run (not the maximum the service allows).
    pub subscribers: u64,
    /// Bytes a publisher writes into one chunk at most (headers included).
    pub written_bytes: u64,
}

/// Bookkeeping the pool allocator keeps per chunk (its free-list index).
pub const SEGMENT_CHUNK_OVERHEAD: u128 = 4;

/// The pool allocator's own header at the start of each data segment.
pub const SEGMENT_HEADER_BYTES: u128 = 150;

/// tmpfs allocates shared memory a page at a time.
const PAGE: u128 = 4096;

impl Segment {
    /// The data segments' size: what iceoryx2 reserves (the files in /dev/shm).
    pub fn bytes(&self) -> u128 {
        self.publishers as u128
            * (self.qos.samples() as u128 * (self.chunk_bytes as u128 + SEGMENT_CHUNK_OVERHEAD)
                + SEGMENT_HEADER_BYTES)
    }

    /// What can become resident: the pool hands the most recently freed chunk out first, so
    /// only the chunks in use at once are ever written: [`Qos::samples`] counted with the
    /// connected subscribers instead of the most allowed; each to its written pages.
    pub fn resident_bytes(&self) -> u128 {
        let q = Qos {
            max_subscribers: self.subscribers,
            ..self.qos
        };
        let in_use = q.samples().min(self.qos.samples());
        let (chunk, written) = (self.chunk_bytes as u128, self.written_bytes as u128);
        let pages = if written >= chunk {
            // Whole chunks, side by side.
            (in_use as u128 * chunk).div_ceil(PAGE)
        } else {
            // The start of each chunk, which may straddle one more page.
            in_use as u128 * (written.div_ceil(PAGE) + 1)
        };
        self.publishers as u128 * pages * PAGE
    }
}

/// One term of an estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    pub what: String,
    pub bytes: u128,
}

fn part(what: impl Into<String>, bytes: u128) -> Part {
    Part {
        what: what.into(),
        bytes,
    }
}

/// Where the bytes go: memory (heaps plus the shared memory written), the shared memory
/// reserved (address space and /dev/shm files) and written (it has to fit /dev/shm), and the
/// two folders written.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Footprint {
    pub memory: Vec<Part>,
    pub shared_memory: Vec<Part>,
    pub shared_resident: Vec<Part>,
    pub state_dir: Vec<Part>,
    pub run_dir: Vec<Part>,
}

/// Sum of a list of parts.
pub fn total(parts: &[Part]) -> u128 {
    parts.iter().map(|p| p.bytes).sum()
}

/// Measurements one capture yields at most, whatever the altitude (a MAVLink vehicle may report
/// any): per resolution band, the footprint at the band's top (the whole map for the highest,
/// unbounded band) tiled by the band's downsampling factor, as `SensorModel::capture_blocks`
/// tiles it. Without downsampling this is the cells seen; it never exceeds the map's cells.
pub fn cells_per_frame(cfg: &Config) -> u128 {
    measurements_below(cfg, None)
}

/// Measurements one capture yields at most when no capture is above `ceiling` (m): where the
/// planners place every capture, the flight box's top. `None`: any altitude.
pub fn measurements_below(cfg: &Config, ceiling: Option<f64>) -> u128 {
    let (rows, cols) = (cfg.grid.rows as u128, cfg.grid.cols as u128);
    let res = cfg.grid.resolution_m;
    // `SensorModel::footprint_edges`: ceil(2 h tan(fov / 2) / res), made odd; clipped to the map.
    let edge = |h: f64, fov_deg: f64, cells: u128| {
        let e = (2.0 * h * (fov_deg.to_radians() / 2.0).tan() / res).ceil();
        // Saturating float-to-int: a huge footprint is capped by the map below.
        let e = e.max(1.0) as u128;
        let e = if e.is_multiple_of(2) {
            e.saturating_add(1)
        } else {
            e
        };
        e.min(cells)
    };
    let blocks = |top: Option<f64>, factor: usize| {
        let f = factor.max(1) as u128;
        let (r, c) = match top {
            Some(h) => (
                edge(h, cfg.sensor.fov_y_deg, rows),
                edge(h, cfg.sensor.fov_x_deg, cols),
            ),
            None => (rows, cols),
        };
        r.div_ceil(f) * c.div_ceil(f)
    };
    let envelopes = &cfg.sensor.envelopes;
    let cap = |top: Option<f64>| match (top, ceiling) {
        (Some(t), Some(c)) => Some(t.min(c)),
        (t, c) => t.or(c),
    };
    // Below the first envelope: full resolution up to its altitude (or at any altitude).
    let mut most = blocks(cap(envelopes.first().map(|e| e.above_altitude_m)), 1);
    for (i, e) in envelopes.iter().enumerate() {
        // A band that starts at or above the ceiling holds no capture.
        if ceiling.is_some_and(|c| e.above_altitude_m >= c) {
            break;
        }
        let top = envelopes.get(i + 1).map(|next| next.above_altitude_m);
        most = most.max(blocks(cap(top), e.downsample));
    }
    most.min(rows * cols)
}

/// Captures of one mission: the budget at the camera rate (plus the first).
pub fn frames(cfg: &Config) -> u128 {
    // Less a hair so 200 s at 0.15 Hz is 30 frames, not 31 from rounding.
    (cfg.flight.budget_s * cfg.flight.camera_rate_hz - 1e-9)
        .ceil()
        .max(0.0) as u128
        + 1
}

/// What a tiled map takes after `frames` captures (docs/LARGE-FIELDS.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TiledBytes {
    /// Blocks the captures can touch (each the tiles within the band of a footprint at the
    /// highest altitude), never more than the whole field's (nor, for captures kept to the
    /// flight box, the box's).
    pub touched: u128,
    /// The prior's representative blocks.
    pub prior: u128,
    /// Block slots, per-cell vectors and one update's buffers.
    pub bookkeeping: u128,
    /// `map_cov_index.npy`.
    pub index_file: u128,
}

impl TiledBytes {
    pub fn memory(&self) -> u128 {
        self.touched + self.prior + self.bookkeeping
    }

    /// `map_cov_blocks.npy`.
    pub fn blocks_file(&self) -> u128 {
        self.touched + self.prior
    }
}

/// The tiled map of `cfg` after `frames` captures anywhere on the field.
pub fn tiled_map_bytes(cfg: &Config, frames: u128) -> TiledBytes {
    tiled_bytes(cfg, frames, false)
}

/// The same when every capture is taken inside the flight box, as the planners' are (`sim`, and
/// `mission` with the simulated vehicle): recorded images and an autopilot's reported poses
/// may lie anywhere.
pub fn tiled_map_bytes_in_box(cfg: &Config, frames: u128) -> TiledBytes {
    tiled_bytes(cfg, frames, true)
}

/// As terrain_mapping::tiled: tiles d apart have nearest cells (|d| - 1) tile + 1 apart.
fn tile_gap(tile: u128, d: u128) -> f64 {
    if d == 0 {
        0.0
    } else {
        ((d - 1) * tile + 1) as f64
    }
}

/// The tiled map's tile edge and the band's reach in tiles (never past the field).
fn tile_reach(cfg: &Config) -> (u128, u128) {
    let tile = cfg.mapping.tile() as u128;
    let band = cfg.mapping.band(cfg.gp.length_scale_m) / cfg.grid.resolution_m;
    let (rows, cols) = (cfg.grid.rows as u128, cfg.grid.cols as u128);
    let widest = rows
        .div_ceil(tile)
        .max(cols.div_ceil(tile))
        .saturating_sub(1);
    let reach = (0..=widest)
        .take_while(|&d| tile_gap(tile, d) <= band)
        .last()
        .unwrap_or(0);
    (tile, reach)
}

/// Cells a footprint spans along its wider side at altitude `h`, plus one for straddling.
fn footprint_edge(cfg: &Config, h: f64) -> u128 {
    let f = &cfg.sensor;
    (2.0 * h * (f.fov_x_deg.max(f.fov_y_deg).to_radians() / 2.0).tan() / cfg.grid.resolution_m)
        .ceil()
        .max(1.0) as u128
        + 1
}

/// Cells whose mean and variance one frame changes at most, as its frame report and journal
/// record carry them: a dense map's every cell; on a tiled map the tiles a footprint at the top
/// of the flight box spans, and the band's reach around them, within the map.
pub fn changed_cells_per_frame(cfg: &Config) -> u128 {
    let (rows, cols) = (cfg.grid.rows as u128, cfg.grid.cols as u128);
    if cfg.mapping.representation != crate::Representation::Tiled {
        return rows * cols;
    }
    let (tile, reach) = tile_reach(cfg);
    let tiles = footprint_edge(cfg, cfg.flight.altitude_max_m).div_ceil(tile) + 1 + 2 * reach;
    (tiles * tile).min(rows) * (tiles * tile).min(cols)
}

fn tiled_bytes(cfg: &Config, frames: u128, in_box: bool) -> TiledBytes {
    let band = cfg.mapping.band(cfg.gp.length_scale_m) / cfg.grid.resolution_m;
    let (tile, reach) = tile_reach(cfg);
    let gap = |d: u128| tile_gap(tile, d);
    let (rows, cols) = (cfg.grid.rows as u128, cfg.grid.cols as u128);
    let (trows, tcols) = (rows.div_ceil(tile), cols.div_ceil(tile));
    // The stored half of the kept offsets (dr > 0, or dr = 0 and dc >= 0), and how many tile
    // pairs of the field each joins.
    let (mut half, mut pairs) = (0u128, 0u128);
    for a in 0..=reach {
        for b in 0..=reach {
            if gap(a).hypot(gap(b)) > band {
                continue;
            }
            let here = trows.saturating_sub(a) * tcols.saturating_sub(b);
            let signs = if a > 0 && b > 0 { 2 } else { 1 };
            half += signs;
            pairs += signs * here;
        }
    }
    let block = (tile * tile).pow(2) * F64;
    let field = pairs * block;
    let f = &cfg.sensor;
    let edge_at = |h: f64| footprint_edge(cfg, h);
    let top = cfg.flight.altitude_max_m;
    let edge = edge_at(top);
    // Measurements of the largest capture: at the top, or just below an envelope's altitude.
    let most = f
        .envelopes
        .iter()
        .map(|e| e.above_altitude_m)
        .filter(|&h| h <= top)
        .chain([top])
        .map(|h| {
            let down = f
                .envelopes
                .iter()
                .rev()
                .find(|e| h > e.above_altitude_m)
                .map_or(1, |e| e.downsample.max(1)) as u128;
            edge_at(h).div_ceil(down).pow(2)
        })
        .max()
        .unwrap_or(1);
    let window = (edge.div_ceil(tile) + 1 + 2 * reach).pow(2);
    // Captures within the flight box: its tiles, a footprint and the band around them, and a
    // tile more on each side.
    let span_tiles = |span_m: f64, tiles: u128| {
        let cells = (span_m.max(0.0) / cfg.grid.resolution_m).ceil() as u128 + edge;
        (cells.div_ceil(tile) + 3 + 2 * reach).min(tiles)
    };
    let flight = &cfg.flight;
    let box_tiles = span_tiles(flight.x_max_m - flight.x_min_m, tcols)
        * span_tiles(flight.y_max_m - flight.y_min_m, trows);
    let reachable = if in_box {
        field.min(box_tiles * half * block)
    } else {
        field
    };
    let touched = reachable.min(frames.saturating_mul(window * half * block));
    let rep = |t: u128| t.min(2 * (reach + 1) + 1);
    let prior = rep(trows) * rep(tcols) * half * block;
    // Mean and variances twice over (the map's, a frame's metrics); a slot per kept pair; one
    // update's P H^T over its window.
    let bookkeeping = 4 * rows * cols * F64 + pairs * 16 + window * tile * tile * most * F64;
    TiledBytes {
        touched,
        prior,
        bookkeeping,
        index_file: pairs * 5 * 8 + 128,
    }
}

/// One fused frame in fusion's journal: the mean and variances after it of the cells it changed
/// and its measurements (six f64 each).
pub fn journal_frame_bytes(cfg: &Config) -> u128 {
    journal_record_bytes(cfg, cells_per_frame(cfg))
}

/// The same for a frame of at most `measurements` measurements.
fn journal_record_bytes(cfg: &Config, measurements: u128) -> u128 {
    (2 * changed_cells_per_frame(cfg) + 6 * measurements) * F64 + 96
}

/// Frames behind the newest a compacted log may still hold: the ones since the last
/// checkpoint, and the recorder's lag (it confirms every frame it records, so a few).
pub fn journal_window(cfg: &Config) -> u128 {
    2 * cfg.pipeline.checkpoint_every as u128 + 64
}

/// One frame in the recorder's journal (its metrics, pose, timings and where its measurement
/// rows are) and in the executor's capture, status and tracking logs.
pub const RECORD_FRAME_BYTES: u128 = 512;

impl Footprint {
    /// The estimate of `cfg` under `workload`; `segments`: the shared memory the pipeline's
    /// publishers reserve at this grid (ignored by the single-process commands).
    pub fn estimate(cfg: &Config, workload: Workload, segments: &[Segment]) -> Self {
        let n = cfg.cells() as u128;
        let tiled = cfg.mapping.representation == crate::Representation::Tiled;
        let frames_n = match workload {
            Workload::Survey { frames } => frames as u128,
            _ => frames(cfg),
        };
        // The planners' captures stay in the flight box; images and autopilots need not.
        let in_box = match workload {
            Workload::Sim => true,
            Workload::Mission => cfg.executor.kind == crate::ExecutorKind::Sim,
            _ => false,
        };
        let tiled_bytes = tiled_bytes(cfg, frames_n, in_box);
        // Measurements per capture: in the box, at most those seen from its top.
        let per_capture = if in_box {
            measurements_below(cfg, Some(cfg.flight.altitude_max_m))
        } else {
            cells_per_frame(cfg)
        };
        let journal_frame = journal_record_bytes(cfg, per_capture);
        let tiled_memory = tiled_bytes.memory();
        let cov = n * n * F64;
        let planner_boxes = if 2 * cov * 2 <= PLANNER_BOXES_MAX_BYTES {
            copies::PLANNER_BOXES * cov
        } else {
            0
        };
        let planner = copies::PLANNER * cov + planner_boxes;
        let run_dir = |runs: u128| {
            vec![
                if tiled {
                    part(
                        "map_cov_blocks.npy and map_cov_index.npy",
                        runs * (tiled_bytes.blocks_file() + 128 + tiled_bytes.index_file),
                    )
                } else {
                    part("map_cov.npy", runs * (cov + 128))
                },
                part(
                    "per-frame CSV rows",
                    runs * frames_n * per_capture * MEASUREMENT_ROW_BYTES,
                ),
                part("plots and summaries", runs * RUN_DIR_BASE_BYTES),
            ]
        };
        let shm: Vec<Part> = segments
            .iter()
            .map(|s| part(format!("shared memory `{}`", s.service), s.bytes()))
            .collect();
        let resident: Vec<Part> = segments
            .iter()
            .map(|s| {
                part(
                    format!("shared memory `{}` written", s.service),
                    s.resident_bytes(),
                )
            })
            .collect();
        // The window a planner plans on over a tiled map, with its copies.
        let window_planner = || {
            let w = cfg
                .planning
                .field_window_cells
                .min(cfg.grid.rows.max(cfg.grid.cols)) as u128;
            let window = (w * w).pow(2) * F64;
            let boxes = if 2 * window * 2 <= PLANNER_BOXES_MAX_BYTES {
                copies::PLANNER_BOXES * window
            } else {
                0
            };
            part(
                "planner: the window's covariance and its copies",
                (copies::PLANNER + 1) * window + boxes,
            )
        };
        let mut f = Footprint::default();
        match workload {
            Workload::Mission if tiled => {
                f.memory.push(part("fusion: tiled map", tiled_memory));
                f.memory.push(window_planner());
                f.memory
                    .push(part("recorder: the tiled map rebuilt", tiled_memory));
                f.memory.push(part(
                    "recorder: its copy of the mean and variances, and two for the figure",
                    6 * n * F64,
                ));
                // Never compacted on a tiled map, and read whole by a restarted fusion.
                f.memory.push(part(
                    "fusion: its journal read back after a restart",
                    frames_n * journal_frame,
                ));
                f.memory.push(part(
                    "recorder: the recorded measurements, read back to rebuild the map",
                    frames_n * per_capture * (MEASUREMENT_ROW_BYTES + 6 * F64),
                ));
                f.memory
                    .push(part("process code and buffers", 5 * PROCESS_BASE_BYTES));
                f.shared_memory = shm;
                f.shared_resident = resident;
                f.memory.extend(f.shared_resident.iter().cloned());
                f.state_dir = vec![
                    // A tiled map is restored from its journal alone: it is never compacted.
                    part(
                        "fusion journal and ingest outbox",
                        frames_n * (journal_frame + 6 * per_capture * F64),
                    ),
                    part(
                        "recorder and executor logs",
                        frames_n * RECORD_FRAME_BYTES + 4 * n * F64,
                    ),
                ];
                f.run_dir = run_dir(1);
            }
            Workload::Mission | Workload::Stress { .. } => {
                f.memory.push(part(
                    "fusion: covariance and checkpoint copies",
                    copies::FUSION * cov,
                ));
                f.memory.push(part("planner: covariance copies", planner));
                let processes = if let Workload::Stress { probes } = workload {
                    3 + probes as u128
                } else {
                    f.memory
                        .push(part("recorder: final map", copies::MAP * cov));
                    5
                };
                f.memory.push(part(
                    "process code and buffers",
                    processes * PROCESS_BASE_BYTES,
                ));
                f.shared_memory = shm;
                f.shared_resident = resident;
                f.memory.extend(f.shared_resident.iter().cloned());
                if workload == Workload::Mission {
                    f.state_dir = vec![
                        // The checkpoint and the temporary file that replaces it.
                        part("fusion checkpoints", 2 * (cov + n * F64 + 256)),
                        // Compacted at checkpoints: a window of frames, and its rewrite.
                        part(
                            "fusion journal and ingest outbox",
                            2 * frames_n.min(journal_window(cfg))
                                * (journal_frame + 6 * per_capture * F64),
                        ),
                        // The run's record: small per frame, plus two maps for the figure.
                        part(
                            "recorder and executor logs",
                            frames_n * RECORD_FRAME_BYTES + 4 * n * F64,
                        ),
                    ];
                    f.run_dir = run_dir(1);
                }
            }
            Workload::Sim if tiled => {
                f.memory.push(part("tiled map", tiled_memory));
                f.memory.push(window_planner());
                f.memory
                    .push(part("process code and buffers", PROCESS_BASE_BYTES));
                f.run_dir = run_dir(1);
            }
            Workload::Sim => {
                f.memory.push(part("map covariance", copies::MAP * cov));
                f.memory.push(part("planner: covariance copies", planner));
                f.memory
                    .push(part("process code and buffers", PROCESS_BASE_BYTES));
                f.run_dir = run_dir(1);
            }
            Workload::Survey { .. } if tiled => {
                f.memory.push(part("tiled map", tiled_memory));
                f.memory
                    .push(part("process code and buffers", PROCESS_BASE_BYTES));
                f.run_dir = run_dir(1);
            }
            Workload::Survey { .. } => {
                f.memory.push(part("map covariance", copies::MAP * cov));
                f.memory
                    .push(part("process code and buffers", PROCESS_BASE_BYTES));
                f.run_dir = run_dir(1);
            }
            Workload::Bench { jobs, runs } => {
                let jobs = jobs.max(1) as u128;
                f.memory.push(part(
                    format!("{jobs} missions at once: map covariances"),
                    jobs * copies::MAP * cov,
                ));
                f.memory.push(part(
                    format!("{jobs} missions at once: planner covariance copies"),
                    jobs * planner,
                ));
                f.memory
                    .push(part("process code and buffers", jobs * PROCESS_BASE_BYTES));
                f.run_dir = run_dir(runs.max(1) as u128);
            }
        }
        f
    }

    /// Compares the estimate with what the machine has; the refusal names the grid keys, the
    /// bytes needed (biggest parts first) and the bytes available.
    pub fn check(&self, cfg: &Config, machine: &Machine) -> Result<(), DoesNotFit> {
        let mut short = Vec::new();
        let mut need = |what: &str, parts: Vec<Part>, available: Option<u128>| {
            let needed = total(&parts);
            if let Some(available) = available
                && needed > available
            {
                short.push(Shortfall {
                    what: what.to_string(),
                    needed,
                    available,
                    parts,
                });
            }
        };
        need("memory (MemAvailable)", self.memory.clone(), machine.memory);
        need(
            "shared memory (/dev/shm)",
            self.shared_resident.clone(),
            machine.shared_memory,
        );
        match (&machine.state_disk, &machine.run_disk) {
            // One file system holds both folders: they share its free space.
            (Some(s), Some(r)) if s.device == r.device => need(
                &format!("disk ({} and {})", s.path, r.path),
                [self.state_dir.clone(), self.run_dir.clone()].concat(),
                Some(s.available),
            ),
            (s, r) => {
                if let Some(s) = s {
                    need(
                        &format!("disk ({})", s.path),
                        self.state_dir.clone(),
                        Some(s.available),
                    );
                }
                if let Some(r) = r {
                    need(
                        &format!("disk ({})", r.path),
                        self.run_dir.clone(),
                        Some(r.available),
                    );
                }
            }
        }
        if short.is_empty() {
            Ok(())
        } else {
            Err(DoesNotFit {
                rows: cfg.grid.rows,
                cols: cfg.grid.cols,
                short,
            })
        }
    }
}

/// A file system's free space for an unprivileged writer.
#[derive(Debug, Clone, PartialEq)]
pub struct Disk {
    /// The folder asked about (shown in messages).
    pub path: String,
    /// Identifies the file system, so two folders on one are counted together.
    pub device: u64,
    pub available: u128,
}

/// What the machine has; `None`: not known (not checked).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Machine {
    pub memory: Option<u128>,
    pub shared_memory: Option<u128>,
    pub state_disk: Option<Disk>,
    pub run_disk: Option<Disk>,
}

/// One resource the estimate exceeds.
#[derive(Debug, Clone, PartialEq)]
pub struct Shortfall {
    pub what: String,
    pub needed: u128,
    pub available: u128,
    pub parts: Vec<Part>,
}

/// The refusal: the config would not fit this machine.
#[derive(Debug, Clone, PartialEq)]
pub struct DoesNotFit {
    pub rows: usize,
    pub cols: usize,
    pub short: Vec<Shortfall>,
}

/// Bytes with a decimal unit, for people.
pub fn human(bytes: u128) -> String {
    let units = ["B", "kB", "MB", "GB", "TB", "PB", "EB"];
    let mut v = bytes as f64;
    let mut u = 0;
    while v >= 1000.0 && u + 1 < units.len() {
        v /= 1000.0;
        u += 1;
    }
    if u == 0 {
        format!("{bytes} B")
    } else {
        format!("{v:.1} {}", units[u])
    }
}

impl std::error::Error for DoesNotFit {}

impl fmt::Display for DoesNotFit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "config keys `grid.rows` = {} and `grid.cols` = {} ({} cells): the map does not fit this machine:",
            self.rows,
            self.cols,
            self.rows as u128 * self.cols as u128
        )?;
        for s in &self.short {
            let mut parts = s.parts.clone();
            parts.sort_by_key(|p| std::cmp::Reverse(p.bytes));
            let biggest: Vec<String> = parts
                .iter()
                .filter(|p| p.bytes > 0)
                .take(3)
                .map(|p| format!("{} {}", p.what, human(p.bytes)))
                .collect();
            write!(
                f,
                "\n  {}: needs {} bytes ({}; biggest: {}) but {} bytes ({}) are available",
                s.what,
                s.needed,
                human(s.needed),
                biggest.join(", "),
                s.available,
                human(s.available)
            )?;
        }
        write!(f, "\n  use a smaller or coarser grid")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(rows: usize, cols: usize) -> Config {
        let mut c = Config::paper_sim();
        c.grid.rows = rows;
        c.grid.cols = cols;
        c
    }

    /// The blocks a tiled map's captures can touch are bounded by the flight box: a square
    /// kilometre flown only over one hectare needs about what the hectare does.
    #[test]
    fn tiled_blocks_are_bounded_by_the_flight_box() {
        let mut ha = grid(133, 133);
        ha.mapping.representation = crate::Representation::Tiled;
        ha.flight.budget_s = 3600.0;
        let half = 49.875;
        (ha.flight.x_min_m, ha.flight.x_max_m) = (-half, half);
        (ha.flight.y_min_m, ha.flight.y_max_m) = (-half, half);
        let mut km = ha.clone();
        (km.grid.rows, km.grid.cols) = (1333, 1333);
        let frames = frames(&ha);
        let (a, b) = (
            tiled_map_bytes_in_box(&ha, frames),
            tiled_map_bytes_in_box(&km, frames),
        );
        // The box's tiles and the band around it, all their blocks: a bound, within a few
        // times the hectare's own (whose edge tiles keep fewer pairs).
        assert!(
            b.touched >= a.touched && b.touched < 5 * a.touched,
            "{a:?} {b:?}"
        );
        // Over the whole kilometre the same captures may touch far more.
        (km.flight.x_min_m, km.flight.x_max_m) = (-500.0, 500.0);
        (km.flight.y_min_m, km.flight.y_max_m) = (-500.0, 500.0);
        assert!(tiled_map_bytes_in_box(&km, frames).touched > 10 * b.touched);
        // Poses that need not keep to the box (images, an autopilot) are not bounded by it.
        (km.flight.x_min_m, km.flight.x_max_m) = (-half, half);
        (km.flight.y_min_m, km.flight.y_max_m) = (-half, half);
        assert!(tiled_map_bytes(&km, frames).touched > 10 * b.touched);
    }

    fn snapshot(n: u64) -> Segment {
        let qos = Qos {
            max_subscribers: 8,
            subscriber_buffer: 1,
            subscriber_borrowed: 2,
            history: 1,
            publisher_loans: 2,
            safe_overflow: true,
        };
        let chunk_bytes = (n + n * n) * 8 + 128;
        Segment {
            service: "snapshot".into(),
            publishers: 1,
            qos,
            chunk_bytes,
            subscribers: 2,
            written_bytes: chunk_bytes,
        }
    }

    #[test]
    fn samples_follow_the_reservation_rule() {
        let q = Qos {
            max_subscribers: 16,
            subscriber_buffer: 256,
            subscriber_borrowed: 2,
            history: 0,
            publisher_loans: 2,
            safe_overflow: false,
        };
        assert_eq!(q.samples(), 4130);
        let s = snapshot(1600);
        assert_eq!(s.qos.worst_case_samples(), 27);
        // Under safe overflow the buffers hold what the history holds: 1 + 8 x 2 borrowed + 2.
        assert_eq!(s.qos.samples(), 19);
        assert_eq!(s.bytes(), 19 * (s.chunk_bytes as u128 + 4) + 150);
        // Of those, the newest 1 + 2 subscribers x 2 borrowed + 2 loans can be written.
        assert_eq!(
            s.resident_bytes(),
            (7 * s.chunk_bytes as u128).div_ceil(4096) * 4096
        );
    }

    #[test]
    fn the_paper_mission_is_dominated_by_the_snapshot_and_the_planner() {
        let c = Config::paper_sim();
        let f = Footprint::estimate(&c, Workload::Mission, &[snapshot(1600)]);
        let cov = 1600u128 * 1600 * 8;
        let mem = total(&f.memory);
        // Fusion 4, planner 5 + 4 boxes, recorder 1 covariance, plus 7 snapshot samples.
        assert_eq!(
            mem,
            14 * cov + 5 * PROCESS_BASE_BYTES + snapshot(1600).resident_bytes()
        );
        assert_eq!(total(&f.shared_memory), snapshot(1600).bytes());
        assert!(total(&f.state_dir) > 2 * cov);
        assert!(total(&f.run_dir) > cov);
    }

    #[test]
    fn a_400_by_400_grid_is_refused_naming_keys_and_bytes() {
        let c = grid(400, 400);
        let f = Footprint::estimate(&c, Workload::Sim, &[]);
        let machine = Machine {
            memory: Some(8 << 30),
            ..Default::default()
        };
        let e = f.check(&c, &machine).unwrap_err();
        let msg = e.to_string();
        for want in [
            "`grid.rows` = 400",
            "`grid.cols` = 400",
            "memory (MemAvailable): needs ",
            "planner: covariance copies 1.0 TB",
            &format!("but {} bytes", 8u128 << 30),
        ] {
            assert!(msg.contains(want), "{want:?} missing from: {msg}");
        }
        // No boxes at this size: 1 map + 5 planner copies of 204.8 GB.
        assert_eq!(e.short[0].needed, 6 * 204_800_000_000 + PROCESS_BASE_BYTES);
    }

    #[test]
    fn folders_on_one_file_system_share_its_space() {
        let c = Config::paper_sim();
        let f = Footprint::estimate(&c, Workload::Mission, &[]);
        let (s, r) = (total(&f.state_dir), total(&f.run_dir));
        let disk = |device, available| Disk {
            path: format!("/d{device}"),
            device,
            available,
        };
        let apart = Machine {
            state_disk: Some(disk(1, s)),
            run_disk: Some(disk(2, r)),
            ..Default::default()
        };
        assert!(f.check(&c, &apart).is_ok());
        let together = Machine {
            state_disk: Some(disk(1, s + r - 1)),
            run_disk: Some(disk(1, s + r - 1)),
            ..Default::default()
        };
        let e = f.check(&c, &together).unwrap_err();
        assert!(e.to_string().contains("disk (/d1 and /d1)"), "{e}");
        assert!(f.check(&c, &Machine::default()).is_ok());
    }

    #[test]
    fn frames_and_journal_follow_the_budget_and_the_camera() {
        let mut c = Config::paper_sim();
        assert_eq!(frames(&c), 31);
        c.flight.budget_s = 3600.0;
        c.flight.camera_rate_hz = 10.0;
        assert_eq!(frames(&c), 36_001);
        let per_frame = journal_frame_bytes(&c);
        assert!((2 * 1600 * 8..=8 * 1600 * 8 + 64).contains(&per_frame));
        // Compacted journals: an hour at 10 Hz needs a window of frames and the small record,
        // not an hour of maps.
        let f = Footprint::estimate(&c, Workload::Mission, &[]);
        let state = total(&f.state_dir);
        assert!(state > 36_001 * RECORD_FRAME_BYTES, "{state}");
        assert!(state < 200 << 20, "{state}");
    }

    #[test]
    fn a_tiled_frame_changes_the_band_around_its_footprint_not_the_field() {
        let mut c = Config::paper_sim();
        assert_eq!(changed_cells_per_frame(&c), 1600);
        c.mapping.representation = crate::Representation::Tiled;
        // 30 m wide: the band reaches past the field.
        assert_eq!(changed_cells_per_frame(&c), 1600);
        // At 26 m a footprint spans 42 cells (8 tiles of 6), and the band 5 tiles each way.
        c.flight.altitude_max_m = 26.0;
        for side in [133, 1333] {
            c.grid.rows = side;
            c.grid.cols = side;
            assert_eq!(changed_cells_per_frame(&c), 108 * 108);
        }
        let per_frame = journal_frame_bytes(&c);
        assert!(per_frame < 2 * 108 * 108 * 8 + 6 * cells_per_frame(&c) * 8 + 100);
    }

    #[test]
    fn captures_below_the_flight_box_top_measure_what_they_see_from_it() {
        let mut c = Config::paper_sim();
        c.grid.rows = 1333;
        c.grid.cols = 1333;
        // At any altitude the top band's 2 x 2 blocks can cover the whole map.
        assert_eq!(cells_per_frame(&c), 667 * 667);
        // From 26 m: 41 x 41 cells in 2 x 2 blocks; from 5 m, 9 x 9 single cells.
        assert_eq!(measurements_below(&c, Some(26.0)), 21 * 21);
        assert_eq!(measurements_below(&c, Some(5.0)), 81);
        // The simulated mission's estimate counts that many rows per frame, an autopilot's not.
        c.mapping.representation = crate::Representation::Tiled;
        let rows = |c: &Config| {
            Footprint::estimate(c, Workload::Mission, &[])
                .memory
                .iter()
                .find(|p| p.what.contains("recorded measurements"))
                .map(|p| p.bytes)
                .unwrap()
        };
        let sim = rows(&c);
        c.executor.kind = crate::ExecutorKind::Mavlink;
        let mavlink = rows(&c);
        assert!(mavlink > 1000 * sim, "{mavlink} against {sim}");
    }

    #[test]
    fn a_capture_measures_at_most_the_densest_band() {
        let mut c = Config::paper_sim();
        // Full resolution up to 10 m: 17 x 17 cells; above, 2 x 2 blocks of the whole map.
        assert_eq!(cells_per_frame(&c), 400);
        c.sensor.envelopes.clear();
        assert_eq!(cells_per_frame(&c), 1600);
        c.sensor.envelopes.push(crate::EnvelopeConfig {
            above_altitude_m: 1.0,
            downsample: 4,
        });
        // Below 1 m one cell (an odd edge of 1 or 3); above, 4 x 4 blocks: 10 x 10.
        assert_eq!(cells_per_frame(&c), 100);
    }

    #[test]
    fn human_units() {
        assert_eq!(human(999), "999 B");
        assert_eq!(human(204_800_000_000), "204.8 GB");
    }
}
