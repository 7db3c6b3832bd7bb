//! A config that cannot fit the machine is refused before anything is allocated, by
//! `check-config` and by the commands; the shared-memory estimate matches the segments a real
//! pipeline creates.

mod common;

use common::{root, scratch, stderr};
use std::collections::BTreeMap;
use std::os::unix::fs::MetadataExt as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use terrain_config::Config;
use terrain_config::footprint::Segment;

fn terrain_ipp() -> Command {
    Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
}

/// The paper preset with a `side` x `side` grid and `mapping` lines added.
fn big_config(dir: &Path, side: usize, mapping: &str) -> PathBuf {
    let text = std::fs::read_to_string(root().join("configs/paper-sim.toml")).unwrap();
    let text = text
        .replace("rows = 40\n", &format!("rows = {side}\n"))
        .replace("cols = 40\n", &format!("cols = {side}\n"))
        .replace("[mapping]\n", &format!("[mapping]\n{mapping}"));
    let path = dir.join("big.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// Refused naming the grid keys, with `wants` in the message; no abort, no backtrace.
fn assert_refused(o: &Output, side: usize, wants: &[&str]) {
    let e = stderr(o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    for want in [
        format!("`grid.rows` = {side}"),
        format!("`grid.cols` = {side}"),
    ]
    .iter()
    .map(String::as_str)
    .chain(wants.iter().copied())
    {
        assert!(e.contains(want), "{want:?} missing from: {e}");
    }
    for never in [
        "memory allocation",
        "panicked",
        "backtrace",
        "RUST_BACKTRACE",
    ] {
        assert!(!e.contains(never), "{never:?} in: {e}");
    }
}

/// `terrain-ipp COMMAND --config CONFIG ARGS --out DIR/COMMAND` is refused and writes nothing.
fn assert_command_refused(
    command: &str,
    config: &Path,
    args: &[&str],
    dir: &Path,
    (side, wants): (usize, &[&str]),
) {
    let out = dir.join(command);
    let o = terrain_ipp()
        .arg(command)
        .arg("--config")
        .arg(config)
        .args(args)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_refused(&o, side, wants);
    assert!(
        !out.exists(),
        "{command} wrote {} before refusing",
        out.display()
    );
}

/// What the machine check says when memory is short.
const SHORT_OF_MEMORY: &[&str] = &[
    "memory (MemAvailable): needs ",
    ") are available",
    "biggest: ",
];

#[test]
fn a_field_beyond_the_machine_is_refused_by_check_config_sim_mission_and_survey() {
    // 30,000 x 30,000 tiled cells: the mean and variances alone outgrow the machine.
    let dir = scratch("fit", "big");
    let config = big_config(&dir, 30_000, "representation = \"tiled\"\n");
    let o = terrain_ipp()
        .arg("check-config")
        .arg(&config)
        .output()
        .unwrap();
    assert_refused(&o, 30_000, SHORT_OF_MEMORY);
    assert!(o.stdout.is_empty(), "a refused config is not printed");
    // check-config estimates a mission: one snapshot of mean and variances is 14 GB.
    assert!(
        stderr(&o).contains("shared memory `snapshot` written"),
        "{}",
        stderr(&o)
    );
    let poses = dir.join("p.csv");
    std::fs::write(&poses, "x,y,altitude\n0,0,4\n").unwrap();
    let poses = poses.to_string_lossy().into_owned();
    for (command, args) in [
        ("sim", vec![]),
        ("mission", vec![]),
        ("survey", vec!["--poses", poses.as_str()]),
    ] {
        assert_command_refused(command, &config, &args, &dir, (30_000, SHORT_OF_MEMORY));
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_dense_400_by_400_grid_is_refused_by_every_command() {
    let dir = scratch("fit", "others");
    let config = big_config(&dir, 400, "");
    let wants: &[&str] = &[
        "160000 cells",
        "204.8 GB",
        "mapping.representation = \"tiled\"",
    ];
    let o = terrain_ipp()
        .arg("check-config")
        .arg(&config)
        .output()
        .unwrap();
    assert_refused(&o, 400, wants);
    let poses = dir.join("p.csv");
    std::fs::write(&poses, "x,y,altitude\n0,0,4\n").unwrap();
    let poses = poses.to_string_lossy().into_owned();
    let runs = [
        ("sim", vec![]),
        ("mission", vec![]),
        ("survey", vec!["--poses", poses.as_str()]),
        ("bench", vec!["--trials", "1", "--methods", "lattice"]),
        // Stress sizes its own square map of the config's resolution.
        ("stress", vec!["--map-cells", "160000"]),
    ];
    for (command, args) in runs {
        assert_command_refused(command, &config, &args, &dir, (400, wants));
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_presets_fit() {
    for preset in ["configs/paper-sim.toml", "configs/quick.toml"] {
        let o = terrain_ipp()
            .arg("check-config")
            .arg(root().join(preset))
            .output()
            .unwrap();
        assert!(o.status.success(), "{preset}: {}", stderr(&o));
        assert!(stderr(&o).contains("estimate: memory "), "{}", stderr(&o));
        let printed = String::from_utf8(o.stdout).unwrap();
        Config::from_toml_str(&printed, preset).unwrap();
    }
}

/// Every `.data` file of the mission's domain while it runs: its size and, at most, the bytes
/// it had allocated.
fn watch_segments(child: &mut std::process::Child) -> BTreeMap<String, (u64, u64)> {
    let prefix = format!("tipp{}x", child.id());
    let mut seen: BTreeMap<String, (u64, u64)> = BTreeMap::new();
    loop {
        if let Ok(entries) = std::fs::read_dir("/dev/shm") {
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if !(name.starts_with(&prefix) && name.ends_with(".data")) {
                    continue;
                }
                if let Ok(m) = e.metadata() {
                    let s = seen.entry(name).or_default();
                    s.0 = s.0.max(m.len());
                    s.1 = s.1.max(m.blocks() * 512);
                }
            }
        }
        if child.try_wait().unwrap().is_some() {
            return seen;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
}

/// The estimate of the segments' size is within 1 % of the files a lockstep quick mission
/// creates, publisher for publisher, and what they really allocate stays below the estimate of
/// what can be written.
#[test]
fn the_shared_memory_estimate_matches_a_running_mission() {
    let dir = scratch("fit", "shm");
    let config = Config::load(&root().join("configs/quick.toml")).unwrap();
    let mut child = terrain_ipp()
        .args(["mission", "--log-level", "warn", "--config"])
        .arg(root().join("configs/quick.toml"))
        .arg("--out")
        .arg(dir.join("run"))
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let seen = watch_segments(&mut child);
    assert!(child.wait().unwrap().success());

    let sizing = terrain_node::bus::Sizing::mission(&config);
    let segments = terrain_node::fit::segments(&config, &sizing, 2);
    let mut expected: Vec<u128> = segments
        .iter()
        .flat_map(|s: &Segment| {
            let one = s.bytes() / s.publishers as u128;
            std::iter::repeat_n(one, s.publishers as usize)
        })
        .collect();
    let mut actual: Vec<u128> = seen.values().map(|&(len, _)| len as u128).collect();
    assert_eq!(actual.len(), expected.len(), "segments seen: {seen:?}");
    expected.sort();
    actual.sort();
    let close = |a: u128, e: u128| a.abs_diff(e) * 100 <= e;
    for (a, e) in actual.iter().zip(&expected) {
        assert!(close(*a, *e), "a segment of {a} bytes, estimated {e}");
    }
    let (a, e): (u128, u128) = (actual.iter().sum(), expected.iter().sum());
    assert!(close(a, e), "segments total {a} bytes, estimated {e}");

    let allocated: u128 = seen.values().map(|&(_, b)| b as u128).sum();
    let written: u128 = segments.iter().map(Segment::resident_bytes).sum();
    assert!(
        allocated <= written,
        "{allocated} bytes of shared memory allocated, estimated at most {written}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
