//! A Python process reads a mission's map in place: python/examples/watch_map.py, attached to a
//! real lockstep quick mission, views every snapshot's mean and covariance in shared memory
//! (it asserts that its numpy arrays are the sample's memory; on a tiled map it keeps the map
//! from the changed cells each snapshot carries) and its last map equals the run directory's
//! final one exactly.
//!
//! Needs a `python3` with numpy and iceoryx2 (scripts/test.sh puts the project's .venv first on
//! PATH; python/requirements.txt pins them).

mod common;
mod python_common;

use common::{json, npy, scratch, worst_difference};

#[test]
fn watch_map_reads_the_final_map_in_place() {
    let dir = scratch("pywatch", "final");
    watch_and_compare(&dir, &common::root().join("configs/quick.toml"));
}

/// On a tiled map a snapshot holds the mean and variances of the cells that changed (the whole
/// map in a key frame); the watcher keeps the whole map from them, and its Tr(P) and last mean
/// are the run's all the same.
#[test]
fn watch_map_follows_a_tiled_map_from_its_changed_cells() {
    let dir = scratch("pywatch", "tiled");
    let config = common::tiled_wide(&dir, "");
    watch_and_compare(&dir, &config);
}

fn watch_and_compare(dir: &std::path::Path, config: &std::path::Path) {
    let out = dir.join("run");
    let saved = dir.join("watched_mean.npy");
    let saved_arg = saved.to_string_lossy().into_owned();
    let flown = python_common::fly_with_peer_on(
        config,
        "python/examples/watch_map.py",
        &["--save-mean", &saved_arg],
        &out,
    );
    let text = flown.peer_out;

    let summary = json(&out.join("summary.json"));
    let frames = summary["frames"].as_u64().unwrap();
    let trace = summary["final"]["trace"].as_f64().unwrap();
    let last = text.lines().last().unwrap_or_default();
    assert!(
        last.contains(&format!("Tr(P) = {trace:.4}")),
        "watcher ended with {last:?}; the run's final Tr(P) is {trace}"
    );
    assert!(last.contains(&format!("after {frames} frames")), "{last}");
    assert!(
        text.lines().filter(|l| l.starts_with("snapshot ")).count() > 1,
        "the watcher saw a single snapshot: {text}"
    );
    let (watched, recorded) = (npy(&saved), npy(&out.join("map_mean.npy")));
    assert_eq!(watched.len(), recorded.len(), "map sizes differ");
    // Bit for bit: the watcher read fusion's own values, not an approximation of them.
    let differing = watched
        .iter()
        .zip(&recorded)
        .filter(|(a, b)| a.to_bits() != b.to_bits())
        .count();
    assert_eq!(
        differing,
        0,
        "{differing} cells of the watched map differ from the run's final map, by up to {}",
        worst_difference(&watched, &recorded)
    );
}
