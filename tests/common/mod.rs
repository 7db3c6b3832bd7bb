//! Helpers shared by the end-to-end tests that read run directories.
#![allow(dead_code)] // each test crate uses its own subset

use std::path::{Path, PathBuf};
use std::process::Output;

/// A fresh scratch folder `<prefix>-<pid>-<name>` under the system temp dir.
pub fn scratch(prefix: &str, name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("{prefix}-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Asserts that a command failed and that its stderr says `needle`.
pub fn assert_fails_with(o: &Output, needle: &str) {
    assert!(
        !o.status.success(),
        "succeeded, expected a failure saying {needle:?}"
    );
    assert!(stderr(o).contains(needle), "{}", stderr(o));
}

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// `configs/quick.toml` on the tiled map with 10-cell planning windows (the global stage has
/// somewhere to move on its 16 x 16 cells), and `extra` TOML after it, written to
/// `dir/tiled.toml`.
pub fn tiled_quick(dir: &Path, extra: &str) -> PathBuf {
    let text = std::fs::read_to_string(root().join("configs/quick.toml"))
        .unwrap()
        .replace("[planning]\n", "[planning]\nfield_window_cells = 10\n");
    let path = dir.join("tiled.toml");
    let tiled = "[mapping]\nrepresentation = \"tiled\"\n";
    std::fs::write(&path, format!("{text}\n{tiled}{extra}")).unwrap();
    path
}

/// The tiled quick mission on a 40 x 40 map with a 6 m band: the UAV keeps to the quick flight
/// box, so every frame changes part of the map only (its frame reports and snapshots carry
/// rectangles, not the whole map).
pub fn tiled_wide(dir: &Path, extra: &str) -> PathBuf {
    let path = tiled_quick(dir, &format!("band_m = 6.0\n{extra}"));
    let text = std::fs::read_to_string(&path).unwrap();
    let wide = text.replacen("rows = 16\ncols = 16", "rows = 40\ncols = 40", 1);
    assert_ne!(wide, text, "configs/quick.toml's grid is no longer 16 x 16");
    std::fs::write(&path, wide).unwrap();
    let config = terrain_config::Config::load(&path).unwrap();
    assert!(terrain_config::footprint::changed_cells_per_frame(&config) < 1600);
    path
}

/// Runs `terrain-ipp COMMAND --config configs/quick.toml ARGS --out OUT` to completion.
pub fn run_quick(command: &str, args: &[&str], out: &Path) -> std::process::Output {
    run_config(command, args, &root().join("configs/quick.toml"), out)
}

/// Runs `terrain-ipp COMMAND --config CONFIG ARGS --out OUT` to completion.
pub fn run_config(command: &str, args: &[&str], config: &Path, out: &Path) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
        .arg(command)
        .arg("--config")
        .arg(config)
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

pub fn npy(path: &Path) -> Vec<f64> {
    let bytes = std::fs::read(path).unwrap();
    npyz::NpyFile::new(&bytes[..])
        .unwrap()
        .into_vec::<f64>()
        .unwrap()
}

pub fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Largest absolute difference of two equally long arrays.
pub fn worst_difference(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f64::max)
}

/// The lines `child` writes to its (piped) stderr, on a channel fed by a thread, so the pipe
/// never fills while the test waits for something else.
pub fn stderr_lines(child: &mut std::process::Child) -> std::sync::mpsc::Receiver<String> {
    use std::io::BufRead as _;
    let (tx, rx) = std::sync::mpsc::channel();
    let stderr = child.stderr.take().expect("stderr is piped");
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    rx
}
