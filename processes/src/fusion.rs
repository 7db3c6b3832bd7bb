//! **fusion**: owns the map. Builds the GP prior, validates and fuses every measurement batch,
//! and after each one publishes a frame report (mean and variances, for the recorder) and a map
//! snapshot (mean and full covariance) written into loaned shared memory.
//!
//! Subscribes `measurements`, `status`; publishes `frames`, `snapshot`.

use crate::common::{CommonArgs, Outcome, exit_code, init_tracing};
use clap::Parser;
use iceoryx2::port::update_connections::UpdateConnections as _;
use std::ffi::OsString;
use std::process::ExitCode;
use std::time::Instant;
use terrain_config::Config;
use terrain_mapping::{GaussianMap, Par, prior_map};
use terrain_msgs::bus::{Bus, Pub, slice_publisher, subscriber};
use terrain_msgs::{CONTRACT_VERSION, FrameHeader, SnapshotHeader, decode_batch, status};

#[derive(Debug, Parser)]
#[command(
    name = "terrain-fusion",
    about = "Pipeline process: Kalman fusion of measurement batches; publishes map snapshots",
    long_about = "Subscribes `terrain-ipp/v1/measurements` and `terrain-ipp/v1/status`; publishes \
                  `terrain-ipp/v1/frames` (FrameHeader + mean and variances after each fused \
                  batch) and `terrain-ipp/v1/snapshot` (SnapshotHeader + mean then covariance, \
                  history 1, safe overflow: subscribers always see the newest map and can never \
                  block fusion). A batch that breaks the contract (version, count, block outside \
                  the map, NaN value, variance <= 0) is refused whole, logged with the field and \
                  value, and counted; the map is untouched by it. Ends on the executor's DONE \
                  once every queued batch is handled."
)]
pub struct FusionArgs {
    #[command(flatten)]
    pub common: CommonArgs,
}

pub fn main_from(args: impl IntoIterator<Item = OsString>) -> ExitCode {
    let args = FusionArgs::parse_from(args);
    init_tracing("fusion", &args.common.log_level);
    exit_code(
        "fusion",
        args.common.load_config().and_then(|c| run(&args, &c)),
    )
}

struct Snapshots {
    publisher: Pub<[f64], SnapshotHeader>,
    version: u64,
    prior_build_s: f64,
}

impl Snapshots {
    fn publish(&mut self, map: &mut GaussianMap, t_s: f64, rejected: u64) -> anyhow::Result<()> {
        let grid = map.grid;
        let n = grid.cells();
        let frames_fused = map.frames_fused;
        let (mean, cov) = map.mean_and_covariance();
        let mut sample = self.publisher.loan_slice_uninit(n + n * n)?;
        *sample.user_header_mut() = SnapshotHeader {
            contract: CONTRACT_VERSION,
            _reserved: 0,
            version: self.version,
            frames_fused,
            t_s,
            rows: grid.rows as u64,
            cols: grid.cols as u64,
            resolution_m: grid.resolution_m,
            origin_m: [grid.origin_x_m, grid.origin_y_m],
            rejected_batches: rejected,
            prior_build_s: self.prior_build_s,
        };
        sample
            .write_from_fn(|i| if i < n { mean[i] } else { cov[i - n] })
            .send()?;
        self.version += 1;
        Ok(())
    }
}

pub fn run(args: &FusionArgs, config: &Config) -> anyhow::Result<Outcome> {
    let common = &args.common;
    let bus = Bus::new(&common.domain, "fusion")?;
    let poll = common.poll(config);
    let t0 = Instant::now();
    let mut map = prior_map(config, Par::Seq)?;
    let prior_build_s = t0.elapsed().as_secs_f64();
    let grid = map.grid;
    let n = grid.cells();
    let batches = subscriber(&bus.measurements()?, "measurements")?;
    let status_sub = subscriber(&bus.status()?, "status")?;
    let frames = slice_publisher(&bus.frames()?, "frames", 2 * n, true)?;
    let mut snapshots = Snapshots {
        publisher: slice_publisher(&bus.snapshots()?, "snapshot", n + n * n, false)?,
        version: 0,
        prior_build_s,
    };
    let mut rejected: u64 = 0;
    snapshots.publish(&mut map, 0.0, rejected)?;
    tracing::info!(
        "fusion: prior of {n} cells built in {prior_build_s:.2} s, snapshot 0 published"
    );
    // DONE carries the number of captures; their batches may still be on the way via ingest.
    let mut done: Option<(u64, Instant)> = None;
    let mut last_t = 0.0;
    loop {
        while let Some(s) = status_sub.receive()? {
            if s.payload().kind == status::DONE {
                done = Some((s.payload().frames, Instant::now()));
            }
        }
        while let Some(sample) = batches.receive()? {
            let header = *sample.user_header();
            let batch = match decode_batch(&header, sample.payload(), &grid) {
                Ok(b) => b,
                Err(e) => {
                    rejected += 1;
                    tracing::error!("fusion: refused batch (frame {}): {e}", header.frame);
                    // Subscribers count refusals too, so waiting on frames never hangs.
                    snapshots.publish(&mut map, last_t, rejected)?;
                    continue;
                }
            };
            drop(sample);
            let tu = Instant::now();
            if let Err(e) = map.fuse(&batch) {
                rejected += 1;
                tracing::error!("fusion: refused batch (frame {}): {e}", header.frame);
                snapshots.publish(&mut map, last_t, rejected)?;
                continue;
            }
            last_t = header.t_s;
            let update_s = tu.elapsed().as_secs_f64();
            let variances = map.variances();
            let mut report = frames.loan_slice_uninit(2 * n)?;
            *report.user_header_mut() = FrameHeader {
                contract: CONTRACT_VERSION,
                _reserved: 0,
                frame: header.frame,
                t_s: header.t_s,
                pose: header.pose,
                update_s,
                cells: n as u64,
            };
            report
                .write_from_fn(|i| if i < n { map.mean[i] } else { variances[i - n] })
                .send()?;
            snapshots.publish(&mut map, header.t_s, rejected)?;
            tracing::debug!(
                "fusion: frame {} fused in {:.1} ms",
                header.frame,
                update_s * 1e3
            );
        }
        // Hands the newest snapshot (history 1) to subscribers that connected since.
        snapshots.publisher.update_connections()?;
        if let Some((frames, since)) = done {
            let handled = map.frames_fused + rejected;
            // A capture that ingest refused never becomes a batch: give up waiting after a while.
            let grace = std::time::Duration::from_secs_f64(config.pipeline.startup_timeout_s);
            if handled >= frames || since.elapsed() > grace {
                if handled < frames {
                    tracing::warn!("fusion: {handled} of {frames} batches arrived");
                }
                tracing::info!(
                    "fusion: {} frames fused, {rejected} batches refused",
                    map.frames_fused
                );
                return Ok(Outcome::Done);
            }
        }
        if !bus.wait(poll) {
            return Ok(Outcome::Interrupted);
        }
    }
}
