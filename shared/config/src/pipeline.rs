//! `[pipeline]`: the multi-process mission's timing, supervision and process commands.

use serde::{Deserialize, Serialize};

use crate::ConfigError;
use crate::check::{positive, positive_count};

/// Process roles of the pipeline, the keys of `pipeline.commands`.
pub const PROCESS_ROLES: &[&str] = &["ingest", "fusion", "planner", "executor", "recorder"];

/// The pipeline's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    /// The longest a waiting process sleeps before it polls its services again, milliseconds.
    /// A process that publishes wakes its peers at once (the `wake` event), so this only bounds
    /// the wait for a peer that never wakes anyone; idle processes sleep this long.
    #[serde(default = "default_poll_ms")]
    pub poll_ms: f64,
    /// How long the launcher and the executor wait for every process to come up, seconds.
    #[serde(default = "default_startup_timeout_s")]
    pub startup_timeout_s: f64,
    /// Replacement command lines by role (`planner = ["my-planner", "--fast"]`); the launcher
    /// appends the standard arguments (`--config`, `--domain`, `--seed`, ...). Absent roles run
    /// the built-in process.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub commands: std::collections::BTreeMap<String, Vec<String>>,
    /// What the launcher does when a process dies: restart it (with back-off) or abort.
    #[serde(default)]
    pub on_crash: CrashPolicy,
    /// Restarts allowed per process and mission before the launcher gives up.
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    /// Back-off before the first restart of a process, ms; doubles with every further one.
    #[serde(default = "default_restart_backoff_ms")]
    pub restart_backoff_ms: f64,
    /// Fusion writes a checkpoint of mean and covariance every this many fused frames (and at
    /// the end); between checkpoints its journal holds every accepted batch.
    #[serde(default = "default_checkpoint_every")]
    pub checkpoint_every: u64,
    /// fsync every durable record before it is acknowledged and every checkpoint before it
    /// replaces the last: survives power loss, not only a process crash (which the page cache
    /// already survives). Off by default: an fsync waits for the file system's journal, which
    /// carries every other process's dirty data too (seconds under a parallel build here).
    #[serde(default)]
    pub fsync: bool,
    /// How long fusion holds later frames while waiting for a missing one before it skips it.
    #[serde(default = "default_gap_timeout_s")]
    pub gap_timeout_s: f64,
    /// How long a supervised process stays after the mission's end for a restarted recorder to
    /// catch up, unless the recorder reports FINISHED first.
    #[serde(default = "default_linger_s")]
    pub linger_s: f64,
    /// Where the launcher keeps each mission's state folder (`<root>/<domain>`, mode 0700).
    /// Unset: `$XDG_RUNTIME_DIR/terrain-ipp`, else `/run/terrain-ipp` when running as root, else
    /// a per-user folder in the temporary directory (see docs/ARCHITECTURE.md).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state_root: Option<std::path::PathBuf>,
    /// Ports every service has beyond its own readers in the contract: room for a watcher, or
    /// for a restarted process while its dead predecessor is being cleaned up. Each spare port
    /// reserves shared memory (docs/PERFORMANCE.md gives the formula).
    #[serde(default = "default_spare_ports")]
    pub spare_ports: usize,
    /// Samples each reader of the streams of large samples, frame reports and plans, may have
    /// waiting (the other streams hold 256). A full buffer makes the publisher wait (it retries
    /// until delivered), it never loses a sample; the default holds every frame of a paper or
    /// quick mission.
    #[serde(default = "default_stream_buffer")]
    pub stream_buffer: usize,
    /// A viewer process's command line (`python/viewer.py` streams to Rerun); the launcher
    /// appends `--domain`, `--config` and `--out`, starts it before the executor and moves its
    /// `recording.rrd` into the run directory. Empty: no viewer. It is not supervised: its
    /// death is logged, never fatal.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub viewer: Vec<String>,
}

/// The launcher's answer to a dead process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CrashPolicy {
    /// Restart it with back-off; the process restores its state from its state directory.
    #[default]
    Restart,
    /// Stop the mission, naming the process.
    Abort,
}

/// Most spare ports per service.
pub const MAX_SPARE_PORTS: usize = 64;
/// Largest stream buffer per reader.
pub const MAX_STREAM_BUFFER: usize = 4096;

fn default_spare_ports() -> usize {
    2
}

fn default_stream_buffer() -> usize {
    32
}

fn default_max_restarts() -> u32 {
    5
}

fn default_restart_backoff_ms() -> f64 {
    100.0
}

fn default_checkpoint_every() -> u64 {
    20
}

fn default_gap_timeout_s() -> f64 {
    10.0
}

fn default_linger_s() -> f64 {
    30.0
}

fn default_poll_ms() -> f64 {
    20.0
}

fn default_startup_timeout_s() -> f64 {
    60.0
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            poll_ms: default_poll_ms(),
            startup_timeout_s: default_startup_timeout_s(),
            commands: Default::default(),
            viewer: Vec::new(),
            on_crash: CrashPolicy::default(),
            max_restarts: default_max_restarts(),
            restart_backoff_ms: default_restart_backoff_ms(),
            checkpoint_every: default_checkpoint_every(),
            fsync: false,
            gap_timeout_s: default_gap_timeout_s(),
            linger_s: default_linger_s(),
            state_root: None,
            spare_ports: default_spare_ports(),
            stream_buffer: default_stream_buffer(),
        }
    }
}

impl PipelineConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(self.poll_ms > 0.0 && self.poll_ms <= 1000.0) {
            return Err(ConfigError::invalid(
                "pipeline.poll_ms",
                self.poll_ms,
                "must be in (0, 1000] milliseconds",
            ));
        }
        positive("pipeline.startup_timeout_s", self.startup_timeout_s)?;
        if !(self.restart_backoff_ms.is_finite()
            && (0.0..=60_000.0).contains(&self.restart_backoff_ms))
        {
            return Err(ConfigError::invalid(
                "pipeline.restart_backoff_ms",
                self.restart_backoff_ms,
                "must be in [0, 60000] milliseconds",
            ));
        }
        positive_count("pipeline.checkpoint_every", self.checkpoint_every as usize)?;
        positive("pipeline.gap_timeout_s", self.gap_timeout_s)?;
        positive("pipeline.linger_s", self.linger_s)?;
        if let Some(root) = &self.state_root
            && !root.is_absolute()
        {
            return Err(ConfigError::invalid(
                "pipeline.state_root",
                root.display(),
                "must be an absolute path (every process of a mission resolves it alike)",
            ));
        }
        if self.spare_ports > MAX_SPARE_PORTS {
            return Err(ConfigError::invalid(
                "pipeline.spare_ports",
                self.spare_ports,
                format!("must be at most {MAX_SPARE_PORTS}"),
            ));
        }
        if !(1..=MAX_STREAM_BUFFER).contains(&self.stream_buffer) {
            return Err(ConfigError::invalid(
                "pipeline.stream_buffer",
                self.stream_buffer,
                format!("must be in [1, {MAX_STREAM_BUFFER}] samples"),
            ));
        }
        for (role, cmd) in &self.commands {
            if !PROCESS_ROLES.contains(&role.as_str()) {
                return Err(ConfigError::invalid(
                    &format!("pipeline.commands.{role}"),
                    format!("{cmd:?}"),
                    "unknown process; expected one of ingest, fusion, planner, executor, recorder",
                ));
            }
            if cmd.first().is_none_or(|c| c.trim().is_empty()) {
                return Err(ConfigError::invalid(
                    &format!("pipeline.commands.{role}"),
                    format!("{cmd:?}"),
                    "must name a program",
                ));
            }
        }
        if self.viewer.first().is_some_and(|c| c.trim().is_empty()) {
            return Err(ConfigError::invalid(
                "pipeline.viewer",
                format!("{:?}", self.viewer),
                "must name a program (or be left out for no viewer)",
            ));
        }
        Ok(())
    }
}
