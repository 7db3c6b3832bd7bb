//! `run` (the command) ends cleanly on SIGTERM and SIGINT. Its own test binary: the signals go
//! to the whole process.

use std::time::{Duration, Instant};
use terrain_link::{Link, LinkUrl};
use terrain_vehicle_sim::{VehicleSimArgs, run};

fn stops_on(signal: i32) {
    let url: LinkUrl = "udpin:127.0.0.1:0".parse().unwrap();
    let mut ground = Link::open(&url, 1, 191).unwrap();
    let port = ground.local_addr().unwrap().port();
    let connect = format!("udpout:127.0.0.1:{port}");
    let args =
        VehicleSimArgs::parse_from(["--connect", connect.as_str(), "--exit-after", "600"]).unwrap();
    let started = Instant::now();
    let (done, finished) = std::sync::mpsc::channel();
    std::thread::spawn(move || done.send(run(&args).map_err(|e| e.to_string())));
    // A frame from the simulator means its handlers are in place.
    while ground.recv(Duration::from_millis(20)).unwrap().is_none() {
        assert!(started.elapsed() < Duration::from_secs(10), "no frame");
    }
    signal_hook::low_level::raise(signal).unwrap();
    // A watchdog, not a speed test: without the signal it would run for 600 s.
    let result = finished
        .recv_timeout(Duration::from_secs(120))
        .expect("the simulator did not stop on the signal");
    assert_eq!(result, Ok(()));
}

#[test]
fn sigterm_then_sigint_end_the_run_with_ok() {
    stops_on(signal_hook::consts::SIGTERM);
    stops_on(signal_hook::consts::SIGINT);
}
