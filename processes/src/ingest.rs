//! **ingest**: turns each capture event into a measurement batch (the simulated camera over the
//! ground truth of the seed) and publishes it.
//!
//! Subscribes `capture`, `status`; publishes `measurements` (header [`BatchHeader`], one
//! [`WireMeasurement`] per block).

use crate::common::{CommonArgs, Outcome, exit_code, init_tracing};
use clap::Parser;
use std::ffi::OsString;
use std::process::ExitCode;
use terrain_config::Config;
use terrain_mapping::{Grid, SensorModel};
use terrain_msgs::bus::{Bus, slice_publisher, subscriber};
use terrain_msgs::{BatchHeader, CONTRACT_VERSION, WireMeasurement, check_contract, status};
use terrain_sim::camera::Camera;
use terrain_sim::ground_truth::GroundTruth;

#[derive(Debug, Parser)]
#[command(
    name = "terrain-ingest",
    about = "Pipeline process: capture events -> measurement batches (simulated camera)",
    long_about = "Subscribes `terrain-ipp/v1/capture` and `terrain-ipp/v1/status`; publishes \
                  `terrain-ipp/v1/measurements` (BatchHeader + [WireMeasurement]). Each capture \
                  is imaged by the simulated camera over the seed's ground truth (camera noise \
                  stream of the seed, drawn in frame order). Ends on the executor's DONE."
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

/// Counters of one ingest run.
#[derive(Debug, Default, Clone, Copy)]
pub struct IngestStats {
    pub batches: u64,
    pub rejected_captures: u64,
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
    let captures = subscriber(&bus.captures()?, "capture")?;
    let status_sub = subscriber(&bus.status()?, "status")?;
    // A capture can never yield more blocks than the map has cells.
    let batches = slice_publisher(&bus.measurements()?, "measurements", grid.cells(), true)?;
    let mut stats = IngestStats::default();
    let mut done: Option<(u64, std::time::Instant)> = None;
    loop {
        while let Some(s) = status_sub.receive()? {
            if s.payload().kind == status::DONE {
                done = Some((s.payload().frames, std::time::Instant::now()));
            }
        }
        while let Some(c) = captures.receive()? {
            let c = *c.payload();
            if let Err(e) = check_contract("capture event", c.contract) {
                tracing::error!("rejected capture: {e}");
                stats.rejected_captures += 1;
                continue;
            }
            if !c.pose.iter().chain([&c.t_s]).all(|v| v.is_finite()) {
                tracing::error!(
                    "rejected capture: frame {}: pose = {:?}, t_s = {}: not finite",
                    c.frame,
                    c.pose,
                    c.t_s
                );
                stats.rejected_captures += 1;
                continue;
            }
            let batch = camera.capture(&grid, &truth.values, c.pose[0], c.pose[1], c.pose[2]);
            let mut sample = batches.loan_slice_uninit(batch.len())?;
            *sample.user_header_mut() = BatchHeader {
                contract: CONTRACT_VERSION,
                _reserved: 0,
                frame: c.frame,
                t_s: c.t_s,
                pose: c.pose,
                count: batch.len() as u64,
            };
            sample
                .write_from_fn(|i| WireMeasurement::from(&batch[i]))
                .send()?;
            stats.batches += 1;
        }
        let grace = std::time::Duration::from_secs_f64(config.pipeline.startup_timeout_s);
        if let Some((frames, since)) = done
            && (stats.batches + stats.rejected_captures >= frames || since.elapsed() > grace)
        {
            tracing::info!(
                "ingest: {} batches published, {} captures rejected",
                stats.batches,
                stats.rejected_captures
            );
            return Ok(Outcome::Done);
        }
        if !bus.wait(poll) {
            return Ok(Outcome::Interrupted);
        }
    }
}
