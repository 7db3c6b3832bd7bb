//! End-to-end tests of the `terrain-ipp` binary: survey, check-config and their input errors.

mod common;

use common::{root, stderr};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
}

fn scratch(name: &str) -> PathBuf {
    common::scratch("terrain-e2e", name)
}

/// Runs `terrain-ipp survey` with an optional `--config`, the poses file and `extra` arguments
/// into `out`.
fn survey(config: Option<&Path>, poses: &Path, extra: &[&str], out: &Path) -> Output {
    let mut command = bin();
    command.arg("survey");
    if let Some(c) = config {
        command.arg("--config").arg(c);
    }
    command
        .arg("--poses")
        .arg(poses)
        .args(extra)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

/// scripts/check_rundir.py on a run directory. scripts/test.sh installs numpy; without it this
/// fails rather than passing vacuously.
fn check_rundir(out: &Path) {
    let py = Command::new("python3")
        .arg(root().join("scripts/check_rundir.py"))
        .arg(out)
        .output()
        .expect("python3 is needed: run the suite through scripts/test.sh");
    assert!(
        py.status.success(),
        "{}{}",
        String::from_utf8_lossy(&py.stdout),
        stderr(&py)
    );
}

fn read_npy(path: &Path) -> (Vec<u64>, Vec<f64>) {
    let bytes = std::fs::read(path).unwrap();
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    let shape = npy.shape().to_vec();
    (shape, npy.into_vec::<f64>().unwrap())
}

#[test]
fn survey_writes_a_complete_run_directory() {
    let d = scratch("survey");
    let out = d.join("run");
    let o = survey(
        Some(&root().join("configs/paper-sim.toml")),
        &root().join("configs/poses/grid-3x3.csv"),
        &["--seed", "3"],
        &out,
    );
    assert!(o.status.success(), "{}", stderr(&o));

    for f in [
        "config.toml",
        "ground_truth.npy",
        "measurements.csv",
        "map_mean.npy",
        "map_cov.npy",
        "metrics.csv",
        "summary.json",
        "ground_truth.png",
        "map_mean.png",
        "map_variance.png",
    ] {
        assert!(out.join(f).is_file(), "missing {f}");
    }
    let (shape, mean) = read_npy(&out.join("map_mean.npy"));
    assert_eq!(shape, vec![40, 40]);
    assert!(mean.iter().all(|v| v.is_finite()));
    let (shape, cov) = read_npy(&out.join("map_cov.npy"));
    assert_eq!(shape, vec![1600, 1600]);
    let trace: f64 = (0..1600).map(|i| cov[i * 1600 + i]).sum();
    assert!(trace < 387.3199 && trace > 0.0);

    let metrics = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
    let rows: Vec<&str> = metrics.lines().collect();
    assert_eq!(rows[0], "t_s,trace,trace_interesting,rmse,wrmse,mll,wmll");
    assert_eq!(rows.len(), 1 + 9, "one row per capture");
    // The trace only falls as captures are fused.
    let traces: Vec<f64> = rows[1..]
        .iter()
        .map(|r| r.split(',').nth(1).unwrap().parse().unwrap())
        .collect();
    assert!(traces.windows(2).all(|w| w[1] < w[0]));
    assert!((traces.last().unwrap() - trace).abs() < 1e-9);

    let meas = std::fs::read_to_string(out.join("measurements.csv")).unwrap();
    let mut lines = meas.lines();
    assert_eq!(
        lines.next().unwrap(),
        "frame,t_s,x_m,y_m,altitude_m,row,col,block_rows,block_cols,value,variance"
    );
    let body: Vec<&str> = lines.collect();
    // Each 8.66 m footprint is 15 x 15 cells; the corner and edge ones are clipped.
    assert!(
        body.len() > 9 * 150 && body.len() <= 9 * 225,
        "{}",
        body.len()
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["frames"], 9);
    assert_eq!(
        summary["measurements"].as_u64().unwrap() as usize,
        body.len()
    );
    assert_eq!(
        summary["timings"]["fusion_update_s"]
            .as_array()
            .unwrap()
            .len(),
        9
    );
    assert!((summary["prior"]["trace"].as_f64().unwrap() - 387.3199).abs() < 1e-3);
    // The resolved config loads back as a config.
    let c = bin()
        .arg("check-config")
        .arg(out.join("config.toml"))
        .output()
        .unwrap();
    assert!(c.status.success(), "{}", stderr(&c));
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn same_seed_same_run() {
    let d = scratch("determinism");
    let run = |name: &str| {
        let out = d.join(name);
        let o = survey(
            None,
            &root().join("configs/poses/grid-3x3.csv"),
            &["--seed", "5"],
            &out,
        );
        assert!(o.status.success(), "{}", stderr(&o));
        out
    };
    let (a, b) = (run("a"), run("b"));
    for f in [
        "map_mean.npy",
        "map_cov.npy",
        "metrics.csv",
        "measurements.csv",
        "ground_truth.npy",
    ] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f}"
        );
    }
    std::fs::remove_dir_all(&d).unwrap();
}

/// Runs survey with an edited paper config and/or poses; expects failure, a one-line error with
/// all `needles`, and no run directory.
fn expect_rejected(config_edit: Option<(&str, &str)>, poses: Option<&str>, needles: &[&str]) {
    let d = scratch(&format!(
        "bad-{}",
        needles
            .join("-")
            .replace(['`', ' ', '/', '.', '[', ']'], "")
    ));
    let mut cfg = std::fs::read_to_string(root().join("configs/paper-sim.toml")).unwrap();
    if let Some((from, to)) = config_edit {
        assert!(
            cfg.contains(from),
            "test edit target {from:?} not in preset"
        );
        cfg = cfg.replacen(from, to, 1);
    }
    std::fs::write(d.join("c.toml"), cfg).unwrap();
    std::fs::write(
        d.join("p.csv"),
        poses.unwrap_or("x,y,altitude\n0,0,8.66\n5,5,12\n"),
    )
    .unwrap();
    let out = d.join("run");
    let o = survey(Some(&d.join("c.toml")), &d.join("p.csv"), &[], &out);
    assert!(!o.status.success());
    let err = stderr(&o);
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected a one-line error, got:\n{err}");
    for n in needles {
        assert!(lines[0].contains(n), "error {:?} lacks {n:?}", lines[0]);
    }
    assert!(!out.exists(), "a rejected run must write nothing");
    let leftovers: Vec<_> = std::fs::read_dir(&d)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("partial"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn config_with_unknown_key_is_rejected() {
    expect_rejected(
        Some(("[sensor]\n", "[sensor]\nfov_z_deg = 40.0\n")),
        None,
        &["fov_z_deg", "[sensor]", "c.toml:"],
    );
}

#[test]
fn negative_resolution_is_rejected() {
    expect_rejected(
        Some(("resolution_m = 0.75", "resolution_m = -0.75")),
        None,
        &["grid.resolution_m", "-0.75"],
    );
}

#[test]
fn field_of_view_of_180_is_rejected() {
    expect_rejected(
        Some(("fov_x_deg = 60.0", "fov_x_deg = 180.0")),
        None,
        &["sensor.fov_x_deg", "180"],
    );
}

#[test]
fn envelopes_out_of_order_are_rejected() {
    expect_rejected(
        Some((
            "[[sensor.envelopes]]\nabove_altitude_m = 10.0\ndownsample = 2\n",
            "[[sensor.envelopes]]\nabove_altitude_m = 10.0\ndownsample = 2\n\n[[sensor.envelopes]]\nabove_altitude_m = 4.0\ndownsample = 4\n",
        )),
        None,
        &["sensor.envelopes[1].above_altitude_m", "4"],
    );
}

#[test]
fn poses_missing_a_column_are_rejected() {
    expect_rejected(
        None,
        Some("x,altitude\n0,8.66\n"),
        &["p.csv", "missing column `y`"],
    );
}

#[test]
fn poses_with_nan_are_rejected() {
    expect_rejected(
        None,
        Some("x,y,altitude\n0,0,8.66\n1,NaN,8.66\n"),
        &["p.csv", "line 3", "`y`", "NaN"],
    );
}

#[test]
fn pose_outside_the_map_is_rejected() {
    expect_rejected(
        None,
        Some("x,y,altitude\n0,0,8.66\n16.5,0,8.66\n"),
        &["p.csv line 3", "x = 16.5", "[-15, 15]"],
    );
}

#[test]
fn check_config_prints_the_resolved_config() {
    for preset in ["paper-sim", "paper-indoor", "quick"] {
        let o = bin()
            .arg("check-config")
            .arg(root().join(format!("configs/{preset}.toml")))
            .output()
            .unwrap();
        assert!(o.status.success(), "{preset}: {}", stderr(&o));
        let text = String::from_utf8(o.stdout).unwrap();
        assert!(
            text.contains("[grid]") && text.contains("resolution_m"),
            "{text}"
        );
    }
    let d = scratch("check");
    std::fs::write(d.join("bad.toml"), "[grid]\nrows = 4\n").unwrap();
    let o = bin()
        .arg("check-config")
        .arg(d.join("bad.toml"))
        .output()
        .unwrap();
    common::assert_fails_with(&o, "missing field");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn run_directory_loads_in_numpy() {
    let d = scratch("numpy");
    let out = d.join("run");
    std::fs::write(d.join("p.csv"), "x,y,altitude\n0,0,4\n-4,3,8\n5,-5,2\n").unwrap();
    let o = survey(
        Some(&root().join("configs/quick.toml")),
        &d.join("p.csv"),
        &[],
        &out,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    check_rundir(&out);
    std::fs::remove_dir_all(&d).unwrap();
}

/// Lawnmower legs over a square field of `half_m` either side of the centre at `altitude`.
fn lawnmower(half_m: f64, spacing_m: f64, altitude: f64) -> String {
    let mut s = String::from("x,y,altitude\n");
    let steps = (2.0 * half_m / spacing_m).floor() as usize;
    for i in 0..=steps {
        for k in 0..=steps {
            let k = if i % 2 == 0 { k } else { steps - k };
            let (x, y) = (
                -half_m + i as f64 * spacing_m,
                -half_m + k as f64 * spacing_m,
            );
            s.push_str(&format!("{x},{y},{altitude}\n"));
        }
    }
    s
}

#[test]
fn a_hectare_survey_writes_a_tiled_map_that_numpy_reads() {
    let d = scratch("field-1ha");
    let out = d.join("run");
    std::fs::write(d.join("p.csv"), lawnmower(45.0, 18.0, 17.0)).unwrap();
    let o = survey(
        Some(&root().join("configs/field-1ha.toml")),
        &d.join("p.csv"),
        &[],
        &out,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("17689 cells"), "{}", stderr(&o));
    assert!(!out.join("map_cov.npy").exists());
    let (shape, index) = {
        let bytes = std::fs::read(out.join("map_cov_index.npy")).unwrap();
        let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
        (npy.shape().to_vec(), npy.into_vec::<i64>().unwrap())
    };
    assert_eq!(shape[1], 5);
    // Every tile (23 x 23 of 6 x 6 cells) has its own block.
    let own = index.chunks(5).filter(|r| r[2] == 0 && r[3] == 0).count();
    assert_eq!(own, 23 * 23);
    let (vshape, var) = read_npy(&out.join("map_var.npy"));
    assert_eq!(vshape, [133, 133]);
    assert!(
        var.iter().all(|&v| v > 0.0 && v < 0.2),
        "{:?}",
        var.iter().fold(0.0f64, |a, &b| a.max(b))
    );
    // numpy rebuilds the variances from the blocks and checks them against every other file.
    check_rundir(&out);
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn bench_and_stress_refuse_a_tiled_map_and_a_dense_map_refuses_a_hectare() {
    let d = scratch("field-refusals");
    for (command, extra) in [("bench", &["--trials", "1"][..]), ("stress", &[][..])] {
        let o = bin()
            .arg(command)
            .args(extra)
            .arg("--config")
            .arg(root().join("configs/field-1ha.toml"))
            .arg("--out")
            .arg(d.join(command))
            .output()
            .unwrap();
        assert!(!o.status.success());
        assert_eq!(
            stderr(&o).trim(),
            "error: mapping.representation = \"tiled\": this command needs the dense map; mission, sim, survey and replay run on a tiled one",
            "{command}"
        );
        assert!(!d.join(command).exists());
    }
    let text = std::fs::read_to_string(root().join("configs/field-1ha.toml"))
        .unwrap()
        .replace("representation = \"tiled\"", "representation = \"dense\"")
        .replace("tile_cells = 6\n", "")
        .replace("band_m = 19.26380750500103\n", "");
    std::fs::write(d.join("dense.toml"), text).unwrap();
    std::fs::write(d.join("p.csv"), "x,y,altitude\n0,0,9\n").unwrap();
    let o = survey(
        Some(&d.join("dense.toml")),
        &d.join("p.csv"),
        &[],
        &d.join("run"),
    );
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains(
            "config key `grid.rows` = 133: with `grid.cols` = 133 the map has 17689 cells; the dense covariance holds at most 16384 (2.5 GB here): set mapping.representation = \"tiled\""
        ),
        "{}",
        stderr(&o)
    );
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn a_tiled_field_beyond_the_machine_is_refused_before_anything_runs() {
    let d = scratch("field-huge");
    // 30,000 x 30,000 cells: nine hundred million, whose mean and variances alone outgrow 24 GB.
    let text = std::fs::read_to_string(root().join("configs/field-1ha.toml"))
        .unwrap()
        .replace("rows = 133", "rows = 30000")
        .replace("cols = 133", "cols = 30000");
    std::fs::write(d.join("huge.toml"), text).unwrap();
    std::fs::write(d.join("p.csv"), "x,y,altitude\n0,0,9\n").unwrap();
    let o = survey(
        Some(&d.join("huge.toml")),
        &d.join("p.csv"),
        &[],
        &d.join("run"),
    );
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("config keys `grid.rows` = 30000 and `grid.cols` = 30000 (900000000 cells)")
            && e.contains("tiled map")
            && e.contains("needs"),
        "{e}"
    );
    assert!(!d.join("run").exists());
    std::fs::remove_dir_all(&d).unwrap();
}
