//! Camera calibration files users already have: OpenCV's `calibrateCamera` YAML
//! (`%YAML:1.0`, `!!opencv-matrix` tags), ROS `camera_calibration`'s YAML, and a `camera_info`
//! message dumped as YAML (`width`, `height`, `K`/`k`, `D`/`d`, ROS 1 or 2 spelling).
//!
//! OpenCV's header line and matrix tag are not YAML 1.2; they are dropped before parsing.

use serde::Deserialize;
use std::path::Path;

use crate::ConfigError;
use crate::camera::{Distortion, Intrinsics};

#[derive(Debug, Deserialize)]
struct Matrix {
    rows: usize,
    cols: usize,
    data: Vec<f64>,
}

#[derive(Debug, Deserialize)]
struct CalibrationFile {
    image_width: Option<u32>,
    image_height: Option<u32>,
    width: Option<u32>,
    height: Option<u32>,
    camera_matrix: Option<Matrix>,
    distortion_coefficients: Option<Matrix>,
    distortion_model: Option<String>,
    #[serde(alias = "K")]
    k: Option<Vec<f64>>,
    #[serde(alias = "D")]
    d: Option<Vec<f64>>,
}

/// Reads one calibration file; every error names the file and the field.
pub fn read(path: &Path) -> Result<Intrinsics, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Io {
        path: path.display().to_string(),
        reason: e.to_string(),
    })?;
    parse(&text, &path.display().to_string())
}

/// Parses calibration text; `origin` names it in errors.
pub fn parse(text: &str, origin: &str) -> Result<Intrinsics, ConfigError> {
    let bad = |field: &str, value: &dyn std::fmt::Display, reason: &str| {
        ConfigError::invalid(&format!("{origin}: {field}"), value, reason)
    };
    let yaml: String = text
        .lines()
        .filter(|l| !l.trim_start().starts_with("%YAML"))
        .map(|l| l.replace("!!opencv-matrix", ""))
        .collect::<Vec<_>>()
        .join("\n");
    let file: CalibrationFile = serde_saphyr::from_str(&yaml).map_err(|e| ConfigError::Io {
        path: origin.to_string(),
        reason: format!("not a calibration YAML: {e}"),
    })?;
    let width = file.image_width.or(file.width).ok_or_else(|| {
        bad(
            "image_width",
            &"missing",
            "give image_width (OpenCV, ROS) or width (camera_info)",
        )
    })?;
    let height = file.image_height.or(file.height).ok_or_else(|| {
        bad(
            "image_height",
            &"missing",
            "give image_height (OpenCV, ROS) or height (camera_info)",
        )
    })?;
    let k = match (&file.camera_matrix, &file.k) {
        (Some(m), _) => {
            if (m.rows, m.cols) != (3, 3) || m.data.len() != 9 {
                return Err(bad(
                    "camera_matrix",
                    &format!("{} x {} with {} values", m.rows, m.cols, m.data.len()),
                    "must be 3 x 3 with 9 values",
                ));
            }
            m.data.clone()
        }
        (None, Some(k)) if k.len() == 9 => k.clone(),
        (None, Some(k)) => return Err(bad("K", &k.len(), "must have 9 values")),
        (None, None) => {
            return Err(bad(
                "camera_matrix",
                &"missing",
                "give camera_matrix (OpenCV, ROS) or K (camera_info)",
            ));
        }
    };
    if k[1] != 0.0 || k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || k[8] != 1.0 {
        return Err(bad(
            "camera_matrix",
            &format!("{k:?}"),
            "must be [fx, 0, cx, 0, fy, cy, 0, 0, 1] (no skew)",
        ));
    }
    if let Some(model) = &file.distortion_model
        && !["plumb_bob", "rational_polynomial", "radtan"].contains(&model.as_str())
    {
        return Err(bad(
            "distortion_model",
            model,
            "only plumb_bob (radial-tangential k1, k2, p1, p2, k3) is supported",
        ));
    }
    let d = match (&file.distortion_coefficients, &file.d) {
        (Some(m), _) => m.data.clone(),
        (None, Some(d)) => d.clone(),
        (None, None) => Vec::new(),
    };
    if d.len() > 5 && d[5..].iter().any(|&c| c != 0.0) {
        return Err(bad(
            "distortion_coefficients",
            &format!("{d:?}"),
            "only k1, k2, p1, p2, k3 are supported; the rational terms must be 0",
        ));
    }
    let at = |i: usize| d.get(i).copied().unwrap_or(0.0);
    let intrinsics = Intrinsics {
        width_px: width,
        height_px: height,
        fx_px: k[0],
        fy_px: k[4],
        cx_px: k[2],
        cy_px: k[5],
        distortion: Distortion {
            k1: at(0),
            k2: at(1),
            p1: at(2),
            p2: at(3),
            k3: at(4),
        },
    };
    Ok(intrinsics)
}

/// The camera as ROS `camera_calibration` YAML (what `render` writes beside its images).
pub fn to_ros_yaml(c: &Intrinsics, name: &str) -> String {
    let d = &c.distortion;
    format!(
        "image_width: {w}\nimage_height: {h}\ncamera_name: {name}\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [{fx:?}, 0.0, {cx:?}, 0.0, {fy:?}, {cy:?}, 0.0, 0.0, 1.0]\ndistortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [{k1:?}, {k2:?}, {p1:?}, {p2:?}, {k3:?}]\n",
        w = c.width_px,
        h = c.height_px,
        fx = c.fx_px,
        fy = c.fy_px,
        cx = c.cx_px,
        cy = c.cy_px,
        k1 = d.k1,
        k2 = d.k2,
        p1 = d.p1,
        p2 = d.p2,
        k3 = d.k3,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    const OPENCV: &str = "%YAML:1.0
---
calibration_time: \"Thu 17 Dec 2026\"
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 6.5746697944293521e+002, 0., 3.1950000000000000e+002, 0.,
       6.5746697944293521e+002, 2.3950000000000000e+002, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ -4.1802327176423804e-001, 5.0715244063187526e-001, 0., 0.,
       -5.7843597214487474e-001 ]
avg_reprojection_error: 0.3
";

    const ROS: &str = "image_width: 1280
image_height: 960
camera_name: nadir
camera_matrix:
  rows: 3
  cols: 3
  data: [1100.5, 0, 640.2, 0, 1101.0, 480.7, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.1, 0.02, 0.001, -0.002, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [1100.5, 0, 640.2, 0, 0, 1101.0, 480.7, 0, 0, 0, 1, 0]
";

    const CAMERA_INFO: &str = "header:
  stamp: {sec: 0, nanosec: 0}
  frame_id: camera
height: 480
width: 752
distortion_model: plumb_bob
d: [-0.28, 0.07, 0.0002, 0.00002, 0.0]
k: [458.6, 0.0, 367.2, 0.0, 457.3, 248.4, 0.0, 0.0, 1.0]
r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
binning_x: 0
";

    #[test]
    fn reads_opencv_yaml() {
        let c = parse(OPENCV, "cv.yaml").unwrap();
        assert_eq!((c.width_px, c.height_px), (640, 480));
        assert_eq!(
            (c.fx_px, c.cx_px, c.cy_px),
            (657.466_979_442_935_2, 319.5, 239.5)
        );
        assert_eq!(c.distortion.k1, -0.41802327176423804);
        assert_eq!(c.distortion.k3, -0.578_435_972_144_874_7);
    }

    #[test]
    fn reads_ros_calibration_yaml() {
        let c = parse(ROS, "ros.yaml").unwrap();
        assert_eq!((c.width_px, c.height_px), (1280, 960));
        assert_eq!(
            (c.fx_px, c.fy_px, c.cx_px, c.cy_px),
            (1100.5, 1101.0, 640.2, 480.7)
        );
        assert_eq!(c.distortion.p2, -0.002);
    }

    #[test]
    fn reads_camera_info_messages() {
        let c = parse(CAMERA_INFO, "info.yaml").unwrap();
        assert_eq!((c.width_px, c.height_px), (752, 480));
        assert_eq!((c.fx_px, c.cy_px), (458.6, 248.4));
        assert_eq!(c.distortion.k2, 0.07);
        let upper = CAMERA_INFO.replace("\nk:", "\nK:").replace("\nd:", "\nD:");
        assert_eq!(parse(&upper, "info.yaml").unwrap(), c);
    }

    #[test]
    fn writes_what_it_reads() {
        let c = parse(ROS, "ros.yaml").unwrap();
        assert_eq!(parse(&to_ros_yaml(&c, "x"), "again").unwrap(), c);
    }

    #[test]
    fn refuses_what_it_cannot_use() {
        for (text, want) in [
            (ROS.replace("plumb_bob", "equidistant"), "distortion_model"),
            (ROS.replace("image_width: 1280\n", ""), "image_width"),
            (
                ROS.replace("data: [1100.5, 0, 640.2", "data: [1100.5, 3, 640.2"),
                "skew",
            ),
            (
                ROS.replace(
                    "rows: 3\n  cols: 3\n  data: [1100.5, 0, 640.2, 0, 1101.0, 480.7, 0, 0, 1]",
                    "rows: 2\n  cols: 2\n  data: [1, 2, 3, 4]",
                ),
                "3 x 3",
            ),
            ("image_width: [".to_string(), "not a calibration YAML"),
        ] {
            let e = parse(&text, "f.yaml").unwrap_err().to_string();
            assert!(e.contains(want) && e.contains("f.yaml"), "{e}");
        }
    }
}
