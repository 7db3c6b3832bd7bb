//! A real lockstep quick mission with a Python peer attached: the peer starts first and reads
//! the mission's domain from its stdin, so it opens the services while they are being created.
#![allow(dead_code)] // each test crate uses its own subset

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Command, Stdio};

/// What a mission with a Python peer left: the launcher's log, the peer's stdout and stderr.
pub struct Flown {
    pub log: String,
    pub peer_out: String,
    pub peer_err: String,
}

/// Fails unless `python3` imports numpy and iceoryx2 (scripts/test.sh's .venv does).
pub fn require_python_packages() {
    let probe = Command::new("python3")
        .args(["-c", "import numpy, iceoryx2"])
        .output()
        .expect("python3 runs");
    assert!(
        probe.status.success(),
        "python3 lacks numpy or iceoryx2 (run scripts/test.sh, or install python/requirements.txt into .venv): {}",
        String::from_utf8_lossy(&probe.stderr)
    );
}

/// Flies configs/quick.toml in lockstep into `out` with `python3 SCRIPT --domain - ARGS`
/// attached; asserts that the launcher and the peer both succeed.
pub fn fly_with_peer(script: &str, args: &[&str], out: &Path) -> Flown {
    let quick = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/quick.toml");
    fly_with_peer_on(&quick, script, args, out)
}

/// [`fly_with_peer`] with another config.
pub fn fly_with_peer_on(config: &Path, script: &str, args: &[&str], out: &Path) -> Flown {
    require_python_packages();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut peer = Command::new("python3")
        .arg(root.join(script))
        .args(["--domain", "-"])
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut launcher = Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
        .args(["mission", "--clock", "lockstep", "--config"])
        .arg(config)
        .arg("--out")
        .arg(out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut log = Vec::new();
    let mut lines = BufReader::new(launcher.stderr.take().unwrap()).lines();
    let mut domain = None;
    for line in lines.by_ref() {
        let line = line.unwrap();
        if let Some((_, rest)) = line.split_once("processes started in domain ") {
            domain = rest.split_whitespace().next().map(str::to_string);
        }
        log.push(line);
        if domain.is_some() {
            break;
        }
    }
    let domain = domain.unwrap_or_else(|| panic!("the launcher names no domain: {log:?}"));
    let mut stdin = peer.stdin.take().unwrap();
    writeln!(stdin, "{domain}").unwrap();
    drop(stdin);
    // Read the rest of the log so the launcher never blocks on it.
    log.extend(lines.map_while(Result::ok));
    let log = log.join("\n");
    assert!(launcher.wait().unwrap().success(), "{log}");
    let peer = peer.wait_with_output().unwrap();
    let flown = Flown {
        log,
        peer_out: String::from_utf8_lossy(&peer.stdout).into_owned(),
        peer_err: String::from_utf8_lossy(&peer.stderr).into_owned(),
    };
    assert!(
        peer.status.success(),
        "{script}: {}{}",
        flown.peer_out,
        flown.peer_err
    );
    flown
}
