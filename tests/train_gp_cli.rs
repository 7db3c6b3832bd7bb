//! `terrain-ipp train-gp` end to end: maps sampled from a known GP, written as .npy, fitted by the
//! binary, the printed snippet parsed back as a `[gp]` config section.

use std::process::Command;
use terrain_config::KernelKind;
use terrain_mapping::gp_train::sample_gp_maps;
use terrain_mapping::{Grid, Kernel};

#[test]
fn recovers_known_hyperparameters_from_npy_maps() {
    let dir = std::env::temp_dir().join(format!("terrain-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let grid = Grid::new(20, 20, 0.75, 0.0, 0.0);
    let truth = Kernel::new(KernelKind::Matern32, 2.75, 1.8);
    let maps = sample_gp_maps(&grid, &truth, 0.05, 0.5, 8, 2017).unwrap();
    let mut paths = Vec::new();
    for (i, m) in maps.iter().enumerate() {
        let p = dir.join(format!("map{i}.npy"));
        terrain_record::formats::write_npy(&p, 20, 20, m).unwrap();
        paths.push(p);
    }
    let out = Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
        .args(["train-gp", "--resolution-m", "0.75"])
        .args(&paths)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    #[derive(serde::Deserialize)]
    struct Snippet {
        gp: terrain_config::GpConfig,
    }
    let s: Snippet = toml::from_str(&text).unwrap_or_else(|e| panic!("{e}\n{text}"));
    // Tolerances of ~3 standard deviations of the estimator (see gp_train's study).
    assert!((s.gp.length_scale_m / 2.75 - 1.0).abs() < 0.15, "{text}");
    assert!((s.gp.signal_variance / 1.8 - 1.0).abs() < 0.30, "{text}");
    assert!((s.gp.noise_variance / 0.05 - 1.0).abs() < 0.18, "{text}");
    assert_eq!(s.gp.kernel, KernelKind::Matern32);

    // Maps of different shapes are refused, naming the file.
    let odd = dir.join("odd.npy");
    terrain_record::formats::write_npy(&odd, 10, 40, &maps[0]).unwrap();
    let bad = Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
        .args(["train-gp", "--resolution-m", "0.75"])
        .arg(&paths[0])
        .arg(&odd)
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("odd.npy") && err.contains("20 x 20"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
