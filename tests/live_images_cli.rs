//! `mission --images DIR`: recorded images through the whole pipeline. The `images` executor
//! plays a rendered folder over the real iceoryx2 `images` service, ingest in image mode
//! measures each frame, and the run's map is the one `survey --images` makes of the same
//! folder, in lockstep and in realtime, with a corrupt image in the folder, and with ingest
//! killed mid-flight.

mod common;

use common::{json, npy, root, stderr, stderr_lines, worst_difference};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn scratch(name: &str) -> PathBuf {
    common::scratch("terrain-live-images", name)
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
}

fn camera_config() -> PathBuf {
    root().join("configs/camera-sim.toml")
}

/// Five frames 2 s apart at every altitude band, turned and level.
const POSES: &str = "x_m,y_m,altitude_m,yaw_deg,t_s
-7.5,-7.5,8.66,0,10
7.5,-7.5,8.66,90,12
7.5,7.5,12,30,14
-7.5,7.5,17,0,16
0,0,25,0,18
";

/// A rendered folder of seed 4, and the survey of it.
fn folder(d: &Path) -> (PathBuf, PathBuf) {
    let poses = d.join("poses-in.csv");
    std::fs::write(&poses, POSES).unwrap();
    let images = d.join("images");
    let o = bin()
        .args(["render", "--seed", "4", "--config"])
        .arg(camera_config())
        .arg("--poses")
        .arg(&poses)
        .arg("--out")
        .arg(&images)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let survey = d.join("survey");
    let o = bin()
        .args(["survey", "--config"])
        .arg(camera_config())
        .arg("--images")
        .arg(&images)
        .arg("--out")
        .arg(&survey)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    (images, survey)
}

fn mission(images: &Path, extra: &[&str], out: &Path) -> Output {
    bin()
        .args(["mission", "--seed", "4", "--config"])
        .arg(camera_config())
        .arg("--images")
        .arg(images)
        .args(extra)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

fn assert_same_map(a: &Path, b: &Path) {
    for f in ["map_mean.npy", "map_cov.npy"] {
        let d = worst_difference(&npy(&a.join(f)), &npy(&b.join(f)));
        assert!(d < 1e-9, "{f} differs by {d}");
    }
}

#[test]
fn recorded_images_fly_through_the_pipeline_as_the_survey_maps_them() {
    let d = scratch("equal");
    let (images, survey) = folder(&d);
    for (name, extra) in [
        ("lockstep", &[][..]),
        ("realtime", &["--clock", "realtime", "--speed", "4"][..]),
    ] {
        let out = d.join(name);
        let o = mission(&images, extra, &out);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        assert_same_map(&out, &survey);
        let s = json(&out.join("summary.json"));
        assert_eq!(s["frames"], 5, "{name}");
        assert_eq!(s["executor"]["kind"], "images", "{name}");
        // Mission time runs from the first image: the last is at 8 s.
        let t_end = s["executor"]["t_end_s"].as_f64().unwrap();
        assert!((t_end - 8.0).abs() < 1e-9, "{name}: t_end {t_end}");
        let rows = |p: &Path| std::fs::read_to_string(p.join("measurements.csv")).unwrap();
        let (m, v) = (rows(&out), rows(&survey));
        assert_eq!(m.lines().count(), v.lines().count(), "{name}");
        let ingest = std::fs::read_to_string(out.join("logs/ingest.log")).unwrap();
        assert!(ingest.contains("5 batches published") && ingest.contains("0 images refused"));
    }
}

#[test]
fn corrupt_and_wrongly_sized_images_are_refused_by_frame_and_the_others_fused() {
    let d = scratch("corrupt");
    let (images, survey) = folder(&d);
    let f = images.join("frame-0002.png");
    let bytes = std::fs::read(&f).unwrap();
    std::fs::write(&f, &bytes[..bytes.len() / 3]).unwrap();
    // And one of another size than the camera, larger than it.
    let big = images.join("frame-0003.png");
    image::open(&big)
        .unwrap()
        .resize_exact(800, 600, image::imageops::FilterType::Nearest)
        .save(&big)
        .unwrap();
    let out = d.join("m");
    let o = mission(&images, &[], &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = json(&out.join("summary.json"));
    assert_eq!(s["frames"], 5);
    let executor = std::fs::read_to_string(out.join("logs/executor.log")).unwrap();
    assert!(
        executor.contains("frame 2 (row 4)") && executor.contains("frame-0002.png"),
        "{executor}"
    );
    let ingest = std::fs::read_to_string(out.join("logs/ingest.log")).unwrap();
    assert!(
        executor.contains("frame 3 (row 5)") && executor.contains("800 x 600 pixels"),
        "{executor}"
    );
    assert!(ingest.contains("refused the image of frame 2"), "{ingest}");
    assert!(ingest.contains("refused the image of frame 3"), "{ingest}");
    assert!(ingest.contains("2 images refused"), "{ingest}");
    // Frames 2 and 3 measured nothing; every other frame measured what the survey did.
    let frames_of = |p: &Path| -> Vec<u64> {
        std::fs::read_to_string(p.join("measurements.csv"))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| l.split(',').next().unwrap().parse().unwrap())
            .collect()
    };
    let (m, v) = (frames_of(&out), frames_of(&survey));
    assert!(!m.contains(&2) && !m.contains(&3));
    assert_eq!(
        m,
        v.into_iter()
            .filter(|&f| f != 2 && f != 3)
            .collect::<Vec<_>>()
    );
}

#[test]
fn ingest_killed_mid_flight_gets_the_images_again() {
    let d = scratch("kill");
    let (images, survey) = folder(&d);
    // A restart 3 s after the death: frames are captured while ingest is away, so the
    // executor must send their captures and images again.
    let text = std::fs::read_to_string(camera_config())
        .unwrap()
        .replace("[pipeline]\n", "[pipeline]\nrestart_backoff_ms = 3000.0\n");
    let config = d.join("slow-restart.toml");
    std::fs::write(&config, text).unwrap();
    let out = d.join("m");
    let mut child = bin()
        .args(["mission", "--seed", "4", "--clock", "realtime", "--config"])
        .arg(&config)
        .arg("--images")
        .arg(&images)
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let lines = stderr_lines(&mut child);
    let t0 = Instant::now();
    let mut pid = None;
    let mut log = String::new();
    while let Ok(line) = lines.recv_timeout(Duration::from_secs(60)) {
        log.push_str(&line);
        log.push('\n');
        if let Some(rest) = line.split("started ingest (pid ").nth(1) {
            pid = rest.trim_end_matches(')').parse::<i32>().ok();
        }
        if line.contains("capture   1 at") {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "{log}");
    }
    let pid = pid.unwrap_or_else(|| panic!("no ingest pid in\n{log}"));
    // SAFETY: kill(2) on the ingest this test's launcher started.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    while let Ok(line) = lines.recv_timeout(Duration::from_secs(60)) {
        log.push_str(&line);
        log.push('\n');
    }
    let status = child.wait().unwrap();
    assert!(status.success(), "{log}");
    assert!(log.contains("restarted ingest"), "{log}");
    // It resumed behind the flight and was sent the captures and images it missed.
    assert!(log.contains("ingest restarted at frame"), "{log}");
    assert!(log.contains("resent"), "{log}");
    assert_eq!(
        json(&out.join("summary.json"))["supervision"]["restarts"]["ingest"],
        1
    );
    assert_same_map(&out, &survey);
}
