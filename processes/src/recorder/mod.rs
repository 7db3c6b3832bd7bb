//! **recorder**: listens to everything and, when the mission is over, writes the same run
//! directory as `terrain-ipp sim` (metrics against the seed's ground truth after every frame),
//! then announces FINISHED.
//!
//! Supervised (`--state-dir`), everything it receives goes to a journal first; a restarted
//! recorder replays it and announces itself, and fusion (frame reports), the planner (plans) and
//! the executor (status history, tracking samples, its report) resend what it may have missed.
//! Frames and tracking samples are kept by number, so a resend is recorded once.
//!
//! Subscribes `frames`, `snapshot`, `plan`, `status`, `tracking`, `executor_report`; publishes
//! `status`.

mod map_copy;
mod measurements;

use crate::convert::{measurement, shape};
use crate::durable::{LogWriter, plan_header_from_words, plan_header_to_words};
use clap::Parser;
use map_copy::{MapCopy, Taken};
use measurements::{MeasurementsFile, Rows};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;
use terrain_config::{Config, ExecutorKind, Representation};
use terrain_mapping::metrics::{self, MapMetrics};
use terrain_mapping::{FieldMap, GaussianMap, Grid, Measurement};
use terrain_mission::{PlanStep, PlannerChoice};
use terrain_msgs::{
    ExecutorReport, FrameHeader, MapShape, PlanHeader, PlanParts, Role, SnapshotHeader,
    StatusEvent, TrackingSample, check_contract, decode_frame, decode_plan, decode_snapshot,
    decode_tiled_snapshot, executor_kind, status,
};
use terrain_node::bus::{SnapshotSample, Sub, subscriber, subscribers};
use terrain_node::{Clock, CommonArgs, Flow, Node, Outcome, Process};
use terrain_planning::trajectory::Trajectory;
// Mission records and run-directory writing, shared with `terrain-ipp sim`.
use terrain_record::rundir::measurement_rows;
use terrain_record::{
    EvolutionPicks, ExecutorRecord, FlightReport, FrameEntry, FrameSnapshot, MissionRecord, Pause,
    PlanRecord, RunDir, RunLog, write_outcome,
};
use terrain_sim::ground_truth::GroundTruth;

#[derive(Debug, Parser)]
#[command(
    name = "terrain-recorder",
    about = "Pipeline process: records the mission and writes its run directory",
    long_about = "Subscribes `frames`, `snapshot`, \
                  `plan`, `status`, `tracking` and `executor_report`; publishes \
                  `status` (STARTED, FINISHED). After the executor's DONE and the \
                  snapshot that includes the last frame, writes --out like `terrain-ipp sim` \
                  (map, metrics after each frame, measurements, plans, flown trajectory, \
                  tracking, figures, summary). With --state-dir it survives a crash."
)]
pub struct RecorderArgs {
    #[command(flatten)]
    pub common: CommonArgs,
    /// Planner name recorded in summary.json.
    #[arg(long, default_value = "cmaes", value_parser = crate::parse_planner)]
    pub planner: PlannerChoice,
    /// Run directory to write.
    #[arg(long)]
    pub out: PathBuf,
}

terrain_node::process_args!(RecorderArgs, "recorder", run);

pub const JOURNAL_KIND: &[u8; 4] = b"RJRN";

/// How long after DONE the executor's report is waited for (it is sent before DONE, on another
/// service).
const REPORT_GRACE: Duration = Duration::from_secs(2);

/// A fused frame as the recorder journals and keeps it: what `metrics.csv`, the figures and the
/// summary need. Its measurement rows are in the run's `measurements.csv` (`rows`), and the map
/// after it only travels along for the two frames the evolution figure shows: an hour-long
/// mission keeps a few hundred bytes per frame, not the map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRow {
    pub plan: u64,
    pub t_s: f64,
    pub pose: [f64; 3],
    pub update_s: f64,
    /// Trace, thresholded trace, RMSE, WRMSE, MLL, WMLL after the frame.
    pub metrics: [f64; 6],
    pub measurements: u64,
    pub rows: Rows,
    /// Monotonic clock: the camera fired, fusion published the report, the recorder got it.
    pub capture_ns: u64,
    pub fused_ns: u64,
    pub received_ns: u64,
}

fn metrics_words(m: &MapMetrics) -> [f64; 6] {
    [m.trace, m.trace_interesting, m.rmse, m.wrmse, m.mll, m.wmll]
}

fn metrics_from_words(w: &[f64; 6]) -> MapMetrics {
    MapMetrics {
        trace: w[0],
        trace_interesting: w[1],
        rmse: w[2],
        wrmse: w[3],
        mll: w[4],
        wmll: w[5],
    }
}

/// What the recorder journals.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Received {
    Frame {
        frame: u64,
        row: FrameRow,
        /// Mean and variances after it, for the frames the evolution figure may show.
        map: Option<(Vec<f64>, Vec<f64>)>,
    },
    Plan {
        header: Vec<u64>,
        payload: Vec<f64>,
    },
    Status {
        kind: u32,
        plan: u64,
        frames: u64,
        t_s: f64,
        value: f64,
    },
    Tracking {
        sample: u64,
        plan: u64,
        t_s: f64,
        planned: [f64; 3],
        reported: [f64; 3],
    },
    Report(FlightReport),
}

impl Received {
    fn tracking(s: &TrackingSample) -> Self {
        Received::Tracking {
            sample: s.sample,
            plan: s.plan,
            t_s: s.t_s,
            planned: s.planned,
            reported: s.reported,
        }
    }
}

struct Flown {
    t_start_s: f64,
    flown_s: f64,
}

/// A map kept for the evolution figure: its frame, time, mean and variances.
type KeptMap = (u64, f64, Vec<f64>, Vec<f64>);

#[derive(Default)]
struct Record {
    frames: BTreeMap<u64, FrameRow>,
    /// Frames 0..contiguous are all on record.
    contiguous: u64,
    picks: Option<EvolutionPicks>,
    /// The lowest frame's map, and the lowest frame's at or after half the budget.
    first_map: Option<KeptMap>,
    middle_map: Option<KeptMap>,
    plans: BTreeMap<u64, (PlanHeader, PlanParts)>,
    flown: BTreeMap<u64, Flown>,
    /// Hover time by the plan waited for (a resent event counts once).
    hover_s: BTreeMap<u64, f64>,
    prior: Option<MapMetrics>,
    prior_build_s: f64,
    /// The newest valid snapshot, held in shared memory (copied once, at the end).
    final_map: Option<SnapshotSample>,
    /// DONE: mission time, frames in all, the ending code.
    done: Option<(f64, u64, f64)>,
    refused: u64,
    /// Tracking samples by number.
    tracking: BTreeMap<u64, TrackingSample>,
    /// The executor's newest report.
    report: Option<FlightReport>,
    /// Slow-down factor by plan.
    slowed: BTreeMap<u64, f64>,
    /// Mission time of the refusal by plan.
    plans_refused: BTreeMap<u64, f64>,
    /// PAUSED (mission time, cause) and RESUMED (mission time, seconds paused), each once.
    paused: Vec<(f64, u32)>,
    resumed: Vec<(f64, f64)>,
}

impl Record {
    /// Takes one received item; false if it was known already (a resend).
    fn take(&mut self, item: &Received) -> bool {
        match item {
            Received::Frame { frame, row, map } => {
                if self.frames.contains_key(frame) {
                    return false;
                }
                let m = metrics_from_words(&row.metrics);
                tracing::info!(
                    "t = {:6.1} s  capture {:>3} at ({:6.2}, {:6.2}, {:5.2}) m  Tr(P) = {:9.4}  RMSE = {:.4}",
                    row.t_s,
                    frame,
                    row.pose[0],
                    row.pose[1],
                    row.pose[2],
                    m.trace,
                    m.rmse
                );
                if let Some((mean, variances)) = map {
                    let kept = || Some((*frame, row.t_s, mean.clone(), variances.clone()));
                    if self.first_map.as_ref().is_none_or(|k| *frame < k.0) {
                        self.first_map = kept();
                    }
                    if self.is_middle(row.t_s)
                        && self.middle_map.as_ref().is_none_or(|k| *frame < k.0)
                    {
                        self.middle_map = kept();
                    }
                }
                self.frames.insert(*frame, row.clone());
                while self.frames.contains_key(&self.contiguous) {
                    self.contiguous += 1;
                }
                true
            }
            Received::Plan { header, payload } => {
                let Some(h) = plan_header_from_words(header) else {
                    return false;
                };
                let Ok(parts) = decode_plan(&h, payload) else {
                    return false;
                };
                let new = self.plans.get(&h.plan).is_none_or(|(old, _)| *old != h);
                self.plans.insert(h.plan, (h, parts));
                new
            }
            Received::Status {
                kind,
                plan,
                frames,
                t_s,
                value,
            } => match *kind {
                status::PLAN_FLOWN => self
                    .flown
                    .insert(
                        *plan,
                        Flown {
                            t_start_s: *t_s,
                            flown_s: *value,
                        },
                    )
                    .is_none(),
                status::HOVER => self.hover_s.insert(*plan, *value).is_none(),
                status::DONE => self.done.replace((*t_s, *frames, *value)).is_none(),
                status::PLAN_SLOWED => self.slowed.insert(*plan, *value) != Some(*value),
                status::PLAN_REFUSED => self.plans_refused.insert(*plan, *t_s).is_none(),
                status::PAUSED => push_new(&mut self.paused, (*t_s, ending_code(*value))),
                status::RESUMED => push_new(&mut self.resumed, (*t_s, *value)),
                _ => false,
            },
            Received::Tracking {
                sample,
                plan,
                t_s,
                planned,
                reported,
            } => {
                if self.tracking.contains_key(sample) {
                    return false;
                }
                let s = TrackingSample {
                    sample: *sample,
                    plan: *plan,
                    t_s: *t_s,
                    planned: *planned,
                    reported: *reported,
                    ..TrackingSample::default()
                };
                self.tracking.insert(*sample, s);
                true
            }
            Received::Report(r) => self.report.replace(*r) != Some(*r),
        }
    }

    /// Every tracking sample the executor's report counts is on record (or there is no report).
    fn tracking_complete(&self) -> bool {
        self.report
            .is_none_or(|r| self.tracking.len() as u64 >= r.link.tracking_samples)
    }

    /// The pauses, each PAUSED paired with the RESUMED that follows it (none: it never resumed).
    fn pauses(&self) -> Vec<Pause> {
        // At equal times a pause comes before its resumption.
        let mut events: Vec<(f64, Option<u32>, f64)> = self
            .paused
            .iter()
            .map(|&(t, cause)| (t, Some(cause), 0.0))
            .chain(self.resumed.iter().map(|&(t, d)| (t, None, d)))
            .collect();
        events.sort_by(|a, b| a.0.total_cmp(&b.0).then(b.1.is_some().cmp(&a.1.is_some())));
        let mut out: Vec<Pause> = Vec::new();
        for (t_s, cause, paused_s) in events {
            match cause {
                Some(cause) => out.push(Pause {
                    t_s,
                    cause,
                    paused_s: None,
                }),
                None => {
                    if let Some(p) = out.last_mut().filter(|p| p.paused_s.is_none()) {
                        p.paused_s = Some(paused_s);
                    }
                }
            }
        }
        out
    }

    /// Plans the executor reports flown but not on record. A restarted recorder can hear the
    /// executor's whole status history, DONE last, before the planner's resend of the plans
    /// arrives on its own service; finishing then would cut the trajectory short.
    fn plans_missing(&self) -> Vec<u64> {
        let mut missing = keys_missing(&self.flown, &self.plans);
        missing.extend(keys_missing(&self.plans_refused, &self.plans));
        missing.sort_unstable();
        missing.dedup();
        missing
    }

    /// The lowest frame not on record: where a restarted recorder asks fusion to replay from.
    fn first_missing(&self) -> u64 {
        self.contiguous
    }

    /// The lowest plan index missing from the plans on record, or whose end (flown or
    /// refused) is not on record.
    fn first_plan_missing(&self) -> u64 {
        let mut k = 0;
        while self.plans.contains_key(&k)
            && (self.flown.contains_key(&k) || self.plans_refused.contains_key(&k))
        {
            k += 1;
        }
        k
    }

    fn is_middle(&self, t_s: f64) -> bool {
        self.picks.is_some_and(|p| p.is_middle(t_s))
    }

    /// Whether a new frame should bring its map along: it may be the first or the middle one.
    fn wants_map(&self, frame: u64, t_s: f64) -> bool {
        self.first_map.as_ref().is_none_or(|k| frame < k.0)
            || (self.is_middle(t_s) && self.middle_map.as_ref().is_none_or(|k| frame < k.0))
    }
}

/// Pushes `item` unless it is there already (a resend); true if pushed.
fn push_new<T: PartialEq>(items: &mut Vec<T>, item: T) -> bool {
    let new = !items.contains(&item);
    if new {
        items.push(item);
    }
    new
}

/// An [`ending`](terrain_msgs::ending) code carried in a status event's `value`; codes that are
/// not whole numbers in range become `u32::MAX` (written as `unknown`).
fn ending_code(value: f64) -> u32 {
    if value.fract() == 0.0 && (0.0..=f64::from(u32::MAX)).contains(&value) {
        value as u32
    } else {
        u32::MAX
    }
}

/// Keys of `wanted` that `have` lacks, ascending.
fn keys_missing<A, B>(wanted: &BTreeMap<u64, A>, have: &BTreeMap<u64, B>) -> Vec<u64> {
    wanted
        .keys()
        .filter(|k| !have.contains_key(k))
        .copied()
        .collect()
}

struct Recorder<'a> {
    args: &'a RecorderArgs,
    config: &'a Config,
    grid: Grid,
    shape: MapShape,
    truth: GroundTruth,
    threshold: f64,
    /// Taken when the run directory is written.
    run_dir: Option<RunDir>,
    frames: Sub<[f64], FrameHeader>,
    snapshots: Sub<[f64], SnapshotHeader>,
    plans: Sub<[f64], PlanHeader>,
    tracking: Sub<TrackingSample>,
    reports: Sub<ExecutorReport>,
    r: Record,
    journal: Option<LogWriter>,
    /// The run's measurements.csv, written as frames arrive.
    csv: Option<MeasurementsFile>,
    /// A tiled map's mean and variances, from the frame reports (a dense map's report carries
    /// the whole map).
    map: Option<MapCopy>,
    /// The watermark last announced (RECORDED).
    recorded_sent: u64,
    waited_final: Duration,
}

pub fn run(args: &RecorderArgs, config: &Config) -> anyhow::Result<Outcome> {
    let mut node = Node::open(Role::Recorder, &args.common, config)?;
    let grid = Grid::from_config(&config.grid);
    let bus = &node.bus;
    // Keyed by the mission, so a restarted recorder finds the rows it streamed.
    let run_dir = RunDir::create_keyed(&args.out, &args.common.domain, node.state.is_some())?;
    // A tiled map's reports carry the cells their frame changed: they are applied to the prior,
    // built as fusion builds it.
    let map = if config.mapping.representation == Representation::Tiled {
        let prior = terrain_mapping::field_map(config, terrain_mapping::Par::Seq)?;
        Some(MapCopy::new(
            prior.mean().to_vec(),
            prior.variances(),
            grid.cols,
        ))
    } else {
        None
    };
    let mut rec = Recorder {
        args,
        config,
        grid,
        shape: shape(&grid),
        truth: GroundTruth::from_config(config, args.common.seed)?,
        threshold: config.metrics.interesting_threshold,
        run_dir: Some(run_dir),
        frames: subscriber(&bus.frames()?, "frames")?,
        snapshots: subscriber(&bus.snapshots()?, "snapshot")?,
        plans: subscriber(&bus.plans()?, "plan")?,
        tracking: subscriber(&bus.tracking()?, "tracking")?,
        reports: subscriber(&bus.executor_reports()?, "executor_report")?,
        r: Record {
            picks: Some(EvolutionPicks::new(config.flight.budget_s)),
            ..Record::default()
        },
        journal: None,
        csv: None,
        map,
        recorded_sent: 0,
        waited_final: Duration::ZERO,
    };
    let csv_path = rec.csv_path();
    let valid_end = match &node.state {
        Some(dir) => rec.restore(&dir.join("journal.bin"), &csv_path)?,
        None => 0,
    };
    rec.csv = Some(MeasurementsFile::open(
        &csv_path,
        valid_end,
        config.pipeline.fsync,
    )?);
    rec.recorded_sent = rec.r.first_missing();
    rec.announce(&node)?;
    let outcome = terrain_node::run(&mut node, &mut rec)?;
    if outcome == Outcome::Interrupted
        && let Some(d) = rec.run_dir.take()
    {
        d.discard();
    }
    Ok(outcome)
}

impl Recorder<'_> {
    /// STARTED with where the record resumes: `frames` the first frame report it or its copy
    /// of the map lacks, `plan` the first plan it lacks or whose status it lacks (so peers
    /// resend only from there).
    fn announce(&self, node: &Node) -> anyhow::Result<()> {
        node.send(StatusEvent {
            frames: self.first_report_missing(),
            plan: self.r.first_plan_missing(),
            ..node.event(status::STARTED)
        })
    }

    /// A tiled map's copy needs every report since the last it applied (after a restart, all of
    /// them); a dense map's record only those not on it.
    fn first_report_missing(&self) -> u64 {
        let record = self.r.first_missing();
        self.map
            .as_ref()
            .map_or(record, |copy| record.min(copy.next_frame()))
    }

    fn csv_path(&self) -> PathBuf {
        self.run_dir
            .as_ref()
            .map(|d| d.file("measurements.csv"))
            .unwrap_or_default()
    }

    /// Restores the record from the journal; returns where the streamed rows of the frames on
    /// record end. A frame whose rows are not all in the file (a power cut took them) is
    /// dropped from the journal, to be replayed by fusion.
    fn restore(&mut self, path: &std::path::Path, csv: &std::path::Path) -> anyhow::Result<u64> {
        let (mut w, c) =
            LogWriter::open::<Received>(path, JOURNAL_KIND, self.config.pipeline.fsync)?;
        let csv_len = MeasurementsFile::existing_len(csv);
        let (kept, lost): (Vec<Received>, Vec<Received>) = c.records.into_iter().partition(
            |item| !matches!(item, Received::Frame { row, .. } if row.rows.end() > csv_len),
        );
        if !lost.is_empty() {
            tracing::warn!(
                "recorder: {} frames on record lost their measurement rows ({} holds {csv_len} bytes): asking for them again",
                lost.len(),
                csv.display()
            );
            w.compact(&kept)?;
        }
        let mut valid_end = 0;
        for item in &kept {
            if let Received::Frame { row, .. } = item {
                valid_end = valid_end.max(row.rows.end());
            }
            self.r.take(item);
        }
        if !kept.is_empty() {
            tracing::info!(
                "recorder: restored {} frames, {} plans from its journal",
                self.r.frames.len(),
                self.r.plans.len()
            );
        }
        self.journal = Some(w);
        Ok(valid_end)
    }

    /// Records an item (journaled first) unless it is known already.
    fn keep(&mut self, item: Received) -> anyhow::Result<()> {
        if self.r.take(&item)
            && let Some(w) = &mut self.journal
        {
            w.append(&item)?;
        }
        Ok(())
    }

    fn take_inputs(&mut self) -> anyhow::Result<()> {
        while let Some(s) = self.frames.receive()? {
            let h = *s.user_header();
            self.take_report(&h, s.payload())?;
        }
        while let Some(s) = self.snapshots.receive()? {
            let h = *s.user_header();
            // The prior's metrics from the first snapshot; every later one is only checked.
            let prior = h.version == 0 && h.epoch == 0;
            let metrics = |mean: &[f64], variances: &[f64]| {
                metrics::compute(mean, variances, &self.truth.values, self.threshold)
            };
            let decoded = if self.map.is_some() {
                // The prior is a key frame (the whole map).
                decode_tiled_snapshot(&h, s.payload(), &self.shape)
                    .map(|t| (prior && t.whole).then(|| metrics(t.mean, t.variances)))
            } else {
                decode_snapshot(&h, s.payload(), &self.shape).map(|(mean, cov)| {
                    prior.then(|| {
                        metrics(
                            mean,
                            &terrain_mapping::fusion::diagonal(cov, self.grid.cells()),
                        )
                    })
                })
            };
            match decoded {
                Ok(None) => {}
                Ok(Some(m)) => self.r.prior = Some(m),
                Err(e) => {
                    self.r.refused += 1;
                    tracing::error!("recorder: refused snapshot: {e}");
                    continue;
                }
            }
            self.r.prior_build_s = h.prior_build_s;
            // The newest map; the one that includes the last frame closes the mission.
            self.r.final_map = Some(s);
        }
        while let Some(s) = self.plans.receive()? {
            let h = *s.user_header();
            match decode_plan(&h, s.payload()) {
                Ok(_) => self.keep(Received::Plan {
                    header: plan_header_to_words(&h),
                    payload: s.payload().to_vec(),
                })?,
                Err(e) => {
                    self.r.refused += 1;
                    tracing::error!("recorder: refused plan: {e}");
                }
            }
        }
        while let Some(s) = self.tracking.receive()? {
            match check_contract("tracking", s.contract) {
                Ok(()) => self.keep(Received::tracking(&s))?,
                Err(e) => {
                    self.r.refused += 1;
                    tracing::error!("recorder: refused tracking sample: {e}");
                }
            }
        }
        while let Some(s) = self.reports.receive()? {
            match check_contract("executor_report", s.contract) {
                Ok(()) => self.keep(Received::Report(FlightReport::from(&*s)))?,
                Err(e) => {
                    self.r.refused += 1;
                    tracing::error!("recorder: refused executor report: {e}");
                }
            }
        }
        Ok(())
    }

    /// Applies a frame report to the map and, the first time it arrives, records the frame: its
    /// measurement rows, then the map's metrics after it.
    fn take_report(&mut self, h: &FrameHeader, payload: &[f64]) -> anyhow::Result<()> {
        let parts = match decode_frame(h, payload, &self.shape) {
            Ok(parts) => parts,
            Err(e) => {
                self.r.refused += 1;
                tracing::error!("recorder: refused frame report: {e}");
                return Ok(());
            }
        };
        let whole = parts.rect == [0, 0, self.grid.rows, self.grid.cols];
        // The map after the frame: the report's own on a dense map, the copy on a tiled one.
        let (mean, variances) = match &mut self.map {
            None if !whole => {
                self.r.refused += 1;
                tracing::error!(
                    "recorder: refused frame report (frame {}): rectangle {:?} on a dense map, which reports every cell",
                    h.frame,
                    parts.rect
                );
                return Ok(());
            }
            None => (parts.mean, parts.variances),
            Some(copy) => match copy.take(h, &parts) {
                Taken::Applied => (&copy.mean[..], &copy.variances[..]),
                Taken::Stale => return Ok(()),
                Taken::Early => {
                    tracing::debug!(
                        "recorder: frame report {} (fused frame {}) before fused frame {}: dropped, it is replayed in order",
                        h.frame,
                        h.frames_fused,
                        copy.applied + 1
                    );
                    return Ok(());
                }
            },
        };
        if self.r.frames.contains_key(&h.frame) {
            return Ok(()); // a replay of a frame on record
        }
        let m = metrics::compute(mean, variances, &self.truth.values, self.threshold);
        let batch: Vec<Measurement> = parts.measurements.iter().map(measurement).collect();
        let pose = (h.pose[0], h.pose[1], h.pose[2]);
        let text = measurement_rows(h.frame, h.t_s, pose, &batch);
        let Some(csv) = &mut self.csv else {
            anyhow::bail!("recorder: measurements.csv is not open");
        };
        // The rows first: a journaled frame always has its rows in the file.
        let rows = csv.append(&text)?;
        let map = self
            .r
            .wants_map(h.frame, h.t_s)
            .then(|| (mean.to_vec(), variances.to_vec()));
        self.keep(Received::Frame {
            frame: h.frame,
            row: FrameRow {
                plan: h.plan,
                t_s: h.t_s,
                pose: h.pose,
                update_s: h.update_s,
                metrics: metrics_words(&m),
                measurements: batch.len() as u64,
                rows,
                capture_ns: h.capture_ns,
                fused_ns: h.fused_ns,
                received_ns: terrain_node::monotonic_ns(),
            },
            map,
        })
    }

    /// Everything is in: DONE, the snapshot with the last frame, every frame and flown plan,
    /// and the executor's report with every tracking sample it counts. The report and the
    /// samples are waited for a while only (an executor that sends none still finishes).
    fn complete(&self) -> bool {
        let closing = self.r.final_map.as_ref().map(|s| *s.user_header());
        let patience = self.waited_final >= REPORT_GRACE;
        let executor_in = (self.r.report.is_some() || patience)
            && (self.r.tracking_complete() || self.waited_final >= self.tracking_grace());
        // A tiled map's copy holds every fused frame (a restarted recorder's is rebuilt by a
        // replay while its frames are already on record).
        let copied = |h: &SnapshotHeader| {
            self.map
                .as_ref()
                .is_none_or(|c| c.applied >= h.frames_fused)
        };
        matches!((self.r.done, closing), (Some((_, frames_total, _)), Some(h))
            if h.next_frame >= frames_total
                && self.r.frames.len() as u64 >= h.frames_fused
                && copied(&h)
                && self.r.plans_missing().is_empty()
                && executor_in)
    }

    /// How long after DONE missing tracking samples are waited for: half the time the final
    /// snapshot is.
    fn tracking_grace(&self) -> Duration {
        Duration::from_secs_f64(self.config.pipeline.startup_timeout_s / 2.0)
    }
}

impl Process for Recorder<'_> {
    fn on_status(&mut self, node: &Node, s: &StatusEvent) -> anyhow::Result<()> {
        // A fusion killed after journaling a frame but before publishing its report restores
        // the frame without sending it; announcing again makes it replay what is missing.
        if s.kind == status::STARTED && s.sender() == Some(Role::Fusion) && s.incarnation > 0 {
            let from = self.first_report_missing();
            tracing::info!("recorder: fusion restarted; asking for frame reports from {from}");
            self.announce(node)?;
        }
        if matches!(
            s.kind,
            status::PLAN_FLOWN
                | status::HOVER
                | status::DONE
                | status::PLAN_SLOWED
                | status::PLAN_REFUSED
                | status::PAUSED
                | status::RESUMED
        ) {
            self.keep(Received::Status {
                kind: s.kind,
                plan: s.plan,
                frames: s.frames,
                t_s: s.t_s,
                value: s.value,
            })?;
        }
        Ok(())
    }

    /// The recorder leaves when it has written the run directory, never before.
    fn may_exit(&mut self, _node: &mut Node) -> bool {
        false
    }

    fn step(&mut self, node: &mut Node) -> anyhow::Result<Flow> {
        self.take_inputs()?;
        let recorded = self.r.first_missing();
        // Every half checkpoint: fusion compacts only at checkpoints, and every event goes to
        // every process.
        let step = (self.config.pipeline.checkpoint_every / 2).max(1);
        if recorded >= self.recorded_sent + step {
            // Fusion keeps frame reports for a replay only down to this.
            node.send(StatusEvent {
                frames: recorded,
                ..node.event(status::RECORDED)
            })?;
            self.recorded_sent = recorded;
        }
        if self.complete()
            && let Some(run_dir) = self.run_dir.take()
        {
            let mut r = std::mem::take(&mut self.r);
            r.refused += node.refused_status;
            let truth = self.truth.clone();
            let csv = self
                .csv
                .take()
                .ok_or_else(|| anyhow::anyhow!("recorder: measurements.csv is not open"))?;
            let outcome = finish(
                self.args,
                self.config,
                run_dir,
                csv,
                r,
                truth,
                self.map.as_ref(),
            )?;
            node.send(node.event(status::FINISHED))?;
            // A dropped publisher takes its unread samples along: stay until the others, who
            // leave on FINISHED, have read it (or a few seconds).
            let status_service = node.bus.status()?;
            let t0 = std::time::Instant::now();
            while subscribers(&status_service) > 1 && t0.elapsed() < Duration::from_secs(5) {
                if !node.wait() {
                    break;
                }
            }
            return Ok(Flow::Exit(outcome));
        }
        if self.r.done.is_some() {
            self.waited_final += node.poll;
            if self.waited_final > Duration::from_secs_f64(self.config.pipeline.startup_timeout_s) {
                let missing = self.r.plans_missing();
                if !missing.is_empty() {
                    anyhow::bail!("the mission ended but flown plans {missing:?} never arrived");
                }
                anyhow::bail!("the mission ended but the final snapshot never arrived");
            }
        }
        Ok(Flow::Wait)
    }
}

/// A tiled map's covariance never crosses the bus whole: the recorder fuses the recorded
/// measurements (`measurements.csv`, in frame order, exact f64) into the same prior with the
/// same filter, which gives fusion's map bit for bit, and checks that against the mean and
/// variances fusion reported, frame by frame, into `copy`.
fn rebuild_tiled(
    config: &Config,
    csv: &Path,
    rows: &[u8],
    copy: &MapCopy,
) -> anyhow::Result<FieldMap> {
    let (mean, variances) = (&copy.mean, &copy.variances);
    let t0 = std::time::Instant::now();
    let mut map = terrain_mapping::field_map(config, terrain_mapping::Par::Seq)?;
    let frames = terrain_record::rundir::read_measurements_from(rows, csv)?;
    for f in &frames {
        map.fuse(&f.batch).map_err(|e| {
            anyhow::anyhow!(
                "recorder: frame {} of {} does not fuse again: {e}",
                f.frame,
                csv.display()
            )
        })?;
    }
    let ours = map.variances();
    if let Some(i) = differs(map.mean(), mean).or_else(|| differs(&ours, variances)) {
        anyhow::bail!(
            "recorder: the map rebuilt from {} frames of recorded measurements differs from the one fusion reported at cell {i} (mean {} against {}, variance {} against {}): fusion did not fuse what it reported",
            frames.len(),
            map.mean()[i],
            mean[i],
            ours[i],
            variances[i]
        );
    }
    tracing::info!(
        "recorder: tiled map rebuilt from {} frames in {:.2} s, equal to fusion's",
        frames.len(),
        t0.elapsed().as_secs_f64()
    );
    Ok(map)
}

/// The first cell where `a` and `b` differ, bit for bit.
fn differs(a: &[f64], b: &[f64]) -> Option<usize> {
    a.iter()
        .zip(b)
        .position(|(x, y)| x.to_bits() != y.to_bits())
}

fn finish(
    args: &RecorderArgs,
    config: &Config,
    run_dir: RunDir,
    mut csv: MeasurementsFile,
    mut r: Record,
    truth: GroundTruth,
    copy: Option<&MapCopy>,
) -> anyhow::Result<Outcome> {
    let grid = Grid::from_config(&config.grid);
    let (mission_time_s, frames_total, ended) = r.done.expect("finish after DONE");
    let snapshot = r.final_map.take().expect("finish with the final map");
    let final_header = *snapshot.user_header();
    let rejected = final_header.rejected_batches;
    let ranges: Vec<Rows> = r.frames.values().map(|f| f.rows).collect();
    // A tiled map's recorder keeps a copy of it.
    let map = if let Some(copy) = copy {
        // Read in place: the file is put in frame order only once the map is known good, so
        // a recorder restarted after a refusal finds its rows where its journal says.
        let rows = csv.rows_in_order(&ranges)?;
        rebuild_tiled(config, csv.path(), &rows, copy)?
    } else {
        let (mean, cov) =
            decode_snapshot(snapshot.user_header(), snapshot.payload(), &shape(&grid))?;
        let mut map = GaussianMap::new(grid, 0.0, cov.to_vec());
        map.mean = mean.to_vec();
        FieldMap::Dense(map)
    };
    drop(snapshot);
    let prior_build_s = r.prior_build_s;
    // The prior snapshot can be overwritten by a newer one before it is read (the snapshot
    // service keeps only the newest): then rebuild the same prior here.
    let prior_metrics = match r.prior {
        Some(m) => m,
        None => {
            let prior = terrain_mapping::field_map(config, terrain_mapping::Par::Seq)?;
            let variances = prior.variances();
            metrics::compute(
                prior.mean(),
                &variances,
                &truth.values,
                config.metrics.interesting_threshold,
            )
        }
    };
    let opts_coeffs = config.planning.polynomial_coeffs;
    let mut record = MissionRecord::new(
        args.planner,
        args.common.seed,
        truth,
        prior_metrics,
        prior_build_s,
        EvolutionPicks::new(config.flight.budget_s),
        RunLog::streamed(),
    );
    let frame_plans: Vec<(u64, f64)> = r.frames.values().map(|f| (f.plan, f.t_s)).collect();
    let latency_ms = latencies(&r);
    let maps = [r.first_map.take(), r.middle_map.take()];
    for (frame, f) in std::mem::take(&mut r.frames) {
        let map = maps
            .iter()
            .flatten()
            .find(|k| k.0 == frame)
            .map(|(_, t_s, mean, variances)| FrameSnapshot {
                t_s: *t_s,
                mean: mean.clone(),
                variances: variances.clone(),
            });
        record.frame_streamed(
            f.measurements as usize,
            FrameEntry {
                t_s: f.t_s,
                pose: f.pose,
                metrics: metrics_from_words(&f.metrics),
                fusion_s: f.update_s,
                map,
            },
        );
    }
    let mut planning_s = Vec::new();
    for (index, (h, parts)) in &r.plans {
        // Flown (from its start, for so long), or refused (at that time, not flown).
        let (t_start_s, flown_s, refused) = match (r.flown.get(index), r.plans_refused.get(index)) {
            (Some(f), _) => (f.t_start_s, f.flown_s, false),
            (None, Some(&t)) => (t, 0.0, true),
            (None, None) => continue,
        };
        let time_scale = r
            .slowed
            .get(index)
            .copied()
            .filter(|k| k.is_finite() && *k > 1.0)
            .unwrap_or(1.0);
        // What the executor flew: the plan slowed down as it announced.
        let trajectory = Trajectory::from_parts(
            h.coeffs as usize,
            h.derivative as usize,
            parts.durations_s.clone(),
            parts.coefficients.clone(),
        )?
        .time_scaled(time_scale);
        if h.coeffs as usize != opts_coeffs {
            tracing::warn!("recorder: plan {index} uses {} coefficients", h.coeffs);
        }
        let end = t_start_s + flown_s;
        let times: Vec<f64> = frame_plans
            .iter()
            .filter(|(p, _)| p == index)
            .map(|(_, t)| *t)
            .collect();
        planning_s.push(h.planning_s);
        let plan = PlanRecord {
            index: *index as usize,
            t_start_s,
            step: PlanStep {
                waypoints: parts.waypoints.clone(),
                lattice_waypoints: parts.lattice_waypoints.clone(),
                trajectory,
                objective: h.objective,
                lattice_objective: h.lattice_objective,
                gain: h.gain,
                evaluations: h.evaluations as usize,
                lattice_evaluations: h.lattice_evaluations as usize,
                precompute_s: h.precompute_s,
                lattice_s: h.lattice_s,
                optimise_s: h.optimise_s,
                fallback: h.note_text(),
                last: h.last != 0,
            },
            measurement_times_s: times,
            flown_s,
            time_scale,
            refused,
        };
        record.plan(plan, end);
    }
    record.executor(executor_record(config, &r, mission_time_s, ended));
    let mut outcome = record.finish(map, mission_time_s);
    let extra = serde_json::json!({
        "clock": args.common.clock.name(),
        "speed": args.common.speed,
        "domain": args.common.domain,
        "latency_ms": latency_ms,
        "pipeline": {
            "captures": frames_total,
            "batches_refused_by_fusion": rejected,
            "frames_skipped_by_fusion": final_header.skipped_frames,
            "duplicate_batches_dropped_by_fusion": final_header.duplicate_batches,
            "fusion_epoch": final_header.epoch,
            "messages_refused_by_recorder": r.refused,
            "hover_s": r.hover_s.values().sum::<f64>(),
            "planning_wall_s": planning_s,
            "planning_charged_s": if args.common.clock == Clock::Realtime {
                r.hover_s.values().sum::<f64>()
            } else {
                0.0
            },
        },
    });
    let result = write_outcome(&run_dir, config, &mut outcome, "mission", extra);
    match result {
        Ok((final_metrics, averaged)) => {
            // Last, just before the run appears: until then the rows stay where the journal
            // says, so a recorder restarted meanwhile finds them.
            csv.finish(&ranges)?;
            if config.pipeline.fsync {
                run_dir.sync()?;
            }
            let out = run_dir.finish()?;
            if config.pipeline.fsync
                && let Some(parent) = out.parent()
            {
                std::fs::File::open(parent).and_then(|d| d.sync_all()).ok();
            }
            tracing::info!(
                "recorder: final Tr(P) = {:.4}, RMSE = {:.4}; time-averaged Tr(P) = {:.4}; run directory {}",
                final_metrics.trace,
                final_metrics.rmse,
                averaged.trace,
                out.display()
            );
            Ok(Outcome::Done)
        }
        Err(e) => {
            let e = anyhow::Error::from(e);
            if terrain_node::is_storage_failure(&e) {
                // Keep what was written (measurement rows, figures so far) for the user.
                tracing::error!(
                    "recorder: the run directory could not be finished; what was written is in {}",
                    run_dir.file("").display()
                );
            } else {
                run_dir.discard();
            }
            Err(e)
        }
    }
}

/// Per hop, from the camera's trigger on the machine's monotonic clock: p50, p99 and max in
/// milliseconds, and how many were measured. `fused_to_recorded` includes a restarted
/// recorder's wait for the replay.
fn latencies(r: &Record) -> serde_json::Value {
    let hop = |mut ms: Vec<f64>| {
        ms.sort_by(f64::total_cmp);
        let q = |p: f64| (!ms.is_empty()).then(|| ms[((ms.len() - 1) as f64 * p).round() as usize]);
        serde_json::json!({"p50": q(0.5), "p99": q(0.99), "max": ms.last(), "count": ms.len()})
    };
    let span = |from: u64, to: u64| (to >= from && from > 0).then(|| (to - from) as f64 / 1e6);
    let frames = r.frames.values();
    serde_json::json!({
        "capture_to_fused": hop(frames.clone().filter_map(|f| span(f.capture_ns, f.fused_ns)).collect()),
        "fused_to_recorded": hop(frames.filter_map(|f| span(f.fused_ns, f.received_ns)).collect()),
        "capture_to_plan": hop(r.plans.values().filter_map(|(h, _)| span(h.snapshot_capture_ns, h.published_ns)).collect()),
    })
}

/// What the executor reported; without its report (an executor that sent none), the kind from
/// the config, the ending from DONE and no counters.
fn executor_record(config: &Config, r: &Record, t_end_s: f64, ended: f64) -> ExecutorRecord {
    let report = r.report.unwrap_or_else(|| {
        tracing::warn!("recorder: no report from the executor; its counters are not recorded");
        FlightReport {
            kind: match config.executor.kind {
                ExecutorKind::Sim => executor_kind::SIM,
                ExecutorKind::Mavlink => executor_kind::MAVLINK,
                ExecutorKind::Images => executor_kind::IMAGES,
            },
            ended: ending_code(ended),
            t_s: t_end_s,
            ..FlightReport::default()
        }
    });
    if !r.tracking_complete() {
        tracing::warn!(
            "recorder: {} of the executor's {} tracking samples arrived",
            r.tracking.len(),
            report.link.tracking_samples
        );
    }
    ExecutorRecord {
        report,
        tracking: r.tracking.values().copied().collect(),
        pauses: r.pauses(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(kind: u32, plan: u64, t_s: f64, value: f64) -> Received {
        Received::Status {
            kind,
            plan,
            frames: 0,
            t_s,
            value,
        }
    }

    fn sample(sample: u64, t_s: f64) -> Received {
        Received::Tracking {
            sample,
            plan: 0,
            t_s,
            planned: [t_s, 0.0, 5.0],
            reported: [t_s, 0.5, 5.0],
        }
    }

    fn report(tracking_samples: u64) -> Received {
        Received::Report(FlightReport {
            kind: executor_kind::MAVLINK,
            ended: terrain_msgs::ending::PILOT,
            t_s: 30.0,
            origin_unix_ns: 7,
            link: terrain_record::summary::LinkSummary {
                tracking_samples,
                crc_errors: 3,
                ..Default::default()
            },
        })
    }

    /// What the executor sends over a mission with a slowed plan, a refused plan, two pauses (one
    /// resumed) and five tracking samples.
    fn executor_history() -> Vec<Received> {
        let mut items: Vec<Received> = (0..5).map(|k| sample(k, k as f64 * 0.05)).collect();
        items.extend([
            status(status::PLAN_SLOWED, 0, 0.0, 1.25),
            status(status::PLAN_FLOWN, 0, 0.0, 10.0),
            status(status::PLAN_REFUSED, 1, 10.0, 4.5),
            status(
                status::PAUSED,
                0,
                12.0,
                f64::from(terrain_msgs::ending::PILOT),
            ),
            status(status::RESUMED, 0, 15.0, 3.0),
            status(
                status::PAUSED,
                0,
                20.0,
                f64::from(terrain_msgs::ending::LINK_LOST),
            ),
            report(5),
            status(
                status::DONE,
                0,
                30.0,
                f64::from(terrain_msgs::ending::LINK_LOST),
            ),
        ]);
        items
    }

    #[test]
    fn resent_tracking_samples_reports_and_events_are_kept_once() {
        let mut r = Record::default();
        for item in executor_history() {
            assert!(r.take(&item), "{item:?}");
        }
        // The executor resends everything to a restarted recorder: nothing is new.
        for item in executor_history() {
            assert!(!r.take(&item), "{item:?}");
        }
        assert_eq!(r.tracking.len(), 5);
        assert_eq!(r.slowed, [(0, 1.25)].into());
        assert_eq!(r.plans_refused, [(1, 10.0)].into());
        assert_eq!(r.paused.len(), 2);
        assert_eq!(r.resumed.len(), 1);
        // A newer report replaces the old one.
        assert!(r.take(&report(6)));
        assert_eq!(r.report.unwrap().link.tracking_samples, 6);
        // A different factor for the same plan is news too.
        assert!(r.take(&status(status::PLAN_SLOWED, 0, 0.0, 1.5)));
        assert_eq!(r.slowed[&0], 1.5);
    }

    #[test]
    fn tracking_is_complete_once_every_counted_sample_is_in() {
        let mut r = Record::default();
        assert!(r.tracking_complete(), "no report: nothing to wait for");
        r.take(&report(3));
        assert!(!r.tracking_complete());
        for k in 0..3 {
            r.take(&sample(k, k as f64));
        }
        assert!(r.tracking_complete());
    }

    #[test]
    fn each_pause_is_paired_with_the_resumption_after_it() {
        let mut r = Record::default();
        for item in executor_history() {
            r.take(&item);
        }
        // Resumed at the very time it paused (mission time frozen while paused).
        r.take(&status(status::PAUSED, 0, 25.0, 1.0));
        r.take(&status(status::RESUMED, 0, 25.0, 4.0));
        let pauses = r.pauses();
        let expected = [
            (12.0, terrain_msgs::ending::PILOT, Some(3.0)),
            (20.0, terrain_msgs::ending::LINK_LOST, None),
            (25.0, terrain_msgs::ending::PILOT, Some(4.0)),
        ];
        assert_eq!(pauses.len(), expected.len());
        for (p, (t_s, cause, paused_s)) in pauses.iter().zip(expected) {
            assert_eq!((p.t_s, p.cause, p.paused_s), (t_s, cause, paused_s));
        }
        // A resumption without a pause is ignored.
        let mut lone = Record::default();
        lone.take(&status(status::RESUMED, 0, 5.0, 1.0));
        assert!(lone.pauses().is_empty());
    }

    #[test]
    fn refused_plans_are_waited_for_like_flown_ones() {
        let mut r = Record::default();
        for item in executor_history() {
            r.take(&item);
        }
        assert_eq!(r.plans_missing(), vec![0, 1]);
    }

    #[test]
    fn the_executor_record_comes_from_the_report_or_from_done() {
        let config = Config::paper_sim();
        let mut r = Record::default();
        for item in executor_history() {
            r.take(&item);
        }
        let e = executor_record(&config, &r, 30.0, 2.0);
        assert_eq!(e.report.kind, executor_kind::MAVLINK);
        assert_eq!(e.report.ended, terrain_msgs::ending::PILOT);
        assert_eq!(e.report.link.crc_errors, 3);
        assert_eq!(e.tracking.len(), 5);
        assert!(e.tracking.windows(2).all(|w| w[0].sample < w[1].sample));
        assert_eq!(e.pauses.len(), 2);
        // No report: the configured kind, DONE's ending, no counters.
        r.report = None;
        let e = executor_record(&config, &r, 30.0, 2.0);
        assert_eq!(e.report.kind, executor_kind::SIM);
        assert_eq!(e.report.ended, terrain_msgs::ending::LINK_LOST);
        assert_eq!(e.report.t_s, 30.0);
        assert_eq!(e.report.link.tracking_samples, 0);
        assert_eq!(ending_code(2.5), u32::MAX);
        assert_eq!(ending_code(-1.0), u32::MAX);
        assert_eq!(ending_code(f64::NAN), u32::MAX);
        assert_eq!(ending_code(3.0), 3);
    }

    #[test]
    fn a_restarted_recorder_restores_the_executor_side_from_its_journal() {
        let dir = std::env::temp_dir().join(format!("tipp-recorder-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("journal.bin");
        let (mut w, c) = LogWriter::open::<Received>(&path, JOURNAL_KIND, false).unwrap();
        assert!(c.records.is_empty());
        let mut before = Record::default();
        for item in executor_history() {
            if before.take(&item) {
                w.append(&item).unwrap();
            }
        }
        drop(w);
        let (_, c) = LogWriter::open::<Received>(&path, JOURNAL_KIND, false).unwrap();
        let mut after = Record::default();
        for item in &c.records {
            after.take(item);
        }
        let _ = std::fs::remove_dir_all(&dir);
        assert_eq!(after.tracking, before.tracking);
        assert_eq!(after.report, before.report);
        assert_eq!(after.slowed, before.slowed);
        assert_eq!(after.plans_refused, before.plans_refused);
        assert_eq!(after.paused, before.paused);
        assert_eq!(after.resumed, before.resumed);
        assert_eq!(after.tracking.len(), 5);
        assert!(after.report.is_some());
    }

    #[test]
    fn flown_plans_not_on_record_are_missing() {
        let flown: BTreeMap<u64, ()> = [(0, ()), (1, ()), (3, ())].into();
        let mut plans: BTreeMap<u64, ()> = [(0, ())].into();
        assert_eq!(keys_missing(&flown, &plans), vec![1, 3]);
        plans.extend([(1, ()), (2, ()), (3, ())]);
        assert!(keys_missing(&flown, &plans).is_empty());
    }
}
