//! End-to-end tests of the multi-process pipeline (`terrain-ipp mission`): real OS processes over
//! real iceoryx2 shared memory, each mission in its own domain.

mod common;

use common::*;
use std::io::{BufRead, BufReader, Lines};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStderr, Command, Output, Stdio};
use std::time::{Duration, Instant};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("terrain-mission-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn run(cmd: &str, args: &[&str], config: &Path, out: &Path) -> Output {
    common::run_config(cmd, args, config, out)
}

/// Spawns `cmd` with its stderr piped, to be read line by line as it runs.
fn spawn_logged(cmd: &mut Command) -> (Child, Lines<BufReader<ChildStderr>>) {
    let mut child = cmd
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let lines = BufReader::new(child.stderr.take().unwrap()).lines();
    (child, lines)
}

/// Reads a launcher's log up to the first line for which `stop` holds (or its end) and returns
/// the domain the launcher named.
fn read_domain_until(
    lines: &mut Lines<BufReader<ChildStderr>>,
    mut stop: impl FnMut(&str) -> bool,
) -> String {
    let mut domain = None;
    for line in lines.by_ref() {
        let line = line.unwrap();
        if let Some(rest) = line.split("started in domain ").nth(1) {
            domain = rest.split_whitespace().next().map(str::to_string);
        }
        if stop(&line) {
            break;
        }
    }
    domain.expect("the launcher names its domain")
}

/// The replacement planner, a package of its own (so its dependency list is its own): cargo
/// only builds this package's binaries for its tests, so build it (a no-op when it is up to
/// date; never a stale binary of an older contract) next to `terrain-ipp`.
fn coverage_planner() -> PathBuf {
    let exe =
        Path::new(env!("CARGO_BIN_EXE_terrain-ipp")).with_file_name("terrain-coverage-planner");
    let status = Command::new(env!("CARGO"))
        .args(["build", "-p", "terrain-coverage-planner"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .status()
        .unwrap();
    assert!(
        status.success(),
        "cargo build -p terrain-coverage-planner failed"
    );
    assert!(exe.exists(), "{} was not built", exe.display());
    exe
}

/// The quick preset with `program` as the planner process, written into `dir`.
fn quick_with_planner(dir: &Path, program: &str) -> PathBuf {
    let text = std::fs::read_to_string(root().join("configs/quick.toml")).unwrap();
    let config = dir.join("planner.toml");
    std::fs::write(
        &config,
        format!("{text}\n[pipeline]\ncommands = {{ planner = [{program:?}] }}\n"),
    )
    .unwrap();
    config
}

/// Files of a domain still in the iceoryx2 directories.
fn leftovers(domain: &str) -> Vec<PathBuf> {
    terrain_node::bus::domain_files(domain)
}

fn assert_same_run(a: &Path, b: &Path) {
    for f in ["map_mean.npy", "map_cov.npy"] {
        let worst = worst_difference(&npy(&a.join(f)), &npy(&b.join(f)));
        assert!(worst <= 1e-9, "{f} differs by {worst}");
    }
    let metrics = |d: &Path| -> Vec<Vec<f64>> {
        std::fs::read_to_string(d.join("metrics.csv"))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
            .collect()
    };
    let (ma, mb) = (metrics(a), metrics(b));
    assert_eq!(ma.len(), mb.len(), "frames");
    for (ra, rb) in ma.iter().zip(&mb) {
        for (p, q) in ra.iter().zip(rb) {
            assert!((p - q).abs() <= 1e-9 * q.abs().max(1.0), "{ra:?} vs {rb:?}");
        }
    }
}

#[test]
fn lockstep_mission_equals_sim_and_leaves_no_shared_memory() {
    let d = scratch("equal");
    let config = root().join("configs/quick.toml");
    for planner in ["cmaes", "lattice", "ip", "bo", "rig-tree"] {
        let (m, s) = (
            d.join(format!("m-{planner}")),
            d.join(format!("s-{planner}")),
        );
        let args = ["--planner", planner, "--seed", "3"];
        let o = run("mission", &args, &config, &m);
        assert!(o.status.success(), "{}", stderr(&o));
        let o2 = run("sim", &args, &config, &s);
        assert!(o2.status.success(), "{}", stderr(&o2));
        assert_same_run(&m, &s);
        for f in ["measurements.csv", "trajectory.csv"] {
            assert_eq!(
                std::fs::read(m.join(f)).unwrap(),
                std::fs::read(s.join(f)).unwrap(),
                "{f}"
            );
        }
        let procs = json(&m.join("processes.json"));
        let list = procs["processes"].as_array().unwrap();
        let names: Vec<&str> = list.iter().map(|p| p["name"].as_str().unwrap()).collect();
        for role in ["ingest", "fusion", "planner", "executor", "recorder"] {
            assert!(names.contains(&role), "{names:?}");
        }
        assert!(list.iter().all(|p| p["success"] == true), "{procs}");
        assert!(list.iter().all(|p| p["pid"].as_u64().is_some()));
        assert_eq!(
            procs["stale_files_removed"].as_array().unwrap().len(),
            0,
            "{procs}"
        );
        let domain = procs["domain"].as_str().unwrap();
        assert!(leftovers(domain).is_empty(), "{:?}", leftovers(domain));
        let summary = json(&m.join("summary.json"));
        assert_eq!(summary["command"], "mission");
        assert_eq!(summary["pipeline"]["batches_refused_by_fusion"], 0);
        assert_timestamped_logs(&m, planner);
    }
    std::fs::remove_dir_all(&d).unwrap();
}

/// Every process and the launcher logged into the run directory, each line stamped with its
/// UTC wall-clock time; the sim beside it logged there too.
fn assert_timestamped_logs(m: &Path, planner: &str) {
    let stamped = |line: &str| {
        let t = line.split(' ').next().unwrap_or("");
        t.len() == "2026-12-18T16:30:00.123456Z".len()
            && t.ends_with('Z')
            && t.as_bytes()[10] == b'T'
    };
    for (file, says) in [
        ("launcher", "mission: started executor"),
        ("ingest", "batches published"),
        ("fusion", "frames fused"),
        ("planner", "plan 0:"),
        ("executor", "mission over"),
        ("recorder", "capture   0 at"),
    ] {
        let path = m.join(format!("logs/{file}.log"));
        let text = std::fs::read_to_string(&path)
            .unwrap_or_else(|e| panic!("{planner}: {}: {e}", path.display()));
        assert!(
            text.contains(says),
            "{planner}: {file}.log lacks {says:?}:\n{text}"
        );
        assert!(text.lines().all(stamped), "{planner}: {file}.log:\n{text}");
    }
    let sim = m.with_file_name(m.file_name().unwrap().to_string_lossy().replace("m-", "s-"));
    let text = std::fs::read_to_string(sim.join("logs/sim.log")).unwrap();
    assert!(
        text.lines().count() > 3 && text.lines().all(stamped),
        "{text}"
    );
}

#[test]
fn a_swapped_in_planner_flies_the_coverage_pattern() {
    let d = scratch("swap");
    let exe = coverage_planner();
    let exe = exe.to_str().unwrap();
    let config = quick_with_planner(&d, exe);
    let m = d.join("m");
    let o = run("mission", &["--seed", "2"], &config, &m);
    assert!(o.status.success(), "{}", stderr(&o));
    let procs = json(&m.join("processes.json"));
    let planner = procs["processes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == "planner")
        .unwrap()
        .clone();
    assert_eq!(planner["command"][0], exe);
    // The replacement flies what `sim --planner coverage` flies.
    let s = d.join("s");
    let o2 = run(
        "sim",
        &["--seed", "2", "--planner", "coverage"],
        &config,
        &s,
    );
    assert!(o2.status.success(), "{}", stderr(&o2));
    assert_same_run(&m, &s);
    assert_eq!(json(&m.join("summary.json"))["plans"], 1);
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn a_dying_process_stops_the_mission_naming_it() {
    let d = scratch("die");
    let config = quick_with_planner(&d, "false");
    let o = run("mission", &[], &config, &d.join("m"));
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains("the planner process") && err.contains("exit code 1"),
        "{err}"
    );
    assert!(
        !d.join("m").exists(),
        "no run directory from a failed mission"
    );
    // Its logs are kept beside where it would have been, and the error says where.
    assert!(err.contains("logs are in"), "{err}");
    let launcher = std::fs::read_to_string(d.join("m.logs/launcher.log")).unwrap();
    assert!(launcher.contains("the planner process"), "{launcher}");
    let domain = err
        .split("domain ")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .expect("the launcher names its domain");
    assert!(leftovers(domain).is_empty(), "{:?}", leftovers(domain));
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn sigint_mid_mission_records_what_was_captured_and_cleans_up() {
    let d = scratch("sigint");
    // The paper preset: replans take seconds, so the mission is surely in flight.
    let (mut child, mut lines) = spawn_logged(bin().args(["mission", "--out"]).arg(d.join("m")));
    let t0 = Instant::now();
    let domain = read_domain_until(&mut lines, |line| {
        line.contains("capture   1") || t0.elapsed() > Duration::from_secs(120)
    });
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
    let rest: Vec<String> = lines.map_while(Result::ok).collect();
    let status = child.wait().unwrap();
    assert!(!status.success(), "an interrupted mission is not a success");
    assert!(
        rest.iter().any(|l| l.contains("interrupted")),
        "{}",
        rest.join("\n")
    );
    assert!(leftovers(&domain).is_empty(), "{:?}", leftovers(&domain));
    // The executor ended the mission; everything captured until then is fused and recorded.
    let summary = json(&d.join("m/summary.json"));
    assert_eq!(summary["executor"]["ended"], "interrupted", "{summary:#}");
    let frames = summary["frames"].as_u64().unwrap();
    assert!(frames >= 2, "{summary:#}");
    let rows = std::fs::read_to_string(d.join("m/measurements.csv")).unwrap();
    let recorded: std::collections::BTreeSet<&str> = rows
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').next())
        .collect();
    assert_eq!(
        recorded.len() as u64,
        frames,
        "every capture is in measurements.csv"
    );
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn realtime_missions_complete_and_report_planning_time() {
    let d = scratch("realtime");
    let config = root().join("configs/quick.toml");
    for (speed, budget) in [("1", "6"), ("10", "40")] {
        let m = d.join(format!("m{speed}"));
        let o = run(
            "mission",
            &[
                "--clock",
                "realtime",
                "--speed",
                speed,
                "--budget-s",
                budget,
            ],
            &config,
            &m,
        );
        assert!(o.status.success(), "{}", stderr(&o));
        let s = json(&m.join("summary.json"));
        assert_eq!(s["clock"], "realtime");
        let budget: f64 = budget.parse().unwrap();
        assert!(s["mission_time_s"].as_f64().unwrap() <= budget + 1e-9);
        assert!(s["frames"].as_u64().unwrap() >= 1);
        let p = &s["pipeline"];
        assert!(p["hover_s"].as_f64().unwrap() >= 0.0, "{p}");
        assert!(p["planning_charged_s"].as_f64().unwrap() >= 0.0, "{p}");
        assert!(!p["planning_wall_s"].as_array().unwrap().is_empty(), "{p}");
        let domain = json(&m.join("processes.json"))["domain"]
            .as_str()
            .unwrap()
            .to_string();
        assert!(leftovers(&domain).is_empty());
    }
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn bad_planner_and_speed_are_clear_errors() {
    let d = scratch("bad");
    let config = root().join("configs/quick.toml");
    for (out, args, want) in [
        ("a", ["--planner", "nope"], "unknown planner `nope`"),
        ("b", ["--speed", "0"], "--speed = 0"),
    ] {
        assert_fails_with(&run("mission", &args, &config, &d.join(out)), want);
    }
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn hostile_batches_injected_into_a_running_mission_are_refused_and_counted() {
    use terrain_msgs::{BatchHeader, CONTRACT_VERSION, WireMeasurement};
    use terrain_node::bus::{Bus, Sizing, slice_publisher, subscribers};
    let d = scratch("inject");
    let (mut child, mut lines) = spawn_logged(
        bin()
            .args([
                "mission",
                "--clock",
                "realtime",
                "--speed",
                "1",
                "--budget-s",
                "8",
            ])
            .arg("--config")
            .arg(root().join("configs/quick.toml"))
            .arg("--out")
            .arg(d.join("m")),
    );
    let domain = read_domain_until(&mut lines, |line| line.contains("pipeline up"));
    let good = WireMeasurement {
        row: 1,
        col: 1,
        rows: 1,
        cols: 1,
        value: 0.5,
        variance: 0.01,
    };
    let bad = [
        WireMeasurement {
            value: f64::NAN,
            ..good
        },
        WireMeasurement {
            variance: -0.5,
            ..good
        },
        WireMeasurement { row: 500, ..good },
    ];
    // Kept alive until the mission ends: a dropped publisher takes its unread samples along.
    let intruder = {
        let quick = terrain_config::Config::load(&root().join("configs/quick.toml")).unwrap();
        let bus = Bus::new(&domain, "intruder", Sizing::mission(&quick)).unwrap();
        let factory = bus.measurements().unwrap();
        let publisher = slice_publisher(&factory, "intruder", 16, true).unwrap();
        assert!(subscribers(&factory) >= 1);
        for (k, m) in bad.iter().enumerate() {
            let mut s = publisher.loan_slice_uninit(1).unwrap();
            *s.user_header_mut() = BatchHeader {
                contract: CONTRACT_VERSION,
                frame: 10_000 + k as u64,
                count: 1,
                ..Default::default()
            };
            s.write_from_fn(|_| *m).send().unwrap();
        }
        let mut s = publisher.loan_slice_uninit(1).unwrap();
        *s.user_header_mut() = BatchHeader {
            contract: CONTRACT_VERSION + 1,
            frame: 10_003,
            count: 1,
            ..Default::default()
        };
        s.write_from_fn(|_| good).send().unwrap();
        (bus, factory, publisher)
    };
    let rest: Vec<String> = lines.map_while(Result::ok).collect();
    assert!(child.wait().unwrap().success(), "{}", rest.join("\n"));
    drop(intruder);
    let log = rest.join("\n");
    let other = format!("contract version {}", CONTRACT_VERSION + 1);
    for want in ["value = NaN", "variance = -0.5", "block", other.as_str()] {
        assert!(log.contains(want), "log lacks `{want}`:\n{log}");
    }
    let s = json(&d.join("m/summary.json"));
    assert_eq!(s["pipeline"]["batches_refused_by_fusion"], 4, "{s}");
    // Every capture the executor took was fused: nothing was lost to the intruder.
    let metrics = std::fs::read_to_string(d.join("m/metrics.csv")).unwrap();
    assert_eq!(
        metrics.lines().count() - 1,
        s["frames"].as_u64().unwrap() as usize
    );
    let measurements = std::fs::read_to_string(d.join("m/measurements.csv")).unwrap();
    assert!(
        !measurements.contains(",10000,") && !measurements.lines().any(|l| l.starts_with("1000"))
    );
    let domain_left = leftovers(&domain);
    assert!(domain_left.is_empty(), "{domain_left:?}");
    std::fs::remove_dir_all(&d).unwrap();
}
