//! The skeleton every pipeline process is built on, so that a process's own code holds only its
//! own logic: the arguments every process takes ([`CommonArgs`]), config loading, the state
//! folder, supervision, the bus ([`bus`]: services opened with the contract's QoS), announcing
//! (STARTED), the rule for leaving ([`Ending`]), and the loop ([`run`] over a [`Process`]).
//!
//! A process is a struct with handler methods:
//!
//! ```ignore
//! struct Mine { /* ports, state */ }
//! impl terrain_node::Process for Mine {
//!     fn on_status(&mut self, node: &Node, s: &StatusEvent) -> anyhow::Result<()> { Ok(()) }
//!     fn step(&mut self, node: &mut Node) -> anyhow::Result<Flow> { Ok(Flow::Wait) }
//!     fn own_part_done(&self, node: &Node) -> bool { node.done().is_some() }
//! }
//! fn run(args: &MyArgs, config: &Config) -> anyhow::Result<Outcome> {
//!     let mut node = Node::open(Role::Planner, &args.common, config)?;
//!     let mut me = Mine { /* open ports on node.bus, restore from node.state */ };
//!     node.announce(0)?;
//!     terrain_node::run(&mut node, &mut me)
//! }
//! fn main() -> ExitCode { terrain_node::main::<MyArgs>("planner", std::env::args_os(), run) }
//! ```
//!
//! Each cycle [`run`] reads the status service (noting DONE and FINISHED for [`Ending`]) and
//! hands every event to [`Process::on_status`], asks [`Process::may_exit`], calls
//! [`Process::step`], and unless the step asks to go again waits until a peer publishes (the
//! `wake` event, [`wake_peers`]) or `pipeline.poll_ms` passes. SIGINT and SIGTERM end the wait:
//! the loop returns [`Outcome::Interrupted`].

pub mod bus;
pub mod fit;
pub mod logs;
pub mod memory;
mod wake;

pub use wake::{Wake, open_wake, wake_peers};

use bus::{Bus, Pub, Sub, stream_publisher, subscriber};
use clap::{Args, Parser, ValueEnum};
use std::ffi::OsString;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};
use terrain_config::Config;
use terrain_msgs::{Role, StatusEvent, check_contract, status};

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

/// Arguments every process takes; the launcher passes them all (a process ignores the ones it
/// does not need).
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
    /// The mission config; a supervised process (one with `--state-dir`) also arranges to be
    /// stopped when its launcher dies.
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

    /// This role's state folder (created), if supervised.
    pub fn role_state(&self, role: Role) -> anyhow::Result<Option<PathBuf>> {
        let Some(dir) = &self.state_dir else {
            return Ok(None);
        };
        let d = dir.join(role.name());
        std::fs::create_dir_all(&d).map_err(|e| anyhow::anyhow!("create {}: {e}", d.display()))?;
        Ok(Some(d))
    }
}

/// A process's parsed command line: it flattens [`CommonArgs`] as `common`
/// ([`process_args!`] writes the impl).
pub trait ProcessArgs: Parser {
    fn common(&self) -> &CommonArgs;
}

/// Implements [`ProcessArgs`] for a clap struct with a `common: CommonArgs` field. Given the
/// process's name and its `run` as well, also writes the process's `main_from` (as [`main`]).
#[macro_export]
macro_rules! process_args {
    ($args:ty) => {
        impl $crate::ProcessArgs for $args {
            fn common(&self) -> &$crate::CommonArgs {
                &self.common
            }
        }
    };
    ($args:ty, $process:literal, $run:path) => {
        $crate::process_args!($args);

        /// Runs the process on a command line (the program name first).
        pub fn main_from(
            args: impl IntoIterator<Item = std::ffi::OsString>,
        ) -> std::process::ExitCode {
            $crate::main($process, args, $run)
        }
    };
}

/// The `main` of a process that takes only [`CommonArgs`]: its command name
/// (`terrain-<process>`) and help texts, then as [`main`].
pub fn main_common(
    command: &'static str,
    about: &'static str,
    long_about: &'static str,
    args: impl IntoIterator<Item = OsString>,
    run: impl FnOnce(&CommonArgs, &Config) -> anyhow::Result<Outcome>,
) -> ExitCode {
    use clap::FromArgMatches as _;
    let process = command.strip_prefix("terrain-").unwrap_or(command);
    // After augment_args, which would put CommonArgs' own doc comment in their place.
    let command = CommonArgs::augment_args(clap::Command::new(command))
        .about(about)
        .long_about(long_about);
    let matches = command.get_matches_from(args);
    let common = match CommonArgs::from_arg_matches(&matches) {
        Ok(c) => c,
        Err(e) => e.exit(),
    };
    init_tracing(process, &common.log_level);
    exit_code(process, common.load_config().and_then(|c| run(&common, &c)))
}

/// A process's `main`: parses the arguments, starts logging, loads the config, runs, and turns
/// the result into the exit code ([`exit_code`]).
pub fn main<A: ProcessArgs>(
    process: &str,
    args: impl IntoIterator<Item = OsString>,
    run: impl FnOnce(&A, &Config) -> anyhow::Result<Outcome>,
) -> ExitCode {
    let args = A::parse_from(args);
    init_tracing(process, &args.common().log_level);
    exit_code(
        process,
        args.common().load_config().and_then(|c| run(&args, &c)),
    )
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

/// `CLOCK_MONOTONIC` in nanoseconds: shared by every process of one machine (the contract's
/// `*_ns` stamps).
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe {
        libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts);
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// When a process may leave after the mission's end. Unsupervised: as soon as its own part is
/// done. Supervised: once the recorder has written the run directory (FINISHED), or `linger`
/// after its part was done, so that a restarted recorder can still be served.
#[derive(Debug)]
pub struct Ending {
    supervised: bool,
    linger: Duration,
    finished: bool,
    done_since: Option<Instant>,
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
        if kind == status::FINISHED {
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
        let since = *self.done_since.get_or_insert_with(Instant::now);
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

/// Exit code of a process that could not write its files: the disk is full, over quota,
/// read-only, or the file too large. The launcher does not restart it (a restart cannot cure
/// that) and stops the mission.
pub const EXIT_STORAGE: u8 = 74;

/// Whether an error is a file system refusing writes (no space, quota, read-only, file too
/// large): from the I/O errors in its chain, or from their text where a library kept only that.
pub fn is_storage_failure(e: &anyhow::Error) -> bool {
    const CODES: [i32; 4] = [libc::ENOSPC, libc::EDQUOT, libc::EROFS, libc::EFBIG];
    let io = e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .and_then(std::io::Error::raw_os_error)
            .is_some_and(|code| CODES.contains(&code))
    });
    let text = format!("{e:#}");
    io || CODES
        .iter()
        .any(|&c| text.contains(&std::io::Error::from_raw_os_error(c).to_string()))
}

/// Turns a process body's result into an exit code: 0 done, 1 failed (the error is logged), 130
/// stopped by a signal before the mission ended, [`EXIT_STORAGE`] when it could not write.
pub fn exit_code(process: &str, result: anyhow::Result<Outcome>) -> ExitCode {
    match result {
        Ok(Outcome::Done) => ExitCode::SUCCESS,
        Ok(Outcome::Interrupted) => {
            tracing::warn!("{process}: stopped by a signal");
            ExitCode::from(130)
        }
        Err(e) if is_storage_failure(&e) => {
            tracing::error!("{process}: cannot write to disk: {e:#}");
            ExitCode::from(EXIT_STORAGE)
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

/// The executor's DONE, as a process saw it.
#[derive(Debug, Clone, Copy)]
pub struct Done {
    /// Captures of the whole mission.
    pub frames: u64,
    /// Mission time at the end.
    pub t_s: f64,
    /// When this process heard it.
    pub since: Instant,
}

/// One process's place on the bus: its role, its node, its state folder, its status ports and
/// what it has heard of the mission's end.
pub struct Node {
    pub role: Role,
    pub bus: Bus,
    pub poll: Duration,
    /// This role's state folder, if supervised.
    pub state: Option<PathBuf>,
    pub incarnation: u64,
    pub ending: Ending,
    /// Status events refused for another contract version.
    pub refused_status: u64,
    status_pub: Option<Pub<StatusEvent>>,
    status_sub: Sub<StatusEvent>,
    /// Status events taken off the subscriber by [`Node::send`], not yet handed out.
    backlog: std::cell::RefCell<Vec<StatusEvent>>,
    done: Option<Done>,
    wake: Wake,
}

impl Node {
    /// Joins the mission's domain as `role`: the node, the state folder, the status ports (a
    /// probe only listens).
    pub fn open(role: Role, common: &CommonArgs, config: &Config) -> anyhow::Result<Self> {
        memory::map_large_buffers();
        let bus = Bus::new(&common.domain, role.name(), bus::Sizing::mission(config))?;
        let state = common.role_state(role)?;
        let status_sub = subscriber(&bus.status()?, "status")?;
        let status_pub = match role {
            Role::Probe => None,
            _ => Some(stream_publisher(&bus.status()?, "status")?),
        };
        let wake = open_wake(&bus)?;
        Ok(Self {
            wake,
            role,
            poll: common.poll(config),
            ending: Ending::new(state.is_some(), config),
            state,
            incarnation: common.incarnation,
            refused_status: 0,
            status_pub,
            status_sub,
            backlog: Default::default(),
            done: None,
            bus,
        })
    }

    pub fn supervised(&self) -> bool {
        self.state.is_some()
    }

    /// An event of `kind` from this process.
    pub fn event(&self, kind: u32) -> StatusEvent {
        StatusEvent {
            incarnation: self.incarnation,
            ..StatusEvent::new(kind, self.role)
        }
    }

    pub fn send(&self, event: StatusEvent) -> anyhow::Result<()> {
        let Some(p) = &self.status_pub else {
            anyhow::bail!("{}: this role does not publish status", self.role);
        };
        // This process's own subscriber is one of the stream's: a burst of sends (the status
        // history resent to a restarted recorder) would fill it and the publisher, which
        // waits until every subscriber has room, would wait on itself for ever.
        {
            let mut backlog = self.backlog.borrow_mut();
            while let Some(s) = self.status_sub.receive()? {
                backlog.push(*s.payload());
            }
        }
        p.send_copy(event)?;
        wake_peers();
        Ok(())
    }

    /// Tells everyone that this process (re)started and where it resumes (`status::STARTED`).
    pub fn announce(&self, resume: u64) -> anyhow::Result<()> {
        self.send(StatusEvent {
            frames: resume,
            ..self.event(status::STARTED)
        })
    }

    /// The status events that arrived since the last call, DONE and FINISHED noted; events of
    /// another contract are counted in `refused_status` and dropped.
    pub fn statuses(&mut self) -> anyhow::Result<Vec<StatusEvent>> {
        let mut out = Vec::new();
        let mut received = std::mem::take(self.backlog.get_mut());
        while let Some(s) = self.status_sub.receive()? {
            received.push(*s.payload());
        }
        for s in received {
            if check_contract("status", s.contract).is_err() {
                self.refused_status += 1;
                continue;
            }
            self.ending.observe(s.kind);
            if s.kind == status::DONE {
                self.done = Some(Done {
                    frames: s.frames,
                    t_s: s.t_s,
                    since: Instant::now(),
                });
            }
            out.push(s);
        }
        Ok(out)
    }

    /// The mission's end, once heard.
    pub fn done(&self) -> Option<Done> {
        self.done
    }

    /// Sleeps until a peer publishes (see [`wake_peers`]) or `pipeline.poll_ms` passes; false
    /// once per SIGINT or SIGTERM.
    pub fn wait(&self) -> bool {
        self.wait_at_most(self.poll)
    }

    /// [`Node::wait`], but never longer than `max`.
    pub fn wait_at_most(&self, max: Duration) -> bool {
        if let Err(e) = self.wake.wait(max.min(self.poll)) {
            // A signal cut the wait short (the check below reads it), or the event broke:
            // then this is a short nap, and polling goes on.
            tracing::debug!("{}: wake wait: {e:?}", self.role);
        }
        self.bus.wait(Duration::ZERO)
    }

    /// Waits for `cond`, polling every cycle; Err on timeout, Ok(false) on a signal.
    pub fn wait_until(
        &self,
        timeout: Duration,
        what: &str,
        mut cond: impl FnMut() -> anyhow::Result<bool>,
    ) -> anyhow::Result<bool> {
        let t0 = Instant::now();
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
            if !self.wait() {
                return Ok(false);
            }
        }
    }
}

/// What a step asks of the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    /// Sleep one cycle.
    Wait,
    /// Go again at once (more work is ready).
    Again,
    /// Leave the loop.
    Exit(Outcome),
}

/// A process's handlers, called by [`run`].
pub trait Process {
    /// Answers one status event (a restarted peer's STARTED, say).
    fn on_status(&mut self, _node: &Node, _event: &StatusEvent) -> anyhow::Result<()> {
        Ok(())
    }

    /// One cycle of work: read the inputs, publish.
    fn step(&mut self, node: &mut Node) -> anyhow::Result<Flow>;

    /// Everything of the mission this process had to handle is handled.
    fn own_part_done(&self, _node: &Node) -> bool {
        false
    }

    /// Whether to leave now; by default the [`Ending`] rule over [`Process::own_part_done`].
    fn may_exit(&mut self, node: &mut Node) -> bool {
        let own = self.own_part_done(node);
        node.ending.may_exit(own)
    }
}

/// The loop every process runs: status events, the exit check, a step, a sleep.
pub fn run(node: &mut Node, process: &mut impl Process) -> anyhow::Result<Outcome> {
    loop {
        for s in node.statuses()? {
            process.on_status(node, &s)?;
        }
        if process.may_exit(node) {
            return Ok(Outcome::Done);
        }
        match process.step(node)? {
            Flow::Again => continue,
            Flow::Exit(o) => return Ok(o),
            Flow::Wait => {}
        }
        if !node.wait() {
            return Ok(Outcome::Interrupted);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_or_read_only_disk_is_told_apart_from_other_failures() {
        let full = anyhow::Error::from(std::io::Error::from_raw_os_error(libc::ENOSPC))
            .context("append to /x/journal.bin");
        assert!(is_storage_failure(&full));
        // A library that kept only the text (run-directory writers do).
        let text = anyhow::anyhow!(
            "write /x/map_cov.npy: {}",
            std::io::Error::from_raw_os_error(libc::EROFS)
        );
        assert!(is_storage_failure(&text));
        let other = anyhow::Error::from(std::io::Error::from_raw_os_error(libc::ENOENT));
        assert!(!is_storage_failure(&other));
    }

    fn config(linger_s: f64) -> Config {
        let mut c = Config::paper_sim();
        c.pipeline.linger_s = linger_s;
        c
    }

    #[test]
    fn unsupervised_processes_leave_when_their_part_is_done() {
        let mut e = Ending::new(false, &config(60.0));
        assert!(!e.may_exit(false));
        assert!(e.may_exit(true));
        e.observe(status::FINISHED);
        assert!(
            !e.may_exit(false),
            "unsupervised: FINISHED alone is not enough"
        );
    }

    #[test]
    fn supervised_processes_stay_until_finished_or_the_linger_passed() {
        let mut e = Ending::new(true, &config(60.0));
        assert!(!e.may_exit(true), "must linger for a restarted recorder");
        e.observe(status::DONE);
        assert!(!e.may_exit(true));
        e.observe(status::FINISHED);
        assert!(e.may_exit(true));
        assert!(e.may_exit(false));
        // The linger runs from the first call that finds the part done.
        let mut short = Ending::new(true, &config(0.0));
        let _ = short.may_exit(true);
        std::thread::sleep(Duration::from_millis(5));
        assert!(short.may_exit(true));
    }

    #[test]
    fn role_state_folders_are_named_after_the_role() {
        let dir = std::env::temp_dir().join(format!("tipp-node-{}", std::process::id()));
        let mut args = CommonArgs::parse_from(["x", "--domain", "d"]);
        assert_eq!(args.role_state(Role::Fusion).unwrap(), None);
        args.state_dir = Some(dir.clone());
        let d = args.role_state(Role::Fusion).unwrap().unwrap();
        assert_eq!(d, dir.join("fusion"));
        assert!(d.is_dir());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[derive(Debug, Parser)]
    struct Wrapper {
        #[command(flatten)]
        common: CommonArgs,
    }

    impl CommonArgs {
        fn parse_from<I: IntoIterator<Item = &'static str>>(args: I) -> CommonArgs {
            Wrapper::parse_from(args).common
        }
    }

    #[test]
    fn monotonic_stamps_do_not_go_back() {
        let a = monotonic_ns();
        let b = monotonic_ns();
        assert!(a > 0 && b >= a);
    }
}
