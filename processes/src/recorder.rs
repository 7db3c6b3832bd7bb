//! **recorder**: listens to everything and, when the mission is over, writes the same run
//! directory as `terrain-ipp sim` (metrics against the seed's ground truth after every frame).
//!
//! Subscribes `capture`, `measurements`, `frames`, `snapshot`, `plan`, `status`.

use crate::common::{CommonArgs, Outcome, exit_code, init_tracing};
use clap::Parser;
use std::collections::BTreeMap;
use std::ffi::OsString;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;
use terrain_config::Config;
use terrain_mapping::metrics::{self, MapMetrics};
use terrain_mapping::{GaussianMap, Grid, Measurement};
use terrain_msgs::SnapshotHeader;
use terrain_msgs::bus::{Bus, Svc, subscriber};
use terrain_msgs::{
    PlanHeader, PlanParts, check_contract, decode_batch, decode_frame, decode_plan,
    decode_snapshot, status,
};
use terrain_planning::trajectory::Trajectory;
use terrain_sim::ground_truth::GroundTruth;
use terrain_sim::mission::{
    FrameSnapshot, MissionOutcome, PlanRecord, PlannerChoice, TRAJECTORY_HZ, write_outcome,
};
use terrain_sim::rundir::{RunDir, RunLog};

#[derive(Debug, Parser)]
#[command(
    name = "terrain-recorder",
    about = "Pipeline process: records the mission and writes its run directory",
    long_about = "Subscribes `terrain-ipp/v1/capture`, `terrain-ipp/v1/measurements`, \
                  `terrain-ipp/v1/frames`, `terrain-ipp/v1/snapshot`, `terrain-ipp/v1/plan` and \
                  `terrain-ipp/v1/status`. After the executor's DONE and the snapshot that \
                  includes the last frame, writes --out like `terrain-ipp sim` (map, metrics \
                  after each frame, measurements, plans, flown trajectory, figures, summary)."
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

struct Flown {
    t_start_s: f64,
    flown_s: f64,
}

#[derive(Default)]
struct Record {
    /// Plan of each frame (from the capture events).
    frame_plan: BTreeMap<u64, u64>,
    batches: BTreeMap<u64, Vec<Measurement>>,
    log: RunLog,
    frames: Vec<FrameSnapshot>,
    fusion_s: Vec<f64>,
    plans: BTreeMap<u64, (PlanHeader, PlanParts)>,
    flown: BTreeMap<u64, Flown>,
    hover_s: f64,
    prior: Option<MapMetrics>,
    prior_build_s: f64,
    /// The newest valid snapshot, held in shared memory (copied once, at the end).
    final_map: Option<Snapshot>,
    done: Option<(f64, u64)>,
    refused: u64,
}

pub fn run(args: &RecorderArgs, config: &Config) -> anyhow::Result<Outcome> {
    let common = &args.common;
    let bus = Bus::new(&common.domain, "recorder")?;
    let poll = common.poll(config);
    let grid = Grid::from_config(&config.grid);
    let truth = GroundTruth::from_config(config, common.seed)?;
    let threshold = config.metrics.interesting_threshold;
    let run_dir = RunDir::create(&args.out)?;

    let captures = subscriber(&bus.captures()?, "capture")?;
    let batches = subscriber(&bus.measurements()?, "measurements")?;
    let frames = subscriber(&bus.frames()?, "frames")?;
    let snapshots = subscriber(&bus.snapshots()?, "snapshot")?;
    let plans = subscriber(&bus.plans()?, "plan")?;
    let status_sub = subscriber(&bus.status()?, "status")?;
    let mut r = Record {
        log: RunLog::new(),
        ..Record::default()
    };
    let mut waited_final = Duration::ZERO;
    loop {
        while let Some(c) = captures.receive()? {
            let c = c.payload();
            r.frame_plan.insert(c.frame, c.plan);
        }
        while let Some(s) = batches.receive()? {
            match decode_batch(s.user_header(), s.payload(), &grid) {
                Ok(b) => {
                    r.batches.insert(s.user_header().frame, b);
                }
                Err(e) => {
                    r.refused += 1;
                    tracing::warn!("recorder: not recording a refused batch: {e}");
                }
            }
        }
        while let Some(s) = frames.receive()? {
            let h = *s.user_header();
            let (mean, variances) = match decode_frame(&h, s.payload(), &grid) {
                Ok(v) => v,
                Err(e) => {
                    r.refused += 1;
                    tracing::error!("recorder: refused frame report: {e}");
                    continue;
                }
            };
            let batch = r.batches.remove(&h.frame).unwrap_or_default();
            let m = metrics::compute(mean, variances, &truth.values, threshold);
            r.log
                .frame(h.frame, h.t_s, (h.pose[0], h.pose[1], h.pose[2]), &batch, m);
            r.frames.push(FrameSnapshot {
                t_s: h.t_s,
                mean: mean.to_vec(),
                variances: variances.to_vec(),
            });
            r.fusion_s.push(h.update_s);
            tracing::info!(
                "t = {:6.1} s  capture {:>3} at ({:6.2}, {:6.2}, {:5.2}) m  Tr(P) = {:9.4}  RMSE = {:.4}",
                h.t_s,
                h.frame,
                h.pose[0],
                h.pose[1],
                h.pose[2],
                m.trace,
                m.rmse
            );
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
            if h.version == 0 {
                let variances: Vec<f64> = (0..grid.cells())
                    .map(|i| cov[i * grid.cells() + i])
                    .collect();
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
                Ok(p) => {
                    r.plans.insert(h.plan, (h, p));
                }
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
            match s.kind {
                status::PLAN_FLOWN => {
                    r.flown.insert(
                        s.plan,
                        Flown {
                            t_start_s: s.t_s,
                            flown_s: s.value,
                        },
                    );
                }
                status::HOVER => r.hover_s += s.value,
                status::DONE => r.done = Some((s.t_s, s.frames)),
                _ => {}
            }
        }
        let closing = r.final_map.as_ref().map(|s| *s.user_header());
        if let (Some((_, frames_total)), Some(h)) = (r.done, closing)
            && h.frames_fused + h.rejected_batches >= frames_total
            && r.log.metrics.len() as u64 >= h.frames_fused
        {
            return finish(args, config, run_dir, r, truth, grid);
        }
        if r.done.is_some() {
            waited_final += poll;
            if waited_final > Duration::from_secs_f64(config.pipeline.startup_timeout_s) {
                anyhow::bail!("the mission ended but the final snapshot never arrived");
            }
        }
        if !bus.wait(poll) {
            run_dir.discard();
            return Ok(Outcome::Interrupted);
        }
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
    let rejected = snapshot.user_header().rejected_batches;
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
            let mut prior = terrain_mapping::prior_map(config, terrain_mapping::Par::Seq)?;
            let n = grid.cells();
            let cov = prior.covariance();
            let variances: Vec<f64> = (0..n).map(|i| cov[i * n + i]).collect();
            metrics::compute(
                &prior.mean,
                &variances,
                &truth.values,
                config.metrics.interesting_threshold,
            )
        }
    };
    let opts_coeffs = config.planning.polynomial_coeffs;
    let mut plans = Vec::new();
    let mut path = Vec::new();
    let mut next_tick: u64 = 0;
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
        while (next_tick as f64) / TRAJECTORY_HZ <= end + 1e-9 {
            let t_abs = next_tick as f64 / TRAJECTORY_HZ;
            path.push((t_abs, trajectory.position(t_abs - f.t_start_s)));
            next_tick += 1;
        }
        let times: Vec<f64> = r
            .frame_plan
            .iter()
            .filter(|(_, p)| *p == index)
            .filter_map(|(frame, _)| r.log.metrics.get(*frame as usize).map(|(t, _)| *t))
            .collect();
        planning_s.push(h.planning_s);
        plans.push(PlanRecord {
            index: *index as usize,
            t_start_s: f.t_start_s,
            waypoints: parts.waypoints.clone(),
            lattice_waypoints: parts.lattice_waypoints.clone(),
            trajectory,
            measurement_times_s: times,
            flown_s: f.flown_s,
            objective: h.objective,
            lattice_objective: h.lattice_objective,
            gain: h.gain,
            evaluations: h.evaluations as usize,
            lattice_evaluations: h.lattice_evaluations as usize,
            precompute_s: h.precompute_s,
            lattice_s: h.lattice_s,
            optimise_s: h.optimise_s,
            fallback: h.note_text(),
        });
    }
    let mut outcome = MissionOutcome {
        planner: args.planner,
        seed: args.common.seed,
        truth,
        map,
        prior_metrics,
        log: r.log,
        trajectory: path,
        plans,
        frames: r.frames,
        prior_build_s,
        fusion_s: r.fusion_s,
        mission_time_s,
    };
    let extra = serde_json::json!({
        "clock": args.common.clock.name(),
        "speed": args.common.speed,
        "domain": args.common.domain,
        "pipeline": {
            "batches_refused_by_fusion": rejected,
            "messages_refused_by_recorder": r.refused,
            "hover_s": r.hover_s,
            "planning_wall_s": planning_s,
            "planning_charged_s": if args.common.clock == crate::common::Clock::Realtime {
                r.hover_s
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
