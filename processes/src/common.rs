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
    /// Directory for what the process keeps across a crash (journal, checkpoints, outbox, plan
    /// log, flight state), one subfolder per role; the launcher passes one. Without it nothing
    /// survives a crash, and the process exits as soon as its part of the mission is over.
    #[arg(long)]
    pub state_dir: Option<PathBuf>,
    /// How many times this role was started before in this mission (0 first).
    #[arg(long, default_value_t = 0)]
    pub incarnation: u64,
}

impl CommonArgs {
    pub fn load_config(&self) -> anyhow::Result<Config> {
        if self.state_dir.is_some() {
            stop_with_parent();
        }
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

    /// This role's state directory, if supervised.
    pub fn role_state(&self, role: &str) -> anyhow::Result<Option<PathBuf>> {
        self.state_dir
            .as_deref()
            .map(|d| crate::durable::state_dir(d, role))
            .transpose()
    }
}

/// A supervised process gets SIGTERM when its launcher dies, so no process outlives a mission
/// whose supervisor was killed.
fn stop_with_parent() {
    // SAFETY: prctl(PR_SET_PDEATHSIG) only sets a flag of the calling process.
    unsafe {
        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
        if libc::getppid() == 1 {
            libc::raise(libc::SIGTERM);
        }
    }
}

/// Tells everyone that a process (re)started and where it resumes (see `status::STARTED`).
pub fn announce(
    status: &terrain_msgs::bus::Pub<terrain_msgs::StatusEvent>,
    role: u64,
    resume: u64,
    incarnation: u64,
) -> anyhow::Result<()> {
    status.send_copy(terrain_msgs::StatusEvent {
        contract: terrain_msgs::CONTRACT_VERSION,
        kind: terrain_msgs::status::STARTED,
        plan: role,
        frames: resume,
        t_s: 0.0,
        value: incarnation as f64,
    })?;
    Ok(())
}

/// When a process may leave after the mission's end. Unsupervised: as soon as its own part is
/// done. Supervised: once the recorder has written the run directory (FINISHED), or `linger`
/// after its part was done, so that a restarted recorder can still be served.
#[derive(Debug)]
pub struct Ending {
    supervised: bool,
    linger: Duration,
    finished: bool,
    done_since: Option<std::time::Instant>,
}

impl Ending {
    pub fn new(supervised: bool, config: &Config) -> Self {
        Self {
            supervised,
            linger: Duration::from_secs_f64(config.pipeline.linger_s),
            finished: false,
            done_since: None,
        }
    }

    pub fn observe(&mut self, kind: u32) {
        if kind == terrain_msgs::status::FINISHED {
            self.finished = true;
        }
    }

    /// `own_part_done`: the process has handled everything of the mission it had to.
    pub fn may_exit(&mut self, own_part_done: bool) -> bool {
        if !own_part_done {
            self.done_since = None;
            return self.finished && self.supervised;
        }
        if !self.supervised || self.finished {
            return true;
        }
        let since = *self.done_since.get_or_insert_with(std::time::Instant::now);
        since.elapsed() > self.linger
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
