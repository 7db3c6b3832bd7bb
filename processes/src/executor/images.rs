//! The `images` executor: flies nothing, plays a folder of recorded images at their timestamps.
//! Row k of the folder's poses.csv is frame k: its image goes out on the `images` service and
//! its capture (the row's pose) on `capture`, so ingest in image mode measures it as the camera
//! driver of a live flight would have it measured. Mission time is the row's `t_s` less the
//! first row's; in realtime the row waits for it, in lockstep it goes at once (ingest's pace:
//! the image stream holds a few frames per reader).

use super::{Ended, Exec, unix_ns};
use std::path::PathBuf;
use terrain_config::Config;
use terrain_imaging::dataset::{self, ImagePose, POSES_FILE};
use terrain_msgs::{CONTRACT_VERSION, ImageHeader};
use terrain_node::bus::{Pub, slice_publisher};
use terrain_node::{Clock, monotonic_ns};

/// The folder being played, and the publisher of its images.
pub(super) struct ImageFeed {
    publisher: Pub<[u8], ImageHeader>,
    /// The camera's image size: an image of another size is not sent (ingest could not
    /// measure it, and it may not fit the service's samples).
    size: (u32, u32),
    rows: Vec<ImagePose>,
    files: Vec<PathBuf>,
    /// Mission time of each row.
    times: Vec<f64>,
}

impl ImageFeed {
    /// Reads the folder's poses.csv and checks that every image it names exists: a folder with
    /// a bad row is refused before anything is played, naming the file and the row.
    pub(super) fn open(config: &Config, exec: &Exec) -> anyhow::Result<Self> {
        let Some(dir) = &config.executor.images_dir else {
            anyhow::bail!("executor.images_dir: missing (the images executor plays a folder)");
        };
        let poses = dir.join(POSES_FILE);
        let rows = dataset::read_poses(&poses)?;
        let files = dataset::check_images(dir, &poses, &rows)?;
        let first = rows.first().and_then(|r| r.t_s).unwrap_or(0.0);
        let period = 1.0 / config.flight.camera_rate_hz;
        let times = rows
            .iter()
            .enumerate()
            .map(|(k, r)| r.t_s.map_or(k as f64 * period, |t| t - first))
            .collect();
        let factory = exec.node.bus.images()?;
        let max = exec.node.bus.sizing.max_len(terrain_msgs::Service::Images);
        let size = config
            .camera
            .as_ref()
            .and_then(|c| Some((c.width_px?, c.height_px?)))
            .unwrap_or((0, 0));
        Ok(Self {
            publisher: slice_publisher(&factory, "images", max, true)?,
            size,
            rows,
            files,
            times,
        })
    }

    pub(super) fn frames(&self) -> u64 {
        self.rows.len() as u64
    }

    /// Publishes the image of `frame`. One that cannot be decoded goes out as a header without
    /// pixels (0 bands), which ingest refuses, so the frame is measured as empty and nothing
    /// after it waits; the reason is logged with the file and the row.
    pub(super) fn send(&self, frame: u64) -> anyhow::Result<()> {
        let k = usize::try_from(frame).unwrap_or(usize::MAX);
        let (Some(row), Some(file), Some(&t_s)) =
            (self.rows.get(k), self.files.get(k), self.times.get(k))
        else {
            anyhow::bail!("frame {frame}: the folder has {} rows", self.rows.len());
        };
        let p = row.pose;
        let mut header = ImageHeader {
            contract: CONTRACT_VERSION,
            frame,
            t_s,
            pose: [
                p.x_m,
                p.y_m,
                p.altitude_m,
                p.yaw_deg,
                p.roll_deg,
                p.pitch_deg,
            ],
            capture_ns: monotonic_ns(),
            ..ImageHeader::default()
        };
        let raw = match dataset::decode_raw(file) {
            Ok(raw) if (raw.width, raw.height) == self.size => Some(raw),
            Ok(raw) => {
                tracing::error!(
                    "executor: frame {frame} (row {}): {} is {} x {} pixels, the camera's \
                     calibration {} x {}",
                    row.line,
                    file.display(),
                    raw.width,
                    raw.height,
                    self.size.0,
                    self.size.1
                );
                None
            }
            Err(e) => {
                tracing::error!("executor: frame {frame} (row {}): {e}", row.line);
                None
            }
        };
        let len = raw.as_ref().map_or(0, |r| r.bytes.len());
        let mut sample = self.publisher.loan_slice_uninit(len)?;
        if let Some(r) = &raw {
            header.width = r.width;
            header.height = r.height;
            header.bands = r.bands;
            header.bits = r.bits;
        }
        header.sent_ns = monotonic_ns();
        *sample.user_header_mut() = header;
        let bytes = raw.map(|r| r.bytes).unwrap_or_default();
        sample.write_from_fn(|i| bytes[i]).send()?;
        terrain_node::wake_peers();
        Ok(())
    }
}

/// Plays the folder from the frame the flight state says (0, or where a restarted executor
/// left off) to its end or the budget. Returns (mission time, frames).
pub(super) fn play(
    config: &Config,
    exec: &mut Exec,
    clock: Clock,
    speed: f64,
    restored: bool,
) -> anyhow::Result<Ended> {
    let budget = config.flight.budget_s;
    if !restored {
        exec.flight.origin_unix_ns = unix_ns();
    }
    let origin = exec.flight.origin_unix_ns;
    let now = move || unix_ns().saturating_sub(origin) as f64 * 1e-9 * speed;
    let Some(frames) = exec.images.as_ref().map(ImageFeed::frames) else {
        anyhow::bail!("the images executor has no folder open");
    };
    for frame in exec.flight.frame..frames {
        let Some((t, pose)) = exec.images.as_ref().and_then(|feed| {
            let k = usize::try_from(frame).ok()?;
            let p = feed.rows.get(k)?.pose;
            Some((*feed.times.get(k)?, [p.x_m, p.y_m, p.altitude_m]))
        }) else {
            break;
        };
        if t > budget {
            tracing::info!("executor: frame {frame} at t = {t:.1} s is past the budget: stopping");
            break;
        }
        loop {
            exec.service()?;
            if clock == Clock::Lockstep || now() >= t {
                break;
            }
            if !exec.node.wait() {
                return Ok(exec.interrupted());
            }
        }
        if let Some(feed) = &exec.images {
            feed.send(frame)?;
        }
        exec.capture(frame, 0, t, pose)?;
        exec.flight.frame = frame + 1;
        exec.flight.time = t;
        exec.flight.position = pose;
        exec.save()?;
    }
    Ok(Ended::budget(exec.flight.time, exec.flight.frame))
}
