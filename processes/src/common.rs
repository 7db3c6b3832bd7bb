//! What every process shares: the standard arguments, logging, config loading, the run loop's
//! exit code.

use clap::{Args, ValueEnum};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;
use terrain_config::Config;

/// The mission clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Clock {
    /// Simulated time, deterministic: the executor flies a plan, the planner plans only once
    /// every frame of it is fused. Same seed, same results as `terrain-ipp sim`.
    Lockstep,
    /// Wall clock times `--speed`: the next plan is planned while the current one flies, planning
    /// time is charged to the budget, a late plan means hovering.
    Realtime,
}

impl Clock {
    pub fn name(self) -> &'static str {
        match self {
            Clock::Lockstep => "lockstep",
            Clock::Realtime => "realtime",
        }
    }
}

/// Arguments every process takes; the launcher passes them all.
#[derive(Debug, Clone, Args)]
pub struct CommonArgs {
    /// Mission config (TOML); without it the built-in paper-sim defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// iceoryx2 domain: the prefix of every shared-memory file of this mission.
    #[arg(long)]
    pub domain: String,
    /// Trial seed (ground truth, camera noise, planner randomness).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long, value_enum, default_value = "lockstep")]
    pub clock: Clock,
    /// Realtime speed factor (mission seconds per wall second).
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// tracing filter (error, warn, info, debug, or a RUST_LOG-style directive).
    #[arg(long, default_value = "info")]
    pub log_level: String,
}

impl CommonArgs {
    pub fn load_config(&self) -> anyhow::Result<Config> {
        let config = match &self.config {
            Some(p) => Config::load(p)?,
            None => Config::paper_sim(),
        };
        if !(self.speed.is_finite() && self.speed > 0.0) {
            anyhow::bail!("--speed = {}: must be finite and > 0", self.speed);
        }
        Ok(config)
    }

    pub fn poll(&self, config: &Config) -> Duration {
        Duration::from_secs_f64(config.pipeline.poll_ms / 1000.0)
    }
}

/// Logs to stderr, each line tagged with the process name.
pub fn init_tracing(process: &str, level: &str) {
    let filter = tracing_subscriber::EnvFilter::try_new(level)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .without_time()
        .try_init();
    tracing::debug!(process, "logging started");
}

/// Runs a process body and turns its result into an exit code: 0 done, 1 failed (the error is
/// logged), 130 stopped by a signal before the mission ended.
pub fn exit_code(process: &str, result: anyhow::Result<Outcome>) -> ExitCode {
    match result {
        Ok(Outcome::Done) => ExitCode::SUCCESS,
        Ok(Outcome::Interrupted) => {
            tracing::warn!("{process}: stopped by a signal");
            ExitCode::from(130)
        }
        Err(e) => {
            tracing::error!("{process}: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// How a process loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The mission ended (status DONE) and everything was handled.
    Done,
    /// SIGINT or SIGTERM.
    Interrupted,
}

/// Waits for `cond`, polling every `poll`; Err on timeout, Ok(false) on a signal.
pub fn wait_until(
    bus: &terrain_msgs::bus::Bus,
    poll: Duration,
    timeout: Duration,
    what: &str,
    mut cond: impl FnMut() -> anyhow::Result<bool>,
) -> anyhow::Result<bool> {
    let t0 = std::time::Instant::now();
    loop {
        if cond()? {
            return Ok(true);
        }
        if t0.elapsed() > timeout {
            anyhow::bail!(
                "timed out after {:.0} s waiting for {what}",
                timeout.as_secs_f64()
            );
        }
        if !bus.wait(poll) {
            return Ok(false);
        }
    }
}
