//! **ingest**: turns each capture event into a measurement batch (the simulated camera over the
//! ground truth of the seed), in frame order, and publishes it; keeps every batch until fusion
//! acknowledges it, and resends the unacknowledged ones when fusion restarts.
//!
//! Supervised (`--state-dir`), every batch is appended to an outbox file with the camera's
//! noise-stream position before it is published: a restarted ingest resends what fusion may
//! lack and continues the noise stream exactly where it was.
//!
//! Subscribes `capture`, `ack`, `status`; publishes `measurements`, `status`.

use crate::convert::wire;
use crate::durable::LogWriter;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::ffi::OsString;
use std::process::ExitCode;
use std::time::Duration;
use terrain_config::Config;
use terrain_imaging::index::Bands;
use terrain_imaging::{CameraPose, Measurer};
use terrain_mapping::Measurement;
use terrain_mapping::{Grid, SensorModel};
use terrain_msgs::{
    AckEvent, BatchHeader, CONTRACT_VERSION, CaptureEvent, ImageHeader, MEASUREMENT_F64S, Role,
    WireMeasurement, ack, check_contract, decode_image, measurement_f64s, measurement_from_f64s,
};
use terrain_node::bus::{Pub, Sub, slice_publisher, subscriber};
use terrain_node::{CommonArgs, Flow, Node, Outcome, Process, monotonic_ns};
use terrain_sim::camera::Camera;
use terrain_sim::ground_truth::GroundTruth;

const ABOUT: &str =
    "Pipeline process: capture events -> measurement batches (simulated camera, or images)";
const LONG_ABOUT: &str = "Subscribes `capture`, `ack` and \
                  `status`; publishes `measurements` \
                  (BatchHeader + [WireMeasurement]). Each capture is imaged by the simulated \
                  camera over the seed's ground truth (camera noise stream of the seed, drawn in \
                  frame order); with camera.source = \"images\" it measures the frame's image \
                  from the `images` service through the configured camera instead. Batches are kept until fusion acknowledges them and resent when \
                  fusion restarts; with --state-dir they survive a crash of ingest itself. Ends \
                  on the executor's DONE once every batch is acknowledged.";

pub fn main_from(args: impl IntoIterator<Item = OsString>) -> ExitCode {
    terrain_node::main_common("terrain-ingest", ABOUT, LONG_ABOUT, args, run)
}

pub const OUTBOX_KIND: &[u8; 4] = b"IOBX";
pub const OUTBOX_FILE: &str = "outbox.bin";
/// Captures held while waiting for an earlier one; more are refused.
const MAX_PENDING: usize = 65_536;
/// Frames ahead of the next capture whose images are kept; an image further ahead is refused.
const IMAGE_WINDOW: u64 = 64;
/// Bytes of images kept while waiting for their captures; more are refused (the next capture's
/// own image is always kept).
const MAX_WAITING_IMAGE_BYTES: usize = 512 << 20;
/// Captures after frame k that may arrive before frame k's image: then it is taken as lost and
/// frame k measured as empty, so one dropped image cannot stall every later frame.
const IMAGE_LAG: u64 = 8;

/// An image as received: its header and raw pixels (decoded to samples when measured), or why
/// it was refused.
type Received = Result<(ImageHeader, Vec<u8>), String>;

/// Image mode (`camera.source = "images"`): the images of the `images` service, measured
/// through the configured camera.
struct ImageInput {
    images: Sub<[u8], ImageHeader>,
    measurer: Measurer,
    /// Received images by frame.
    waiting: BTreeMap<u64, Received>,
    waiting_bytes: usize,
    refused: u64,
}

impl ImageInput {
    fn take(&mut self, next_capture: u64) -> anyhow::Result<()> {
        while let Some(s) = self.images.receive()? {
            let h = *s.user_header();
            if h.frame < next_capture || matches!(self.waiting.get(&h.frame), Some(Ok(_))) {
                continue; // a resend of an image already measured or held
            }
            if h.frame >= next_capture.saturating_add(IMAGE_WINDOW) {
                tracing::error!(
                    "ingest: refused the image of frame {}: more than {IMAGE_WINDOW} frames ahead of the next capture ({next_capture})",
                    h.frame
                );
                self.refused += 1;
                continue;
            }
            let len = s.payload().len();
            if h.frame != next_capture && self.waiting_bytes + len > MAX_WAITING_IMAGE_BYTES {
                tracing::error!(
                    "ingest: refused the image of frame {}: {} MB of images already wait for their captures",
                    h.frame,
                    self.waiting_bytes >> 20
                );
                self.refused += 1;
                continue;
            }
            let received = match decode_image(&h, s.payload()) {
                Ok(bytes) => {
                    self.waiting_bytes += bytes.len();
                    Ok((h, bytes.to_vec()))
                }
                Err(e) => Err(e.to_string()),
            };
            self.waiting.insert(h.frame, received);
        }
        Ok(())
    }

    /// The measurements of `frame`'s image; None while it may still come. A refused or
    /// unmeasurable image, or one that never came while `later` captures did, gives an empty
    /// batch, logged with the reason, so later frames go on.
    fn measure(&mut self, frame: u64, later: u64) -> Option<Vec<Measurement>> {
        let result = match self.waiting.remove(&frame) {
            Some(Ok((h, bytes))) => {
                self.waiting_bytes -= bytes.len();
                let angle = |v: f64| if v.is_nan() { 0.0 } else { v };
                let pose = CameraPose {
                    x_m: h.pose[0],
                    y_m: h.pose[1],
                    altitude_m: h.pose[2],
                    yaw_deg: angle(h.pose[3]),
                    roll_deg: angle(h.pose[4]),
                    pitch_deg: angle(h.pose[5]),
                };
                let (w, hh, b) = (h.width as usize, h.height as usize, h.bands as usize);
                match Bands::from_raw(w, hh, b, h.bits, &bytes) {
                    Some(bands) => self
                        .measurer
                        .measure(&bands, &pose)
                        .map(|(batch, _)| batch)
                        .map_err(|e| e.to_string()),
                    None => Err(format!(
                        "{} bytes do not make {w} x {hh} x {b} samples of {} bits",
                        bytes.len(),
                        h.bits
                    )),
                }
            }
            Some(Err(reason)) => Err(reason),
            None if later >= IMAGE_LAG => Err(format!(
                "no image came while {later} later captures did; taken as lost"
            )),
            None => return None,
        };
        Some(result.unwrap_or_else(|reason| {
            tracing::error!("ingest: refused the image of frame {frame}: {reason}");
            self.refused += 1;
            Vec::new()
        }))
    }
}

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
        .write_from_fn(|i| measurement_from_f64s(&r.measurements[i]))
        .send()?;
    terrain_node::wake_peers();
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

struct Ingest {
    grid: Grid,
    truth: GroundTruth,
    camera: Camera,
    /// Published batches fusion has not acknowledged yet, by frame.
    unacked: BTreeMap<u64, OutboxRecord>,
    /// Captures that wait for an earlier one.
    pending: BTreeMap<u64, CaptureEvent>,
    next_capture: u64,
    outbox: Option<LogWriter>,
    /// The newest batch in the outbox: a restart resumes after it (camera noise included).
    newest: Option<OutboxRecord>,
    /// Acknowledged batches the outbox may hold before it is compacted.
    compact_after: u64,
    captures: Sub<CaptureEvent>,
    acks: Sub<AckEvent>,
    batches: Pub<[WireMeasurement], BatchHeader>,
    grace: Duration,
    stats: IngestStats,
    /// Image mode: None measures with the simulated camera.
    images: Option<ImageInput>,
}

pub fn run(common: &CommonArgs, config: &Config) -> anyhow::Result<Outcome> {
    let mut node = Node::open(Role::Ingest, common, config)?;
    let grid = Grid::from_config(&config.grid);
    let camera = Camera::new(
        SensorModel::from_config(&config.sensor),
        config.sensor.noise_model,
        common.seed,
    );
    let mut ingest = Ingest {
        grid,
        truth: GroundTruth::from_config(config, common.seed)?,
        camera,
        unacked: BTreeMap::new(),
        pending: BTreeMap::new(),
        next_capture: 0,
        outbox: None,
        newest: None,
        compact_after: config.pipeline.checkpoint_every,
        captures: subscriber(&node.bus.captures()?, "capture")?,
        acks: subscriber(&node.bus.acks()?, "ack")?,
        // The most blocks a capture can yield (the bus sizing's).
        batches: slice_publisher(
            &node.bus.measurements()?,
            "measurements",
            node.bus.sizing.max_len(terrain_msgs::Service::Measurements),
            true,
        )?,
        grace: Duration::from_secs_f64(config.pipeline.startup_timeout_s),
        stats: IngestStats::default(),
        images: None,
    };
    if let Some(c) = &config.camera
        && c.source == terrain_config::CameraSource::Images
    {
        let Some(measurer) = Measurer::from_config(config) else {
            anyhow::bail!("camera: the image source needs the camera's intrinsics");
        };
        ingest.images = Some(ImageInput {
            images: subscriber(&node.bus.images()?, "images")?,
            measurer,
            waiting: BTreeMap::new(),
            waiting_bytes: 0,
            refused: 0,
        });
    }
    if let Some(dir) = &node.state {
        ingest.restore(&dir.join(OUTBOX_FILE), config.pipeline.fsync)?;
    }
    node.announce(ingest.next_capture)?;
    let outcome = terrain_node::run(&mut node, &mut ingest)?;
    if outcome == Outcome::Done {
        let s = ingest.stats;
        tracing::info!(
            "ingest: {} batches published, {} resent, {} captures rejected{}",
            s.batches,
            s.resent,
            s.rejected_captures,
            ingest
                .images
                .as_ref()
                .map_or(String::new(), |i| format!(", {} images refused", i.refused))
        );
    }
    Ok(outcome)
}

impl Ingest {
    fn restore(&mut self, path: &std::path::Path, fsync: bool) -> anyhow::Result<()> {
        let (w, contents) = LogWriter::open::<OutboxRecord>(path, OUTBOX_KIND, fsync)?;
        if let Some(last) = contents.records.last() {
            self.next_capture = last.frame + 1;
            self.camera.set_rng_position(last.rng_after);
            tracing::info!(
                "ingest: restored {} batches from the outbox; next capture {}",
                contents.records.len(),
                self.next_capture
            );
        }
        self.newest = contents.records.last().cloned();
        // Unknown which of them fusion has: kept until its state says.
        self.unacked
            .extend(contents.records.into_iter().map(|r| (r.frame, r)));
        self.outbox = Some(w);
        Ok(())
    }

    fn take_acks(&mut self) -> anyhow::Result<()> {
        while let Some(a) = self.acks.receive()? {
            let a = *a.payload();
            if check_contract("ack", a.contract).is_err() {
                continue;
            }
            // Everything below `next_frame` is durably handled by fusion.
            self.unacked = self.unacked.split_off(&a.next_frame);
            if a.kind == ack::STATE {
                for r in self.unacked.values() {
                    publish(&self.batches, r)?;
                    self.stats.resent += 1;
                }
                if !self.unacked.is_empty() {
                    tracing::info!(
                        "ingest: fusion (epoch {}) resumes at frame {}: resent {} batches",
                        a.epoch,
                        a.next_frame,
                        self.unacked.len()
                    );
                }
            } else {
                self.unacked.remove(&a.frame);
            }
        }
        self.compact_outbox()
    }

    /// Rewrites the outbox to the batches fusion has not acknowledged, and the newest one
    /// (where a restart resumes), once enough acknowledged ones have piled up: the outbox
    /// stays a few batches long however long the mission.
    fn compact_outbox(&mut self) -> anyhow::Result<()> {
        let Some(w) = &mut self.outbox else {
            return Ok(());
        };
        let live = self.unacked.len() as u64 + 1;
        if w.records < live + self.compact_after {
            return Ok(());
        }
        let mut kept: Vec<&OutboxRecord> = self.unacked.values().collect();
        if let Some(n) = &self.newest
            && kept.last().is_none_or(|k| k.frame < n.frame)
        {
            kept.push(n);
        }
        w.compact(&kept)?;
        Ok(())
    }

    fn take_captures(&mut self) -> anyhow::Result<()> {
        while let Some(c) = self.captures.receive()? {
            let c = *c.payload();
            if let Err(e) = capture_ok(&c) {
                tracing::error!("rejected capture: {e}");
                self.stats.rejected_captures += 1;
                continue;
            }
            if c.frame < self.next_capture {
                continue; // a resend of a capture already imaged
            }
            if self.pending.len() >= MAX_PENDING && !self.pending.contains_key(&c.frame) {
                tracing::error!(
                    "rejected capture: frame {}: {MAX_PENDING} captures already wait for frame {}",
                    c.frame,
                    self.next_capture
                );
                self.stats.rejected_captures += 1;
                continue;
            }
            self.pending.insert(c.frame, c);
        }
        Ok(())
    }
}

impl Process for Ingest {
    fn step(&mut self, _node: &mut Node) -> anyhow::Result<Flow> {
        self.take_acks()?;
        self.take_captures()?;
        if let Some(input) = &mut self.images {
            input.take(self.next_capture)?;
        }
        // Frame order keeps the camera's noise stream, and so the whole mission, deterministic.
        while let Some(c) = self.pending.get(&self.next_capture).copied() {
            let batch = match &mut self.images {
                Some(input) => {
                    match input.measure(c.frame, self.pending.range(c.frame + 1..).count() as u64) {
                        Some(batch) => batch,
                        None => break, // its image has not arrived yet
                    }
                }
                None => self.camera.capture(
                    &self.grid,
                    &self.truth.values,
                    c.pose[0],
                    c.pose[1],
                    c.pose[2],
                ),
            };
            self.pending.remove(&c.frame);
            let record = OutboxRecord {
                frame: c.frame,
                plan: c.plan,
                t_s: c.t_s,
                pose: c.pose,
                capture_ns: c.capture_ns,
                rng_after: self.camera.rng_position(),
                measurements: batch.iter().map(|m| measurement_f64s(&wire(m))).collect(),
            };
            if let Some(w) = &mut self.outbox {
                w.append(&record)?;
                self.newest = Some(record.clone());
            }
            publish(&self.batches, &record)?;
            self.unacked.insert(record.frame, record);
            self.stats.batches += 1;
            self.next_capture += 1;
        }
        Ok(Flow::Wait)
    }

    fn own_part_done(&self, node: &Node) -> bool {
        node.done().is_some_and(|d| {
            (self.next_capture >= d.frames && self.unacked.is_empty())
                || d.since.elapsed() > self.grace
        })
    }
}
