//! `terrain-ipp replay`: a finished run fused again, from its measurements or its images, under
//! its own config (the map comes back to 1e-9) or another one (the map is the library's fusion
//! of the same measurements under that config), and its refusals.

mod common;

use common::{assert_fails_with, npy, root, run_quick, stderr, worst_difference};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use terrain_config::Config;
use terrain_mapping::{Par, SensorModel, prior_map};
use terrain_record::rundir::read_measurements;

fn scratch(name: &str) -> PathBuf {
    common::scratch("terrain-replay", name)
}

fn replay(run: &Path, extra: &[&str], out: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
        .arg("replay")
        .arg(run)
        .args(extra)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

fn assert_same_map(a: &Path, b: &Path) {
    for f in ["map_mean.npy", "map_cov.npy"] {
        let d = worst_difference(&npy(&a.join(f)), &npy(&b.join(f)));
        assert!(d < 1e-9, "{f}: {d}");
    }
}

#[test]
fn a_sim_and_a_mission_replayed_under_their_own_config_give_their_maps() {
    let d = scratch("own");
    for command in ["sim", "mission"] {
        let run = d.join(command);
        let o = run_quick(command, &["--seed", "3"], &run);
        assert!(o.status.success(), "{command}: {}", stderr(&o));
        let again = d.join(format!("{command}-replay"));
        let o = replay(&run, &[], &again);
        assert!(o.status.success(), "{}", stderr(&o));
        assert_same_map(&run, &again);
        let summary = common::json(&again.join("summary.json"));
        assert_eq!(summary["command"], "replay");
        assert_eq!(summary["seed"], 3);
        let rows = |p: &Path| std::fs::read_to_string(p.join("measurements.csv")).unwrap();
        assert_eq!(rows(&run), rows(&again));
    }
}

#[test]
fn another_prior_and_sensor_model_fuse_the_same_measurements_anew() {
    let d = scratch("other");
    let run = d.join("sim");
    assert!(run_quick("sim", &["--seed", "5"], &run).status.success());
    let text = std::fs::read_to_string(root().join("configs/quick.toml"))
        .unwrap()
        .replace("length_scale_m = 2.75", "length_scale_m = 4.0")
        .replace("noise_a = 0.05", "noise_a = 0.02");
    let other = d.join("other.toml");
    std::fs::write(&other, text).unwrap();
    let again = d.join("replay");
    let o = replay(&run, &["--config", other.to_str().unwrap()], &again);
    assert!(o.status.success(), "{}", stderr(&o));

    // The library fusing the recorded measurements under the other config, variances anew.
    let cfg = Config::load(&other).unwrap();
    let sensor = SensorModel::from_config(&cfg.sensor);
    let mut map = prior_map(&cfg, Par::Seq).unwrap();
    for f in read_measurements(&run.join("measurements.csv")).unwrap() {
        let batch: Vec<_> = f
            .batch
            .iter()
            .map(|m| terrain_mapping::Measurement {
                variance: sensor.variance(f.pose.2),
                ..*m
            })
            .collect();
        map.fuse(&batch).unwrap();
    }
    assert!(worst_difference(&npy(&again.join("map_mean.npy")), &map.mean) < 1e-9);
    assert!(worst_difference(&npy(&again.join("map_cov.npy")), map.covariance()) < 1e-9);
    // And it is another map than the run's.
    assert!(
        worst_difference(
            &npy(&again.join("map_mean.npy")),
            &npy(&run.join("map_mean.npy"))
        ) > 1e-3
    );
}

#[test]
fn an_image_survey_replays_from_its_images() {
    let d = scratch("images");
    let poses = d.join("poses.csv");
    std::fs::write(
        &poses,
        "x_m,y_m,altitude_m,yaw_deg\n-6,-6,8.66,0\n6,6,12,45\n",
    )
    .unwrap();
    let config = root().join("configs/camera-sim.toml");
    let bin = || Command::new(env!("CARGO_BIN_EXE_terrain-ipp"));
    let images = d.join("imgs");
    let o = bin()
        .args(["render", "--config"])
        .arg(&config)
        .arg("--poses")
        .arg(&poses)
        .arg("--out")
        .arg(&images)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let run = d.join("survey");
    let o = bin()
        .args(["survey", "--config"])
        .arg(&config)
        .arg("--images")
        .arg(&images)
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let again = d.join("replay");
    let o = replay(&run, &["--from-images"], &again);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_same_map(&run, &again);
    // A run not made from images says so.
    let sim = d.join("sim");
    assert!(run_quick("sim", &[], &sim).status.success());
    assert_fails_with(
        &replay(&sim, &["--from-images"], &d.join("x")),
        "the run was not made from images",
    );
}

#[test]
fn what_cannot_be_replayed_is_refused_by_name() {
    let d = scratch("bad");
    let run = d.join("sim");
    assert!(run_quick("sim", &["--seed", "2"], &run).status.success());

    // A smaller map than the run's: the field and the blocks do not fit.
    let small = d.join("small.toml");
    let text = std::fs::read_to_string(root().join("configs/quick.toml"))
        .unwrap()
        .replace("rows = 16", "rows = 8");
    std::fs::write(&small, text).unwrap();
    let o = replay(&run, &["--config", small.to_str().unwrap()], &d.join("a"));
    assert_fails_with(&o, "expected a 8 x 16 array");

    // A torn measurements file names its line.
    let torn = d.join("torn");
    std::fs::create_dir_all(&torn).unwrap();
    for e in std::fs::read_dir(&run).unwrap() {
        let e = e.unwrap();
        // The run's files; its logs/ folder is not needed.
        if e.path().is_file() {
            std::fs::copy(e.path(), torn.join(e.file_name())).unwrap();
        }
    }
    let csv = std::fs::read_to_string(torn.join("measurements.csv")).unwrap();
    let mut lines: Vec<&str> = csv.lines().collect();
    let spoilt = lines[3].replacen(',', ",x", 9);
    lines[3] = &spoilt;
    std::fs::write(torn.join("measurements.csv"), lines.join("\n")).unwrap();
    let o = replay(&torn, &[], &d.join("b"));
    assert_fails_with(&o, "measurements.csv: line 4:");

    // Not a run directory.
    let o = replay(&d, &[], &d.join("c"));
    assert_fails_with(&o, "no config.toml; replay reads a finished run directory");
    for out in ["a", "b", "c"] {
        assert!(!d.join(out).exists(), "{out} was written");
    }
}
