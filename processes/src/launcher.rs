//! The launcher (`terrain-ipp mission`): starts every process of the pipeline as its own OS
//! process in a fresh iceoryx2 domain, each with a state directory, and supervises them: a
//! process that dies is restarted with back-off (`pipeline.on_crash = "restart"`, up to
//! `pipeline.max_restarts` times; it restores itself from its state directory) or stops the
//! mission (`"abort"`). At the end of the mission, on Ctrl-C or on abort it stops them all,
//! removes the domain's shared-memory files, writes `processes.json` into the run directory and
//! adds the restarts to `summary.json`.

use anyhow::Context as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use terrain_config::{Config, CrashPolicy};
use terrain_mission::PlannerChoice;
use terrain_msgs::Role;
use terrain_node::Clock;
use terrain_node::bus::{Bus, cleanup_domain, close_domain};

/// What to launch.
#[derive(Debug, Clone)]
pub struct MissionArgs {
    pub config: Config,
    pub clock: Clock,
    pub speed: f64,
    pub planner: PlannerChoice,
    pub seed: u64,
    pub out: PathBuf,
    pub log_level: String,
    /// The program that runs a built-in role as `PROGRAM process ROLE ...` (the front door).
    pub self_exe: PathBuf,
}

/// Start order: the listeners first, the executor (which waits for everyone) last.
const ORDER: [Role; 5] = [
    Role::Recorder,
    Role::Fusion,
    Role::Ingest,
    Role::Planner,
    Role::Executor,
];

struct Proc {
    role: Role,
    command: Vec<String>,
    child: Child,
    status: Option<ExitStatus>,
    restarts: u32,
    /// Deaths so far: (pid, status, seconds into the mission).
    crashes: Vec<(u32, String, f64)>,
    /// When a restart is due.
    restart_at: Option<Instant>,
}

fn status_text(s: &ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (s.code(), s.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (None, Some(sig)) => format!("killed by signal {sig}"),
        _ => s.to_string(),
    }
}

/// A fresh domain name: unique per launch, short, file-name safe.
pub fn fresh_domain() -> String {
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    format!("tipp{}x{nanos:x}", std::process::id())
}

fn terminate(procs: &mut [Proc]) {
    for p in procs.iter_mut().filter(|p| p.status.is_none()) {
        // SIGTERM: every process ends its loop cleanly and drops its ports.
        unsafe {
            libc::kill(p.child.id() as libc::pid_t, libc::SIGTERM);
        }
    }
    let t0 = Instant::now();
    while procs.iter().any(|p| p.status.is_none()) && t0.elapsed() < Duration::from_secs(5) {
        for p in procs.iter_mut().filter(|p| p.status.is_none()) {
            if let Ok(Some(s)) = p.child.try_wait() {
                p.status = Some(s);
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    for p in procs.iter_mut().filter(|p| p.status.is_none()) {
        let _ = p.child.kill();
        p.status = p.child.wait().ok();
    }
}

/// Adds what the supervisor saw to the recorder's summary.json.
fn add_supervision(path: &Path, policy: CrashPolicy, procs: &[Proc]) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(path).with_context(|| format!("read {}", path.display()))?;
    let mut doc: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parse {}", path.display()))?;
    let restarts: serde_json::Map<String, serde_json::Value> = procs
        .iter()
        .map(|p| (p.role.to_string(), serde_json::json!(p.restarts)))
        .collect();
    doc["supervision"] = serde_json::json!({
        "on_crash": match policy {
            CrashPolicy::Restart => "restart",
            CrashPolicy::Abort => "abort",
        },
        "restarts": restarts,
        "total_restarts": procs.iter().map(|p| p.restarts).sum::<u32>(),
    });
    std::fs::write(path, format!("{doc:#}\n"))
        .with_context(|| format!("write {}", path.display()))?;
    Ok(())
}

/// The result of a mission: the run directory, and the domain it ran in.
#[derive(Debug)]
pub struct MissionReport {
    pub out: PathBuf,
    pub domain: String,
}

/// Runs a mission to the end. Errors name the process that failed and its exit status.
pub fn run_mission(args: &MissionArgs) -> anyhow::Result<MissionReport> {
    let domain = fresh_domain();
    let work = std::env::temp_dir().join(format!("terrain-ipp-{domain}"));
    std::fs::create_dir_all(&work).with_context(|| format!("create {}", work.display()))?;
    let config_path = work.join("config.toml");
    std::fs::write(&config_path, args.config.to_toml_string())
        .with_context(|| format!("write {}", config_path.display()))?;
    let state = work.join("state");
    std::fs::create_dir_all(&state).with_context(|| format!("create {}", state.display()))?;
    let result = launch(args, &domain, &config_path, &state);
    let _ = std::fs::remove_dir_all(&work);
    result
}

fn command_for(
    args: &MissionArgs,
    role: Role,
    domain: &str,
    config: &Path,
    state: &Path,
) -> Vec<String> {
    let mut cmd = match args.config.pipeline.commands.get(role.name()) {
        Some(c) => c.clone(),
        None => vec![
            args.self_exe.display().to_string(),
            "process".into(),
            role.name().into(),
        ],
    };
    cmd.extend([
        "--config".into(),
        config.display().to_string(),
        "--domain".into(),
        domain.into(),
        "--seed".into(),
        args.seed.to_string(),
        "--clock".into(),
        args.clock.name().into(),
        "--speed".into(),
        args.speed.to_string(),
        "--log-level".into(),
        args.log_level.clone(),
        "--state-dir".into(),
        state.display().to_string(),
    ]);
    if matches!(role, Role::Planner | Role::Recorder) {
        cmd.extend(["--planner".into(), args.planner.name().into()]);
    }
    if role == Role::Recorder {
        cmd.extend(["--out".into(), args.out.display().to_string()]);
    }
    cmd
}

fn spawn(command: &[String], incarnation: u32) -> std::io::Result<Child> {
    use std::os::unix::process::CommandExt;
    Command::new(&command[0])
        .args(&command[1..])
        .args(["--incarnation", &incarnation.to_string()])
        .stdin(Stdio::null())
        // Its own process group: a Ctrl-C at the terminal reaches the launcher only, which
        // lets the executor end the mission first.
        .process_group(0)
        .spawn()
}

/// How long an interrupted mission may take to fly its last hold and write its run directory.
const DRAIN_LIMIT: Duration = Duration::from_secs(60);

fn launch(
    args: &MissionArgs,
    domain: &str,
    config: &Path,
    state: &Path,
) -> anyhow::Result<MissionReport> {
    // The launcher's own node gives it iceoryx2's SIGINT/SIGTERM handling.
    let bus = Bus::new(domain, Role::Launcher.name())?;
    let pipeline = &args.config.pipeline;
    let t0 = Instant::now();
    let mut procs: Vec<Proc> = Vec::new();
    for role in ORDER {
        let command = command_for(args, role, domain, config, state);
        match spawn(&command, 0) {
            Ok(child) => {
                tracing::info!("mission: started {role} (pid {})", child.id());
                procs.push(Proc {
                    role,
                    command,
                    child,
                    status: None,
                    restarts: 0,
                    crashes: Vec::new(),
                    restart_at: None,
                });
            }
            Err(e) => {
                terminate(&mut procs);
                drop(bus);
                let _ = cleanup_domain(domain);
                anyhow::bail!(
                    "cannot start the {role} process (`{}`): {e}",
                    command.join(" ")
                );
            }
        }
    }
    tracing::info!(
        "mission: {} processes started in domain {domain} ({} clock)",
        procs.len(),
        args.clock.name()
    );
    let poll = Duration::from_millis(20);
    let mut failure: Option<String> = None;
    let mut interrupted = false;
    // Ctrl-C: the executor was told to end the mission (since then).
    let mut draining: Option<Instant> = None;
    let mut recorder_done: Option<Instant> = None;
    loop {
        for p in procs.iter_mut().filter(|p| p.status.is_none()) {
            let Some(s) = p.child.try_wait()? else {
                continue;
            };
            p.status = Some(s);
            if s.success() {
                if p.role == Role::Recorder {
                    recorder_done = Some(Instant::now());
                }
                continue;
            }
            let what = format!(
                "the {} process (pid {}) died: {}",
                p.role,
                p.child.id(),
                status_text(&s)
            );
            p.crashes
                .push((p.child.id(), status_text(&s), t0.elapsed().as_secs_f64()));
            if pipeline.on_crash == CrashPolicy::Restart && p.restarts < pipeline.max_restarts {
                let backoff = pipeline.restart_backoff_ms * 2f64.powi(p.restarts as i32) / 1000.0;
                tracing::warn!(
                    "mission: {what}; restarting it ({} of at most {}) in {:.0} ms",
                    p.restarts + 1,
                    pipeline.max_restarts,
                    backoff * 1e3
                );
                p.restart_at = Some(Instant::now() + Duration::from_secs_f64(backoff));
            } else if failure.is_none() {
                failure = Some(match pipeline.on_crash {
                    CrashPolicy::Restart => {
                        format!("{what}; restarted {} times, giving up", p.restarts)
                    }
                    CrashPolicy::Abort => what,
                });
            }
        }
        for p in procs.iter_mut() {
            if p.restart_at.is_some_and(|t| Instant::now() >= t) {
                p.restart_at = None;
                // What the dead process left in shared memory goes before its successor comes.
                let cleaned = cleanup_domain(domain).unwrap_or(0);
                p.restarts += 1;
                match spawn(&p.command, p.restarts) {
                    Ok(child) => {
                        tracing::info!(
                            "mission: restarted {} (pid {}, incarnation {}; {cleaned} dead nodes cleaned)",
                            p.role,
                            child.id(),
                            p.restarts
                        );
                        p.child = child;
                        p.status = None;
                    }
                    Err(e) => {
                        failure
                            .get_or_insert(format!("cannot restart the {} process: {e}", p.role));
                    }
                }
            }
        }
        let pending_restart = procs.iter().any(|p| p.restart_at.is_some());
        if failure.is_some() || (!pending_restart && procs.iter().all(|p| p.status.is_some())) {
            break;
        }
        // The run directory is written: whoever is still lingering is told to stop.
        if recorder_done.is_some_and(|t| t.elapsed() > Duration::from_secs(5)) && !pending_restart {
            break;
        }
        if !bus.wait(poll) {
            let executor = procs
                .iter()
                .find(|p| p.role == Role::Executor && p.status.is_none());
            match (draining, executor) {
                (None, Some(e)) => {
                    tracing::warn!(
                        "mission: interrupted: the executor ends the mission and everything \
                         captured so far is recorded; interrupt again to stop at once"
                    );
                    // SAFETY: signalling a child we started and have not yet reaped.
                    unsafe {
                        libc::kill(e.child.id() as libc::pid_t, libc::SIGINT);
                    }
                    draining = Some(Instant::now());
                }
                _ => {
                    interrupted = true;
                    break;
                }
            }
        }
        if draining.is_some_and(|t| t.elapsed() > DRAIN_LIMIT) {
            tracing::warn!("mission: the interrupted mission did not end within {DRAIN_LIMIT:?}");
            interrupted = true;
            break;
        }
    }
    terminate(&mut procs);
    drop(bus);
    let cleaned = cleanup_domain(domain).unwrap_or(0);
    let leftovers = close_domain(domain);
    if !leftovers.is_empty() {
        tracing::warn!("mission: removed stale shared-memory files {leftovers:?}");
    }
    let table: Vec<serde_json::Value> = procs
        .iter()
        .map(|p| {
            serde_json::json!({
                "name": p.role.name(),
                "command": p.command,
                "pid": p.child.id(),
                "exit_status": p.status.as_ref().map(status_text),
                "success": p.status.as_ref().is_some_and(|s| s.success()),
                "restarts": p.restarts,
                "crashes": p.crashes.iter().map(|(pid, st, t)| serde_json::json!({
                    "pid": pid, "status": st, "t_wall_s": t,
                })).collect::<Vec<_>>(),
            })
        })
        .collect();
    if args.out.join("summary.json").exists() && failure.is_none() && !interrupted {
        let doc = serde_json::json!({
            "domain": domain,
            "clock": args.clock.name(),
            "processes": table,
            "dead_nodes_cleaned": cleaned,
            "stale_files_removed": leftovers.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        });
        std::fs::write(args.out.join("processes.json"), format!("{doc:#}\n"))
            .with_context(|| format!("write {}", args.out.join("processes.json").display()))?;
        add_supervision(&args.out.join("summary.json"), pipeline.on_crash, &procs)?;
    }
    if let Some(f) = failure {
        anyhow::bail!("{f}; the mission was stopped");
    }
    if interrupted {
        anyhow::bail!("interrupted; every process was stopped and the domain cleaned up");
    }
    if draining.is_some() {
        anyhow::bail!(
            "interrupted: the mission ended early; {} holds everything captured until then",
            args.out.display()
        );
    }
    Ok(MissionReport {
        out: args.out.clone(),
        domain: domain.to_string(),
    })
}
