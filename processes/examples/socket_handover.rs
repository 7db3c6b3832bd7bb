//! What the zero-copy snapshot saves: a map snapshot (mean and covariance) handed to another
//! process as a bincode copy through a Unix socket, timed from "the publisher has the map" to
//! "the reader holds it decoded". Next to it, the copy fusion makes either way when it writes
//! the map into its iceoryx2 loan. The zero-copy hand-over after that write is measured by
//! `terrain-ipp stress --hold-ms 0` (`snapshot_handover`).
//!
//! Run: `cargo run --release -p terrain-processes --example socket_handover -- [--cells 1600]
//! [--rounds 100]`. The reader is this program again, in its own process.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::time::Instant;
use terrain_node::monotonic_ns;

#[derive(serde::Serialize, serde::Deserialize)]
struct Snapshot {
    version: u64,
    rows: u64,
    cols: u64,
    mean: Vec<f64>,
    cov: Vec<f64>,
}

fn reader(path: &str) -> anyhow::Result<()> {
    let mut s = UnixStream::connect(path)?;
    let mut len = [0u8; 8];
    let mut buf = Vec::new();
    let mut checksum = 0.0;
    loop {
        if s.read_exact(&mut len).is_err() {
            // The writer is done.
            break;
        }
        buf.resize(u64::from_le_bytes(len) as usize, 0);
        s.read_exact(&mut buf)?;
        let (snap, _): (Snapshot, usize) =
            bincode::serde::decode_from_slice(&buf, bincode::config::standard())?;
        let seen = monotonic_ns();
        checksum += snap.cov[snap.cov.len() / 2] + snap.version as f64;
        s.write_all(&seen.to_le_bytes())?;
    }
    std::hint::black_box(checksum);
    Ok(())
}

fn quantiles(label: &str, mut us: Vec<f64>) {
    us.sort_by(f64::total_cmp);
    let q = |p: f64| us[((us.len() - 1) as f64 * p).round() as usize];
    println!(
        "{label}: p50 {:.1} us, p99 {:.1} us, max {:.1} us ({} rounds)",
        q(0.5),
        q(0.99),
        us[us.len() - 1],
        us.len()
    );
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let flag = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    if let Some(path) = flag("--reader") {
        return reader(&path);
    }
    let cells: usize = flag("--cells").map_or(Ok(1600), |v| v.parse())?;
    let rounds: usize = flag("--rounds").map_or(Ok(100), |v| v.parse())?;
    let side = (cells as f64).sqrt().round() as u64;
    let n = (side * side) as usize;
    let dir = std::env::temp_dir().join(format!("terrain-socket-handover-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("socket");
    let listener = UnixListener::bind(&path)?;
    let mut child = std::process::Command::new(std::env::current_exe()?)
        .args(["--reader", &path.to_string_lossy()])
        .spawn()?;
    let (mut s, _) = listener.accept()?;

    let mut snap = Snapshot {
        version: 0,
        rows: side,
        cols: side,
        mean: (0..n).map(|i| i as f64 * 1e-3).collect(),
        cov: (0..n * n).map(|i| (i % 977) as f64 * 1e-4).collect(),
    };
    // The loan write: fusion copies mean and covariance into shared memory before sending.
    let mut loan = vec![0.0f64; n + n * n];
    let mut socket_us = Vec::with_capacity(rounds);
    let mut write_us = Vec::with_capacity(rounds);
    for round in 0..rounds + 3 {
        snap.version = round as u64;
        let t = Instant::now();
        loan[..n].copy_from_slice(&snap.mean);
        loan[n..].copy_from_slice(&snap.cov);
        std::hint::black_box(&loan);
        let write = t.elapsed().as_secs_f64() * 1e6;

        let t0 = monotonic_ns();
        let bytes = bincode::serde::encode_to_vec(&snap, bincode::config::standard())?;
        s.write_all(&(bytes.len() as u64).to_le_bytes())?;
        s.write_all(&bytes)?;
        let mut seen = [0u8; 8];
        s.read_exact(&mut seen)?;
        let t1 = u64::from_le_bytes(seen);
        // The first rounds warm the page cache and the allocator.
        if round >= 3 {
            socket_us.push(t1.saturating_sub(t0) as f64 / 1e3);
            write_us.push(write);
        }
    }
    drop(s);
    child.wait()?;
    let _ = std::fs::remove_dir_all(&dir);
    let mb = (n + n * n) as f64 * 8.0 / 1e6;
    println!("snapshot of n = {n} cells: {mb:.1} MB");
    quantiles(
        "bincode through a Unix socket, publish to decoded",
        socket_us,
    );
    quantiles(
        "copy of the map into a loan (the zero-copy path's one write)",
        write_us,
    );
    Ok(())
}
