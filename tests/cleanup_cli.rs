//! Clean-up after a launcher's death (`terrain-ipp clean`, and `mission` on its start): real
//! launchers killed with SIGKILL, real state folders and real iceoryx2 files in shared memory.

mod common;

use common::*;
use std::ffi::OsStr;
use std::io::{BufRead, BufReader};
use std::os::unix::fs::PermissionsExt as _;
use std::os::unix::process::ExitStatusExt as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};

/// Every `clean` and every mission's start removes any dead launcher's iceoryx2 files, whatever
/// its state root: the tests that leave a dead launcher's files to be found take turns.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
}

/// Waits for this test's turn; returns its scratch folder, its state root (not yet made) and
/// the quick preset with that root.
fn take_turn(
    name: &str,
) -> (
    std::sync::MutexGuard<'static, ()>,
    PathBuf,
    PathBuf,
    PathBuf,
) {
    let turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let d = scratch("terrain-cleanup", name);
    let root = d.join("state-root");
    let config = config_with_root(&d, &root);
    (turn, d, root, config)
}

/// The quick preset with its state folders under `root`.
fn config_with_root(dir: &Path, root: &Path) -> PathBuf {
    let text = std::fs::read_to_string(common::root().join("configs/quick.toml")).unwrap();
    let config = dir.join("quick.toml");
    std::fs::write(
        &config,
        format!(
            "{text}\n[pipeline]\nstate_root = {:?}\n",
            root.display().to_string()
        ),
    )
    .unwrap();
    config
}

/// A realtime mission, long enough to be surely in flight while the test acts on it. Returns
/// the launcher, its domain, and a thread that reads its log (and its children's, which share
/// the pipe) to the end: the pipe closes once every process of the mission has exited.
fn start_mission(
    config: &Path,
    out: &Path,
    budget_s: &str,
) -> (Child, String, std::thread::JoinHandle<Vec<String>>) {
    let (config, out) = (config.as_os_str(), out.as_os_str());
    let args = ["mission", "--clock", "realtime", "--budget-s", budget_s];
    let mut cmd = bin();
    cmd.args(args)
        .args([OsStr::new("--config"), config, OsStr::new("--out"), out]);
    let mut child = cmd
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let mut seen = Vec::new();
    let mut domain = None;
    for line in lines.by_ref() {
        let line = line.unwrap();
        if let Some(rest) = line.split("started in domain ").nth(1) {
            domain = rest.split_whitespace().next().map(str::to_string);
        }
        seen.push(line);
        if domain.is_some() {
            break;
        }
    }
    let domain = domain.unwrap_or_else(|| panic!("no domain named:\n{}", seen.join("\n")));
    let rest = std::thread::spawn(move || {
        seen.extend(lines.map_while(Result::ok));
        seen
    });
    (child, domain, rest)
}

/// Starts a mission and SIGKILLs its launcher mid-flight; returns the dead launcher's domain
/// once every process of the mission has exited.
fn kill_a_launcher(config: &Path, out: &Path) -> String {
    let (mut child, domain, log) = start_mission(config, out, "120");
    // SAFETY: signalling a child we started and have not yet reaped.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGKILL);
    }
    let status = child.wait().unwrap();
    assert_eq!(status.signal(), Some(libc::SIGKILL), "killed mid-mission");
    // Its children stop on their parent's death (PR_SET_PDEATHSIG) and close the log pipe.
    log.join().unwrap();
    domain
}

fn clean(config: &Path, dry_run: bool) -> Output {
    let mut cmd = bin();
    cmd.arg("clean").arg("--config").arg(config);
    if dry_run {
        cmd.arg("--dry-run");
    }
    let o = cmd.output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    o
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn mode(p: &Path) -> u32 {
    std::fs::metadata(p).unwrap().permissions().mode() & 0o7777
}

#[test]
fn clean_removes_a_killed_launchers_leftovers_and_keeps_a_live_mission() {
    let (_turn, d, root, config) = take_turn("clean");
    let (mut live, live_domain, live_log) = start_mission(&config, &d.join("live"), "20");
    let dead = kill_a_launcher(&config, &d.join("dead"));

    // What the dead launcher left: its state folder and its files in shared memory.
    let dead_folder = root.join(&dead);
    assert!(
        dead_folder.join("owner").exists(),
        "{}",
        dead_folder.display()
    );
    let dead_files = terrain_node::bus::domain_files(&dead);
    assert!(
        dead_files.iter().any(|f| f.starts_with("/dev/shm")),
        "{dead_files:?}"
    );

    // The live mission: private folders, and no world- or group-writable iceoryx2 files.
    let live_folder = root.join(&live_domain);
    for p in [&root, &live_folder, &live_folder.join("state")] {
        assert_eq!(mode(p), 0o700, "{}", p.display());
    }
    let live_files = terrain_node::bus::domain_files(&live_domain);
    assert!(
        live_files
            .iter()
            .any(|f| f.to_string_lossy().ends_with(".global_mgmt")),
        "{live_files:?}"
    );
    for f in &live_files {
        assert_eq!(mode(f) & 0o022, 0, "{} is {:o}", f.display(), mode(f));
    }

    let dry = stdout(&clean(&config, true));
    assert!(
        dry.contains(&format!("domain {dead}: its launcher")),
        "{dry}"
    );
    assert!(
        dry.contains(&format!("would remove {}", dead_folder.display())),
        "{dry}"
    );
    assert!(dead_folder.exists(), "a dry run removes nothing");
    assert_eq!(terrain_node::bus::domain_files(&dead), dead_files);

    let out = stdout(&clean(&config, false));
    assert!(
        out.contains(&format!("removed {}", dead_folder.display())),
        "{out}"
    );
    for f in &dead_files {
        assert!(out.contains(&format!("removed {}", f.display())), "{out}");
    }
    assert!(out.contains(&format!("kept domain {live_domain}")), "{out}");
    assert!(!dead_folder.exists());
    assert_eq!(
        terrain_node::bus::domain_files(&dead),
        Vec::<PathBuf>::new()
    );
    assert!(
        live.try_wait().unwrap().is_none(),
        "the live mission ended before clean ran: lengthen its budget"
    );
    assert!(live_folder.join("owner").exists());

    let again = stdout(&clean(&config, false));
    assert!(!again.contains(&dead), "{again}");

    let status = live.wait().unwrap();
    let log = live_log.join().unwrap();
    assert!(status.success(), "{}", log.join("\n"));
    assert!(d.join("live/summary.json").exists());
    assert!(!live_folder.exists(), "a mission removes its own folder");
    assert!(terrain_node::bus::domain_files(&live_domain).is_empty());
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn the_next_mission_removes_a_killed_launchers_leftovers() {
    let (_turn, d, root, config) = take_turn("next");
    clean(&config, true);
    assert!(!root.exists(), "clean makes no state root");
    let dead = kill_a_launcher(&config, &d.join("dead"));
    assert!(root.join(&dead).exists());
    assert!(!terrain_node::bus::domain_files(&dead).is_empty());

    let o = bin()
        .args(["mission", "--budget-s", "10", "--config"])
        .arg(&config)
        .arg("--out")
        .arg(d.join("next"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains(&format!("domain {dead}: its launcher")),
        "{}",
        stderr(&o)
    );
    assert!(!root.join(&dead).exists());
    assert!(terrain_node::bus::domain_files(&dead).is_empty());
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn a_relative_state_root_is_refused_naming_the_key() {
    let d = scratch("terrain-cleanup", "relative");
    let text = std::fs::read_to_string(common::root().join("configs/quick.toml")).unwrap();
    let config = d.join("relative.toml");
    std::fs::write(
        &config,
        format!("{text}\n[pipeline]\nstate_root = \"state\"\n"),
    )
    .unwrap();
    let o = bin()
        .arg("clean")
        .arg("--config")
        .arg(&config)
        .output()
        .unwrap();
    assert_fails_with(&o, "pipeline.state_root");
    std::fs::remove_dir_all(&d).unwrap();
}
