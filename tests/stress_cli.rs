//! `terrain-ipp stress` end to end: the real ingest, fusion and planner processes and probes
//! under a synthetic load in their own domain.

mod common;

fn stress(args: &[&str], out: &std::path::Path) -> std::process::Output {
    common::run_quick("stress", args, out)
}

#[test]
fn stress_reports_every_hop_and_the_processes() {
    let d = std::env::temp_dir().join(format!("terrain-stress-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    let o = stress(
        &[
            "--camera-hz",
            "5",
            "--batch-cells",
            "49",
            "--map-cells",
            "256",
            "--planners",
            "2",
            "--hold-ms",
            "100",
            "--duration-s",
            "3",
        ],
        &d,
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let csv = std::fs::read_to_string(d.join("stress.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let row: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert!(lines.next().is_none(), "one point, one row");
    let get = |name: &str| -> f64 {
        let i = header
            .iter()
            .position(|h| *h == name)
            .unwrap_or_else(|| panic!("{name}"));
        row[i].parse().unwrap_or(f64::NAN)
    };
    assert_eq!(get("map_cells"), 256.0);
    assert_eq!(
        get("batch_cells"),
        49.0,
        "the footprint is sized to the batch"
    );
    // 3 s at 5 Hz.
    assert!((14.0..=16.0).contains(&get("captures")), "{csv}");
    assert_eq!(get("fused"), get("captures"), "{csv}");
    assert!(row[header.iter().position(|h| *h == "fusion_keeps_up").unwrap()] == "true");
    for hop in [
        "capture_batch",
        "capture_fused",
        "capture_snapshot",
        "capture_plan",
        "snapshot_handover",
    ] {
        let (p50, p99, max) = (
            get(&format!("{hop}_p50_ms")),
            get(&format!("{hop}_p99_ms")),
            get(&format!("{hop}_max_ms")),
        );
        assert!(
            p50 > 0.0 && p50 <= p99 && p99 <= max,
            "{hop}: {p50} {p99} {max}"
        );
        assert!(get(&format!("{hop}_count")) >= 1.0, "{hop}");
    }
    // Each hop ends later than the one before it, at the median; a hand-over is part of the way
    // from capture to snapshot.
    assert!(get("capture_batch_p50_ms") <= get("capture_fused_p50_ms"));
    assert!(get("snapshot_handover_p50_ms") <= get("capture_snapshot_p50_ms"));
    for role in ["fusion", "ingest", "planner", "probes"] {
        assert!(get(&format!("{role}_cpu_s")) >= 0.0, "{role}");
        assert!(get(&format!("{role}_peak_rss_mb")) > 1.0, "{role}");
    }
    assert!(d.join("latency-5hz-49cells-256n.png").exists());
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn stress_refuses_impossible_settings() {
    let d = std::env::temp_dir().join(format!("terrain-stress-bad-{}", std::process::id()));
    for (args, want) in [
        (&["--planners", "9"][..], "--planners = 9"),
        (&["--camera-hz", "0"][..], "--camera-hz = 0"),
        (&["--batch-cells", "0"][..], "--batch-cells = 0"),
        (&["--duration-s", "-1"][..], "--duration-s = -1"),
    ] {
        let o = stress(args, &d);
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(want), "{want}: {err}");
    }
    let _ = std::fs::remove_dir_all(&d);
}
