//! End-to-end tests of `terrain-ipp sim` on the quick preset: outputs, bounds and budget,
//! determinism across runs and thread counts, and input errors.

mod common;

use std::path::{Path, PathBuf};

fn scratch(name: &str) -> PathBuf {
    common::scratch("terrain-sim", name)
}

fn sim(args: &[&str], out: &std::path::Path) -> std::process::Output {
    common::run_quick("sim", args, out)
}

fn csv(path: &Path) -> Vec<Vec<String>> {
    csv::Reader::from_path(path)
        .unwrap()
        .records()
        .map(|r| r.unwrap().iter().map(str::to_string).collect())
        .collect()
}

#[test]
fn every_planner_stays_in_bounds_and_budget() {
    let d = scratch("bounds");
    for planner in ["cmaes", "lattice", "coverage", "ip", "bo", "rig-tree"] {
        let out = d.join(planner);
        let o = sim(&["--planner", planner, "--seed", "4"], &out);
        assert!(
            o.status.success(),
            "{planner}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        for f in [
            "trajectory.csv",
            "plans.csv",
            "plan_points.csv",
            "metrics.csv",
            "measurements.csv",
            "map_mean.npy",
            "map_cov.npy",
            "summary.json",
            "path_3d.png",
            "altitude.png",
            "metrics.png",
            "map_evolution.png",
        ] {
            assert!(out.join(f).is_file(), "{planner}: missing {f}");
        }
        // quick.toml: x, y in [-8, 8], altitude [1, 12], budget 40 s.
        let path = csv(&out.join("trajectory.csv"));
        assert!(!path.is_empty());
        let mut last_t = -1.0;
        for row in &path {
            let v: Vec<f64> = row.iter().map(|s| s.parse().unwrap()).collect();
            assert!(
                v[0] > last_t && v[0] <= 40.0 + 1e-9,
                "{planner}: time {}",
                v[0]
            );
            last_t = v[0];
            assert!(
                v[1] >= -8.0 - 1e-9 && v[1] <= 8.0 + 1e-9,
                "{planner}: x {}",
                v[1]
            );
            assert!(
                v[2] >= -8.0 - 1e-9 && v[2] <= 8.0 + 1e-9,
                "{planner}: y {}",
                v[2]
            );
            assert!(
                v[3] >= 1.0 - 1e-9 && v[3] <= 12.0 + 1e-9,
                "{planner}: altitude {}",
                v[3]
            );
        }
        // 10 Hz on a global clock.
        assert!((path[1][0].parse::<f64>().unwrap() - 0.1).abs() < 1e-12);
        for row in csv(&out.join("metrics.csv")) {
            assert!(
                row[0].parse::<f64>().unwrap() <= 40.0,
                "{planner}: capture after the budget"
            );
        }
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap())
                .unwrap();
        assert!(summary["mission_time_s"].as_f64().unwrap() <= 40.0);
        assert_eq!(summary["planner"], planner);
        assert!(
            summary["time_averaged"]["trace"].as_f64().unwrap()
                > summary["final"]["trace"].as_f64().unwrap()
        );
        let plans = csv(&out.join("plans.csv"));
        assert_eq!(plans.len() as u64, summary["plans"].as_u64().unwrap());
        // plan_points.csv: the lists in long form, one row per element of each plan.
        let points = csv(&out.join("plan_points.csv"));
        for p in &plans {
            let count = |list: &str| {
                points
                    .iter()
                    .filter(|q| q[0] == p[0] && q[1] == list)
                    .count()
            };
            assert!(count("waypoints") >= 1, "{planner}: plan {p:?}");
            assert!(count("segment_durations_s") >= 1, "{planner}: plan {p:?}");
            assert_eq!(
                count("measurement_times_s"),
                p[7].parse::<usize>().unwrap(),
                "{planner}: plan {p:?}"
            );
        }
        let evaluations: Vec<usize> = plans.iter().map(|p| p[8].parse().unwrap()).collect();
        match planner {
            // quick.toml's CMA-ES: population 8, 8 iterations, and the final mean (the
            // authors' `cmaes.m` result).
            "cmaes" => assert!(evaluations.iter().all(|&n| n == 65), "{plans:?}"),
            // [ip] max_evaluations = 64 is a hard limit.
            "ip" => assert!(
                evaluations.iter().all(|&n| (1..=64).contains(&n)),
                "{plans:?}"
            ),
            // [bo] 12 evaluations, plus one for the surrogate's optimum.
            "bo" => assert!(evaluations.iter().all(|&n| n == 12 || n == 13), "{plans:?}"),
            // [rig_tree] 40 iterations, one evaluation each at most (nearest-only).
            "rig-tree" => {
                assert!(evaluations.iter().all(|&n| n <= 40), "{plans:?}");
                // Each tree's path fits the budget left when it was grown.
                for p in &plans {
                    let (t0, dur): (f64, f64) = (p[1].parse().unwrap(), p[2].parse().unwrap());
                    assert!(t0 + dur <= 40.0 + 1e-9 || p[13].contains("hover"), "{p:?}");
                }
            }
            _ => {}
        }
        let replans = summary["timings"]["replans"].as_array().unwrap();
        assert_eq!(replans.len(), plans.len());
        assert!(
            replans
                .iter()
                .all(|r| r["optimise_s"].as_f64().unwrap() >= 0.0)
        );
        assert!(summary["mission_wall_s"].as_f64().unwrap() > 0.0);
    }
    std::fs::remove_dir_all(&d).unwrap();
}

/// plans.csv without its timing columns (precompute_s, lattice_s, optimise_s).
fn plans_without_timings(path: &Path) -> Vec<Vec<String>> {
    csv(path)
        .into_iter()
        .map(|r| {
            r.into_iter()
                .enumerate()
                .filter(|(i, _)| !(10..=12).contains(i))
                .map(|(_, v)| v)
                .collect()
        })
        .collect()
}

#[test]
fn same_seed_same_mission_whatever_the_thread_count() {
    let d = scratch("determinism");
    let runs: Vec<PathBuf> = [("a", "1"), ("b", "2"), ("c", "3")]
        .iter()
        .map(|(name, threads)| {
            let out = d.join(name);
            let o = sim(
                &["--planner", "cmaes", "--seed", "9", "--threads", threads],
                &out,
            );
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            out
        })
        .collect();
    for other in &runs[1..] {
        for f in [
            "map_mean.npy",
            "map_cov.npy",
            "metrics.csv",
            "measurements.csv",
            "trajectory.csv",
        ] {
            assert_eq!(
                std::fs::read(runs[0].join(f)).unwrap(),
                std::fs::read(other.join(f)).unwrap(),
                "{f} differs"
            );
        }
        assert_eq!(
            plans_without_timings(&runs[0].join("plans.csv")),
            plans_without_timings(&other.join("plans.csv"))
        );
    }
    // Another seed flies another mission.
    let e = d.join("e");
    assert!(
        sim(&["--planner", "cmaes", "--seed", "10"], &e)
            .status
            .success()
    );
    assert_ne!(
        std::fs::read(runs[0].join("metrics.csv")).unwrap(),
        std::fs::read(e.join("metrics.csv")).unwrap()
    );
    std::fs::remove_dir_all(&d).unwrap();
}

fn expect_error(args: &[&str], needles: &[&str]) {
    let d = scratch(&format!(
        "err-{}",
        args.join("").replace(['-', ',', '.'], "")
    ));
    let out = d.join("run");
    let o = sim(args, &out);
    assert!(!o.status.success(), "{args:?} succeeded");
    let err = String::from_utf8_lossy(&o.stderr);
    for n in needles {
        assert!(err.contains(n), "error for {args:?} lacks {n:?}: {err}");
    }
    assert!(!out.exists());
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn bad_planner_name_lists_the_valid_ones() {
    expect_error(
        &["--planner", "rrt"],
        &[
            "--planner",
            "`rrt`",
            "cmaes, lattice, coverage, ip, bo, rig-tree",
        ],
    );
}

#[test]
fn impossible_budget_is_rejected() {
    expect_error(&["--budget-s", "-5"], &["flight.budget_s", "-5"]);
    expect_error(&["--budget-s", "0"], &["flight.budget_s", "0"]);
}

#[test]
fn start_outside_the_bounds_is_rejected() {
    expect_error(&["--start", "30,0,4"], &["flight.start_x_m", "30"]);
    expect_error(&["--start", "0,0,40"], &["flight.start_altitude_m", "40"]);
}
