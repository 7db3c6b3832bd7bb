//! The mission figures of `terrain_record::report` on real missions flown by [`crate::sim::fly`].

use crate::sim::fly;
use std::path::PathBuf;
use terrain_config::Config;
use terrain_mission::PlannerChoice;
use terrain_record::RunDir;
use terrain_record::report::mission_figures;
use terrain_record::testing::{TempDir, decode};

fn quick() -> Config {
    Config::from_toml_str(include_str!("../configs/quick.toml"), "quick").unwrap()
}

/// Checks a figure's size and that it is far from a single colour.
fn check(run: &RunDir, name: &str, size: (u32, u32)) {
    let image = decode(&run.file(name));
    let colours = image.distinct_colours();
    assert_eq!((image.width, image.height), size, "{name}");
    assert!(colours > 20, "{name} has only {colours} colours");
}

/// Copies the figures to `$MISSION_FIGURES_DIR/<tag>-<name>` for eyeballing, if it is set.
fn keep(run: &RunDir, tag: &str) {
    let Some(dir) = std::env::var_os("MISSION_FIGURES_DIR").map(PathBuf::from) else {
        return;
    };
    std::fs::create_dir_all(&dir).unwrap();
    for name in FIGURES {
        let from = run.file(name);
        if from.exists() {
            std::fs::copy(&from, dir.join(format!("{tag}-{name}"))).unwrap();
        }
    }
}

const FIGURES: [&str; 4] = [
    "path_3d.png",
    "altitude.png",
    "metrics.png",
    "map_evolution.png",
];

#[test]
fn a_lattice_mission_gives_four_valid_figures() {
    let config = quick();
    let outcome = fly(&config, PlannerChoice::Lattice, 3, &mut |_| {}).unwrap();
    assert!(
        outcome.log.captures.len() >= 3,
        "the quick mission should capture a few frames"
    );
    let kept: Vec<&str> = outcome.frames.iter().map(|k| k.which).collect();
    assert_eq!(kept, ["first", "middle"]);
    let scratch = TempDir::new("full");
    let run = RunDir::create(&scratch.0.join("run")).unwrap();
    mission_figures(&run, &config, &outcome).unwrap();
    keep(&run, "lattice");
    check(&run, "path_3d.png", (1000, 800));
    check(&run, "altitude.png", (900, 500));
    check(&run, "metrics.png", (1440, 880));
    check(&run, "map_evolution.png", (4 * 560, 2 * 480));
    run.discard();
}

/// Flies a quick mission, keeps only its first `k` captures (and the path up to the last of
/// them, none at all for `k` = 0), writes the figures and checks them.
fn short_mission(k: usize) {
    let config = quick();
    let mut o = fly(&config, PlannerChoice::Lattice, 5, &mut |_| {}).unwrap();
    o.frames.retain(|f| f.capture < k);
    o.log.captures.truncate(k);
    o.log.metrics.truncate(k);
    let t = o.log.captures.last().map_or(0.0, |c| c.0);
    o.trajectory.retain(|s| k > 0 && s.0 <= t);
    o.mission_time_s = t;
    let scratch = TempDir::new(&format!("short{k}"));
    let run = RunDir::create(&scratch.0.join("run")).unwrap();
    mission_figures(&run, &config, &o).unwrap();
    keep(&run, &format!("short{k}"));
    check(&run, "path_3d.png", (1000, 800));
    check(&run, "metrics.png", (1440, 880));
    // Two frames, both before half the budget: first and end; one frame: first and end; none:
    // the end alone; plus the ground truth.
    let columns = if k == 0 { 2 } else { 3 };
    check(&run, "map_evolution.png", (columns * 560, 2 * 480));
    if k == 0 {
        assert!(
            !run.file("altitude.png").exists(),
            "no path and no captures: no altitude figure"
        );
    } else {
        check(&run, "altitude.png", (900, 500));
    }
    run.discard();
}

#[test]
fn a_two_capture_mission_gives_figures() {
    short_mission(2);
}

#[test]
fn a_one_capture_mission_gives_figures() {
    short_mission(1);
}

#[test]
fn a_mission_without_captures_or_path_gives_figures() {
    short_mission(0);
}

/// Flies the paper's set-up (40 x 40 map, 200 s) and writes its mission figures to
/// `$MISSION_FIGURES_DIR` (default: a folder in the temp dir) for eyeballing:
/// `cargo test -p terrain-ipp --lib report_tests -- --ignored`.
#[test]
#[ignore = "flies the paper-sized mission and writes sample figures for manual inspection"]
fn render_paper_samples() {
    let dir = std::env::var_os("MISSION_FIGURES_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| std::env::temp_dir().join("terrain-mission-figures"));
    let config =
        Config::from_toml_str(include_str!("../configs/paper-sim.toml"), "paper-sim").unwrap();
    let outcome = fly(&config, PlannerChoice::Lattice, 1, &mut |_| {}).unwrap();
    let scratch = TempDir::new("paper");
    let run = RunDir::create(&scratch.0.join("run")).unwrap();
    mission_figures(&run, &config, &outcome).unwrap();
    std::fs::create_dir_all(&dir).unwrap();
    for name in FIGURES {
        std::fs::copy(run.file(name), dir.join(format!("paper-{name}"))).unwrap();
    }
    run.discard();
}
