//! The Python planner (python/examples/planner.py) swapped in through the config flies a lockstep
//! quick mission: the run directory passes scripts/check_rundir.py like any other, and its plans
//! are informative: the final Tr(P) is below the coverage pattern's on the same seed.

mod common;
mod python_common;

use common::{json, root, run_quick, scratch, stderr};
use std::process::Command;

#[test]
fn the_python_planner_flies_an_informative_mission() {
    python_common::require_python_packages();
    let dir = scratch("pyplanner", "mission");
    let config = dir.join("quick-python.toml");
    let planner = root().join("python/examples/planner.py");
    let text = std::fs::read_to_string(root().join("configs/quick.toml")).unwrap();
    std::fs::write(
        &config,
        format!(
            "{text}\n[pipeline.commands]\nplanner = [\"python3\", {:?}]\n",
            planner.to_string_lossy()
        ),
    )
    .unwrap();
    let out = dir.join("python");
    let o = Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
        .args(["mission", "--clock", "lockstep", "--config"])
        .arg(&config)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("planner.py: plan 1 to"),
        "{}",
        stderr(&o)
    );
    let check = Command::new("python3")
        .arg(root().join("scripts/check_rundir.py"))
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        check.status.success(),
        "{}{}",
        String::from_utf8_lossy(&check.stdout),
        stderr(&check)
    );

    let coverage = dir.join("coverage");
    let o = run_quick("mission", &["--planner", "coverage"], &coverage);
    assert!(o.status.success(), "{}", stderr(&o));
    let trace = |d: &std::path::Path| {
        json(&d.join("summary.json"))["final"]["trace"]
            .as_f64()
            .unwrap()
    };
    let (python, lawnmower) = (trace(&out), trace(&coverage));
    assert!(
        python < lawnmower,
        "the Python planner's final Tr(P) {python} is not below coverage's {lawnmower}"
    );
}

/// The example planner plans on a dense covariance: on a tiled map it stops at its first
/// snapshot, naming why, and the mission stops naming it.
#[test]
fn the_python_planner_refuses_a_tiled_map_by_name() {
    python_common::require_python_packages();
    let dir = scratch("pyplanner", "tiled");
    let planner = root().join("python/examples/planner.py");
    let config = common::tiled_quick(
        &dir,
        &format!(
            "\n[pipeline]\non_crash = \"abort\"\n[pipeline.commands]\nplanner = [\"python3\", {:?}]\n",
            planner.to_string_lossy()
        ),
    );
    let o = Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
        .args(["mission", "--clock", "lockstep", "--config"])
        .arg(&config)
        .arg("--out")
        .arg(dir.join("m"))
        .output()
        .unwrap();
    assert!(!o.status.success(), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(
        err.contains("planner.py: the map is tiled (mapping.representation)"),
        "{err}"
    );
}
