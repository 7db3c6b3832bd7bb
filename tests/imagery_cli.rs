//! Image ingest end to end: `terrain-ipp render` images a known field through the configured
//! camera into real PNG, JPEG and TIFF files, `terrain-ipp survey --images` decodes them and
//! fuses them, and the results are held to the field, to the library fusing the same images,
//! and to the refusals of bad input.

mod common;

use common::{assert_fails_with, npy, root, stderr, worst_difference};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use terrain_config::{Config, IndexKind};
use terrain_imaging::Measurer;
use terrain_imaging::dataset;
use terrain_mapping::{Block, Grid, Par, prior_map};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_terrain-ipp"))
}

fn scratch(name: &str) -> PathBuf {
    common::scratch("terrain-imagery", name)
}

fn camera_config() -> PathBuf {
    root().join("configs/camera-sim.toml")
}

/// Poses at every altitude band, level and turned, one tilted by the wind.
const POSES: &str = "x_m,y_m,altitude_m,yaw_deg,roll_deg,pitch_deg
-7.5,-7.5,8.66,0,0,0
7.5,-7.5,8.66,90,0,0
7.5,7.5,12,30,0,0
-7.5,7.5,17,0,3,-2
0,0,25,0,0,0
-9,2,4,200,0,0
";

fn render(config: &Path, seed: u64, out: &Path) -> Output {
    let poses = out.with_extension("poses.csv");
    std::fs::write(&poses, POSES).unwrap();
    bin()
        .args(["render", "--config"])
        .arg(config)
        .args(["--seed", &seed.to_string(), "--poses"])
        .arg(&poses)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

fn survey_images(config: &Path, dir: &Path, out: &Path) -> Output {
    bin()
        .args(["survey", "--config"])
        .arg(config)
        .arg("--images")
        .arg(dir)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

/// One row of measurements.csv: frame, altitude, block, value.
struct Row {
    frame: usize,
    altitude_m: f64,
    block: Block,
    value: f64,
    variance: f64,
}

fn measurement_rows(run: &Path) -> Vec<Row> {
    let mut reader = csv::Reader::from_path(run.join("measurements.csv")).unwrap();
    reader
        .records()
        .map(|r| {
            let r = r.unwrap();
            let f = |i: usize| r[i].parse::<f64>().unwrap();
            let u = |i: usize| r[i].parse::<usize>().unwrap();
            Row {
                frame: u(0),
                altitude_m: f(4),
                block: Block {
                    row: u(5),
                    col: u(6),
                    rows: u(7),
                    cols: u(8),
                },
                value: f(9),
                variance: f(10),
            }
        })
        .collect()
}

/// Renders seed 4 through `config`, surveys the images, and holds every measurement to the
/// field's block mean within the rendering's quantisation; returns the rows.
fn rendered_images_give_the_field(config: &Path, name: &str) -> Vec<Row> {
    let d = scratch(name);
    let (images, run) = (d.join("images"), d.join("run"));
    let o = render(config, 4, &images);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = survey_images(config, &images, &run);
    assert!(o.status.success(), "{}", stderr(&o));

    let cfg = Config::load(config).unwrap();
    let grid = Grid::from_config(&cfg.grid);
    let truth = npy(&images.join("ground_truth.npy"));
    let index = &cfg.camera.as_ref().unwrap().index;
    // The worst error quantising any cell's value introduces: the bound of every block mean.
    let q = truth
        .iter()
        .map(|&v| (terrain_imaging::render::quantised_value(index, v) - v).abs())
        .fold(0.0, f64::max);
    let step = if index.kind == IndexKind::Ndvi {
        4.0 / 65535.0
    } else {
        4.0 / 255.0
    };
    assert!(q > 0.0 && q < step, "quantisation {q}");
    let rows = measurement_rows(&run);
    let sensor = terrain_mapping::SensorModel::from_config(&cfg.sensor);
    for r in &rows {
        let mean = r.block.indices(&grid).map(|k| truth[k]).sum::<f64>() / r.block.cells() as f64;
        assert!(
            (r.value - mean).abs() <= q + 1e-12,
            "frame {} block {:?}: {} vs the field's {mean} (quantisation {q})",
            r.frame,
            r.block,
            r.value
        );
        let f = sensor.downsample(r.altitude_m);
        assert!(r.block.rows <= f && r.block.cols <= f, "{:?}", r.block);
        assert_eq!(r.variance, sensor.variance(r.altitude_m));
    }
    // Level at 8.66 m the camera sees 10 x 7.5 m: about 13 x 10 whole cells of 0.75 m.
    let first = rows.iter().filter(|r| r.frame == 0).count();
    assert!((100..=140).contains(&first), "{first} cells at 8.66 m");
    // Above 10 m the envelope averages 2 x 2 blocks.
    assert!(
        rows.iter()
            .any(|r| r.frame == 3 && r.block.rows == 2 && r.block.cols == 2)
    );
    rows
}

#[test]
fn excess_green_pngs_give_the_field_within_8_bit_quantisation() {
    let rows = rendered_images_give_the_field(&camera_config(), "exg");
    // Every frame saw the map, the low one at 4 m too.
    for k in 0..6 {
        assert!(
            rows.iter().any(|r| r.frame == k),
            "frame {k} measured nothing"
        );
    }
}

#[test]
fn other_indices_and_a_calibration_file_give_the_field() {
    let base = std::fs::read_to_string(camera_config()).unwrap();
    let d = scratch("indices");
    for (name, index) in [
        (
            "saturation",
            "kind = \"saturation\"\nindex_range = [0.0, 1.0]\n",
        ),
        ("hue", "kind = \"hue\"\nindex_range = [0.0, 240.0]\n"),
        ("band", "kind = \"band\"\nindex_range = [0.0, 255.0]\n"),
        (
            "ndvi",
            "kind = \"ndvi\"\nindex_range = [-1.0, 1.0]\nred_band = 0\nnir_band = 3\n",
        ),
    ] {
        let at = base.find("[camera.index]").unwrap();
        let text = format!("{}[camera.index]\n{index}", &base[..at]);
        let path = d.join(format!("{name}.toml"));
        std::fs::write(&path, text).unwrap();
        rendered_images_give_the_field(&path, name);
    }

    // The camera from the ROS YAML that render wrote, instead of inline intrinsics.
    let images = d.join("from-yaml-images");
    assert!(render(&camera_config(), 2, &images).status.success());
    let start = base.find("width_px = 640").unwrap();
    let end = base.find("[camera.index]").unwrap();
    let text = format!(
        "{}calibration = {:?}\nmin_pixels_per_cell = 100\n\n{}",
        &base[..start],
        images.join("camera.yaml"),
        &base[end..]
    );
    let path = d.join("yaml.toml");
    std::fs::write(&path, text).unwrap();
    let inline = Config::load(&camera_config()).unwrap();
    let from_yaml = Config::load(&path).unwrap();
    assert_eq!(from_yaml.camera, inline.camera);
    assert_eq!(from_yaml.sensor, inline.sensor);
}

#[test]
fn the_survey_map_is_the_library_fusing_the_same_images() {
    let d = scratch("direct");
    let (images, run) = (d.join("images"), d.join("run"));
    assert!(render(&camera_config(), 6, &images).status.success());
    // Real JPEGs of the rendered frames, as a drone's camera writes them.
    let mut csv = std::fs::read_to_string(images.join("poses.csv")).unwrap();
    for k in 0..6 {
        let png = images.join(format!("frame-{k:04}.png"));
        let jpg = images.join(format!("frame-{k:04}.jpg"));
        image::open(&png).unwrap().save(&jpg).unwrap();
        std::fs::remove_file(&png).unwrap();
        csv = csv.replace(&format!("frame-{k:04}.png"), &format!("frame-{k:04}.jpg"));
    }
    std::fs::write(images.join("poses.csv"), &csv).unwrap();
    let o = survey_images(&camera_config(), &images, &run);
    assert!(o.status.success(), "{}", stderr(&o));

    let cfg = Config::load(&camera_config()).unwrap();
    let m = Measurer::from_config(&cfg).unwrap();
    let mut map = prior_map(&cfg, Par::Seq).unwrap();
    let poses = dataset::read_poses(&images.join("poses.csv")).unwrap();
    let truth = npy(&images.join("ground_truth.npy"));
    let grid = Grid::from_config(&cfg.grid);
    for p in &poses {
        let bands = dataset::decode(&images.join(p.image.as_ref().unwrap())).unwrap();
        let (batch, stats) = m.measure(&bands, &p.pose).unwrap();
        assert!(stats.pixels_on_map > 0);
        // JPEG's lossy colour still gives the field closely: cells are dozens of pixels wide.
        for b in &batch {
            let mean =
                b.block.indices(&grid).map(|k| truth[k]).sum::<f64>() / b.block.cells() as f64;
            assert!((b.value - mean).abs() < 0.03, "{} vs {mean}", b.value);
        }
        map.fuse(&batch).unwrap();
    }
    let mean = npy(&run.join("map_mean.npy"));
    let cov = npy(&run.join("map_cov.npy"));
    assert!(worst_difference(&mean, &map.mean) < 1e-9);
    assert!(worst_difference(&cov, map.covariance()) < 1e-9);
}

/// Spoils a copy of a rendered folder.
type Spoil = Box<dyn Fn(&Path)>;

#[test]
fn bad_images_and_poses_are_refused_by_file_and_row_and_nothing_is_fused() {
    let d = scratch("bad");
    let images = d.join("images");
    assert!(render(&camera_config(), 1, &images).status.success());
    let good = std::fs::read_to_string(images.join("poses.csv")).unwrap();

    let cases: [(&str, Spoil, &str); 5] = [
        (
            "corrupt",
            Box::new(|dir: &Path| {
                let f = dir.join("frame-0002.png");
                let bytes = std::fs::read(&f).unwrap();
                std::fs::write(&f, &bytes[..bytes.len() / 2]).unwrap();
            }),
            "frame-0002.png (row 4 of",
        ),
        (
            "wrong-size",
            Box::new(|dir: &Path| {
                let f = dir.join("frame-0001.png");
                image::open(&f)
                    .unwrap()
                    .thumbnail(320, 240)
                    .save(&f)
                    .unwrap();
            }),
            "frame-0001.png (row 3 of",
        ),
        (
            "not-an-image",
            Box::new(|dir: &Path| std::fs::write(dir.join("frame-0003.png"), "hello").unwrap()),
            "frame-0003.png (row 5 of",
        ),
        (
            "missing",
            Box::new(|dir: &Path| std::fs::remove_file(dir.join("frame-0004.png")).unwrap()),
            "row 6: image `frame-0004.png`: no such file",
        ),
        (
            "nan-pose",
            Box::new(|dir: &Path| {
                let text = std::fs::read_to_string(dir.join("poses.csv")).unwrap();
                let mut lines: Vec<String> = text.lines().map(String::from).collect();
                let mut cells: Vec<String> = lines[2].split(',').map(String::from).collect();
                cells[5] = "NaN".into();
                lines[2] = cells.join(",");
                std::fs::write(dir.join("poses.csv"), lines.join("\n") + "\n").unwrap();
            }),
            "row 3: yaw_deg = NaN: must be finite",
        ),
    ];
    for (name, spoil, want) in cases {
        let dir = d.join(name);
        std::fs::create_dir_all(&dir).unwrap();
        for e in std::fs::read_dir(&images).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), dir.join(e.file_name())).unwrap();
        }
        std::fs::write(dir.join("poses.csv"), &good).unwrap();
        spoil(&dir);
        let run = d.join(format!("{name}-run"));
        let o = survey_images(&camera_config(), &dir, &run);
        assert_fails_with(&o, want);
        assert!(!run.exists(), "{name}: a run directory was written");
    }
    let reasons = [
        (
            "wrong-size",
            "image is 320 x 240 pixels, the camera's calibration 640 x 480",
        ),
        ("corrupt", "cannot decode"),
    ];
    for (name, reason) in reasons {
        let o = survey_images(&camera_config(), &d.join(name), &d.join("again"));
        assert_fails_with(&o, reason);
    }

    // Without a [camera] the image commands say what is missing.
    let o = survey_images(
        &root().join("configs/paper-sim.toml"),
        &images,
        &d.join("x"),
    );
    assert_fails_with(&o, "needs a [camera] section");
}

#[test]
fn contradictory_calibrations_are_refused_naming_the_key() {
    let base = std::fs::read_to_string(camera_config()).unwrap();
    let d = scratch("calibration");
    for (from, to, want) in [
        (
            "fx_px = 554.2562584220407",
            "fx_px = -3.0",
            "camera.fx_px` = -3",
        ),
        ("cx_px = 319.5", "cx_px = 700.0", "camera.cx_px` = 700"),
        (
            "# fov_x_deg and fov_y_deg",
            "fov_x_deg = 70.0\n#",
            "sensor.fov_x_deg` = 70",
        ),
        ("width_px = 640\n", "", "camera.width_px` = missing"),
    ] {
        let path = d.join("c.toml");
        std::fs::write(&path, base.replacen(from, to, 1)).unwrap();
        let o = bin().arg("check-config").arg(&path).output().unwrap();
        assert_fails_with(&o, want);
    }
}
