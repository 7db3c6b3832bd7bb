//! **executor**: owns mission time. Asks for plans, flies them, fires the camera at every
//! measurement site, stops at the flight-time budget and announces the end of the mission.
//!
//! It also answers restarted peers: a restarted ingest gets the captures it may have missed, a
//! restarted planner the outstanding request, a restarted recorder the mission's status history.
//! Supervised (`--state-dir`), its flight state (phase, plan being flown, time, position), every
//! capture and every status event are kept on disk: a restarted executor in lockstep re-flies
//! the plan it was flying (ingest drops the captures it already has); in realtime it holds its
//! last position, the mission clock running on, until a new plan arrives.
//!
//! Subscribes `plan`, `snapshot` (to know fusion is up), `status`; publishes `plan_request`,
//! `capture`, `status`.

use crate::durable::{LogWriter, read_state, write_state};
use serde::{Deserialize, Serialize};
use std::ffi::OsString;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use terrain_config::Config;
use terrain_config::ExecutorKind;
use terrain_msgs::{
    CONTRACT_VERSION, CaptureEvent, ExecutorReport, PlanHeader, PlanRequest, Role, StatusEvent,
    TrackingSample, decode_plan, ending, executor_kind, status,
};
use terrain_node::bus::{Pub, Sub, stream_publisher, subscriber, subscribers};
use terrain_node::{Clock, CommonArgs, Node, Outcome, monotonic_ns};
use terrain_planning::trajectory::Trajectory;

const ABOUT: &str =
    "Pipeline process: flies plans, fires the camera, owns mission time and the budget";
const LONG_ABOUT: &str = "Subscribes `plan`, `snapshot` and \
                  `status`; publishes `plan_request`, \
                  `capture` and `status`. Waits until every \
                  process is connected, then flies: in lockstep it asks for the next plan once \
                  the current one is flown (the planner waits for every frame to be fused); in \
                  realtime it asks for the next plan as soon as it starts flying one, and hovers \
                  when a plan is late. Sends DONE when the budget is spent. With --state-dir it \
                  resumes its flight after a crash.";

pub fn main_from(args: impl IntoIterator<Item = OsString>) -> ExitCode {
    terrain_node::main_common("terrain-executor", ABOUT, LONG_ABOUT, args, run)
}

const FLIGHT_KIND: &[u8; 4] = b"EFLT";
const CAPTURES_KIND: &[u8; 4] = b"ECAP";
const STATUS_KIND: &[u8; 4] = b"ESTA";
const TRACKING_KIND: &[u8; 4] = b"ETRK";

mod images;
mod mavlink;
mod sim;

/// The counters of an [`ExecutorReport`], kept with the flight state across a restart.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
struct Tally {
    setpoints_sent: u64,
    heartbeats: u64,
    frames_received: u64,
    garbage_bytes: u64,
    crc_errors: u64,
    unknown_messages: u64,
    malformed: u64,
    non_finite: u64,
    foreign: u64,
    link_losses: u64,
    pilot_takeovers: u64,
    camera_triggers: u64,
}

/// How a flight ended: mission time, frames captured, the [`ending`] code.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Ended {
    t: f64,
    frames: u64,
    ended: u32,
}

impl Ended {
    fn budget(t: f64, frames: u64) -> Self {
        Self {
            t,
            frames,
            ended: ending::BUDGET,
        }
    }
}

/// A plan as flown: enough to fly it again.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StoredPlan {
    index: u64,
    coeffs: u64,
    derivative: u64,
    durations_s: Vec<f64>,
    coefficients: Vec<f64>,
    last: bool,
}

impl StoredPlan {
    fn trajectory(&self) -> anyhow::Result<Trajectory> {
        Ok(Trajectory::from_parts(
            self.coeffs as usize,
            self.derivative as usize,
            self.durations_s.clone(),
            self.coefficients.clone(),
        )?)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
enum Phase {
    /// Plan `plan` was asked for (from `position` at `time`); not yet received.
    Waiting,
    /// Flying `plan` since mission time `start`; its first capture is frame `first_frame`.
    Flying {
        plan: StoredPlan,
        start: f64,
        first_frame: u64,
    },
    Done,
}

/// What a restarted executor needs to go on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Flight {
    /// Realtime: the wall clock (UNIX ns) at mission time 0.
    origin_unix_ns: u64,
    time: f64,
    position: [f64; 3],
    frame: u64,
    index: u64,
    hover_total: f64,
    phase: Phase,
    tally: Tally,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
struct StoredStatus {
    kind: u32,
    plan: u64,
    frames: u64,
    t_s: f64,
    value: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
struct StoredCapture {
    frame: u64,
    plan: u64,
    t_s: f64,
    pose: [f64; 3],
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
struct StoredTrack {
    sample: u64,
    plan: u64,
    t_s: f64,
    planned: [f64; 3],
    reported: [f64; 3],
}

struct Ports {
    requests: Pub<PlanRequest>,
    captures: Pub<CaptureEvent>,
    plans: Sub<[f64], PlanHeader>,
    tracking: Pub<TrackingSample>,
    reports: Pub<ExecutorReport>,
}

/// The executor's ports, memory and durable state.
struct Exec {
    node: Node,
    ports: Ports,
    flight: Flight,
    captures: Vec<StoredCapture>,
    statuses: Vec<StoredStatus>,
    tracks: Vec<StoredTrack>,
    last_request: Option<PlanRequest>,
    /// The report sent with DONE, for a restarted recorder.
    report: Option<ExecutorReport>,
    files: Option<Files>,
    fsync: bool,
    /// The folder the `images` executor plays.
    images: Option<images::ImageFeed>,
}

struct Files {
    flight: PathBuf,
    captures: LogWriter,
    statuses: LogWriter,
    tracks: LogWriter,
}

fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

impl Exec {
    fn save(&mut self) -> anyhow::Result<()> {
        if let Some(f) = &self.files {
            write_state(&f.flight, FLIGHT_KIND, &self.flight, self.fsync)?;
        }
        Ok(())
    }

    fn status(
        &mut self,
        kind: u32,
        plan: u64,
        frames: u64,
        t_s: f64,
        value: f64,
    ) -> anyhow::Result<()> {
        let s = StoredStatus {
            kind,
            plan,
            frames,
            t_s,
            value,
        };
        if let Some(f) = &mut self.files {
            f.statuses.append(&s)?;
        }
        self.statuses.push(s);
        self.send_status(&s)
    }

    fn send_status(&self, s: &StoredStatus) -> anyhow::Result<()> {
        self.node.send(StatusEvent {
            plan: s.plan,
            frames: s.frames,
            t_s: s.t_s,
            value: s.value,
            ..self.node.event(s.kind)
        })
    }

    fn request(&mut self, plan: u64, t_s: f64, start: [f64; 3], budget: f64) -> anyhow::Result<()> {
        let r = PlanRequest {
            contract: CONTRACT_VERSION,
            _reserved: 0,
            plan,
            t_s,
            start,
            frames_required: self.flight.frame,
            remaining_budget_s: budget - t_s,
        };
        self.ports.requests.send_copy(r)?;
        terrain_node::wake_peers();
        self.last_request = Some(r);
        Ok(())
    }

    fn capture(&mut self, frame: u64, plan: u64, t_s: f64, pose: [f64; 3]) -> anyhow::Result<()> {
        let c = StoredCapture {
            frame,
            plan,
            t_s,
            pose,
        };
        // A re-flown plan takes the same frames again: keep one of each.
        if self.captures.last().is_none_or(|l| l.frame < frame) {
            if let Some(f) = &mut self.files {
                f.captures.append(&c)?;
            }
            self.captures.push(c);
        }
        self.send_capture(&c)
    }

    fn send_capture(&self, c: &StoredCapture) -> anyhow::Result<()> {
        self.ports.captures.send_copy(CaptureEvent {
            contract: CONTRACT_VERSION,
            _reserved: 0,
            frame: c.frame,
            plan: c.plan,
            t_s: c.t_s,
            pose: c.pose,
            capture_ns: monotonic_ns(),
        })?;
        terrain_node::wake_peers();
        Ok(())
    }

    /// The ending of a flight stopped by SIGINT or SIGTERM: where it got to.
    fn interrupted(&self) -> Ended {
        tracing::warn!(
            "executor: interrupted: ending the mission at t = {:.1} s",
            self.flight.time
        );
        Ended {
            t: self.flight.time,
            frames: self.flight.frame,
            ended: ending::INTERRUPTED,
        }
    }

    /// Where the vehicle was meant to be and where it said it was, at mission time `t_s`.
    fn track(
        &mut self,
        plan: u64,
        t_s: f64,
        planned: [f64; 3],
        reported: [f64; 3],
    ) -> anyhow::Result<()> {
        let t = StoredTrack {
            sample: self.tracks.len() as u64,
            plan,
            t_s,
            planned,
            reported,
        };
        if let Some(f) = &mut self.files {
            f.tracks.append(&t)?;
        }
        self.tracks.push(t);
        self.send_track(&t)
    }

    fn send_track(&self, t: &StoredTrack) -> anyhow::Result<()> {
        self.ports.tracking.send_copy(TrackingSample {
            contract: CONTRACT_VERSION,
            _reserved: 0,
            sample: t.sample,
            plan: t.plan,
            t_s: t.t_s,
            planned: t.planned,
            reported: t.reported,
        })?;
        terrain_node::wake_peers();
        Ok(())
    }

    /// Answers restarted peers and notes the mission's end; call in every wait.
    fn service(&mut self) -> anyhow::Result<()> {
        for s in self.node.statuses()? {
            if s.kind != status::STARTED {
                continue;
            }
            match s.sender() {
                Some(Role::Ingest) => {
                    let missed: Vec<StoredCapture> = self
                        .captures
                        .iter()
                        .filter(|c| c.frame >= s.frames)
                        .copied()
                        .collect();
                    for c in &missed {
                        if let Some(feed) = &self.images {
                            feed.send(c.frame)?;
                        }
                        self.send_capture(c)?;
                    }
                    if !missed.is_empty() {
                        tracing::info!(
                            "executor: ingest restarted at frame {}: resent {} captures",
                            s.frames,
                            missed.len()
                        );
                    }
                }
                Some(Role::Planner) => {
                    if let (Some(r), Phase::Waiting) = (self.last_request, &self.flight.phase) {
                        self.ports.requests.send_copy(r)?;
                        terrain_node::wake_peers();
                        tracing::info!(
                            "executor: planner restarted: asked again for plan {}",
                            r.plan
                        );
                    }
                }
                Some(Role::Recorder) => {
                    for t in &self.tracks {
                        self.send_track(t)?;
                    }
                    if let Some(r) = self.report {
                        self.ports.reports.send_copy(r)?;
                        terrain_node::wake_peers();
                    }
                    // Events of a plan, from the first plan it lacks (every process reads the
                    // status stream); the few others (DONE, pauses) all.
                    let of_a_plan = [
                        status::PLAN_FLOWN,
                        status::HOVER,
                        status::PLAN_SLOWED,
                        status::PLAN_REFUSED,
                    ];
                    for st in self.statuses.clone() {
                        if st.plan >= s.plan || !of_a_plan.contains(&st.kind) {
                            self.send_status(&st)?;
                        }
                    }
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// Plan `index` if it has arrived (older ones are replays for a recorder; others are
    /// logged and dropped).
    fn take_plan(&mut self, index: u64, coeffs: usize) -> anyhow::Result<Option<StoredPlan>> {
        while let Some(s) = self.ports.plans.receive()? {
            let h = *s.user_header();
            if h.plan != index {
                if h.plan > index {
                    tracing::warn!(
                        "executor: ignoring plan {} while waiting for {index}",
                        h.plan
                    );
                }
                continue;
            }
            let parts = match decode_plan(&h, s.payload()) {
                Ok(p) => p,
                Err(e) => anyhow::bail!("plan {index} is unusable: {e}"),
            };
            if h.coeffs as usize != coeffs {
                tracing::warn!(
                    "executor: plan {index} has {} coefficients per segment (config: {coeffs})",
                    h.coeffs
                );
            }
            let plan = StoredPlan {
                index,
                coeffs: h.coeffs,
                derivative: h.derivative,
                durations_s: parts.durations_s,
                coefficients: parts.coefficients,
                last: h.last != 0,
            };
            plan.trajectory()?;
            return Ok(Some(plan));
        }
        Ok(None)
    }
}

/// Waits until every process of the pipeline is connected and fusion has published a map.
fn wait_for_pipeline(node: &Node, config: &Config) -> anyhow::Result<bool> {
    let bus = &node.bus;
    let images = (config.executor.kind == ExecutorKind::Images)
        .then(|| bus.images())
        .transpose()?;
    // A tiled map's planner asks fusion for windows: both ends must be up.
    let windows = bus
        .sizing
        .tiled
        .then(|| Ok::<_, anyhow::Error>((bus.window_requests()?, bus.windows()?)))
        .transpose()?;
    let captures = bus.captures()?;
    let measurements = bus.measurements()?;
    let frames = bus.frames()?;
    let requests = bus.plan_requests()?;
    let plans = bus.plans()?;
    let acks = bus.acks()?;
    let status_f = bus.status()?;
    let snapshots = bus.snapshots()?;
    let tracking = bus.tracking()?;
    let reports = bus.executor_reports()?;
    let snap_sub = subscriber(&snapshots, "snapshot")?;
    let mut prior = false;
    let timeout = Duration::from_secs_f64(config.pipeline.startup_timeout_s);
    let mut last_report = std::time::Instant::now();
    node.wait_until(timeout, "every process to connect", || {
        while snap_sub.receive()?.is_some() {
            prior = true;
        }
        let counts = [
            ("capture", subscribers(&captures), 1),
            ("measurements", subscribers(&measurements), 1),
            ("frames", subscribers(&frames), 1),
            ("plan_request", subscribers(&requests), 1),
            ("plan", subscribers(&plans), 2),
            ("ack", subscribers(&acks), 1),
            ("status", subscribers(&status_f), 5),
            ("tracking", subscribers(&tracking), 1),
            ("executor_report", subscribers(&reports), 1),
            ("snapshot", subscribers(&snapshots), 3),
            ("images", images.as_ref().map_or(1, subscribers), 1),
            (
                "window_request",
                windows.as_ref().map_or(1, |w| subscribers(&w.0)),
                1,
            ),
            (
                "window",
                windows.as_ref().map_or(1, |w| subscribers(&w.1)),
                1,
            ),
        ];
        if last_report.elapsed() > Duration::from_secs(5) {
            last_report = std::time::Instant::now();
            let text: Vec<String> = counts
                .iter()
                .map(|(n, c, w)| format!("{n} {c}/{w}"))
                .collect();
            tracing::info!(
                "executor: waiting for the pipeline: map snapshot {prior}, subscribers: {}",
                text.join(", ")
            );
        }
        Ok(prior && counts.iter().all(|(_, c, w)| c >= w))
    })
}

fn start_of(config: &Config) -> [f64; 3] {
    let f = &config.flight;
    [f.start_x_m, f.start_y_m, f.start_altitude_m]
}

pub fn run(common: &CommonArgs, config: &Config) -> anyhow::Result<Outcome> {
    let mavlink = config.executor.kind == ExecutorKind::Mavlink;
    if mavlink && (common.clock != Clock::Realtime || common.speed != 1.0) {
        anyhow::bail!(
            "executor.kind = \"mavlink\" flies on the wall clock: it needs --clock realtime \
             --speed 1 (got --clock {} --speed {})",
            common.clock.name(),
            common.speed
        );
    }
    let node = Node::open(Role::Executor, common, config)?;
    let ports = Ports {
        requests: stream_publisher(&node.bus.plan_requests()?, "plan_request")?,
        captures: stream_publisher(&node.bus.captures()?, "capture")?,
        plans: subscriber(&node.bus.plans()?, "plan")?,
        tracking: stream_publisher(&node.bus.tracking()?, "tracking")?,
        reports: stream_publisher(&node.bus.executor_reports()?, "executor_report")?,
    };
    let mut exec = Exec {
        node,
        ports,
        flight: Flight {
            origin_unix_ns: 0,
            time: 0.0,
            position: start_of(config),
            frame: 0,
            index: 0,
            hover_total: 0.0,
            phase: Phase::Waiting,
            tally: Tally::default(),
        },
        captures: Vec::new(),
        statuses: Vec::new(),
        tracks: Vec::new(),
        last_request: None,
        report: None,
        files: None,
        fsync: config.pipeline.fsync,
        images: None,
    };
    if config.executor.kind == ExecutorKind::Images {
        exec.images = Some(images::ImageFeed::open(config, &exec)?);
    }
    let restored = match exec.node.state.clone() {
        Some(dir) => exec.restore(&dir)?,
        None => false,
    };
    exec.node.announce(exec.flight.frame)?;
    if !wait_for_pipeline(&exec.node, config)? {
        return Ok(Outcome::Interrupted);
    }
    tracing::info!("executor: pipeline up ({} clock)", common.clock.name());
    let (kind, ended) = if mavlink {
        (
            executor_kind::MAVLINK,
            mavlink::fly(config, &mut exec, restored)?,
        )
    } else if exec.images.is_some() {
        let ended = images::play(config, &mut exec, common.clock, common.speed, restored)?;
        (executor_kind::IMAGES, ended)
    } else {
        let ended = match common.clock {
            Clock::Lockstep => sim::fly_lockstep(config, &mut exec)?,
            Clock::Realtime => sim::fly_realtime(config, &mut exec, common.speed, restored)?,
        };
        (executor_kind::SIM, ended)
    };
    exec.end_mission(kind, ended)?;
    exec.linger()
}

impl Exec {
    /// Sends the report and announces the end (once: a restarted executor may find it on
    /// record).
    fn end_mission(&mut self, kind: u32, e: Ended) -> anyhow::Result<()> {
        let t = self.flight.tally;
        let report = ExecutorReport {
            contract: CONTRACT_VERSION,
            kind,
            ended: e.ended,
            _reserved: 0,
            t_s: e.t,
            origin_unix_ns: self.flight.origin_unix_ns,
            tracking_samples: self.tracks.len() as u64,
            setpoints_sent: t.setpoints_sent,
            heartbeats: t.heartbeats,
            frames_received: t.frames_received,
            garbage_bytes: t.garbage_bytes,
            crc_errors: t.crc_errors,
            unknown_messages: t.unknown_messages,
            malformed: t.malformed,
            non_finite: t.non_finite,
            foreign: t.foreign,
            link_losses: t.link_losses,
            pilot_takeovers: t.pilot_takeovers,
            camera_triggers: t.camera_triggers,
        };
        self.ports.reports.send_copy(report)?;
        terrain_node::wake_peers();
        self.report = Some(report);
        if !self.statuses.iter().any(|s| s.kind == status::DONE) {
            self.flight.phase = Phase::Done;
            self.flight.time = e.t;
            self.flight.frame = e.frames;
            self.save()?;
            self.status(status::DONE, 0, e.frames, e.t, e.ended as f64)?;
            tracing::info!(
                "executor: mission over ({}) at t = {:.1} s after {} captures",
                ending::name(e.ended).unwrap_or("?"),
                e.t,
                e.frames
            );
        }
        Ok(())
    }

    /// Supervised: stays to answer a restarted recorder until it has written the run directory.
    fn linger(&mut self) -> anyhow::Result<Outcome> {
        loop {
            self.service()?;
            if self.node.ending.may_exit(true) {
                return Ok(Outcome::Done);
            }
            if !self.node.wait() {
                return Ok(Outcome::Interrupted);
            }
        }
    }

    /// Loads the flight state, captures and status history; true if a flight was on record.
    fn restore(&mut self, dir: &std::path::Path) -> anyhow::Result<bool> {
        let flight_path = dir.join("flight.bin");
        let fsync = self.fsync;
        let (captures, c) =
            LogWriter::open::<StoredCapture>(&dir.join("captures.bin"), CAPTURES_KIND, fsync)?;
        let (statuses, s) =
            LogWriter::open::<StoredStatus>(&dir.join("status.bin"), STATUS_KIND, fsync)?;
        let (tracks, k) =
            LogWriter::open::<StoredTrack>(&dir.join("tracking.bin"), TRACKING_KIND, fsync)?;
        let mut restored = false;
        if let Some(f) = read_state::<Flight>(&flight_path, FLIGHT_KIND)? {
            tracing::info!(
                "executor: resuming plan {} at t = {:.1} s, frame {} ({} captures, {} status events on record)",
                f.index,
                f.time,
                f.frame,
                c.records.len(),
                s.records.len()
            );
            self.flight = f;
            restored = true;
        }
        self.captures = c.records;
        self.statuses = s.records;
        self.tracks = k.records;
        self.files = Some(Files {
            flight: flight_path,
            captures,
            statuses,
            tracks,
        });
        Ok(restored)
    }
}
