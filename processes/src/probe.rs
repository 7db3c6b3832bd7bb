//! **probe**: a stand-in for a planner in latency stress tests (`terrain-ipp stress`). It
//! subscribes to the snapshot service and holds every map it receives for `--hold-ms` (as a
//! planner holds one while it evaluates candidates), reading it in place, then takes the newest.
//! At the end it writes one CSV line per snapshot seen: version, the capture time of the newest
//! frame in it, when fusion published it and when the probe received it (monotonic ns).
//!
//! Subscribes `snapshot`, `status`.

use crate::common::{CommonArgs, Outcome, exit_code, init_tracing};
use clap::Parser;
use std::ffi::OsString;
use std::io::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};
use terrain_config::Config;
use terrain_msgs::bus::{Bus, subscriber};
use terrain_msgs::{monotonic_ns, status};

#[derive(Debug, Parser)]
#[command(
    name = "terrain-probe",
    about = "Stress-test process: holds map snapshots like a planner and logs when each arrived"
)]
pub struct ProbeArgs {
    #[command(flatten)]
    pub common: CommonArgs,
    /// How long each snapshot is held (ms).
    #[arg(long, default_value_t = 500.0)]
    pub hold_ms: f64,
    /// CSV to write: version,capture_ns,published_ns,received_ns.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn main_from(args: impl IntoIterator<Item = OsString>) -> ExitCode {
    let args = ProbeArgs::parse_from(args);
    init_tracing("probe", &args.common.log_level);
    exit_code(
        "probe",
        args.common.load_config().and_then(|c| run(&args, &c)),
    )
}

pub const PROBE_HEADER: &str = "version,capture_ns,published_ns,received_ns";

pub fn run(args: &ProbeArgs, config: &Config) -> anyhow::Result<Outcome> {
    if !(args.hold_ms.is_finite() && args.hold_ms >= 0.0) {
        anyhow::bail!("--hold-ms = {}: must be finite and >= 0", args.hold_ms);
    }
    let bus = Bus::new(&args.common.domain, "probe")?;
    let poll = args.common.poll(config);
    let snapshots = subscriber(&bus.snapshots()?, "snapshot")?;
    let status_sub = subscriber(&bus.status()?, "status")?;
    let hold = Duration::from_secs_f64(args.hold_ms / 1000.0);
    let mut seen: Vec<[u64; 4]> = Vec::new();
    let mut checksum = 0.0;
    let outcome = 'outer: loop {
        while let Some(s) = status_sub.receive()? {
            if s.payload().kind == status::DONE {
                break 'outer Outcome::Done;
            }
        }
        let mut newest = None;
        while let Some(s) = snapshots.receive()? {
            let received = monotonic_ns();
            let h = *s.user_header();
            seen.push([h.version, h.capture_ns, h.published_ns, received]);
            newest = Some(s);
        }
        if let Some(s) = newest {
            // Read the map in place while holding it, as an objective evaluation would.
            let t0 = Instant::now();
            let p = s.payload();
            let stride = (p.len() / 4096).max(1);
            checksum += p.iter().step_by(stride).sum::<f64>();
            while t0.elapsed() < hold {
                if !bus.wait(poll) {
                    break 'outer Outcome::Interrupted;
                }
            }
            continue;
        }
        if !bus.wait(poll) {
            break Outcome::Interrupted;
        }
    };
    let mut f = std::io::BufWriter::new(std::fs::File::create(&args.out)?);
    writeln!(f, "{PROBE_HEADER}")?;
    for r in &seen {
        writeln!(f, "{},{},{},{}", r[0], r[1], r[2], r[3])?;
    }
    f.flush()?;
    tracing::debug!("probe: {} snapshots seen (checksum {checksum})", seen.len());
    Ok(outcome)
}
