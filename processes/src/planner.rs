//! **planner**: answers each plan request with a plan made on a map snapshot read in place from
//! shared memory (no copy: the objective's `MapView` borrows the sample's slice while the
//! CMA-ES population is evaluated on all cores).
//!
//! It keeps every plan it published (on disk with `--state-dir`): a repeated request (the
//! executor restarted, or this planner did) gets the same plan again, and a restarted recorder
//! gets all of them. A restarted planner resumes from the newest snapshot (history 1).
//!
//! Subscribes `plan_request`, `snapshot`, `status`; publishes `plan`, `status`.

use crate::common::{Clock, CommonArgs, Ending, Outcome, announce, exit_code, init_tracing};
use crate::durable::LogWriter;
use clap::Parser;
use std::collections::BTreeMap;
use std::ffi::OsString;
use std::process::ExitCode;
use std::time::Instant;
use terrain_config::Config;
use terrain_mapping::{Grid, SensorModel};
use terrain_mission::{PlannerChoice, plan_step, replan_settings};
use terrain_msgs::bus::{
    Bus, MAX_PLAN_VALUES, Pub, Sub, Svc, slice_publisher, stream_publisher, subscriber,
};
use terrain_msgs::{
    PlanHeader, PlanParts, PlanRequest, SnapshotHeader, check_contract, decode_snapshot,
    encode_plan, monotonic_ns, role, status,
};
use terrain_planning::objective::MapView;

#[derive(Debug, Parser)]
#[command(
    name = "terrain-planner",
    about = "Pipeline process: plans on the newest map snapshot (lattice, CMA-ES, IP, BO, RIG-tree or coverage)",
    long_about = "Subscribes `terrain-ipp/v2/plan_request`, `terrain-ipp/v2/snapshot` and \
                  `terrain-ipp/v2/status`; publishes `terrain-ipp/v2/plan` (PlanHeader + \
                  waypoints, lattice waypoints, segment durations, coefficients). In lockstep a \
                  request is answered on the first snapshot that includes every frame it asks \
                  for; in realtime on the newest snapshot. A snapshot of the wrong size or \
                  contract is refused and counted; the planner waits for a good one."
)]
pub struct PlannerArgs {
    #[command(flatten)]
    pub common: CommonArgs,
    #[arg(long, default_value = "cmaes", value_parser = parse_planner)]
    pub planner: PlannerChoice,
}

fn parse_planner(s: &str) -> Result<PlannerChoice, String> {
    s.parse()
}

pub fn main_from(args: impl IntoIterator<Item = OsString>) -> ExitCode {
    let args = PlannerArgs::parse_from(args);
    init_tracing("planner", &args.common.log_level);
    exit_code(
        "planner",
        args.common.load_config().and_then(|c| run(&args, &c)),
    )
}

type Snapshot = iceoryx2::sample::Sample<Svc, [f64], SnapshotHeader>;

/// Keeps the newest snapshot that passes the contract checks.
struct Latest {
    sub: Sub<[f64], SnapshotHeader>,
    sample: Option<Snapshot>,
    refused: u64,
}

impl Latest {
    fn refresh(&mut self, grid: &Grid) -> anyhow::Result<()> {
        while let Some(s) = self.sub.receive()? {
            match decode_snapshot(s.user_header(), s.payload(), grid) {
                // A non-finite mean or covariance would make every objective NaN.
                Ok(_) if let Some(i) = s.payload().iter().position(|v| !v.is_finite()) => {
                    self.refused += 1;
                    tracing::error!(
                        "planner: refused snapshot {}: value {i} = {} is not finite",
                        s.user_header().version,
                        s.payload()[i]
                    );
                }
                Ok(_) => self.sample = Some(s),
                Err(e) => {
                    self.refused += 1;
                    tracing::error!("planner: refused snapshot: {e}");
                }
            }
        }
        Ok(())
    }

    fn covers(&self, frames: u64) -> bool {
        self.sample.as_ref().is_some_and(|s| {
            let h = s.user_header();
            h.next_frame >= frames
        })
    }
}

pub const PLAN_LOG_KIND: &[u8; 4] = b"PLOG";

/// A published plan: header words ([`PlanHeader::to_words`]), payload, and the request's start
/// (a repeated request from the same start gets the same plan).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PlanRecord {
    pub header: Vec<u64>,
    pub payload: Vec<f64>,
    pub start: [f64; 3],
}

fn send_plan(
    plans: &Pub<[f64], PlanHeader>,
    header: &PlanHeader,
    payload: &[f64],
) -> anyhow::Result<()> {
    let mut sample = plans.loan_slice_uninit(payload.len())?;
    *sample.user_header_mut() = *header;
    sample.write_from_slice(payload).send()?;
    Ok(())
}

pub fn run(args: &PlannerArgs, config: &Config) -> anyhow::Result<Outcome> {
    let common = &args.common;
    let bus = Bus::new(&common.domain, "planner")?;
    let poll = common.poll(config);
    let grid = Grid::from_config(&config.grid);
    let sensor = SensorModel::from_config(&config.sensor);
    let settings = replan_settings(config, &grid, &sensor);
    let requests = subscriber(&bus.plan_requests()?, "plan_request")?;
    let status_sub = subscriber(&bus.status()?, "status")?;
    let plans = slice_publisher(&bus.plans()?, "plan", MAX_PLAN_VALUES, true)?;
    let status_pub = stream_publisher(&bus.status()?, "status")?;
    let mut latest = Latest {
        sub: subscriber(&bus.snapshots()?, "snapshot")?,
        sample: None,
        refused: 0,
    };
    let state = common.role_state("planner")?;
    let mut published: BTreeMap<u64, PlanRecord> = BTreeMap::new();
    let mut log = match &state {
        Some(dir) => {
            let (w, c) = LogWriter::open::<PlanRecord>(
                &dir.join("plans.bin"),
                PLAN_LOG_KIND,
                config.pipeline.fsync,
            )?;
            for r in c.records {
                match PlanHeader::from_words(&r.header) {
                    Some(h) => {
                        published.insert(h.plan, r);
                    }
                    None => anyhow::bail!(
                        "plan log {}: a record has {} header words",
                        dir.join("plans.bin").display(),
                        r.header.len()
                    ),
                }
            }
            if !published.is_empty() {
                tracing::info!("planner: {} plans on record", published.len());
            }
            Some(w)
        }
        None => None,
    };
    announce(
        &status_pub,
        role::PLANNER,
        published.len() as u64,
        common.incarnation,
    )?;
    let mut ending = Ending::new(state.is_some(), config);
    let mut done = false;
    let mut pending: Option<(PlanRequest, Instant)> = None;
    loop {
        while let Some(s) = status_sub.receive()? {
            let s = *s.payload();
            ending.observe(s.kind);
            match s.kind {
                status::DONE => done = true,
                status::STARTED if s.plan == role::RECORDER => {
                    for r in published.values() {
                        let h = PlanHeader::from_words(&r.header).expect("checked when stored");
                        send_plan(&plans, &h, &r.payload)?;
                    }
                }
                _ => {}
            }
        }
        if ending.may_exit(done) {
            tracing::info!(
                "planner: mission over, {} snapshots refused",
                latest.refused
            );
            return Ok(Outcome::Done);
        }
        while let Some(r) = requests.receive()? {
            let r = *r.payload();
            match check_contract("plan request", r.contract) {
                Ok(()) => pending = Some((r, Instant::now())),
                Err(e) => tracing::error!("planner: refused request: {e}"),
            }
        }
        // A request answered before (the executor restarted): the same plan again.
        if let Some((r, _)) = &pending
            && let Some(rec) = published.get(&r.plan)
            && rec.start == r.start
        {
            let h = PlanHeader::from_words(&rec.header).expect("checked when stored");
            send_plan(&plans, &h, &rec.payload)?;
            tracing::info!("planner: plan {} sent again", r.plan);
            pending = None;
            continue;
        }
        latest.refresh(&grid)?;
        let ready = match (&pending, common.clock) {
            (Some((r, _)), Clock::Lockstep) => latest.covers(r.frames_required),
            (Some(_), Clock::Realtime) => latest.sample.is_some(),
            (None, _) => false,
        };
        if ready && let Some((request, received)) = pending.take() {
            let snapshot = latest.sample.as_ref().expect("ready implies a snapshot");
            let (mean, cov) = decode_snapshot(snapshot.user_header(), snapshot.payload(), &grid)?;
            let version = snapshot.user_header().version;
            let capture_ns = snapshot.user_header().capture_ns;
            let view = MapView { grid, mean, cov };
            let (mut header, payload, duration) = make_plan(
                config,
                args.planner,
                &settings,
                view,
                &sensor,
                &request,
                common.seed,
                version,
            )?;
            // What fusion published meanwhile.
            latest.refresh(&grid)?;
            header.snapshot_newest = latest
                .sample
                .as_ref()
                .map_or(version, |s| s.user_header().version);
            header.planning_s = received.elapsed().as_secs_f64();
            header.snapshot_capture_ns = capture_ns;
            header.published_ns = monotonic_ns();
            let record = PlanRecord {
                header: header.to_words(),
                payload,
                start: request.start,
            };
            if let Some(w) = &mut log {
                w.append(&record)?;
            }
            send_plan(&plans, &header, &record.payload)?;
            published.insert(header.plan, record);
            tracing::info!(
                "planner: plan {}: {} waypoints, {duration:.1} s, {} evaluations in {:.2} s (snapshot {version}, newest {})",
                header.plan,
                header.waypoints,
                header.evaluations,
                header.planning_s,
                header.snapshot_newest
            );
            continue;
        }
        if !bus.wait(poll) {
            return Ok(Outcome::Interrupted);
        }
    }
}

/// A plan for a request: its header (timings of planning itself filled in) and payload, and
/// its duration.
#[allow(clippy::too_many_arguments)]
fn make_plan(
    config: &Config,
    planner: PlannerChoice,
    settings: &terrain_planning::planner::ReplanSettings,
    view: MapView<'_>,
    sensor: &SensorModel,
    request: &PlanRequest,
    seed: u64,
    snapshot_version: u64,
) -> anyhow::Result<(PlanHeader, Vec<f64>, f64)> {
    let index = request.plan as usize;
    let mut header = PlanHeader {
        plan: request.plan,
        snapshot_version,
        ..PlanHeader::default()
    };
    // The same call as `terrain_ipp::sim::fly`: in lockstep the plans are identical.
    let step = plan_step(
        config,
        planner,
        settings,
        view,
        sensor,
        request.start,
        request.remaining_budget_s,
        seed,
        index,
    )?;
    header.last = u32::from(step.last);
    header.evaluations = step.evaluations as u64;
    header.lattice_evaluations = step.lattice_evaluations as u64;
    header.objective = step.objective;
    header.lattice_objective = step.lattice_objective;
    header.gain = step.gain;
    header.precompute_s = step.precompute_s;
    header.lattice_s = step.lattice_s;
    header.optimise_s = step.optimise_s;
    if let Some(note) = &step.fallback {
        header.set_note(note);
    }
    let (waypoints, lattice_waypoints, trajectory) =
        (step.waypoints, step.lattice_waypoints, step.trajectory);
    let parts = PlanParts {
        waypoints,
        lattice_waypoints,
        durations_s: trajectory.segment_durations().to_vec(),
        coefficients: trajectory.coefficients().to_vec(),
    };
    header.waypoints = parts.waypoints.len() as u64;
    header.lattice_waypoints = parts.lattice_waypoints.len() as u64;
    header.segments = trajectory.segment_count() as u64;
    header.coeffs = trajectory.coeffs_per_axis() as u64;
    header.derivative = trajectory.cost_derivative() as u64;
    let payload = encode_plan(&parts);
    if payload.len() > MAX_PLAN_VALUES {
        anyhow::bail!(
            "plan {index}: {} values do not fit the plan service's {MAX_PLAN_VALUES}",
            payload.len()
        );
    }
    Ok((header, payload, trajectory.duration()))
}
