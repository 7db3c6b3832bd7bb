//! The launcher (`terrain-ipp mission`): starts every process of the pipeline as its own OS
//! process in a fresh iceoryx2 domain, watches them, stops them all at the end of the mission,
//! on Ctrl-C or when one dies, removes the domain's shared-memory files, and writes
//! `processes.json` into the run directory.

use crate::common::Clock;
use anyhow::Context as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use terrain_config::Config;
use terrain_msgs::bus::{Bus, cleanup_domain, close_domain};
use terrain_sim::mission::PlannerChoice;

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
const ORDER: [&str; 5] = ["recorder", "fusion", "ingest", "planner", "executor"];

struct Proc {
    role: &'static str,
    command: Vec<String>,
    child: Child,
    status: Option<ExitStatus>,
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
    let result = launch(args, &domain, &config_path);
    let _ = std::fs::remove_dir_all(&work);
    result
}

fn command_for(args: &MissionArgs, role: &'static str, domain: &str, config: &Path) -> Vec<String> {
    let mut cmd = match args.config.pipeline.commands.get(role) {
        Some(c) => c.clone(),
        None => vec![
            args.self_exe.display().to_string(),
            "process".into(),
            role.into(),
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
    ]);
    if role == "planner" || role == "recorder" {
        cmd.extend(["--planner".into(), args.planner.name().into()]);
    }
    if role == "recorder" {
        cmd.extend(["--out".into(), args.out.display().to_string()]);
    }
    cmd
}

fn launch(args: &MissionArgs, domain: &str, config: &Path) -> anyhow::Result<MissionReport> {
    // The launcher's own node gives it iceoryx2's SIGINT/SIGTERM handling.
    let bus = Bus::new(domain, "launcher")?;
    let mut procs: Vec<Proc> = Vec::new();
    for role in ORDER {
        let command = command_for(args, role, domain, config);
        let spawned = Command::new(&command[0])
            .args(&command[1..])
            .stdin(Stdio::null())
            .spawn();
        match spawned {
            Ok(child) => procs.push(Proc {
                role,
                command,
                child,
                status: None,
            }),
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
    loop {
        for p in procs.iter_mut().filter(|p| p.status.is_none()) {
            if let Some(s) = p.child.try_wait()? {
                p.status = Some(s);
                if !s.success() && failure.is_none() {
                    failure = Some(format!(
                        "the {} process (pid {}) died: {}",
                        p.role,
                        p.child.id(),
                        status_text(&s)
                    ));
                }
            }
        }
        if failure.is_some() || procs.iter().all(|p| p.status.is_some()) {
            break;
        }
        if !bus.wait(poll) {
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
                "name": p.role,
                "command": p.command,
                "pid": p.child.id(),
                "exit_status": p.status.as_ref().map(status_text),
                "success": p.status.as_ref().is_some_and(|s| s.success()),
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
    }
    if let Some(f) = failure {
        anyhow::bail!("{f}; the mission was stopped");
    }
    if interrupted {
        anyhow::bail!("interrupted; every process was stopped and the domain cleaned up");
    }
    Ok(MissionReport {
        out: args.out.clone(),
        domain: domain.to_string(),
    })
}
