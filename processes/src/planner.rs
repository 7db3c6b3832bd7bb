//! **planner**: answers each plan request with a plan made on a map snapshot read in place from
//! shared memory (no copy: the objective's `MapView` borrows the sample's slice while the
//! CMA-ES population is evaluated on all cores).
//!
//! It keeps every plan it published (on disk with `--state-dir`): a repeated request (the
//! executor restarted, or this planner did) gets the same plan again, and a restarted recorder
//! gets all of them. A restarted planner resumes from the newest snapshot (history 1; on a
//! tiled map the key frame its STARTED brings).
//!
//! On a tiled map a snapshot holds the mean and variances of the cells that changed since the
//! previous one (the whole map in a key frame): the planner keeps the whole map from them, asks
//! for a key frame (`status::MAP_WANTED`) when it misses one, picks the window to plan on (the
//! global stage, as `sim` does), asks fusion for that window's dense covariance
//! (`window_request`) and plans on the answer (`window`), read in place.
//!
//! Subscribes `plan_request`, `snapshot`, `status` (and `window`); publishes `plan`, `status`
//! (and `window_request`).

use crate::convert::shape;
use crate::durable::{LogWriter, plan_header_from_words, plan_header_to_words};
use clap::Parser;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use terrain_config::Config;
use terrain_mapping::{CellRect, Grid, SensorModel};
use terrain_msgs::{
    CONTRACT_VERSION, MapShape, PlanHeader, PlanParts, PlanRequest, Role, Service, SnapshotHeader,
    StatusEvent, TiledSnapshot, WindowHeader, WindowRequest, check_contract, decode_snapshot,
    decode_tiled_snapshot, decode_window, encode_plan, status,
};
use terrain_node::bus::{Pub, SnapshotSample, Sub, slice_publisher, stream_publisher, subscriber};
use terrain_node::{Clock, CommonArgs, Flow, Node, Outcome, Process, monotonic_ns};
use terrain_planning::objective::MapView;
use terrain_planning::planner::ReplanSettings;
// Mission policy, shared with `terrain-ipp sim`.
use terrain_mission::field::{local_stage, window_for};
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

/// Keeps the newest snapshot that passes the contract checks; on a tiled map, the whole mean
/// and variances, kept from the snapshots of what changed.
struct Latest {
    sub: Sub<[f64], SnapshotHeader>,
    /// A dense map's newest snapshot, read in place.
    sample: Option<SnapshotSample>,
    refused: u64,
    /// Tiled maps only.
    follow: Option<Follow>,
}

/// A tiled map as the planner holds it.
struct Follow {
    mean: Vec<f64>,
    variances: Vec<f64>,
    cols: usize,
    /// The header of the version held; None until a key frame, and after a missed version.
    header: Option<SnapshotHeader>,
    /// When the whole map was last asked for (`status::MAP_WANTED`).
    asked: Option<Instant>,
}

/// How long a planner waits for a key frame it asked for before it asks again.
const ASK_AGAIN: Duration = Duration::from_secs(1);

impl Follow {
    fn new(cells: usize, cols: usize) -> Self {
        Self {
            mean: vec![0.0; cells],
            variances: vec![0.0; cells],
            cols,
            header: None,
            asked: None,
        }
    }

    /// Applies a snapshot: a key frame always, the change to the version held (same epoch)
    /// when it is the next; a later one means a version was missed.
    fn take(&mut self, h: &SnapshotHeader, s: &TiledSnapshot) {
        let held = self.header.filter(|held| held.epoch == h.epoch);
        if !s.whole && held.is_some_and(|held| h.version <= held.version) {
            return; // a version held already
        }
        if s.whole || held.is_some_and(|held| h.version == held.version + 1) {
            let rect = CellRect::from(s.rect);
            rect.scatter(s.mean, &mut self.mean, self.cols);
            rect.scatter(s.variances, &mut self.variances, self.cols);
            self.header = Some(*h);
            self.asked = None;
        } else {
            if self.header.is_some() {
                tracing::info!(
                    "planner: snapshot {} of epoch {} does not follow the map held: waiting for the whole map",
                    h.version,
                    h.epoch
                );
            }
            self.header = None;
        }
    }

    /// Without a map to plan on, and not asked for within [`ASK_AGAIN`]: ask now.
    fn should_ask(&mut self) -> bool {
        let ask = self.header.is_none() && self.asked.is_none_or(|t| t.elapsed() >= ASK_AGAIN);
        if ask {
            self.asked = Some(Instant::now());
        }
        ask
    }
}

impl Latest {
    fn refresh(&mut self, grid: &MapShape) -> anyhow::Result<()> {
        while let Some(s) = self.sub.receive()? {
            let h = *s.user_header();
            // A non-finite mean or covariance would make every objective NaN.
            let not_finite = || s.payload().iter().position(|v| !v.is_finite());
            let refusal = match &mut self.follow {
                Some(follow) => match decode_tiled_snapshot(&h, s.payload(), grid) {
                    Ok(_) if let Some(i) = not_finite() => Some(format!(
                        "snapshot {}: value {i} = {} is not finite",
                        h.version,
                        s.payload()[i]
                    )),
                    Ok(t) => {
                        follow.take(&h, &t);
                        None
                    }
                    Err(e) => Some(e.to_string()),
                },
                None => match decode_snapshot(&h, s.payload(), grid) {
                    Ok(_) if let Some(i) = not_finite() => Some(format!(
                        "snapshot {}: value {i} = {} is not finite",
                        h.version,
                        s.payload()[i]
                    )),
                    Ok(_) => {
                        self.sample = Some(s);
                        None
                    }
                    Err(e) => Some(e.to_string()),
                },
            };
            if let Some(e) = refusal {
                self.refused += 1;
                tracing::error!("planner: refused snapshot: {e}");
            }
        }
        Ok(())
    }

    /// The header of the map held.
    fn header(&self) -> Option<SnapshotHeader> {
        match &self.follow {
            Some(f) => f.header,
            None => self.sample.as_ref().map(|s| *s.user_header()),
        }
    }

    fn covers(&self, frames: u64) -> bool {
        self.header().is_some_and(|h| h.next_frame >= frames)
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

/// A window of a tiled map asked of fusion, and the plan request it is for.
struct Awaiting {
    request: PlanRequest,
    received: Instant,
    window: WindowRequest,
}

/// The tiled map's ports: requests to fusion, its windows.
struct WindowPorts {
    requests: Pub<WindowRequest>,
    windows: Sub<[f64], WindowHeader>,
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
    /// Tiled maps only.
    window_ports: Option<WindowPorts>,
    awaiting: Option<Awaiting>,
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
            follow: bus
                .sizing
                .tiled
                .then(|| Follow::new(grid.cells(), grid.cols)),
        },
        published: BTreeMap::new(),
        log: None,
        pending: None,
        window_ports: if bus.sizing.tiled {
            Some(WindowPorts {
                requests: stream_publisher(&bus.window_requests()?, "window_request")?,
                windows: subscriber(&bus.windows()?, "window")?,
            })
        } else {
            None
        },
        awaiting: None,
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

    /// Plans for `request` on the newest snapshot and publishes the plan; on a tiled map, asks
    /// fusion for the window to plan on instead.
    fn answer(&mut self, request: PlanRequest, received: Instant) -> anyhow::Result<()> {
        let shape = shape(&self.grid);
        if let (Some(ports), Some(follow)) = (&self.window_ports, &self.latest.follow) {
            let Some(held) = follow.header else {
                anyhow::bail!("plan {}: no map to plan on", request.plan);
            };
            // The map the window was chosen on, or a later one: in lockstep that is every frame
            // the request requires; in realtime the planner never waits for frames.
            let frames_required = held.next_frame;
            // The global stage, as `sim` runs it.
            let w = window_for(
                self.config,
                &self.grid,
                &follow.mean,
                &follow.variances,
                self.settings.objective.threshold,
                request.start,
            );
            let window = WindowRequest {
                contract: CONTRACT_VERSION,
                _reserved: 0,
                plan: request.plan,
                frames_required,
                row: w.row as u64,
                col: w.col as u64,
                rows: w.rows as u64,
                cols: w.cols as u64,
            };
            ports.requests.send_copy(window)?;
            terrain_node::wake_peers();
            self.awaiting = Some(Awaiting {
                request,
                received,
                window,
            });
            return Ok(());
        }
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
        let planned = make_plan(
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
        self.publish(request, received, planned, version, capture_ns)
    }

    /// Plans on fusion's answer to the window asked for (read in place) and publishes the plan.
    fn answer_window(
        &mut self,
        a: Awaiting,
        h: &WindowHeader,
        mean: &[f64],
        cov: &[f64],
    ) -> anyhow::Result<()> {
        let w = terrain_mission::field::Window {
            row: h.row as usize,
            col: h.col as usize,
            rows: h.rows as usize,
            cols: h.cols as usize,
        };
        let (grid, settings) = local_stage(self.config, &self.grid, &self.sensor, &w);
        let planned = make_plan(
            self.config,
            self.args.planner,
            &settings,
            MapView { grid, mean, cov },
            &self.sensor,
            &a.request,
            self.args.common.seed,
            h.snapshot_version,
            self.max_plan_values,
        )?;
        self.publish(
            a.request,
            a.received,
            planned,
            h.snapshot_version,
            h.capture_ns,
        )
    }

    /// Publishes a plan made for `request` on snapshot `version`, and keeps it.
    fn publish(
        &mut self,
        request: PlanRequest,
        received: Instant,
        (mut header, payload, duration): (PlanHeader, Vec<f64>, f64),
        version: u64,
        capture_ns: u64,
    ) -> anyhow::Result<()> {
        let shape = shape(&self.grid);
        // What fusion published meanwhile.
        self.latest.refresh(&shape)?;
        header.snapshot_newest = self.latest.header().map_or(version, |h| h.version);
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
        // A restarted fusion has lost the window request it had not answered (its first start,
        // incarnation 0, can be read late, after a request already went out).
        if s.kind == status::STARTED
            && s.sender() == Some(Role::Fusion)
            && s.incarnation > 0
            && let (Some(a), Some(ports)) = (&self.awaiting, &self.window_ports)
        {
            ports.requests.send_copy(a.window)?;
            terrain_node::wake_peers();
            tracing::info!(
                "planner: fusion restarted; window for plan {} asked again",
                a.window.plan
            );
        }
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

    fn step(&mut self, node: &mut Node) -> anyhow::Result<Flow> {
        while let Some(r) = self.requests.receive()? {
            let r = *r.payload();
            match check_contract("plan request", r.contract) {
                // The request a window is awaited for, again (the executor restarted): the
                // window still comes. Any other replaces it.
                Ok(())
                    if self.awaiting.as_ref().is_some_and(|a| {
                        a.request.plan == r.plan && a.request.start == r.start
                    }) => {}
                Ok(()) => {
                    self.awaiting = None;
                    self.pending = Some((r, Instant::now()));
                }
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
        if let Some(flow) = self.take_window()? {
            return Ok(flow);
        }
        self.latest.refresh(&shape(&self.grid))?;
        if let Some(follow) = &mut self.latest.follow
            && follow.should_ask()
        {
            node.send(node.event(status::MAP_WANTED))?;
        }
        let ready = match (&self.pending, self.args.common.clock) {
            (Some((r, _)), Clock::Lockstep) => self.latest.covers(r.frames_required),
            (Some(_), Clock::Realtime) => self.latest.header().is_some(),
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

impl Planner<'_> {
    /// Plans on the window fusion sent for the request waiting on one. Windows asked for
    /// earlier (by a predecessor, or for a request since replaced) are dropped; a refusal, or a
    /// window that breaks the contract, ends the planner with the reason (nothing would come).
    fn take_window(&mut self) -> anyhow::Result<Option<Flow>> {
        loop {
            let Some(ports) = &self.window_ports else {
                return Ok(None);
            };
            let Some(sample) = ports.windows.receive()? else {
                return Ok(None);
            };
            let Some(a) = &self.awaiting else {
                continue;
            };
            let h = *sample.user_header();
            let asked = &a.window;
            // Fusion refused the request: planning cannot go on; the launcher restarts the
            // planner (which asks again) or stops the mission, naming it.
            if h.rows == 0 && [h.plan, h.row, h.col] == [asked.plan, asked.row, asked.col] {
                anyhow::bail!(
                    "fusion refused the window request for plan {} ({} x {} cells at ({}, {})); its log says why",
                    asked.plan,
                    asked.rows,
                    asked.cols,
                    asked.row,
                    asked.col
                );
            }
            if [h.plan, h.row, h.col, h.rows, h.cols]
                != [asked.plan, asked.row, asked.col, asked.rows, asked.cols]
                || h.next_frame < asked.frames_required
            {
                tracing::debug!(
                    "planner: window for plan {} dropped: not the one awaited",
                    h.plan
                );
                continue;
            }
            // A broken window is not sent again: fail, so a restarted planner asks afresh.
            let (mean, cov) = decode_window(&h, sample.payload(), asked, &shape(&self.grid))
                .map_err(|e| anyhow::anyhow!("refused the window for plan {}: {e}", h.plan))?;
            let a = self.awaiting.take().expect("checked above");
            self.answer_window(a, &h, mean, cov)?;
            drop(sample);
            terrain_node::memory::release_freed();
            return Ok(Some(Flow::Again));
        }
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
