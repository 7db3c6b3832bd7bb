//! The tiled map against the dense filter over whole paper missions: the measurements a `sim`
//! run recorded, fused again into both.

mod common;

use common::{root, stderr};
use std::process::Command;
use terrain_config::{Config, Representation};
use terrain_mapping::{FieldMap, Par, field_map, prior_map};

#[test]
fn a_whole_paper_mission_maps_the_same_tiled_as_dense() {
    let d = common::scratch("terrain-tiled", "mission");
    // The lattice planner flies the paper set-up in seconds; its captures cover every band.
    for seed in [1u64, 2] {
        let out = d.join(format!("run-{seed}"));
        let o = Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
            .args([
                "sim",
                "--planner",
                "lattice",
                "--seed",
                &seed.to_string(),
                "--out",
            ])
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
        let frames =
            terrain_record::rundir::read_measurements(&out.join("measurements.csv")).unwrap();
        assert!(frames.len() >= 25, "{}", frames.len());
        let mut altitudes: Vec<f64> = frames.iter().map(|f| f.pose.2).collect();
        altitudes.sort_by(f64::total_cmp);
        assert!(altitudes[0] < 10.0 && altitudes[altitudes.len() - 1] > 10.0);

        let mut config = Config::load(&root().join("configs/paper-sim.toml")).unwrap();
        let mut dense = prior_map(&config, Par::Seq).unwrap();
        config.mapping.representation = Representation::Tiled;
        config.validate().unwrap();
        let mut tiled = field_map(&config, Par::Seq).unwrap();
        assert!(matches!(tiled, FieldMap::Tiled(_)));
        for f in &frames {
            dense.fuse(&f.batch).unwrap();
            tiled.fuse(&f.batch).unwrap();
        }
        let dm = common::worst_difference(&dense.mean, tiled.mean());
        let dv = common::worst_difference(&dense.variances(), &tiled.variances());
        assert!(
            dm < 1e-3 && dv < 1e-4,
            "seed {seed}: mean {dm:e}, variance {dv:e}"
        );
        eprintln!(
            "seed {seed}: {} frames, mean within {dm:.1e}, variances within {dv:.1e}",
            frames.len()
        );
    }
    std::fs::remove_dir_all(&d).unwrap();
}

fn sim(config: &std::path::Path, args: &[&str], out: &std::path::Path) -> std::process::Output {
    common::run_config("sim", args, config, out)
}

fn rows(path: &std::path::Path) -> Vec<Vec<f64>> {
    csv::Reader::from_path(path)
        .unwrap()
        .records()
        .map(|r| {
            r.unwrap()
                .iter()
                .map(|v| v.parse().unwrap_or(f64::NAN))
                .collect()
        })
        .collect()
}

/// scripts/check_rundir.py on a run directory (numpy from the project's venv, as the suite runs).
fn check_rundir(out: &std::path::Path) {
    let py = Command::new("python3")
        .arg(root().join("scripts/check_rundir.py"))
        .arg(out)
        .output()
        .expect("python3 is needed: run the suite through scripts/test.sh");
    assert!(py.status.success(), "{}", stderr(&py));
}

#[test]
fn a_hectare_mission_plans_across_the_whole_field() {
    let d = common::scratch("terrain-tiled", "hectare");
    let config = root().join("configs/field-1ha.toml");
    for planner in ["lattice", "coverage"] {
        let out = d.join(planner);
        let o = sim(&config, &["--planner", planner, "--budget-s", "240"], &out);
        assert!(o.status.success(), "{planner}: {}", stderr(&o));
        // Inside the flight bounds (+-49.875 m, 1 to 26 m) all along.
        let path = rows(&out.join("trajectory.csv"));
        for p in &path {
            assert!(
                p[1].abs() <= 49.875 + 1e-6 && p[2].abs() <= 49.875 + 1e-6,
                "{p:?}"
            );
            assert!((1.0 - 1e-6..=26.0 + 1e-6).contains(&p[3]), "{p:?}");
        }
        // The captures reach well beyond one 30 m window.
        let frames =
            terrain_record::rundir::read_measurements(&out.join("measurements.csv")).unwrap();
        let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
        for f in &frames {
            for k in 0..2 {
                let v = [f.pose.0, f.pose.1][k];
                lo[k] = lo[k].min(v);
                hi[k] = hi[k].max(v);
            }
        }
        assert!(
            (hi[0] - lo[0]).max(hi[1] - lo[1]) > 45.0,
            "{planner}: captures span {lo:?} to {hi:?}"
        );
        assert!(out.join("map_cov_blocks.npy").is_file() && !out.join("map_cov.npy").exists());
        check_rundir(&out);
    }
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn cmaes_plans_on_windows_of_a_tiled_map() {
    // The paper's field, tiled, with 24 x 24-cell windows: the global stage moves the window,
    // the paper's lattice and CMA-ES plan inside it, and the map stays near the dense one.
    let d = common::scratch("terrain-tiled", "cmaes");
    let text = std::fs::read_to_string(root().join("configs/paper-sim.toml"))
        .unwrap()
        .replace("[mapping]\n", "[mapping]\nrepresentation = \"tiled\"\n")
        .replace("[planning]\n", "[planning]\nfield_window_cells = 24\n");
    std::fs::write(d.join("tiled.toml"), text).unwrap();
    let out = d.join("run");
    // From a corner past the outermost cells (the flight box reaches 15 m, the cells 14.625 m).
    let o = sim(
        &d.join("tiled.toml"),
        &["--budget-s", "80", "--seed", "3", "--start", "14.9,-14.9,8"],
        &out,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let plans: Vec<std::collections::HashMap<String, String>> =
        csv::Reader::from_path(out.join("plans.csv"))
            .unwrap()
            .into_deserialize()
            .map(Result::unwrap)
            .collect();
    assert!(plans.len() >= 3, "{}", plans.len());
    for p in &plans {
        assert!(
            !p["fallback"].contains("hovering"),
            "plan {}: {}",
            p["plan"],
            p["fallback"]
        );
    }
    let frames = terrain_record::rundir::read_measurements(&out.join("measurements.csv")).unwrap();
    let xs = frames.iter().map(|f| f.pose.0);
    let spread = xs.clone().fold(f64::MIN, f64::max) - xs.fold(f64::MAX, f64::min);
    assert!(spread > 18.0, "captures span {spread} m in x");
    check_rundir(&out);
    // The recorded captures, fused again into the dense filter, give the same map.
    let config = Config::load(&root().join("configs/paper-sim.toml")).unwrap();
    let mut dense = prior_map(&config, Par::Seq).unwrap();
    for f in &frames {
        dense.fuse(&f.batch).unwrap();
    }
    let worst = common::worst_difference(&dense.mean, &common::npy(&out.join("map_mean.npy")));
    assert!(worst < 1e-3, "{worst}");
    std::fs::remove_dir_all(&d).unwrap();
}

/// A tiled map through the whole pipeline: fusion publishes mean and variances, the planner
/// picks its window from them and asks fusion for that window's covariance, the recorder
/// rebuilds the blocks from the recorded measurements. In lockstep the run equals `sim`'s file
/// for file, bit for bit, and no shared memory is left behind.
#[test]
fn a_tiled_lockstep_mission_equals_sim() {
    let d = common::scratch("terrain-tiled", "pipeline");
    lockstep_equals_sim(&d, &common::tiled_quick(&d, ""));
}

/// The same where each frame changes part of the map: the planner keeps the whole map from
/// snapshots of the cells that changed, the recorder from frame reports of them.
#[test]
fn a_tiled_lockstep_mission_of_changed_cells_equals_sim() {
    let d = common::scratch("terrain-tiled", "pipeline-wide");
    lockstep_equals_sim(&d, &common::tiled_wide(&d, ""));
}

fn lockstep_equals_sim(d: &std::path::Path, config: &std::path::Path) {
    let config = config.to_path_buf();
    for planner in ["lattice", "cmaes"] {
        let (m, s) = (
            d.join(format!("m-{planner}")),
            d.join(format!("s-{planner}")),
        );
        let args = ["--planner", planner, "--seed", "4"];
        let o = common::run_config("mission", &args, &config, &m);
        assert!(o.status.success(), "{planner}: {}", stderr(&o));
        let o = sim(&config, &args, &s);
        assert!(o.status.success(), "{planner}: {}", stderr(&o));
        for f in [
            "map_mean.npy",
            "map_var.npy",
            "map_cov_index.npy",
            "map_cov_blocks.npy",
            "measurements.csv",
            "trajectory.csv",
            "metrics.csv",
        ] {
            assert!(
                std::fs::read(m.join(f)).unwrap() == std::fs::read(s.join(f)).unwrap(),
                "{planner}: {f} differs between mission and sim"
            );
        }
        let procs = common::json(&m.join("processes.json"));
        let domain = procs["domain"].as_str().unwrap();
        let left = terrain_node::bus::domain_files(domain);
        assert!(left.is_empty(), "{left:?}");
        let log = std::fs::read_to_string(m.join("logs/recorder.log")).unwrap();
        assert!(log.contains("equal to fusion's"), "{log}");
        // One window per plan, and the global stage moved it.
        let log = std::fs::read_to_string(m.join("logs/fusion.log")).unwrap();
        let windows: std::collections::BTreeSet<&str> = log
            .lines()
            .filter_map(|l| l.split("window 10 x 10 at ").nth(1)?.split(" for").next())
            .collect();
        let plans = rows(&m.join("plans.csv")).len();
        assert_eq!(log.matches("window 10 x 10 at").count(), plans, "{log}");
        assert!(windows.len() >= 2, "{planner}: windows at {windows:?}");
    }
    std::fs::remove_dir_all(d).unwrap();
}

/// The hectare field flies through the pipeline and writes a run directory numpy reads; the
/// viewer follows it from frame reports of the cells each frame changed.
#[test]
fn a_hectare_mission_flies_through_the_pipeline() {
    let d = common::scratch("terrain-tiled", "hectare-mission");
    let out = d.join("run");
    let args = ["--planner", "lattice", "--budget-s", "120", "--viewer"];
    let o = common::run_config(
        "mission",
        &args,
        &root().join("configs/field-1ha.toml"),
        &out,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let summary = common::json(&out.join("summary.json"));
    assert_eq!(summary["command"], "mission");
    assert_eq!(summary["pipeline"]["batches_refused_by_fusion"], 0);
    let frames = terrain_record::rundir::read_measurements(&out.join("measurements.csv")).unwrap();
    assert!(frames.len() >= 20, "{}", frames.len());
    check_rundir(&out);
    // Fusion let its blocks go once every frame was in, before the recorder rebuilt its own.
    let log = std::fs::read_to_string(out.join("logs/fusion.log")).unwrap();
    assert!(log.contains("covariance blocks let go"), "{log}");
    // The viewer's map after the last frame is the recorder's: its Tr(P) is the last row's.
    let log = std::fs::read_to_string(out.join("logs/viewer.log")).unwrap();
    assert!(!log.contains("skipped"), "{log}");
    let trace = rows(&out.join("metrics.csv")).last().unwrap()[1];
    let want = format!(
        "viewer: {} frames, {} plans recorded, last Tr(P) = ",
        summary["frames"], summary["plans"]
    );
    let seen: f64 = log
        .split_once(&want)
        .and_then(|(_, rest)| rest.split_whitespace().next()?.parse().ok())
        .unwrap_or_else(|| panic!("{want:?} not in\n{log}"));
    // numpy sums in another order than the recorder.
    assert!(
        (seen - trace).abs() < 1e-9 * trace,
        "{seen} against {trace}"
    );
    std::fs::remove_dir_all(&d).unwrap();
}

/// In realtime the planner plans on the newest tiled map, as on a dense one: the mission flies to
/// the end of its budget and records every capture.
#[test]
fn a_tiled_realtime_mission_flies_its_budget() {
    let d = common::scratch("terrain-tiled", "realtime");
    let config = common::tiled_quick(&d, "");
    let out = d.join("run");
    let args = ["--clock", "realtime", "--speed", "4", "--seed", "2"];
    let o = common::run_config("mission", &args, &config, &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let summary = common::json(&out.join("summary.json"));
    assert_eq!(summary["clock"], "realtime");
    assert!(
        summary["mission_time_s"].as_f64().unwrap() >= 40.0 - 1e-9,
        "{summary}"
    );
    let frames = terrain_record::rundir::read_measurements(&out.join("measurements.csv")).unwrap();
    assert_eq!(frames.len() as u64, summary["frames"].as_u64().unwrap());
    assert!(frames.len() >= 15, "{}", frames.len());
    check_rundir(&out);
    std::fs::remove_dir_all(&d).unwrap();
}
