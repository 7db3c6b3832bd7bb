//! Thin iceoryx2 helpers: a node in a mission's domain, and one opener per service so every
//! process asks for exactly the same quality of service (iceoryx2 refuses to open a service
//! whose settings disagree with its creator's).
//!
//! QoS, all of it from [`Sizing`], which every process computes alike from the mission's config:
//! the streams that must not lose anything (captures, measurement batches, frame reports, plan
//! requests, plans, acks, status) have safe overflow off, publishers that retry until delivered
//! and 256 samples per reader (`pipeline.stream_buffer` for the large frame reports and plans). The snapshot service has safe overflow on,
//! history 1 and a one-sample buffer (a tiled map's, whose snapshots are changes,
//! `KEYFRAME_EVERY`): a slow planner always gets the newest map and can never hold fusion back. Every service admits its readers in the contract plus
//! `pipeline.spare_ports`; every slice publisher is sized for the longest sample the config can
//! produce.

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::PortFactory as _;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeCreateError, PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use std::fmt::Debug;
use std::time::Duration;
use terrain_config::footprint::{Qos, cells_per_frame};
use terrain_msgs::{
    AckEvent, BatchHeader, CaptureEvent, ExecutorReport, FrameHeader, ImageHeader,
    MEASUREMENT_F64S, PlanHeader, PlanRequest, Service, SnapshotHeader, StatusEvent,
    TrackingSample, WindowHeader, WindowRequest, WireMeasurement,
};

pub type Svc = ipc::Service;
pub type Pub<P, H = ()> = Publisher<Svc, P, H>;
pub type Sub<P, H = ()> = Subscriber<Svc, P, H>;
/// A subscriber of the snapshot service.
pub type SnapshotSub = Sub<[f64], SnapshotHeader>;
/// A received map snapshot, read in place in shared memory.
pub type SnapshotSample = iceoryx2::sample::Sample<Svc, [f64], SnapshotHeader>;

/// An iceoryx2 failure, with what was being done.
#[derive(Debug, thiserror::Error)]
#[error("iceoryx2: {context}: {detail}")]
pub struct BusError {
    pub context: String,
    pub detail: String,
}

fn err<E: Debug>(context: impl Into<String>) -> impl FnOnce(E) -> BusError {
    let context = context.into();
    move |e| BusError {
        context,
        detail: format!("{e:?}"),
    }
}

/// Publishers of one stream: every process announces itself on `status`; a restarted process
/// opens new ports while its dead predecessor's are being cleaned up.
pub const MAX_PUBLISHERS: usize = 12;
/// Publishers of the snapshot service: fusion, and a restarted fusion beside its predecessor.
pub const MAX_SNAPSHOT_PUBLISHERS: usize = 2;
/// Samples a subscriber may hold at once: the planner and the recorder keep the newest valid
/// snapshot while they receive the next (iceoryx2's default, set explicitly).
pub const SUBSCRIBER_BORROWED: usize = 2;
/// Samples a publisher loans at once: every publisher here loans one, writes it and sends it.
pub const PUBLISHER_LOANS: usize = 1;

/// Samples per reader of every stream but frames and plans: their samples are small (a few
/// hundred kB for all of them), and a publisher never waits seconds on a reader (the executor's
/// setpoint-rate tracking on a restarting recorder). Batches too: ingest publishes a plan's
/// batches, or resends every unacknowledged one, before it reads acknowledgements, while fusion
/// waits on a full ack buffer, so these two buffers bound the batches ingest may send at once.
pub const SMALL_STREAM_BUFFER: usize = 256;

/// Images each reader may have waiting: every one is megabytes, and ingest measures them as
/// they come, so a driver a few frames ahead waits rather than filling shared memory.
pub const IMAGE_BUFFER: usize = 4;

/// Windows each reader may have waiting: the planner asks for one per plan; answers to a
/// predecessor's requests and refusals can come besides. Each is up to tens of megabytes.
pub const WINDOW_BUFFER: usize = 4;

/// The processes of a mission, which open every service.
const MISSION_PROCESSES: usize = 5;

/// How big every service is, from the config: one value that every process of a mission
/// computes alike (they all read the same config), so they all open the same services.
/// `stress` adds its probes ([`Sizing::stress`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sizing {
    /// `pipeline.spare_ports`: ports beyond the contract's readers.
    pub spare_ports: usize,
    /// `pipeline.stream_buffer`: samples per reader of `frames` and `plan`.
    pub stream_buffer: usize,
    /// Snapshot-holding probes of a stress run (0 in a mission).
    pub probes: usize,
    /// Map cells n.
    pub cells: usize,
    /// Measurements one capture yields at most (`footprint::cells_per_frame`).
    pub frame_measurements: usize,
    /// Values of the longest plan any planner of the config can send.
    pub plan_values: usize,
    /// Bytes of the largest image on the `images` service; 0 when ingest does not read images.
    pub image_bytes: usize,
    /// `mapping.representation = "tiled"`: snapshots carry mean and variances, and the
    /// planner asks fusion for windows.
    pub tiled: bool,
    /// Cells of the largest window a planner asks for (`planning.field_window_cells` squared,
    /// cut to the map); 0 on a dense map.
    pub window_cells: usize,
}

impl Sizing {
    /// A mission's sizing.
    pub fn mission(cfg: &terrain_config::Config) -> Self {
        let cells = cfg.cells();
        let tiled = cfg.mapping.representation == terrain_config::Representation::Tiled;
        Self {
            spare_ports: cfg.pipeline.spare_ports,
            stream_buffer: cfg.pipeline.stream_buffer,
            probes: 0,
            cells,
            frame_measurements: usize::try_from(cells_per_frame(cfg)).unwrap_or(cells),
            plan_values: plan_values(cfg),
            image_bytes: image_bytes(cfg),
            tiled,
            window_cells: if tiled {
                let side = cfg.planning.field_window_cells;
                side.min(cfg.grid.rows) * side.min(cfg.grid.cols)
            } else {
                0
            },
        }
    }

    /// A stress run's: room for `probes` more snapshot and status readers. Never smaller than
    /// a mission's, so the processes under test, which size their services as in a mission,
    /// open the services the stress tool created first.
    pub fn stress(cfg: &terrain_config::Config, probes: usize) -> Self {
        Self {
            probes,
            ..Self::mission(cfg)
        }
    }

    /// The contract's readers of `service` (shared/msgs: the service table); in a stress run
    /// the stress tool reads what the executor and recorder would, and the probes read
    /// snapshots and status.
    pub fn readers(&self, service: Service) -> usize {
        let mission = match service {
            // ingest
            Service::Capture | Service::Ack => 1,
            // fusion and recorder
            Service::Measurements => 2,
            // recorder
            Service::Frames | Service::Tracking | Service::ExecutorReport => 1,
            // planner, executor (while it waits for the prior) and recorder
            Service::Snapshot => 3,
            // planner
            Service::PlanRequest => 1,
            // executor and recorder
            Service::Plan => 2,
            // ingest, in image mode
            Service::Images => 1,
            // fusion, and the planner (tiled maps only)
            Service::WindowRequest | Service::Window => 1,
            Service::Status => MISSION_PROCESSES,
            Service::Wake => 0,
        };
        let stress = match service {
            // the planner, the stress tool waiting for the prior, the probes
            Service::Snapshot => 2 + self.probes,
            // fusion, ingest, planner, the probes
            Service::Status => 3 + self.probes,
            _ => 0,
        };
        if self.probes == 0 {
            mission
        } else {
            mission.max(stress)
        }
    }

    /// Subscribers a service admits: its readers and the spare ports.
    pub fn max_subscribers(&self, service: Service) -> usize {
        self.readers(service) + self.spare_ports
    }

    /// Nodes that may open a service: every process, one more (the launcher or a test) and the
    /// spare ports.
    pub fn max_nodes(&self) -> usize {
        MISSION_PROCESSES.max(3 + self.probes) + 2 + self.spare_ports
    }

    /// Samples a reader of `service` may have waiting.
    pub fn buffer(&self, service: Service) -> usize {
        match service {
            // A tiled map's snapshots are changes: a reader that reads at least once every
            // key frame's worth of versions misses none.
            Service::Snapshot if self.tiled => terrain_msgs::KEYFRAME_EVERY as usize,
            Service::Snapshot => 1,
            Service::Frames | Service::Plan => self.stream_buffer,
            Service::Images => IMAGE_BUFFER,
            Service::Window => WINDOW_BUFFER,
            _ => SMALL_STREAM_BUFFER,
        }
    }

    /// The QoS of `service` as far as it sizes a publisher's data segment.
    pub fn qos(&self, service: Service) -> Qos {
        let snapshot = service == Service::Snapshot;
        Qos {
            max_subscribers: self.max_subscribers(service) as u64,
            subscriber_buffer: self.buffer(service) as u64,
            subscriber_borrowed: SUBSCRIBER_BORROWED as u64,
            history: u64::from(snapshot),
            publisher_loans: PUBLISHER_LOANS as u64,
            safe_overflow: snapshot,
        }
    }

    /// Elements of the longest sample a publisher of `service` sends (1 for the fixed-size
    /// payloads).
    pub fn max_len(&self, service: Service) -> usize {
        let n = self.cells;
        let m = self.frame_measurements;
        match service {
            Service::Snapshot if self.tiled => 2 * n,
            Service::Snapshot => n + n * n,
            Service::Window => self.window_cells + self.window_cells * self.window_cells,
            // Mean and variances, then the batch's measurements: fusion reports any batch the
            // decoder accepts, up to one block per cell (a swapped-in ingest is not bound by
            // this sizing), so a frame holds n of them, not m.
            Service::Frames => (2 + MEASUREMENT_F64S) * n,
            Service::Measurements => m,
            Service::Plan => self.plan_values,
            Service::Images => self.image_bytes.max(1),
            _ => 1,
        }
    }
}

/// Bytes of the largest image of the config's camera when ingest reads images, else 0 (the
/// service is then never created).
pub fn image_bytes(cfg: &terrain_config::Config) -> usize {
    match &cfg.camera {
        Some(c) if c.source == terrain_config::CameraSource::Images => {
            usize::try_from(c.max_image_bytes()).unwrap_or(usize::MAX)
        }
        _ => 0,
    }
}

/// Values of the longest plan the config's planners can send: the refining planners' control
/// points and lattice path (three values each), per segment its duration and three
/// polynomials; RIG-tree's path of at most one node per iteration and the root; the coverage
/// pattern's two end points and one segment per leg between its waypoints.
pub fn plan_values(cfg: &terrain_config::Config) -> usize {
    let c = cfg.planning.polynomial_coeffs;
    let segment = 1 + 3 * c;
    let refined = {
        let k = cfg.planning.control_points;
        6 * k + k.saturating_sub(1) * segment
    };
    let rig_tree = {
        let nodes = cfg.rig_tree.iterations.saturating_add(1);
        3 * nodes + (nodes - 1) * segment
    };
    let coverage = {
        let waypoints = terrain_mission::coverage_waypoints(cfg).len();
        6 + waypoints.saturating_sub(1) * segment
    };
    refined.max(rig_tree).max(coverage)
}

/// Samples a bus publisher reserves: iceoryx2's worst case, but only the samples that can be in
/// use at once under safe overflow ([`Qos::samples`]).
fn preallocation(
    c: &iceoryx2::service::static_config::publish_subscribe::StaticConfig,
) -> impl Fn(usize) -> usize + 'static {
    let q = Qos {
        max_subscribers: c.max_subscribers() as u64,
        subscriber_buffer: c.subscriber_max_buffer_size() as u64,
        subscriber_borrowed: c.subscriber_max_borrowed_samples() as u64,
        history: c.history_size() as u64,
        publisher_loans: PUBLISHER_LOANS as u64,
        safe_overflow: c.has_safe_overflow(),
    };
    let samples = usize::try_from(q.samples()).unwrap_or(usize::MAX);
    move |worst| samples.min(worst)
}

/// The iceoryx2 configuration of a domain: every file of the domain starts with its prefix, so
/// missions and tests never see each other and their leftovers are easy to find.
pub fn domain_config(domain: &str) -> Result<Config, BusError> {
    let mut config = Config::default();
    config.global.prefix = FileName::new(format!("{domain}_").as_bytes())
        .map_err(err(format!("domain `{domain}`")))?;
    // Processes start together and open the same services at once; on a loaded companion
    // computer a peer's creation can take longer than iceoryx2's default second.
    config.global.creation_timeout = Duration::from_secs(5);
    Ok(config)
}

/// Opens a service, retrying for a while when another process is creating or removing it at the
/// same moment (iceoryx2 then reports `HangsInCreation`, `IsMarkedForDestruction` or a
/// not-yet-complete service instead of waiting). A refusal that waiting cannot cure, such as a
/// swapped-in process asking for another payload type or QoS, fails at once.
macro_rules! open_retrying {
    ($name:expr, $open:expr) => {{
        let name: &str = $name;
        retry_open(|| $open, is_permanent, OPEN_RETRY)
            .map_err(err(format!("open service `{name}`")))
    }};
}

/// How long opening a service is retried while a peer creates it.
const OPEN_RETRY: Duration = Duration::from_secs(10);

/// Calls `open` until it succeeds, fails with an error `permanent` accepts, or `limit` has passed.
fn retry_open<T, E>(
    mut open: impl FnMut() -> Result<T, E>,
    permanent: impl Fn(&E) -> bool,
    limit: Duration,
) -> Result<T, E> {
    let t0 = std::time::Instant::now();
    loop {
        match open() {
            Ok(f) => return Ok(f),
            Err(e) if permanent(&e) || t0.elapsed() >= limit => return Err(e),
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
    }
}

/// Open-or-create failures that retrying cannot cure: the other side's settings, types or
/// iceoryx2 version disagree with ours, permissions, or a signal to stop. Everything else
/// (creation in progress, a dead creator's leftovers being cleaned up, a full node table that a
/// dead peer's cleanup frees) is retried.
fn is_permanent(e: &PublishSubscribeOpenOrCreateError) -> bool {
    use PublishSubscribeCreateError as C;
    use PublishSubscribeOpenError as O;
    match e {
        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(o) => matches!(
            o,
            O::Interrupt
                | O::IncompatibleTypes
                | O::IncompatibleMessagingPattern
                | O::IncompatibleAttributes
                | O::DoesNotSupportRequestedMinBufferSize
                | O::DoesNotSupportRequestedMinHistorySize
                | O::DoesNotSupportRequestedMinSubscriberBorrowedSamples
                | O::DoesNotSupportRequestedAmountOfPublishers
                | O::DoesNotSupportRequestedAmountOfSubscribers
                | O::DoesNotSupportRequestedAmountOfNodes
                | O::IncompatibleOverflowBehavior
                | O::InsufficientPermissions
                | O::VersionMismatch
                | O::UnableToAcquireTypeDefinition
                | O::InvalidTypeDefinition
        ),
        PublishSubscribeOpenOrCreateError::PublishSubscribeCreateError(c) => matches!(
            c,
            C::Interrupt
                | C::SubscriberBufferMustBeLargerThanHistorySize
                | C::InsufficientPermissions
                | C::UnableToAcquireTypeDefinition
                | C::InvalidTypeDefinition
        ),
        PublishSubscribeOpenOrCreateError::SystemInFlux => false,
    }
}

/// Opens a non-overflowing stream service with the project's settings.
macro_rules! stream {
    ($bus:expr, $payload:ty, $header:ty, $service:expr) => {{
        let s = $bus.sizing;
        let name = $service.name();
        let name: &str = &name;
        let service_name: ServiceName =
            name.try_into().map_err(err(format!("service `{name}`")))?;
        open_retrying!(
            name,
            $bus.node
                .service_builder(&service_name)
                .publish_subscribe::<$payload>()
                .user_header::<$header>()
                .enable_safe_overflow(false)
                .subscriber_max_buffer_size(s.buffer($service))
                .subscriber_max_borrowed_samples(SUBSCRIBER_BORROWED)
                .history_size(0)
                .max_subscribers(s.max_subscribers($service))
                .max_publishers(MAX_PUBLISHERS)
                .max_nodes(s.max_nodes())
                .open_or_create()
        )
    }};
}

/// A process's node in a domain, and how big the domain's services are.
pub struct Bus {
    pub node: Node<Svc>,
    pub domain: String,
    pub sizing: Sizing,
}

impl Bus {
    pub fn new(domain: &str, name: &str, sizing: Sizing) -> Result<Self, BusError> {
        let config = domain_config(domain)?;
        let node = NodeBuilder::new()
            .name(&NodeName::new(name).map_err(err(format!("node name `{name}`")))?)
            .config(&config)
            .create::<Svc>()
            .map_err(err(format!("node `{name}` in domain `{domain}`")))?;
        // A process that crashed earlier in this domain left files behind: remove them.
        node.try_cleanup_dead_nodes();
        Ok(Self {
            node,
            domain: domain.to_string(),
            sizing,
        })
    }

    /// Sleeps one cycle; false once per SIGINT or SIGTERM.
    pub fn wait(&self, cycle: Duration) -> bool {
        match self.node.wait(cycle) {
            Ok(()) => true,
            Err(iceoryx2::node::NodeWaitFailure::Interrupt) => {
                // The signal cut the sleep short and its flag is still set: read it now, so
                // one signal is one `false` (the executor ends a mission on the first and
                // stops at once on a second).
                let _ = self.node.wait(Duration::ZERO);
                false
            }
            Err(_) => false,
        }
    }

    pub fn captures(&self) -> Result<PortFactory<Svc, CaptureEvent, ()>, BusError> {
        stream!(self, CaptureEvent, (), Service::Capture)
    }

    pub fn measurements(
        &self,
    ) -> Result<PortFactory<Svc, [WireMeasurement], BatchHeader>, BusError> {
        stream!(self, [WireMeasurement], BatchHeader, Service::Measurements)
    }

    pub fn frames(&self) -> Result<PortFactory<Svc, [f64], FrameHeader>, BusError> {
        stream!(self, [f64], FrameHeader, Service::Frames)
    }

    pub fn plan_requests(&self) -> Result<PortFactory<Svc, PlanRequest, ()>, BusError> {
        stream!(self, PlanRequest, (), Service::PlanRequest)
    }

    pub fn plans(&self) -> Result<PortFactory<Svc, [f64], PlanHeader>, BusError> {
        stream!(self, [f64], PlanHeader, Service::Plan)
    }

    pub fn acks(&self) -> Result<PortFactory<Svc, AckEvent, ()>, BusError> {
        stream!(self, AckEvent, (), Service::Ack)
    }

    pub fn status(&self) -> Result<PortFactory<Svc, StatusEvent, ()>, BusError> {
        stream!(self, StatusEvent, (), Service::Status)
    }

    pub fn tracking(&self) -> Result<PortFactory<Svc, TrackingSample, ()>, BusError> {
        stream!(self, TrackingSample, (), Service::Tracking)
    }

    pub fn executor_reports(&self) -> Result<PortFactory<Svc, ExecutorReport, ()>, BusError> {
        stream!(self, ExecutorReport, (), Service::ExecutorReport)
    }

    /// Window requests (tiled maps only: nothing opens it otherwise).
    pub fn window_requests(&self) -> Result<PortFactory<Svc, WindowRequest, ()>, BusError> {
        stream!(self, WindowRequest, (), Service::WindowRequest)
    }

    /// Windows of a tiled map (tiled maps only).
    pub fn windows(&self) -> Result<PortFactory<Svc, [f64], WindowHeader>, BusError> {
        stream!(self, [f64], WindowHeader, Service::Window)
    }

    /// Camera images (image mode only: nothing opens it otherwise).
    pub fn images(&self) -> Result<PortFactory<Svc, [u8], ImageHeader>, BusError> {
        stream!(self, [u8], ImageHeader, Service::Images)
    }

    pub fn snapshots(&self) -> Result<PortFactory<Svc, [f64], SnapshotHeader>, BusError> {
        let name = Service::Snapshot.name();
        let name: &str = &name;
        let service_name: ServiceName =
            name.try_into().map_err(err(format!("service `{name}`")))?;
        open_retrying!(
            name,
            self.node
                .service_builder(&service_name)
                .publish_subscribe::<[f64]>()
                .user_header::<SnapshotHeader>()
                .enable_safe_overflow(true)
                .subscriber_max_buffer_size(self.sizing.buffer(Service::Snapshot))
                .subscriber_max_borrowed_samples(SUBSCRIBER_BORROWED)
                .history_size(1)
                .max_subscribers(self.sizing.max_subscribers(Service::Snapshot))
                .max_publishers(MAX_SNAPSHOT_PUBLISHERS)
                .max_nodes(self.sizing.max_nodes())
                .open_or_create()
        )
    }
}

/// A publisher of a non-overflowing stream: retries until every subscriber has room.
pub fn stream_publisher<P: Debug + IceoryxSend + ?Sized, H: Debug + ZeroCopySend>(
    factory: &PortFactory<Svc, P, H>,
    what: &str,
) -> Result<Pub<P, H>, BusError> {
    factory
        .publisher_builder()
        .max_loaned_samples(PUBLISHER_LOANS)
        .override_sample_preallocation(preallocation(factory.static_config()))
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .map_err(err(format!("{what} publisher")))
}

/// A slice publisher sized for `max_len` elements, allocated once (Static): a larger sample is
/// an error, never a reallocation mid-mission.
pub fn slice_publisher<P: Debug + ZeroCopySend, H: Debug + ZeroCopySend>(
    factory: &PortFactory<Svc, [P], H>,
    what: &str,
    max_len: usize,
    retry: bool,
) -> Result<Pub<[P], H>, BusError> {
    factory
        .publisher_builder()
        .max_loaned_samples(PUBLISHER_LOANS)
        .override_sample_preallocation(preallocation(factory.static_config()))
        .initial_max_slice_len(max_len)
        .allocation_strategy(AllocationStrategy::Static)
        .backpressure_strategy(if retry {
            BackpressureStrategy::RetryUntilDelivered
        } else {
            BackpressureStrategy::DiscardData
        })
        .create()
        .map_err(err(format!("{what} publisher (max {max_len} elements)")))
}

pub fn subscriber<P: Debug + IceoryxSend + ?Sized, H: Debug + ZeroCopySend>(
    factory: &PortFactory<Svc, P, H>,
    what: &str,
) -> Result<Sub<P, H>, BusError> {
    factory
        .subscriber_builder()
        .create()
        .map_err(err(format!("{what} subscriber")))
}

/// Number of subscribers connected to a service.
pub fn subscribers<P: Debug + IceoryxSend + ?Sized, H: Debug + ZeroCopySend>(
    factory: &PortFactory<Svc, P, H>,
) -> usize {
    factory.dynamic_config().number_of_subscribers()
}

/// How long a shared-memory file may stay empty while its creator sets it up.
const UNFINISHED_AFTER: Duration = Duration::from_secs(5);

/// Removes the domain's shared-memory files that are still empty `UNFINISHED_AFTER` after they
/// were made: their creator was killed between creating and sizing them. iceoryx2 0.10 would
/// wait forever to open one (an empty mapping is retried without a timeout), and removing a
/// dead node's resources opens them. Returns how many it removed.
pub fn remove_unfinished_creations(domain: &str) -> usize {
    let prefix = format!("{domain}_");
    files_below(vec![std::path::PathBuf::from("/dev/shm")], |name| {
        name.starts_with(&prefix)
    })
    .into_iter()
    .filter(|f| {
        std::fs::metadata(f).is_ok_and(|m| {
            m.len() == 0
                && m.modified()
                    .is_ok_and(|t| t.elapsed().is_ok_and(|age| age >= UNFINISHED_AFTER))
        }) && std::fs::remove_file(f).is_ok()
    })
    .count()
}

/// Removes what dead nodes of a domain left behind (after a process was killed); returns how
/// many nodes were cleaned.
pub fn cleanup_domain(domain: &str) -> Result<usize, BusError> {
    let config = domain_config(domain)?;
    let unfinished = remove_unfinished_creations(domain);
    if unfinished > 0 {
        tracing::warn!(
            "domain {domain}: removed {unfinished} shared-memory files a killed process never finished creating"
        );
    }
    let mut cleaned = 0;
    Node::<Svc>::list(&config, |state| {
        if let NodeState::Dead(dead) = state
            && dead.try_remove_stale_resources().is_ok()
        {
            cleaned += 1;
        }
        CallbackProgression::Continue
    })
    .map_err(err(format!("list nodes of domain `{domain}`")))?;
    Ok(cleaned)
}

/// The directories iceoryx2 keeps files in: shared memory, and the node and service registry
/// (of `config`, and the default one).
fn iceoryx2_roots(config: Option<&Config>) -> Vec<std::path::PathBuf> {
    let mut roots = vec![std::path::PathBuf::from("/dev/shm")];
    if let Some(c) = config {
        roots.push(std::path::PathBuf::from(c.global.root_path().to_string()));
    }
    roots.push(std::path::PathBuf::from(
        Config::default().global.root_path().to_string(),
    ));
    roots.push(std::path::PathBuf::from("/tmp/iceoryx2"));
    roots.sort();
    roots.dedup();
    roots
}

/// Every file below `roots` whose name `keep` accepts, sorted.
fn files_below(
    roots: Vec<std::path::PathBuf>,
    keep: impl Fn(&str) -> bool,
) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for root in roots {
        let mut stack = vec![root];
        while let Some(dir) = stack.pop() {
            let Ok(entries) = std::fs::read_dir(&dir) else {
                continue;
            };
            for e in entries.flatten() {
                let path = e.path();
                // Never follow a link out of the iceoryx2 directories.
                if e.file_type().is_ok_and(|t| t.is_dir()) {
                    stack.push(path);
                } else if keep(&e.file_name().to_string_lossy()) {
                    out.push(path);
                }
            }
        }
    }
    out.sort();
    out.dedup();
    out
}

/// Files of a domain left in the iceoryx2 directories (shared memory and the node/service
/// registry), for checking that a mission cleaned up after itself.
pub fn domain_files(domain: &str) -> Vec<std::path::PathBuf> {
    let prefix = format!("{domain}_");
    let config = domain_config(domain).ok();
    files_below(iceoryx2_roots(config.as_ref()), |name| {
        name.starts_with(&prefix)
    })
}

/// Domains whose name starts with `prefix` and that have files in the iceoryx2 directories
/// (a domain's files are named `<domain>_...`).
pub fn domains_on_disk(prefix: &str) -> std::collections::BTreeSet<String> {
    files_below(iceoryx2_roots(None), |name| name.starts_with(prefix))
        .iter()
        .filter_map(|p| {
            let name = p.file_name()?.to_string_lossy().into_owned();
            name.split_once('_').map(|(d, _)| d.to_string())
        })
        .collect()
}

/// Nodes of a domain that may still be running: alive, or in a state this process cannot
/// judge (another user's, or half created). Dead nodes do not count.
pub fn live_nodes(domain: &str) -> Result<usize, BusError> {
    let config = domain_config(domain)?;
    let mut live = 0;
    Node::<Svc>::list(&config, |state| {
        if !matches!(state, NodeState::Dead(_)) {
            live += 1;
        }
        CallbackProgression::Continue
    })
    .map_err(err(format!("list nodes of domain `{domain}`")))?;
    Ok(live)
}

/// Takes group and world access away from this user's files of a domain. iceoryx2 0.10 creates
/// the domain's global management segment with mode 0666 whatever its configuration says;
/// every process of a mission runs as the launcher's user, which needs owner access only.
/// Returns the files changed.
pub fn restrict_domain_files(domain: &str) -> std::io::Result<Vec<std::path::PathBuf>> {
    use std::os::unix::fs::{MetadataExt as _, PermissionsExt as _};
    // SAFETY: geteuid has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    let mut changed = Vec::new();
    for f in domain_files(domain) {
        let meta = std::fs::symlink_metadata(&f)?;
        let mode = meta.mode() & 0o7777;
        if meta.file_type().is_file() && meta.uid() == me && mode & 0o077 != 0 {
            std::fs::set_permissions(&f, std::fs::Permissions::from_mode(mode & 0o700))?;
            changed.push(f);
        }
    }
    Ok(changed)
}

/// Ends a domain once none of its processes runs any more: cleans dead nodes, then removes the
/// domain's global management segment, a node counter iceoryx2 keeps on purpose (it never owns
/// or deletes it). Returns the files that were still there besides that segment: stale
/// resources, which a clean shutdown never leaves.
pub fn close_domain(domain: &str) -> Vec<std::path::PathBuf> {
    let _ = cleanup_domain(domain);
    let mut stale = Vec::new();
    for f in domain_files(domain) {
        let name = f.file_name().map(|n| n.to_string_lossy().into_owned());
        if !name.is_some_and(|n| n.ends_with(".global_mgmt")) {
            stale.push(f.clone());
        }
        let _ = std::fs::remove_file(&f);
    }
    stale
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_a_killed_creator_left_empty_are_removed_and_nothing_else() {
        let domain = format!("tippunfinished{}", std::process::id());
        let shm = std::path::Path::new("/dev/shm");
        let (old, fresh, sized) = (
            shm.join(format!("{domain}_a.dynamic")),
            shm.join(format!("{domain}_b.dynamic")),
            shm.join(format!("{domain}_c.dynamic")),
        );
        let long_ago = std::time::SystemTime::now() - Duration::from_secs(60);
        for (f, len, when) in [
            (&old, 0, long_ago),
            (&fresh, 0, std::time::SystemTime::now()),
            (&sized, 8, long_ago),
        ] {
            let file = std::fs::File::create(f).unwrap();
            file.set_len(len).unwrap();
            file.set_modified(when).unwrap();
        }
        assert_eq!(remove_unfinished_creations(&domain), 1);
        assert!(!old.exists() && fresh.exists() && sized.exists());
        for f in [fresh, sized] {
            std::fs::remove_file(f).unwrap();
        }
    }
    use std::cell::Cell;

    // Long enough that a retried permanent error would be called again; the transient case
    // ends by succeeding, never by the limit.
    const LIMIT: Duration = Duration::from_secs(1);

    #[test]
    fn a_permanent_refusal_is_not_retried_and_a_transient_one_is() {
        let calls = Cell::new(0);
        let refused = retry_open(
            || -> Result<(), _> {
                calls.set(calls.get() + 1);
                Err(
                    PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                        PublishSubscribeOpenError::IncompatibleTypes,
                    ),
                )
            },
            is_permanent,
            LIMIT,
        );
        assert!(refused.is_err());
        assert_eq!(calls.get(), 1);

        calls.set(0);
        let opened = retry_open(
            || {
                calls.set(calls.get() + 1);
                match calls.get() {
                    1 => Err(
                        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                            PublishSubscribeOpenError::HangsInCreation,
                        ),
                    ),
                    2 => Err(
                        PublishSubscribeOpenOrCreateError::PublishSubscribeCreateError(
                            PublishSubscribeCreateError::IsBeingCreatedByAnotherInstance,
                        ),
                    ),
                    3 => Err(PublishSubscribeOpenOrCreateError::SystemInFlux),
                    _ => Ok(7),
                }
            },
            is_permanent,
            LIMIT,
        );
        assert_eq!(opened.unwrap(), 7);
        assert_eq!(calls.get(), 4);
    }

    #[test]
    fn a_transient_failure_gives_up_at_the_limit() {
        let calls = Cell::new(0);
        let r = retry_open(
            || -> Result<(), _> {
                calls.set(calls.get() + 1);
                Err(PublishSubscribeOpenOrCreateError::SystemInFlux)
            },
            is_permanent,
            Duration::ZERO,
        );
        assert!(matches!(
            r,
            Err(PublishSubscribeOpenOrCreateError::SystemInFlux)
        ));
        assert_eq!(calls.get(), 1);
    }

    /// A swapped-in process that opens the services without asking for any QoS connects to the
    /// ones the bus sized; one that asks for more subscribers than the sizing gives is refused.
    #[test]
    fn a_peer_without_qos_opens_the_sized_services() {
        let domain = format!("busnoqos{}", std::process::id());
        let sizing = Sizing::mission(&terrain_config::Config::paper_sim());
        let bus = Bus::new(&domain, "sized", sizing).unwrap();
        let ours = (bus.captures().unwrap(), bus.snapshots().unwrap());
        let theirs = Bus::new(&domain, "theirs", sizing).unwrap();
        let name = |s: Service| -> ServiceName { s.name().as_str().try_into().unwrap() };
        let capture = |n: &ServiceName| {
            theirs
                .node
                .service_builder(n)
                .publish_subscribe::<CaptureEvent>()
        };
        let captures = capture(&name(Service::Capture)).open().unwrap();
        let snapshots = theirs
            .node
            .service_builder(&name(Service::Snapshot))
            .publish_subscribe::<[f64]>()
            .user_header::<SnapshotHeader>()
            .open()
            .unwrap();
        let too_many = capture(&name(Service::Capture))
            .max_subscribers(sizing.max_subscribers(Service::Capture) + 1)
            .open();
        assert!(matches!(
            too_many,
            Err(PublishSubscribeOpenError::DoesNotSupportRequestedAmountOfSubscribers)
        ));
        drop((captures, snapshots, theirs, ours, bus));
        close_domain(&domain);
    }

    #[test]
    fn a_peer_with_another_payload_type_is_refused_with_the_service_named() {
        let domain = format!("bustypes{}", std::process::id());
        let sizing = Sizing::mission(&terrain_config::Config::paper_sim());
        let bus = Bus::new(&domain, "mismatch", sizing).unwrap();
        // A swapped-in process that publishes captures as bare integers.
        let name: ServiceName = Service::Capture.name().as_str().try_into().unwrap();
        let theirs = bus
            .node
            .service_builder(&name)
            .publish_subscribe::<u64>()
            .open_or_create()
            .unwrap();
        let Err(e) = bus.captures() else {
            panic!("a capture service of another payload type was opened");
        };
        assert!(e.context.contains(&Service::Capture.name()), "{e}");
        assert!(e.detail.contains("IncompatibleTypes"), "{e}");
        drop(theirs);
        drop(bus);
        close_domain(&domain);
    }
}
