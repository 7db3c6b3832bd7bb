//! Does a config fit this machine? The shared memory the bus reserves at a grid (each
//! publisher's iceoryx2 data segment, from the QoS in [`crate::bus`]), a probe of the memory and
//! disk available, and the check every command runs before it allocates anything.

use std::mem::{align_of, size_of};
use std::path::{Path, PathBuf};

use iceoryx2::service::header::publish_subscribe::Header;
use terrain_config::Config;
use terrain_config::footprint::{Disk, DoesNotFit, Footprint, Machine, Qos, Segment, Workload};
use terrain_msgs::{
    AckEvent, BatchHeader, CaptureEvent, ExecutorReport, FrameHeader, MEASUREMENT_F64S, PlanHeader,
    PlanRequest, SnapshotHeader, StatusEvent, TrackingSample, WireMeasurement,
};

use crate::bus::{MAX_PLAN_VALUES, MAX_SNAPSHOT_SUBSCRIBERS, MAX_SUBSCRIBERS, STREAM_BUFFER};

/// Samples a publisher may loan at once: iceoryx2's default, which no publisher here changes.
const PUBLISHER_LOANS: u64 = 2;

/// The non-overflowing streams' QoS (`bus::stream!`): subscribers keep iceoryx2's default of two
/// borrowed samples.
pub const STREAM_QOS: Qos = Qos {
    max_subscribers: MAX_SUBSCRIBERS as u64,
    subscriber_buffer: STREAM_BUFFER as u64,
    subscriber_borrowed: 2,
    history: 0,
    publisher_loans: PUBLISHER_LOANS,
};

/// The snapshot service's QoS (`Bus::snapshots`).
pub const SNAPSHOT_QOS: Qos = Qos {
    max_subscribers: MAX_SNAPSHOT_SUBSCRIBERS as u64,
    subscriber_buffer: 1,
    subscriber_borrowed: 2,
    history: 1,
    publisher_loans: PUBLISHER_LOANS,
};

fn align(v: usize, a: usize) -> usize {
    v.div_ceil(a) * a
}

/// One sample of `len` payload elements `P` under user header `H`, laid out as iceoryx2 lays
/// out a chunk: its own header, the user header, the payload, each aligned.
pub fn chunk_bytes<P, H>(len: usize) -> u64 {
    let headers = align(
        align(size_of::<Header>(), align_of::<H>()) + size_of::<H>(),
        align_of::<P>(),
    );
    let max_align = align_of::<Header>()
        .max(align_of::<H>())
        .max(align_of::<P>());
    align(
        headers + align(size_of::<P>(), align_of::<P>()) * len,
        max_align,
    ) as u64
}

/// One service: `publishers` reserve chunks of `max_len` elements, of which they write `len`,
/// read by `subscribers`.
struct Spec {
    service: &'static str,
    publishers: u64,
    subscribers: u64,
    qos: Qos,
    chunk: fn(usize) -> u64,
    max_len: usize,
    len: usize,
}

fn segment(s: Spec) -> Segment {
    Segment {
        service: s.service.to_string(),
        publishers: s.publishers,
        qos: s.qos,
        chunk_bytes: (s.chunk)(s.max_len),
        subscribers: s.subscribers,
        written_bytes: (s.chunk)(s.len.min(s.max_len)),
    }
}

/// Values of the longest plan the config's planners send: waypoints and lattice waypoints
/// (three each), then per segment its duration and three polynomials.
fn plan_values(cfg: &Config) -> usize {
    let p = &cfg.planning;
    let segments = p.control_points.saturating_sub(1);
    6 * p.control_points + segments * (1 + 3 * p.polynomial_coeffs)
}

/// The data segments of a mission's publishers for `cfg`, as fusion, ingest, the planner, the
/// executor and every process's status port create them; `snapshot_readers`: the processes
/// that hold snapshots (the planner and the recorder in a mission).
pub fn segments(cfg: &Config, snapshot_readers: u64) -> Vec<Segment> {
    let n = cfg.cells();
    let m = terrain_config::footprint::cells_per_frame(cfg) as usize;
    let s = STREAM_QOS;
    let small = |service, publishers, subscribers, chunk: fn(usize) -> u64| {
        segment(Spec {
            service,
            publishers,
            subscribers,
            qos: s,
            chunk,
            max_len: 1,
            len: 1,
        })
    };
    vec![
        segment(Spec {
            service: "snapshot",
            publishers: 1,
            subscribers: snapshot_readers,
            qos: SNAPSHOT_QOS,
            chunk: chunk_bytes::<f64, SnapshotHeader>,
            max_len: n + n * n,
            len: n + n * n,
        }),
        segment(Spec {
            service: "frames",
            publishers: 1,
            subscribers: 1,
            qos: s,
            chunk: chunk_bytes::<f64, FrameHeader>,
            max_len: (2 + MEASUREMENT_F64S) * n,
            // Mean and variances, then the frame's measurements.
            len: 2 * n + MEASUREMENT_F64S * m,
        }),
        segment(Spec {
            service: "measurements",
            publishers: 1,
            subscribers: 1,
            qos: s,
            chunk: chunk_bytes::<WireMeasurement, BatchHeader>,
            max_len: n,
            len: m,
        }),
        segment(Spec {
            service: "plan",
            publishers: 1,
            subscribers: 2,
            qos: s,
            chunk: chunk_bytes::<f64, PlanHeader>,
            max_len: MAX_PLAN_VALUES,
            len: plan_values(cfg),
        }),
        small("capture", 1, 1, chunk_bytes::<CaptureEvent, ()>),
        small("plan_request", 1, 1, chunk_bytes::<PlanRequest, ()>),
        small("ack", 1, 2, chunk_bytes::<AckEvent, ()>),
        small("status", 5, 6, chunk_bytes::<StatusEvent, ()>),
        small("tracking", 1, 1, chunk_bytes::<TrackingSample, ()>),
        small("executor_report", 1, 1, chunk_bytes::<ExecutorReport, ()>),
    ]
}

/// MemAvailable of /proc/meminfo, bytes; capped by the cgroup's memory limit when one is set.
pub fn memory_available() -> Option<u128> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kb: u128 = meminfo
        .lines()
        .find_map(|l| l.strip_prefix("MemAvailable:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    let mut available = kb * 1024;
    // The process's own cgroup, as a systemd unit's MemoryMax or a container's limit sets it:
    // v2 (the `0::` line) or v1 (the `memory` controller's line).
    let cgroups = std::fs::read_to_string("/proc/self/cgroup").unwrap_or_default();
    let path = |prefix: &str| {
        cgroups
            .lines()
            .find_map(|l| l.strip_prefix(prefix))
            .map(|p| p.trim_start_matches('/').to_string())
    };
    let root = Path::new("/sys/fs/cgroup");
    let limits = [
        path("0::").map(|p| (root.join(p), "memory.max", "memory.current")),
        path(&format!("{}:memory:", v1_memory_id(&cgroups))).map(|p| {
            (
                root.join("memory").join(p),
                "memory.limit_in_bytes",
                "memory.usage_in_bytes",
            )
        }),
    ];
    for (dir, max, current) in limits.into_iter().flatten() {
        let read = |f: &str| {
            std::fs::read_to_string(dir.join(f))
                .ok()
                .and_then(|s| s.trim().parse::<u128>().ok())
        };
        // "max" (no limit) does not parse: then only MemAvailable counts.
        if let (Some(max), Some(current)) = (read(max), read(current)) {
            available = available.min(max.saturating_sub(current));
        }
    }
    Some(available)
}

/// The hierarchy id of the v1 memory controller in /proc/self/cgroup (`4:memory:/...`).
fn v1_memory_id(cgroups: &str) -> &str {
    cgroups
        .lines()
        .find_map(|l| {
            let (id, rest) = l.split_once(':')?;
            rest.starts_with("memory:").then_some(id)
        })
        .unwrap_or("-")
}

/// The nearest folder of `path` that exists (a run directory is created later).
fn existing(path: &Path) -> Option<PathBuf> {
    let abs = std::path::absolute(path).ok()?;
    abs.ancestors().find(|a| a.is_dir()).map(Path::to_path_buf)
}

/// Free space of the file system that holds (or will hold) `path`, for an unprivileged writer.
pub fn disk(path: &Path) -> Option<Disk> {
    use std::os::unix::ffi::OsStrExt as _;
    use std::os::unix::fs::MetadataExt as _;
    let dir = existing(path)?;
    let device = std::fs::metadata(&dir).ok()?.dev();
    let c = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    // SAFETY: statvfs only writes the zeroed struct it is given; `c` is a valid C string.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    if unsafe { libc::statvfs(c.as_ptr(), &mut st) } != 0 {
        return None;
    }
    Some(Disk {
        path: path.display().to_string(),
        device,
        available: st.f_bavail as u128 * st.f_frsize as u128,
    })
}

/// What this machine has: memory, /dev/shm, and the file systems of the two folders.
pub fn machine(run_dir: Option<&Path>, state_dir: Option<&Path>) -> Machine {
    Machine {
        memory: memory_available(),
        shared_memory: disk(Path::new("/dev/shm")).map(|d| d.available),
        state_disk: state_dir.and_then(disk),
        run_disk: run_dir.and_then(disk),
    }
}

/// Estimates what `cfg` needs under `workload` and refuses it if this machine lacks it.
pub fn check(
    cfg: &Config,
    workload: Workload,
    run_dir: Option<&Path>,
    state_dir: Option<&Path>,
) -> Result<Footprint, DoesNotFit> {
    let shm = match workload {
        Workload::Mission => segments(cfg, 2),
        Workload::Stress { probes } => segments(cfg, 1 + probes),
        _ => Vec::new(),
    };
    let f = Footprint::estimate(cfg, workload, &shm);
    f.check(cfg, &machine(run_dir, state_dir))?;
    Ok(f)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::Bus;
    use iceoryx2::prelude::PortFactory as _;

    use iceoryx2::service::static_config::publish_subscribe::StaticConfig;

    fn qos_of(c: &StaticConfig, loans: usize) -> Qos {
        Qos {
            max_subscribers: c.max_subscribers() as u64,
            subscriber_buffer: c.subscriber_max_buffer_size() as u64,
            subscriber_borrowed: c.subscriber_max_borrowed_samples() as u64,
            history: c.history_size() as u64,
            publisher_loans: loans as u64,
        }
    }

    /// The QoS mirrored here is the one the bus opens its services with.
    #[test]
    fn mirrored_qos_matches_the_services_the_bus_opens() {
        let domain = format!("fitqos{}", std::process::id());
        let loans = crate::bus::domain_config(&domain)
            .unwrap()
            .defaults
            .publish_subscribe
            .publisher_max_loaned_samples;
        let bus = Bus::new(&domain, "fit").unwrap();
        let snap = bus.snapshots().unwrap();
        assert_eq!(qos_of(snap.static_config(), loans), SNAPSHOT_QOS);
        let frames = bus.frames().unwrap();
        assert_eq!(qos_of(frames.static_config(), loans), STREAM_QOS);
        let plans = bus.plans().unwrap();
        assert_eq!(qos_of(plans.static_config(), loans), STREAM_QOS);
        drop((snap, frames, plans, bus));
        crate::bus::close_domain(&domain);
    }

    #[test]
    fn the_probe_reads_this_machine() {
        let m = machine(Some(Path::new("target/not-yet/run")), None);
        assert!(m.memory.is_some_and(|b| b > 0));
        let d = m.run_disk.expect("the run directory's file system");
        assert!(d.available > 0);
        assert_eq!(d.path, "target/not-yet/run");
    }

    #[test]
    fn the_v1_memory_controller_is_found_by_name() {
        let v1 = "9:name=systemd:/\n4:memory:/job/7\n1:cpu:/\n0::/\n";
        assert_eq!(v1_memory_id(v1), "4");
        assert_eq!(v1_memory_id("0::/user.slice\n"), "-");
    }

    #[test]
    fn a_snapshot_chunk_is_the_map_plus_headers() {
        let n = 1600;
        let c = chunk_bytes::<f64, SnapshotHeader>(n + n * n) as usize;
        let payload = (n + n * n) * 8;
        assert!(
            c >= payload + size_of::<SnapshotHeader>() && c < payload + 512,
            "{c}"
        );
    }
}
