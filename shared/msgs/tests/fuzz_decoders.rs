//! Hostile messages on the wire: property tests of the public decoders.
//!
//! Each property builds an arbitrary header and payload (every field, any bit pattern, counts
//! that disagree with the payload, huge values) over a small map of random size, then states
//! what the decoder must answer, rechecked here independently of `lib.rs`:
//!
//! * it never panics;
//! * it accepts only when every documented check holds, and then hands back exactly the payload;
//! * every refusal's message names the offending field and its value.
//!
//! `PROPTEST_CASES` overrides the number of cases (2000 by default, a few seconds in debug).
//! Failures are persisted to `tests/corpus/fuzz_decoders.proptest-regressions` and replayed
//! first on every run; the hand-written hostile cases of `tests/corpus/wire/` are replayed by
//! `wire_corpus_cases_are_refused_with_the_named_field`.

use proptest::prelude::*;
use proptest::test_runner::FileFailurePersistence;
use std::path::{Path, PathBuf};
use terrain_msgs::{
    BatchHeader, CONTRACT_VERSION, FrameHeader, MapShape, NOTE_BYTES, PlanHeader, SnapshotHeader,
    WindowHeader, WindowRequest, WireMeasurement, decode_batch, decode_frame, decode_plan,
    decode_snapshot, decode_tiled_snapshot, decode_window, snapshot_layout,
};

const REGRESSIONS: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/corpus/fuzz_decoders.proptest-regressions"
);

fn config() -> ProptestConfig {
    let cases = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2000);
    ProptestConfig {
        cases,
        failure_persistence: Some(Box::new(FileFailurePersistence::Direct(REGRESSIONS))),
        ..ProptestConfig::default()
    }
}

fn grid(rows: usize, cols: usize) -> MapShape {
    MapShape { rows, cols }
}

// ---- strategies ----------------------------------------------------------------------------

/// Any f64, with the awkward ones (NaN, infinities, signed zeros, subnormals, extremes) often.
fn hostile_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        3 => -10.0..10.0f64,
        2 => 1e-6..1.0f64,
        1 => Just(f64::NAN),
        1 => Just(-f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(0.0),
        1 => Just(-0.0),
        1 => Just(-1.0),
        1 => Just(f64::MIN_POSITIVE),
        1 => Just(f64::MIN_POSITIVE / 4.0),
        1 => Just(-f64::MIN_POSITIVE / 4.0),
        1 => Just(f64::MAX),
        1 => Just(f64::MIN),
        2 => any::<u64>().prop_map(f64::from_bits),
    ]
}

/// Mostly values that pass the checks, so that accepted batches are common too.
fn value() -> impl Strategy<Value = f64> {
    prop_oneof![8 => -5.0..5.0f64, 1 => hostile_f64()]
}

fn variance() -> impl Strategy<Value = f64> {
    prop_oneof![8 => 1e-4..1.0f64, 1 => hostile_f64()]
}

/// A block coordinate or extent: usually near a small map, sometimes any u32.
fn coord() -> impl Strategy<Value = u32> {
    prop_oneof![
        8 => 0..10u32,
        1 => Just(u32::MAX),
        1 => Just(u32::MAX - 1),
        1 => any::<u32>(),
    ]
}

fn contract() -> impl Strategy<Value = u32> {
    prop_oneof![
        10 => Just(CONTRACT_VERSION),
        1 => Just(0u32),
        1 => Just(CONTRACT_VERSION + 1),
        1 => Just(u32::MAX),
        1 => any::<u32>(),
    ]
}

/// A count field relative to the true length `len`: right, off by one, zero or anything.
fn count_for(len: usize) -> impl Strategy<Value = u64> {
    let len = len as u64;
    prop_oneof![
        10 => Just(len),
        1 => Just(len + 1),
        1 => Just(len.wrapping_sub(1)),
        1 => Just(0u64),
        1 => Just(u64::MAX),
        1 => any::<u64>(),
    ]
}

/// A plan's count field: small (so plans decode), huge, or anything.
fn plan_count() -> impl Strategy<Value = u64> {
    prop_oneof![
        12 => 0..5u64,
        1 => Just(u64::MAX),
        1 => Just(u64::MAX / 3),
        1 => Just(u64::MAX / 3 + 1),
        1 => Just(1u64 << 62),
        1 => Just(usize::MAX as u64 / 8),
        1 => any::<u64>(),
    ]
}

/// A measurement for a `rows` x `cols` map: mostly a block on it, sometimes any coordinates.
fn measurement(rows: usize, cols: usize) -> impl Strategy<Value = WireMeasurement> {
    let (rows, cols) = (rows as u32, cols as u32);
    let on_map = (0..rows, 0..cols)
        .prop_flat_map(move |(r, c)| (Just(r), Just(c), 1..=rows - r, 1..=cols - c));
    let block = prop_oneof![
        6 => on_map,
        1 => (coord(), coord(), coord(), coord()),
    ];
    (block, value(), variance()).prop_map(|((row, col, rows, cols), value, variance)| {
        WireMeasurement {
            row,
            col,
            rows,
            cols,
            value,
            variance,
        }
    })
}

// ---- independent re-statements of the documented checks ------------------------------------

/// Parses the text after `needle` in `message` up to the next `:`/`;`/space, as f64, and checks
/// that it is bit-for-bit `want` (NaN: any NaN), so a message cannot print a rounded value.
fn assert_value_after(message: &str, needle: &str, want: f64) {
    let at = message
        .find(needle)
        .unwrap_or_else(|| panic!("`{message}` lacks `{needle}`"));
    let rest = &message[at + needle.len()..];
    let end = rest.find([':', ';', ' ', ',']).unwrap_or(rest.len());
    let text = &rest[..end];
    let got: f64 = text
        .parse()
        .unwrap_or_else(|_| panic!("`{message}`: `{text}` after `{needle}` is not a number"));
    if want.is_nan() {
        assert!(got.is_nan(), "`{message}`: wanted NaN after `{needle}`");
    } else {
        assert_eq!(
            got.to_bits(),
            want.to_bits(),
            "`{message}`: wrong value after `{needle}`"
        );
    }
}

/// Judges the two refusals the snapshot, frame and plan decoders share: a foreign contract
/// version (the message names it) and a size that disagrees with the header or the map (the
/// message names each of `size_words`). Hands `got` back when neither applies.
fn past_common_refusals<T: std::fmt::Debug, E: std::fmt::Display>(
    got: Result<T, E>,
    contract: u32,
    wrong_size: bool,
    size_words: &[String],
) -> Result<Option<Result<T, E>>, TestCaseError> {
    if contract != CONTRACT_VERSION {
        let e = got.expect_err("wrong contract accepted").to_string();
        prop_assert!(e.contains(&format!("contract version {contract}")), "{}", e);
    } else if wrong_size {
        let e = got.expect_err("wrong size accepted").to_string();
        for word in size_words {
            prop_assert!(e.contains(word.as_str()), "{} lacks {}", e, word);
        }
    } else {
        return Ok(Some(got));
    }
    Ok(None)
}

fn on_map(w: &WireMeasurement, g: &MapShape) -> bool {
    let (row, rows, col, cols) = (
        u64::from(w.row),
        u64::from(w.rows),
        u64::from(w.col),
        u64::from(w.cols),
    );
    rows > 0 && cols > 0 && row + rows <= g.rows as u64 && col + cols <= g.cols as u64
}

/// What decode_batch must answer: `Ok(())`, or the first broken rule as a check on the message.
enum Verdict {
    Accept,
    Refuse(Box<dyn Fn(&str)>),
}

fn contains(needle: String) -> Verdict {
    Verdict::Refuse(Box::new(move |m: &str| {
        assert!(m.contains(&needle), "`{m}` lacks `{needle}`")
    }))
}

fn names_value(needle: String, value: f64) -> Verdict {
    Verdict::Refuse(Box::new(move |m: &str| {
        assert_value_after(m, &needle, value)
    }))
}

fn batch_verdict(h: &BatchHeader, payload: &[WireMeasurement], g: &MapShape) -> Verdict {
    if h.contract != CONTRACT_VERSION {
        return contains(format!("contract version {}", h.contract));
    }
    if h.count != payload.len() as u64 {
        let (count, len) = (h.count, payload.len());
        return Verdict::Refuse(Box::new(move |m: &str| {
            assert!(m.contains(&format!("count = {count}")), "`{m}`");
            assert!(m.contains(&format!("holds {len}")), "`{m}`");
        }));
    }
    if !h.t_s.is_finite() {
        return names_value("t_s = ".into(), h.t_s);
    }
    if let Some(k) = h.pose.iter().position(|v| !v.is_finite()) {
        return names_value(format!("pose[{k}] = "), h.pose[k]);
    }
    if payload.len() > g.cells() {
        return contains(format!(
            "count = {}: more measurements than the map has cells",
            payload.len()
        ));
    }
    for (i, w) in payload.iter().enumerate() {
        if !on_map(w, g) {
            return contains(format!(
                "measurement[{i}].block = rows {}+{} cols {}+{}",
                w.row, w.rows, w.col, w.cols
            ));
        }
        if !w.value.is_finite() {
            return names_value(format!("measurement[{i}].value = "), w.value);
        }
        if !(w.variance.is_finite() && w.variance > 0.0) {
            return names_value(format!("measurement[{i}].variance = "), w.variance);
        }
    }
    Verdict::Accept
}

/// 3 w + 3 l + s + 3 s c in u128; `None` beyond even that.
fn plan_len(h: &PlanHeader) -> Option<u128> {
    let (w, l, s, c) = (
        u128::from(h.waypoints),
        u128::from(h.lattice_waypoints),
        u128::from(h.segments),
        u128::from(h.coeffs),
    );
    (3 * (w + l) + s).checked_add(s.checked_mul(c)?.checked_mul(3)?)
}

// ---- properties ----------------------------------------------------------------------------

fn batch_case() -> impl Strategy<Value = (usize, usize, BatchHeader, Vec<WireMeasurement>)> {
    (1..8usize, 1..8usize)
        .prop_flat_map(|(rows, cols)| {
            (
                Just(rows),
                Just(cols),
                prop::collection::vec(measurement(rows, cols), 0..6),
            )
        })
        .prop_flat_map(|(rows, cols, payload)| {
            let len = payload.len();
            (
                Just(rows),
                Just(cols),
                (
                    contract(),
                    any::<u32>(),
                    any::<u64>(),
                    prop_oneof![4 => Just(1.5f64), 1 => hostile_f64()],
                    [hostile_f64(), hostile_f64(), hostile_f64()],
                    count_for(len),
                )
                    .prop_map(|(contract, _reserved, frame, t_s, pose, count)| {
                        BatchHeader {
                            contract,
                            _reserved,
                            frame,
                            t_s,
                            pose,
                            count,
                            ..Default::default()
                        }
                    }),
                Just(payload),
            )
        })
}

fn snapshot_case() -> impl Strategy<Value = (usize, usize, SnapshotHeader, Vec<f64>)> {
    (1..6usize, 1..6usize).prop_flat_map(|(rows, cols)| {
        let n = rows * cols;
        let want = n + n * n;
        (
            Just(rows),
            Just(cols),
            (
                contract(),
                prop_oneof![6 => Just(rows as u64), 1 => any::<u64>(), 1 => 0..8u64],
                prop_oneof![6 => Just(cols as u64), 1 => any::<u64>(), 1 => 0..8u64],
                any::<u64>(),
                hostile_f64(),
                hostile_f64(),
            )
                .prop_map(|(contract, rows, cols, version, t_s, resolution_m)| {
                    SnapshotHeader {
                        contract,
                        layout: 0,
                        version,
                        frames_fused: version / 2,
                        t_s,
                        rows,
                        cols,
                        resolution_m,
                        origin_m: [t_s, -resolution_m],
                        rejected_batches: version % 7,
                        prior_build_s: resolution_m,
                        ..Default::default()
                    }
                }),
            prop_oneof![
                6 => Just(want),
                1 => Just(want - 1),
                1 => Just(want + 1),
                1 => 0..want + 4,
            ]
            .prop_flat_map(filled),
        )
    })
}

/// A frame report of a small map: its changed rectangle mostly on the map (sometimes empty,
/// sometimes off it), its payload mostly the rectangle's size.
fn frame_case() -> impl Strategy<Value = (usize, usize, FrameHeader, Vec<f64>)> {
    (1..8usize, 1..8usize).prop_flat_map(|(rows, cols)| {
        let n = rows * cols;
        let rect = prop_oneof![
            6 => (0..rows as u64, 0..cols as u64).prop_flat_map(move |(r, c)| {
                (Just(r), Just(c), 1..=rows as u64 - r, 1..=cols as u64 - c)
            }),
            1 => Just((0, 0, 0, 0)),
            1 => (0..9u64, 0..9u64, 0..9u64, 0..9u64),
            1 => (any::<u64>(), any::<u64>(), any::<u64>(), any::<u64>()),
        ];
        (
            Just(rows),
            Just(cols),
            (contract(), count_for(n), any::<u64>(), hostile_f64(), rect).prop_map(
                |(contract, cells, frame, t_s, (row, col, r, c))| FrameHeader {
                    contract,
                    _reserved: 0,
                    frame,
                    frames_fused: 1 + frame % 5,
                    t_s,
                    pose: [t_s; 3],
                    update_s: t_s,
                    cells,
                    row,
                    col,
                    rows: r,
                    cols: c,
                    ..Default::default()
                },
            ),
        )
            .prop_flat_map(move |(rows, cols, h)| {
                let k = h.rows.saturating_mul(h.cols).min(64) as usize;
                (
                    Just(rows),
                    Just(cols),
                    Just(h),
                    prop_oneof![
                        6 => Just(2 * k),
                        1 => Just(2 * n),
                        1 => Just(2 * k + 1),
                        1 => 0..2 * n + 3,
                    ]
                    .prop_flat_map(filled),
                )
            })
    })
}

/// A tiled map's snapshot of a small map: its rectangle mostly on the map (sometimes empty or
/// the whole map, sometimes off it), its payload mostly the rectangle's size, its values mostly
/// positive.
fn tiled_snapshot_case() -> impl Strategy<Value = (usize, usize, SnapshotHeader, Vec<f64>)> {
    (1..6usize, 1..6usize).prop_flat_map(|(rows, cols)| {
        let rect = prop_oneof![
            5 => (0..rows as u64, 0..cols as u64).prop_flat_map(move |(r, c)| {
                (Just(r), Just(c), 1..=rows as u64 - r, 1..=cols as u64 - c)
            }),
            1 => Just((0, 0, rows as u64, cols as u64)),
            1 => Just((0, 0, 0, 0)),
            1 => (0..8u64, 0..8u64, 0..8u64, 0..8u64),
            1 => (any::<u64>(), any::<u64>(), any::<u64>(), any::<u64>()),
        ];
        (
            Just(rows),
            Just(cols),
            (contract(), prop_oneof![8 => Just(1u32), 1 => 0..3u32], rect),
        )
            .prop_flat_map(move |(rows, cols, (contract, layout, (row, col, r, c)))| {
                let h = SnapshotHeader {
                    contract,
                    layout,
                    rows: rows as u64,
                    cols: cols as u64,
                    row,
                    col,
                    rect_rows: r,
                    rect_cols: c,
                    ..Default::default()
                };
                let k = r.saturating_mul(c).min(64) as usize;
                let values = prop_oneof![
                    6 => prop::collection::vec(0.01..10.0f64, 2 * k),
                    1 => Just(2 * k).prop_flat_map(filled),
                    1 => (0..2 * rows * cols + 3).prop_flat_map(filled),
                ];
                (Just(rows), Just(cols), Just(h), values)
            })
    })
}

/// A payload of `len` values for the decoders that check only its size: one hostile value
/// everywhere and a few arbitrary bit patterns (generating each value separately is slow in debug).
/// A window asked of a small map, and an answer whose geometry, plan and length may differ.
fn window_case() -> impl Strategy<Value = (usize, usize, WindowRequest, WindowHeader, Vec<f64>)> {
    (1..6usize, 1..6usize).prop_flat_map(|(rows, cols)| {
        let geometry = || {
            (
                prop_oneof![4 => 0..rows as u64, 1 => any::<u64>()],
                prop_oneof![4 => 0..cols as u64, 1 => any::<u64>()],
                prop_oneof![4 => 1..=rows as u64, 1 => 0..8u64, 1 => any::<u64>()],
                prop_oneof![4 => 1..=cols as u64, 1 => 0..8u64, 1 => any::<u64>()],
            )
        };
        (
            Just(rows),
            Just(cols),
            geometry(),
            any::<bool>(),
            geometry(),
            contract(),
            0..3u64,
        )
            .prop_flat_map(|(rows, cols, asked, same, other, contract, plan)| {
                let (row, col, r, c) = asked;
                let request = WindowRequest {
                    contract: CONTRACT_VERSION,
                    plan: 1,
                    row,
                    col,
                    rows: r,
                    cols: c,
                    ..Default::default()
                };
                let (hr, hc, hrows, hcols) = if same { asked } else { other };
                let header = WindowHeader {
                    contract,
                    plan,
                    row: hr,
                    col: hc,
                    rows: hrows,
                    cols: hcols,
                    ..Default::default()
                };
                let w = (hrows.min(8) * hcols.min(8)) as usize;
                let want = w + w * w;
                (
                    Just(rows),
                    Just(cols),
                    Just(request),
                    Just(header),
                    prop_oneof![6 => Just(want), 1 => Just(want + 1), 1 => 0..want + 4]
                        .prop_flat_map(filled),
                )
            })
    })
}

fn filled(len: usize) -> impl Strategy<Value = Vec<f64>> {
    (
        hostile_f64(),
        prop::collection::vec((any::<prop::sample::Index>(), any::<u64>()), 0..4),
    )
        .prop_map(move |(fill, spots)| {
            let mut v = vec![fill; len];
            if len > 0 {
                for (at, bits) in spots {
                    v[at.index(len)] = f64::from_bits(bits);
                }
            }
            v
        })
}

fn plan_payload_value() -> impl Strategy<Value = f64> {
    prop_oneof![30 => -50.0..50.0f64, 1 => hostile_f64()]
}

fn plan_case() -> impl Strategy<Value = (PlanHeader, Vec<f64>)> {
    (
        (contract(), any::<u32>(), any::<u64>()),
        (plan_count(), plan_count(), plan_count(), plan_count()),
        (
            any::<u64>(),
            hostile_f64(),
            prop::array::uniform32(any::<u8>()),
        ),
    )
        .prop_flat_map(
            |((contract, last, plan), (waypoints, lattice_waypoints, segments, coeffs), rest)| {
                let (derivative, objective, note32) = rest;
                let mut note = [0u8; NOTE_BYTES];
                note[..32].copy_from_slice(&note32);
                let header = PlanHeader {
                    contract,
                    last,
                    plan,
                    waypoints,
                    lattice_waypoints,
                    segments,
                    coeffs,
                    derivative,
                    snapshot_version: plan,
                    snapshot_newest: plan.wrapping_add(1),
                    evaluations: derivative,
                    lattice_evaluations: plan,
                    objective,
                    lattice_objective: -objective,
                    gain: objective,
                    precompute_s: objective,
                    lattice_s: 0.0,
                    optimise_s: -0.0,
                    planning_s: f64::NAN,
                    note,
                    ..Default::default()
                };
                // The announced length when it is small, else something short.
                let announced = plan_len(&header)
                    .and_then(|n| usize::try_from(n).ok())
                    .filter(|&n| n <= 200);
                let len = match announced {
                    Some(n) => prop_oneof![
                        6 => Just(n),
                        1 => Just(n + 1),
                        1 => Just(n.saturating_sub(1)),
                        1 => 0..n + 3,
                    ]
                    .boxed(),
                    None => (0..40usize).boxed(),
                };
                (
                    Just(header),
                    len.prop_flat_map(|len| prop::collection::vec(plan_payload_value(), len)),
                )
            },
        )
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn batches_are_accepted_only_when_every_check_holds(
        (rows, cols, header, payload) in batch_case()
    ) {
        let g = grid(rows, cols);
        let got = decode_batch(&header, &payload, &g);
        match (batch_verdict(&header, &payload, &g), got) {
            (Verdict::Accept, Ok(ms)) => {
                prop_assert_eq!(ms.len(), payload.len());
                for (m, w) in ms.iter().zip(&payload) {
                    prop_assert!(on_map(m, &g));
                    prop_assert!(m.row as usize + m.rows as usize <= rows);
                    prop_assert!(m.col as usize + m.cols as usize <= cols);
                    prop_assert_eq!(
                        (m.row, m.col, m.rows, m.cols),
                        (w.row, w.col, w.rows, w.cols)
                    );
                    prop_assert!(m.value.is_finite());
                    prop_assert!(m.variance.is_finite() && m.variance > 0.0);
                    prop_assert_eq!(m.value.to_bits(), w.value.to_bits());
                    prop_assert_eq!(m.variance.to_bits(), w.variance.to_bits());
                }
            }
            (Verdict::Accept, Err(e)) => {
                prop_assert!(false, "a valid batch was refused: {}", e);
            }
            (Verdict::Refuse(_), Ok(ms)) => {
                prop_assert!(false, "a hostile batch was accepted: {:?} -> {:?}", header, ms);
            }
            (Verdict::Refuse(check), Err(e)) => check(&e.to_string()),
        }
    }

    #[test]
    fn windows_are_accepted_only_as_asked_and_whole(
        (rows, cols, request, header, payload) in window_case()
    ) {
        let g = grid(rows, cols);
        let on_map = |start: u64, extent: u64, limit: usize| {
            extent > 0 && start.checked_add(extent).is_some_and(|e| e <= limit as u64)
        };
        let got = decode_window(&header, &payload, &request, &g);
        let w = (header.rows as u128 * header.cols as u128) as usize;
        let ok = header.contract == CONTRACT_VERSION
            && on_map(header.row, header.rows, rows)
            && on_map(header.col, header.cols, cols)
            && header.plan == request.plan
            && [header.row, header.col, header.rows, header.cols]
                == [request.row, request.col, request.rows, request.cols]
            && payload.len() == w + w * w
            && payload.iter().all(|v| v.is_finite());
        match got {
            Ok((mean, cov)) => {
                prop_assert!(ok, "accepted {:?} for {:?}", header, request);
                prop_assert_eq!((mean.len(), cov.len()), (w, w * w));
                prop_assert!(std::ptr::eq(mean.as_ptr(), payload.as_ptr()));
            }
            Err(e) => {
                prop_assert!(!ok, "refused a good window: {}", e);
                let e = e.to_string();
                prop_assert!(e.starts_with("window: "), "{}", e);
            }
        }
    }

    #[test]
    fn tiled_snapshots_are_accepted_only_as_rectangles_on_the_map(
        (rows, cols, header, payload) in tiled_snapshot_case()
    ) {
        let g = grid(rows, cols);
        let (row, col, r, c) = (header.row, header.col, header.rect_rows, header.rect_cols);
        let on_map = [row, col, r, c] == [0; 4]
            || (r > 0
                && c > 0
                && row.checked_add(r).is_some_and(|e| e <= rows as u64)
                && col.checked_add(c).is_some_and(|e| e <= cols as u64));
        let k = r.saturating_mul(c) as usize;
        let got = decode_tiled_snapshot(&header, &payload, &g);
        let accept = header.contract == CONTRACT_VERSION
            && on_map
            && header.layout == snapshot_layout::TILED
            && Some(payload.len()) == k.checked_mul(2)
            && payload[k.min(payload.len())..].iter().all(|v| v.is_finite() && *v > 0.0);
        prop_assert_eq!(got.is_ok(), accept, "{:?}", got);
        match got {
            Ok(t) => {
                prop_assert_eq!(t.rect, [row, col, r, c].map(|v| v as usize));
                prop_assert_eq!((t.mean.len(), t.variances.len()), (k, k));
                prop_assert_eq!(t.whole, k == rows * cols);
                prop_assert!(k == 0 || std::ptr::eq(t.mean.as_ptr(), payload.as_ptr()));
            }
            Err(e) if header.contract == CONTRACT_VERSION && !on_map => {
                prop_assert!(e.to_string().contains("row, col, rows, cols"), "{}", e);
            }
            Err(_) => {}
        }
    }

    #[test]
    fn snapshots_are_accepted_only_at_the_map_size(
        (rows, cols, header, payload) in snapshot_case()
    ) {
        let g = grid(rows, cols);
        let n = rows * cols;
        let wrong_size = header.rows != rows as u64
            || header.cols != cols as u64
            || payload.len() != n + n * n;
        let size_words = [
            format!("rows = {}, cols = {}", header.rows, header.cols),
            format!("holds {} values", payload.len()),
            format!("{rows} x {cols}"),
        ];
        let got = decode_snapshot(&header, &payload, &g);
        if let Some(got) = past_common_refusals(got, header.contract, wrong_size, &size_words)? {
            let (mean, cov) = got.expect("a snapshot of the right size was refused");
            prop_assert_eq!((mean.len(), cov.len()), (n, n * n));
            prop_assert!(std::ptr::eq(mean.as_ptr(), payload.as_ptr()));
            prop_assert!(std::ptr::eq(cov.as_ptr(), payload[n..].as_ptr()));
        }
    }

    #[test]
    fn frames_are_accepted_only_at_the_map_size(
        (rows, cols, header, payload) in frame_case()
    ) {
        let g = grid(rows, cols);
        let n = rows * cols;
        let rect = [header.row, header.col, header.rows, header.cols];
        let on_map = rect == [0; 4]
            || (header.rows > 0
                && header.cols > 0
                && header.row.checked_add(header.rows).is_some_and(|e| e <= rows as u64)
                && header.col.checked_add(header.cols).is_some_and(|e| e <= cols as u64));
        let got = decode_frame(&header, &payload, &g);
        if header.contract == CONTRACT_VERSION && !on_map {
            let e = got.expect_err("a rectangle off the map accepted").to_string();
            prop_assert!(e.contains("row, col, rows, cols"), "{}", e);
            return Ok(());
        }
        let k = header.rows.saturating_mul(header.cols) as usize;
        let wrong_size = header.cells != n as u64 || Some(payload.len()) != k.checked_mul(2);
        let size_words = [
            format!("cells = {}", header.cells),
            format!("holds {} values", payload.len()),
            format!("has {n} cells, the rectangle {k}"),
        ];
        if let Some(got) = past_common_refusals(got, header.contract, wrong_size, &size_words)? {
            let parts = got.expect("a frame of the right size was refused");
            prop_assert_eq!((parts.mean.len(), parts.variances.len()), (k, k));
            prop_assert_eq!(parts.rect, rect.map(|v| v as usize));
            prop_assert!(parts.measurements.is_empty());
            prop_assert!(std::ptr::eq(parts.mean.as_ptr(), payload.as_ptr()));
        }
    }

    #[test]
    fn plans_are_accepted_only_when_counts_match_and_values_are_finite(
        (header, payload) in plan_case()
    ) {
        let wrong_size = header.segments == 0
            || header.coeffs == 0
            || plan_len(&header) != Some(payload.len() as u128);
        let mut size_words: Vec<String> = [
            ("waypoints", header.waypoints),
            ("lattice_waypoints", header.lattice_waypoints),
            ("segments", header.segments),
            ("coeffs", header.coeffs),
        ]
        .iter()
        .map(|(field, v)| format!(" {field} = {v}"))
        .collect();
        size_words.push(format!("holds {} values", payload.len()));
        let got = decode_plan(&header, &payload);
        let first_bad = payload.iter().position(|v| !v.is_finite());
        let Some(got) = past_common_refusals(got, header.contract, wrong_size, &size_words)? else {
            return Ok(());
        };
        if let Some(i) = first_bad {
            let e = got.expect_err("a non-finite plan was accepted").to_string();
            assert_value_after(&e, &format!("payload[{i}] = "), payload[i]);
        } else {
            let parts = got.expect("a valid plan was refused");
            prop_assert_eq!(parts.waypoints.len() as u64, header.waypoints);
            prop_assert_eq!(parts.lattice_waypoints.len() as u64, header.lattice_waypoints);
            prop_assert_eq!(parts.durations_s.len() as u64, header.segments);
            prop_assert_eq!(
                parts.coefficients.len() as u64,
                header.segments * 3 * header.coeffs
            );
            let flat: Vec<f64> = parts
                .waypoints
                .iter()
                .chain(&parts.lattice_waypoints)
                .flatten()
                .chain(&parts.durations_s)
                .chain(&parts.coefficients)
                .copied()
                .collect();
            prop_assert_eq!(flat, payload);
        }
    }

    #[test]
    fn notes_keep_the_longest_prefix_that_fits(text in any::<String>(), pad in 0..130usize) {
        // Long texts too: pad with multi-byte characters so the cut falls mid-character.
        let text = format!("{text}{}", "é€".repeat(pad / 5));
        let mut h = PlanHeader::default();
        h.set_note(&text);
        let mut end = text.len().min(NOTE_BYTES);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        let kept = &text[..end];
        let kept = kept.split('\0').next().unwrap_or("");
        let note = h.note_text();
        prop_assert_eq!(note.as_deref(), (!kept.is_empty()).then_some(kept));
        prop_assert!(h.note[end..].iter().all(|&b| b == 0));
    }

    #[test]
    fn any_note_bytes_read_without_panicking(note in prop::collection::vec(any::<u8>(), NOTE_BYTES)) {
        let mut h = PlanHeader::default();
        h.note.copy_from_slice(&note);
        let end = note.iter().position(|&b| b == 0).unwrap_or(NOTE_BYTES);
        match (h.note_text(), std::str::from_utf8(&note[..end])) {
            (None, _) => prop_assert_eq!(end, 0),
            (Some(t), Ok(valid)) => prop_assert_eq!(t, valid),
            (Some(t), Err(_)) => prop_assert!(t.contains('\u{FFFD}'), "{:?}", t),
        }
    }
}

// ---- the seed corpus -----------------------------------------------------------------------

/// One hand-written hostile message (format: `tests/corpus/README.md`).
#[derive(Debug)]
struct Case {
    path: PathBuf,
    decoder: String,
    grid: Option<(usize, usize)>,
    header: Vec<(String, String)>,
    measurements: Vec<WireMeasurement>,
    payload: Vec<f64>,
    expect: Vec<String>,
}

fn f64_token(t: &str, path: &Path) -> f64 {
    match t.strip_prefix("bits:") {
        Some(hex) => f64::from_bits(
            u64::from_str_radix(hex.trim_start_matches("0x"), 16)
                .unwrap_or_else(|e| panic!("{}: bad bits `{t}`: {e}", path.display())),
        ),
        None => t
            .parse()
            .unwrap_or_else(|e| panic!("{}: bad number `{t}`: {e}", path.display())),
    }
}

fn parse_case(path: &Path) -> Case {
    let text = std::fs::read_to_string(path).unwrap();
    let mut case = Case {
        path: path.to_path_buf(),
        decoder: String::new(),
        grid: None,
        header: Vec::new(),
        measurements: Vec::new(),
        payload: Vec::new(),
        expect: Vec::new(),
    };
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let (key, value) = line
            .split_once('=')
            .map(|(k, v)| (k.trim(), v.trim()))
            .unwrap_or_else(|| panic!("{}:{}: expected `key = value`", path.display(), i + 1));
        let nums =
            |v: &str| -> Vec<f64> { v.split_whitespace().map(|t| f64_token(t, path)).collect() };
        match key {
            "decoder" => case.decoder = value.to_string(),
            "grid" => {
                let (r, c) = value.split_once('x').expect("grid = ROWS x COLS");
                case.grid = Some((r.trim().parse().unwrap(), c.trim().parse().unwrap()));
            }
            "measurement" => {
                let t: Vec<&str> = value.split_whitespace().collect();
                assert_eq!(
                    t.len(),
                    6,
                    "{}:{}: row col rows cols value variance",
                    path.display(),
                    i + 1
                );
                let u = |s: &str| s.parse::<u32>().unwrap();
                case.measurements.push(WireMeasurement {
                    row: u(t[0]),
                    col: u(t[1]),
                    rows: u(t[2]),
                    cols: u(t[3]),
                    value: f64_token(t[4], path),
                    variance: f64_token(t[5], path),
                });
            }
            "payload" => case.payload.extend(nums(value)),
            "payload_fill" => {
                let (n, v) = value.split_once(' ').expect("payload_fill = COUNT VALUE");
                let n: usize = n.trim().parse().unwrap();
                case.payload
                    .extend(std::iter::repeat_n(f64_token(v.trim(), path), n));
            }
            "expect" => case.expect.push(value.to_string()),
            k if k.starts_with("header.") => case
                .header
                .push((k["header.".len()..].to_string(), value.to_string())),
            other => panic!("{}:{}: unknown key `{other}`", path.display(), i + 1),
        }
    }
    assert!(
        !case.expect.is_empty(),
        "{}: no `expect` line",
        path.display()
    );
    case
}

/// Where a `header.NAME = VALUE` line of a case goes, by the field's type.
enum Field<'a> {
    U32(&'a mut u32),
    U64(&'a mut u64),
    F64(&'a mut f64),
}

impl Case {
    fn grid(&self) -> MapShape {
        let (r, c) = self
            .grid
            .unwrap_or_else(|| panic!("{}: needs `grid = R x C`", self.path.display()));
        grid(r, c)
    }

    /// Applies the `header.*` lines to `fields`, the header fields a case may set.
    fn apply(&self, fields: &mut [(&str, Field<'_>)]) {
        for (k, v) in &self.header {
            let (_, field) = fields
                .iter_mut()
                .find(|(name, _)| name == k)
                .unwrap_or_else(|| panic!("{}: unknown header field `{k}`", self.path.display()));
            match field {
                Field::U32(x) => **x = v.parse().unwrap(),
                Field::U64(x) => **x = v.parse().unwrap(),
                Field::F64(x) => **x = f64_token(v, &self.path),
            }
        }
    }

    /// The decoder's error message; panics if the message was accepted.
    fn refusal(&self) -> String {
        use Field::{F64, U32, U64};
        let result = match self.decoder.as_str() {
            "batch" => {
                let mut h = BatchHeader {
                    contract: CONTRACT_VERSION,
                    count: self.measurements.len() as u64,
                    ..BatchHeader::default()
                };
                self.apply(&mut [
                    ("contract", U32(&mut h.contract)),
                    ("count", U64(&mut h.count)),
                    ("frame", U64(&mut h.frame)),
                    ("t_s", F64(&mut h.t_s)),
                    ("pose.z", F64(&mut h.pose[2])),
                ]);
                decode_batch(&h, &self.measurements, &self.grid()).map(|m| format!("{m:?}"))
            }
            "snapshot" => {
                let g = self.grid();
                let mut h = SnapshotHeader {
                    contract: CONTRACT_VERSION,
                    rows: g.rows as u64,
                    cols: g.cols as u64,
                    ..SnapshotHeader::default()
                };
                self.apply(&mut [
                    ("contract", U32(&mut h.contract)),
                    ("rows", U64(&mut h.rows)),
                    ("cols", U64(&mut h.cols)),
                ]);
                decode_snapshot(&h, &self.payload, &g).map(|p| format!("{p:?}"))
            }
            "frame" => {
                let g = self.grid();
                // A dense map's report (the whole map), of the first fused frame.
                let mut h = FrameHeader {
                    contract: CONTRACT_VERSION,
                    cells: g.cells() as u64,
                    frames_fused: 1,
                    rows: g.rows as u64,
                    cols: g.cols as u64,
                    ..FrameHeader::default()
                };
                self.apply(&mut [
                    ("contract", U32(&mut h.contract)),
                    ("cells", U64(&mut h.cells)),
                    ("frames_fused", U64(&mut h.frames_fused)),
                    ("row", U64(&mut h.row)),
                    ("rows", U64(&mut h.rows)),
                ]);
                decode_frame(&h, &self.payload, &g).map(|p| format!("{p:?}"))
            }
            "plan" => {
                let mut h = PlanHeader::default();
                self.apply(&mut [
                    ("contract", U32(&mut h.contract)),
                    ("waypoints", U64(&mut h.waypoints)),
                    ("lattice_waypoints", U64(&mut h.lattice_waypoints)),
                    ("segments", U64(&mut h.segments)),
                    ("coeffs", U64(&mut h.coeffs)),
                ]);
                decode_plan(&h, &self.payload).map(|p| format!("{p:?}"))
            }
            other => panic!("{}: unknown decoder `{other}`", self.path.display()),
        };
        match result {
            Ok(accepted) => panic!(
                "{}: hostile message accepted: {accepted}",
                self.path.display()
            ),
            Err(e) => e.to_string(),
        }
    }
}

#[test]
fn wire_corpus_cases_are_refused_with_the_named_field() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/corpus/wire");
    let mut paths: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "case"))
        .collect();
    paths.sort();
    assert!(paths.len() >= 10, "the seed corpus shrank: {paths:?}");
    for path in paths {
        let case = parse_case(&path);
        let message = case.refusal();
        for want in &case.expect {
            assert!(
                message.contains(want.as_str()),
                "{}: `{message}` lacks `{want}`",
                path.display()
            );
        }
    }
}
