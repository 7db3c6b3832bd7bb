//! The companion preset's budgets: its shared memory as the bus sizes it, and
//! `scripts/budgets.py`, run in its quick mode so that it cannot rot.

mod common;

use common::{root, stderr};
use std::process::Command;
use terrain_config::Config;
use terrain_config::footprint::total;
use terrain_node::bus::Sizing;

/// The companion preset is the paper mission with another `[pipeline]`, and the shared memory
/// its publishers reserve is at most 200 MB (`scripts/budgets.py` measures the real files).
#[test]
fn the_companion_preset_reserves_at_most_200_mb() {
    let companion = Config::load(&root().join("configs/companion.toml")).unwrap();
    let paper = Config::load(&root().join("configs/paper-sim.toml")).unwrap();
    let same_method = Config {
        pipeline: paper.pipeline.clone(),
        ..companion.clone()
    };
    assert_eq!(
        same_method, paper,
        "only [pipeline] may differ from paper-sim.toml"
    );
    assert_eq!(companion.cells(), 1600);

    let reserved = |cfg: &Config| -> u128 {
        terrain_node::fit::segments(cfg, &Sizing::mission(cfg), 2)
            .iter()
            .map(|s| s.bytes())
            .sum()
    };
    let c = reserved(&companion);
    assert!(c <= 200_000_000, "companion reserves {c} bytes");
    // The paper preset's spare ports cost more than the budget.
    assert!(reserved(&paper) > 200_000_000);

    let f = terrain_config::footprint::Footprint::estimate(
        &companion,
        terrain_config::footprint::Workload::Mission,
        &terrain_node::fit::segments(&companion, &Sizing::mission(&companion), 2),
    );
    assert_eq!(total(&f.shared_memory), c);
}

/// The quick mode measures every figure on `configs/quick.toml` with the binaries this suite
/// built: every process's PSS, the domain's shared memory, the idle CPU, the binary sizes.
#[test]
fn the_budgets_script_measures_a_quick_mission() {
    let bin = std::path::Path::new(env!("CARGO_BIN_EXE_terrain-ipp"));
    let o = Command::new("python3")
        .current_dir(root())
        .arg("scripts/budgets.py")
        .args(["--quick", "--no-build", "--bin-dir"])
        .arg(bin.parent().unwrap())
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "{out}\n{}", stderr(&o));
    let roles = ["ingest", "fusion", "planner", "executor", "recorder"];
    let wanted: Vec<String> = ["budgets of configs/quick.toml", "shared memory reserved"]
        .iter()
        .map(|w| w.to_string())
        .chain(roles.iter().map(|r| format!("PSS peak, {r}")))
        .chain(roles.iter().map(|r| format!("idle CPU, {r}")))
        .chain(std::iter::once("binary terrain-ipp".to_string()))
        .collect();
    let missing: Vec<&String> = wanted
        .iter()
        .filter(|w| !out.contains(w.as_str()))
        .collect();
    assert!(missing.is_empty(), "{missing:?} missing:\n{out}");
}
