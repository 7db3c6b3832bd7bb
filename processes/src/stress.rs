//! `terrain-ipp stress`: the real ingest, fusion and planner processes plus K snapshot-holding
//! probes under a synthetic camera load, in a fresh domain. The stress process itself plays the
//! executor: it fires captures at the given rate, asks for a plan whenever the last one arrived,
//! and listens on every hop. Per hop it reports the latency distribution (HdrHistogram), and per
//! process CPU time and peak RSS.
//!
//! Hops, all measured from the moment the camera fired (`CaptureEvent::capture_ns`):
//! `capture_batch` (ingest published the batch), `capture_fused` (fusion fused it),
//! `capture_snapshot` (a probe received a snapshot containing it; probes see the newest map
//! only, so each snapshot counts once per probe), `capture_plan` (a plan made on a map whose
//! newest frame is that capture was received).

use anyhow::{Context as _, bail};
use hdrhistogram::Histogram;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use terrain_config::Config;
use terrain_mapping::{Grid, SensorModel};
use terrain_msgs::{CONTRACT_VERSION, CaptureEvent, PlanRequest, Role, StatusEvent, status};
use terrain_node::bus::{Bus, Sizing, stream_publisher, subscriber, subscribers};
use terrain_node::monotonic_ns;

/// One stress point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    pub camera_hz: f64,
    pub batch_cells: usize,
    pub map_cells: usize,
}

#[derive(Debug, Clone)]
pub struct StressArgs {
    pub base: Config,
    pub points: Vec<Point>,
    pub planners: usize,
    pub hold_ms: f64,
    /// Probes poll without sleeping (`terrain-probe --spin`).
    pub spin: bool,
    pub duration_s: f64,
    pub background_load: bool,
    pub out: PathBuf,
    pub self_exe: PathBuf,
    pub log_level: String,
}

/// Most probes (`--planners`): each is one more snapshot reader the snapshot service reserves
/// shared memory for.
pub const MAX_PROBES: usize = 7;

/// The camera altitude of the synthetic load (m); no downsampling.
const ALTITUDE_M: f64 = 8.0;

/// Latencies measured, each from the first event to the second. `snapshot_handover` is fusion's
/// send of a written snapshot to a probe holding it: the shared-memory hand-over alone (a probe
/// busy holding the previous map adds its hold, so measure it with `--hold-ms 0`).
pub const HOPS: [&str; 5] = [
    "capture_batch",
    "capture_fused",
    "capture_snapshot",
    "capture_plan",
    "snapshot_handover",
];

/// A config for one point: a square map of about `map_cells` cells of the base resolution, a
/// camera whose footprint at 8 m covers about `batch_cells` cells, captures at `camera_hz`.
pub fn point_config(base: &Config, p: &Point) -> anyhow::Result<(Config, usize)> {
    let mut c = base.clone();
    let side = (p.map_cells as f64).sqrt().round().max(4.0) as usize;
    let res = c.grid.resolution_m;
    let half = side as f64 * res / 2.0;
    c.grid.rows = side;
    c.grid.cols = side;
    c.grid.origin_x_m = -half + res / 2.0;
    c.grid.origin_y_m = -half + res / 2.0;
    let f = &mut c.flight;
    f.x_min_m = -half;
    f.x_max_m = half;
    f.y_min_m = -half;
    f.y_max_m = half;
    f.start_x_m = 0.0;
    f.start_y_m = 0.0;
    f.start_altitude_m = ALTITUDE_M;
    f.camera_rate_hz = p.camera_hz;
    f.budget_s = 1e6;
    c.coverage.altitude_m = ALTITUDE_M;
    c.sensor.envelopes.clear();
    c.planning.max_measurements = c.planning.max_measurements.max(1);
    let grid = Grid::from_config(&c.grid);
    // The field of view whose footprint at the centre comes closest to the wanted size.
    let mut best = (usize::MAX, 60.0, 0);
    for tenth in 10..1700 {
        let fov = tenth as f64 / 10.0;
        c.sensor.fov_x_deg = fov;
        c.sensor.fov_y_deg = fov;
        let blocks = SensorModel::from_config(&c.sensor)
            .capture_blocks(&grid, 0.0, 0.0, ALTITUDE_M)
            .len();
        let miss = blocks.abs_diff(p.batch_cells);
        if miss < best.0 {
            best = (miss, fov, blocks);
        }
    }
    c.sensor.fov_x_deg = best.1;
    c.sensor.fov_y_deg = best.1;
    c.validate()
        .with_context(|| format!("stress config for {p:?}"))?;
    Ok((c, best.2))
}

fn histogram() -> Histogram<u64> {
    // 100 ns .. 1 h, 3 significant digits.
    Histogram::new_with_bounds(100, 3_600_000_000_000, 3).expect("valid bounds")
}

fn record(h: &mut Histogram<u64>, from_ns: u64, to_ns: u64) {
    if from_ns > 0 && to_ns >= from_ns {
        h.saturating_record((to_ns - from_ns).max(100));
    }
}

/// CPU seconds (user + system) and peak RSS (MB) of a live process, from /proc.
fn usage(pid: u32) -> (f64, f64) {
    let ticks = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    let cpu = std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| {
            // Fields after the parenthesised command name; utime and stime are 14 and 15.
            let rest = s.rsplit_once(')')?.1;
            let f: Vec<&str> = rest.split_whitespace().collect();
            Some((f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?) / ticks)
        })
        .unwrap_or(f64::NAN);
    let rss = std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
            line.split_whitespace().nth(1)?.parse::<f64>().ok()
        })
        .map_or(f64::NAN, |kb| kb / 1024.0);
    (cpu, rss)
}

struct Spawned {
    role: Role,
    child: Child,
    usage: (f64, f64),
}

/// What one point measured.
#[derive(Debug, Clone)]
pub struct PointResult {
    pub point: Point,
    pub actual_map_cells: usize,
    pub actual_batch_cells: usize,
    pub captures: u64,
    pub fused: u64,
    pub backlog_at_end: u64,
    pub fused_hz: f64,
    pub late: u64,
    pub snapshots_seen: u64,
    pub snapshots_superseded: u64,
    pub plans: u64,
    pub keeps_up: bool,
    pub hops: Vec<(String, Histogram<u64>)>,
    pub processes: Vec<(Role, f64, f64)>,
}

pub fn run_stress(args: &StressArgs) -> anyhow::Result<Vec<PointResult>> {
    if args.planners > MAX_PROBES {
        bail!(
            "--planners = {}: at most {MAX_PROBES} (each probe is a snapshot reader the snapshot service reserves shared memory for)",
            args.planners
        );
    }
    if !(args.duration_s.is_finite() && args.duration_s > 0.0) {
        bail!("--duration-s = {}: must be finite and > 0", args.duration_s);
    }
    for p in &args.points {
        if !(p.camera_hz.is_finite() && p.camera_hz > 0.0 && p.camera_hz <= 1000.0) {
            bail!("--camera-hz = {}: must be in (0, 1000]", p.camera_hz);
        }
        if p.batch_cells == 0 || p.map_cells < 16 || p.batch_cells > p.map_cells {
            bail!(
                "--batch-cells = {}, --map-cells = {}: need 1 <= batch cells <= map cells and map cells >= 16",
                p.batch_cells,
                p.map_cells
            );
        }
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("create {}", args.out.display()))?;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let load: Vec<_> = if args.background_load {
        let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
        (0..cores)
            .map(|k| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    let mut x = k as f64 + 0.5;
                    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                        for _ in 0..10_000 {
                            x = (x * 1.000_001).sin() + 1.5;
                        }
                    }
                    x
                })
            })
            .collect()
    } else {
        Vec::new()
    };
    let mut results = Vec::new();
    let outcome = (|| -> anyhow::Result<()> {
        for p in &args.points {
            let r = run_point(args, p)?;
            eprintln!("{}", summary_line(&r));
            write_png(&args.out, &r)?;
            results.push(r);
            write_csv(&args.out.join("stress.csv"), &results, args)?;
        }
        Ok(())
    })();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    for t in load {
        let _ = t.join();
    }
    outcome?;
    Ok(results)
}

fn spawn_role(
    args: &StressArgs,
    role: Role,
    config: &Path,
    domain: &str,
    extra: &[String],
) -> anyhow::Result<Spawned> {
    let child = Command::new(&args.self_exe)
        .args(["process", role.name(), "--config"])
        .arg(config)
        .args(["--domain", domain, "--clock", "realtime", "--log-level"])
        .arg(&args.log_level)
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .with_context(|| format!("start the {role} process"))?;
    Ok(Spawned {
        role,
        child,
        usage: (f64::NAN, f64::NAN),
    })
}

fn run_point(args: &StressArgs, p: &Point) -> anyhow::Result<PointResult> {
    let (config, batch_cells) = point_config(&args.base, p)?;
    let domain = format!("{}s", crate::launcher::fresh_domain());
    let work = crate::launcher::claim_state_folder(&config.pipeline, &domain)?;
    let config_path = work.join("config.toml");
    std::fs::write(&config_path, config.to_toml_string())?;
    let bus = Bus::new(
        &domain,
        Role::Stress.name(),
        Sizing::stress(&config, args.planners),
    )?;
    // Its captures and requests wake the processes under test at once, as the executor's do.
    let _wake = terrain_node::open_wake(&bus)?;
    let result = drive(
        args,
        p,
        &config,
        batch_cells,
        &bus,
        &config_path,
        &domain,
        &work,
    );
    drop(bus);
    let _ = terrain_node::bus::close_domain(&domain);
    let _ = std::fs::remove_dir_all(&work);
    result
}

#[allow(clippy::too_many_arguments)]
fn drive(
    args: &StressArgs,
    p: &Point,
    config: &Config,
    batch_cells: usize,
    bus: &Bus,
    config_path: &Path,
    domain: &str,
    work: &Path,
) -> anyhow::Result<PointResult> {
    // Created here, before the processes under test open them: they size the snapshot and
    // status services as in a mission, for fewer readers than the probes add (iceoryx2 opens a
    // service that has at least the room asked for).
    let _snapshots = bus.snapshots()?;
    let captures_pub = stream_publisher(&bus.captures()?, "capture")?;
    let requests = stream_publisher(&bus.plan_requests()?, "plan_request")?;
    let status_pub = stream_publisher(&bus.status()?, "status")?;
    let batches = subscriber(&bus.measurements()?, "measurements")?;
    let frames = subscriber(&bus.frames()?, "frames")?;
    let plans = subscriber(&bus.plans()?, "plan")?;
    let mut procs = vec![
        spawn_role(args, Role::Fusion, config_path, domain, &[])?,
        spawn_role(args, Role::Ingest, config_path, domain, &[])?,
        spawn_role(
            args,
            Role::Planner,
            config_path,
            domain,
            &["--planner".into(), "lattice".into()],
        )?,
    ];
    for k in 0..args.planners {
        let out = work.join(format!("probe{k}.csv"));
        let mut probe_args = vec![
            "--hold-ms".into(),
            args.hold_ms.to_string(),
            "--out".into(),
            out.display().to_string(),
        ];
        if args.spin {
            probe_args.push("--spin".into());
        }
        procs.push(spawn_role(
            args,
            Role::Probe,
            config_path,
            domain,
            &probe_args,
        )?);
    }
    let result = measure(
        args,
        p,
        config,
        batch_cells,
        bus,
        &captures_pub,
        &requests,
        &status_pub,
        &batches,
        &frames,
        &plans,
        &mut procs,
        work,
    );
    for s in procs.iter_mut() {
        if s.child.try_wait().ok().flatten().is_none() {
            unsafe {
                libc::kill(s.child.id() as libc::pid_t, libc::SIGTERM);
            }
        }
    }
    let t0 = Instant::now();
    for s in procs.iter_mut() {
        while s.child.try_wait().ok().flatten().is_none() && t0.elapsed() < Duration::from_secs(10)
        {
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = s.child.kill();
        let _ = s.child.wait();
    }
    result
}

type P<T> = terrain_node::bus::Pub<T>;
type S<T, H> = terrain_node::bus::Sub<T, H>;

#[allow(clippy::too_many_arguments)]
fn measure(
    args: &StressArgs,
    p: &Point,
    config: &Config,
    batch_cells: usize,
    bus: &Bus,
    captures_pub: &P<CaptureEvent>,
    requests: &P<PlanRequest>,
    status_pub: &P<StatusEvent>,
    batches: &S<[terrain_msgs::WireMeasurement], terrain_msgs::BatchHeader>,
    frames: &S<[f64], terrain_msgs::FrameHeader>,
    plans: &S<[f64], terrain_msgs::PlanHeader>,
    procs: &mut [Spawned],
    work: &Path,
) -> anyhow::Result<PointResult> {
    let poll = Duration::from_micros(200);
    // Everyone connected: ingest on capture, fusion on measurements, planner and probes on
    // snapshot (the prior published), planner on plan_request.
    let t0 = Instant::now();
    let snapshot_service = bus.snapshots()?;
    let capture_service = bus.captures()?;
    let measurement_service = bus.measurements()?;
    let request_service = bus.plan_requests()?;
    loop {
        let ready = subscribers(&capture_service) >= 1
            && subscribers(&measurement_service) >= 2
            && subscribers(&request_service) >= 1
            && subscribers(&snapshot_service) > args.planners;
        if ready {
            break;
        }
        for s in procs.iter_mut() {
            if let Some(st) = s.child.try_wait()? {
                bail!("the {} process exited during start-up: {st}", s.role);
            }
        }
        if t0.elapsed() > Duration::from_secs_f64(config.pipeline.startup_timeout_s) {
            bail!("the stress pipeline did not come up");
        }
        if !bus.wait(Duration::from_millis(5)) {
            bail!("interrupted");
        }
    }
    // Fusion publishes its prior once the map is built.
    let probe_wait = subscriber(&snapshot_service, "stress")?;
    while probe_wait.receive()?.is_none() {
        if t0.elapsed() > Duration::from_secs_f64(config.pipeline.startup_timeout_s) {
            bail!("fusion never published its prior");
        }
        if !bus.wait(Duration::from_millis(5)) {
            bail!("interrupted");
        }
    }
    drop(probe_wait);
    let mut h_batch = histogram();
    let mut h_fused = histogram();
    let mut h_plan = histogram();
    let period = 1.0 / p.camera_hz;
    let grid = Grid::from_config(&config.grid);
    let half = grid.cols as f64 * grid.resolution_m / 2.0;
    // A deterministic sweep of capture positions over the field's inner part.
    let mut rng_state: u64 = 0x5eed;
    let mut next = || {
        rng_state = rng_state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((rng_state >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * half
    };
    let mut sent: u64 = 0;
    let mut fused: u64 = 0;
    let mut late: u64 = 0;
    let mut plans_got: u64 = 0;
    let mut plan_index: u64 = 0;
    let request = |index: u64, frames: u64| {
        requests.send_copy(PlanRequest {
            contract: CONTRACT_VERSION,
            _reserved: 0,
            plan: index,
            t_s: 0.0,
            start: [0.0, 0.0, ALTITUDE_M],
            frames_required: frames,
            remaining_budget_s: 1e6,
        })
    };
    request(0, 0)?;
    let start = Instant::now();
    let duration = Duration::from_secs_f64(args.duration_s);
    let period_ns = (period * 1e9) as u64;
    let mut drain = |sent: u64,
                     fused: &mut u64,
                     late: &mut u64,
                     plans_got: &mut u64,
                     plan_index: &mut u64|
     -> anyhow::Result<()> {
        while let Some(b) = batches.receive()? {
            let h = b.user_header();
            record(&mut h_batch, h.capture_ns, h.sent_ns);
        }
        while let Some(f) = frames.receive()? {
            let h = f.user_header();
            record(&mut h_fused, h.capture_ns, h.fused_ns);
            if h.fused_ns.saturating_sub(h.capture_ns) > period_ns {
                *late += 1;
            }
            *fused += 1;
        }
        while let Some(pl) = plans.receive()? {
            let h = pl.user_header();
            record(&mut h_plan, h.snapshot_capture_ns, monotonic_ns());
            *plans_got += 1;
            *plan_index = h.plan + 1;
            request(*plan_index, sent)?;
        }
        Ok(())
    };
    while start.elapsed() < duration {
        let due = (start.elapsed().as_secs_f64() / period).floor() as u64 + 1;
        while sent < due {
            captures_pub.send_copy(CaptureEvent {
                contract: CONTRACT_VERSION,
                _reserved: 0,
                frame: sent,
                plan: plan_index,
                t_s: sent as f64 * period,
                pose: [next(), next(), ALTITUDE_M],
                capture_ns: monotonic_ns(),
            })?;
            terrain_node::wake_peers();
            terrain_node::wake_peers();
            sent += 1;
        }
        drain(sent, &mut fused, &mut late, &mut plans_got, &mut plan_index)?;
        if !bus.wait(poll) {
            bail!("interrupted");
        }
    }
    let elapsed = start.elapsed().as_secs_f64();
    let backlog = sent.saturating_sub(fused);
    let fused_in_time = fused;
    for s in procs.iter_mut() {
        s.usage = usage(s.child.id());
    }
    status_pub.send_copy(StatusEvent {
        frames: sent,
        ..StatusEvent::new(status::DONE, Role::Stress)
    })?;
    terrain_node::wake_peers();
    // Let the probes write their logs, and fusion finish what it had (bounded).
    let t_end = Instant::now();
    while t_end.elapsed() < Duration::from_secs(10)
        && procs
            .iter_mut()
            .filter(|s| s.role == Role::Probe)
            .any(|s| s.child.try_wait().ok().flatten().is_none())
    {
        drain(sent, &mut fused, &mut late, &mut plans_got, &mut plan_index)?;
        std::thread::sleep(Duration::from_millis(5));
    }
    let mut h_snapshot = histogram();
    let mut h_handover = histogram();
    let mut seen = 0u64;
    let mut superseded = 0u64;
    for k in 0..args.planners {
        let path = work.join(format!("probe{k}.csv"));
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("probe {k} wrote no log {}", path.display()))?;
        let mut last_version: Option<u64> = None;
        for line in text.lines().skip(1) {
            let v: Vec<u64> = line
                .split(',')
                .map(|x| x.parse())
                .collect::<Result<_, _>>()
                .with_context(|| format!("{}: bad line `{line}`", path.display()))?;
            let [version, capture_ns, published, received] = v[..] else {
                bail!("{}: bad line `{line}`", path.display());
            };
            record(&mut h_snapshot, capture_ns, received);
            // Not the prior's (capture_ns 0): its first receive also maps the publisher's
            // segment into the probe, once per reader.
            if capture_ns > 0 {
                record(&mut h_handover, published, received);
            }
            seen += 1;
            if let Some(l) = last_version {
                superseded += version.saturating_sub(l + 1);
            }
            last_version = Some(version);
        }
    }
    let fused_hz = fused_in_time as f64 / elapsed;
    let keeps_up =
        backlog <= 2 + sent / 20 && fused_hz >= 0.9 * p.camera_hz.min(sent as f64 / elapsed);
    Ok(PointResult {
        point: *p,
        actual_map_cells: grid.cells(),
        actual_batch_cells: batch_cells,
        captures: sent,
        fused: fused_in_time,
        backlog_at_end: backlog,
        fused_hz,
        late,
        snapshots_seen: seen,
        snapshots_superseded: superseded,
        plans: plans_got,
        keeps_up,
        hops: vec![
            (HOPS[0].into(), h_batch),
            (HOPS[1].into(), h_fused),
            (HOPS[2].into(), h_snapshot),
            (HOPS[3].into(), h_plan),
            (HOPS[4].into(), h_handover),
        ],
        processes: procs
            .iter()
            .map(|s| (s.role, s.usage.0, s.usage.1))
            .collect(),
    })
}

const QUANTILES: [(&str, f64); 4] = [("p50", 0.5), ("p90", 0.9), ("p99", 0.99), ("p999", 0.999)];

fn ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

fn quantile_ms(h: &Histogram<u64>, q: f64) -> f64 {
    if h.is_empty() {
        f64::NAN
    } else {
        ms(h.value_at_quantile(q))
    }
}

pub fn summary_line(r: &PointResult) -> String {
    let snap = &r.hops[2].1;
    let fused = &r.hops[1].1;
    let handover = &r.hops[4].1;
    let us = |q: f64| quantile_ms(handover, q) * 1e3;
    format!(
        "stress: {:.2} Hz, {} cells/batch, n = {}: {} captures, {} fused ({:.2} Hz), backlog {}, capture->fused p50 {:.1} ms p99 {:.1} ms, capture->snapshot p50 {:.1} ms p99 {:.1} ms, snapshot hand-over p50 {:.1} us p99 {:.1} us max {:.1} us, fusion keeps up: {}",
        r.point.camera_hz,
        r.actual_batch_cells,
        r.actual_map_cells,
        r.captures,
        r.fused,
        r.fused_hz,
        r.backlog_at_end,
        quantile_ms(fused, 0.5),
        quantile_ms(fused, 0.99),
        quantile_ms(snap, 0.5),
        quantile_ms(snap, 0.99),
        us(0.5),
        us(0.99),
        if handover.is_empty() {
            f64::NAN
        } else {
            ms(handover.max()) * 1e3
        },
        if r.keeps_up { "yes" } else { "no" }
    )
}

fn write_csv(path: &Path, results: &[PointResult], args: &StressArgs) -> anyhow::Result<()> {
    let mut header = vec![
        "camera_hz",
        "batch_cells",
        "map_cells",
        "planners",
        "hold_ms",
        "background_load",
        "duration_s",
        "captures",
        "fused",
        "fused_hz",
        "backlog_at_end",
        "late_frames",
        "snapshots_seen",
        "snapshots_superseded",
        "plans",
        "fusion_keeps_up",
    ]
    .into_iter()
    .map(String::from)
    .collect::<Vec<_>>();
    for hop in HOPS {
        for (q, _) in QUANTILES {
            header.push(format!("{hop}_{q}_ms"));
        }
        header.push(format!("{hop}_max_ms"));
        header.push(format!("{hop}_count"));
    }
    for role in ["fusion", "ingest", "planner", "probes"] {
        header.push(format!("{role}_cpu_s"));
        header.push(format!("{role}_peak_rss_mb"));
    }
    let mut out = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("create {}", path.display()))?,
    );
    writeln!(out, "{}", header.join(","))?;
    for r in results {
        let mut row = vec![
            r.point.camera_hz.to_string(),
            r.actual_batch_cells.to_string(),
            r.actual_map_cells.to_string(),
            args.planners.to_string(),
            args.hold_ms.to_string(),
            args.background_load.to_string(),
            args.duration_s.to_string(),
            r.captures.to_string(),
            r.fused.to_string(),
            format!("{:.4}", r.fused_hz),
            r.backlog_at_end.to_string(),
            r.late.to_string(),
            r.snapshots_seen.to_string(),
            r.snapshots_superseded.to_string(),
            r.plans.to_string(),
            r.keeps_up.to_string(),
        ];
        for (_, h) in &r.hops {
            for (_, q) in QUANTILES {
                row.push(format!("{:.4}", quantile_ms(h, q)));
            }
            row.push(if h.is_empty() {
                "NaN".into()
            } else {
                format!("{:.4}", ms(h.max()))
            });
            row.push(h.len().to_string());
        }
        for role in [Role::Fusion, Role::Ingest, Role::Planner, Role::Probe] {
            let of_role: Vec<&(Role, f64, f64)> =
                r.processes.iter().filter(|(n, _, _)| *n == role).collect();
            let cpu: f64 = of_role.iter().map(|p| p.1).sum();
            let rss = of_role.iter().map(|p| p.2).fold(f64::NAN, f64::max);
            row.push(format!("{cpu:.3}"));
            row.push(format!("{rss:.1}"));
        }
        writeln!(out, "{}", row.join(","))?;
    }
    out.flush()?;
    Ok(())
}

fn write_png(dir: &Path, r: &PointResult) -> anyhow::Result<()> {
    use terrain_record::figures::{Legend, LinePlotSpec, Series, line_plot_png};
    let series: Vec<Series> = r
        .hops
        .iter()
        .enumerate()
        .filter(|(_, (_, h))| !h.is_empty())
        .map(|(k, (name, h))| {
            let points = (0..=60)
                .map(|i| {
                    // x = log10(1 / (1 - q)): 0 is the median's left end, 1 = p90, 2 = p99, 3 = p99.9.
                    let x = i as f64 / 20.0;
                    let q = 1.0 - 10f64.powf(-x);
                    (x, quantile_ms(h, q))
                })
                .collect();
            Series::new(name.clone(), k, points)
        })
        .collect();
    let spec = LinePlotSpec {
        title: format!(
            "latency from capture: {:.2} Hz, {} cells/batch, n = {}",
            r.point.camera_hz, r.actual_batch_cells, r.actual_map_cells
        ),
        x_label: "percentile: log10(1/(1-q))  (1 = p90, 2 = p99, 3 = p99.9)".into(),
        y_label: "latency [ms]".into(),
        log_y: true,
        legend: Legend::UpperLeft,
        ..LinePlotSpec::default()
    };
    let name = format!(
        "latency-{}hz-{}cells-{}n.png",
        r.point.camera_hz, r.actual_batch_cells, r.actual_map_cells
    );
    line_plot_png(&dir.join(name), &spec, &series)?;
    Ok(())
}

/// The grid of a `--sweep`: camera rates x batch sizes at the given map size.
pub fn sweep_points(map_cells: usize) -> Vec<Point> {
    let rates = [0.15, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0];
    // Square footprints: the camera images k x k cells.
    let sizes = [49, 225, 361];
    sizes
        .iter()
        .flat_map(|&m| {
            rates.iter().map(move |&hz| Point {
                camera_hz: hz,
                batch_cells: m,
                map_cells,
            })
        })
        .collect()
}
