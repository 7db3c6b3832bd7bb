//! **ingest**: turns each capture event into a measurement batch (the simulated camera over the
//! ground truth of the seed), in frame order, and publishes it; keeps every batch until fusion
//! acknowledges it, and resends the unacknowledged ones when fusion restarts.
//!
//! Supervised (`--state-dir`), every batch is appended to an outbox file with the camera's
//! noise-stream position before it is published: a restarted ingest resends what fusion may
//! lack and continues the noise stream exactly where it was.
//!
//! Subscribes `capture`, `ack`, `status`; publishes `measurements`, `status`.

use crate::common::{CommonArgs, Ending, Outcome, announce, exit_code, init_tracing};
use crate::durable::LogWriter;
use clap::Parser;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::ffi::OsString;
use std::process::ExitCode;
use std::time::{Duration, Instant};
use terrain_config::Config;
use terrain_mapping::{Grid, SensorModel};
use terrain_msgs::bus::{Bus, Pub, slice_publisher, stream_publisher, subscriber};
use terrain_msgs::{
    BatchHeader, CONTRACT_VERSION, CaptureEvent, MEASUREMENT_F64S, WireMeasurement, ack,
    check_contract, measurement_f64s, measurement_from_f64s, monotonic_ns, role, status,
};
use terrain_sim::camera::Camera;
use terrain_sim::ground_truth::GroundTruth;

#[derive(Debug, Parser)]
#[command(
    name = "terrain-ingest",
    about = "Pipeline process: capture events -> measurement batches (simulated camera)",
    long_about = "Subscribes `terrain-ipp/v2/capture`, `terrain-ipp/v2/ack` and \
                  `terrain-ipp/v2/status`; publishes `terrain-ipp/v2/measurements` \
                  (BatchHeader + [WireMeasurement]). Each capture is imaged by the simulated \
                  camera over the seed's ground truth (camera noise stream of the seed, drawn in \
                  frame order). Batches are kept until fusion acknowledges them and resent when \
                  fusion restarts; with --state-dir they survive a crash of ingest itself. Ends \
                  on the executor's DONE once every batch is acknowledged."
)]
pub struct IngestArgs {
    #[command(flatten)]
    pub common: CommonArgs,
}

pub fn main_from(args: impl IntoIterator<Item = OsString>) -> ExitCode {
    let args = IngestArgs::parse_from(args);
    init_tracing("ingest", &args.common.log_level);
    exit_code(
        "ingest",
        args.common.load_config().and_then(|c| run(&args, &c)),
    )
}

pub const OUTBOX_KIND: &[u8; 4] = b"IOBX";
pub const OUTBOX_FILE: &str = "outbox.bin";
/// Captures held while waiting for an earlier one; more are refused.
const MAX_PENDING: usize = 65_536;

/// A published batch, as kept in the outbox.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OutboxRecord {
    pub frame: u64,
    pub plan: u64,
    pub t_s: f64,
    pub pose: [f64; 3],
    pub capture_ns: u64,
    /// The camera's noise-stream position after this frame.
    pub rng_after: u128,
    pub measurements: Vec<[f64; MEASUREMENT_F64S]>,
}

/// Counters of one ingest run.
#[derive(Debug, Default, Clone, Copy)]
pub struct IngestStats {
    pub batches: u64,
    pub resent: u64,
    pub rejected_captures: u64,
}

fn publish(
    publisher: &Pub<[WireMeasurement], BatchHeader>,
    r: &OutboxRecord,
) -> anyhow::Result<()> {
    let mut sample = publisher.loan_slice_uninit(r.measurements.len())?;
    *sample.user_header_mut() = BatchHeader {
        contract: CONTRACT_VERSION,
        _reserved: 0,
        frame: r.frame,
        plan: r.plan,
        t_s: r.t_s,
        pose: r.pose,
        count: r.measurements.len() as u64,
        capture_ns: r.capture_ns,
        sent_ns: monotonic_ns(),
    };
    sample
        .write_from_fn(|i| WireMeasurement::from(&measurement_from_f64s(&r.measurements[i])))
        .send()?;
    Ok(())
}

fn capture_ok(c: &CaptureEvent) -> Result<(), String> {
    check_contract("capture event", c.contract).map_err(|e| e.to_string())?;
    if !c.pose.iter().chain([&c.t_s]).all(|v| v.is_finite()) {
        return Err(format!(
            "frame {}: pose = {:?}, t_s = {}: not finite",
            c.frame, c.pose, c.t_s
        ));
    }
    Ok(())
}

pub fn run(args: &IngestArgs, config: &Config) -> anyhow::Result<Outcome> {
    let common = &args.common;
    let bus = Bus::new(&common.domain, "ingest")?;
    let poll = common.poll(config);
    let grid = Grid::from_config(&config.grid);
    let truth = GroundTruth::from_config(config, common.seed)?;
    let mut camera = Camera::new(
        SensorModel::from_config(&config.sensor),
        config.sensor.noise_model,
        common.seed,
    );
    let state = common.role_state("ingest")?;
    // Published batches fusion has not acknowledged yet, by frame.
    let mut unacked: BTreeMap<u64, OutboxRecord> = BTreeMap::new();
    let mut next_capture: u64 = 0;
    let mut outbox = match &state {
        Some(dir) => {
            let (w, contents) = LogWriter::open::<OutboxRecord>(
                &dir.join(OUTBOX_FILE),
                OUTBOX_KIND,
                config.pipeline.fsync,
            )?;
            if let Some(last) = contents.records.last() {
                next_capture = last.frame + 1;
                camera.set_rng_position(last.rng_after);
                tracing::info!(
                    "ingest: restored {} batches from the outbox; next capture {next_capture}",
                    contents.records.len()
                );
            }
            // Unknown which of them fusion has: kept until its state says.
            unacked.extend(contents.records.into_iter().map(|r| (r.frame, r)));
            Some(w)
        }
        None => None,
    };
    let captures = subscriber(&bus.captures()?, "capture")?;
    let acks = subscriber(&bus.acks()?, "ack")?;
    let status_sub = subscriber(&bus.status()?, "status")?;
    // A capture can never yield more blocks than the map has cells.
    let batches = slice_publisher(&bus.measurements()?, "measurements", grid.cells(), true)?;
    let status_pub = stream_publisher(&bus.status()?, "status")?;
    announce(&status_pub, role::INGEST, next_capture, common.incarnation)?;
    let mut stats = IngestStats::default();
    let mut pending: BTreeMap<u64, CaptureEvent> = BTreeMap::new();
    let mut ending = Ending::new(state.is_some(), config);
    let mut done: Option<(u64, Instant)> = None;
    loop {
        while let Some(s) = status_sub.receive()? {
            let s = *s.payload();
            ending.observe(s.kind);
            if s.kind == status::DONE {
                done = Some((s.frames, Instant::now()));
            }
        }
        while let Some(a) = acks.receive()? {
            let a = *a.payload();
            if check_contract("ack", a.contract).is_err() {
                continue;
            }
            // Everything below `next_frame` is durably handled by fusion.
            unacked = unacked.split_off(&a.next_frame);
            if a.kind == ack::STATE {
                for r in unacked.values() {
                    publish(&batches, r)?;
                    stats.resent += 1;
                }
                if !unacked.is_empty() {
                    tracing::info!(
                        "ingest: fusion (epoch {}) resumes at frame {}: resent {} batches",
                        a.epoch,
                        a.next_frame,
                        unacked.len()
                    );
                }
            } else {
                unacked.remove(&a.frame);
            }
        }
        while let Some(c) = captures.receive()? {
            let c = *c.payload();
            if let Err(e) = capture_ok(&c) {
                tracing::error!("rejected capture: {e}");
                stats.rejected_captures += 1;
                continue;
            }
            if c.frame < next_capture {
                continue; // a resend of a capture already imaged
            }
            if pending.len() >= MAX_PENDING && !pending.contains_key(&c.frame) {
                tracing::error!(
                    "rejected capture: frame {}: {MAX_PENDING} captures already wait for frame {next_capture}",
                    c.frame
                );
                stats.rejected_captures += 1;
                continue;
            }
            pending.insert(c.frame, c);
        }
        // Frame order keeps the camera's noise stream, and so the whole mission, deterministic.
        while let Some(c) = pending.remove(&next_capture) {
            let batch = camera.capture(&grid, &truth.values, c.pose[0], c.pose[1], c.pose[2]);
            let record = OutboxRecord {
                frame: c.frame,
                plan: c.plan,
                t_s: c.t_s,
                pose: c.pose,
                capture_ns: c.capture_ns,
                rng_after: camera.rng_position(),
                measurements: batch.iter().map(measurement_f64s).collect(),
            };
            if let Some(w) = &mut outbox {
                w.append(&record)?;
            }
            publish(&batches, &record)?;
            unacked.insert(record.frame, record);
            stats.batches += 1;
            next_capture += 1;
        }
        let grace = Duration::from_secs_f64(config.pipeline.startup_timeout_s);
        let own_part_done = done.is_some_and(|(frames, since)| {
            (next_capture >= frames && unacked.is_empty()) || since.elapsed() > grace
        });
        if ending.may_exit(own_part_done) {
            tracing::info!(
                "ingest: {} batches published, {} resent, {} captures rejected",
                stats.batches,
                stats.resent,
                stats.rejected_captures
            );
            return Ok(Outcome::Done);
        }
        if !bus.wait(poll) {
            return Ok(Outcome::Interrupted);
        }
    }
}
