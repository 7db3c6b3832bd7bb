//! A disk that fills up during a mission, on a real (size-limited tmpfs) file system: the
//! process that cannot write stops the mission, not restarted, with an error naming the file;
//! nothing half-written appears at --out, and the previous run there stays whole and readable.
//!
//! Mounting needs root, which CI has; elsewhere these tests say so and pass only outside CI.

mod common;

use common::*;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// A tmpfs of `size` mounted at a fresh folder; unmounted on drop.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, size: &str) -> Option<Self> {
        std::fs::create_dir_all(dir).unwrap();
        // SAFETY: geteuid has no preconditions.
        if unsafe { libc::geteuid() } != 0 {
            assert!(
                std::env::var("CI").is_err(),
                "the disk-full tests need root (to mount a tmpfs), and CI runs as root"
            );
            eprintln!("skipped: not root, cannot mount a tmpfs");
            return None;
        }
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size},mode=0700")])
            .arg("tmpfs")
            .arg(dir)
            .status()
            .unwrap()
            .success();
        assert!(ok, "mount a tmpfs at {}", dir.display());
        Some(Self(dir.to_path_buf()))
    }

    /// Writes a file until the file system is full.
    fn fill(&self) {
        let mut f = std::fs::File::create(self.0.join("filler")).unwrap();
        let block = vec![7u8; 1 << 16];
        while f.write_all(&block).is_ok() {}
        let _ = f.sync_all();
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// Runs a realtime quick mission (long enough to fill the disk mid-flight), calls `during`
/// once the third capture is recorded, and returns (success, log).
fn mission(config: &Path, out: &Path, during: impl FnOnce()) -> (bool, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
        .arg("mission")
        .arg("--config")
        .arg(config)
        .args(["--clock", "realtime", "--speed", "4", "--budget-s", "60"])
        .arg("--out")
        .arg(out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let rx = stderr_lines(&mut child);
    let mut log = Vec::new();
    let t0 = Instant::now();
    let mut during = Some(during);
    loop {
        match rx.recv_timeout(Duration::from_millis(200)) {
            Ok(line) => {
                if line.contains("capture   2 at")
                    && let Some(f) = during.take()
                {
                    f();
                }
                log.push(line);
            }
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
            Err(mpsc::RecvTimeoutError::Timeout) => {}
        }
        assert!(
            t0.elapsed() < Duration::from_secs(240),
            "the mission did not stop:\n{}",
            log.join("\n")
        );
    }
    let ok = child.wait().unwrap().success();
    (ok, log.join("\n"))
}

fn quick_with(d: &Path, extra: &str) -> PathBuf {
    let text = std::fs::read_to_string(root().join("configs/quick.toml")).unwrap() + extra;
    let path = d.join("quick.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_run_disk_that_fills_mid_mission_stops_it_and_keeps_the_previous_run() {
    let d = scratch("disk", "run");
    let Some(disk) = Tmpfs::mount(&d.join("runs"), "48m") else {
        return;
    };
    let config = quick_with(&d, "");
    let out = disk.0.join("run");
    let (ok, log) = mission(&config, &out, || {});
    assert!(ok, "{log}");
    let previous = std::fs::read(out.join("summary.json")).unwrap();
    let previous_rows = std::fs::read(out.join("measurements.csv")).unwrap();

    let (ok, log) = mission(&config, &out, || disk.fill());
    assert!(!ok, "the mission succeeded on a full disk:\n{log}");
    assert!(log.contains("No space left on device"), "{log}");
    assert!(log.contains("measurements.csv"), "{log}");
    assert!(log.contains("cannot write its files"), "{log}");
    assert!(
        !log.contains("restarting it"),
        "a restart cannot cure a full disk:\n{log}"
    );
    // The previous run is untouched, and nothing else appeared in its place.
    assert_eq!(std::fs::read(out.join("summary.json")).unwrap(), previous);
    assert_eq!(
        std::fs::read(out.join("measurements.csv")).unwrap(),
        previous_rows
    );
    // What the failed mission recorded is kept beside it, in whole rows.
    let staged: Vec<PathBuf> = std::fs::read_dir(&disk.0)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.to_string_lossy().contains(".run.partial-"))
        .collect();
    assert_eq!(staged.len(), 1, "{staged:?}");
    let rows = std::fs::read_to_string(staged[0].join("measurements.csv")).unwrap();
    assert!(rows.lines().count() > 1, "{rows}");
    assert!(rows.ends_with('\n'), "a torn row was left");
    drop(disk);
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn a_state_disk_that_fills_mid_mission_stops_it_with_the_file_named() {
    let d = scratch("disk", "state");
    let Some(disk) = Tmpfs::mount(&d.join("state"), "48m") else {
        return;
    };
    let config = quick_with(
        &d,
        &format!("\n[pipeline]\nstate_root = \"{}\"\n", disk.0.display()),
    );
    let out = d.join("run");
    let (ok, log) = mission(&config, &out, || disk.fill());
    assert!(!ok, "the mission succeeded on a full disk:\n{log}");
    assert!(log.contains("cannot write to disk"), "{log}");
    assert!(log.contains("No space left on device"), "{log}");
    assert!(log.contains(&disk.0.display().to_string()), "{log}");
    assert!(!log.contains("restarting it"), "{log}");
    assert!(!out.exists(), "a run directory appeared");
    drop(disk);
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn a_run_directory_that_cannot_be_written_is_refused_before_the_mission() {
    let d = scratch("disk", "readonly");
    // Room enough for the run (the fit check passes), but read-only.
    let Some(disk) = Tmpfs::mount(&d.join("ro"), "64m") else {
        return;
    };
    let ok = Command::new("mount")
        .args(["-o", "remount,ro"])
        .arg(&disk.0)
        .status()
        .unwrap()
        .success();
    assert!(ok);
    let o = Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
        .arg("mission")
        .arg("--config")
        .arg(root().join("configs/quick.toml"))
        .arg("--out")
        .arg(disk.0.join("run"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(err.contains("the run directory cannot be written"), "{err}");
    assert!(err.contains("Read-only file system"), "{err}");
    assert!(
        !err.contains("started in domain"),
        "the pipeline started:\n{err}"
    );
    drop(disk);
    std::fs::remove_dir_all(&d).unwrap();
}
