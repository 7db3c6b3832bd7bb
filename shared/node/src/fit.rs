//! Does a config fit this machine? The shared memory the bus reserves at a grid (each
//! publisher's iceoryx2 data segment, from the QoS in [`crate::bus`]), a probe of the memory and
//! disk available, and the check every command runs before it allocates anything.

use std::mem::{align_of, size_of};
use std::path::{Path, PathBuf};

use iceoryx2::service::header::publish_subscribe::Header;
use terrain_config::Config;
use terrain_config::footprint::{Disk, DoesNotFit, Footprint, Machine, Segment, Workload};
use terrain_msgs::{
    AckEvent, BatchHeader, CaptureEvent, ExecutorReport, FrameHeader, ImageHeader,
    MEASUREMENT_F64S, PlanHeader, PlanRequest, SnapshotHeader, StatusEvent, TrackingSample,
    WindowHeader, WindowRequest, WireMeasurement,
};

use crate::bus::Sizing;
use terrain_msgs::Service;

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

/// One service: `publishers` reserve chunks of the sizing's longest sample, of which they write
/// `len`, read by `subscribers`.
struct Spec {
    service: Service,
    publishers: u64,
    subscribers: u64,
    chunk: fn(usize) -> u64,
    len: usize,
}

fn segment(sizing: &Sizing, s: Spec) -> Segment {
    let max_len = sizing.max_len(s.service);
    Segment {
        service: s.service.leaf().to_string(),
        publishers: s.publishers,
        qos: sizing.qos(s.service),
        chunk_bytes: (s.chunk)(max_len),
        subscribers: s.subscribers,
        written_bytes: (s.chunk)(s.len.min(max_len)),
    }
}

/// Values of the plan the config's lattice planners send: waypoints and lattice waypoints
/// (three each), then per segment its duration and three polynomials.
fn lattice_plan_values(cfg: &Config) -> usize {
    let p = &cfg.planning;
    let segments = p.control_points.saturating_sub(1);
    6 * p.control_points + segments * (1 + 3 * p.polynomial_coeffs)
}

/// The data segments of the publishers fusion, ingest, the planner, the executor and every
/// process's status port create under `sizing`, the one the bus opens its services with;
/// `snapshot_readers`: the processes that hold snapshots (the planner and the recorder in a
/// mission).
pub fn segments(cfg: &Config, sizing: &Sizing, snapshot_readers: u64) -> Vec<Segment> {
    let n = cfg.cells();
    let m = sizing.frame_measurements;
    let small = |service, publishers, subscribers, chunk: fn(usize) -> u64| {
        segment(
            sizing,
            Spec {
                service,
                publishers,
                subscribers,
                chunk,
                len: 1,
            },
        )
    };
    let mut all = vec![
        segment(
            sizing,
            Spec {
                service: Service::Snapshot,
                publishers: 1,
                subscribers: snapshot_readers,
                chunk: chunk_bytes::<f64, SnapshotHeader>,
                len: sizing.max_len(Service::Snapshot),
            },
        ),
        segment(
            sizing,
            Spec {
                service: Service::Frames,
                publishers: 1,
                subscribers: 1,
                chunk: chunk_bytes::<f64, FrameHeader>,
                len: 2 * n + MEASUREMENT_F64S * m,
            },
        ),
        segment(
            sizing,
            Spec {
                service: Service::Measurements,
                publishers: 1,
                subscribers: 1,
                chunk: chunk_bytes::<WireMeasurement, BatchHeader>,
                len: m,
            },
        ),
        segment(
            sizing,
            Spec {
                service: Service::Plan,
                publishers: 1,
                subscribers: 2,
                chunk: chunk_bytes::<f64, PlanHeader>,
                len: lattice_plan_values(cfg),
            },
        ),
        small(Service::Capture, 1, 1, chunk_bytes::<CaptureEvent, ()>),
        small(Service::PlanRequest, 1, 1, chunk_bytes::<PlanRequest, ()>),
        small(Service::Ack, 1, 2, chunk_bytes::<AckEvent, ()>),
        small(Service::Status, 5, 6, chunk_bytes::<StatusEvent, ()>),
        small(Service::Tracking, 1, 1, chunk_bytes::<TrackingSample, ()>),
        small(
            Service::ExecutorReport,
            1,
            1,
            chunk_bytes::<ExecutorReport, ()>,
        ),
    ];
    // Tiled maps only: fusion's windows and the planner's requests for them.
    if sizing.tiled {
        all.push(segment(
            sizing,
            Spec {
                service: Service::Window,
                publishers: 1,
                subscribers: 1,
                chunk: chunk_bytes::<f64, WindowHeader>,
                len: sizing.max_len(Service::Window),
            },
        ));
        all.push(small(
            Service::WindowRequest,
            1,
            1,
            chunk_bytes::<WindowRequest, ()>,
        ));
    }
    // Image mode only: the `images` executor's publisher of megabyte samples.
    if sizing.image_bytes > 0 {
        all.push(segment(
            sizing,
            Spec {
                service: Service::Images,
                publishers: 1,
                subscribers: 1,
                chunk: chunk_bytes::<u8, ImageHeader>,
                len: sizing.image_bytes,
            },
        ));
    }
    all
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
        Workload::Mission => segments(cfg, &Sizing::mission(cfg), 2),
        Workload::Stress { probes } => segments(
            cfg,
            &Sizing::stress(cfg, usize::try_from(probes).unwrap_or(usize::MAX)),
            1 + probes,
        ),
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
    use terrain_config::footprint::Qos;

    use iceoryx2::service::static_config::publish_subscribe::StaticConfig;

    fn qos_of(c: &StaticConfig) -> Qos {
        Qos {
            max_subscribers: c.max_subscribers() as u64,
            subscriber_buffer: c.subscriber_max_buffer_size() as u64,
            subscriber_borrowed: c.subscriber_max_borrowed_samples() as u64,
            history: c.history_size() as u64,
            publisher_loans: crate::bus::PUBLISHER_LOANS as u64,
            safe_overflow: c.has_safe_overflow(),
        }
    }

    /// The QoS the estimate uses is the one the bus opens every service with, for a mission and
    /// for a stress run, and the data segments of real publishers are the estimate's size.
    #[test]
    fn mirrored_qos_matches_the_services_the_bus_opens() {
        let mut cfg = Config::paper_sim();
        cfg.pipeline.spare_ports = 1;
        cfg.pipeline.stream_buffer = 7;
        for (k, sizing) in [Sizing::mission(&cfg), Sizing::stress(&cfg, 4)]
            .into_iter()
            .enumerate()
        {
            let domain = format!("fitqos{}k{k}", std::process::id());
            let bus = Bus::new(&domain, "fit", sizing).unwrap();
            let mut seen = Vec::new();
            macro_rules! check {
                ($factory:expr, $service:expr) => {{
                    let f = $factory.unwrap();
                    assert_eq!(
                        qos_of(f.static_config()),
                        sizing.qos($service),
                        "{:?}",
                        $service
                    );
                    assert_eq!(f.static_config().max_nodes(), sizing.max_nodes());
                    seen.push($service);
                    f
                }};
            }
            let snap = check!(bus.snapshots(), Service::Snapshot);
            let frames = check!(bus.frames(), Service::Frames);
            let plans = check!(bus.plans(), Service::Plan);
            check!(bus.captures(), Service::Capture);
            check!(bus.measurements(), Service::Measurements);
            check!(bus.plan_requests(), Service::PlanRequest);
            check!(bus.acks(), Service::Ack);
            check!(bus.status(), Service::Status);
            check!(bus.tracking(), Service::Tracking);
            check!(bus.executor_reports(), Service::ExecutorReport);
            // All but `wake` (an event service), `images` (image mode only, below) and the
            // windows (tiled maps only, `tiled_services_match_the_estimate`).
            assert_eq!(seen.len(), Service::ALL.len() - 4, "every stream checked");
            // Real publishers reserve what the estimate says (the snapshot's override included).
            let estimate = segments(&cfg, &sizing, 2);
            let file_of = |service: Service| {
                let leaf = service.leaf();
                estimate.iter().find(|s| s.service == leaf).unwrap().clone()
            };
            let before = data_files(&domain);
            let p =
                crate::bus::slice_publisher(&snap, "t", sizing.max_len(Service::Snapshot), false)
                    .unwrap();
            let q = crate::bus::slice_publisher(&plans, "t", sizing.max_len(Service::Plan), true)
                .unwrap();
            let r =
                crate::bus::slice_publisher(&frames, "t", sizing.max_len(Service::Frames), true)
                    .unwrap();
            let want = [Service::Snapshot, Service::Plan, Service::Frames]
                .into_iter()
                .map(|s| file_of(s).bytes())
                .collect();
            assert_new_segments(&domain, &before, want);
            drop((p, q, r, snap, frames, plans, bus));
            crate::bus::close_domain(&domain);
        }
    }

    /// On a tiled map the snapshot is at most the whole mean and variances (a key frame) and
    /// buffers `KEYFRAME_EVERY` of them per reader, and the window service is sized for one
    /// window: the real publishers' segments are what the estimate says.
    #[test]
    fn tiled_services_match_the_estimate() {
        let mut cfg = Config::paper_sim();
        cfg.mapping.representation = terrain_config::Representation::Tiled;
        cfg.planning.field_window_cells = 24;
        let sizing = Sizing::mission(&cfg);
        let n = cfg.cells();
        assert_eq!(sizing.max_len(Service::Snapshot), 2 * n);
        assert_eq!(sizing.max_len(Service::Window), 576 + 576 * 576);
        assert_eq!(
            sizing.buffer(Service::Snapshot),
            terrain_msgs::KEYFRAME_EVERY as usize
        );
        let domain = format!("fittiled{}", std::process::id());
        let bus = Bus::new(&domain, "fit", sizing).unwrap();
        let snap = bus.snapshots().unwrap();
        let windows = bus.windows().unwrap();
        let requests = bus.window_requests().unwrap();
        assert_eq!(qos_of(snap.static_config()), sizing.qos(Service::Snapshot));
        assert_eq!(qos_of(windows.static_config()), sizing.qos(Service::Window));
        assert_eq!(
            qos_of(requests.static_config()),
            sizing.qos(Service::WindowRequest)
        );
        let estimate = segments(&cfg, &sizing, 2);
        let bytes = |service: Service| {
            estimate
                .iter()
                .find(|s| s.service == service.leaf())
                .unwrap()
                .bytes()
        };
        let before = data_files(&domain);
        let p = crate::bus::slice_publisher(&snap, "t", sizing.max_len(Service::Snapshot), false)
            .unwrap();
        let q = crate::bus::slice_publisher(&windows, "t", sizing.max_len(Service::Window), true)
            .unwrap();
        assert_new_segments(
            &domain,
            &before,
            vec![bytes(Service::Snapshot), bytes(Service::Window)],
        );
        drop((p, q, snap, windows, requests, bus));
        crate::bus::close_domain(&domain);
    }

    /// The data segments created since `before` are, within 1 %, the sizes `want` (any order).
    fn assert_new_segments(domain: &str, before: &[(PathBuf, u128)], mut want: Vec<u128>) {
        let mut sizes: Vec<u128> = data_files(domain)
            .into_iter()
            .filter(|(f, _)| !before.iter().any(|(b, _)| b == f))
            .map(|(_, len)| len)
            .collect();
        sizes.sort();
        want.sort();
        assert_eq!(sizes.len(), want.len(), "{sizes:?}");
        for (a, e) in sizes.iter().zip(&want) {
            assert!(
                a.abs_diff(*e) * 100 <= *e,
                "segment {a} bytes, estimated {e}"
            );
        }
    }

    /// The domain's data segments in /dev/shm and their sizes.
    fn data_files(domain: &str) -> Vec<(PathBuf, u128)> {
        crate::bus::domain_files(domain)
            .into_iter()
            .filter(|f| f.to_string_lossy().ends_with(".data"))
            .filter_map(|f| Some((f.clone(), std::fs::metadata(&f).ok()?.len() as u128)))
            .collect()
    }

    /// No capture at any altitude, anywhere over the map, yields more measurements than the
    /// frames and measurements services are sized for, and some capture yields exactly that.
    #[test]
    fn no_capture_measures_more_than_the_sizing_allows() {
        let mut quick = Config::paper_sim();
        quick.grid.rows = 16;
        quick.grid.cols = 16;
        quick.grid.resolution_m = 1.0;
        quick.sensor.envelopes[0].above_altitude_m = 6.0;
        for cfg in [Config::paper_sim(), quick] {
            let m = Sizing::mission(&cfg).frame_measurements;
            let grid = terrain_mapping::Grid::from_config(&cfg.grid);
            let sensor = terrain_mapping::SensorModel::from_config(&cfg.sensor);
            let mut most = 0;
            for step in 0..=800 {
                let h = step as f64 * 0.125;
                for (x, y) in [(0.0, 0.0), (grid.origin_x_m, grid.origin_y_m), (1.3, -2.1)] {
                    let k = sensor.capture_blocks(&grid, x, y, h).len();
                    assert!(k <= m, "{k} measurements at {h} m, sized for {m}");
                    most = most.max(k);
                }
            }
            assert_eq!(most, m);
        }
    }

    /// The plan service holds the coverage pattern and the lattice planners' plans.
    #[test]
    fn the_longest_plans_fit_the_plan_service() {
        let quick = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/quick.toml");
        for cfg in [Config::paper_sim(), Config::load(&quick).unwrap()] {
            let sizing = Sizing::mission(&cfg);
            let traj = terrain_mission::coverage_plan(&cfg).unwrap();
            let coverage = 6 + traj.segment_durations().len() + traj.coefficients().len();
            assert!(
                coverage <= sizing.plan_values,
                "{coverage} > {}",
                sizing.plan_values
            );
            assert!(lattice_plan_values(&cfg) <= sizing.plan_values);
        }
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
