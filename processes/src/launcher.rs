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
    /// The threads copying each incarnation's stderr into its log.
    tees: Vec<std::thread::JoinHandle<()>>,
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

/// Signals the process group a child leads (its own, from `spawn`): a wrapper's children
/// (`sh -c`, `uv run`) hear it too, and so release the stderr pipe the launcher reads.
fn signal_group(child: &Child, signal: libc::c_int) {
    // SAFETY: kill(2) on the group of a child we started and have not yet reaped.
    unsafe {
        libc::kill(-(child.id() as libc::pid_t), signal);
    }
}

/// Joins a log-copying thread, or leaves it after `limit` (a pipe some stray process still
/// holds must not keep the launcher from finishing).
fn join_within(tee: std::thread::JoinHandle<()>, limit: Duration) {
    let t0 = Instant::now();
    while !tee.is_finished() && t0.elapsed() < limit {
        std::thread::sleep(Duration::from_millis(10));
    }
    if tee.is_finished() {
        let _ = tee.join();
    }
}

/// True when `out` holds a run directory finished since `since`: this mission's, not a
/// previous run that a failed mission leaves in place.
fn run_written_since(out: &Path, since: SystemTime) -> bool {
    // File systems with coarse timestamps (FAT on an SD card: 2 s) round a new file down.
    let since = since - Duration::from_secs(2);
    std::fs::metadata(out.join("summary.json"))
        .and_then(|m| m.modified())
        .is_ok_and(|t| t >= since)
}

fn terminate(procs: &mut [Proc]) {
    for p in procs.iter_mut().filter(|p| p.status.is_none()) {
        // SIGTERM: every process ends its loop cleanly and drops its ports.
        signal_group(&p.child, libc::SIGTERM);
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
        signal_group(&p.child, libc::SIGKILL);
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
///
/// First removes what dead launchers left behind (see [`clean`]), then makes this mission's
/// state folder `<state root>/<domain>` (mode 0700) and records in it who owns the domain,
/// before anything of the domain exists in shared memory.
pub fn run_mission(args: &MissionArgs) -> anyhow::Result<MissionReport> {
    writable_run_dir(&args.out)?;
    let root = state_root(&args.config.pipeline)?;
    for found in clean(&root, false) {
        if found.removed() {
            tracing::warn!("mission: {}", found.describe(false));
        }
    }
    let domain = fresh_domain();
    let work = claim_state_folder(&args.config.pipeline, &domain)?;
    let config_path = work.join("config.toml");
    std::fs::write(&config_path, args.config.to_toml_string())
        .with_context(|| format!("write {}", config_path.display()))?;
    let state = work.join("state");
    private_dir(&state)?;
    let result = launch(args, &domain, &config_path, &state);
    let _ = std::fs::remove_dir_all(&work);
    result
}

/// Refuses a run directory that cannot be written before anything starts: its folder is made
/// and a probe folder created and removed beside it, where the recorder stages the run.
fn writable_run_dir(out: &Path) -> anyhow::Result<()> {
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let probe = parent.join(format!(".terrain-ipp-probe-{}", std::process::id()));
    std::fs::create_dir_all(parent)
        .and_then(|()| std::fs::create_dir(&probe))
        .and_then(|()| std::fs::remove_dir(&probe))
        .with_context(|| {
            format!(
                "--out {}: the run directory cannot be written in {}",
                out.display(),
                parent.display()
            )
        })
}

/// Where state folders live: `pipeline.state_root`, else [`default_state_root`]. Made (0700,
/// with its parents) when missing.
pub fn state_root(pipeline: &terrain_config::PipelineConfig) -> anyhow::Result<PathBuf> {
    let root = state_root_path(pipeline);
    if !root.exists() {
        if let Some(parent) = root.parent() {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("pipeline.state_root: create {}", parent.display()))?;
        }
        private_dir(&root).context("pipeline.state_root")?;
    }
    let meta = std::fs::symlink_metadata(&root)
        .with_context(|| format!("pipeline.state_root: {}", root.display()))?;
    if !meta.is_dir() {
        anyhow::bail!(
            "pipeline.state_root = {}: not a directory (a link is refused too)",
            root.display()
        );
    }
    Ok(root)
}

/// Where state folders live, without making anything.
pub fn state_root_path(pipeline: &terrain_config::PipelineConfig) -> PathBuf {
    match &pipeline.state_root {
        Some(r) => r.clone(),
        None => {
            let xdg = std::env::var_os("XDG_RUNTIME_DIR").map(PathBuf::from);
            // SAFETY: geteuid has no preconditions and cannot fail.
            let uid = unsafe { libc::geteuid() };
            let run_writable = uid == 0 && {
                // SAFETY: a NUL-terminated literal path; access only reads it.
                unsafe { libc::access(c"/run".as_ptr(), libc::W_OK) == 0 }
            };
            default_state_root(xdg.as_deref(), uid, run_writable, &std::env::temp_dir())
        }
    }
}

/// The state root a system service would use: the user's runtime directory, else `/run` for
/// root, else a per-user folder in the temporary directory (per user, so no other user can make
/// it first).
pub fn default_state_root(
    xdg_runtime_dir: Option<&Path>,
    uid: u32,
    run_writable: bool,
    temp_dir: &Path,
) -> PathBuf {
    match xdg_runtime_dir {
        Some(x) if x.is_absolute() => x.join("terrain-ipp"),
        _ if uid == 0 && run_writable => PathBuf::from("/run/terrain-ipp"),
        _ => temp_dir.join(format!("terrain-ipp-{uid}")),
    }
}

/// Creates a folder (not its parents) readable by its owner only; an existing one must be a
/// folder of ours and is made 0700.
fn private_dir(path: &Path) -> anyhow::Result<()> {
    use std::os::unix::fs::{DirBuilderExt as _, MetadataExt as _, PermissionsExt as _};
    match std::fs::DirBuilder::new().mode(0o700).create(path) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(e).with_context(|| format!("create {}", path.display())),
    }
    let meta =
        std::fs::symlink_metadata(path).with_context(|| format!("inspect {}", path.display()))?;
    // SAFETY: geteuid has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    if !meta.is_dir() || meta.uid() != me {
        anyhow::bail!(
            "{}: not a folder owned by uid {me} (owner {}); refusing to keep state there",
            path.display(),
            meta.uid()
        );
    }
    // The umask may have taken bits from the mode: set it exactly.
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o700))
        .with_context(|| format!("chmod 0700 {}", path.display()))
}

/// The file in a state folder that names the launcher owning the domain.
const OWNER_FILE: &str = "owner";

/// A process's start time in clock ticks since boot (`/proc/PID/stat` field 22) and whether it
/// has exited (a zombie: dead, not yet reaped); None when there is no such process.
fn proc_start(pid: u32) -> Option<(u64, bool)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) may hold spaces and parentheses: count from its last `)`.
    let rest = &stat[stat.rfind(')')? + 1..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let exited = matches!(fields.first(), Some(&"Z") | Some(&"X"));
    Some((fields.get(19)?.parse().ok()?, exited))
}

/// Makes `<state root>/<domain>` (mode 0700) and records this process as the domain's owner,
/// so that `clean` leaves it alone while this process lives and removes it once it is dead.
pub fn claim_state_folder(
    pipeline: &terrain_config::PipelineConfig,
    domain: &str,
) -> anyhow::Result<PathBuf> {
    let work = state_root(pipeline)?.join(domain);
    private_dir(&work)?;
    write_owner(&work)?;
    Ok(work)
}

/// Records this launcher (pid and start time) as the owner of the state folder's domain;
/// written whole or not at all.
fn write_owner(dir: &Path) -> anyhow::Result<()> {
    let pid = std::process::id();
    let (start, _) =
        proc_start(pid).with_context(|| format!("read /proc/{pid}/stat (own start time)"))?;
    let tmp = dir.join(format!("{OWNER_FILE}.tmp"));
    std::fs::write(&tmp, format!("pid {pid}\nstart {start}\n"))
        .with_context(|| format!("write {}", tmp.display()))?;
    std::fs::rename(&tmp, dir.join(OWNER_FILE))
        .with_context(|| format!("write {}", dir.join(OWNER_FILE).display()))
}

/// Reads an owner record: (pid, start time).
fn read_owner(dir: &Path) -> Option<(u32, u64)> {
    let text = std::fs::read_to_string(dir.join(OWNER_FILE)).ok()?;
    let mut pid = None;
    let mut start = None;
    for line in text.lines() {
        match line.split_once(' ') {
            Some(("pid", v)) => pid = v.trim().parse().ok(),
            Some(("start", v)) => start = v.trim().parse().ok(),
            _ => {}
        }
    }
    Some((pid?, start?))
}

/// The launcher pid in a domain name made by [`fresh_domain`] (`tipp<pid>x<hex>`, the stress
/// tool adds `s`); None for any other name.
fn domain_pid(domain: &str) -> Option<u32> {
    let (pid, tail) = domain.strip_prefix("tipp")?.split_once('x')?;
    let tail = tail.strip_suffix('s').unwrap_or(tail);
    let hex = !tail.is_empty() && tail.bytes().all(|b| b.is_ascii_hexdigit());
    (hex && !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()))
        .then(|| pid.parse().ok())
        .flatten()
}

/// Why a domain's launcher is dead, or None while it may be alive. With an owner record the
/// start time tells a reused pid from the launcher; without one (a folder being made, or an
/// older launcher's) only the pid in the domain name is known, and a running process of that
/// pid keeps the domain.
fn launcher_gone(domain: &str, folder: Option<&Path>) -> Option<String> {
    let pid = domain_pid(domain)?;
    match folder.and_then(read_owner) {
        Some((pid, start)) => match proc_start(pid) {
            None => Some(format!("its launcher (pid {pid}) is gone")),
            Some((_, true)) => Some(format!("its launcher (pid {pid}) has exited")),
            Some((now, false)) if now != start => Some(format!(
                "its launcher (pid {pid}, started at tick {start}) is gone; pid {pid} is now \
                 another process (started at tick {now})"
            )),
            Some(_) => None,
        },
        None => match proc_start(pid) {
            None => Some(format!("no owner record and no process {pid}")),
            Some((_, true)) => Some(format!("no owner record and process {pid} has exited")),
            Some(_) => None,
        },
    }
}

/// A domain found by [`clean`], and what was (or would be) done with it.
#[derive(Debug, Clone)]
pub struct Leftover {
    pub domain: String,
    /// Why it is dead, or why it was kept.
    pub reason: String,
    /// Its state folders and iceoryx2 files: removed, or to be removed on a dry run (empty when
    /// kept).
    pub paths: Vec<PathBuf>,
    /// Paths that could not be removed, with the error.
    pub failed: Vec<(PathBuf, String)>,
    pub kept: bool,
}

impl Leftover {
    /// Whether anything of a dead launcher was found.
    pub fn removed(&self) -> bool {
        !self.kept && !self.paths.is_empty()
    }

    /// One paragraph for the log or the terminal.
    pub fn describe(&self, dry_run: bool) -> String {
        if self.kept {
            return format!("kept domain {}: {}", self.domain, self.reason);
        }
        let verb = if dry_run { "would remove" } else { "removed" };
        let mut s = format!("domain {}: {}", self.domain, self.reason);
        for p in &self.paths {
            s.push_str(&format!("\n  {verb} {}", p.display()));
        }
        for (p, e) in &self.failed {
            s.push_str(&format!("\n  could not remove {}: {e}", p.display()));
        }
        s
    }
}

/// Finds the domains of dead launchers and removes (unless `dry_run`) their state folders, in
/// `root` and the temporary directory's older `terrain-ipp-<domain>` form, and their iceoryx2
/// files. A domain stays while its launcher may be running or any of its iceoryx2 nodes is not
/// known to be dead (processes still stopping after their launcher died); such domains are
/// listed with `kept` set.
pub fn clean(root: &Path, dry_run: bool) -> Vec<Leftover> {
    use std::collections::BTreeMap;
    let mut folders: BTreeMap<String, Vec<PathBuf>> = BTreeMap::new();
    let mut scan = |dir: &Path, prefix: &str| {
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(domain) = name.strip_prefix(prefix)
                && domain_pid(domain).is_some()
                && e.file_type().is_ok_and(|t| t.is_dir())
            {
                folders
                    .entry(domain.to_string())
                    .or_default()
                    .push(e.path());
            }
        }
    };
    scan(root, "");
    scan(&std::env::temp_dir(), "terrain-ipp-");
    let mut domains: Vec<String> = terrain_node::bus::domains_on_disk("tipp")
        .into_iter()
        .filter(|d| domain_pid(d).is_some())
        .collect();
    domains.extend(folders.keys().cloned());
    domains.sort();
    domains.dedup();
    let mut found = Vec::new();
    for domain in domains {
        let dirs = folders.remove(&domain).unwrap_or_default();
        let owner_dir = dirs.iter().find(|d| d.join(OWNER_FILE).exists());
        let Some(reason) = launcher_gone(&domain, owner_dir.or(dirs.first()).map(|d| &**d)) else {
            found.push(Leftover {
                reason: "its launcher is running".into(),
                domain,
                paths: Vec::new(),
                failed: Vec::new(),
                kept: true,
            });
            continue;
        };
        match terrain_node::bus::live_nodes(&domain) {
            Ok(0) => {}
            live => {
                let why = match live {
                    Ok(n) => format!("{reason}, but {n} of its processes may still run"),
                    Err(e) => format!("{reason}, but its processes cannot be listed: {e}"),
                };
                found.push(Leftover {
                    domain,
                    reason: why,
                    paths: Vec::new(),
                    failed: Vec::new(),
                    kept: true,
                });
                continue;
            }
        }
        let mut paths = dirs;
        paths.extend(terrain_node::bus::domain_files(&domain));
        let mut failed = Vec::new();
        if !dry_run {
            for d in paths.iter().filter(|p| p.is_dir()) {
                if let Err(e) = std::fs::remove_dir_all(d)
                    && e.kind() != std::io::ErrorKind::NotFound
                {
                    failed.push((d.clone(), e.to_string()));
                }
            }
            close_domain(&domain);
            for f in terrain_node::bus::domain_files(&domain) {
                failed.push((f, "still there after cleaning the domain".into()));
            }
        }
        found.push(Leftover {
            domain,
            reason,
            paths,
            failed,
            kept: false,
        });
    }
    found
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

/// Starts one incarnation of a process; its stderr goes on to the terminal and, stamped, into
/// `log` (appended: a restarted process continues its predecessor's file).
fn spawn(
    command: &[String],
    incarnation: u32,
    log: &Path,
) -> std::io::Result<(Child, std::thread::JoinHandle<()>)> {
    spawn_watched(command, incarnation, log, |_| {})
}

/// [`spawn`], with `on_line` seeing every line of the process's stderr.
fn spawn_watched(
    command: &[String],
    incarnation: u32,
    log: &Path,
    on_line: impl FnMut(&[u8]) + Send + 'static,
) -> std::io::Result<(Child, std::thread::JoinHandle<()>)> {
    use std::io::Write as _;
    use std::os::unix::process::CommandExt;
    // A log that cannot be opened (a full disk) leaves the terminal's copy; it never stops a
    // process from starting.
    let mut file = terrain_node::logs::open_append(log).ok();
    let mut child = Command::new(&command[0])
        .args(&command[1..])
        .args(["--incarnation", &incarnation.to_string()])
        .stdin(Stdio::null())
        .stderr(Stdio::piped())
        // Its own process group: a Ctrl-C at the terminal reaches the launcher only, which
        // lets the executor end the mission first.
        .process_group(0)
        .spawn()?;
    if let Some(f) = file.as_mut() {
        let _ = writeln!(
            f,
            "{} launcher: incarnation {incarnation}, pid {}: {}",
            terrain_node::logs::timestamp(),
            child.id(),
            command.join(" ")
        );
    }
    let stderr = child.stderr.take().expect("stderr is piped");
    let tee = std::thread::spawn(move || terrain_node::logs::tee_lines(stderr, file, on_line));
    Ok((child, tee))
}

/// Where a mission's logs are written while it runs: beside the run directory's staging
/// folder, on the same disk, never in the (possibly RAM-backed) state folder.
fn log_staging(out: &Path, domain: &str) -> PathBuf {
    terrain_record::rundir::hidden_sibling(out, &format!("logs-{domain}"))
}

/// The mission's logs go into the finished run directory, `<out>/logs/`; without one (the
/// mission failed) into `<out>.logs/` beside where it would have been. Returns where.
fn keep_logs(logs: &Path, out: &Path, started: SystemTime) -> Option<PathBuf> {
    let target = if run_written_since(out, started) {
        out.join("logs")
    } else {
        let mut name = out.file_name().unwrap_or_default().to_os_string();
        name.push(".logs");
        out.with_file_name(name)
    };
    match terrain_node::logs::move_folder(logs, &target) {
        Ok(()) => Some(target),
        Err(e) => {
            tracing::warn!(
                "mission: cannot move the logs from {} to {}: {e}",
                logs.display(),
                target.display()
            );
            None
        }
    }
}

/// The optional viewer process: started before the executor, never restarted, its recording
/// moved into the run directory at the end.
struct Viewer {
    child: Child,
    tee: std::thread::JoinHandle<()>,
    /// Where it writes `recording.rrd` while the mission runs.
    dir: PathBuf,
    reaped: bool,
}

/// What a viewer prints once it reads every service it shows.
const VIEWER_READY: &[u8] = b"viewer: ready";

/// Starts the viewer of `pipeline.viewer` and waits (up to the start-up timeout) until it reads
/// the mission's services, so that it misses no frame. A viewer that cannot start is logged and
/// left out: it never stops a mission.
fn start_viewer(args: &MissionArgs, domain: &str, config: &Path, logs: &Path) -> Option<Viewer> {
    let base = &args.config.pipeline.viewer;
    if base.is_empty() {
        return None;
    }
    let dir = terrain_record::rundir::hidden_sibling(&args.out, &format!("viewer-{domain}"));
    let mut command = base.clone();
    command.extend([
        "--domain".into(),
        domain.into(),
        "--config".into(),
        config.display().to_string(),
        "--out".into(),
        dir.display().to_string(),
    ]);
    let (tx, rx) = std::sync::mpsc::channel();
    let watch = move |line: &[u8]| {
        if line.starts_with(VIEWER_READY) {
            let _ = tx.send(());
        }
    };
    match spawn_watched(&command, 0, &logs.join("viewer.log"), watch) {
        Ok((mut child, tee)) => {
            let timeout = Duration::from_secs_f64(args.config.pipeline.startup_timeout_s);
            let t0 = Instant::now();
            let mut reaped = false;
            loop {
                match rx.recv_timeout(Duration::from_millis(20)) {
                    Ok(()) => {
                        tracing::info!("mission: started viewer (pid {})", child.id());
                        break;
                    }
                    // Its stderr is closed: it can no longer say it is ready.
                    Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                        std::thread::sleep(Duration::from_millis(20));
                    }
                    Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                }
                if let Ok(Some(status)) = child.try_wait() {
                    tracing::warn!(
                        "mission: the viewer (`{}`) exited before it was ready ({}); flying \
                         without it (logs/viewer.log)",
                        base.join(" "),
                        status_text(&status)
                    );
                    reaped = true;
                    break;
                }
                if t0.elapsed() > timeout {
                    tracing::warn!(
                        "mission: the viewer (`{}`) did not say it was ready within \
                         {timeout:?}; flying without waiting for it (logs/viewer.log)",
                        base.join(" ")
                    );
                    break;
                }
            }
            Some(Viewer {
                child,
                tee,
                dir,
                reaped,
            })
        }
        Err(e) => {
            tracing::warn!("mission: cannot start the viewer `{}`: {e}", base.join(" "));
            None
        }
    }
}

impl Viewer {
    /// True once it has exited (checked without waiting).
    fn exited(&mut self) -> bool {
        if !self.reaped && matches!(self.child.try_wait(), Ok(Some(_))) {
            self.reaped = true;
            return true;
        }
        false
    }

    /// Asks it to finish (SIGTERM), waits up to 10 s for its recording, then moves the
    /// recording into `out` if the run directory exists.
    fn finish(mut self, out: &Path, started: SystemTime) {
        if !self.reaped {
            signal_group(&self.child, libc::SIGTERM);
            let t0 = Instant::now();
            while !matches!(self.child.try_wait(), Ok(Some(_))) {
                if t0.elapsed() > Duration::from_secs(10) {
                    signal_group(&self.child, libc::SIGKILL);
                    let _ = self.child.wait();
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        join_within(self.tee, Duration::from_secs(5));
        let recording = self.dir.join("recording.rrd");
        if run_written_since(out, started)
            && recording.is_file()
            && let Err(e) = std::fs::rename(&recording, out.join("recording.rrd"))
        {
            tracing::warn!("mission: cannot move {}: {e}", recording.display());
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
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
    let bus = Bus::new(
        domain,
        Role::Launcher.name(),
        terrain_node::bus::Sizing::mission(&args.config),
    )?;
    // Before any other process opens the domain: its management segment is world-writable.
    match terrain_node::bus::restrict_domain_files(domain) {
        Ok(changed) if !changed.is_empty() => {
            tracing::debug!("mission: made {changed:?} owner-only");
        }
        Ok(_) => {}
        Err(e) => tracing::warn!("mission: cannot restrict the domain's files: {e}"),
    }
    let started = SystemTime::now();
    let logs = log_staging(&args.out, domain);
    if let Err(e) = terrain_node::logs::attach(&logs.join("launcher.log")) {
        tracing::warn!("mission: no log files: {}: {e}", logs.display());
    }
    let result = supervise(args, domain, config, state, bus, &logs, started);
    terrain_node::logs::detach();
    let kept = keep_logs(&logs, &args.out, started);
    match (result, kept) {
        (Err(e), Some(at)) => Err(anyhow::anyhow!(
            "{e:#}; the processes' logs are in {}",
            at.display()
        )),
        (r, _) => r,
    }
}

/// Starts the processes, supervises them to the end of the mission, and writes what it saw.
fn supervise(
    args: &MissionArgs,
    domain: &str,
    config: &Path,
    state: &Path,
    bus: Bus,
    logs: &Path,
    started: SystemTime,
) -> anyhow::Result<MissionReport> {
    let pipeline = &args.config.pipeline;
    let t0 = Instant::now();
    let mut procs: Vec<Proc> = Vec::new();
    let log_of = |role: Role| logs.join(format!("{role}.log"));
    let mut viewer = None;
    for role in ORDER {
        if role == Role::Executor {
            viewer = start_viewer(args, domain, config, logs);
        }
        let command = command_for(args, role, domain, config, state);
        match spawn(&command, 0, &log_of(role)) {
            Ok((child, tee)) => {
                tracing::info!("mission: started {role} (pid {})", child.id());
                procs.push(Proc {
                    role,
                    command,
                    child,
                    status: None,
                    restarts: 0,
                    crashes: Vec::new(),
                    restart_at: None,
                    tees: vec![tee],
                });
            }
            Err(e) => {
                terminate(&mut procs);
                if let Some(v) = viewer.take() {
                    v.finish(&args.out, started);
                }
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
        if viewer.as_mut().is_some_and(Viewer::exited) && recorder_done.is_none() {
            // Its ports go now: a stream waits for every reader it has.
            let cleaned = cleanup_domain(domain).unwrap_or(0);
            tracing::warn!(
                "mission: the viewer exited before the mission's end ({cleaned} dead nodes \
                 cleaned); flying on (logs/viewer.log)"
            );
        }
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
            if s.code() == Some(i32::from(terrain_node::EXIT_STORAGE)) {
                // A full or read-only disk: a restart would fail the same way.
                failure.get_or_insert(format!(
                    "the {} process (pid {}) cannot write its files (disk full or read-only; its error is above); stopping the mission",
                    p.role,
                    p.child.id()
                ));
            } else if pipeline.on_crash == CrashPolicy::Restart
                && p.restarts < pipeline.max_restarts
            {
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
                match spawn(&p.command, p.restarts, &log_of(p.role)) {
                    Ok((child, tee)) => {
                        p.tees.push(tee);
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
    if let Some(v) = viewer.take() {
        v.finish(&args.out, started);
    }
    // Every process has ended, so its stderr is closed and its log complete.
    for p in procs.iter_mut() {
        for tee in p.tees.drain(..) {
            join_within(tee, Duration::from_secs(5));
        }
    }
    // The launcher's own node goes before the domain is checked for what is left.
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_state_root_is_where_a_service_keeps_runtime_state() {
        let tmp = Path::new("/tmp");
        let user = Some(Path::new("/run/user/1000"));
        // (XDG_RUNTIME_DIR, uid, /run writable) -> root; a relative runtime directory is
        // not trusted.
        let cases = [
            (user, 1000, false, "/run/user/1000/terrain-ipp"),
            (None, 0, true, "/run/terrain-ipp"),
            (None, 0, false, "/tmp/terrain-ipp-0"),
            (None, 1000, true, "/tmp/terrain-ipp-1000"),
            (Some(Path::new("run")), 1000, false, "/tmp/terrain-ipp-1000"),
        ];
        for (xdg, uid, run, want) in cases {
            assert_eq!(default_state_root(xdg, uid, run, tmp), Path::new(want));
        }
    }

    #[test]
    fn only_launcher_domains_name_a_pid() {
        assert_eq!(domain_pid("tipp123x4fa0"), Some(123));
        assert_eq!(domain_pid("tipp123x4fa0s"), Some(123));
        assert_eq!(domain_pid(&fresh_domain()), Some(std::process::id()));
        for other in [
            "tipp",
            "tippx12",
            "tipp12x",
            "tipp12xzz",
            "bustypes12",
            "tipp1a2x3",
        ] {
            assert_eq!(domain_pid(other), None, "{other}");
        }
    }

    #[test]
    fn an_owner_record_tells_a_live_launcher_from_a_reused_pid() {
        let dir = std::env::temp_dir().join(format!("tipp-owner-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        private_dir(&dir).unwrap();
        let me = std::process::id();
        let domain = format!("tipp{me}x1");
        write_owner(&dir).unwrap();
        assert_eq!(launcher_gone(&domain, Some(&dir)), None);
        // The same pid with another start time: a process that reused the launcher's pid.
        let (start, _) = proc_start(me).unwrap();
        std::fs::write(
            dir.join(OWNER_FILE),
            format!("pid {me}\nstart {}\n", start + 1),
        )
        .unwrap();
        let why = launcher_gone(&domain, Some(&dir)).unwrap();
        assert!(why.contains("is now another process"), "{why}");
        // No owner record: the running pid in the name keeps the domain.
        std::fs::remove_file(dir.join(OWNER_FILE)).unwrap();
        assert_eq!(launcher_gone(&domain, Some(&dir)), None);
        // A process that has exited and been reaped.
        let mut child = Command::new("true").spawn().unwrap();
        let pid = child.id();
        child.wait().unwrap();
        let why = launcher_gone(&format!("tipp{pid}x1"), None).unwrap();
        assert!(why.contains(&format!("no process {pid}")), "{why}");
        use std::os::unix::fs::PermissionsExt as _;
        let mode = std::fs::metadata(&dir).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o700);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
