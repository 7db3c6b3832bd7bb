//! A replacement process needs only the contract and the skeleton: this package's own
//! dependency list must not grow a pipeline-internal crate.

use std::collections::BTreeSet;

/// Crates this planner may depend on: the contract, the skeleton, the config and math
/// libraries, and the CLI/logging crates the skeleton's API uses.
const ALLOWED: [&str; 8] = [
    "terrain-msgs",
    "terrain-node",
    "terrain-config",
    "terrain-planning",
    // Mission policy (the coverage plan the config asks for); it links no I/O or figures.
    "terrain-mission",
    "clap",
    "anyhow",
    "tracing",
];

/// Pipeline internals a replacement must never need.
const FORBIDDEN: [&str; 4] = [
    "terrain-processes",
    "terrain-record",
    "terrain-sim",
    "terrain-ipp",
];

/// The names in the `[dependencies]` table of a Cargo.toml.
fn dependencies(manifest: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let mut inside = false;
    for line in manifest.lines().map(str::trim) {
        if line.starts_with('[') {
            inside = line == "[dependencies]";
            continue;
        }
        if inside && !line.is_empty() && !line.starts_with('#') {
            let name = line.split(['=', '.', ' ']).next().unwrap_or("").trim();
            out.insert(name.to_string());
        }
    }
    out
}

#[test]
fn the_replacement_planner_depends_on_the_contract_and_the_skeleton_only() {
    let manifest = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.toml"))
        .expect("read the planner's Cargo.toml");
    let deps = dependencies(&manifest);
    assert!(
        deps.contains("terrain-msgs") && deps.contains("terrain-node"),
        "{deps:?}"
    );
    for d in &deps {
        assert!(
            !FORBIDDEN.contains(&d.as_str()),
            "the replacement planner depends on {d}, a pipeline internal"
        );
        assert!(
            ALLOWED.contains(&d.as_str()),
            "the replacement planner gained a dependency on {d}: a replacement process must \
             need only terrain-msgs, terrain-node and math/policy libraries"
        );
    }
}

#[test]
fn the_dependency_reader_sees_what_a_manifest_lists() {
    let m = "[package]\nname = \"x\"\n\n[dependencies]\n# note\nterrain-msgs = { workspace = true }\nterrain-processes.workspace = true\nclap = \"4\"\n\n[dev-dependencies]\nproptest = \"1\"\n";
    let deps = dependencies(m);
    let want: BTreeSet<String> = ["clap", "terrain-msgs", "terrain-processes"]
        .map(String::from)
        .into();
    assert_eq!(deps, want);
}
