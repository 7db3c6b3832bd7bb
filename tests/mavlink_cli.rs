//! End-to-end tests of the MAVLink executor: `terrain-ipp mission --mavlink` flies
//! configs/quick.toml in realtime through the whole pipeline against `terrain-ipp vehicle-sim`,
//! a MAVLink vehicle on a real loopback UDP socket.

mod common;

use common::*;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
}

/// A UDP port nobody is using right now.
fn free_port() -> u16 {
    let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    s.local_addr().unwrap().port()
}

struct Sim {
    child: Child,
    log: PathBuf,
}

/// Starts the vehicle simulator as a PX4 hovering at the quick config's start.
fn vehicle(dir: &Path, port: u16, extra: &[&str]) -> Sim {
    let log = dir.join("truth.csv");
    let child = bin()
        .args(["vehicle-sim", "--connect"])
        .arg(format!("udpout:127.0.0.1:{port}"))
        .args(["--start", "2,2,4", "--pilot-engage-after", "0.5", "--log"])
        .arg(&log)
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    Sim { child, log }
}

impl Drop for Sim {
    fn drop(&mut self) {
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
        }
        let _ = self.child.wait();
    }
}

fn mission(dir: &Path, port: u16, extra: &[&str]) -> Output {
    mission_with(dir, port, &root().join("configs/quick.toml"), extra)
}

/// `terrain-ipp mission --config CONFIG --mavlink udpin:127.0.0.1:PORT --budget-s 20 EXTRA
/// --out DIR/m`.
fn mission_command(dir: &Path, port: u16, config: &Path, extra: &[&str]) -> Command {
    let mut c = bin();
    c.arg("mission")
        .arg("--config")
        .arg(config)
        .arg("--mavlink")
        .arg(format!("udpin:127.0.0.1:{port}"))
        .args(["--budget-s", "20"])
        .args(extra)
        .arg("--out")
        .arg(dir.join("m"));
    c
}

fn mission_with(dir: &Path, port: u16, config: &Path, extra: &[&str]) -> Output {
    mission_command(dir, port, config, extra).output().unwrap()
}

/// (unix ns, x, y, altitude) rows of the simulator's truth log.
fn truth(path: &Path) -> Vec<(f64, [f64; 3])> {
    let text = std::fs::read_to_string(path).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').take(5).map(|x| x.parse().unwrap()).collect();
            (v[0], [v[2], v[3], v[4]])
        })
        .collect()
}

fn truth_at(log: &[(f64, [f64; 3])], t_ns: f64) -> [f64; 3] {
    let i = log
        .partition_point(|(t, _)| *t < t_ns)
        .clamp(1, log.len() - 1);
    let ((t0, p0), (t1, p1)) = (log[i - 1], log[i]);
    let w = ((t_ns - t0) / (t1 - t0)).clamp(0.0, 1.0);
    std::array::from_fn(|k| p0[k] + w * (p1[k] - p0[k]))
}

/// (frame, t_s, pose) of every capture in measurements.csv.
fn captures(run: &Path) -> Vec<(u64, f64, [f64; 3])> {
    let text = std::fs::read_to_string(run.join("measurements.csv")).unwrap();
    let mut out: Vec<(u64, f64, [f64; 3])> = Vec::new();
    for l in text.lines().skip(1) {
        let v: Vec<&str> = l.split(',').collect();
        let frame: u64 = v[0].parse().unwrap();
        if out.last().is_some_and(|c| c.0 == frame) {
            continue;
        }
        let f = |i: usize| v[i].parse::<f64>().unwrap();
        out.push((frame, f(1), [f(2), f(3), f(4)]));
    }
    out
}

/// (unix ns, mode, setpoints accepted so far) of every row of the simulator's truth log.
fn truth_rows(path: &Path) -> Vec<(f64, String, u64)> {
    let text = std::fs::read_to_string(path).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            (
                v[0].parse().unwrap(),
                v[8].to_string(),
                v[10].parse().unwrap(),
            )
        })
        .collect()
}

/// When the last setpoint before `before` (unix ns) arrived: the last row whose count grew.
fn last_setpoint(rows: &[(f64, String, u64)], before: f64) -> f64 {
    rows.windows(2)
        .take_while(|w| w[1].0 < before)
        .filter(|w| w[1].2 > w[0].2)
        .map(|w| w[1].0)
        .fold(rows.first().map_or(0.0, |r| r.0), f64::max)
}

fn ok(o: &Output) {
    assert!(o.status.success(), "{}", stderr(o));
}

/// Every frame 0..frames is in the run directory, and the summary says so.
fn nothing_lost(run: &Path) -> serde_json::Value {
    let summary = json(&run.join("summary.json"));
    let frames = summary["frames"].as_u64().unwrap();
    let caps = captures(run);
    let numbers: Vec<u64> = caps.iter().map(|c| c.0).collect();
    assert_eq!(numbers, (0..frames).collect::<Vec<_>>(), "{summary:#}");
    summary
}

#[test]
fn a_mission_flies_through_the_vehicle_and_captures_carry_its_reported_pose() {
    let d = scratch("mavlink", "clean");
    let port = free_port();
    // A vehicle slower than the plans (1 m/s): where it is differs from the plan.
    let sim = vehicle(
        &d,
        port,
        &[
            "--max-speed-mps",
            "1",
            "--event",
            "6:garbage",
            "--event",
            "9:garbage",
        ],
    );
    let config = quick_with(&d, |t| {
        format!("{t}\n[mavlink]\ncamera_trigger = \"digicam\"\n")
    });
    let o = mission_with(&d, port, &config, &[]);
    ok(&o);
    let run = d.join("m");
    let summary = nothing_lost(&run);
    let ex = &summary["executor"];
    assert_eq!(ex["kind"], "mavlink", "{summary:#}");
    assert_eq!(ex["ended"], "budget", "{summary:#}");
    let caps = captures(&run);
    assert!(caps.len() >= 8, "{} captures in 20 s at 0.5 Hz", caps.len());
    // Reported, not planned: each pose matches the simulator's own position at that instant.
    let log = truth(&sim.log);
    let origin = ex["origin_unix_ns"].as_f64().unwrap();
    for (frame, t, pose) in &caps {
        let p = truth_at(&log, origin + t * 1e9);
        let err = (0..3).map(|k| (p[k] - pose[k]).powi(2)).sum::<f64>().sqrt();
        assert!(
            err < 0.5,
            "frame {frame} at t = {t}: pose {pose:?}, truth {p:?}"
        );
    }
    // The garbage was counted, and nothing broke.
    let link = &ex["link"];
    assert_eq!(link["camera_triggers"].as_u64(), Some(caps.len() as u64));
    for key in [
        "garbage_bytes",
        "crc_errors",
        "unknown_messages",
        "foreign",
        "non_finite",
    ] {
        assert!(link[key].as_u64().unwrap() > 0, "{key}: {summary:#}");
    }
    // The plan at the capture instants (tracking.csv, 20 Hz) was often far from the vehicle:
    // the poses above are the reported ones, not the plan's.
    let tracking = std::fs::read_to_string(run.join("tracking.csv")).unwrap();
    let planned: Vec<(f64, [f64; 3])> = tracking
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            (v[0], [v[2], v[3], v[4]])
        })
        .collect();
    assert!(planned.len() > 300, "20 s at 20 Hz: {}", planned.len());
    let off_plan = caps
        .iter()
        .filter(|(_, t, pose)| {
            let i = planned.partition_point(|p| p.0 < *t).min(planned.len() - 1);
            let p = planned[i].1;
            (0..3).map(|k| (p[k] - pose[k]).powi(2)).sum::<f64>().sqrt() > 0.5
        })
        .count();
    assert!(
        off_plan > 0,
        "every capture was on the plan: the test cannot tell"
    );
    assert!(
        ex["tracking"]["error_max_m"].as_f64().unwrap() > 0.5,
        "{summary:#}"
    );
    assert!(run.join("tracking.png").is_file());
    drop(sim);
    std::fs::remove_dir_all(&d).unwrap();
}

/// Flies quick.toml against a simulator started with `sim_args`; checks the mission succeeded
/// with nothing lost and returns the scratch folder, the simulator and the summary.
fn fly(name: &str, sim_args: &[&str], mission_args: &[&str]) -> (PathBuf, Sim, serde_json::Value) {
    let d = scratch("mavlink", name);
    let port = free_port();
    let sim = vehicle(&d, port, sim_args);
    ok(&mission(&d, port, mission_args));
    let summary = nothing_lost(&d.join("m"));
    (d, sim, summary)
}

#[test]
fn ten_percent_packet_loss_still_completes() {
    let (d, _sim, summary) = fly("loss", &["--loss", "0.1"], &[]);
    assert_eq!(summary["executor"]["ended"], "budget", "{summary:#}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn a_link_drop_longer_than_the_timeout_pauses_and_the_mission_resumes() {
    // quick.toml keeps the default link_timeout_s = 3.5: drop for 4.5 s.
    let (d, _sim, summary) = fly("drop", &["--event", "5:drop:4.5"], &["--take-control"]);
    let ex = &summary["executor"];
    assert_eq!(ex["ended"], "budget", "{summary:#}");
    assert_eq!(ex["link"]["link_losses"], 1, "{summary:#}");
    let pauses = ex["pauses"].as_array().unwrap();
    assert_eq!(pauses.len(), 1, "{summary:#}");
    assert_eq!(pauses[0]["cause"], "link-lost", "{summary:#}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn the_pilot_taking_over_stops_the_setpoints_within_100_ms_and_ends_the_mission() {
    // The mode never comes back: after resume_s the mission ends, with everything recorded.
    let (d, sim, summary) = fly("pilot", &["--event", "6:mode-away"], &[]);
    assert_eq!(summary["executor"]["ended"], "pilot", "{summary:#}");
    // The truth log has the mode and the setpoints accepted so far at every 10 ms step.
    let rows = truth_rows(&sim.log);
    let first_offboard = rows.iter().position(|r| r.1 == "OFFBOARD").unwrap();
    let away = first_offboard
        + rows[first_offboard..]
            .iter()
            .position(|r| r.1 != "OFFBOARD")
            .expect("the simulator left OFFBOARD");
    let switched = rows[away].0;
    // The last setpoint of the mission's stream: the count stops growing within 100 ms ...
    let last = last_setpoint(&rows[away..], switched + 0.5e9);
    assert!(
        last - switched <= 100e6,
        "setpoints went on {:.0} ms after the switch",
        (last - switched) * 1e-6
    );
    // ... and stays put for at least half a second after that.
    let count_then = rows.iter().find(|r| r.0 >= last).unwrap().2;
    assert!(
        rows.iter()
            .filter(|r| r.0 > last && r.0 < last + 0.5e9)
            .all(|r| r.2 == count_then),
        "setpoints resumed within 0.5 s of the last one"
    );
    drop(sim);
    std::fs::remove_dir_all(&d).unwrap();
}

/// quick.toml with `edit` applied, written into `dir`.
fn quick_with(dir: &Path, edit: impl Fn(String) -> String) -> PathBuf {
    let text = std::fs::read_to_string(root().join("configs/quick.toml")).unwrap();
    let path = dir.join("config.toml");
    std::fs::write(&path, edit(text)).unwrap();
    path
}

#[test]
fn an_ardupilot_flies_a_too_fast_plan_slowed_down_to_the_limits() {
    let d = scratch("mavlink", "slowed");
    let port = free_port();
    let _sim = vehicle(&d, port, &["--autopilot", "ardupilot"]);
    // A lawnmower planned for 6 m/s and 30 m/s^2 where the vehicle may fly 1.5 m/s.
    let config = quick_with(&d, |t| {
        t.replace("[coverage]\n", "[coverage]\nspeed_mps = 6.0\n")
            .replace("max_speed_mps = 4.0", "max_speed_mps = 1.5")
            .replace("max_accel_mps2 = 3.0", "max_accel_mps2 = 30.0")
    });
    let o = mission_with(&d, port, &config, &["--planner", "coverage"]);
    ok(&o);
    let summary = nothing_lost(&d.join("m"));
    let ex = &summary["executor"];
    assert_eq!(ex["plans_slowed"], 1, "{summary:#}");
    let plans = std::fs::read_to_string(d.join("m/plans.csv")).unwrap();
    let header: Vec<&str> = plans.lines().next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == "time_scale").unwrap();
    let scale: f64 = plans
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .nth(col)
        .unwrap()
        .parse()
        .unwrap();
    assert!(scale > 1.2, "time scale {scale}");
    // Slowed to what the vehicle can fly: it tracks the setpoints closely.
    assert!(
        ex["tracking"]["error_p95_m"].as_f64().unwrap() < 0.5,
        "{summary:#}"
    );
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn bad_mavlink_options_are_refused_naming_the_value() {
    let d = scratch("mavlink", "flags");
    let o = mission(&d, 1, &["--clock", "lockstep"]);
    assert_fails_with(&o, "--clock lockstep");
    let o = mission(&d, 1, &["--speed", "2"]);
    assert_fails_with(&o, "--speed = 2");
    let o = bin()
        .args(["mission", "--mavlink", "udp://127.0.0.1:1", "--out"])
        .arg(d.join("m"))
        .output()
        .unwrap();
    assert_fails_with(&o, "`mavlink.url` = \"udp://127.0.0.1:1\"");
    let o = bin()
        .args([
            "vehicle-sim",
            "--connect",
            "udpout:127.0.0.1:1",
            "--rate-hz",
            "80",
        ])
        .output()
        .unwrap();
    assert_fails_with(&o, "--rate-hz");
    assert!(!d.join("m").exists());
    std::fs::remove_dir_all(&d).unwrap();
}

/// A mission whose launcher log is read line by line on a thread, as it runs.
struct Running {
    child: Child,
    lines: std::sync::mpsc::Receiver<String>,
    log: Vec<String>,
}

impl Running {
    fn start(dir: &Path, port: u16, extra: &[&str]) -> Self {
        use std::io::BufRead;
        let quick = root().join("configs/quick.toml");
        let mut child = mission_command(dir, port, &quick, extra)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let stderr = child.stderr.take().unwrap();
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stderr)
                .lines()
                .map_while(Result::ok)
            {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Self {
            child,
            lines,
            log: Vec::new(),
        }
    }

    /// Reads the log until a line contains `needle`; returns that line.
    fn wait_for(&mut self, needle: &str) -> String {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
        while std::time::Instant::now() < deadline {
            if let Ok(line) = self.lines.recv_timeout(std::time::Duration::from_secs(1)) {
                self.log.push(line.clone());
                if line.contains(needle) {
                    return line;
                }
            }
        }
        panic!("no log line with {needle:?}:\n{}", self.log.join("\n"));
    }

    fn finish(mut self) -> (std::process::ExitStatus, String) {
        let status = self.child.wait().unwrap();
        self.log.extend(self.lines.try_iter());
        (status, self.log.join("\n"))
    }
}

#[test]
fn ctrl_c_holds_then_stops_and_everything_captured_is_recorded() {
    let d = scratch("mavlink", "sigint");
    let port = free_port();
    let sim = vehicle(&d, port, &[]);
    let mut m = Running::start(&d, port, &[]);
    m.wait_for("mission starts");
    m.wait_for("capture   3");
    let interrupted = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as f64;
    unsafe {
        libc::kill(m.child.id() as libc::pid_t, libc::SIGINT);
    }
    let (status, log) = m.finish();
    assert!(
        !status.success(),
        "an interrupted mission is not a success\n{log}"
    );
    assert!(log.contains("interrupted"), "{log}");
    assert!(d.join("m/summary.json").is_file(), "{log}");
    let summary = nothing_lost(&d.join("m"));
    assert_eq!(summary["executor"]["ended"], "interrupted", "{summary:#}");
    assert!(summary["frames"].as_u64().unwrap() >= 4, "{summary:#}");
    // The executor held for a second, then the stream stopped for good.
    let rows = truth_rows(&sim.log);
    let last_setpoint = last_setpoint(&rows, f64::INFINITY);
    let after = (last_setpoint - interrupted) * 1e-9;
    assert!(
        (0.5..3.0).contains(&after),
        "last setpoint {after:.2} s after the interrupt"
    );
    drop(sim);
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn a_crashed_executor_reattaches_and_resumes_once_the_vehicle_is_commanded_again() {
    let d = scratch("mavlink", "crash");
    let port = free_port();
    let _sim = vehicle(&d, port, &[]);
    let mut m = Running::start(&d, port, &["--take-control"]);
    let started = m.wait_for("started executor (pid ");
    let pid: i32 = started
        .split("(pid ")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .and_then(|s| s.parse().ok())
        .unwrap();
    m.wait_for("capture   3");
    unsafe {
        libc::kill(pid, libc::SIGKILL);
    }
    // The PX4 falls to AUTO.LOITER without setpoints; the new executor asks for OFFBOARD.
    m.wait_for("mission resumes");
    let (status, log) = m.finish();
    assert!(status.success(), "{log}");
    let summary = nothing_lost(&d.join("m"));
    assert_eq!(summary["executor"]["ended"], "budget", "{summary:#}");
    assert_eq!(
        summary["supervision"]["restarts"]["executor"], 1,
        "{summary:#}"
    );
    std::fs::remove_dir_all(&d).unwrap();
}
