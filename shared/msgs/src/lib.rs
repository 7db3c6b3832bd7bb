//! The pipeline's wire contract: the payloads its processes exchange over iceoryx2 shared memory,
//! the service names, the roles, and the checks every received message goes through. Plain
//! data only: this crate depends on iceoryx2 and nothing else, so a replacement process (in
//! Rust, or later through a binding in another language) needs no part of the mapping or
//! planning code to speak it. How a process starts, opens services and ends is the
//! `terrain-node` crate; this page is what goes over the wire.
//!
//! # Services
//!
//! Every service name is [`Service::name`]: `terrain-ipp/v{CONTRACT_VERSION}/<leaf>`, so
//! processes built from different contract versions never meet on one service. Every payload is
//! `#[repr(C)]`, `ZeroCopySend`, named with an explicit `#[type_name]`, and its header carries
//! [`CONTRACT_VERSION`]: a message from another contract is refused with an error naming both
//! versions.
//!
//! | service | payload | publisher -> subscribers |
//! |---|---|---|
//! | `capture` | [`CaptureEvent`] | executor -> ingest |
//! | `measurements` | [`BatchHeader`] + `[WireMeasurement]` | ingest -> fusion, recorder |
//! | `frames` | [`FrameHeader`] + `[f64]` (the changed cells' mean and variances, 6 per measurement) | fusion -> recorder |
//! | `snapshot` | [`SnapshotHeader`] + `[f64]` (mean, then covariance row-major; on a tiled map the mean, then the variances, of the cells changed since the previous version) | fusion -> planner, executor, recorder |
//! | `plan_request` | [`PlanRequest`] | executor -> planner |
//! | `plan` | [`PlanHeader`] + `[f64]` (waypoints, lattice waypoints, segment durations, coefficients) | planner -> executor, recorder |
//! | `ack` | [`AckEvent`] | fusion -> ingest |
//! | `status` | [`StatusEvent`] | executor (mission events), every process (STARTED), recorder (FINISHED) -> everyone |
//! | `tracking` | [`TrackingSample`] | executor -> recorder |
//! | `executor_report` | [`ExecutorReport`] | executor -> recorder |
//! | `images` | [`ImageHeader`] + `[u8]` (pixels) | a camera driver (the `images` executor) -> ingest; only in image mode |
//! | `window_request` | [`WindowRequest`] | planner -> fusion; only on a tiled map |
//! | `window` | [`WindowHeader`] + `[f64]` (the window's mean, then covariance row-major) | fusion -> planner; only on a tiled map |
//! | `wake` | an iceoryx2 event service (no payload) | every publisher -> every waiting process |
//!
//! # Quality of service
//!
//! Every stream except `snapshot` loses nothing: safe overflow off, publishers retry until
//! delivered, no history, 256 samples buffered per subscriber (`pipeline.stream_buffer` for
//! `frames` and `plan`), at most 12 publishers. `snapshot` keeps only the newest map: safe overflow on, history 1, a one-sample
//! buffer ([`KEYFRAME_EVERY`] on a tiled map), at most 2 publishers, so a slow planner always reads the newest map and never holds
//! fusion back. Every service admits its readers in the table above plus
//! `pipeline.spare_ports` subscribers (`terrain_node::bus::Sizing`). iceoryx2 refuses to open a service whose settings differ from its
//! creator's, so a replacement must ask for exactly these (`terrain-node`'s bus does).
//!
//! # Timestamps
//!
//! Fields named `*_ns` are `CLOCK_MONOTONIC` nanoseconds: one clock for every process of a
//! machine, so a hop's latency is the difference of two of them. `t_s` is mission time.
//!
//! # Start-up, end and restarts
//!
//! A process opens its services, restores what it kept (if it was given a state directory) and
//! then announces itself: a [`StatusEvent`] of kind [`status::STARTED`] with its [`Role`], its
//! incarnation and where it resumes. Peers answer a STARTED by resending what the newcomer may
//! have missed: the executor resends captures to ingest, the outstanding request to the planner
//! and its status history to the recorder; fusion sends ingest its state ([`ack::STATE`]) and
//! replays frame reports to the recorder; the planner resends its plans to the recorder; the
//! recorder answers a restarted fusion by announcing again where its frames stop. The executor
//! ends the mission with [`status::DONE`]; the recorder writes the run directory and sends
//! [`status::FINISHED`], after which everyone may leave.
//!
//! # Supervision
//!
//! The launcher starts every process with the same arguments (`--config`, `--domain`, `--seed`,
//! `--clock`, `--speed`, `--log-level`, `--state-dir`, `--incarnation`, and for the planner and
//! recorder `--planner`; the recorder also `--out`), restarts one that dies with the next
//! incarnation, and a supervised process gets SIGTERM when the launcher dies. A restarted
//! process must restore itself from its subfolder of `--state-dir`, announce where it resumes,
//! and carry on: a peer's resend of something it already has is dropped, not counted twice. A
//! supervised process stays after its part is done until FINISHED (or `pipeline.linger_s`), so
//! a restarted recorder can still be served.
//!
//! Decoders ([`decode_batch`], [`decode_snapshot`], [`decode_frame`], [`decode_plan`],
//! [`decode_image`]) check a
//! message against the map it should describe ([`MapShape`]) and return the contract's own
//! plain data; nothing is accepted unless every check holds.

mod decode;
pub mod layout;
mod payload;

pub use decode::*;
pub use payload::*;

/// Bumped whenever a payload's layout or meaning changes; part of every service name.
pub const CONTRACT_VERSION: u32 = 7;

/// First part of every service name.
pub const SERVICE_PREFIX: &str = "terrain-ipp";

/// The services of the pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Service {
    Capture,
    Measurements,
    Frames,
    Snapshot,
    PlanRequest,
    Plan,
    Ack,
    Status,
    Tracking,
    ExecutorReport,
    /// Camera images, in image mode only.
    Images,
    /// A planner's window requests, on a tiled map only.
    WindowRequest,
    /// Fusion's windows, on a tiled map only.
    Window,
    /// An event service, not a stream: publishers notify it so that waiting peers wake.
    Wake,
}

impl Service {
    pub const ALL: [Service; 14] = [
        Service::Capture,
        Service::Measurements,
        Service::Frames,
        Service::Snapshot,
        Service::PlanRequest,
        Service::Plan,
        Service::Ack,
        Service::Status,
        Service::Tracking,
        Service::ExecutorReport,
        Service::Images,
        Service::WindowRequest,
        Service::Window,
        Service::Wake,
    ];

    /// The last part of the service name.
    pub fn leaf(self) -> &'static str {
        match self {
            Service::Capture => "capture",
            Service::Measurements => "measurements",
            Service::Frames => "frames",
            Service::Snapshot => "snapshot",
            Service::PlanRequest => "plan_request",
            Service::Plan => "plan",
            Service::Ack => "ack",
            Service::Status => "status",
            Service::Tracking => "tracking",
            Service::ExecutorReport => "executor_report",
            Service::Images => "images",
            Service::WindowRequest => "window_request",
            Service::Window => "window",
            Service::Wake => "wake",
        }
    }

    /// The full iceoryx2 service name.
    pub fn name(self) -> String {
        format!("{}/{}", service_root(), self.leaf())
    }
}

/// `terrain-ipp/v{CONTRACT_VERSION}`: the root under which every service lives.
pub fn service_root() -> String {
    format!("{SERVICE_PREFIX}/v{CONTRACT_VERSION}")
}

/// Who a process is: its STARTED announcement, its node name, its state subfolder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Role {
    Ingest,
    Fusion,
    Planner,
    Executor,
    Recorder,
    /// A snapshot-holding stand-in for a planner in the stress test.
    Probe,
    /// The supervisor of a mission.
    Launcher,
    /// The stress test's driver (it plays the executor).
    Stress,
}

impl Role {
    pub const ALL: [Role; 8] = [
        Role::Ingest,
        Role::Fusion,
        Role::Planner,
        Role::Executor,
        Role::Recorder,
        Role::Probe,
        Role::Launcher,
        Role::Stress,
    ];

    /// The five processes of a mission.
    pub const PIPELINE: [Role; 5] = [
        Role::Ingest,
        Role::Fusion,
        Role::Planner,
        Role::Executor,
        Role::Recorder,
    ];

    /// The code carried in [`StatusEvent::role`].
    pub fn code(self) -> u32 {
        match self {
            Role::Ingest => 1,
            Role::Fusion => 2,
            Role::Planner => 3,
            Role::Executor => 4,
            Role::Recorder => 5,
            Role::Probe => 6,
            Role::Launcher => 7,
            Role::Stress => 8,
        }
    }

    pub fn from_code(code: u32) -> Option<Role> {
        Role::ALL.into_iter().find(|r| r.code() == code)
    }

    pub fn name(self) -> &'static str {
        match self {
            Role::Ingest => "ingest",
            Role::Fusion => "fusion",
            Role::Planner => "planner",
            Role::Executor => "executor",
            Role::Recorder => "recorder",
            Role::Probe => "probe",
            Role::Launcher => "launcher",
            Role::Stress => "stress",
        }
    }
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A role name that is not one of [`Role::ALL`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnknownRole(pub String);

impl std::fmt::Display for UnknownRole {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let names: Vec<&str> = Role::ALL.iter().map(|r| r.name()).collect();
        write!(
            f,
            "unknown role `{}`; expected one of {}",
            self.0,
            names.join(", ")
        )
    }
}

impl std::error::Error for UnknownRole {}

impl std::str::FromStr for Role {
    type Err = UnknownRole;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Role::ALL
            .into_iter()
            .find(|r| r.name() == s)
            .ok_or_else(|| UnknownRole(s.to_string()))
    }
}

#[cfg(test)]
mod tests;
