//! Hostile config files: `Config::from_toml_str` never panics, and every refusal says where the
//! problem is and what was found.
//!
//! * truncations of the shipped presets at every 50th byte and single-byte corruptions of them;
//! * arbitrary text, and random splices of the presets (proptest, `PROPTEST_CASES` overrides the
//!   default 300 cases; failures persist to `tests/corpus/hostile_configs.proptest-regressions`);
//! * every number of `configs/paper-sim.toml` set in turn to NaN, infinities, negative, zero,
//!   huge and tiny values;
//! * the hand-written cases of `tests/corpus/*.toml`, each naming in `# expect:` lines the text its
//!   error must contain.

use proptest::prelude::*;
use proptest::test_runner::FileFailurePersistence;
use std::path::{Path, PathBuf};
use terrain_config::{Config, ConfigError};

const REGRESSIONS: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/corpus/hostile_configs.proptest-regressions"
);

fn configs_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs")
}

fn presets() -> Vec<(String, String)> {
    let mut out: Vec<(String, String)> = std::fs::read_dir(configs_dir())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .map(|p| {
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            (name, std::fs::read_to_string(&p).unwrap())
        })
        .collect();
    out.sort();
    assert!(out.len() >= 3, "presets missing: {out:?}");
    out
}

/// What every refusal must carry: a parse error points inside the text (line and column within
/// it, the origin named, a message); a validation error names a dotted key and a value.
fn assert_helpful(e: &ConfigError, text: &str, origin: &str) {
    let shown = e.to_string();
    assert!(!shown.contains('\n'), "multi-line error: {shown:?}");
    match e {
        ConfigError::Parse {
            origin: o,
            line,
            column,
            message,
            ..
        } => {
            assert_eq!(o, origin, "{shown}");
            let lines = text.split('\n').count();
            assert!(
                (1..=lines).contains(line) && *column >= 1,
                "{shown}: line {line} col {column} outside the {lines}-line text"
            );
            assert!(!message.trim().is_empty(), "{shown}");
            assert!(
                shown.starts_with(&format!("{origin}:{line}:{column}: ")),
                "{shown}"
            );
        }
        ConfigError::Invalid { key, value, reason } => {
            assert!(
                !key.is_empty()
                    && key.contains('.')
                    && key
                        .chars()
                        .all(|c| c.is_ascii_alphanumeric() || "._[]".contains(c)),
                "{shown}: key `{key}`"
            );
            assert!(!value.is_empty() && !reason.is_empty(), "{shown}");
            assert!(shown.contains(&format!("`{key}` = {value}")), "{shown}");
        }
        ConfigError::Io { .. } => panic!("from_toml_str never does I/O: {shown}"),
    }
}

fn check(text: &str, origin: &str) -> Option<Config> {
    match Config::from_toml_str(text, origin) {
        Ok(c) => {
            // An accepted config is usable: its map has a size and it round-trips.
            assert!(c.cells() >= 1);
            let again = Config::from_toml_str(&c.to_toml_string(), "round-trip")
                .unwrap_or_else(|e| panic!("{origin}: accepted but its resolved form is not: {e}"));
            assert_eq!(c, again, "{origin}");
            Some(c)
        }
        Err(e) => {
            assert_helpful(&e, text, origin);
            None
        }
    }
}

/// The longest prefix of `text` at most `n` bytes long that ends on a character boundary.
fn prefix(text: &str, mut n: usize) -> &str {
    n = n.min(text.len());
    while !text.is_char_boundary(n) {
        n -= 1;
    }
    &text[..n]
}

#[test]
fn truncated_presets_are_refused_with_a_position() {
    for (name, text) in presets() {
        let mut accepted = 0;
        for at in (0..text.len()).step_by(50) {
            let origin = format!("{name}[..{at}]");
            if check(prefix(&text, at), &origin).is_some() {
                accepted += 1;
            }
        }
        // Every required table comes before the file's end, so only a cut inside the trailing
        // optional tables can still parse.
        assert!(
            accepted <= text.len() / 50 / 2,
            "{name}: {accepted} truncations accepted"
        );
        assert!(check(&text, &name).is_some(), "{name} itself is refused");
    }
}

#[test]
fn corrupted_bytes_never_panic_and_are_located() {
    // Bytes that break TOML structure, numbers, strings and UTF-8.
    let hostile: &[&[u8]] = &[
        b"\0",
        b"\xff",
        b"\xc3",
        b"\"",
        b"'",
        b"[",
        b"]",
        b"=",
        b"\n",
        b"\r",
        b"#",
        b"-",
        b"9",
        b".",
        b"e",
        b"\xef\xbb\xbf",
        "é".as_bytes(),
    ];
    for (name, text) in presets() {
        for at in (0..text.len()).step_by(23) {
            for bytes in hostile {
                let mut b = text.as_bytes().to_vec();
                b.splice(at..at + 1, bytes.iter().copied());
                let mutated = String::from_utf8_lossy(&b);
                check(&mutated, &format!("{name}@{at}"));
            }
        }
    }
}

/// A path to one number in the TOML tree: table keys and array indices.
#[derive(Debug, Clone)]
enum Step {
    Key(String),
    Index(usize),
}

fn numbers(v: &toml::Value, path: &mut Vec<Step>, out: &mut Vec<(Vec<Step>, bool)>) {
    match v {
        toml::Value::Integer(_) => out.push((path.clone(), true)),
        toml::Value::Float(_) => out.push((path.clone(), false)),
        toml::Value::Table(t) => {
            for (k, v) in t {
                path.push(Step::Key(k.clone()));
                numbers(v, path, out);
                path.pop();
            }
        }
        toml::Value::Array(a) => {
            for (i, v) in a.iter().enumerate() {
                path.push(Step::Index(i));
                numbers(v, path, out);
                path.pop();
            }
        }
        _ => {}
    }
}

fn at_path<'a>(v: &'a mut toml::Value, path: &[Step]) -> &'a mut toml::Value {
    path.iter().fold(v, |v, s| match s {
        Step::Key(k) => &mut v[k.as_str()],
        Step::Index(i) => &mut v[*i],
    })
}

/// `grid.rows`, `planning.lattice_altitudes_m[2]`, `sensor.envelopes[0].downsample`.
fn dotted(path: &[Step]) -> String {
    let mut s = String::new();
    for step in path {
        match step {
            Step::Key(k) if s.is_empty() => s.push_str(k),
            Step::Key(k) => {
                s.push('.');
                s.push_str(k)
            }
            Step::Index(i) => s.push_str(&format!("[{i}]")),
        }
    }
    s
}

#[test]
fn every_number_of_the_preset_set_to_a_hostile_value_is_refused_by_name() {
    let text = std::fs::read_to_string(configs_dir().join("paper-sim.toml")).unwrap();
    let tree: toml::Value = toml::from_str(&text).unwrap();
    let mut paths = Vec::new();
    numbers(&tree, &mut Vec::new(), &mut paths);
    assert!(paths.len() > 50, "only {} numbers found", paths.len());
    let hostile: &[(&str, toml::Value)] = &[
        ("NaN", toml::Value::Float(f64::NAN)),
        ("inf", toml::Value::Float(f64::INFINITY)),
        ("-inf", toml::Value::Float(f64::NEG_INFINITY)),
        ("-1", toml::Value::Float(-1.0)),
        ("-1", toml::Value::Integer(-1)),
        ("0", toml::Value::Integer(0)),
        ("0", toml::Value::Float(0.0)),
        ("-0", toml::Value::Float(-0.0)),
        ("1e300", toml::Value::Float(1e300)),
        ("1e-300", toml::Value::Float(1e-300)),
        ("9223372036854775807", toml::Value::Integer(i64::MAX)),
        ("-9223372036854775808", toml::Value::Integer(i64::MIN)),
    ];
    let mut refused = 0;
    let mut unhelpful = Vec::new();
    for (path, _) in &paths {
        let key = dotted(path);
        for (shown, value) in hostile {
            let mut t = tree.clone();
            *at_path(&mut t, path) = value.clone();
            let mutated = toml::to_string(&t).unwrap();
            // The origin must not name the key: the message itself has to.
            let origin = format!("paper-sim[{key} = {shown}]");
            match Config::from_toml_str(&mutated, "mutated.toml") {
                Ok(c) => {
                    // Accepted: the value must be a finite number that reached the config.
                    let v = value.as_float().or(value.as_integer().map(|i| i as f64));
                    assert!(v.is_some_and(f64::is_finite), "{origin} accepted");
                    assert!(c.cells() >= 1, "{origin}");
                    let back: toml::Value = toml::from_str(&c.to_toml_string()).unwrap();
                    let mut back = back;
                    let got = at_path(&mut back, path).clone();
                    let got = got.as_float().or(got.as_integer().map(|i| i as f64));
                    assert_eq!(got, v, "{origin}: the value did not reach the config");
                }
                Err(e) => {
                    refused += 1;
                    assert_helpful(&e, &mutated, "mutated.toml");
                    let msg = e.to_string();
                    // The message names the key (or, for a cross-field rule, the key it is
                    // compared with) and the bad value.
                    // A parse error inside an inline array names the array (its column
                    // points at the element); everything else names the exact key.
                    let array = match path.last() {
                        Some(Step::Index(_)) => Some(dotted(&path[..path.len() - 1])),
                        _ => None,
                    };
                    let names_key = msg.contains(&format!("`{key}`"))
                        || array.is_some_and(|a| msg.contains(&format!("`{a}`")));
                    // As written, or as the f64 it became (`1e300` prints all its digits).
                    let as_f64 = value.as_float().or(value.as_integer().map(|i| i as f64));
                    let names_value = msg.contains(shown)
                        || (*shown == "NaN" && msg.contains("nan"))
                        || as_f64.is_some_and(|v| msg.contains(&v.to_string()));
                    if !(names_key && names_value) {
                        unhelpful.push(format!("{origin}: `{msg}`"));
                    }
                }
            }
        }
    }
    assert!(
        unhelpful.is_empty(),
        "{} refusals do not name the key and the value:\n{}",
        unhelpful.len(),
        unhelpful.join("\n")
    );
    assert!(refused > paths.len() * 5, "only {refused} refusals");
}

fn any_text() -> impl Strategy<Value = String> {
    prop_oneof![
        any::<String>(),
        prop::collection::vec(any::<u8>(), 0..200)
            .prop_map(|b| String::from_utf8_lossy(&b).into_owned()),
        // TOML-shaped noise.
        prop::collection::vec(
            prop_oneof![
                Just("[grid]\n"),
                Just("[[sensor.envelopes]]\n"),
                Just("rows = "),
                Just("resolution_m = "),
                Just("nan\n"),
                Just("-inf\n"),
                Just("1e999\n"),
                Just("99999999999999999999\n"),
                Just("\"x\"\n"),
                Just("[1, 2,\n"),
                Just("{ a = 1 }\n"),
                Just("= 1\n"),
                Just("\u{feff}"),
                Just("é"),
            ],
            0..30
        )
        .prop_map(|parts| parts.concat()),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: std::env::var("PROPTEST_CASES").ok().and_then(|s| s.parse().ok()).unwrap_or(300),
        failure_persistence: Some(Box::new(FileFailurePersistence::Direct(REGRESSIONS))),
        ..ProptestConfig::default()
    })]

    #[test]
    fn arbitrary_text_never_panics(text in any_text()) {
        check(&text, "fuzz.toml");
    }

    #[test]
    fn splices_of_the_presets_never_panic(
        which in 0..3usize,
        cut in any::<prop::sample::Index>(),
        len in 0..40usize,
        insert in any_text(),
    ) {
        let (name, text) = &presets()[which];
        let start = prefix(text, cut.index(text.len() + 1)).len();
        let end = prefix(text, start + len).len().max(start);
        let spliced = format!("{}{insert}{}", &text[..start], &text[end..]);
        check(&spliced, name);
    }
}

/// `tests/corpus/*.toml`: hostile configs kept because they once found a defect or are
/// instructive. Each starts with `# expect: TEXT` lines; all must appear in the error.
#[test]
fn corpus_configs_are_refused_with_the_expected_message() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/corpus");
    let mut paths: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    paths.sort();
    assert!(paths.len() >= 5, "the corpus shrank: {paths:?}");
    for path in paths {
        // Bytes, not text: a corpus file may hold invalid UTF-8 (Config::load refuses it first).
        let bytes = std::fs::read(&path).unwrap();
        let text = String::from_utf8_lossy(&bytes);
        let expect: Vec<&str> = text
            .lines()
            .filter_map(|l| l.strip_prefix("# expect:"))
            .map(str::trim)
            .collect();
        assert!(
            !expect.is_empty(),
            "{}: no `# expect:` line",
            path.display()
        );
        let origin = path.display().to_string();
        let e = Config::from_toml_str(&text, &origin)
            .err()
            .unwrap_or_else(|| panic!("{origin}: hostile config accepted"));
        assert_helpful(&e, &text, &origin);
        for want in expect {
            assert!(
                e.to_string().contains(want),
                "{origin}: `{e}` lacks `{want}`"
            );
        }
    }
}
