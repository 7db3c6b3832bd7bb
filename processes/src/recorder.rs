//! **recorder**: listens to everything and, when the mission is over, writes the same run
//! directory as `terrain-ipp sim` (metrics against the seed's ground truth after every frame),
//! then announces FINISHED.
//!
//! Supervised (`--state-dir`), everything it receives goes to a journal first; a restarted
//! recorder replays it and announces itself, and fusion (frame reports), the planner (plans) and
//! the executor (status history) resend what it may have missed. Frames are kept by number, so
//! a resend is recorded once.
//!
//! Subscribes `frames`, `snapshot`, `plan`, `status`; publishes `status`.

use crate::convert::{measurement, shape};
use crate::durable::{LogWriter, plan_header_from_words, plan_header_to_words};
use clap::Parser;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::ffi::OsString;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;
use terrain_config::Config;
use terrain_mapping::metrics::{self, MapMetrics};
use terrain_mapping::{GaussianMap, Grid, Measurement};
use terrain_mission::{PlanStep, PlannerChoice};
use terrain_msgs::{
    FrameHeader, MEASUREMENT_F64S, MapShape, PlanHeader, PlanParts, Role, SnapshotHeader,
    StatusEvent, decode_frame, decode_plan, decode_snapshot, measurement_f64s,
    measurement_from_f64s, status,
};
use terrain_node::bus::{SnapshotSample, Sub, subscriber, subscribers};
use terrain_node::{Clock, CommonArgs, Flow, Node, Outcome, Process};
use terrain_planning::trajectory::Trajectory;
// Mission records and run-directory writing, shared with `terrain-ipp sim`.
use terrain_record::{FrameSnapshot, MissionRecord, PlanRecord, RunDir, write_outcome};
use terrain_sim::ground_truth::GroundTruth;

#[derive(Debug, Parser)]
#[command(
    name = "terrain-recorder",
    about = "Pipeline process: records the mission and writes its run directory",
    long_about = "Subscribes `frames`, `snapshot`, \
                  `plan` and `status`; publishes \
                  `status` (STARTED, FINISHED). After the executor's DONE and the \
                  snapshot that includes the last frame, writes --out like `terrain-ipp sim` \
                  (map, metrics after each frame, measurements, plans, flown trajectory, \
                  figures, summary). With --state-dir it survives a crash."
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

terrain_node::process_args!(RecorderArgs);

pub fn main_from(args: impl IntoIterator<Item = OsString>) -> ExitCode {
    terrain_node::main("recorder", args, run)
}

pub const JOURNAL_KIND: &[u8; 4] = b"RJRN";

/// What the recorder journals.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Received {
    Frame {
        frame: u64,
        plan: u64,
        t_s: f64,
        pose: [f64; 3],
        update_s: f64,
        mean: Vec<f64>,
        variances: Vec<f64>,
        measurements: Vec<[f64; MEASUREMENT_F64S]>,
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
}

struct Flown {
    t_start_s: f64,
    flown_s: f64,
}

struct FrameData {
    plan: u64,
    t_s: f64,
    pose: [f64; 3],
    update_s: f64,
    mean: Vec<f64>,
    variances: Vec<f64>,
    measurements: Vec<Measurement>,
    metrics: MapMetrics,
}

#[derive(Default)]
struct Record {
    frames: BTreeMap<u64, FrameData>,
    plans: BTreeMap<u64, (PlanHeader, PlanParts)>,
    flown: BTreeMap<u64, Flown>,
    /// Hover time by the plan waited for (a resent event counts once).
    hover_s: BTreeMap<u64, f64>,
    prior: Option<MapMetrics>,
    prior_build_s: f64,
    /// The newest valid snapshot, held in shared memory (copied once, at the end).
    final_map: Option<SnapshotSample>,
    done: Option<(f64, u64)>,
    refused: u64,
}

impl Record {
    /// Takes one received item; false if it was known already (a resend).
    fn take(&mut self, item: &Received, truth: &[f64], threshold: f64) -> bool {
        match item {
            Received::Frame {
                frame,
                plan,
                t_s,
                pose,
                update_s,
                mean,
                variances,
                measurements,
            } => {
                if self.frames.contains_key(frame) {
                    return false;
                }
                let m = metrics::compute(mean, variances, truth, threshold);
                tracing::info!(
                    "t = {:6.1} s  capture {:>3} at ({:6.2}, {:6.2}, {:5.2}) m  Tr(P) = {:9.4}  RMSE = {:.4}",
                    t_s,
                    frame,
                    pose[0],
                    pose[1],
                    pose[2],
                    m.trace,
                    m.rmse
                );
                self.frames.insert(
                    *frame,
                    FrameData {
                        plan: *plan,
                        t_s: *t_s,
                        pose: *pose,
                        update_s: *update_s,
                        mean: mean.clone(),
                        variances: variances.clone(),
                        measurements: measurements
                            .iter()
                            .map(|m| measurement(&measurement_from_f64s(m)))
                            .collect(),
                        metrics: m,
                    },
                );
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
                status::DONE => self.done.replace((*t_s, *frames)).is_none(),
                _ => false,
            },
        }
    }

    /// Plans the executor reports flown but not on record. A restarted recorder can hear the
    /// executor's whole status history, DONE last, before the planner's resend of the plans
    /// arrives on its own service; finishing then would cut the trajectory short.
    fn plans_missing(&self) -> Vec<u64> {
        keys_missing(&self.flown, &self.plans)
    }

    /// The lowest frame not on record: where a restarted recorder asks fusion to replay from.
    fn first_missing(&self) -> u64 {
        let mut k = 0;
        for f in self.frames.keys() {
            if *f != k {
                break;
            }
            k += 1;
        }
        k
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
    r: Record,
    journal: Option<LogWriter>,
    waited_final: Duration,
}

pub fn run(args: &RecorderArgs, config: &Config) -> anyhow::Result<Outcome> {
    let mut node = Node::open(Role::Recorder, &args.common, config)?;
    let grid = Grid::from_config(&config.grid);
    let bus = &node.bus;
    let mut rec = Recorder {
        args,
        config,
        grid,
        shape: shape(&grid),
        truth: GroundTruth::from_config(config, args.common.seed)?,
        threshold: config.metrics.interesting_threshold,
        run_dir: Some(RunDir::create(&args.out)?),
        frames: subscriber(&bus.frames()?, "frames")?,
        snapshots: subscriber(&bus.snapshots()?, "snapshot")?,
        plans: subscriber(&bus.plans()?, "plan")?,
        r: Record::default(),
        journal: None,
        waited_final: Duration::ZERO,
    };
    if let Some(dir) = &node.state {
        rec.restore(&dir.join("journal.bin"))?;
    }
    node.announce(rec.r.first_missing())?;
    let outcome = terrain_node::run(&mut node, &mut rec)?;
    if outcome == Outcome::Interrupted
        && let Some(d) = rec.run_dir.take()
    {
        d.discard();
    }
    Ok(outcome)
}

impl Recorder<'_> {
    fn restore(&mut self, path: &std::path::Path) -> anyhow::Result<()> {
        let (w, c) = LogWriter::open::<Received>(path, JOURNAL_KIND, self.config.pipeline.fsync)?;
        for item in &c.records {
            self.r.take(item, &self.truth.values, self.threshold);
        }
        if !c.records.is_empty() {
            tracing::info!(
                "recorder: restored {} frames, {} plans from its journal",
                self.r.frames.len(),
                self.r.plans.len()
            );
        }
        self.journal = Some(w);
        Ok(())
    }

    /// Records an item (journaled first) unless it is known already.
    fn keep(&mut self, item: Received) -> anyhow::Result<()> {
        if self.r.take(&item, &self.truth.values, self.threshold)
            && let Some(w) = &mut self.journal
        {
            w.append(&item)?;
        }
        Ok(())
    }

    fn take_inputs(&mut self) -> anyhow::Result<()> {
        while let Some(s) = self.frames.receive()? {
            let h = *s.user_header();
            match decode_frame(&h, s.payload(), &self.shape) {
                Ok(parts) => self.keep(Received::Frame {
                    frame: h.frame,
                    plan: h.plan,
                    t_s: h.t_s,
                    pose: h.pose,
                    update_s: h.update_s,
                    mean: parts.mean.to_vec(),
                    variances: parts.variances.to_vec(),
                    measurements: parts.measurements.iter().map(measurement_f64s).collect(),
                })?,
                Err(e) => {
                    self.r.refused += 1;
                    tracing::error!("recorder: refused frame report: {e}");
                }
            }
        }
        while let Some(s) = self.snapshots.receive()? {
            let h = *s.user_header();
            let (mean, cov) = match decode_snapshot(&h, s.payload(), &self.shape) {
                Ok(v) => v,
                Err(e) => {
                    self.r.refused += 1;
                    tracing::error!("recorder: refused snapshot: {e}");
                    continue;
                }
            };
            if h.version == 0 && h.epoch == 0 {
                let variances = terrain_mapping::fusion::diagonal(cov, self.grid.cells());
                let m = metrics::compute(mean, &variances, &self.truth.values, self.threshold);
                self.r.prior = Some(m);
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
        Ok(())
    }

    /// Everything is in: DONE, the snapshot with the last frame, every frame and flown plan.
    fn complete(&self) -> bool {
        let closing = self.r.final_map.as_ref().map(|s| *s.user_header());
        matches!((self.r.done, closing), (Some((_, frames_total)), Some(h))
            if h.next_frame >= frames_total
                && self.r.frames.len() as u64 >= h.frames_fused
                && self.r.plans_missing().is_empty())
    }
}

impl Process for Recorder<'_> {
    fn on_status(&mut self, node: &Node, s: &StatusEvent) -> anyhow::Result<()> {
        // A fusion killed after journaling a frame but before publishing its report restores
        // the frame without sending it; announcing again makes it replay what is missing.
        if s.kind == status::STARTED && s.sender() == Some(Role::Fusion) && s.incarnation > 0 {
            let from = self.r.first_missing();
            tracing::info!("recorder: fusion restarted; asking for frame reports from {from}");
            node.announce(from)?;
        }
        if matches!(s.kind, status::PLAN_FLOWN | status::HOVER | status::DONE) {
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
        if self.complete()
            && let Some(run_dir) = self.run_dir.take()
        {
            let mut r = std::mem::take(&mut self.r);
            r.refused += node.refused_status;
            let truth = self.truth.clone();
            let outcome = finish(self.args, self.config, run_dir, r, truth, self.grid)?;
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

fn finish(
    args: &RecorderArgs,
    config: &Config,
    run_dir: RunDir,
    mut r: Record,
    truth: GroundTruth,
    grid: Grid,
) -> anyhow::Result<Outcome> {
    let (mission_time_s, _) = r.done.expect("finish after DONE");
    let snapshot = r.final_map.take().expect("finish with the final map");
    let final_header = *snapshot.user_header();
    let rejected = final_header.rejected_batches;
    let (mean, cov) = decode_snapshot(snapshot.user_header(), snapshot.payload(), &shape(&grid))?;
    let mut map = GaussianMap::new(grid, 0.0, cov.to_vec());
    map.mean = mean.to_vec();
    drop(snapshot);
    let prior_build_s = r.prior_build_s;
    // The prior snapshot can be overwritten by a newer one before it is read (the snapshot
    // service keeps only the newest): then rebuild the same prior here.
    let prior_metrics = match r.prior {
        Some(m) => m,
        None => {
            let prior = terrain_mapping::prior_map(config, terrain_mapping::Par::Seq)?;
            let variances = prior.variances();
            metrics::compute(
                &prior.mean,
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
    );
    let frame_plans: Vec<(u64, f64)> = r.frames.values().map(|f| (f.plan, f.t_s)).collect();
    for (frame, f) in std::mem::take(&mut r.frames) {
        let snapshot = FrameSnapshot {
            t_s: f.t_s,
            mean: f.mean,
            variances: f.variances,
        };
        record.frame(
            frame,
            f.pose,
            &f.measurements,
            f.metrics,
            snapshot,
            f.update_s,
        );
    }
    let mut planning_s = Vec::new();
    for (index, (h, parts)) in &r.plans {
        let Some(f) = r.flown.get(index) else {
            continue;
        };
        let trajectory = Trajectory::from_parts(
            h.coeffs as usize,
            h.derivative as usize,
            parts.durations_s.clone(),
            parts.coefficients.clone(),
        )?;
        if h.coeffs as usize != opts_coeffs {
            tracing::warn!("recorder: plan {index} uses {} coefficients", h.coeffs);
        }
        let end = f.t_start_s + f.flown_s;
        let times: Vec<f64> = frame_plans
            .iter()
            .filter(|(p, _)| p == index)
            .map(|(_, t)| *t)
            .collect();
        planning_s.push(h.planning_s);
        let plan = PlanRecord {
            index: *index as usize,
            t_start_s: f.t_start_s,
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
            flown_s: f.flown_s,
        };
        record.plan(plan, end);
    }
    let mut outcome = record.finish(map, mission_time_s);
    let extra = serde_json::json!({
        "clock": args.common.clock.name(),
        "speed": args.common.speed,
        "domain": args.common.domain,
        "pipeline": {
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
            let out = run_dir.finish()?;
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
            run_dir.discard();
            Err(e.into())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flown_plans_not_on_record_are_missing() {
        let flown: BTreeMap<u64, ()> = [(0, ()), (1, ()), (3, ())].into();
        let mut plans: BTreeMap<u64, ()> = [(0, ())].into();
        assert_eq!(keys_missing(&flown, &plans), vec![1, 3]);
        plans.extend([(1, ()), (2, ()), (3, ())]);
        assert!(keys_missing(&flown, &plans).is_empty());
    }
}
