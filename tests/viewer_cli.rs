//! `mission --viewer`: the Rerun viewer process (python/viewer.py, with rerun-sdk from the
//! project's venv) follows a real mission over iceoryx2 and its recording lands in the run
//! directory, where Rerun's own `rrd verify` and `rrd print` read it; a viewer that dies never
//! stops a mission.

mod common;

use common::{json, root, stderr};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn scratch(name: &str) -> PathBuf {
    common::scratch("terrain-viewer", name)
}

fn mission(config: &Path, extra: &[&str], out: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
        .args(["mission", "--config"])
        .arg(config)
        .args(extra)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

/// Rerun's command-line tool from the venv scripts/test.sh makes (rerun-sdk ships it).
fn rerun(args: &[&str], file: &Path) -> Output {
    let exe = root().join(".venv/bin/rerun");
    Command::new(if exe.is_file() {
        exe
    } else {
        PathBuf::from("rerun")
    })
    .args(args)
    .arg(file)
    .output()
    .expect("rerun (rerun-sdk in .venv: run scripts/test.sh)")
}

#[test]
fn the_viewer_records_every_frame_and_plan_into_the_run_directory() {
    let d = scratch("record");
    let out = d.join("m");
    let o = mission(&root().join("configs/quick.toml"), &["--viewer"], &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let recording = out.join("recording.rrd");
    assert!(recording.is_file(), "no recording.rrd:\n{}", stderr(&o));

    let v = rerun(&["rrd", "verify"], &recording);
    assert!(v.status.success(), "{}", stderr(&v));
    let printed = rerun(&["rrd", "print"], &recording);
    assert!(printed.status.success(), "{}", stderr(&printed));
    let text = String::from_utf8_lossy(&printed.stdout).into_owned() + &stderr(&printed);
    for entity in [
        "/map/mean",
        "/map/variance",
        "/world/map",
        "/world/captures",
        "/world/path",
        "/world/plan",
        "/metrics/trace",
    ] {
        assert!(
            text.contains(entity),
            "{entity} missing from the recording:\n{text}"
        );
    }
    // It saw what the recorder wrote: every frame and every plan.
    let summary = json(&out.join("summary.json"));
    let log = std::fs::read_to_string(out.join("logs/viewer.log")).unwrap();
    let want = format!(
        "viewer: {} frames, {} plans recorded",
        summary["frames"], summary["plans"]
    );
    assert!(log.contains(&want), "{want:?} not in\n{log}");
    assert!(
        !d.read_dir().unwrap().any(|e| e
            .unwrap()
            .file_name()
            .to_string_lossy()
            .contains(".viewer-")),
        "the viewer's staging folder was left behind"
    );
}

#[test]
fn a_viewer_that_dies_or_never_starts_does_not_stop_the_mission() {
    let d = scratch("dies");
    let base = std::fs::read_to_string(root().join("configs/quick.toml")).unwrap();
    for (name, viewer, says) in [
        (
            "false",
            r#"viewer = ["false"]"#,
            "the viewer (`false`) exited before it was ready",
        ),
        (
            "missing",
            r#"viewer = ["/nonexistent/viewer"]"#,
            "cannot start the viewer `/nonexistent/viewer`",
        ),
    ] {
        let config = d.join(format!("{name}.toml"));
        std::fs::write(
            &config,
            format!("{base}\n[pipeline]\n{viewer}\nstartup_timeout_s = 5\n"),
        )
        .unwrap();
        let out = d.join(name);
        let o = mission(&config, &[], &out);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        assert!(out.join("summary.json").is_file());
        assert!(!out.join("recording.rrd").exists());
        let err = stderr(&o);
        assert!(
            err.contains(says),
            "{name}: the viewer's fate is not logged:\n{err}"
        );
    }
}

#[test]
fn the_viewer_streams_live_to_a_ground_station() {
    let d = scratch("live");
    // A ground station: Rerun listening for the viewer's gRPC stream, saving what it receives.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let exe = root().join(".venv/bin/rerun");
    let saved = d.join("ground.rrd");
    let mut station = Command::new(if exe.is_file() {
        exe
    } else {
        PathBuf::from("rerun")
    })
    .args(["--port", &port.to_string(), "--save"])
    .arg(&saved)
    .stdout(std::process::Stdio::null())
    .stderr(std::process::Stdio::null())
    .spawn()
    .expect("rerun (rerun-sdk in .venv: run scripts/test.sh)");
    let t0 = std::time::Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            t0.elapsed().as_secs() < 30,
            "the ground station never listened"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let python = root().join(".venv/bin/python3");
    let viewer = format!(
        "{:?}, {:?}, \"--connect\", \"rerun+http://127.0.0.1:{port}/proxy\"",
        python.display().to_string(),
        root().join("python/viewer.py").display().to_string()
    );
    let base = std::fs::read_to_string(root().join("configs/quick.toml")).unwrap();
    let config = d.join("live.toml");
    std::fs::write(
        &config,
        format!("{base}\n[pipeline]\nviewer = [{viewer}]\n"),
    )
    .unwrap();
    let out = d.join("m");
    let o = mission(&config, &[], &out);
    // SAFETY: SIGINT to the ground station this test started: it finishes its file and exits.
    unsafe {
        libc::kill(station.id() as libc::pid_t, libc::SIGINT);
    }
    let _ = station.wait();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(out.join("recording.rrd").is_file());
    let printed = rerun(&["rrd", "print"], &saved);
    let text = String::from_utf8_lossy(&printed.stdout).into_owned() + &stderr(&printed);
    for entity in ["/map/mean", "/world/path", "/world/plan"] {
        assert!(
            text.contains(entity),
            "{entity} never reached the ground station:\n{text}"
        );
    }
}
