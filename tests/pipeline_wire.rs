//! The real fusion and planner processes against hostile and concurrent input on the wire: the
//! test itself is an iceoryx2 participant in the processes' domain.

mod common;

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use terrain_config::Config;
use terrain_mapping::{GaussianMap, Grid, Measurement, Par, SensorModel, prior_map};
use terrain_msgs::{
    BatchHeader, CONTRACT_VERSION, PlanRequest, SnapshotHeader, StatusEvent, WireMeasurement, ack,
    status,
};
use terrain_node::bus::{Bus, Sizing, slice_publisher, stream_publisher, subscriber, subscribers};
use terrain_sim::camera::Camera;
use terrain_sim::ground_truth::GroundTruth;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn domain(tag: &str) -> String {
    format!("tippt{}{tag}", std::process::id())
}

fn spawn(role: &str, config: &str, domain: &str, extra: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
        .args(["process", role, "--config"])
        .arg(root().join(config))
        .args(["--domain", domain])
        .args(extra)
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap()
}

fn finish(child: Child) -> (bool, String) {
    let o = child.wait_with_output().unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn wait_for(what: &str, timeout_s: f64, mut cond: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !cond() {
        assert!(
            t0.elapsed().as_secs_f64() < timeout_s,
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn send_batch(
    publisher: &terrain_node::bus::Pub<[WireMeasurement], BatchHeader>,
    header: BatchHeader,
    batch: &[WireMeasurement],
) {
    let mut s = publisher.loan_slice_uninit(batch.len()).unwrap();
    *s.user_header_mut() = header;
    s.write_from_slice(batch).send().unwrap();
    terrain_node::wake_peers();
}

fn header(frame: u64, count: usize) -> BatchHeader {
    BatchHeader {
        contract: CONTRACT_VERSION,
        frame,
        t_s: frame as f64,
        pose: [0.0, 0.0, 5.0],
        count: count as u64,
        ..Default::default()
    }
}

fn done(bus_status: &terrain_node::bus::Pub<StatusEvent>) {
    bus_status
        .send_copy(StatusEvent {
            contract: CONTRACT_VERSION,
            kind: status::DONE,
            ..Default::default()
        })
        .unwrap();
    terrain_node::wake_peers();
}

/// The quick preset, its map and the map's cell count.
fn quick() -> (Config, Grid, usize) {
    let config = Config::load(&root().join("configs/quick.toml")).unwrap();
    let grid = Grid::from_config(&config.grid);
    let n = grid.cells();
    (config, grid, n)
}

#[test]
fn fusion_refuses_hostile_batches_and_keeps_what_it_fused() {
    let dom = domain("f");
    let (config, grid, n) = quick();
    let fusion = spawn("fusion", "configs/quick.toml", &dom, &[]);
    {
        let bus = Bus::new(&dom, "test", Sizing::mission(&config)).unwrap();
        // A peer that publishes wakes the others, as the pipeline's processes do.
        let _wake = terrain_node::open_wake(&bus).unwrap();
        let batches = slice_publisher(&bus.measurements().unwrap(), "test", n, true).unwrap();
        let snaps = subscriber(&bus.snapshots().unwrap(), "test").unwrap();
        let status_pub = stream_publisher(&bus.status().unwrap(), "test").unwrap();
        let measurements = bus.measurements().unwrap();
        wait_for("fusion to subscribe", 60.0, || {
            subscribers(&measurements) >= 1
        });

        let truth = GroundTruth::from_config(&config, 4).unwrap();
        let mut camera = Camera::new(
            SensorModel::from_config(&config.sensor),
            config.sensor.noise_model,
            4,
        );
        let good1 = camera.capture(&grid, &truth.values, 1.0, 2.0, 5.0);
        let good2 = camera.capture(&grid, &truth.values, -3.0, -1.0, 9.0);
        let wire = |b: &[Measurement]| -> Vec<WireMeasurement> {
            b.iter().map(terrain_processes::convert::wire).collect()
        };
        let (w1, w2) = (wire(&good1), wire(&good2));
        send_batch(&batches, header(0, w1.len()), &w1);
        let mut nan = w1.clone();
        nan[3].value = f64::NAN;
        send_batch(&batches, header(1, nan.len()), &nan);
        let mut neg = w1.clone();
        neg[0].variance = -1.0;
        send_batch(&batches, header(2, neg.len()), &neg);
        let mut out = w1.clone();
        out[1].row = 999;
        send_batch(&batches, header(3, out.len()), &out);
        send_batch(
            &batches,
            BatchHeader {
                contract: 99,
                ..header(4, w1.len())
            },
            &w1,
        );
        send_batch(&batches, header(5, w1.len() + 1), &w1);
        send_batch(&batches, header(6, w2.len()), &w2);

        let mut last: Option<(SnapshotHeader, Vec<f64>)> = None;
        wait_for("fusion to handle every batch", 60.0, || {
            while let Some(s) = snaps.receive().unwrap() {
                last = Some((*s.user_header(), s.payload().to_vec()));
            }
            last.as_ref()
                .is_some_and(|(h, _)| h.frames_fused + h.rejected_batches >= 7)
        });
        let (h, payload) = last.unwrap();
        assert_eq!((h.frames_fused, h.rejected_batches), (2, 5));
        // Nothing accepted was lost and nothing refused leaked in: the same two fusions here.
        let mut map: GaussianMap = prior_map(&config, Par::Seq).unwrap();
        map.fuse(&good1).unwrap();
        map.fuse(&good2).unwrap();
        assert_eq!(&payload[..n], &map.mean[..]);
        assert_eq!(&payload[n..], map.covariance());
        done(&status_pub);
    }
    let (ok, err) = finish(fusion);
    assert!(ok, "{err}");
    for want in [
        "measurement[3].value = NaN",
        "measurement[0].variance = -1",
        "measurement[1].block",
        "contract version 99",
        "count = ",
        "2 frames fused, 5 batches refused",
    ] {
        assert!(err.contains(want), "fusion log lacks `{want}`:\n{err}");
    }
    let stale = terrain_node::bus::close_domain(&dom);
    assert!(stale.is_empty(), "stale shared memory: {stale:?}");
    assert!(terrain_node::bus::domain_files(&dom).is_empty());
}

#[test]
fn fusion_publishes_newer_maps_while_the_planner_evaluates() {
    let dom = domain("p");
    // The paper preset: one CMA-ES replan takes seconds.
    let config = Config::paper_sim();
    let grid = Grid::from_config(&config.grid);
    let n = grid.cells();
    let fusion = spawn(
        "fusion",
        "configs/paper-sim.toml",
        &dom,
        &["--clock", "realtime"],
    );
    let planner = spawn(
        "planner",
        "configs/paper-sim.toml",
        &dom,
        &["--clock", "realtime"],
    );
    {
        let bus = Bus::new(&dom, "test", Sizing::mission(&config)).unwrap();
        // A peer that publishes wakes the others, as the pipeline's processes do.
        let _wake = terrain_node::open_wake(&bus).unwrap();
        let batches = slice_publisher(&bus.measurements().unwrap(), "test", n, true).unwrap();
        let requests = stream_publisher(&bus.plan_requests().unwrap(), "test").unwrap();
        let plans = subscriber(&bus.plans().unwrap(), "test").unwrap();
        let snaps = subscriber(&bus.snapshots().unwrap(), "test").unwrap();
        let status_pub = stream_publisher(&bus.status().unwrap(), "test").unwrap();
        // A second snapshot publisher with the wrong geometry: the planner must refuse it.
        let bogus = slice_publisher(&bus.snapshots().unwrap(), "test", n + n * n, false).unwrap();
        let (mf, rf, sf) = (
            bus.measurements().unwrap(),
            bus.plan_requests().unwrap(),
            bus.snapshots().unwrap(),
        );
        let mut version = None;
        wait_for("fusion and planner to connect", 120.0, || {
            while let Some(s) = snaps.receive().unwrap() {
                version = Some(s.user_header().version);
            }
            version.is_some()
                && subscribers(&mf) >= 1
                && subscribers(&rf) >= 1
                && subscribers(&sf) >= 2
        });
        let mut s = bogus.loan_slice_uninit(20).unwrap();
        *s.user_header_mut() = SnapshotHeader {
            contract: CONTRACT_VERSION,
            version: 1000,
            rows: 2,
            cols: 2,
            ..Default::default()
        };
        s.write_from_fn(|_| 0.0).send().unwrap();
        terrain_node::wake_peers();
        // The planner wakes on it and reads it before the next.
        std::thread::sleep(Duration::from_millis(300));
        // The right size, but a NaN in the covariance.
        let mut s = bogus.loan_slice_uninit(n + n * n).unwrap();
        *s.user_header_mut() = SnapshotHeader {
            contract: CONTRACT_VERSION,
            version: 2000,
            rows: grid.rows as u64,
            cols: grid.cols as u64,
            ..Default::default()
        };
        s.write_from_fn(|i| if i == n + 7 { f64::NAN } else { 0.5 })
            .send()
            .unwrap();
        terrain_node::wake_peers();
        std::thread::sleep(Duration::from_millis(300));

        let f = &config.flight;
        requests
            .send_copy(PlanRequest {
                contract: CONTRACT_VERSION,
                plan: 0,
                start: [f.start_x_m, f.start_y_m, f.start_altitude_m],
                remaining_budget_s: f.budget_s,
                ..Default::default()
            })
            .unwrap();
        terrain_node::wake_peers();
        // A camera stream while the planner works.
        let truth = GroundTruth::from_config(&config, 1).unwrap();
        let mut camera = Camera::new(
            SensorModel::from_config(&config.sensor),
            config.sensor.noise_model,
            1,
        );
        let mut frame = 0;
        let mut sent_at = Instant::now() - Duration::from_secs(1);
        let mut plan = None;
        wait_for("a plan", 300.0, || {
            if let Some(p) = plans.receive().unwrap() {
                plan = Some(*p.user_header());
                return true;
            }
            if sent_at.elapsed() > Duration::from_millis(200) && frame < 40 {
                let b = camera.capture(&grid, &truth.values, -10.0 + frame as f64 * 0.5, 0.0, 6.0);
                let w: Vec<WireMeasurement> =
                    b.iter().map(terrain_processes::convert::wire).collect();
                send_batch(&batches, header(frame, w.len()), &w);
                frame += 1;
                sent_at = Instant::now();
            }
            false
        });
        let plan = plan.unwrap();
        assert!(
            plan.snapshot_newest > plan.snapshot_version,
            "fusion published no newer snapshot while the planner evaluated: {plan:?}"
        );
        assert!(
            plan.snapshot_version < 1000,
            "the planner used the bogus snapshot"
        );
        assert!(plan.evaluations > 0);
        done(&status_pub);
    }
    let (ok_f, err_f) = finish(fusion);
    let (ok_p, err_p) = finish(planner);
    assert!(ok_f, "{err_f}");
    assert!(ok_p, "{err_p}");
    assert!(err_p.contains("refused snapshot"), "{err_p}");
    assert!(err_p.contains("value 1607 = NaN is not finite"), "{err_p}");
    assert!(err_p.contains("2 snapshots refused"), "{err_p}");
    let stale = terrain_node::bus::close_domain(&dom);
    assert!(stale.is_empty(), "stale shared memory: {stale:?}");
    assert!(terrain_node::bus::domain_files(&dom).is_empty());
}

/// Runs a supervised fusion over `state` until it has handled `frames` batches, then ends it
/// (DONE and FINISHED). Returns its log and the last snapshot (header, payload).
fn supervised_fusion(
    dom: &str,
    state: &std::path::Path,
    send: &[Vec<WireMeasurement>],
    first_frame: u64,
    frames: u64,
) -> (bool, String, Option<(SnapshotHeader, Vec<f64>)>) {
    let state_arg = state.display().to_string();
    let mut fusion = spawn(
        "fusion",
        "configs/quick.toml",
        dom,
        &["--state-dir", &state_arg],
    );
    let mut last: Option<(SnapshotHeader, Vec<f64>)> = None;
    {
        let bus = Bus::new(dom, "test", Sizing::mission(&quick().0)).unwrap();
        // A peer that publishes wakes the others, as the pipeline's processes do.
        let _wake = terrain_node::open_wake(&bus).unwrap();
        let batches = slice_publisher(&bus.measurements().unwrap(), "test", 256, true).unwrap();
        let snaps = subscriber(&bus.snapshots().unwrap(), "test").unwrap();
        let status_pub = stream_publisher(&bus.status().unwrap(), "test").unwrap();
        let acks = subscriber(&bus.acks().unwrap(), "test").unwrap();
        let measurements = bus.measurements().unwrap();
        let t0 = Instant::now();
        // Fusion may refuse to start (a corrupted journal): then it never subscribes.
        while subscribers(&measurements) < 1
            && t0.elapsed() < Duration::from_secs(60)
            && fusion.try_wait().unwrap().is_none()
        {
            std::thread::sleep(Duration::from_millis(5));
        }
        if subscribers(&measurements) >= 1 {
            for (k, w) in send.iter().enumerate() {
                send_batch(&batches, header(first_frame + k as u64, w.len()), w);
            }
            // Every sent batch is acknowledged (fused, refused or a duplicate): a restored
            // state can already be at `frames` before the resent batches are read.
            let mut unacked: std::collections::BTreeSet<u64> =
                (0..send.len() as u64).map(|k| first_frame + k).collect();
            wait_for("fusion to handle every batch", 60.0, || {
                while let Some(s) = snaps.receive().unwrap() {
                    last = Some((*s.user_header(), s.payload().to_vec()));
                }
                while let Some(a) = acks.receive().unwrap() {
                    if a.kind != ack::STATE {
                        unacked.remove(&a.frame);
                    }
                }
                unacked.is_empty() && last.as_ref().is_some_and(|(h, _)| h.next_frame >= frames)
            });
            for kind in [status::DONE, status::FINISHED] {
                status_pub
                    .send_copy(StatusEvent {
                        contract: CONTRACT_VERSION,
                        kind,
                        frames,
                        ..Default::default()
                    })
                    .unwrap();
                terrain_node::wake_peers();
            }
        }
        let (ok, log) = finish(fusion);
        (ok, log, last)
    }
}

#[test]
fn fusion_state_files_survive_corruption_or_refuse_it_clearly() {
    let dom = domain("j");
    let (config, grid, n) = quick();
    let state = std::env::temp_dir().join(format!("tipp-journal-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&state);
    let truth = GroundTruth::from_config(&config, 2).unwrap();
    let mut camera = Camera::new(
        SensorModel::from_config(&config.sensor),
        config.sensor.noise_model,
        2,
    );
    let shots: Vec<Vec<Measurement>> = (0..5)
        .map(|k| camera.capture(&grid, &truth.values, -4.0 + 2.0 * k as f64, 1.0, 5.0))
        .collect();
    let wire: Vec<Vec<WireMeasurement>> = shots
        .iter()
        .map(|b| b.iter().map(terrain_processes::convert::wire).collect())
        .collect();
    let mut expected: GaussianMap = prior_map(&config, Par::Seq).unwrap();
    for b in &shots {
        expected.fuse(b).unwrap();
        expected.covariance();
    }
    let expected_cov = expected.covariance().to_vec();
    let check = |(ok, log, last): (bool, String, Option<(SnapshotHeader, Vec<f64>)>)| {
        assert!(ok, "{log}");
        let (h, payload) = last.expect("a snapshot");
        assert_eq!((h.frames_fused, h.next_frame), (5, 5), "{log}");
        assert_eq!(&payload[..n], &expected.mean[..], "{log}");
        assert_eq!(&payload[n..], &expected_cov[..], "{log}");
        log
    };
    // Three frames, then a restart that adds two: checkpoint (every 20 frames: only the final
    // one) plus journal.
    let (ok, log, _) = supervised_fusion(&dom, &state, &wire[..3], 0, 3);
    assert!(ok, "{log}");
    let log = check(supervised_fusion(&dom, &state, &wire[3..], 3, 5));
    assert!(log.contains("restored 3 frames"), "{log}");
    // The same batches again are duplicates: nothing changes.
    let log = check(supervised_fusion(&dom, &state, &wire[..2], 0, 5));
    assert!(log.contains("2 duplicates dropped"), "{log}");
    let fdir = state.join("fusion");
    // A corrupted checkpoint is refused with a reason; the journal alone restores the map.
    let ckpt = fdir.join("checkpoint.bin");
    let mut bytes = std::fs::read(&ckpt).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x55;
    std::fs::write(&ckpt, &bytes).unwrap();
    let log = check(supervised_fusion(&dom, &state, &[], 5, 5));
    assert!(
        log.contains("ignoring checkpoint") && log.contains("checksum mismatch"),
        "{log}"
    );
    // A truncated checkpoint: the same.
    let bytes = std::fs::read(&ckpt).unwrap();
    std::fs::write(&ckpt, &bytes[..100]).unwrap();
    let log = check(supervised_fusion(&dom, &state, &[], 5, 5));
    assert!(
        log.contains("ignoring checkpoint") && log.contains("truncated"),
        "{log}"
    );
    // A torn last journal record (a crash mid-write) is dropped; the batch it held was never
    // acknowledged, so ingest would resend it: here the test does.
    let journal = fdir.join("journal.bin");
    std::fs::remove_file(&ckpt).unwrap();
    let bytes = std::fs::read(&journal).unwrap();
    std::fs::write(&journal, &bytes[..bytes.len() - 10]).unwrap();
    let log = check(supervised_fusion(&dom, &state, &wire[4..], 4, 5));
    assert!(log.contains("torn last record"), "{log}");
    // A corrupted record inside the journal: fusion refuses to start and says where.
    std::fs::remove_file(&ckpt).unwrap();
    let mut bytes = std::fs::read(&journal).unwrap();
    bytes[40] ^= 0xff;
    std::fs::write(&journal, &bytes).unwrap();
    let (ok, log, _) = supervised_fusion(&dom, &state, &[], 5, 5);
    assert!(!ok, "fusion started on a corrupted journal:\n{log}");
    assert!(
        log.contains("journal.bin") && log.contains("record 0 at byte 16"),
        "{log}"
    );
    // A journal of another format version: refused, naming the version.
    let mut bytes = std::fs::read(&journal).unwrap();
    bytes[40] ^= 0xff;
    bytes[12] = 9;
    std::fs::write(&journal, &bytes).unwrap();
    let (ok, log, _) = supervised_fusion(&dom, &state, &[], 5, 5);
    assert!(!ok);
    assert!(log.contains("format version 9"), "{log}");
    let _ = std::fs::remove_dir_all(&state);
    let _ = terrain_node::bus::close_domain(&dom);
}

/// On a tiled map fusion answers a planner's window request once its map holds the frames asked
/// for, with the window's mean and covariance exactly as the map has them; a newer request
/// replaces one still waiting, and a repeat is answered once; an oversized, off-map or foreign
/// request is refused, named in the log and answered with an empty window, and fusion carries
/// on.
#[test]
fn fusion_answers_window_requests_and_refuses_hostile_ones() {
    use terrain_msgs::{WindowHeader, WindowRequest};
    let dom = domain("w");
    let dir = std::env::temp_dir().join(format!("tipp-window-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = common::tiled_quick(&dir, "");
    let config = Config::load(&path).unwrap();
    let grid = Grid::from_config(&config.grid);
    let fusion = spawn("fusion", path.to_str().unwrap(), &dom, &[]);
    let answers = {
        let bus = Bus::new(&dom, "test", Sizing::mission(&config)).unwrap();
        let _wake = terrain_node::open_wake(&bus).unwrap();
        let batches =
            slice_publisher(&bus.measurements().unwrap(), "test", grid.cells(), true).unwrap();
        let requests = stream_publisher(&bus.window_requests().unwrap(), "test").unwrap();
        let windows = subscriber(&bus.windows().unwrap(), "test").unwrap();
        let status_pub = stream_publisher(&bus.status().unwrap(), "test").unwrap();
        let request_service = bus.window_requests().unwrap();
        wait_for("fusion to subscribe", 60.0, || {
            subscribers(&request_service) >= 1
        });
        let good = WindowRequest {
            contract: CONTRACT_VERSION,
            plan: 1,
            frames_required: 1,
            row: 2,
            col: 3,
            rows: 10,
            cols: 10,
            ..Default::default()
        };
        for r in [
            WindowRequest {
                rows: 16,
                cols: 16,
                row: 0,
                col: 0,
                ..good
            },
            WindowRequest { row: 12, ..good },
            WindowRequest {
                contract: 99,
                ..good
            },
            WindowRequest {
                plan: 5,
                frames_required: 5,
                ..good
            },
            good,
            good,
        ] {
            requests.send_copy(r).unwrap();
        }
        terrain_node::wake_peers();
        let truth = GroundTruth::from_config(&config, 4).unwrap();
        let mut camera = Camera::new(
            SensorModel::from_config(&config.sensor),
            config.sensor.noise_model,
            4,
        );
        let batch = camera.capture(&grid, &truth.values, 1.0, 2.0, 5.0);
        let wire: Vec<WireMeasurement> =
            batch.iter().map(terrain_processes::convert::wire).collect();
        // After the requests: they wait for this frame.
        std::thread::sleep(Duration::from_millis(200));
        send_batch(&batches, header(0, wire.len()), &wire);
        let mut got: Vec<(WindowHeader, Vec<f64>)> = Vec::new();
        wait_for("the window", 60.0, || {
            while let Some(s) = windows.receive().unwrap() {
                got.push((*s.user_header(), s.payload().to_vec()));
            }
            got.iter().any(|(h, _)| h.rows > 0)
        });
        // Anything more (the repeat, the replaced one waiting on frame 5) would come at once.
        std::thread::sleep(Duration::from_millis(300));
        while let Some(s) = windows.receive().unwrap() {
            got.push((*s.user_header(), s.payload().to_vec()));
        }
        let mut map = terrain_mapping::field_map(&config, Par::Seq).unwrap();
        map.fuse(&batch).unwrap();
        let terrain_mapping::FieldMap::Tiled(map) = map else {
            panic!("the config is tiled");
        };
        let (mean, cov) = map.window((2, 3), (10, 10));
        let headers: Vec<WindowHeader> = got.iter().map(|g| g.0).collect();
        assert_eq!(got.len(), 4, "{headers:?}");
        // The three refusals first, in order: empty windows of the plan asked for.
        for ((h, payload), row) in got.iter().zip([0, 12, 2]) {
            assert_eq!(
                (h.plan, h.row, h.rows, h.cols),
                (1, row, 0, 0),
                "{headers:?}"
            );
            assert!(payload.is_empty());
        }
        let (h, payload) = &got[3];
        assert_eq!((h.plan, h.next_frame, h.frames_fused), (1, 1, 1));
        assert_eq!([h.row, h.col, h.rows, h.cols], [2, 3, 10, 10]);
        assert_eq!(&payload[..100], &mean[..]);
        assert_eq!(&payload[100..], &cov[..]);
        done(&status_pub);
        got.iter().filter(|(h, _)| h.rows > 0).count()
    };
    let (ok, err) = finish(fusion);
    assert!(ok, "{err}");
    assert_eq!(answers, 1);
    for want in [
        "refused window request: window request: rows x cols = 16 x 16: more cells than",
        "refused window request: window request: row, col, rows, cols = rows 12+10 cols 3+10: not a block on the map",
        "refused window request: window request: contract version 99",
        "window 10 x 10 at (2, 3) for plan 1 sent",
    ] {
        assert!(err.contains(want), "fusion log lacks `{want}`:\n{err}");
    }
    assert!(terrain_node::bus::close_domain(&dom).is_empty());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A tiled map's snapshots are the cells each version changed. A reader that keeps up applies
/// every one and holds fusion's map bit for bit; one that falls more than a buffer behind finds
/// a key frame among the versions it still has; one that joins late asks with MAP_WANTED and is
/// sent the whole map at once.
#[test]
fn a_tiled_reader_that_falls_behind_asks_for_the_whole_map_and_gets_it() {
    use terrain_msgs::{KEYFRAME_EVERY, SnapshotHeader, decode_tiled_snapshot};
    type Snapshots = terrain_node::bus::Sub<[f64], SnapshotHeader>;
    /// A reader's copy of the map: mean, variances, the version held.
    struct Copy {
        mean: Vec<f64>,
        var: Vec<f64>,
        held: Option<u64>,
        gaps: usize,
    }
    impl Copy {
        fn read(&mut self, sub: &Snapshots, grid: &Grid) {
            let shape = terrain_msgs::MapShape {
                rows: grid.rows,
                cols: grid.cols,
            };
            while let Some(s) = sub.receive().unwrap() {
                let h = *s.user_header();
                let t = decode_tiled_snapshot(&h, s.payload(), &shape).unwrap();
                if t.whole || self.held == Some(h.version.wrapping_sub(1)) {
                    let rect = terrain_mapping::CellRect::from(t.rect);
                    rect.scatter(t.mean, &mut self.mean, grid.cols);
                    rect.scatter(t.variances, &mut self.var, grid.cols);
                    self.held = Some(h.version);
                } else if self.held.is_none_or(|v| h.version > v) {
                    self.gaps += 1;
                    self.held = None;
                }
            }
        }
    }
    let dom = domain("k");
    let dir = std::env::temp_dir().join(format!("tipp-keyframe-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = common::tiled_wide(&dir, "");
    let config = Config::load(&path).unwrap();
    let grid = Grid::from_config(&config.grid);
    let n = grid.cells();
    let fusion = spawn("fusion", path.to_str().unwrap(), &dom, &[]);
    let bus = Bus::new(&dom, "test", Sizing::mission(&config)).unwrap();
    let wake = terrain_node::open_wake(&bus).unwrap();
    let batches =
        slice_publisher(&bus.measurements().unwrap(), "test", grid.cells(), true).unwrap();
    let acks = subscriber(&bus.acks().unwrap(), "test").unwrap();
    let status_pub = stream_publisher(&bus.status().unwrap(), "test").unwrap();
    let snapshots = subscriber(&bus.snapshots().unwrap(), "test").unwrap();
    let factory = bus.measurements().unwrap();
    wait_for("fusion to subscribe", 60.0, || subscribers(&factory) >= 1);
    let truth = GroundTruth::from_config(&config, 4).unwrap();
    let mut camera = Camera::new(
        SensorModel::from_config(&config.sensor),
        config.sensor.noise_model,
        4,
    );
    let mut map = terrain_mapping::field_map(&config, Par::Seq).unwrap();
    let mut fly = |frames: std::ops::Range<u64>, map: &mut terrain_mapping::FieldMap| {
        for frame in frames {
            let x = -6.0 + (frame % 7) as f64 * 2.0;
            let batch = camera.capture(&grid, &truth.values, x, -4.0 + (frame % 3) as f64, 4.0);
            map.fuse(&batch).unwrap();
            let wire: Vec<WireMeasurement> =
                batch.iter().map(terrain_processes::convert::wire).collect();
            send_batch(&batches, header(frame, wire.len()), &wire);
            wait_for("the ack", 60.0, || {
                acks.receive().unwrap().is_some_and(|a| a.frame == frame)
            });
        }
    };
    let fresh = || Copy {
        mean: vec![f64::NAN; n],
        var: vec![f64::NAN; n],
        held: None,
        gaps: 0,
    };
    // Kept up with: every version applied, each a part of the map, and the map is fusion's.
    let mut c = fresh();
    wait_for("the prior", 60.0, || {
        c.read(&snapshots, &grid);
        c.held == Some(0)
    });
    for frame in 0..5 {
        fly(frame..frame + 1, &mut map);
        wait_for("the snapshot", 60.0, || {
            c.read(&snapshots, &grid);
            c.held == Some(frame + 1)
        });
    }
    assert_eq!(c.gaps, 0);
    assert_eq!((map.mean(), &map.variances()), (&c.mean[..], &c.var));
    // Nothing read for more versions than the buffer holds: the oldest are gone, and one of
    // the newest is a key frame.
    let last = 7 + 2 * KEYFRAME_EVERY;
    fly(5..last, &mut map);
    std::thread::sleep(Duration::from_millis(100));
    c.read(&snapshots, &grid);
    assert!(c.gaps > 0, "no version was missed");
    assert_eq!(c.held, Some(last));
    assert_eq!((map.mean(), &map.variances()), (&c.mean[..], &c.var));
    // A reader that joins now gets the newest version, a part of the map; it asks.
    assert_ne!(last % KEYFRAME_EVERY, 0);
    let late = subscriber(&bus.snapshots().unwrap(), "late").unwrap();
    let mut l = fresh();
    std::thread::sleep(Duration::from_millis(100));
    l.read(&late, &grid);
    assert_eq!((l.held, l.gaps), (None, 1));
    status_pub
        .send_copy(StatusEvent {
            contract: CONTRACT_VERSION,
            kind: status::MAP_WANTED,
            ..Default::default()
        })
        .unwrap();
    terrain_node::wake_peers();
    wait_for("the whole map", 60.0, || {
        l.read(&late, &grid);
        l.held.is_some()
    });
    assert_eq!(l.held, Some(last));
    assert_eq!((map.mean(), &map.variances()), (&l.mean[..], &l.var));
    done(&status_pub);
    drop((
        snapshots, late, acks, batches, status_pub, factory, wake, bus,
    ));
    let (ok, err) = finish(fusion);
    assert!(ok, "{err}");
    assert!(terrain_node::bus::close_domain(&dom).is_empty());
    std::fs::remove_dir_all(&dir).unwrap();
}
