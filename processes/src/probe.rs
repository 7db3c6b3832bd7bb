//! **probe**: a stand-in for a planner in latency stress tests (`terrain-ipp stress`). It
//! subscribes to the snapshot service and holds every map it receives for `--hold-ms` (as a
//! planner holds one while it evaluates candidates), reading it in place, then takes the newest.
//! At the end it writes one CSV line per snapshot seen: version, the capture time of the newest
//! frame in it, when fusion published it and when the probe received it (monotonic ns).
//!
//! Subscribes `snapshot`, `status`.

use clap::Parser;
use std::io::Write as _;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use terrain_config::Config;
use terrain_msgs::{Role, SnapshotHeader};
use terrain_node::bus::{Sub, subscriber};
use terrain_node::{CommonArgs, Flow, Node, Outcome, Process, monotonic_ns};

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
    /// Poll for snapshots without sleeping (a busy core): measures when a snapshot becomes
    /// visible, without the operating system's wake-up of a sleeping reader.
    #[arg(long)]
    pub spin: bool,
    /// CSV to write: version,capture_ns,published_ns,received_ns.
    #[arg(long)]
    pub out: PathBuf,
}

terrain_node::process_args!(ProbeArgs, "probe", run);

pub const PROBE_HEADER: &str = "version,capture_ns,published_ns,received_ns";

struct Probe {
    snapshots: Sub<[f64], SnapshotHeader>,
    hold: Duration,
    spin: bool,
    /// version, capture_ns, published_ns, received_ns of every snapshot seen.
    seen: Vec<[u64; 4]>,
    checksum: f64,
}

pub fn run(args: &ProbeArgs, config: &Config) -> anyhow::Result<Outcome> {
    if !(args.hold_ms.is_finite() && args.hold_ms >= 0.0) {
        anyhow::bail!("--hold-ms = {}: must be finite and >= 0", args.hold_ms);
    }
    let mut node = Node::open(Role::Probe, &args.common, config)?;
    let mut probe = Probe {
        snapshots: subscriber(&node.bus.snapshots()?, "snapshot")?,
        hold: Duration::from_secs_f64(args.hold_ms / 1000.0),
        spin: args.spin,
        seen: Vec::new(),
        checksum: 0.0,
    };
    let outcome = terrain_node::run(&mut node, &mut probe)?;
    let mut f = std::io::BufWriter::new(std::fs::File::create(&args.out)?);
    writeln!(f, "{PROBE_HEADER}")?;
    for r in &probe.seen {
        writeln!(f, "{},{},{},{}", r[0], r[1], r[2], r[3])?;
    }
    f.flush()?;
    tracing::debug!(
        "probe: {} snapshots seen (checksum {})",
        probe.seen.len(),
        probe.checksum
    );
    Ok(outcome)
}

impl Process for Probe {
    /// The probe leaves at DONE, whatever else is going on.
    fn may_exit(&mut self, node: &mut Node) -> bool {
        node.done().is_some()
    }

    fn step(&mut self, node: &mut Node) -> anyhow::Result<Flow> {
        let mut newest = None;
        while let Some(s) = self.snapshots.receive()? {
            let received = monotonic_ns();
            let h = *s.user_header();
            self.seen
                .push([h.version, h.capture_ns, h.published_ns, received]);
            newest = Some(s);
        }
        let Some(s) = newest else {
            return Ok(if self.spin { Flow::Again } else { Flow::Wait });
        };
        // Read the map in place while holding it, as an objective evaluation would.
        let t0 = Instant::now();
        let p = s.payload();
        let stride = (p.len() / 4096).max(1);
        self.checksum += p.iter().step_by(stride).sum::<f64>();
        while t0.elapsed() < self.hold {
            if !node.wait() {
                return Ok(Flow::Exit(Outcome::Interrupted));
            }
        }
        Ok(Flow::Again)
    }
}
