use super::*;

fn grid() -> MapShape {
    MapShape { rows: 4, cols: 5 }
}

fn header(count: u64) -> BatchHeader {
    BatchHeader {
        contract: CONTRACT_VERSION,
        frame: 3,
        t_s: 1.0,
        pose: [0.0, 0.0, 5.0],
        count,
        ..Default::default()
    }
}

fn good() -> WireMeasurement {
    WireMeasurement {
        row: 1,
        col: 2,
        rows: 2,
        cols: 2,
        value: 0.4,
        variance: 0.01,
    }
}

#[test]
fn a_good_batch_decodes() {
    let two = [good(), good()];
    let b = decode_batch(&header(2), &two, &grid()).unwrap();
    assert_eq!(b.len(), 2);
    assert_eq!(b[0].rows, 2);
}

#[test]
fn bad_batches_name_the_field_and_value() {
    let g = grid();
    let cases: Vec<(BatchHeader, WireMeasurement, &str)> = vec![
        (
            header(1),
            WireMeasurement {
                value: f64::NAN,
                ..good()
            },
            "measurement[0].value = NaN",
        ),
        (
            header(1),
            WireMeasurement {
                variance: -1.0,
                ..good()
            },
            "measurement[0].variance = -1",
        ),
        (
            header(1),
            WireMeasurement {
                variance: 0.0,
                ..good()
            },
            "measurement[0].variance = 0",
        ),
        (
            header(1),
            WireMeasurement { row: 3, ..good() },
            "measurement[0].block",
        ),
        (
            BatchHeader {
                contract: 99,
                ..header(1)
            },
            good(),
            "contract version 99",
        ),
        (header(5), good(), "count = 5"),
        (
            BatchHeader {
                pose: [0.0, f64::INFINITY, 1.0],
                ..header(1)
            },
            good(),
            "pose[1] = inf",
        ),
    ];
    for (h, m, want) in cases {
        let e = decode_batch(&h, &[m], &g).unwrap_err().to_string();
        assert!(e.contains(want), "{e} lacks {want}");
    }
}

#[test]
fn oversized_batches_are_refused() {
    let g = grid();
    let many = vec![good(); g.cells() + 1];
    let e = decode_batch(&header(many.len() as u64), &many, &g)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("count = 21: more measurements than the map has cells"),
        "{e}"
    );
    assert!(decode_batch(&header(20), &many[..20], &g).is_ok());
}

#[test]
fn frame_reports_carry_their_measurements_and_are_checked() {
    let g = grid();
    let n = g.cells();
    let one = [good()];
    let m = decode_batch(&header(1), &one, &g).unwrap();
    let mut payload = vec![0.5; 2 * n];
    payload.extend(measurement_f64s(&m[0]));
    let h = FrameHeader {
        contract: CONTRACT_VERSION,
        cells: n as u64,
        measurements: 1,
        frames_fused: 1,
        rows: g.rows as u64,
        cols: g.cols as u64,
        ..Default::default()
    };
    let parts = decode_frame(&h, &payload, &g).unwrap();
    assert_eq!(parts.measurements, m);
    assert_eq!(measurement_from_f64s(&measurement_f64s(&m[0])), m[0]);
    assert_eq!(parts.mean.len(), n);
    assert_eq!(parts.rect, [0, 0, g.rows, g.cols]);
    let mut frac = payload.clone();
    frac[2 * n] = 1.5;
    let e = decode_frame(&h, &frac, &g).unwrap_err().to_string();
    assert!(e.contains("measurement[0].row = 1.5"), "{e}");
    let mut var = payload.clone();
    var[2 * n + 5] = 0.0;
    let e = decode_frame(&h, &var, &g).unwrap_err().to_string();
    assert!(e.contains("measurement[0].variance = 0"), "{e}");
    let long = FrameHeader {
        measurements: u64::MAX,
        ..h
    };
    assert!(decode_frame(&long, &payload, &g).is_err());
    let uncounted = FrameHeader {
        frames_fused: 0,
        ..h
    };
    let e = decode_frame(&uncounted, &payload, &g)
        .unwrap_err()
        .to_string();
    assert!(e.contains("frames_fused = 0"), "{e}");

    // A tiled map's report: the 2 x 3 cells the frame changed.
    let part = FrameHeader {
        row: 1,
        col: 2,
        rows: 2,
        cols: 3,
        ..h
    };
    let mut small = vec![0.25; 12];
    small.extend(measurement_f64s(&m[0]));
    let parts = decode_frame(&part, &small, &g).unwrap();
    assert_eq!(parts.rect, [1, 2, 2, 3]);
    assert_eq!((parts.mean.len(), parts.variances.len()), (6, 6));
    // The whole map's values with a smaller rectangle: the sizes disagree.
    let e = decode_frame(&part, &payload, &g).unwrap_err().to_string();
    assert!(e.contains("the rectangle 6"), "{e}");
    // Nothing changed (an empty batch): no map values.
    let none = FrameHeader {
        rows: 0,
        cols: 0,
        measurements: 0,
        ..h
    };
    assert_eq!(decode_frame(&none, &[], &g).unwrap().rect, [0; 4]);
    for (row, col, rows, cols) in [
        (0, 0, g.rows as u64 + 1, 1),
        (g.rows as u64, 0, 1, 1),
        (0, 1, 0, 2),
        (0, u64::MAX, 1, 1),
    ] {
        let off = FrameHeader {
            row,
            col,
            rows,
            cols,
            ..h
        };
        let e = decode_frame(&off, &payload, &g).unwrap_err().to_string();
        assert!(e.contains("row, col, rows, cols"), "{e}");
    }
}

#[test]
fn snapshots_of_the_wrong_size_are_refused() {
    let g = grid();
    let n = g.cells();
    let h = SnapshotHeader {
        contract: CONTRACT_VERSION,
        layout: snapshot_layout::DENSE,
        version: 1,
        frames_fused: 0,
        t_s: 0.0,
        rows: 4,
        cols: 5,
        resolution_m: 1.0,
        origin_m: [0.0, 0.0],
        rejected_batches: 0,
        prior_build_s: 0.0,
        ..Default::default()
    };
    let ok = vec![0.0; n + n * n];
    let (mean, cov) = decode_snapshot(&h, &ok, &g).unwrap();
    assert_eq!((mean.len(), cov.len()), (n, n * n));
    assert!(decode_snapshot(&h, &ok[1..], &g).is_err());
    let wrong = SnapshotHeader { rows: 5, ..h };
    let e = decode_snapshot(&wrong, &ok, &g).unwrap_err().to_string();
    assert!(e.contains("rows = 5, cols = 5"), "{e}");
}

#[test]
fn a_snapshot_of_the_other_layout_is_refused_by_name() {
    let g = grid();
    let n = g.cells();
    let h = SnapshotHeader {
        contract: CONTRACT_VERSION,
        layout: snapshot_layout::TILED,
        rows: 4,
        cols: 5,
        rect_rows: 4,
        rect_cols: 5,
        ..Default::default()
    };
    let mut tiled = vec![0.5; 2 * n];
    let key = decode_tiled_snapshot(&h, &tiled, &g).unwrap();
    assert_eq!((key.mean.len(), key.variances.len()), (n, n));
    assert!(key.whole);
    // The dense decoder refuses it whatever its length: the layout says what it is.
    let e = decode_snapshot(&h, &vec![0.0; n + n * n], &g)
        .unwrap_err()
        .to_string();
    assert!(e.contains("layout = 1 (tiled)"), "{e}");
    let dense = SnapshotHeader {
        layout: snapshot_layout::DENSE,
        ..h
    };
    let e = decode_tiled_snapshot(&dense, &tiled, &g)
        .unwrap_err()
        .to_string();
    assert!(e.contains("layout = 0 (dense)"), "{e}");
    assert!(decode_tiled_snapshot(&h, &tiled[1..], &g).is_err());
    tiled[n + 7] = 0.0;
    let e = decode_tiled_snapshot(&h, &tiled, &g)
        .unwrap_err()
        .to_string();
    assert!(e.contains("variance 7 of the rectangle = 0"), "{e}");

    // What changed since the previous version: 2 x 2 cells at (1, 3), or nothing.
    let part = SnapshotHeader {
        row: 1,
        col: 3,
        rect_rows: 2,
        rect_cols: 2,
        ..h
    };
    let d = decode_tiled_snapshot(&part, &[0.25; 8], &g).unwrap();
    assert_eq!((d.rect, d.whole, d.mean.len()), ([1, 3, 2, 2], false, 4));
    let e = decode_tiled_snapshot(&part, &tiled, &g)
        .unwrap_err()
        .to_string();
    assert!(e.contains("holds 40 values"), "{e}");
    let none = SnapshotHeader {
        rect_rows: 0,
        rect_cols: 0,
        ..h
    };
    assert_eq!(decode_tiled_snapshot(&none, &[], &g).unwrap().rect, [0; 4]);
    let off = SnapshotHeader {
        col: 4,
        rect_cols: 2,
        ..part
    };
    let e = decode_tiled_snapshot(&off, &[0.25; 8], &g)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("row, col, rows, cols = 1, 4, 2, 2 (map 4 x 5)"),
        "{e}"
    );
}

#[test]
fn windows_must_lie_on_the_map_and_be_the_one_asked_for() {
    let g = grid();
    let request = WindowRequest {
        contract: CONTRACT_VERSION,
        plan: 3,
        row: 1,
        col: 2,
        rows: 3,
        cols: 2,
        ..Default::default()
    };
    check_window_request(&request, &g, 6).unwrap();
    let e = check_window_request(&request, &g, 5)
        .unwrap_err()
        .to_string();
    assert!(e.contains("rows x cols = 3 x 2: more cells than"), "{e}");
    for (bad, field) in [
        (WindowRequest { rows: 4, ..request }, "rows 1+4 cols 2+2"),
        (WindowRequest { cols: 0, ..request }, "rows 1+3 cols 2+0"),
        (
            WindowRequest {
                col: u64::MAX,
                ..request
            },
            "cols 18446744073709551615+2: not a block on the map",
        ),
    ] {
        let e = check_window_request(&bad, &g, 20).unwrap_err().to_string();
        assert!(e.contains(field), "{e}");
    }
    let other = WindowRequest {
        contract: CONTRACT_VERSION + 1,
        ..request
    };
    assert!(check_window_request(&other, &g, 20).is_err());
    let h = WindowHeader {
        contract: CONTRACT_VERSION,
        plan: 3,
        row: 1,
        col: 2,
        rows: 3,
        cols: 2,
        ..Default::default()
    };
    let mut payload = vec![0.25; 6 + 36];
    let (mean, cov) = decode_window(&h, &payload, &request, &g).unwrap();
    assert_eq!((mean.len(), cov.len()), (6, 36));
    let e = decode_window(&h, &payload[1..], &request, &g)
        .unwrap_err()
        .to_string();
    assert!(e.contains("payload holds 41"), "{e}");
    let moved = WindowHeader { row: 0, ..h };
    let e = decode_window(&moved, &payload, &request, &g)
        .unwrap_err()
        .to_string();
    assert!(e.contains("not the window asked for"), "{e}");
    payload[9] = f64::NAN;
    let e = decode_window(&h, &payload, &request, &g)
        .unwrap_err()
        .to_string();
    assert!(e.contains("value 9 = NaN"), "{e}");
}

#[test]
fn plans_round_trip_and_notes_truncate_on_char_boundaries() {
    let parts = PlanParts {
        waypoints: vec![[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]],
        lattice_waypoints: vec![[1.0, 1.0, 1.0]],
        durations_s: vec![2.5],
        coefficients: (0..3 * 4).map(f64::from).collect(),
    };
    let mut h = PlanHeader {
        contract: CONTRACT_VERSION,
        last: 0,
        plan: 0,
        waypoints: 2,
        lattice_waypoints: 1,
        segments: 1,
        coeffs: 4,
        derivative: 2,
        snapshot_version: 0,
        snapshot_newest: 0,
        evaluations: 0,
        lattice_evaluations: 0,
        objective: 0.0,
        lattice_objective: 0.0,
        gain: 0.0,
        precompute_s: 0.0,
        lattice_s: 0.0,
        optimise_s: 0.0,
        planning_s: 0.0,
        note: [0; NOTE_BYTES],
        ..Default::default()
    };
    let payload = encode_plan(&parts);
    h.set_note("fallback: lattice");
    assert_eq!(h.note_text().as_deref(), Some("fallback: lattice"));
    h.note = [0; NOTE_BYTES];
    assert_eq!(decode_plan(&h, &payload).unwrap(), parts);
    assert!(decode_plan(&h, &payload[1..]).is_err());
    assert_eq!(h.note_text(), None);
    h.set_note(&"é".repeat(100));
    assert!(h.note_text().unwrap().chars().all(|c| c == 'é'));
}

#[test]
fn every_service_name_carries_the_contract_version() {
    for s in Service::ALL {
        let name = s.name();
        assert_eq!(
            name,
            format!("terrain-ipp/v{CONTRACT_VERSION}/{}", s.leaf()),
            "{s:?}"
        );
    }
    let leaves: std::collections::BTreeSet<_> = Service::ALL.iter().map(|s| s.leaf()).collect();
    assert_eq!(leaves.len(), Service::ALL.len());
}

#[test]
fn roles_round_trip_through_code_and_name() {
    for r in Role::ALL {
        assert_eq!(Role::from_code(r.code()), Some(r));
        assert_eq!(r.name().parse::<Role>(), Ok(r));
        assert_eq!(r.to_string(), r.name());
    }
    assert_eq!(Role::from_code(0), None);
    let e = "mapper".parse::<Role>().unwrap_err().to_string();
    assert!(
        e.contains("`mapper`") && e.contains("ingest, fusion"),
        "{e}"
    );
}

#[test]
fn status_events_name_their_sender() {
    let s = StatusEvent {
        incarnation: 2,
        frames: 7,
        ..StatusEvent::new(status::STARTED, Role::Fusion)
    };
    assert_eq!(s.contract, CONTRACT_VERSION);
    assert_eq!(s.sender(), Some(Role::Fusion));
    assert_eq!((s.incarnation, s.frames, s.value), (2, 7, 0.0));
    assert_eq!(StatusEvent::default().sender(), None);
}
