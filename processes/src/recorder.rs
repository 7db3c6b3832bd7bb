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

use crate::common::{CommonArgs, Outcome, announce, exit_code, init_tracing};
use crate::durable::LogWriter;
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
use terrain_msgs::bus::{Bus, Pub, Svc, stream_publisher, subscriber, subscribers};
use terrain_msgs::{
    CONTRACT_VERSION, MEASUREMENT_F64S, PlanHeader, PlanParts, SnapshotHeader, StatusEvent,
    check_contract, decode_frame, decode_plan, decode_snapshot, measurement_f64s,
    measurement_from_f64s, role, status,
};
use terrain_planning::trajectory::Trajectory;
use terrain_record::{FrameSnapshot, MissionRecord, PlanRecord, RunDir, write_outcome};
use terrain_sim::ground_truth::GroundTruth;

#[derive(Debug, Parser)]
#[command(
    name = "terrain-recorder",
    about = "Pipeline process: records the mission and writes its run directory",
    long_about = "Subscribes `terrain-ipp/v2/frames`, `terrain-ipp/v2/snapshot`, \
                  `terrain-ipp/v2/plan` and `terrain-ipp/v2/status`; publishes \
                  `terrain-ipp/v2/status` (STARTED, FINISHED). After the executor's DONE and the \
                  snapshot that includes the last frame, writes --out like `terrain-ipp sim` \
                  (map, metrics after each frame, measurements, plans, flown trajectory, \
                  figures, summary). With --state-dir it survives a crash."
)]
pub struct RecorderArgs {
    #[command(flatten)]
    pub common: CommonArgs,
    /// Planner name recorded in summary.json.
    #[arg(long, default_value = "cmaes", value_parser = parse_planner)]
    pub planner: PlannerChoice,
    /// Run directory to write.
    #[arg(long)]
    pub out: PathBuf,
}

fn parse_planner(s: &str) -> Result<PlannerChoice, String> {
    s.parse()
}

pub fn main_from(args: impl IntoIterator<Item = OsString>) -> ExitCode {
    let args = RecorderArgs::parse_from(args);
    init_tracing("recorder", &args.common.log_level);
    exit_code(
        "recorder",
        args.common.load_config().and_then(|c| run(&args, &c)),
    )
}

type Snapshot = iceoryx2::sample::Sample<Svc, [f64], SnapshotHeader>;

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
    final_map: Option<Snapshot>,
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
                        measurements: measurements.iter().map(measurement_from_f64s).collect(),
                        metrics: m,
                    },
                );
                true
            }
            Received::Plan { header, payload } => {
                let Some(h) = PlanHeader::from_words(header) else {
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

pub fn run(args: &RecorderArgs, config: &Config) -> anyhow::Result<Outcome> {
    let common = &args.common;
    let bus = Bus::new(&common.domain, "recorder")?;
    let poll = common.poll(config);
    let grid = Grid::from_config(&config.grid);
    let truth = GroundTruth::from_config(config, common.seed)?;
    let threshold = config.metrics.interesting_threshold;
    let run_dir = RunDir::create(&args.out)?;

    let frames = subscriber(&bus.frames()?, "frames")?;
    let snapshots = subscriber(&bus.snapshots()?, "snapshot")?;
    let plans = subscriber(&bus.plans()?, "plan")?;
    let status_sub = subscriber(&bus.status()?, "status")?;
    let status_pub = stream_publisher(&bus.status()?, "status")?;
    let mut r = Record::default();
    let mut journal = match common.role_state("recorder")? {
        Some(dir) => {
            let (w, c) = LogWriter::open::<Received>(
                &dir.join("journal.bin"),
                JOURNAL_KIND,
                config.pipeline.fsync,
            )?;
            for item in &c.records {
                r.take(item, &truth.values, threshold);
            }
            if !c.records.is_empty() {
                tracing::info!(
                    "recorder: restored {} frames, {} plans from its journal",
                    r.frames.len(),
                    r.plans.len()
                );
            }
            Some(w)
        }
        None => None,
    };
    announce(
        &status_pub,
        role::RECORDER,
        r.first_missing(),
        common.incarnation,
    )?;
    let mut keep = |r: &mut Record, item: Received| -> anyhow::Result<()> {
        if r.take(&item, &truth.values, threshold)
            && let Some(w) = &mut journal
        {
            w.append(&item)?;
        }
        Ok(())
    };
    let mut waited_final = Duration::ZERO;
    loop {
        while let Some(s) = frames.receive()? {
            let h = *s.user_header();
            match decode_frame(&h, s.payload(), &grid) {
                Ok(parts) => keep(
                    &mut r,
                    Received::Frame {
                        frame: h.frame,
                        plan: h.plan,
                        t_s: h.t_s,
                        pose: h.pose,
                        update_s: h.update_s,
                        mean: parts.mean.to_vec(),
                        variances: parts.variances.to_vec(),
                        measurements: parts.measurements.iter().map(measurement_f64s).collect(),
                    },
                )?,
                Err(e) => {
                    r.refused += 1;
                    tracing::error!("recorder: refused frame report: {e}");
                }
            }
        }
        while let Some(s) = snapshots.receive()? {
            let h = *s.user_header();
            let (mean, cov) = match decode_snapshot(&h, s.payload(), &grid) {
                Ok(v) => v,
                Err(e) => {
                    r.refused += 1;
                    tracing::error!("recorder: refused snapshot: {e}");
                    continue;
                }
            };
            if h.version == 0 && h.epoch == 0 {
                let variances = terrain_mapping::fusion::diagonal(cov, grid.cells());
                let m = metrics::compute(mean, &variances, &truth.values, threshold);
                r.prior = Some(m);
            }
            r.prior_build_s = h.prior_build_s;
            // The newest map; the one that includes the last frame closes the mission.
            r.final_map = Some(s);
        }
        while let Some(s) = plans.receive()? {
            let h = *s.user_header();
            match decode_plan(&h, s.payload()) {
                Ok(_) => keep(
                    &mut r,
                    Received::Plan {
                        header: h.to_words(),
                        payload: s.payload().to_vec(),
                    },
                )?,
                Err(e) => {
                    r.refused += 1;
                    tracing::error!("recorder: refused plan: {e}");
                }
            }
        }
        while let Some(s) = status_sub.receive()? {
            let s = *s.payload();
            if check_contract("status", s.contract).is_err() {
                r.refused += 1;
                continue;
            }
            // A fusion killed after journaling a frame but before publishing its report restores
            // the frame without sending it; announcing again makes it replay what is missing.
            if s.kind == status::STARTED && s.plan == role::FUSION && s.value > 0.0 {
                let from = r.first_missing();
                tracing::info!("recorder: fusion restarted; asking for frame reports from {from}");
                announce(&status_pub, role::RECORDER, from, common.incarnation)?;
            }
            if matches!(s.kind, status::PLAN_FLOWN | status::HOVER | status::DONE) {
                keep(
                    &mut r,
                    Received::Status {
                        kind: s.kind,
                        plan: s.plan,
                        frames: s.frames,
                        t_s: s.t_s,
                        value: s.value,
                    },
                )?;
            }
        }
        let closing = r.final_map.as_ref().map(|s| *s.user_header());
        if let (Some((_, frames_total)), Some(h)) = (r.done, closing)
            && h.next_frame >= frames_total
            && r.frames.len() as u64 >= h.frames_fused
            && r.plans_missing().is_empty()
        {
            let outcome = finish(args, config, run_dir, r, truth, grid)?;
            announce_finished(&status_pub)?;
            // A dropped publisher takes its unread samples along: stay until the others, who
            // leave on FINISHED, have read it (or a few seconds).
            let status_service = bus.status()?;
            let t0 = std::time::Instant::now();
            while subscribers(&status_service) > 1 && t0.elapsed() < Duration::from_secs(5) {
                if !bus.wait(poll) {
                    break;
                }
            }
            return Ok(outcome);
        }
        if r.done.is_some() {
            waited_final += poll;
            if waited_final > Duration::from_secs_f64(config.pipeline.startup_timeout_s) {
                let missing = r.plans_missing();
                if !missing.is_empty() {
                    anyhow::bail!("the mission ended but flown plans {missing:?} never arrived");
                }
                anyhow::bail!("the mission ended but the final snapshot never arrived");
            }
        }
        if !bus.wait(poll) {
            run_dir.discard();
            return Ok(Outcome::Interrupted);
        }
    }
}

fn announce_finished(status_pub: &Pub<StatusEvent>) -> anyhow::Result<()> {
    status_pub.send_copy(StatusEvent {
        contract: CONTRACT_VERSION,
        kind: status::FINISHED,
        ..Default::default()
    })?;
    Ok(())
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
    let (mean, cov) = decode_snapshot(snapshot.user_header(), snapshot.payload(), &grid)?;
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
            "planning_charged_s": if args.common.clock == crate::common::Clock::Realtime {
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
