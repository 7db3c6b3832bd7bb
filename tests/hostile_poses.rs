//! Hostile pose files for `terrain-ipp survey`: each is refused with the file, the line and the
//! offending column or value named, and nothing panics. `PROPTEST_CASES` overrides the default
//! 500 cases of the property; its failures persist to `tests/hostile_poses.proptest-regressions`.

mod common;

use proptest::prelude::*;
use proptest::test_runner::FileFailurePersistence;
use std::path::{Path, PathBuf};
use terrain_config::Config;
use terrain_ipp::survey::check_poses;
use terrain_record::poses::{parse_poses, read_poses};

const P: &str = "poses.csv";

/// Parses and bounds-checks like `terrain-ipp survey`; the error as one line.
fn refusal(text: &str) -> String {
    let config = Config::paper_sim();
    let message = match parse_poses(text, Path::new(P)) {
        Err(e) => e.to_string(),
        Ok(poses) => match check_poses(&config, &poses, Path::new(P)) {
            Err(e) => e.to_string(),
            Ok(()) => panic!("accepted hostile poses {text:?}: {poses:?}"),
        },
    };
    assert!(message.starts_with(P), "{message}: does not name the file");
    assert!(!message.contains('\n'), "{message:?}: not one line");
    message
}

#[test]
fn hostile_pose_files_are_refused_by_line_column_and_value() {
    let cases: &[(&str, &str, &[&str])] = &[
        ("empty file", "", &["empty file"]),
        ("only blanks", "\n  \n\r\n", &["empty file"]),
        ("only comments", "# a plan\n# nothing\n", &["empty file"]),
        (
            "header only",
            "x,y,altitude\n",
            &["no poses after the header"],
        ),
        (
            "truncated line",
            "x,y,altitude\n0,0,8.66\n1,2",
            &["line 3", "expected 3 fields, found 2"],
        ),
        (
            "truncated header",
            "x,y,alt\n0,0,8.66\n",
            &["line 1", "unknown column `alt`"],
        ),
        (
            "missing column",
            "x,altitude\n0,8.66\n",
            &["line 1", "missing column `y`"],
        ),
        (
            "extra column in the header",
            "x,y,altitude,yaw\n0,0,8.66,1\n",
            &["line 1", "unknown column `yaw`"],
        ),
        (
            "extra field in a line",
            "x,y,altitude\n0,0,8.66\n0,0,8.66,4\n",
            &["line 3", "expected 3 fields, found 4"],
        ),
        (
            "trailing comma",
            "x,y,altitude\n0,0,8.66,\n",
            &["line 2", "expected 3 fields, found 4"],
        ),
        (
            "empty field",
            "x,y,altitude\n0,,8.66\n",
            &["line 2", "column `y` = `` is not a number"],
        ),
        (
            "not a number",
            "x,y,altitude\n0,0,high\n",
            &["line 2", "column `altitude` = `high` is not a number"],
        ),
        (
            "decimal comma",
            "x;y;altitude\n0;0;8,66\n",
            &["line 1", "unknown column `x;y;altitude`"],
        ),
        (
            "NaN",
            "x,y,altitude\n0,0,8.66\n1,NaN,8.66\n",
            &["line 3", "column `y` = NaN is not finite"],
        ),
        (
            "infinity",
            "x,y,altitude\ninf,0,8.66\n",
            &["line 2", "column `x` = inf is not finite"],
        ),
        (
            "overflows to infinity",
            "x,y,altitude\n0,0,1e999\n",
            &["line 2", "column `altitude` = inf is not finite"],
        ),
        (
            "NaN time",
            "t_s,x,y,altitude\nnan,0,0,8.66\n",
            &["line 2", "column `t_s` = NaN is not finite"],
        ),
        (
            "time going back",
            "t_s,x,y,altitude\n5,0,0,8.66\n4.5,0,0,8.66\n",
            &["line 3", "t_s = 4.5 goes back in time (previous 5)"],
        ),
        (
            "duplicate column",
            "x,y,altitude,x\n0,0,8.66,3\n",
            &["line 1", "column `x` appears twice"],
        ),
        (
            "header after comments keeps its line number",
            "# plan\n\nx,y,height\n0,0,8.66\n",
            &["line 3", "unknown column `height`"],
        ),
        (
            "CRLF with a bad value",
            "x,y,altitude\r\n0,0,8.66\r\n0,zero,8.66\r\n",
            &["line 3", "column `y` = `zero` is not a number"],
        ),
        (
            "x outside the bounds",
            "x,y,altitude\n0,0,8.66\n16.5,0,8.66\n",
            &["line 3", "x = 16.5", "[-15, 15]"],
        ),
        (
            "altitude below the bounds",
            "x,y,altitude\n0,0,0\n",
            &["line 2", "altitude = 0", "[1, 26]"],
        ),
        (
            "negative zero altitude",
            "altitude,y,x\n-0,0,0\n",
            &["line 2", "altitude = -0", "[1, 26]"],
        ),
        (
            "y outside after CRLF and a BOM",
            "\u{feff}x,y,altitude\r\n0,-15.5,8.66\r\n",
            &["line 2", "y = -15.5"],
        ),
    ];
    for (what, text, needles) in cases {
        let message = refusal(text);
        for n in *needles {
            assert!(message.contains(n), "{what}: `{message}` lacks `{n}`");
        }
    }
}

#[test]
fn bom_crlf_and_any_column_order_are_accepted() {
    let text = "\u{feff}t_s,altitude,x,y\r\n# first\r\n0,8.66,-10,-10\r\n\r\n5.5,9,10,10\r\n";
    let poses = parse_poses(text, Path::new(P)).unwrap();
    assert_eq!(poses.len(), 2);
    assert_eq!(
        (poses[1].line, poses[1].t_s, poses[1].x_m, poses[1].y_m),
        (5, Some(5.5), 10.0, 10.0)
    );
    assert_eq!(poses[0].altitude_m, 8.66);
    check_poses(&Config::paper_sim(), &poses, Path::new(P)).unwrap();
}

fn scratch(name: &str) -> PathBuf {
    common::scratch("hostile-poses", name)
}

#[test]
fn unreadable_pose_files_name_the_file() {
    let d = scratch("files");
    let missing = d.join("missing.csv");
    let e = read_poses(&missing).unwrap_err().to_string();
    assert!(e.contains("missing.csv"), "{e}");
    let binary = d.join("binary.csv");
    std::fs::write(&binary, b"x,y,altitude\n0,\xff,8.66\n").unwrap();
    let e = read_poses(&binary).unwrap_err().to_string();
    assert!(e.contains("binary.csv") && e.contains("UTF-8"), "{e}");
    let bom = d.join("bom.csv");
    std::fs::write(&bom, "\u{feff}x,y,altitude\r\n1,2,3\r\n").unwrap();
    assert_eq!(read_poses(&bom).unwrap().len(), 1);
    std::fs::remove_dir_all(&d).unwrap();
}

/// One field of a pose line: a number, or the kinds of junk a hand-edited file holds.
fn field() -> impl Strategy<Value = String> {
    prop_oneof![
        6 => (-20.0..30.0f64).prop_map(|v| format!("{v}")),
        1 => any::<u64>().prop_map(|b| format!("{}", f64::from_bits(b))),
        1 => prop_oneof![
            Just(String::new()),
            Just("NaN".to_string()),
            Just("-inf".to_string()),
            Just("1e999".to_string()),
            Just(" 1 ".to_string()),
            Just("0x10".to_string()),
            Just("\u{feff}".to_string()),
            Just("é".to_string()),
            Just("\"3\"".to_string()),
        ],
    ]
}

fn header() -> impl Strategy<Value = Vec<&'static str>> {
    prop_oneof![
        4 => Just(vec!["x", "y", "altitude"]),
        2 => Just(vec!["t_s", "x", "y", "altitude"]),
        2 => Just(vec!["altitude", "x", "y"]),
        1 => prop::collection::vec(
            prop::sample::select(vec!["x", "y", "altitude", "t_s", "z", ""]),
            0..6,
        ),
    ]
}

fn pose_file() -> impl Strategy<Value = String> {
    (
        header(),
        prop::collection::vec(
            (
                prop::collection::vec(field(), 0..6),
                prop::sample::select(vec!["\n", "\r\n", "\n\n", "\n# c\n"]),
            ),
            0..6,
        ),
        any::<bool>(),
    )
        .prop_map(|(header, lines, bom)| {
            let mut text = String::from(if bom { "\u{feff}" } else { "" });
            text.push_str(&header.join(","));
            text.push('\n');
            for (fields, end) in lines {
                text.push_str(&fields.join(","));
                text.push_str(end);
            }
            text
        })
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: std::env::var("PROPTEST_CASES").ok().and_then(|s| s.parse().ok()).unwrap_or(500),
        failure_persistence: Some(Box::new(FileFailurePersistence::Direct(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/hostile_poses.proptest-regressions"
        )))),
        ..ProptestConfig::default()
    })]

    /// Never a panic; accepted files hold only finite numbers, one pose per data line in order;
    /// refusals name the file and a line.
    #[test]
    fn any_pose_file_is_parsed_or_refused_with_a_line(text in pose_file()) {
        match parse_poses(&text, Path::new(P)) {
            Ok(poses) => {
                let data_lines = text
                    .lines()
                    .filter(|l| !l.trim().is_empty() && !l.trim_start().starts_with('#'))
                    .count()
                    - 1;
                prop_assert_eq!(poses.len(), data_lines);
                for w in poses.windows(2) {
                    prop_assert!(w[0].line < w[1].line);
                    if let (Some(a), Some(b)) = (w[0].t_s, w[1].t_s) {
                        prop_assert!(a <= b);
                    }
                }
                for p in &poses {
                    prop_assert!(p.x_m.is_finite() && p.y_m.is_finite() && p.altitude_m.is_finite());
                    prop_assert!(p.t_s.is_none_or(f64::is_finite));
                }
            }
            Err(e) => {
                let m = e.to_string();
                prop_assert!(m.starts_with(P), "{}", m);
                prop_assert!(
                    m.contains("line ") || m.contains("empty file") || m.contains("no poses"),
                    "{}", m
                );
            }
        }
    }
}
