//! **planner**: answers each plan request with a plan made on a map snapshot read in place from
//! shared memory (no copy: the objective's `MapView` borrows the sample's slice while the
//! CMA-ES population is evaluated on all cores).
//!
//! It keeps every plan it published (on disk with `--state-dir`): a repeated request (the
//! executor restarted, or this planner did) gets the same plan again, and a restarted recorder
//! gets all of them. A restarted planner resumes from the newest snapshot (history 1).
//!
//! Subscribes `plan_request`, `snapshot`, `status`; publishes `plan`, `status`.

use crate::convert::shape;
use crate::durable::{LogWriter, plan_header_from_words, plan_header_to_words};
use clap::Parser;
use std::collections::BTreeMap;
use std::time::Instant;
use terrain_config::Config;
use terrain_mapping::{Grid, SensorModel};
use terrain_msgs::{
    MapShape, PlanHeader, PlanParts, PlanRequest, Role, Service, SnapshotHeader, StatusEvent,
    check_contract, decode_snapshot, encode_plan, status,
};
use terrain_node::bus::{Pub, SnapshotSample, Sub, slice_publisher, subscriber};
use terrain_node::{Clock, CommonArgs, Flow, Node, Outcome, Process, monotonic_ns};
use terrain_planning::objective::MapView;
use terrain_planning::planner::ReplanSettings;
// Mission policy, shared with `terrain-ipp sim`.
use terrain_mission::{PlannerChoice, plan_step, replan_settings};

#[derive(Debug, Parser)]
#[command(
    name = "terrain-planner",
    about = "Pipeline process: plans on the newest map snapshot (lattice, CMA-ES, IP, BO, RIG-tree or coverage)",
    long_about = "Subscribes `plan_request`, `snapshot` and \
                  `status`; publishes `plan` (PlanHeader + \
                  waypoints, lattice waypoints, segment durations, coefficients). In lockstep a \
                  request is answered on the first snapshot that includes every frame it asks \
                  for; in realtime on the newest snapshot. A snapshot of the wrong size or \
                  contract is refused and counted; the planner waits for a good one."
)]
pub struct PlannerArgs {
    #[command(flatten)]
    pub common: CommonArgs,
    #[arg(long, default_value = "cmaes", value_parser = crate::parse_planner)]
    pub planner: PlannerChoice,
}

terrain_node::process_args!(PlannerArgs, "planner", run);

/// Keeps the newest snapshot that passes the contract checks.
struct Latest {
    sub: Sub<[f64], SnapshotHeader>,
    sample: Option<SnapshotSample>,
    refused: u64,
}

impl Latest {
    fn refresh(&mut self, grid: &MapShape) -> anyhow::Result<()> {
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

/// A published plan: header words ([`plan_header_to_words`]), payload, and the request's start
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
    terrain_node::wake_peers();
    Ok(())
}

struct Planner<'a> {
    config: &'a Config,
    args: &'a PlannerArgs,
    grid: Grid,
    sensor: SensorModel,
    settings: ReplanSettings,
    requests: Sub<PlanRequest>,
    plans: Pub<[f64], PlanHeader>,
    /// Values the plan publisher has room for (the bus sizing's longest plan).
    max_plan_values: usize,
    latest: Latest,
    /// Every plan published, by index (kept on disk when supervised).
    published: BTreeMap<u64, PlanRecord>,
    log: Option<LogWriter>,
    pending: Option<(PlanRequest, Instant)>,
}

pub fn run(args: &PlannerArgs, config: &Config) -> anyhow::Result<Outcome> {
    let mut node = Node::open(Role::Planner, &args.common, config)?;
    let grid = Grid::from_config(&config.grid);
    let sensor = SensorModel::from_config(&config.sensor);
    let bus = &node.bus;
    let max_plan_values = bus.sizing.max_len(Service::Plan);
    let mut p = Planner {
        config,
        args,
        settings: replan_settings(config, &grid, &sensor),
        grid,
        sensor,
        requests: subscriber(&bus.plan_requests()?, "plan_request")?,
        plans: slice_publisher(&bus.plans()?, "plan", max_plan_values, true)?,
        max_plan_values,
        latest: Latest {
            sub: subscriber(&bus.snapshots()?, "snapshot")?,
            sample: None,
            refused: 0,
        },
        published: BTreeMap::new(),
        log: None,
        pending: None,
    };
    if let Some(dir) = &node.state {
        p.restore(&dir.join("plans.bin"))?;
    }
    node.announce(p.published.len() as u64)?;
    let outcome = terrain_node::run(&mut node, &mut p)?;
    if outcome == Outcome::Done {
        tracing::info!(
            "planner: mission over, {} snapshots refused",
            p.latest.refused
        );
    }
    Ok(outcome)
}

impl Planner<'_> {
    fn restore(&mut self, path: &std::path::Path) -> anyhow::Result<()> {
        let (w, c) =
            LogWriter::open::<PlanRecord>(path, PLAN_LOG_KIND, self.config.pipeline.fsync)?;
        for r in c.records {
            match plan_header_from_words(&r.header) {
                Some(h) => {
                    self.published.insert(h.plan, r);
                }
                None => anyhow::bail!(
                    "plan log {}: a record has {} header words",
                    path.display(),
                    r.header.len()
                ),
            }
        }
        if !self.published.is_empty() {
            tracing::info!("planner: {} plans on record", self.published.len());
        }
        self.log = Some(w);
        Ok(())
    }

    /// Sends a plan on record again.
    fn resend(&self, r: &PlanRecord) -> anyhow::Result<()> {
        match plan_header_from_words(&r.header) {
            Some(h) => send_plan(&self.plans, &h, &r.payload),
            None => anyhow::bail!("a stored plan has {} header words", r.header.len()),
        }
    }

    /// Plans for `request` on the newest snapshot and publishes the plan.
    fn answer(&mut self, request: PlanRequest, received: Instant) -> anyhow::Result<()> {
        let shape = shape(&self.grid);
        let Some(snapshot) = self.latest.sample.as_ref() else {
            anyhow::bail!("plan {}: no snapshot to plan on", request.plan);
        };
        let (mean, cov) = decode_snapshot(snapshot.user_header(), snapshot.payload(), &shape)?;
        let version = snapshot.user_header().version;
        let capture_ns = snapshot.user_header().capture_ns;
        let view = MapView {
            grid: self.grid,
            mean,
            cov,
        };
        let (mut header, payload, duration) = make_plan(
            self.config,
            self.args.planner,
            &self.settings,
            view,
            &self.sensor,
            &request,
            self.args.common.seed,
            version,
            self.max_plan_values,
        )?;
        // What fusion published meanwhile.
        self.latest.refresh(&shape)?;
        header.snapshot_newest = self
            .latest
            .sample
            .as_ref()
            .map_or(version, |s| s.user_header().version);
        header.planning_s = received.elapsed().as_secs_f64();
        header.snapshot_capture_ns = capture_ns;
        header.published_ns = monotonic_ns();
        let record = PlanRecord {
            header: plan_header_to_words(&header),
            payload,
            start: request.start,
        };
        if let Some(w) = &mut self.log {
            w.append(&record)?;
        }
        send_plan(&self.plans, &header, &record.payload)?;
        self.published.insert(header.plan, record);
        tracing::info!(
            "planner: plan {}: {} waypoints, {duration:.1} s, {} evaluations in {:.2} s (snapshot {version}, newest {})",
            header.plan,
            header.waypoints,
            header.evaluations,
            header.planning_s,
            header.snapshot_newest
        );
        Ok(())
    }
}

impl Process for Planner<'_> {
    fn on_status(&mut self, _node: &Node, s: &StatusEvent) -> anyhow::Result<()> {
        if s.kind == status::STARTED && s.sender() == Some(Role::Recorder) {
            // Only the plans it lacks (`plan`: the first not on its record): the executor reads
            // the same stream, and a whole mission's plans at once would fill its buffer.
            for r in self.published.range(s.plan..).map(|(_, r)| r) {
                self.resend(r)?;
            }
        }
        Ok(())
    }

    fn own_part_done(&self, node: &Node) -> bool {
        node.done().is_some()
    }

    fn step(&mut self, _node: &mut Node) -> anyhow::Result<Flow> {
        while let Some(r) = self.requests.receive()? {
            let r = *r.payload();
            match check_contract("plan request", r.contract) {
                Ok(()) => self.pending = Some((r, Instant::now())),
                Err(e) => tracing::error!("planner: refused request: {e}"),
            }
        }
        // A request answered before (the executor restarted): the same plan again.
        if let Some((r, _)) = &self.pending
            && let Some(rec) = self.published.get(&r.plan)
            && rec.start == r.start
        {
            self.resend(rec)?;
            tracing::info!("planner: plan {} sent again", r.plan);
            self.pending = None;
            return Ok(Flow::Again);
        }
        self.latest.refresh(&shape(&self.grid))?;
        let ready = match (&self.pending, self.args.common.clock) {
            (Some((r, _)), Clock::Lockstep) => self.latest.covers(r.frames_required),
            (Some(_), Clock::Realtime) => self.latest.sample.is_some(),
            (None, _) => false,
        };
        if ready && let Some((request, received)) = self.pending.take() {
            self.answer(request, received)?;
            terrain_node::memory::release_freed();
            return Ok(Flow::Again);
        }
        Ok(Flow::Wait)
    }
}

/// A plan for a request: its header (timings of planning itself filled in) and payload, and
/// its duration.
#[allow(clippy::too_many_arguments)]
fn make_plan(
    config: &Config,
    planner: PlannerChoice,
    settings: &ReplanSettings,
    view: MapView<'_>,
    sensor: &SensorModel,
    request: &PlanRequest,
    seed: u64,
    snapshot_version: u64,
    max_values: usize,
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
    if payload.len() > max_values {
        anyhow::bail!(
            "plan {index}: {} values do not fit the plan service's {max_values}",
            payload.len()
        );
    }
    Ok((header, payload, trajectory.duration()))
}
