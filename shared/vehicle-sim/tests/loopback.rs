//! The simulator against a real companion-side link on loopback UDP: the library's `run_until`
//! in a thread, a `terrain_link::Link` on `udpin:` as the ground side.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use terrain_link::dialect::{MavCmd, MavResult};
use terrain_link::{Autopilot, Link, LinkUrl, Message, position_target};
use terrain_vehicle_sim::{SimSummary, VehicleSimArgs, run_until};

const SYS: u8 = 1;

fn unix_ns() -> u128 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_nanos()
}

struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        let d = std::env::temp_dir().join(format!("vsim-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        TempDir(d)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The simulator in a thread, stopped by the test (or by --exit-after as a safety net).
struct Sim {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<anyhow::Result<SimSummary>>>,
}

impl Sim {
    fn start(port: u16, extra: &[&str]) -> Sim {
        let url = format!("udpout:127.0.0.1:{port}");
        let mut argv = vec!["--connect", &url, "--exit-after", "30"];
        argv.extend_from_slice(extra);
        let args = VehicleSimArgs::parse_from(argv).expect("valid arguments");
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let thread = std::thread::spawn(move || run_until(&args, &flag));
        Sim {
            stop,
            thread: Some(thread),
        }
    }

    fn finish(mut self) -> SimSummary {
        self.stop.store(true, Ordering::Relaxed);
        let t = self.thread.take().unwrap();
        t.join()
            .expect("the simulator panicked")
            .expect("the simulator failed")
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// What the ground side heard, stamped with its own unix clock.
#[derive(Default)]
struct Heard {
    /// (unix_ns, custom_mode) of the autopilot's heartbeats.
    modes: Vec<(u128, u32)>,
    /// (time_boot_ms, north, east, down) of LOCAL_POSITION_NED.
    positions: Vec<(u32, f32, f32, f32)>,
    acks: Vec<(MavCmd, MavResult)>,
    /// Arrival times of every frame from the simulator's system.
    arrivals: Vec<u128>,
    other_system_heartbeats: usize,
    /// Heartbeats by component id of the vehicle's own system, other than the autopilot.
    component_heartbeats: Vec<u8>,
    non_finite_positions: usize,
}

struct Ground {
    link: Link,
    heard: Heard,
    first_sent: Option<u128>,
    last_sent: Option<u128>,
}

impl Ground {
    /// A ground side on a port of the system's choice.
    fn open() -> (Ground, u16) {
        let url: LinkUrl = "udpin:127.0.0.1:0".parse().unwrap();
        let link = Link::open(&url, SYS, 191).unwrap();
        let port = link.local_addr().expect("a bound UDP socket").port();
        let ground = Ground {
            link,
            heard: Heard::default(),
            first_sent: None,
            last_sent: None,
        };
        (ground, port)
    }

    fn take(&mut self, r: terrain_link::Received) {
        let (sys, comp) = (r.header.system_id, r.header.component_id);
        if sys == u32::from(SYS) {
            self.heard.arrivals.push(unix_ns());
        }
        match r.message {
            Message::HEARTBEAT(_) if sys != u32::from(SYS) => {
                self.heard.other_system_heartbeats += 1;
            }
            Message::HEARTBEAT(h) if comp == 1 => self.heard.modes.push((unix_ns(), h.custom_mode)),
            Message::HEARTBEAT(_) => self.heard.component_heartbeats.push(comp),
            Message::LOCAL_POSITION_NED(p) => {
                if [p.x, p.y, p.z].iter().all(|v| v.is_finite()) {
                    self.heard.positions.push((p.time_boot_ms, p.x, p.y, p.z));
                } else {
                    self.heard.non_finite_positions += 1;
                }
            }
            Message::COMMAND_ACK(a) => self.heard.acks.push((a.command, a.result)),
            _ => {}
        }
    }

    /// Listens for `for_s` seconds, sending the setpoint `sp` (NED) at 20 Hz when given.
    fn pump(&mut self, for_s: f64, sp: Option<[f32; 3]>) {
        let end = Instant::now() + Duration::from_secs_f64(for_s);
        let mut next_sp = Instant::now();
        while Instant::now() < end {
            if let Some(p) = sp
                && Instant::now() >= next_sp
            {
                self.send(&position_target(SYS, 1, 0, p, [0.0; 3], [0.0; 3]));
                let now = unix_ns();
                self.first_sent.get_or_insert(now);
                self.last_sent = Some(now);
                next_sp += Duration::from_millis(50);
            }
            if let Some(r) = self.link.recv(Duration::from_millis(5)).unwrap() {
                self.take(r);
            }
        }
    }

    fn send(&mut self, m: &Message) {
        self.link.send(m).unwrap();
    }

    /// Waits for the first heartbeat (the simulator is up, and udpin knows where it is).
    fn wait_for_vehicle(&mut self) {
        let end = Instant::now() + Duration::from_secs(10);
        while self.heard.modes.is_empty() {
            assert!(Instant::now() < end, "no heartbeat from the simulator");
            if let Some(r) = self.link.recv(Duration::from_millis(20)).unwrap() {
                self.take(r);
            }
        }
    }

    fn last_mode(&self) -> u32 {
        self.heard.modes.last().unwrap().1
    }
}

/// A flight: the ground side on udpin:, the simulator sending to it with a truth log, up and
/// heard from.
struct Flight {
    _dir: TempDir,
    log: PathBuf,
    ground: Ground,
    sim: Sim,
}

fn fly(name: &str, extra: &[&str]) -> Flight {
    let dir = TempDir::new(name);
    let log = dir.0.join("truth.csv");
    let (mut ground, port) = Ground::open();
    let mut argv = vec!["--log", log.to_str().unwrap()];
    argv.extend_from_slice(extra);
    let sim = Sim::start(port, &argv);
    ground.wait_for_vehicle();
    Flight {
        _dir: dir,
        log,
        ground,
        sim,
    }
}

/// A parsed truth-log row.
struct Row {
    unix_ns: u128,
    time_boot_ms: u32,
    pos: [f64; 3],
    mode: String,
    armed: bool,
    setpoints: u64,
}

fn read_log(path: &std::path::Path) -> Vec<Row> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("unix_ns,time_boot_ms,x_m,y_m,altitude_m,vx_mps,vy_mps,vz_mps,mode,armed,setpoints")
    );
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 11, "{l}");
            Row {
                unix_ns: f[0].parse().unwrap(),
                time_boot_ms: f[1].parse().unwrap(),
                pos: [f[2], f[3], f[4]].map(|v| v.parse().unwrap()),
                mode: f[8].to_string(),
                armed: f[9] == "1",
                setpoints: f[10].parse().unwrap(),
            }
        })
        .collect()
}

/// The modes of the log in order, repeats collapsed.
fn mode_sequence(rows: &[Row]) -> Vec<&str> {
    let mut seq: Vec<&str> = Vec::new();
    for r in rows {
        if seq.last() != Some(&r.mode.as_str()) {
            seq.push(&r.mode);
        }
    }
    seq
}

fn first_row<'a>(rows: &'a [Row], mode: &str, after_ns: u128) -> &'a Row {
    rows.iter()
        .find(|r| r.mode == mode && r.unix_ns >= after_ns)
        .unwrap_or_else(|| panic!("no {mode} row"))
}

#[test]
fn px4_engages_over_a_stream_flies_to_it_and_holds_when_it_stops() {
    let mut f = fly("px4", &["--pilot-engage-after", "0.5"]);
    let hold = Autopilot::Px4.hold_mode();
    assert_eq!(f.ground.last_mode(), hold);
    // Start (0, 0, 5) in the map is NED (0, 0, -5); fly 3 m north.
    f.ground.pump(2.5, Some([3.0, 0.0, -5.0]));
    let stream_start = f.ground.first_sent.unwrap();
    let stream_end = f.ground.last_sent.unwrap();
    f.ground.pump(1.5, None);
    let summary = f.sim.finish();

    assert!(
        f.ground
            .heard
            .modes
            .iter()
            .any(|&(_, m)| m == Autopilot::Px4.commanded_mode()),
        "no OFFBOARD heartbeat"
    );
    assert_eq!(
        f.ground.last_mode(),
        hold,
        "still commanded without a stream"
    );
    let rows = read_log(&f.log);
    assert_eq!(
        mode_sequence(&rows),
        ["AUTO.LOITER", "OFFBOARD", "AUTO.LOITER"]
    );
    // Engaged no earlier than --pilot-engage-after past the first setpoint, left no earlier
    // than 0.5 s past the last (the clocks are one machine's; 20 ms for the step).
    let engaged = first_row(&rows, "OFFBOARD", 0);
    assert!(engaged.unix_ns + 20_000_000 >= stream_start + 500_000_000);
    let fell = first_row(&rows, "AUTO.LOITER", engaged.unix_ns);
    assert!(fell.unix_ns + 20_000_000 >= stream_end + 500_000_000);
    // It flew toward the setpoint while commanded, then held (no further motion north).
    assert!(fell.pos[1] > 2.0, "reached only y = {}", fell.pos[1]);
    let last = rows.last().unwrap();
    assert!((last.pos[1] - fell.pos[1]).abs() < 0.6);
    assert!((last.pos[2] - 5.0).abs() < 0.05 && last.armed);
    // The count of setpoints grows while they stream and stands still once they stop.
    assert_eq!(last.setpoints, summary.setpoints);
    assert!(
        rows.iter()
            .any(|r| r.setpoints > 0 && r.setpoints < last.setpoints)
    );
    assert!(
        rows.iter()
            .filter(|r| r.unix_ns > stream_end + 20_000_000)
            .all(|r| r.setpoints == last.setpoints)
    );
    // One row per 10 ms step, in order; the reports agree with the truth.
    assert!(rows.len() >= 300, "{} rows", rows.len());
    assert!(
        rows.windows(2)
            .all(|w| w[1].time_boot_ms == w[0].time_boot_ms + 10)
    );
    assert!(!f.ground.heard.positions.is_empty());
    for &(ms, n, e, d) in &f.ground.heard.positions {
        let r = rows
            .iter()
            .min_by_key(|r| r.time_boot_ms.abs_diff(ms))
            .unwrap();
        let err = ((r.pos[1] - f64::from(n)).powi(2)
            + (r.pos[0] - f64::from(e)).powi(2)
            + (r.pos[2] + f64::from(d)).powi(2))
        .sqrt();
        assert!(err < 0.1, "report at {ms} ms is {err} m off the truth");
    }
    assert_eq!(summary.truth_rows as usize, rows.len());
    assert!(summary.setpoints > 30 && summary.bad_setpoints == 0);
    assert!(
        f.ground.heard.component_heartbeats.contains(&154),
        "no gimbal heartbeat"
    );
}

#[test]
fn ardupilot_enters_guided_by_command_and_holds_the_last_setpoint() {
    let mut f = fly(
        "apm",
        &[
            "--autopilot",
            "ardupilot",
            "--pilot-engage",
            "never",
            "--start",
            "10,-5,8",
        ],
    );
    let ap = Autopilot::ArduPilot;
    assert_eq!(f.ground.last_mode(), ap.hold_mode());
    // Setpoints alone never engage without the pilot.
    f.ground.pump(0.5, Some([-5.0, 10.0, -8.0]));
    f.ground
        .send(&ap.set_mode_command(SYS, 1, ap.commanded_mode()));
    f.ground.send(&terrain_link::command_long(
        SYS,
        1,
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    ));
    f.ground.send(&terrain_link::command_long(
        SYS,
        1,
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    ));
    f.ground.send(&terrain_link::command_long(
        SYS,
        1,
        MavCmd::MAV_CMD_DO_FLIGHTTERMINATION,
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    ));
    // North 2 m and east 3 m of the start: map (13, -3, 8).
    f.ground.pump(1.0, Some([-3.0, 13.0, -8.0]));
    f.ground.pump(2.0, None);
    let summary = f.sim.finish();

    assert_eq!(
        f.ground.heard.acks,
        [
            (MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED),
            (
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                MavResult::MAV_RESULT_ACCEPTED
            ),
            (
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                MavResult::MAV_RESULT_DENIED
            ),
            (
                MavCmd::MAV_CMD_DO_FLIGHTTERMINATION,
                MavResult::MAV_RESULT_UNSUPPORTED
            ),
        ]
    );
    assert_eq!(f.ground.last_mode(), ap.commanded_mode(), "GUIDED was left");
    let rows = read_log(&f.log);
    assert_eq!(mode_sequence(&rows), ["LOITER", "GUIDED"]);
    let last = rows.last().unwrap();
    let off = ((last.pos[0] - 13.0).powi(2) + (last.pos[1] + 3.0).powi(2)).sqrt();
    assert!(
        off < 0.3,
        "holding {:?}, {off} m from the last setpoint",
        last.pos
    );
    assert!((last.pos[2] - 8.0).abs() < 0.05);
    assert_eq!(summary.commands, 4);
    assert_eq!(summary.final_mode, "GUIDED");
}

#[test]
fn mode_away_event_holds_despite_setpoints_then_returns() {
    let mut f = fly(
        "away",
        &["--pilot-engage-after", "0.2", "--event", "0.5:mode-away:1"],
    );
    f.ground.pump(3.0, Some([0.0, 0.0, -6.0]));
    let summary = f.sim.finish();
    let rows = read_log(&f.log);
    assert_eq!(
        mode_sequence(&rows),
        ["AUTO.LOITER", "OFFBOARD", "AUTO.LOITER", "OFFBOARD"]
    );
    // The away spell lasts its 1 s of simulated time and starts 0.5 s after engagement.
    let engaged = first_row(&rows, "OFFBOARD", 0);
    let away = first_row(&rows, "AUTO.LOITER", engaged.unix_ns);
    let back = first_row(&rows, "OFFBOARD", away.unix_ns);
    assert!(away.time_boot_ms >= engaged.time_boot_ms + 490);
    assert!(back.time_boot_ms >= away.time_boot_ms + 990);
    assert_eq!(summary.mode_changes, 3);
}

#[test]
fn drop_event_silences_the_link_both_ways() {
    let mut f = fly(
        "drop",
        &["--pilot-engage-after", "0.2", "--event", "0.3:drop:1.5"],
    );
    f.ground.pump(3.5, Some([0.0, 0.0, -5.0]));
    let summary = f.sim.finish();
    let gap_ns = f
        .ground
        .heard
        .arrivals
        .windows(2)
        .map(|w| w[1] - w[0])
        .max()
        .unwrap();
    assert!(gap_ns >= 1_300_000_000, "longest silence {gap_ns} ns");
    // (A gap lies between two arrivals: frames came again after the silence.)
    // The setpoints were dropped too, so PX4 fell to its hold and stays there.
    assert!(summary.incoming.dropped > 10 && summary.outgoing.dropped > 10);
    assert_eq!(summary.final_mode, "AUTO.LOITER");
    assert_eq!(f.ground.last_mode(), Autopilot::Px4.hold_mode());
    let rows = read_log(&f.log);
    assert_eq!(
        mode_sequence(&rows),
        ["AUTO.LOITER", "OFFBOARD", "AUTO.LOITER"]
    );
}

#[test]
fn garbage_both_ways_is_counted_and_nothing_breaks() {
    let mut f = fly(
        "garbage",
        &["--pilot-engage-after", "0.1", "--event", "0.2:garbage"],
    );
    // The ground side's own garbage: bytes, a NaN setpoint, one for another system.
    f.ground
        .link
        .send_raw(&[0xFD, 0x09, 0x00, 0x55, 0xAA, 1, 2, 3])
        .unwrap();
    f.ground.send(&position_target(
        SYS,
        1,
        0,
        [f32::NAN, 0.0, -5.0],
        [0.0; 3],
        [0.0; 3],
    ));
    f.ground.send(&position_target(
        SYS + 1,
        1,
        0,
        [1.0, 0.0, -5.0],
        [0.0; 3],
        [0.0; 3],
    ));
    f.ground.pump(2.5, Some([1.0, 1.0, -5.0]));
    let summary = f.sim.finish();
    let c = f.ground.link.counters();
    assert!(c.garbage_bytes > 0, "{c:?}");
    assert!(c.crc_errors >= 1 && c.unknown_messages >= 1, "{c:?}");
    assert!(f.ground.heard.other_system_heartbeats >= 1);
    assert!(f.ground.heard.component_heartbeats.contains(&100));
    assert!(f.ground.heard.non_finite_positions >= 1);
    // The decoys did not look like the autopilot leaving OFFBOARD.
    assert!(
        f.ground
            .heard
            .modes
            .iter()
            .all(|&(_, m)| m == Autopilot::Px4.commanded_mode() || m == Autopilot::Px4.hold_mode())
    );
    // The simulator counted the ground's garbage and kept flying the stream.
    assert!(summary.link.garbage_bytes > 0 || summary.link.crc_errors > 0);
    assert_eq!(summary.bad_setpoints, 1);
    assert_eq!(summary.other_target, 1);
    assert!(summary.setpoints > 10);
    assert_eq!(summary.final_mode, "OFFBOARD");
    assert_eq!(
        mode_sequence(&read_log(&f.log)),
        ["AUTO.LOITER", "OFFBOARD"]
    );
}

#[test]
fn packet_loss_thins_both_directions_but_the_stream_still_engages() {
    let mut f = fly("packet", &["--pilot-engage-after", "0.2", "--loss", "0.3"]);
    f.ground.pump(2.0, Some([2.0, 0.0, -5.0]));
    let summary = f.sim.finish();
    assert!(
        summary.outgoing.lost > 0 && summary.incoming.lost > 0,
        "{summary:?}"
    );
    assert!(summary.outgoing.delivered > summary.outgoing.lost);
    assert!(f.ground.heard.positions.len() > 20);
    assert!(summary.engaged_at_s.is_some());
    assert_eq!(summary.final_mode, "OFFBOARD");
}

#[test]
fn latency_delays_both_directions() {
    let mut f = fly(
        "latency",
        &["--latency-ms", "150", "--pilot-engage", "never"],
    );
    let ap = Autopilot::Px4;
    let sent = unix_ns();
    f.ground.send(&ap.set_mode_command(SYS, 1, ap.hold_mode()));
    while f.ground.heard.acks.is_empty() {
        assert!(unix_ns() < sent + 5_000_000_000, "no COMMAND_ACK");
        f.ground.pump(0.01, None);
    }
    let answered = unix_ns();
    let summary = f.sim.finish();
    assert_eq!(
        f.ground.heard.acks,
        [(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED)]
    );
    // The command waited 150 ms on its way in and the answer 150 ms on its way out.
    assert!(
        answered >= sent + 300_000_000,
        "answered after {} ns",
        answered - sent
    );
    assert_eq!(summary.outgoing.lost + summary.incoming.lost, 0);
}

/// A rest-to-rest quintic from NED (0, 0, -5) to (12, -4, -7) in 4 s: position, velocity and
/// acceleration at `t` seconds (peak speed about 4.7 m/s, acceleration about 2.4 m/s^2).
fn quintic(t: f64) -> [[f64; 3]; 3] {
    let (d, tf) = ([12.0, -4.0, -2.0], 4.0);
    let s = (t / tf).clamp(0.0, 1.0);
    let p = 10.0 * s.powi(3) - 15.0 * s.powi(4) + 6.0 * s.powi(5);
    let v = (30.0 * s.powi(2) - 60.0 * s.powi(3) + 30.0 * s.powi(4)) / tf;
    let a = (60.0 * s - 180.0 * s.powi(2) + 120.0 * s.powi(3)) / (tf * tf);
    [
        [d[0] * p, d[1] * p, -5.0 + d[2] * p],
        d.map(|x| x * v),
        d.map(|x| x * a),
    ]
}

#[test]
fn a_streamed_polynomial_is_tracked_to_centimetres() {
    let mut f = fly("track", &["--pilot-engage-after", "0"]);
    let start = Instant::now();
    let start_ns = unix_ns();
    let mut next = Instant::now();
    while start.elapsed() < Duration::from_secs(5) {
        if Instant::now() >= next {
            let [p, v, a] = quintic(start.elapsed().as_secs_f64()).map(|x| x.map(|c| c as f32));
            f.ground.send(&position_target(SYS, 1, 0, p, v, a));
            next += Duration::from_millis(50);
        }
        f.ground.pump(0.005, None);
    }
    f.sim.finish();
    let rows = read_log(&f.log);
    let flown: Vec<&Row> = rows.iter().filter(|r| r.unix_ns >= start_ns).collect();
    assert!(flown.len() > 300);
    assert!(
        flown
            .iter()
            .all(|r| r.mode == "OFFBOARD" || r.unix_ns < start_ns + 100_000_000)
    );
    let worst = flown
        .iter()
        .map(|r| {
            let [p, _, _] = quintic((r.unix_ns - start_ns) as f64 * 1e-9);
            // Truth rows are map (East, North, Up); the path is NED.
            ((r.pos[0] - p[1]).powi(2) + (r.pos[1] - p[0]).powi(2) + (r.pos[2] + p[2]).powi(2))
                .sqrt()
        })
        .fold(0.0, f64::max);
    assert!(worst < 0.1, "worst tracking error {worst} m");
}
