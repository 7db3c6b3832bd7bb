//! End-to-end tests of `terrain-ipp bench` on the quick preset: outputs, resumption, errors.

mod common;

use common::stderr;

use std::path::PathBuf;

fn scratch(name: &str) -> PathBuf {
    common::scratch("terrain-bench", name)
}

fn bench(args: &[&str], out: &std::path::Path) -> std::process::Output {
    common::run_quick("bench", args, out)
}

const METHODS: [&str; 6] = ["lattice", "cmaes", "ip", "bo", "rig-tree", "coverage"];

#[test]
fn two_trials_of_every_method_aggregate_and_resume() {
    let d = scratch("all");
    let out = d.join("b");
    let args = [
        "--trials",
        "2",
        "--methods",
        "all",
        "--jobs",
        "2",
        "--seed-base",
        "5",
    ];
    let o = bench(&args, &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("0 already done, 12 to run"), "{err}");
    assert!(err.contains("[12/12]") && err.contains("ETA"), "{err}");

    // trials.csv: a header and one row per trial and method, seeds 5 and 6.
    let trials = std::fs::read_to_string(out.join("trials.csv")).unwrap();
    let rows: Vec<Vec<&str>> = trials
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), 12, "{trials}");
    let header: Vec<&str> = trials.lines().next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    for (trial, seed) in [("0", "5"), ("1", "6")] {
        for m in METHODS {
            assert!(
                rows.iter()
                    .any(|r| r[0] == trial && r[1] == seed && r[2] == m),
                "no row for trial {trial} {m}"
            );
            assert!(out.join(format!("runs/{m}-{seed}/summary.json")).is_file());
        }
    }
    for r in &rows {
        for c in [
            "final_trace",
            "time_averaged_trace",
            "time_averaged_rmse",
            "final_wmll",
        ] {
            let v: f64 = r[col(c)].parse().unwrap();
            assert!(v.is_finite(), "{c} = {v} in {r:?}");
        }
        // Time-averaged uncertainty is above the final one: Tr(P) only falls.
        let (avg, fin): (f64, f64) = (
            r[col("time_averaged_trace")].parse().unwrap(),
            r[col("final_trace")].parse().unwrap(),
        );
        assert!(avg > fin, "{r:?}");
        if r[2] != "coverage" && r[2] != "lattice" {
            assert!(r[col("evaluations")].parse::<usize>().unwrap() > 0, "{r:?}");
        }
    }
    // The same ground truth for every method of a trial.
    let truth = |m: &str| std::fs::read(out.join(format!("runs/{m}-5/ground_truth.npy"))).unwrap();
    for m in &METHODS[1..] {
        assert_eq!(truth("lattice"), truth(m), "{m}");
    }

    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    for label in ["Lattice", "CMA-ES", "IP", "BO", "RIG-tree", "Coverage"] {
        assert!(
            table.contains(&format!("| {label} | time-averaged | ")),
            "{table}"
        );
    }
    assert!(table.contains("| | paper Table I | 165.121 | 0.0972 | 0.0972 | -0.685 | -0.688 |"));
    assert!(table.contains(" ± "), "{table}");
    let csv = std::fs::read_to_string(out.join("table.csv")).unwrap();
    // Header, then time-averaged, final and paper rows per method.
    assert_eq!(csv.lines().count(), 1 + 3 * 6, "{csv}");
    for f in ["metrics.png", "map_evolution.png", "config.toml"] {
        assert!(out.join(f).is_file(), "missing {f}");
    }
    assert!(
        std::fs::read(out.join("map_evolution.png")).unwrap()
            == std::fs::read(out.join("runs/cmaes-5/map_evolution.png")).unwrap()
    );

    // A second invocation flies nothing and writes the same tables.
    let before = std::fs::metadata(out.join("runs/cmaes-6/summary.json"))
        .unwrap()
        .modified()
        .unwrap();
    let o = bench(&args, &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("12 already done, 0 to run"), "{err}");
    assert!(String::from_utf8_lossy(&o.stdout).contains("0 run(s) flown, 12 reused"));
    assert_eq!(
        std::fs::read_to_string(out.join("trials.csv")).unwrap(),
        trials
    );
    assert_eq!(
        std::fs::metadata(out.join("runs/cmaes-6/summary.json"))
            .unwrap()
            .modified()
            .unwrap(),
        before
    );

    // Another camera noise model is another benchmark: refused in the same folder.
    let o = bench(&[&args[..], &["--noise", "authors-bug"]].concat(), &out);
    common::assert_fails_with(&o, "another config");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn bad_methods_and_zero_trials_are_clear_errors() {
    let d = scratch("bad");
    let o = bench(&["--trials", "1", "--methods", "lattice,rrt"], &d.join("a"));
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains("--methods")
            && err.contains("unknown planner `rrt`")
            && err.contains("rig-tree"),
        "{err}"
    );
    let o = bench(&["--trials", "0"], &d.join("b"));
    common::assert_fails_with(&o, "--trials = 0");
    let o = bench(&["--trials", "1", "--jobs", "0"], &d.join("c"));
    common::assert_fails_with(&o, "--jobs = 0");
    for f in ["a", "b", "c"] {
        assert!(
            !d.join(f).exists(),
            "{f}: nothing written on an input error"
        );
    }
    std::fs::remove_dir_all(&d).unwrap();
}
