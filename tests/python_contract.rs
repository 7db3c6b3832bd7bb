//! The Python package's ctypes mirrors (python/terrain_ipp/contract.py) against the Rust
//! contract: sizes, alignments, field offsets and types, iceoryx2 type names, service names and
//! codes, compared by `python3 -m terrain_ipp.check_contract` on the layout terrain-msgs prints.

mod common;

use std::path::Path;
use std::process::{Command, Output};

fn check(layout: &str, dir: &Path) -> Output {
    let file = dir.join("layout.json");
    std::fs::write(&file, layout).unwrap();
    Command::new("python3")
        .args(["-m", "terrain_ipp.check_contract"])
        .arg(&file)
        .env("PYTHONPATH", common::root().join("python"))
        .output()
        .expect("python3 runs")
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

#[test]
fn the_python_mirrors_match_the_rust_contract() {
    let dir = common::scratch("pycontract", "match");
    let o = check(&terrain_msgs::layout::contract_json(), &dir);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("contract ok: 14 payloads, 14 services"),
        "{}",
        text(&o)
    );
}

/// The checker is not vacuous: a layout that moved one field, renamed one type or bumped the
/// version is reported, naming what differs.
#[test]
fn a_drifted_layout_is_reported_by_name() {
    let dir = common::scratch("pycontract", "drift");
    let json = terrain_msgs::layout::contract_json();
    let v = terrain_msgs::CONTRACT_VERSION;
    let cases = [
        (
            json.replacen(
                "{\"name\": \"frames_fused\", \"offset\": 16",
                "{\"name\": \"frames_fused\", \"offset\": 24",
                1,
            ),
            &"SnapshotHeader.frames_fused: offset 16 in Python, 24 in Rust".to_string(),
        ),
        (
            json.replacen("terrain_ipp::PlanHeader", "terrain_ipp::PlanHeaderV2", 1),
            &"PlanHeader: type name".to_string(),
        ),
        (
            json.replacen(
                &format!("\"version\": {v}"),
                &format!("\"version\": {}", v + 1),
                1,
            ),
            &format!("CONTRACT_VERSION {v} in Python, {} in Rust", v + 1),
        ),
    ];
    for (drifted, needle) in cases {
        assert_ne!(drifted, json, "the case {needle:?} changed nothing");
        let o = check(&drifted, &dir);
        assert!(!o.status.success(), "accepted a drift: {needle}");
        assert!(text(&o).contains(needle), "{needle}: {}", text(&o));
    }
}
