//! Crash and restart: every pipeline process is SIGKILLed in turn at a random moment of a real
//! mission; the launcher restarts it, it restores itself from its state directory, and the
//! mission ends with exactly the map of the same mission without a crash.

mod common;

use common::*;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use terrain_config::Config;
use terrain_mapping::{Block, Measurement, Par, prior_map};

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("terrain-recovery-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A seed from the clock, printed, so a failure can be replayed with TERRAIN_RECOVERY_SEED.
fn test_seed() -> u64 {
    let seed = std::env::var("TERRAIN_RECOVERY_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .subsec_nanos() as u64
        });
    eprintln!("recovery test seed {seed} (set TERRAIN_RECOVERY_SEED={seed} to replay)");
    seed
}

/// splitmix64: enough randomness for kill times.
fn next_random(state: &mut u64) -> f64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    (z ^ (z >> 31)) as f64 / u64::MAX as f64
}

/// A running mission whose log lines arrive on a channel (read by a thread, so the pipe never
/// fills), with the pid of every role as the launcher reports it.
struct Mission {
    child: std::process::Child,
    lines: mpsc::Receiver<String>,
    log: Vec<String>,
}

impl Mission {
    fn start(args: &[&str], config: &Path, out: &Path) -> Self {
        Self::start_with_env(args, config, out, &[])
    }

    fn start_with_env(args: &[&str], config: &Path, out: &Path, env: &[(&str, &str)]) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
            .envs(env.iter().copied())
            .arg("mission")
            .arg("--config")
            .arg(config)
            .args(args)
            .arg("--out")
            .arg(out)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let rx = stderr_lines(&mut child);
        Self {
            child,
            lines: rx,
            log: Vec::new(),
        }
    }

    /// Reads lines until one contains `what`; returns it.
    fn wait_for(&mut self, what: &str, timeout: Duration) -> String {
        let t0 = Instant::now();
        loop {
            let left = timeout.saturating_sub(t0.elapsed());
            match self.lines.recv_timeout(left) {
                Ok(l) => {
                    self.log.push(l.clone());
                    if l.contains(what) {
                        return l;
                    }
                }
                Err(_) => panic!("no `{what}` in the log:\n{}", self.log.join("\n")),
            }
        }
    }

    /// The newest pid of `role` (a restart logs `restarted ROLE (pid N`).
    fn pid_of(&mut self, role: &str) -> i32 {
        while let Ok(l) = self.lines.try_recv() {
            self.log.push(l);
        }
        let key = format!("started {role} (pid ");
        self.log
            .iter()
            .filter_map(|l| l.split(&key).nth(1))
            .filter_map(|r| r.split(')').next()?.parse().ok())
            .next_back()
            .unwrap_or_else(|| panic!("no pid of {role} in:\n{}", self.log.join("\n")))
    }

    fn finish(mut self) -> (bool, String) {
        let ok = self.child.wait().unwrap().success();
        self.log.extend(self.lines.iter());
        (ok, self.log.join("\n"))
    }
}

fn kill(pid: i32) {
    // SAFETY: plain kill(2) on a pid this test's launcher started.
    let r = unsafe { libc::kill(pid, libc::SIGKILL) };
    assert_eq!(r, 0, "kill {pid}");
}

const ROLES: [&str; 5] = ["ingest", "fusion", "planner", "executor", "recorder"];

/// The missions of this file run one after the other: each kills processes at random moments,
/// and the restart timing they check is the pipeline's own, not two missions' contention.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

#[test]
fn every_process_killed_mid_mission_is_restarted_and_nothing_is_lost() {
    let _serial = one_at_a_time();
    let d = scratch("lockstep");
    // Checkpoints every 4 frames, so a restart restores checkpoint + journal tail. A short
    // startup timeout makes a recorder that waits for a report in vain fail fast.
    let extra = "\n[pipeline]\ncheckpoint_every = 4\nstartup_timeout_s = 30\n";
    let text = std::fs::read_to_string(root().join("configs/quick.toml")).unwrap() + extra;
    let config = d.join("quick.toml");
    std::fs::write(&config, text).unwrap();
    kill_each_role(&d, &config, &["map_mean.npy", "map_cov.npy"]);
    std::fs::remove_dir_all(&d).unwrap();
}

/// The same on a tiled map, whose planner waits on fusion for every window and keeps the map
/// from snapshots of the cells that changed: fusion killed while a window is asked for is asked
/// again, a restarted planner or recorder rebuilds its copy of the map, and the recorder
/// rebuilds the same blocks.
#[test]
fn every_process_killed_mid_mission_on_a_tiled_map_is_restarted_and_nothing_is_lost() {
    let _serial = one_at_a_time();
    let d = scratch("tiled");
    let config = tiled_wide(&d, "\n[pipeline]\nstartup_timeout_s = 30\n");
    kill_each_role(
        &d,
        &config,
        &["map_mean.npy", "map_var.npy", "map_cov_blocks.npy"],
    );
    std::fs::remove_dir_all(&d).unwrap();
}

/// Flies `config` once, then once per role with that role killed at a random frame (and once
/// with fusion aborting between journal and report): every run records what the first did.
fn kill_each_role(d: &Path, config: &Path, maps: &[&str]) {
    let config = config.to_path_buf();
    let baseline = d.join("baseline");
    let m = Mission::start(&[], &config, &baseline);
    let (ok, log) = m.finish();
    assert!(ok, "{log}");
    let frames = json(&baseline.join("summary.json"))["frames"]
        .as_u64()
        .unwrap();
    let mut rng = test_seed();
    for role in ROLES {
        let out = d.join(format!("kill-{role}"));
        let mut m = Mission::start(&[], &config, &out);
        m.wait_for("pipeline up", Duration::from_secs(120));
        // A random moment of the flight, on the mission's own clock (the recorder logs every
        // frame): after frame k of the first 80%, plus up to 20 ms.
        let k = (next_random(&mut rng) * 0.8 * frames as f64) as u64;
        m.wait_for(&format!("capture {k:>3} at"), Duration::from_secs(120));
        let delay = Duration::from_secs_f64(0.02 * next_random(&mut rng));
        std::thread::sleep(delay);
        let pid = m.pid_of(role);
        // SAFETY: kill(2) on a pid this test's launcher started.
        let r = unsafe { libc::kill(pid, libc::SIGKILL) };
        if r != 0 {
            let (_, log) = m.finish();
            panic!("cannot kill {role} (pid {pid}) after frame {k}:\n{log}");
        }
        eprintln!("killed {role} (pid {pid}) {delay:?} after frame {k}");
        let (ok, log) = m.finish();
        assert!(ok, "mission with {role} killed failed:\n{log}");
        assert!(
            log.contains(&format!("restarted {role} (pid")),
            "{role} was not restarted:\n{log}"
        );
        only_restart(&out, role, &log);
        for f in maps {
            let worst = worst_difference(&npy(&out.join(f)), &npy(&baseline.join(f)));
            assert!(worst <= 1e-9, "{role} killed: {f} differs by {worst}");
        }
        same_record(&out, &baseline, &format!("{role} killed"));
        let procs = json(&out.join("processes.json"));
        let entry = procs["processes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["name"] == role)
            .unwrap()
            .clone();
        assert_eq!(
            entry["crashes"][0]["status"], "killed by signal 9",
            "{entry}"
        );
        assert!(
            procs["stale_files_removed"].as_array().unwrap().is_empty(),
            "{procs}"
        );
        // Both incarnations log into the same file, each opened by the launcher's line.
        let text = std::fs::read_to_string(out.join(format!("logs/{role}.log"))).unwrap();
        for n in [0, 1] {
            assert!(
                text.contains(&format!("launcher: incarnation {n}, pid")),
                "{text}"
            );
        }
    }

    // The narrowest window: fusion dies after journaling a frame but before its report goes
    // out. The restarted fusion restores that frame and must still get its report to the
    // recorder; otherwise the recorder waits out its timeout and restarts.
    let out = d.join("abort-after-journal");
    let frame = (frames / 2).to_string();
    let m = Mission::start_with_env(
        &[],
        &config,
        &out,
        &[(
            "TERRAIN_IPP_FAULT_FUSION_ABORT_AFTER_JOURNAL",
            frame.as_str(),
        )],
    );
    let (ok, log) = m.finish();
    assert!(ok, "fusion aborted after journaling frame {frame}:\n{log}");
    assert!(log.contains("aborting before its report"), "{log}");
    only_restart(&out, "fusion", &log);
    same_record(&out, &baseline, "abort after journal");
}

/// `role` was restarted once, and nothing else was.
fn only_restart(out: &Path, role: &str, log: &str) {
    let s = json(&out.join("summary.json"));
    let supervision = &s["supervision"];
    assert_eq!(supervision["restarts"][role], 1, "{supervision}");
    assert_eq!(supervision["total_restarts"], 1, "{supervision}\n{log}");
}

/// The same frames, each fused once, with the same measurements, metrics and flown path.
fn same_record(out: &Path, baseline: &Path, what: &str) {
    for f in ["measurements.csv", "metrics.csv", "trajectory.csv"] {
        assert_eq!(
            std::fs::read_to_string(out.join(f)).unwrap(),
            std::fs::read_to_string(baseline.join(f)).unwrap(),
            "{what}: {f} differs"
        );
    }
}

/// Measurements of `measurements.csv` by frame, in frame order.
fn batches(path: &Path) -> Vec<Vec<Measurement>> {
    let text = std::fs::read_to_string(path).unwrap();
    let names: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let at = |name: &str| {
        names
            .iter()
            .position(|c| *c == name)
            .unwrap_or_else(|| panic!("{name} in {names:?}"))
    };
    let (frame, row, c, rows, cols, value, variance) = (
        at("frame"),
        at("row"),
        at("col"),
        at("block_rows"),
        at("block_cols"),
        at("value"),
        at("variance"),
    );
    let mut out: Vec<Vec<Measurement>> = Vec::new();
    let mut last = None;
    for l in text.lines().skip(1) {
        let v: Vec<&str> = l.split(',').collect();
        let f: u64 = v[frame].parse().unwrap();
        if last != Some(f) {
            out.push(Vec::new());
            last = Some(f);
        }
        out.last_mut().unwrap().push(Measurement {
            block: Block {
                row: v[row].parse().unwrap(),
                col: v[c].parse().unwrap(),
                rows: v[rows].parse().unwrap(),
                cols: v[cols].parse().unwrap(),
            },
            value: v[value].parse().unwrap(),
            variance: v[variance].parse().unwrap(),
        });
    }
    out
}

#[test]
fn fusion_killed_in_a_realtime_flight_restores_every_acknowledged_batch() {
    let _serial = one_at_a_time();
    let d = scratch("realtime");
    let config_path = root().join("configs/quick.toml");
    let out = d.join("m");
    let mut m = Mission::start(
        &["--clock", "realtime", "--speed", "4", "--budget-s", "40"],
        &config_path,
        &out,
    );
    m.wait_for("pipeline up", Duration::from_secs(120));
    // Mid-flight: after a few frames are fused.
    m.wait_for("capture   4", Duration::from_secs(60));
    let pid = m.pid_of("fusion");
    kill(pid);
    let (ok, log) = m.finish();
    assert!(ok, "{log}");
    assert!(log.contains("restarted fusion (pid"), "{log}");
    assert!(log.contains("fusion: restored"), "{log}");
    let s = json(&out.join("summary.json"));
    assert_eq!(s["supervision"]["restarts"]["fusion"], 1);
    assert_eq!(s["pipeline"]["fusion_epoch"], 1, "{}", s["pipeline"]);
    // Every capture of the flight is in the map, once: the final map is the prior with exactly
    // the recorded batches fused, in frame order.
    let frames = s["frames"].as_u64().unwrap() as usize;
    let recorded = batches(&out.join("measurements.csv"));
    assert_eq!(recorded.len(), frames, "one batch per capture");
    let metrics = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
    assert_eq!(metrics.lines().count() - 1, frames);
    let config = Config::load(&config_path).unwrap();
    let mut map = prior_map(&config, Par::Seq).unwrap();
    for b in &recorded {
        map.fuse(b).unwrap();
    }
    let worst = worst_difference(&npy(&out.join("map_cov.npy")), map.covariance());
    assert!(worst <= 1e-9, "covariance differs by {worst}");
    let worst = worst_difference(&npy(&out.join("map_mean.npy")), &map.mean);
    assert!(worst <= 1e-9, "mean differs by {worst}");
    std::fs::remove_dir_all(&d).unwrap();
}
